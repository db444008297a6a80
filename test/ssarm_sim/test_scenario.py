"""Tests of scenarios: built-ins, YAML files, trajectories and force profiles."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_sim.scenario import (
    BUILTIN,
    ScenarioError,
    builtin_yaml,
    load_scenario,
    parse_scenario,
)
from ssarm_sim.simulator import SimConfig, Simulator


@pytest.mark.parametrize('name', sorted(BUILTIN))
def test_builtins_load_and_stay_within_limits(name):
    scenario = load_scenario(name, 4)
    lower = np.radians([-170, -120, -135, -135])
    scenario.check_limits(lower, -lower)
    assert scenario.table is (name == 'wiping')
    assert (scenario.trajectory is None) is (name in ('static', 'wiping'))


def test_paper_force_like_fig_4():
    force = load_scenario('paper', 4).force
    times = np.arange(0.0, 20.0, 0.001)
    values = np.array([np.concatenate(force.at(t)) for t in times])
    magnitude = np.linalg.norm(values[:, :3], axis=1) + np.linalg.norm(values[:, 3:], axis=1)
    assert np.all(magnitude[times < 0.5] == 0.0)
    assert 8.0 < magnitude.max() <= 10.0
    assert np.any(values[:, :3]) and np.any(values[:, 3:])  # base and tool frame parts
    assert np.allclose(np.concatenate(force.at(20.0 + 1.0)), np.concatenate(force.at(1.0)))


def test_sine_trajectory_starts_at_rest_and_is_consistent():
    trajectory = load_scenario('paper', 4).trajectory
    q0, qd0, _ = trajectory.sample(0.0)
    assert np.allclose(q0, [0.0, 0.0, -0.5, -1.3]) and np.allclose(qd0, 0.0)
    h = 1e-6
    for t in (0.7, 1.9, 5.3):
        _, qd, qdd = trajectory.sample(t)
        fast = trajectory.position_velocity(t)
        assert np.allclose(fast[0], trajectory.sample(t)[0]) and np.allclose(fast[1], qd)
        assert np.allclose((trajectory.sample(t + h)[0] - trajectory.sample(t - h)[0]) / (2 * h),
                           qd, atol=1e-6)
        assert np.allclose((trajectory.sample(t + h)[1] - trajectory.sample(t - h)[1]) / (2 * h),
                           qdd, atol=1e-5)


def test_yaml_scenario_with_waypoints(tmp_path):
    path = tmp_path / 'push.yaml'
    path.write_text(
        'name: push\n'
        'initial_position: [0.0, 0.0, -0.7, -0.9]\n'
        'trajectory: {type: waypoints, times: [1.0], positions: [[0.2, 0.0, -0.7, -0.9]]}\n'
        'force:\n'
        '  segments:\n'
        '    - {start: 0.1, end: 0.5, frame: base, kind: ramp, from: [0, 0, 0], to: [4, 0, 0]}\n')
    scenario = load_scenario(str(path), 4)
    assert scenario.name == 'push'
    assert np.allclose(scenario.trajectory.sample(0.5)[0][0], 0.1)
    assert np.allclose(scenario.force.at(0.3)[0], [2.0, 0.0, 0.0])
    with Simulator(SimConfig(scenario=str(path))) as sim:
        steps = sim.run(1200)
    assert np.allclose(steps[300].wrench[:3], [2.0, 0.0, 0.0], atol=0.02)
    assert abs(steps[-1].q_true[0] - 0.2) < 0.005


@pytest.mark.parametrize('bad', [
    {'initial_position': [0.0, 0.0]},
    {'initial_position': [0, 0, 0, 0], 'trajectory': {'type': 'spline'}},
    {'initial_position': [0, 0, 0, 0], 'force': {'segments': [{'start': 1, 'end': 0.5,
                                                               'kind': 'constant',
                                                               'value': [0, 0, 1]}]}},
    {'initial_position': [0, 0, 0, 0], 'force': {'segments': [{'start': 0, 'end': 1,
                                                               'kind': 'constant',
                                                               'frame': 'world',
                                                               'value': [0, 0, 1]}]}},
    {'initial_position': [0, 0, 0, 0], 'colour': 'red'},
])
def test_bad_scenarios_are_rejected(bad):
    with pytest.raises(ScenarioError):
        parse_scenario(bad, 4)


def test_unknown_scenario_name():
    with pytest.raises(ScenarioError, match='built-in'):
        load_scenario('no_such_scenario', 4)


@pytest.mark.parametrize('name', sorted(BUILTIN))
def test_builtin_yaml_round_trips(tmp_path, name):
    path = tmp_path / f'{name}.yaml'
    path.write_text(builtin_yaml(name))
    again, original = load_scenario(str(path), 4), load_scenario(name, 4)
    assert np.array_equal(again.initial_position, original.initial_position)
    for t in np.arange(0.0, 25.0, 0.05):
        assert np.allclose(np.concatenate(again.force.at(t)),
                           np.concatenate(original.force.at(t)))
        if original.trajectory is not None:
            assert np.allclose(again.trajectory.sample(t)[0], original.trajectory.sample(t)[0])


def test_a_force_segment_on_another_link():
    data = {'name': 'push', 'initial_position': [0.0, 0.0, -0.5, -1.3], 'force': {'segments': [
        {'start': 1.0, 'end': 1.5, 'link': 'link_3', 'point': [0, 0, 0.15], 'frame': 'tool',
         'kind': 'constant', 'value': [0, 5, 0]},
        {'start': 0.0, 'end': 2.0, 'kind': 'constant', 'value': [1, 0, 0]}]}}
    scenario = parse_scenario(data, 4)
    force = scenario.force
    assert force.links == ('link_3',)
    base, tool = force.at(1.2)          # the tool's force only
    assert base.tolist() == [1.0, 0.0, 0.0] and not tool.any()
    assert force.on_links(0.5) == []
    [(link, point, link_frame, value)] = force.on_links(1.2)
    assert link == 'link_3' and point.tolist() == [0.0, 0.0, 0.15] and link_frame
    assert value.tolist() == [0.0, 5.0, 0.0]


@pytest.mark.parametrize(('segment', 'reason'), [
    ({'link': '', 'kind': 'constant', 'value': [0, 0, 1]}, 'link must be a link name'),
    ({'point': [0, 0, 0.1], 'kind': 'constant', 'value': [0, 0, 1]}, 'point is for a force'),
    ({'link': 'link_3', 'point': [0, 0], 'kind': 'constant', 'value': [0, 0, 1]},
     "'point' must be 3 finite numbers"),
])
def test_bad_link_force_segments_are_refused(segment, reason):
    data = {'name': 'bad', 'initial_position': [0.0, 0.0, -0.5, -1.3],
            'force': {'segments': [{'start': 0.0, 'end': 1.0, **segment}]}}
    with pytest.raises(ScenarioError, match=reason):
        parse_scenario(data, 4)
