"""The wiping controller when JointStates are lost: steps of several control periods.

In real time over a network (README, "Two machines") the controller does not see every
JointState: best-effort samples are lost, and a starved controller's queue overflows. Its step
is then the stamp difference, 2 ms, 5 ms, ... The admittance's explicit damper is stable only
below 2 M / B per step (1.7 ms with estimated_damping 1200): the controller sub-steps it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ssarm_impedance.admittance import Admittance
from ssarm_impedance.config import ImpedanceConfig
from ssarm_impedance.controller import ImpedanceController, Phase

DT = 0.001
ESTIMATED = ImpedanceConfig(feedback='estimated', wipe_start=(0.45, -0.03),
                            wipe_end=(0.45, 0.03), approach_height=0.01, wipe_settle_time=0.2,
                            lift_height=0.02)


def run_every(model, arm, every: int, config: ImpedanceConfig = ESTIMATED,
              seconds: float = 14.0, noise: float = 0.05):
    """The arm steps every DT; the controller sees every `every`-th sample (the rest are lost).

    The force it reads is the table's plus white noise of `noise` N (an estimate's). Returns
    the phases in order and (t, true force, phase) of every step.
    """
    controller = ImpedanceController(model, config)
    rng = np.random.default_rng(3)
    command = arm.q.copy()
    log = []
    for k in range(int(seconds / DT)):
        t = k * DT
        if k % every == 0:
            force = arm.force() + noise * rng.standard_normal()
            out = controller.step(t, arm.q, force, t)
            command = out.q
            if out.phase in (Phase.DONE, Phase.ERROR):
                log.append((t, arm.force(), out.phase))
                break
        arm.step(command, DT)   # the servo holds the last command between answers
        log.append((t, arm.force(), controller.phase))
    order = []
    for _, _, phase in log:
        if not order or order[-1] != phase:
            order.append(phase)
    return order, log


@pytest.mark.parametrize('every', [2, 5])
def test_lost_joint_states_do_not_destabilise_the_force_law(model, arm, every) -> None:
    order, log = run_every(model, arm, every)
    assert order[-1] == Phase.DONE, order
    assert Phase.RETRACT not in order
    force = np.array([f for _, f, _ in log])
    wiping = np.array([phase == Phase.WIPE for _, _, phase in log])
    assert wiping.sum() > 1000
    assert force.max() < 3.0 * ESTIMATED.desired_force
    assert np.max(np.abs(force[wiping] - ESTIMATED.desired_force)) < 1.0


def test_the_explicit_damper_alone_diverges_at_twice_the_period() -> None:
    """Why the controller sub-steps: one 2 ms step per update amplifies the rate by -1.4."""
    gains = ESTIMATED.gains()
    assert gains.damping * 2 * DT / gains.mass > 2.0   # the premise: B dt / M > 2 at 2 ms
    law = Admittance(gains)
    rng = np.random.default_rng(0)
    offsets = [law.update(0.05 * rng.standard_normal(), 2 * DT) for _ in range(200)]
    assert max(map(abs, offsets)) == pytest.approx(gains.max_offset)   # ran into its limit


def test_the_force_law_is_unchanged_at_the_control_period(model, arm) -> None:
    """Sub-stepping changes nothing when every JointState comes (one step of dt each)."""
    controller = ImpedanceController(model, replace(ESTIMATED, wipe_settle_time=0.5))
    law = Admittance(ESTIMATED.gains())
    for error, dt in ((0.3, DT), (-0.2, DT), (0.1, 0.0), (0.05, DT)):
        controller.admittance.reset()
        law.reset()
        assert controller._admittance_offset(error, dt) == law.update(error, dt)
