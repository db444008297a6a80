"""Contact model: the surface fitted at contact, held while the estimate is undetermined."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ssarm_impedance.config import ImpedanceConfig
from ssarm_impedance.contact_model import ContactModel, ContactModelConfig
from ssarm_impedance.controller import ImpedanceController, Phase

DT = 0.001
K = 5000.0


def descend(model: ContactModel, surface: float, offset: float, noise: float, rng,
            samples: int = 150, speed: float = 0.01, std: float = 0.25) -> float:
    """Feed a descent at `speed` through `surface`: F = offset + k max(0, z_s - z) + noise."""
    z = surface + 0.0012
    for _ in range(samples):
        force = offset + K * max(0.0, surface - z) + noise * rng.standard_normal()
        model.observe(z, force, std, DT)
        z -= speed * DT
    return z


def test_the_first_fit_finds_the_surface_and_the_estimates_offset() -> None:
    rng = np.random.default_rng(1)
    model = ContactModel(ContactModelConfig(stiffness=K, delay=0))
    z = descend(model, surface=0.0021, offset=-0.8, noise=0.05, rng=rng)
    model.contact()
    assert model.surface == pytest.approx(0.0021, abs=5e-6)   # 25 mN at 5000 N/m
    assert model.offset == pytest.approx(-0.8, abs=0.03)
    assert model.update(z, None, None, DT) == pytest.approx(K * (0.0021 - z), abs=0.03)


def test_an_undetermined_estimate_does_not_move_the_surface_a_determined_one_does() -> None:
    rng = np.random.default_rng(2)
    model = ContactModel(ContactModelConfig(stiffness=K, delay=0, time_constant=0.5))
    z = descend(model, surface=0.0, offset=0.0, noise=0.02, rng=rng)
    model.contact()
    fitted = model.surface
    # The joints stick: the estimate is 2 N off and its std 2.4 x the sliding level.
    for _ in range(3000):
        model.update(z, K * -z + 2.0, 0.6, DT)
    assert model.surface == fitted
    # Well determined again (the std back at the sliding level): it follows the estimate.
    for _ in range(3000):
        model.update(z, K * -z + 0.5, 0.25, DT)
    assert model.surface == pytest.approx(fitted + 0.5 / K, abs=2e-6)


def test_the_lag_and_the_surface_damping_are_lined_up() -> None:
    # An estimate 5 samples late of a force with a damper d (-z'): the fit lines both up.
    config = ContactModelConfig(stiffness=K, damping=50.0, delay=5)
    model = ContactModel(config)
    heights = 0.001 - 0.01 * DT * np.arange(200)
    truth = K * np.maximum(0.0, -heights) + 50.0 * 0.01 * (heights < 0.0)
    for i, z in enumerate(heights):
        model.observe(z, float(truth[i - 5]) if i >= 5 else 0.0, None, DT)
    model.contact()
    assert model.surface == pytest.approx(0.0, abs=2e-6)


class StickyEstimate:
    """An estimate of the true force that friction spoils once the arm has been in contact.

    After `after` s of contact it reads `bias` N too much with a std `ratio` x the sliding one:
    joints stuck under the pressing tool (docs/estimator.md 2c).
    """

    def __init__(self, bias: float = 1.5, after: float = 0.05, ratio: float = 2.5) -> None:
        self.bias, self.after, self.ratio = bias, after, ratio
        self.touched: float | None = None

    def __call__(self, t: float, force: float) -> tuple[float, float]:
        if force > 0.0 and self.touched is None:
            self.touched = t
        if self.touched is not None and t - self.touched > self.after:
            return force + self.bias, 0.25 * self.ratio
        return force, 0.25


def run(model, arm, config, seconds=14.0, estimate=None):
    controller = ImpedanceController(model, config)
    log = []
    for k in range(int(seconds / DT)):
        t = k * DT
        force, std = estimate(t, arm.force())
        out = controller.step(t, arm.q, force, t, std)
        arm.step(out.q, DT)
        log.append((t, out.phase, arm.force()))
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    return controller, log


CONFIG = ImpedanceConfig(feedback='estimated', wipe_start=(0.45, -0.03), wipe_end=(0.45, 0.03),
                         approach_height=0.01, wipe_settle_time=0.2, lift_height=0.02,
                         contact_model_enabled=True, contact_model_delay=0)


@pytest.mark.parametrize('enabled', [True, False])
def test_the_contact_model_holds_the_true_force_while_friction_spoils_the_estimate(
        model, arm, enabled) -> None:
    controller, log = run(model, arm, replace(CONFIG, contact_model_enabled=enabled),
                          estimate=StickyEstimate())
    assert log[-1][1] == Phase.DONE
    t = np.array([e[0] for e in log])
    force = np.array([e[2] for e in log])
    window = (t > controller.first_contact_time + 1.0) & (t < controller.lift_time - 0.2)
    mean = float(np.mean(force[window]))
    if enabled:   # the encoders' force: the surface was fitted before the estimate went bad
        assert mean == pytest.approx(2.0, abs=0.05)
    else:         # the loop holds the estimate, 1.5 N too high: the truth is 1.5 N low
        assert mean == pytest.approx(0.5, abs=0.1)


def test_the_tare_is_taken_moving_when_the_estimate_is_less_certain_at_rest(model, arm) -> None:
    # std 0.25 N in motion, 0.6 N at rest (joints held by friction): a moving tare.
    def estimate(t, force):
        moving = np.max(np.abs(arm.q - last[0])) > 1e-5   # 0.01 rad/s
        last[0] = arm.q.copy()
        return force, 0.25 if moving else 0.6
    last = [arm.q.copy()]
    controller, log = run(model, arm, CONFIG, seconds=3.0, estimate=estimate)
    assert controller._tare_moving
    order = [e[1] for e in log]
    tare = order.index(Phase.TARE)
    assert Phase.TARE in order and Phase.CONTACT in order[tare:]
    # With the same std at rest as in motion the still pause is kept.
    arm2 = type(arm)(model)
    controller, _ = run(model, arm2, CONFIG, seconds=3.0, estimate=lambda t, f: (f, 0.25))
    assert not controller._tare_moving


def test_the_stiffness_is_given_by_default_and_fitted_with_a_prior() -> None:
    # The surface is softer (3000 N/m) than the controller's table.stiffness (5000 N/m).
    def ramp(model: ContactModel, k_true: float, rng) -> float:
        z = 0.0012
        for _ in range(300):
            force = k_true * max(0.0, -z) + 0.02 * rng.standard_normal()
            model.observe(z, force, 0.25, DT)
            z -= 0.01 * DT
        return z

    given = ContactModel(ContactModelConfig(stiffness=K, delay=0))
    ramp(given, 3000.0, np.random.default_rng(4))
    given.contact()
    assert given.stiffness == K
    fitted = ContactModel(ContactModelConfig(stiffness=K, delay=0, stiffness_prior=1.0))
    z = ramp(fitted, 3000.0, np.random.default_rng(4))
    fitted.contact()
    assert fitted.stiffness == pytest.approx(3000.0, rel=0.05)
    assert fitted.surface == pytest.approx(0.0, abs=2e-5)
    assert fitted.update(z, None, None, DT) == pytest.approx(3000.0 * -z, rel=0.05)
    # Never above the bound the gain check was run with.
    stiff = ContactModel(ContactModelConfig(stiffness=K, delay=0, stiffness_prior=1.0))
    ramp(stiff, 9000.0, np.random.default_rng(5))
    stiff.contact()
    assert stiff.stiffness == K


def test_a_one_sample_dip_of_the_std_does_not_close_the_gate_and_the_fallback_fits() -> None:
    def run(config: ContactModelConfig, std_in_contact: float) -> ContactModel:
        model = ContactModel(config)
        rng = np.random.default_rng(6)
        z = 0.003
        for i in range(400):
            std = 0.06 if i == 50 else (0.25 if z > 0.0 else std_in_contact)   # a tare's dip
            model.observe(z, K * max(0.0, -z) + 0.02 * rng.standard_normal(), std, DT)
            z -= 0.01 * DT
        model.contact()
        return model

    base = ContactModelConfig(stiffness=K, delay=0)
    assert run(base, 0.25).surface == pytest.approx(0.0, abs=1e-5)   # the dip ignored
    assert run(base, 0.29).surface is None   # pressing raised the std beyond std_ratio
    fallback = run(replace(base, fallback_ratio=1.5), 0.29)
    assert fallback.surface == pytest.approx(0.0, abs=1e-5)
