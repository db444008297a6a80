"""Damped-least-squares position IK: accuracy, null-space task, joint limits, singularities."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_impedance.ik import IkConfig, PositionIK, validate_ik_config

START = np.array([0.0, 0.0, -1.0471976, -2.0943951])
REST = (0.0, 0.0, -1.2, -1.9)


def converge(ik: PositionIK, q: np.ndarray, target: np.ndarray, cycles: int = 300):
    result = None
    for _ in range(cycles):
        result = ik.solve(q, target)
        q = result.q
    return result


@pytest.mark.parametrize('target, max_tilt', [
    ([0.45, -0.1, 0.0], 5.0), ([0.45, 0.1, 0.0], 5.0), ([0.45, 0.0, 0.03], 5.0),
    # Off the circle r = 0.462 m where the arm can point straight down at z = 0 (4 joints
    # cannot hold 3 position and 2 pointing constraints): the null space only minimises tilt.
    ([0.40, 0.05, -0.0004], 10.0),
])
def test_reaches_points_of_the_wiping_task_with_the_tool_pointing_down(model, target,
                                                                      max_tilt) -> None:
    ik = PositionIK(model, IkConfig(rest_pose=REST))
    result = converge(ik, START, np.array(target))
    assert result.error < 1e-6
    assert np.linalg.norm(model.fk(result.q)[:3, 3] - target) < 1e-6
    assert np.degrees(ik.tilt(result.q)) < max_tilt
    assert np.all(result.q >= model.lower + 0.05 - 1e-12)
    assert np.all(result.q <= model.upper - 0.05 + 1e-12)


def test_the_null_space_task_straightens_the_tool_without_moving_it(model) -> None:
    target = np.array([0.45, 0.0, 0.0])
    # A tilted solution: position only (no null-space task) from a twisted seed.
    position_only = PositionIK(model, IkConfig(nullspace_gain=0.0))
    tilted = converge(position_only, np.array([0.0, 0.8, -1.0, -2.0]), target).q
    ik = PositionIK(model, IkConfig(rest_pose=REST))
    result = converge(ik, tilted, target, cycles=2000)
    assert np.degrees(ik.tilt(tilted)) > 10.0
    assert np.degrees(ik.tilt(result.q)) < 3.0
    assert np.linalg.norm(model.fk(result.q)[:3, 3] - target) < 1e-6


def test_unreachable_targets_keep_the_joints_within_limits(model) -> None:
    ik = PositionIK(model, IkConfig())
    result = converge(ik, START, np.array([2.0, 0.0, 0.0]))
    assert np.all(np.isfinite(result.q))
    assert result.error > 0.5
    assert np.all(result.q >= model.lower) and np.all(result.q <= model.upper)


def test_a_singular_seed_gives_a_finite_bounded_step(model) -> None:
    ik = PositionIK(model, IkConfig(max_joint_step=0.01, max_iterations=1))
    result = ik.solve(np.zeros(4), np.array([0.45, 0.0, 0.0]))
    assert np.all(np.isfinite(result.q))
    assert np.max(np.abs(result.q)) <= 0.01 + 1e-12
    assert result.limited


@pytest.mark.parametrize('change, reason', [
    ({'damping': 0.0}, 'ik.damping'),
    ({'nullspace_gain': -1.0}, 'ik.nullspace_gain'),
    ({'rest_pose': (0.0, 0.0, 0.0)}, 'ik.rest_pose'),
    ({'rest_pose': (0.0, 0.0, 0.0, 9.0)}, 'outside the joint limits'),
    ({'pointing': (0.0, 0.0, 0.0)}, 'ik.pointing'),
    ({'max_iterations': 0}, 'ik.max_iterations'),
    ({'limit_margin': 2.5}, 'no joint range'),
])
def test_invalid_ik_settings_are_rejected(model, change, reason) -> None:
    reasons = validate_ik_config(IkConfig(**change), model)
    assert any(reason in r for r in reasons), reasons
    with pytest.raises(ValueError, match=reason.split(' ')[0]):
        PositionIK(model, IkConfig(**change))
