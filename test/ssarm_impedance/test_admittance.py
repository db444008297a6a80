"""Admittance law and eq. 41 on a simulated 1-D spring environment behind a lagging servo."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_impedance.admittance import (
    Admittance,
    AdmittanceGains,
    InnerLoop,
    TrackingCorrection,
    TrackingFilter,
    paper_offset,
    spectral_radius,
    validate_gains,
)

DT = 0.001
KE = 5000.0
F_D = 2.0


def run_loop(gains: AdmittanceGains, steps: int, stiffness: float = KE,
             inner: InnerLoop | None = None, surface: float = 0.0,
             on_step=None) -> tuple[np.ndarray, np.ndarray, Admittance]:
    """Close the admittance around a servo (2nd-order lag) pressing on a spring at `surface`.

    The commanded position is surface + x (x: admittance offset along the outward normal); the
    force is k_e times the penetration of the servo's actual position. Returns force, offset.
    """
    inner = inner or InnerLoop()
    law = Admittance(gains)
    z = w = 0.0
    forces, offsets = np.zeros(steps), np.zeros(steps)
    force = 0.0
    wn, zeta = inner.natural_frequency, inner.damping_ratio
    for k in range(steps):
        if on_step is not None:
            on_step(k, law)
        x = law.update(force - F_D, DT)
        w += DT * (wn * wn * (x - z) - 2.0 * zeta * wn * w)
        z += DT * w
        force = max(0.0, stiffness * (surface - z))
        forces[k], offsets[k] = force, x
    return forces, offsets, law


def test_default_gains_reach_the_desired_force_without_steady_state_error() -> None:
    forces, _, _ = run_loop(AdmittanceGains(), 4000)
    assert abs(forces[-1] - F_D) < 1e-3
    assert np.all(np.isfinite(forces))


def test_without_integral_action_a_stiffness_leaves_a_force_error() -> None:
    gains = AdmittanceGains(integral_gain=0.0, stiffness=1000.0)
    forces, _, _ = run_loop(gains, 6000, surface=0.001)  # reference 1 mm above the surface
    # Static balance: F - F_d = K x with x = -F/k_e - (surface): a clear error remains.
    assert abs(forces[-1] - F_D) > 0.05
    with_integral, _, _ = run_loop(AdmittanceGains(stiffness=1000.0, integral_gain=10.0),
                                   6000, surface=0.001)
    assert abs(with_integral[-1] - F_D) < 1e-2


@pytest.mark.parametrize('gains, accepted', [
    (AdmittanceGains(), True),
    (AdmittanceGains(mass=2.0, damping=250.0, stiffness=0.0, integral_gain=40.0), False),
    (AdmittanceGains(mass=1e-4, damping=1.0), False),
])
def test_the_stability_check_agrees_with_the_simulated_loop(gains, accepted) -> None:
    assert (validate_gains(gains, DT, KE) == []) is accepted
    forces, _, _ = run_loop(gains, 8000)
    settled = np.abs(forces[-1000:] - F_D).max()
    if accepted:
        assert settled < 0.01
    else:
        assert settled > 0.1  # oscillates or diverges, as the spectral radius says


@pytest.mark.parametrize('change, reason', [
    ({'mass': 0.0}, 'mass must be > 0'),
    ({'damping': -1.0}, 'damping must be > 0'),
    ({'stiffness': -5.0}, 'stiffness must be >= 0'),
    ({'integral_gain': float('nan')}, 'integral_gain must be finite'),
    ({'max_offset': 0.0}, 'max_offset must be > 0'),
])
def test_invalid_gains_are_rejected_with_a_reason(change, reason) -> None:
    gains = AdmittanceGains(**{**AdmittanceGains().__dict__, **change})
    reasons = validate_gains(gains, DT, KE)
    assert any(reason in r for r in reasons), reasons


def test_a_longer_feedback_delay_is_taken_into_account() -> None:
    gains = AdmittanceGains(mass=1.0, damping=200.0, stiffness=100.0, integral_gain=10.0)
    assert spectral_radius(gains, DT, KE, InnerLoop(delay=1)) < 1.0
    assert spectral_radius(gains, DT, KE, InnerLoop(delay=30)) > 1.0
    assert validate_gains(gains, DT, KE, InnerLoop(delay=30)) != []


def test_online_gain_change_is_bumpless() -> None:
    new = AdmittanceGains(mass=1.0, damping=600.0, stiffness=2000.0, integral_gain=3.0)
    offsets_before: list[float] = []

    def retune(k: int, law: Admittance) -> None:
        if k == 3000:
            offsets_before.append(law.x)
            law.set_gains(new)

    forces, offsets, _ = run_loop(AdmittanceGains(), 3500, on_step=retune)
    # A change of K by 1900 N/m at x ~ -0.4 mm would otherwise move the equilibrium by ~0.8 N.
    assert np.max(np.abs(np.diff(offsets[2990:3100]))) < 1e-7
    assert np.max(np.abs(forces[3000:] - F_D)) < 1e-3


def test_the_offset_is_limited_and_the_integral_does_not_wind_up() -> None:
    gains = AdmittanceGains(max_offset=0.005)
    law = Admittance(gains)
    for _ in range(5000):  # no contact at all: the law keeps asking to go deeper
        law.update(0.0 - F_D, DT)
    assert law.x == pytest.approx(-0.005)
    wound = law.u_i
    for _ in range(1000):
        law.update(0.0 - F_D, DT)
    assert law.u_i == wound


def test_eq_41_as_printed_has_no_memory_and_settles_on_half_the_force() -> None:
    assert paper_offset(F_D, F_D, KE) == 0.0
    assert paper_offset(0.0, F_D, KE) == pytest.approx(-F_D / KE)
    # Ideal inner loop: x_{k+1} = -(F_d - F_k)/k_e with F_k = -k_e x_k: loop gain -1.
    x, history = 0.0, []
    for _ in range(6):
        force = max(0.0, -KE * x)
        x = paper_offset(force, F_D, KE)
        history.append(-KE * x)
    assert history[::2] == pytest.approx([F_D] * 3) and history[1::2] == pytest.approx([0.0] * 3)
    # Behind a lagging servo it converges, to about F_d / 2 (no integral, no x_e knowledge).
    inner = InnerLoop()
    z = w = 0.0
    force = 0.0
    for _ in range(3000):
        x = paper_offset(force, F_D, KE)
        w += DT * (inner.natural_frequency ** 2 * (x - z)
                   - 2 * inner.damping_ratio * inner.natural_frequency * w)
        z += DT * w
        force = max(0.0, -KE * z)
    assert force == pytest.approx(F_D / 2, rel=0.02)


def run_sticky_loop(gains: AdmittanceGains, steps: int, band: float = 5e-5,
                    tracking: TrackingCorrection | None = None,
                    inner: InnerLoop | None = None) -> np.ndarray:
    """Run the loop of run_loop with a sticking joint between the servo and the tool.

    The tool moves only once the servo's position is more than `band` away from it (stiction
    over the servo's stiffness: a play), as a joint held by friction does. Returns the force.

    With a tracking correction the command is x + correction(last x - tool position), as in the
    controller.
    """
    inner = inner or InnerLoop()
    law = Admittance(gains)
    correction = TrackingFilter(tracking or TrackingCorrection(gain=0.0))
    servo = rate = tool = force = 0.0
    previous = None
    wn, zeta = inner.natural_frequency, inner.damping_ratio
    forces = np.zeros(steps)
    for k in range(steps):
        x = law.update(force - F_D, DT)
        command = x if previous is None else x + correction.update(previous - tool, DT)
        previous = x
        rate += DT * (wn * wn * (command - servo) - 2.0 * zeta * wn * rate)
        servo += DT * rate
        tool = min(max(tool, servo - band), servo + band)
        force = max(0.0, KE * -tool)
        forces[k] = force
    return forces


def test_a_type_2_loop_hunts_against_stiction_and_the_default_settles() -> None:
    # Spring + integral force (the gains before 2026-12-15) make the loop type 2: behind a
    # sticking joint it never settles but hunts (a limit cycle), as in the simulator's case B.
    type_2 = AdmittanceGains(damping=400.0, stiffness=100.0, integral_gain=5.0)
    hunting = run_sticky_loop(type_2, 20000)[-8000:]
    assert np.ptp(hunting) > 0.1
    assert np.sqrt(np.mean((hunting - F_D) ** 2)) > 0.05
    # The default (K = K_i = 0: the damper integrates the force error) comes to rest on F_d.
    settled = run_sticky_loop(AdmittanceGains(), 20000)[-8000:]
    assert np.ptp(settled) < 1e-3 and np.abs(settled - F_D).max() < 0.01


@pytest.mark.parametrize('inner, share', [
    (InnerLoop(), 0.9),   # the simulated arm's servo (88 rad/s): it crosses the band itself soon
    (InnerLoop(natural_frequency=60.0, damping_ratio=0.9), 0.2),   # a slower servo
])
def test_the_tracking_correction_crosses_the_stiction_band_sooner(inner, share) -> None:
    without = run_sticky_loop(AdmittanceGains(), 6000, inner=inner)
    with_it = run_sticky_loop(AdmittanceGains(), 6000, tracking=TrackingCorrection(),
                              inner=inner)
    window = slice(2000, 5000)
    assert np.abs(with_it[window] - F_D).mean() < share * np.abs(without[window] - F_D).mean()
    assert np.abs(with_it[-1000:] - F_D).max() < 1e-3


def test_the_tracking_filter_starts_bumpless_and_forgets_steady_offsets() -> None:
    correction = TrackingFilter(TrackingCorrection(gain=0.5, time_constant=0.5))
    assert correction.update(0.003, DT) == 0.0  # a standing 3 mm error: no jump at the start
    assert correction.update(0.004, DT) == pytest.approx(0.5 * 0.001 * (1.0 - DT / 0.5))
    for _ in range(10000):
        last = correction.update(0.004, DT)
    assert abs(last) < 1e-9  # a steady offset (gravity, backlash, contact) is left alone
    correction.reset()
    assert correction.update(-0.01, DT) == 0.0


def test_the_stability_check_includes_the_tracking_correction() -> None:
    gains = AdmittanceGains()
    plain = spectral_radius(gains, DT, KE, InnerLoop(delay=10))
    with_it = spectral_radius(gains, DT, KE, InnerLoop(delay=10), TrackingCorrection())
    assert plain != with_it and with_it < 0.9995
    assert validate_gains(gains, DT, KE, InnerLoop(delay=10), TrackingCorrection()) == []
    # A high gain with a slow high-pass leaves a mode that decays too slowly: refused.
    slow = TrackingCorrection(gain=5.0, time_constant=2.0)
    reasons = validate_gains(gains, DT, KE, InnerLoop(delay=10), slow)
    assert reasons and 'tracking gain 5' in reasons[0]
    assert 'tracking.gain must be >= 0' in validate_gains(
        gains, DT, KE, tracking=TrackingCorrection(gain=-1.0))[0]
