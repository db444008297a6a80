"""The tracking correction's integral part: a servo offset that drifts along the stroke."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ssarm_impedance.admittance import (
    AdmittanceGains,
    InnerLoop,
    TrackingCorrection,
    TrackingFilter,
    spectral_radius,
    validate_gains,
)
from ssarm_impedance.config import ImpedanceConfig, validate
from ssarm_impedance.controller import ImpedanceController, Phase

from .conftest import SpringTableArm

DT = 0.001
KE = 5000.0


def test_the_integral_waits_for_its_start_then_holds_the_error_bumplessly() -> None:
    correction = TrackingFilter(TrackingCorrection(gain=0.0, integral_time=0.1))
    for _ in range(100):   # not started (approach, contact settle): no integral
        assert correction.update(0.004, DT) == 0.0
    correction.start_integral()
    assert correction.update(0.004, DT) == 0.0   # the error now is what it holds: no jump
    assert correction.update(0.005, DT) == pytest.approx(DT / 0.1 * 0.001)
    for _ in range(999):
        last = correction.update(0.005, DT)
    assert last == pytest.approx(0.01 * 0.001 * 1000)   # 1 mm for 1 s at 1 mm / 0.1 s
    correction.reset()
    assert correction.update(0.02, DT) == 0.0 and not correction.integrating
    # integral_time 0: the plain high-passed correction, as before
    plain = TrackingFilter(TrackingCorrection())
    plain.start_integral()
    plain.update(0.0, DT)
    assert plain.update(0.001, DT) == pytest.approx(0.5 * 0.001 * (1.0 - DT / 0.5))


def test_the_stability_check_includes_the_integral_with_and_without_it() -> None:
    gains, inner = AdmittanceGains(damping=1500.0), InnerLoop(delay=10)
    plain = TrackingCorrection()
    with_it = replace(plain, integral_time=0.1)
    assert spectral_radius(gains, DT, KE, inner, with_it) != spectral_radius(gains, DT, KE,
                                                                              inner, plain)
    assert validate_gains(gains, DT, KE, inner, with_it) == []
    # an integral faster than the servo (1 ms against 88 rad/s) is refused
    reasons = validate_gains(gains, DT, KE, inner, replace(plain, integral_time=0.001))
    assert reasons and 'integral time 0.001' in reasons[0]
    assert 'tracking.integral_time must be >= 0' in validate_gains(
        gains, DT, KE, inner, replace(plain, integral_time=-1.0))[0]


def test_the_estimated_feedback_has_its_own_integral_time() -> None:
    ft = ImpedanceConfig(feedback='ft_sensor')
    estimated = ImpedanceConfig(feedback='estimated')
    assert ft.tracking().integral_time == 0.0   # the F/T sensor's loop unchanged by default
    assert estimated.tracking().integral_time == estimated.tracking_estimated_integral_time > 0
    fallback = replace(estimated, tracking_estimated_integral_time=0.0,
                       tracking_integral_time=0.3)
    assert fallback.tracking().integral_time == 0.3
    assert validate(replace(estimated, tracking_estimated_integral_time=0.001))
    assert validate(estimated) == []


class DriftingSagArm:
    """The kinematic arm whose tool hangs below its command by an offset that grows along +y.

    As the simulator's backlashed arm does (case C): the sag changes with the pose along the
    stroke, here by `slope` metres of height per metre of y.
    """

    def __init__(self, arm: SpringTableArm, slope: float) -> None:
        self.arm, self.slope = arm, slope
        self.y0 = float(arm.position()[1])
        self.servo = arm.q.copy()

    @property
    def q(self) -> np.ndarray:
        # the encoders see the tool where it is: the sagged pose (joint 3 rotated down)
        return self.arm.q

    def force(self) -> float:
        return self.arm.force()

    def step(self, command, dt: float = DT) -> None:
        self.servo = self.servo + (np.asarray(command) - self.servo) * (dt / self.arm.tau)
        sag = self.slope * (float(self.arm.model.fk(self.servo)[1, 3]) - self.y0)
        q = self.servo.copy()
        # lower the tool by `sag` along z through joint 3 (first-order: dz = J[2, 2] dq3)
        jacobian = self.arm.model.jacobian(self.servo)
        q[2] -= sag / jacobian[2, 2]
        self.arm.q = q


def wipe_force(model, config: ImpedanceConfig, slope: float) -> tuple[np.ndarray, object]:
    arm = DriftingSagArm(SpringTableArm(model), slope)
    controller = ImpedanceController(model, config)
    forces, integrating = [], []
    for k in range(int(14.0 / DT)):
        t = k * DT
        out = controller.step(t, arm.q, arm.force(), t)
        arm.step(out.q, DT)
        if out.phase == Phase.WIPE:
            forces.append(arm.force())
        integrating.append((out.phase, controller.tracking.integrating))
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    assert out.phase == Phase.DONE
    return np.array(forces), integrating


def test_the_integral_holds_the_force_while_the_sag_drifts_along_the_stroke(model) -> None:
    # The slow law of an estimated force (estimated_damping) follows a sag that drifts by
    # 1 mm per 0.1 m of stroke (0.5 mm/s at 5 cm/s) with an error of B x rate (0.75 N at B
    # 1500); the integral takes the drift into the command instead.
    config = ImpedanceConfig(feedback='estimated', wipe_start=(0.45, -0.05),
                             wipe_end=(0.45, 0.05), approach_height=0.01,
                             wipe_settle_time=0.3, lift_height=0.02,
                             approach_contact_after_tare=False)
    without, _ = wipe_force(model, replace(config, tracking_estimated_integral_time=0.0), 0.01)
    with_it, integrating = wipe_force(model, config, 0.01)
    steady = slice(len(without) // 4, len(without) // 2)   # the middle of the first stroke
    assert np.abs(without[steady] - 2.0).mean() > 0.3
    assert np.abs(with_it[steady] - 2.0).mean() < 0.2 * np.abs(without[steady] - 2.0).mean()
    # it runs from the first stroke on only (not in the contact's settle)
    assert not any(on for phase, on in integrating if phase == Phase.CONTACT)
    assert any(on for phase, on in integrating if phase == Phase.WIPE)
