"""Tests of SimConfig: flat keys, params files, validation."""

from __future__ import annotations

from pathlib import Path

import pytest

from ssarm_sim.config import DESCRIPTIONS, NODE_ONLY_KEYS, SimConfig, read_params_file

CONFIG = Path(__file__).resolve().parents[2] / 'config'


def test_defaults_equal_sim_yaml():
    assert SimConfig.from_yaml(CONFIG / 'sim.yaml') == SimConfig()


def test_sim_yaml_holds_every_key_once():
    params = read_params_file(CONFIG / 'sim.yaml')
    assert set(params) == set(SimConfig.parameter_names()) | (NODE_ONLY_KEYS - {'use_sim_time'})
    assert set(DESCRIPTIONS) == set(SimConfig.parameter_names())


@pytest.mark.parametrize(('case', 'friction', 'backlash'), [
    ('a', False, False), ('b', True, False), ('c', False, True), ('d', True, True)])
def test_case_files(case, friction, backlash):
    config = SimConfig.from_yaml(CONFIG / 'sim.yaml', CONFIG / f'case_{case}.yaml')
    assert config.friction is friction
    assert config.backlash is backlash
    assert config.disturbance_std == (0.27,) * 4
    assert config.backlash_alpha == (0.05,) * 4


def test_from_dict_unknown_key_names_it():
    with pytest.raises(ValueError, match='no_such_key'):
        SimConfig.from_dict({'no_such_key': 1.0})


def test_from_dict_ignores_node_keys_and_broadcasts_scalars():
    config = SimConfig.from_dict({'real_time_factor': 3.0, 'lockstep': True, 'kd': 7.0})
    assert config.kd == (7.0,) * 4


@pytest.mark.parametrize('bad', [
    {'dt': -1.0}, {'dt': 'fast'}, {'kp': [1.0, 2.0]}, {'friction': 1}, {'seed': 1.5},
    {'jts_noise_std': [0.1, float('nan'), 0.1, 0.1]}, {'lugre_stiction': 0.1},
    {'table_size': [1.0, 1.0]}, {'true_mass_scale': [1.0, 0.0, 1.0, 1.0]},
])
def test_from_dict_rejects_bad_values(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        SimConfig.from_dict(bad)


def test_from_yaml_merges_in_order_then_overrides(tmp_path):
    first = tmp_path / 'first.yaml'
    first.write_text('/**:\n  ros__parameters:\n    seed: 3\n    force_scale: 2.0\n')
    second = tmp_path / 'second.yaml'
    second.write_text('ssarm_sim:\n  ros__parameters:\n    seed: 4\n')
    config = SimConfig.from_yaml(first, second, overrides={'force_scale': 0.5})
    assert (config.seed, config.force_scale) == (4, 0.5)
    bad = tmp_path / 'bad.yaml'
    bad.write_text('other_node:\n  ros__parameters:\n    seed: 4\n')
    with pytest.raises(ValueError, match='ssarm_sim'):
        SimConfig.from_yaml(bad)
