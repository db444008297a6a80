"""The tangential scrub (dither.*): its direction from the Jacobian, its offset, the task."""

from __future__ import annotations

from dataclasses import replace
import math

import numpy as np
import pytest

from ssarm_impedance.config import ImpedanceConfig, validate
from ssarm_impedance.controller import ImpedanceController, Phase
from ssarm_impedance.dither import Dither, DitherConfig, force_joints, scrub_direction

NORMAL = np.array([0.0, 0.0, 1.0])
DT = 0.001


def pose_at(model, point):
    """Joint values that put the tool at `point` (the controller's IK, converged)."""
    controller = ImpedanceController(model, ImpedanceConfig())
    q = np.array(ImpedanceConfig().ik_rest_pose)
    for _ in range(600):
        q = controller.ik.solve(q, np.array(point), iterations=1).q
    return q


def test_the_scrub_direction_moves_the_normal_force_joints_the_most(model) -> None:
    q = pose_at(model, (0.35, 0.0, 0.0))
    jacobian = model.jacobian(q)
    d, rate = scrub_direction(jacobian, NORMAL, share=0.3)
    assert abs(d @ NORMAL) < 1e-12 and np.linalg.norm(d) == pytest.approx(1.0)
    weight = force_joints(jacobian, NORMAL, 0.3)
    assert weight.max() == pytest.approx(1.0) and np.count_nonzero(weight) >= 1
    rates = np.linalg.pinv(jacobian[:3])

    def measure(direction):
        return float(np.sum((weight * (rates @ direction)) ** 2))
    best = measure(d)
    for angle in np.linspace(0.0, np.pi, 37):
        other = np.array([math.cos(angle), math.sin(angle), 0.0])
        assert measure(other) <= best + 1e-9
    assert rate == pytest.approx(np.min(np.abs(rates @ d)[weight > 0.0]))


def test_a_synthetic_jacobian_gives_the_direction_of_its_force_joint() -> None:
    # Columns: joint 1 moves x and z (carries the normal force), joint 2 only y, joint 3 z a
    # little (below force_share): the direction is x, joint 1's rate 2 rad/s per m/s.
    jacobian = np.array([[0.5, 0.0, 0.5], [0.0, 0.5, 0.0], [0.0, 0.0, 0.1]]).T
    d, rate = scrub_direction(jacobian, NORMAL, share=0.3)
    assert abs(d[0]) == pytest.approx(1.0) and rate == pytest.approx(2.0)


def test_the_offset_is_in_plane_sized_for_the_joint_rate_and_fades_to_zero(model) -> None:
    jacobian = model.jacobian(pose_at(model, (0.35, 0.0, 0.0)))
    config = DitherConfig(amplitude=0.01, frequency=2.0, joint_velocity=0.05, ramp_time=0.2)
    dither = Dither(config, NORMAL)
    offsets = np.array([dither.offset(True, DT, jacobian) for _ in range(2000)])
    assert np.max(np.abs(offsets @ NORMAL)) < 1e-15
    expected = config.joint_velocity / (2.0 * math.pi * config.frequency * dither.rate)
    assert dither.amplitude == pytest.approx(min(expected, config.amplitude))
    assert np.max(np.linalg.norm(offsets[-500:], axis=1)) == pytest.approx(dither.amplitude,
                                                                           rel=1e-3)
    assert np.linalg.norm(offsets[0]) < 1e-3 * dither.amplitude   # faded in
    tail = [dither.offset(False, DT, jacobian) for _ in range(300)]
    assert not dither.active and np.all(tail[-1] == 0.0)
    off = Dither(replace(config, amplitude=0.0), NORMAL)
    assert not off.enabled and np.all(off.offset(True, DT, jacobian) == 0.0)


def test_a_fixed_direction_is_projected_into_the_plane(model) -> None:
    jacobian = model.jacobian(pose_at(model, (0.35, 0.0, 0.0)))
    dither = Dither(DitherConfig(amplitude=0.002, direction=(0.0, 1.0, 1.0)), NORMAL)
    d = dither.direction(jacobian)
    assert d == pytest.approx([0.0, 1.0, 0.0])


