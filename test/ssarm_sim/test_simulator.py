"""Physics tests of the ROS-free simulator core."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_sim.scenario import parse_scenario
from ssarm_sim.simulator import SimConfig, SimStep, Simulator

QUIET = {'jts_noise_std': 0.0, 'jts_resolution': 0.0, 'velocity_noise_std': 0.0,
         'encoder_resolution': 0.0}


def arrays(steps: list[SimStep], name: str) -> np.ndarray:
    return np.array([getattr(s, name) for s in steps])


def hold_scenario(pose, segments=(), table=False):
    data = {'name': 'hold', 'initial_position': list(pose), 'table': table,
            'force': {'segments': list(segments)}}
    return parse_scenario(data, 4)


def test_interface():
    with Simulator(SimConfig(scenario='paper')) as sim:
        assert sim.joint_names == ('joint_1', 'joint_2', 'joint_3', 'joint_4')
        assert sim.dt == pytest.approx(0.001)
        assert sim.t == 0.0
        first = sim.step()
        assert first.t == 0.0 and sim.t == pytest.approx(0.001)
        for value in (first.q, first.qd, first.effort):
            assert value.shape == (4,) and np.all(np.isfinite(value))
        assert first.wrench.shape == (6,) and first.tool_position.shape == (3,)
        assert np.allclose(first.wrench, 0.0)  # the paper profile starts with 0.5 s of no force
        assert first.in_contact is False
        sim.reset()
        assert sim.t == 0.0


def test_effort_is_true_inverse_dynamics_without_disturbance():
    """JTS = true model's RNEA of the measured motion (within the noise), not the nominal's."""
    config = SimConfig(scenario='free')
    with Simulator(config) as sim:
        steps = sim.run(1500)
        q, qd = arrays(steps, 'q_true'), arrays(steps, 'qd_true')
        # Sample k reads the torque of the step that led to it: the backward difference.
        qdd = (qd[1:] - qd[:-1]) / sim.dt
        true = sim.true_model.rnea(q[:-1], qd[:-1], qdd)
        nominal = sim.model.rnea(q[:-1], qd[:-1], qdd)
    exact = arrays(steps, 'effort_true')[1:]
    assert np.max(np.abs(exact - true)) < 1e-9
    residual = arrays(steps, 'effort')[1:] - true
    assert np.all(np.abs(residual.mean(axis=0)) < 0.01)
    assert np.allclose(residual.std(axis=0), 0.05, rtol=0.15)  # jts_noise_std
    assert np.max(np.abs(residual)) < 6 * 0.05 + 0.005
    # The model mismatch is visible: the nominal model is off by far more than the noise.
    assert np.max(np.abs(exact - nominal)) > 0.3


def test_static_force_changes_effort_by_jacobian_transpose():
    force = np.array([3.0, -4.0, 6.0])
    pose = [0.3, 0.2, -0.8, -0.8]
    segments = [{'start': 0.4, 'end': 10.0, 'frame': 'base', 'kind': 'constant',
                 'value': force.tolist()}]
    with Simulator(SimConfig.from_dict(QUIET), hold_scenario(pose, segments)) as sim:
        steps = sim.run(900)
        jac = sim.true_model.jacobian(steps[-1].q_true)[:3]
        gravity = sim.true_model.gravity_torques
        before, after = steps[300], steps[-1]
    assert np.allclose(before.wrench, 0.0)
    assert np.allclose(after.wrench, [*force, 0.0, 0.0, 0.0])
    assert np.max(np.abs(after.qd_true)) < 1e-3  # settled
    change = after.effort - before.effort
    assert np.allclose(change, -jac.T @ force, atol=0.1)
    # Exactly, with the gravity change of the servo's small deflection:
    expected = -jac.T @ force + gravity(after.q_true) - gravity(before.q_true)
    assert np.allclose(change, expected, atol=2e-3)


def test_force_on_a_link_changes_effort_by_that_point_s_jacobian_not_the_wrench():
    # 5 N on the forearm (link_3), 15 cm along it, in its own frame: the joints up to it feel
    # J_c^T F, joint_4 nothing; the F/T sensor at the tool (the wrench) sees nothing.
    from ssarm_force_estimator.model import RobotModel
    from ssarm_force_estimator.resources import default_urdf_path

    force, point = np.array([0.0, 5.0, -2.0]), np.array([0.0, 0.0, 0.15])
    pose = [0.3, 0.2, -0.8, -0.8]
    segments = [{'start': 0.4, 'end': 10.0, 'link': 'link_3', 'point': point.tolist(),
                 'frame': 'tool', 'kind': 'constant', 'value': force.tolist()}]
    with Simulator(SimConfig.from_dict(QUIET), hold_scenario(pose, segments)) as sim:
        steps = sim.run(900)
        gravity = sim.true_model.gravity_torques
        before, after = steps[300], steps[-1]
    forearm = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'link_3')
    q3 = after.q_true[:3]
    pose3 = forearm.fk(q3)
    jac = forearm.jacobian(q3)
    lever = pose3[:3, :3] @ point
    linear = jac[:3] - np.cross(lever, jac[3:].T).T      # v_c = v_o + w x lever
    world_force = pose3[:3, :3] @ force
    expected = np.zeros(4)
    expected[:3] = -linear.T @ world_force
    expected += gravity(after.q_true) - gravity(before.q_true)
    assert np.allclose(after.wrench, 0.0) and np.allclose(before.wrench, 0.0)
    assert np.max(np.abs(after.qd_true)) < 1e-3
    change = after.effort - before.effort
    assert np.abs(expected[:3]).max() > 0.5
    assert np.allclose(change, expected, atol=5e-3)


def test_force_on_an_unknown_link_is_refused():
    segments = [{'start': 0.0, 'end': 1.0, 'link': 'link_9', 'kind': 'constant',
                 'value': [0.0, 0.0, 1.0]}]
    with pytest.raises(ValueError, match="unknown links \\['link_9'\\]"):
        Simulator(SimConfig.from_dict(QUIET), hold_scenario([0.3, 0.2, -0.8, -0.8], segments))


def test_tool_frame_force_rotates_with_the_tool():
    pose = [0.3, 0.2, -0.8, -0.8]
    segments = [{'start': 0.0, 'end': 1.0, 'frame': 'tool', 'kind': 'constant',
                 'value': [0.0, 0.0, -5.0]}]
    with Simulator(SimConfig.from_dict(QUIET), hold_scenario(pose, segments)) as sim:
        steps = sim.run(5)
        step = steps[-1]   # reads the force of the step before, applied at that step's pose
        rotation = sim.true_model.fk(steps[-2].q_true)[:3, :3]
    assert np.allclose(step.wrench[:3], rotation @ [0.0, 0.0, -5.0], atol=1e-6)
    assert np.allclose(step.wrench[3:], 0.0)


def test_paper_scenario_tracks_and_stays_below_10_newtons():
    config = SimConfig.from_yaml(overrides={'disturbance_std': 0.27})
    with Simulator(config) as sim:
        steps = sim.run(4000)
    error = arrays(steps, 'q_true') - arrays(steps, 'setpoint')
    assert np.max(np.abs(error)) < 0.01  # rad
    forces = np.linalg.norm(arrays(steps, 'wrench')[:, :3], axis=1)
    assert np.all(forces[:500] == 0.0) and 5.0 < forces.max() <= 10.5


def test_same_seed_same_run_and_reset_repeats():
    config = SimConfig.from_dict({'disturbance_std': 0.27, 'friction': True, 'seed': 7})
    with Simulator(config) as a, Simulator(config) as b:  # two clients in one process
        run_a = [a.step() for _ in range(300)]
        run_b = [b.step() for _ in range(300)]
        a.reset()
        again = a.run(300)
    for name in ('q', 'qd', 'effort', 'wrench'):
        assert np.array_equal(arrays(run_a, name), arrays(run_b, name))
        assert np.array_equal(arrays(run_a, name), arrays(again, name))
    with Simulator(SimConfig.from_dict({'disturbance_std': 0.27, 'seed': 8})) as c:
        other = c.run(300)
    assert not np.array_equal(arrays(run_a, 'effort'), arrays(other, 'effort'))


def test_lugre_sticks_below_breakaway_and_slides_above():
    """No servo, no gravity: a tool force below the stiction torque does not move joint 1."""
    pose = [0.0, 0.0, -1.2, -0.4]
    base = {**QUIET, 'gravity': 0.0, 'kp': 0.0, 'kd': 0.0, 'friction': True,
            'gravity_feedforward': False}
    results = {}
    for magnitude in (2.0, 6.0):  # lever ~0.85 m: 1.7 N m < 2.25 N m stiction < 5.1 N m
        segments = [{'start': 0.0, 'end': 5.0, 'frame': 'base', 'kind': 'constant',
                     'value': [0.0, magnitude, 0.0]}]
        with Simulator(SimConfig.from_dict(base), hold_scenario(pose, segments)) as sim:
            steps = sim.run(1000)
            lever = abs(sim.true_model.jacobian(np.array(pose))[1, 0])
        results[magnitude] = arrays(steps, 'q_true')[:, 0] - pose[0], lever
    moved_small, lever = results[2.0]
    assert 2.0 * lever < 2.25 < 6.0 * lever
    assert np.all(np.isfinite(moved_small)) and np.max(np.abs(moved_small)) < 1e-4
    moved_large, _ = results[6.0]
    assert np.max(np.abs(moved_large)) > 0.05


def test_backlash_transmits_no_torque_inside_the_dead_band():
    pose = np.array([0.2, 0.1, -0.8, -0.6])
    config = SimConfig.from_dict({**QUIET, 'gravity': 0.0, 'backlash': True})
    with Simulator(config, hold_scenario(pose)) as sim:
        inside = sim.run(400, command=pose + 0.03)  # motor moves 0.03 rad < alpha = 0.05 rad
        assert np.allclose(sim.motor_position, pose + 0.03, atol=1e-3)
        outside = sim.run(400, command=pose + 0.15)
    assert np.array_equal(arrays(inside, 'effort_true'), np.zeros((400, 4)))
    assert np.allclose(arrays(inside, 'q_true'), pose, atol=1e-12)  # the link never moved
    assert np.max(np.abs(arrays(outside, 'effort_true'))) > 1.0
    # The link was pushed along and stays within the dead band of the motor.
    assert np.all(outside[-1].q_true - pose > 0.05)
    assert np.all(np.abs(outside[-1].q_true - sim.motor_position) < 0.05 + 2e-3)


@pytest.mark.parametrize('case', ['b', 'c', 'd'])
def test_disturbance_cases_are_stable_at_1_ms(case):
    config = SimConfig.from_dict({
        'disturbance_std': 0.27, 'friction': case in 'bd', 'backlash': case in 'cd'})
    with Simulator(config) as sim:
        steps = sim.run(3000)
    q, effort = arrays(steps, 'q_true'), arrays(steps, 'effort')
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(effort))
    error = q - arrays(steps, 'setpoint')
    bound = 0.01 if case == 'b' else 0.05 + 0.02  # backlash: the link lags by up to alpha
    assert np.max(np.abs(error)) < bound
    assert np.max(np.abs(arrays(steps, 'qd_true'))) < 3.0


def test_table_contact_pushes_back_with_stiffness_and_friction():
    config = SimConfig.from_dict(QUIET)
    with Simulator(config, hold_scenario(
            [0.0, 0.0, -1.0471976, -2.0943951], table=True)) as sim:
        start = sim.step()
        assert not start.in_contact and start.tool_position[2] > 0.05
        # Push down: bend joint 3 forward; the setpoint is ~1 cm below the table top.
        steps = sim.run(800, command=np.array([0.0, 0.0, -1.3, -1.85]))
        end = steps[-1]
        assert end.in_contact
        depth = -sim.table.top_height(end.tool_position)
        assert end.wrench[2] == pytest.approx(5000.0 * depth, rel=0.02)
        # Equilibrium: effort = G(q) - J^T F.
        jac = sim.true_model.jacobian(end.q_true)[:3]
        expected = sim.true_model.gravity_torques(end.q_true) - jac.T @ end.wrench[:3]
        assert np.allclose(end.effort, expected, atol=0.05)
        # Slide sideways (joint 1): friction opposes the tool's velocity.
        sliding = sim.run(300, command=np.array([0.3, 0.0, -1.3, -1.85]))
    moving = [s for s in sliding if s.in_contact and s.wrench[2] > 1.0]
    assert moving
    for s in moving[50:]:
        tangential = s.wrench[:2]
        mu_n = 0.3 * s.wrench[2]
        assert np.linalg.norm(tangential) <= mu_n + 1e-9
    assert any(np.linalg.norm(s.wrench[:2]) > 0.5 * 0.3 * s.wrench[2] for s in moving)


def test_bad_command_raises_and_limits_clamp():
    with Simulator(SimConfig(scenario='wiping')) as sim:
        with pytest.raises(ValueError):
            sim.step(np.array([0.0, 0.0, np.nan, 0.0]))
        with pytest.raises(ValueError):
            sim.step(np.zeros(3))
        step = sim.step(np.array([10.0, 0.0, -1.0, -2.0]))
        assert step.setpoint[0] == pytest.approx(sim.upper[0])
