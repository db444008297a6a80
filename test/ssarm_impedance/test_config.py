"""Impedance parameters: the params file, the typed parameter table and its validation."""

from __future__ import annotations

from dataclasses import fields

import pytest
import yaml

from ssarm_force_estimator.resources import config_dir
from ssarm_impedance.config import PARAMS, ImpedanceConfig, field_name, validate


def test_the_params_file_holds_every_parameter_and_is_valid() -> None:
    from_file = ImpedanceConfig.from_yaml(config_dir() / 'impedance.yaml')
    assert validate(from_file) == []
    data = yaml.safe_load((config_dir() / 'impedance.yaml').read_text())
    names = set()

    def walk(tree, prefix=''):
        for key, value in tree.items():
            if isinstance(value, dict):
                walk(value, f'{prefix}{key}.')
            else:
                names.add(f'{prefix}{key}')
    walk(data['ssarm_impedance']['ros__parameters'])
    assert names == set(PARAMS)


def test_every_parameter_maps_to_a_config_field() -> None:
    assert {field_name(name) for name in PARAMS} == {f.name for f in fields(ImpedanceConfig)}


def test_the_table_matches_the_simulated_wiping_scenario() -> None:
    from ssarm_sim.config import SimConfig
    sim = SimConfig.from_yaml(config_dir() / 'sim.yaml')
    config = ImpedanceConfig.from_yaml(config_dir() / 'impedance.yaml')
    top = sim.table_position[2] + 0.5 * sim.table_size[2]
    assert config.table_height == pytest.approx(top)
    assert config.table_stiffness == pytest.approx(sim.table_stiffness)


@pytest.mark.parametrize('params, message', [
    ({'no_such_thing': 1.0}, 'unknown impedance parameter'),
    ({'desired_force': 'two'}, 'expects a number'),
    ({'wipe.strokes': 2.5}, 'expects an integer'),
    ({'wipe.start': [0.4, True]}, 'list of numbers'),
])
def test_bad_names_and_types_are_rejected(params, message) -> None:
    with pytest.raises(ValueError, match=message):
        ImpedanceConfig.from_params(params)


@pytest.mark.parametrize('params, message', [
    ({'feedback': 'camera'}, 'feedback must be one of'),
    ({'max_force': 1.0}, 'contact_threshold < desired_force < max_force'),
    ({'watchdog_timeout': 0.0}, 'watchdog_timeout must be > 0'),
    ({'workspace.min': [0.0, 0.0, 0.0], 'workspace.max': [0.0, 1.0, 1.0]}, 'workspace.min'),
    ({'admittance.damping': 50.0, 'admittance.integral_gain': 50.0}, 'unstable'),
    ({'wipe.start': [0.45, 0.1], 'wipe.end': [0.45, 0.1]}, '1 mm apart'),
    ({'table.stiffness': float('inf')}, 'table.stiffness must be finite'),
])
def test_unusable_values_are_rejected_with_a_reason(params, message) -> None:
    reasons = validate(ImpedanceConfig.from_params(params))
    assert any(message in r for r in reasons), reasons


def test_the_estimated_feedback_has_its_own_damping_and_debounce() -> None:
    from ssarm_impedance.config import ImpedanceConfig
    ft = ImpedanceConfig(feedback='ft_sensor', admittance_damping=300.0,
                         admittance_estimated_damping=1200.0, contact_debounce=3,
                         estimated_contact_debounce=10)
    assert ft.gains().damping == 300.0 and ft.debounce == 3
    est = ImpedanceConfig(**{**ft.__dict__, 'feedback': 'estimated'})
    assert est.gains().damping == 1200.0 and est.debounce == 10
    same = ImpedanceConfig(**{**est.__dict__, 'admittance_estimated_damping': 0.0,
                              'estimated_contact_debounce': 0})
    assert same.gains().damping == 300.0 and same.debounce == 3
