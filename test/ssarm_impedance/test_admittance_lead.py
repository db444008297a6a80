"""The force law's phase lead (admittance.rate_gain): the rate term, its gain check, its params."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssarm_impedance.admittance import (
    STABILITY_MARGIN,
    Admittance,
    AdmittanceGains,
    InnerLoop,
    TrackingCorrection,
    TrackingFilter,
    spectral_radius,
    validate_gains,
)
from ssarm_impedance.config import PARAMS, ImpedanceConfig, validate

DT = 0.001
KE = 5000.0
DE = 50.0      # the simulated table's damping [N s/m]
F_D = 2.0


def run_loop(gains: AdmittanceGains, steps: int, inner: InnerLoop,
             tracking: TrackingCorrection, damping: float = DE) -> np.ndarray:
    """The loop of closed_loop_matrix in the time domain, with the controller's own classes.

    Admittance.update and Admittance.lead on the force measured `inner.delay` samples ago (a
    spring with a damper under the servo's 2nd-order lag), the tracking correction of the last
    reference minus the position now. Returns the force (the surface 0.5 mm above the start:
    2.5 N at first, then the law's transient to F_d).
    """
    law = Admittance(gains)
    correction = TrackingFilter(tracking)
    z = w = 0.0
    surface = 2.5 / KE
    measured: list[float] = []
    previous = None
    forces = np.zeros(steps)
    for k in range(steps):
        measured.append(KE * (surface - z) - damping * w)
        fed = measured[max(k - inner.delay, 0)]
        reference = law.update(fed - F_D, DT) + law.lead(fed, DT)
        command = reference
        if previous is not None:
            command += correction.update(previous - z, DT)
        previous = reference
        w += DT * (inner.natural_frequency ** 2 * (command - z)
                   - 2.0 * inner.damping_ratio * inner.natural_frequency * w)
        z += DT * w
        forces[k] = measured[-1]
    return forces


def largest_accepted_rate_gain(inner: InnerLoop, tracking: TrackingCorrection,
                               damping: float = DE) -> float:
    """Bisect the rate gain at the edge of the check (the other gains the defaults')."""
    low, high = 0.0, 1e-4
    for _ in range(60):
        middle = 0.5 * (low + high)
        rho = spectral_radius(AdmittanceGains(damping=150.0, rate_gain=middle), DT, KE, inner,
                              tracking, damping)
        low, high = (middle, high) if rho < 1.0 else (low, middle)
    return low


def test_the_lead_starts_at_zero_and_is_the_gain_times_the_force_rate() -> None:
    law = Admittance(AdmittanceGains(rate_gain=2e-6))
    assert law.lead(1.7, DT) == 0.0   # bumpless: no rate before a second sample
    assert law.lead(1.8, DT) == pytest.approx(2e-6 * 0.1 / DT)
    assert law.lead(1.8, DT) == 0.0
    law.reset()
    assert law.lead(5.0, DT) == 0.0 and law.rate == 0.0
    # The low-pass of rate_time_constant: a step of the force rate reaches 1 - 1/e after it.
    filtered = Admittance(AdmittanceGains(rate_gain=1.0, rate_time_constant=0.01))
    filtered.lead(0.0, DT)
    rates = [filtered.lead((k + 1) * DT, DT) for k in range(10)]   # a rate of 1 N/s
    assert rates[0] == pytest.approx(DT / (0.01 + DT))
    assert rates[-1] == pytest.approx(1.0 - (0.01 / 0.011) ** 10)


def test_the_lead_differentiates_the_measurement_not_the_reference() -> None:
    # The controller passes the fed-back force: a ramp of F_d (desired_force_rate) or a held
    # error does not reach the lead, only the force's own motion does.
    law = Admittance(AdmittanceGains(rate_gain=1e-6))
    for _ in range(5):
        assert law.lead(2.0, DT) == 0.0


@pytest.mark.parametrize('inner', [InnerLoop(delay=1), InnerLoop(delay=2), InnerLoop(delay=10),
                                   InnerLoop(natural_frequency=60.0, damping_ratio=0.9,
                                             delay=10)])
def test_the_check_of_the_rate_gain_agrees_with_the_simulated_loop(inner) -> None:
    tracking = TrackingCorrection()
    edge = largest_accepted_rate_gain(inner, tracking)
    assert 1e-7 < edge < 1e-4
    below = run_loop(AdmittanceGains(damping=150.0, rate_gain=0.8 * edge), 6000, inner,
                     tracking)
    assert np.all(np.isfinite(below)) and np.abs(below[-1000:] - F_D).max() < 1e-3
    above = run_loop(AdmittanceGains(damping=150.0, rate_gain=1.25 * edge), 6000, inner,
                     tracking)
    late = np.abs(above[-500:] - F_D)
    assert not np.all(np.isfinite(late)) or late.max() > 1.0   # rings up: diverges


def test_the_rate_gain_is_bounded_by_the_servo_and_the_surface_damping() -> None:
    tracking = TrackingCorrection()
    default = largest_accepted_rate_gain(InnerLoop(delay=10), tracking)
    # The default lead (1.3e-6 m s/N) is inside the check with the simulated arm's servo; the
    # old servo model (60 rad/s) would accept twice as much, which rings in the simulator.
    assert 1.3e-6 < default < 1.8e-6
    slow = largest_accepted_rate_gain(InnerLoop(60.0, 0.9, 10), tracking)
    assert slow > 2.0 * default
    # Without the surface's damper the force rate is that of its spring only: the lead is far
    # less limited; a stiffer servo limits it more.
    assert largest_accepted_rate_gain(InnerLoop(delay=10), tracking, 0.0) > 2.0 * default
    assert largest_accepted_rate_gain(InnerLoop(150.0, 1.35, 10), tracking) < 0.5 * default
    reasons = validate_gains(AdmittanceGains(damping=150.0, rate_gain=2.0 * default), DT, KE,
                             InnerLoop(delay=10), tracking, DE)
    assert reasons and 'rate gain 3' in reasons[0]


def test_the_surface_damping_is_checked_as_a_bound() -> None:
    # The damper steadies the slow modes: gains stable only with it are refused (the surface
    # may have less), and gains whose lead is stable only without it are refused too.
    gains = AdmittanceGains(mass=2.0, damping=150.0, integral_gain=20.0)
    inner = InnerLoop(delay=1)
    assert spectral_radius(gains, DT, KE, inner, None, DE) < STABILITY_MARGIN
    assert spectral_radius(gains, DT, KE, inner, None, 0.0) > STABILITY_MARGIN
    assert validate_gains(gains, DT, KE, inner, None, DE) != []
    lead = AdmittanceGains(damping=150.0, rate_gain=3e-6)
    assert spectral_radius(lead, DT, KE, InnerLoop(delay=10), None, 0.0) < STABILITY_MARGIN
    assert validate_gains(lead, DT, KE, InnerLoop(delay=10), None, DE) != []
    assert 'environment_damping must be >= 0' in validate_gains(
        AdmittanceGains(), DT, KE, None, None, -1.0)[0]


def test_the_lead_is_the_sensor_s_and_off_for_an_estimate() -> None:
    ft = ImpedanceConfig(feedback='ft_sensor')
    assert ft.gains().rate_gain == PARAMS['admittance.rate_gain'].default > 0.0
    est = ImpedanceConfig(feedback='estimated')
    assert est.gains().rate_gain == 0.0   # the rate of an estimate is mostly its noise
    own = ImpedanceConfig(feedback='estimated', admittance_estimated_rate_gain=5e-7,
                          admittance_rate_time_constant=0.002)
    assert own.gains().rate_gain == 5e-7 and own.gains().rate_time_constant == 0.002
    assert validate(ft) == [] and validate(own) == []


@pytest.mark.parametrize('params, message', [
    ({'admittance.rate_gain': -1e-6}, 'admittance.rate_gain must be >= 0'),
    ({'admittance.rate_gain': math.inf}, 'admittance.rate_gain must be finite'),
    ({'feedback': 'ft_sensor', 'admittance.rate_gain': 1e-4}, 'unstable'),
    ({'admittance.rate_time_constant': -0.001}, 'rate_time_constant must be >= 0'),
    ({'admittance.estimated_rate_gain': -1e-6}, 'estimated_rate_gain must be >= 0'),
    ({'feedback': 'estimated', 'admittance.estimated_rate_gain': 1e-4}, 'unstable'),
    ({'feedback': 'ft_sensor', 'table.damping': 1000.0}, 'unstable'),   # lead, damped surface
])
def test_bad_lead_settings_are_rejected_with_a_reason(params, message) -> None:
    reasons = validate(ImpedanceConfig.from_params(params))
    assert any(message in r for r in reasons), reasons


def test_the_node_declares_the_lead_with_ranges_and_rejects_bad_values(ros_context) -> None:
    from rclpy.parameter import Parameter

    from ssarm_force_estimator.resources import default_urdf_path
    from ssarm_impedance.node import ImpedanceNode

    for name in ('admittance.rate_gain', 'admittance.estimated_rate_gain',
                 'admittance.rate_time_constant'):
        assert PARAMS[name].bounds is not None and not PARAMS[name].read_only
    node = ImpedanceNode(context=ros_context, parameter_overrides=[
        Parameter('urdf_path', value=str(default_urdf_path())),
        Parameter('feedback', value='ft_sensor')])
    try:
        described = node.describe_parameter('admittance.rate_gain')
        assert described.floating_point_range[0].to_value == PARAMS[
            'admittance.rate_gain'].bounds[1]
        negative = node.set_parameters([Parameter('admittance.rate_gain', value=-1e-6)])
        assert not negative[0].successful   # the descriptor's range
        unstable = node.set_parameters([Parameter('admittance.rate_gain', value=1e-4)])
        assert not unstable[0].successful and 'unstable' in unstable[0].reason
        ok = node.set_parameters([Parameter('admittance.rate_gain', value=1e-6)])
        assert ok[0].successful
        assert node.get_parameter('admittance.rate_gain').value == 1e-6
    finally:
        node.destroy_node()


def test_the_lead_restarts_after_a_watchdog_hold(model, arm) -> None:
    # While the wrench is stale the controller holds; the force moved meanwhile (here by
    # 0.5 N). Its difference over the gap is not a rate: the lead restarts on resuming, so the
    # height command does not jump by K_r x 0.5 N / 1 ms (0.65 mm) when the wrench is back.
    from ssarm_impedance.controller import ImpedanceController, Phase

    config = ImpedanceConfig(feedback='ft_sensor', wipe_start=(0.45, -0.03),
                             wipe_end=(0.45, 0.03), approach_height=0.01,
                             wipe_settle_time=0.2, lift_height=0.02)
    controller = ImpedanceController(model, config)
    frozen: float | None = None
    heights, phases = [], []
    for k in range(12000):
        t = k * DT
        out_phase = controller.phase
        if out_phase == Phase.WIPE and frozen is None and controller._clock > 0.0:
            frozen = t
        stale = frozen is not None and frozen <= t < frozen + 0.1
        force = arm.force() + (0.5 if frozen is not None and t >= frozen else 0.0)
        out = controller.step(t, arm.q, force, frozen if stale else t)
        arm.step(out.q, DT)
        heights.append(out.target[2])
        phases.append(out.phase)
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    assert Phase.HOLD in phases and phases[-1] == Phase.DONE
    resume = next(i for i in range(1, len(phases))
                  if phases[i - 1] == Phase.HOLD and phases[i] != Phase.HOLD)
    jump = abs(heights[resume] - heights[resume - 1])
    assert jump < 0.05e-3