@pytest.mark.parametrize('changes, words', [
    ({'dither_amplitude': -0.001}, 'dither.amplitude must be >= 0'),
    ({'dither_frequency': 0.0}, 'dither.frequency must be > 0'),
    ({'dither_joint_velocity': -1.0}, 'dither.joint_velocity must be >= 0'),
    ({'dither_ramp_time': -0.1}, 'dither.ramp_time must be >= 0'),
    ({'dither_force_share': 1.5}, 'dither.force_share must be within'),
    ({'dither_direction': (1.0, 0.0)}, 'dither.direction needs 3 values'),
    ({'dither_direction': (0.0, 0.0, 2.0)}, 'along the table normal'),
    ({'dither_amplitude': 0.02, 'dither_frequency': 10.0}, 'tool speed limit'),
])
def test_bad_dither_settings_are_rejected(model, changes, words) -> None:
    config = replace(ImpedanceConfig(), **changes)
    reasons = validate(config)
    assert any(words in r for r in reasons), reasons
    with pytest.raises(ValueError, match=words.split()[0]):
        ImpedanceController(model, config)


def test_bad_dither_values_from_params_are_rejected() -> None:
    with pytest.raises(ValueError, match=r'dither\.amplitude'):
        ImpedanceConfig.from_params({'dither.amplitude': 'big'})
    assert validate(ImpedanceConfig.from_params({'dither.amplitude': 0.003,
                                                 'dither.direction': [1.0, 0.0, 0.0]})) == []


def test_the_task_scrubs_in_contact_and_still_holds_the_force(model, arm) -> None:
    config = ImpedanceConfig(feedback='ft_sensor', wipe_start=(0.40, -0.02),
                             wipe_end=(0.40, 0.02), approach_height=0.01, wipe_settle_time=0.3,
                             lift_height=0.02, dither_amplitude=0.002, dither_frequency=2.0,
                             dither_ramp_time=0.2)
    controller = ImpedanceController(model, config)
    log = []
    for k in range(int(14.0 / DT)):
        out = controller.step(k * DT, arm.q, arm.force(), k * DT)
        arm.step(out.q, DT)
        log.append((k * DT, out.phase, arm.force(), out.target.copy(),
                    controller._scrub.copy()))
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    assert log[-1][1] == Phase.DONE
    t = np.array([e[0] for e in log])
    force = np.array([e[2] for e in log])
    scrub = np.array([e[4] for e in log])
    window = (t > controller.first_contact_time + 1.0) & (t < controller.lift_time - 0.2)
    assert np.max(np.linalg.norm(scrub[window], axis=1)) > 0.0019   # scrubbing in contact
    assert np.all(scrub[:, 2] == 0.0)                                 # never along the normal
    assert np.max(np.abs(force[window] - 2.0)) < 0.15
    moving = [e for e in log if e[1] == Phase.MOVE_TO_START]
    assert all(np.all(e[4] == 0.0) for e in moving)                   # not before the approach
    assert np.linalg.norm(scrub[-1]) == 0.0                           # faded out after the wipe
    lift = [e for e in log if e[1] == Phase.LIFT]
    assert lift[-1][3][:2] == pytest.approx(config.wipe_start, abs=1e-6)  # where it ended


def warnings_at_start(model, **changes):
    controller = ImpedanceController(model, replace(ImpedanceConfig(), **changes))
    out = controller.step(0.0, np.array([0.0, 0.0, -1.0471976, -2.0943951]), 0.0, 0.0)
    return [text for level, text in out.events if level == 'warn']


def test_a_wiping_line_that_leaves_the_normal_force_joint_still_is_reported(model) -> None:
    # The default line: the pitch joint that carries F_z barely moves along it (its in-plane
    # rate crosses zero near x = 0.46 m); a radial line at x 0.30-0.40 m moves it.
    q = pose_at(model, (0.45, 0.0, 0.0))
    rate, joint = slowest_force_joint_rate_along_y(model, q)
    assert rate * ImpedanceConfig().wipe_speed < ImpedanceConfig().wipe_slide_velocity
    warnings = warnings_at_start(model)
    assert len(warnings) == 1 and f'joint {joint + 1} carries the normal force' in warnings[0]
    assert warnings_at_start(model, wipe_start=(0.30, 0.0), wipe_end=(0.40, 0.0)) == []
    assert warnings_at_start(model, wipe_slide_velocity=0.0) == []
    assert warnings_at_start(model, feedback='ft_sensor') == []


def slowest_force_joint_rate_along_y(model, q):
    from ssarm_impedance.dither import slowest_force_joint
    return slowest_force_joint(model.jacobian(q), NORMAL, np.array([0.0, 1.0, 0.0]), 0.3)
