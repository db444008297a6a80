"""EstimatorConfig: flat keys, validation with reasons, ROS params files."""

from __future__ import annotations

import pytest

from ssarm_force_estimator.estimation import METHODS, EstimatorConfig
from ssarm_force_estimator.resources import config_dir


def test_package_yaml_loads_and_is_the_default_method():
    config = EstimatorConfig.from_yaml(config_dir() / 'estimator.yaml')
    assert config.method in METHODS
    assert config.method == EstimatorConfig().method
    assert config.m_bar == (5.11, 4.06, 3.17, 1.25)


@pytest.mark.parametrize(('changes', 'reason'), [
    ({'methd': 'sise'}, 'unknown estimator parameter'),
    ({'method': 'ekf'}, 'method must be one of'),
    ({'m_bar': [1.0, -2.0, 1.0, 1.0]}, 'positive-definite'),
    ({'r_v': [0.0]}, 'r_v must be positive'),
    ({'r_w': []}, 'r_w'),
    ({'disturbance_variance': [-0.1]}, 'disturbance_variance must be positive'),
    ({'velocity_variance': [float('nan')]}, 'velocity_variance must be positive'),
    ({'force_rate': 0.0}, 'force_rate'),
    ({'cutoff': -1.0}, 'cutoff'),
    ({'cutoff': 'fast'}, 'must be a number'),
    ({'compensation': 'some'}, 'compensation'),
    ({'calibration_terms': ['offset', 'magic']}, 'unknown'),
    ({'frame': 'world'}, 'frame'),
    ({'filter_order': 3}, 'filter_order'),
    ({'calibrating': 'yes'}, 'true or false'),
])
def test_bad_values_are_rejected_with_a_reason(changes, reason):
    with pytest.raises(ValueError, match=reason):
        EstimatorConfig.from_dict(changes)


def test_params_file_sections(tmp_path):
    wild = tmp_path / 'wild.yaml'
    wild.write_text('/**:\n  ros__parameters:\n    method: paper\n    cutoff: 10\n')
    named = tmp_path / 'named.yaml'
    named.write_text('ssarm_estimator:\n  ros__parameters:\n    method: momentum_observer\n')
    other = tmp_path / 'other.yaml'
    other.write_text('ssarm_sim:\n  ros__parameters:\n    dt: 0.001\n')
    assert EstimatorConfig.from_yaml(wild).method == 'paper'
    assert EstimatorConfig.from_yaml(wild).cutoff == 10.0
    assert EstimatorConfig.from_yaml(named).method == 'momentum_observer'
    assert EstimatorConfig.from_yaml(named, {'method': 'sise'}).method == 'sise'
    with pytest.raises(ValueError, match='no "ssarm_estimator:"'):
        EstimatorConfig.from_yaml(other)
    round_trip = EstimatorConfig.from_dict(EstimatorConfig().to_dict())
    assert round_trip == EstimatorConfig()
