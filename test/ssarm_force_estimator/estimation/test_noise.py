"""Velocity-noise identification from a force-free window."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.noise import NoiseStatistics


@pytest.mark.parametrize('std', [0.0005, 0.003])
def test_free_motion_calibration_learns_the_velocity_noise(nominal, synth, std):
    """The kalman method learns the velocity noise from a 12 s window, in uneven chunks.

    Per joint the estimate scatters by up to about 40 % over seeds (a lag-2 covariance of a
    difference); the filter hardly cares (a factor 4 costs < 1.1 points, docs/estimator.md).
    """
    t, q, qd, qdd = synth.sines(4, 12.0, speed=2.0)
    d = synth.simulate(nominal, synth.perturbed(nominal, 1.1), t, q, qd, qdd,
                       np.zeros((len(t), 6)), jts_noise=0.05, velocity_noise=std, seed=4)
    est = make_estimator(nominal, EstimatorConfig(velocity_variance=[1e-6]))
    est.set_calibrating(True)
    for a, b in ((0, 1), (1, 5), (5, 3000), (3000, len(t))):
        est.update_batch(d.t[a:b], d.q[a:b], d.qd[a:b], d.effort[a:b])
    est.set_calibrating(False)
    assert est.noise_learned
    ratio = est.velocity_variance / std ** 2
    assert np.all((ratio > 0.5) & (ratio < 1.5))
    assert abs(np.exp(np.log(ratio).mean()) - 1.0) < 0.2


def test_no_estimate_from_too_few_samples_and_chunks_add_up():
    rng = np.random.default_rng(0)
    residual, mass = rng.normal(size=(300, 2)), np.tile(np.eye(2), (300, 1, 1))
    dt = np.full(300, 1e-3)
    short = NoiseStatistics(2)
    short.add(residual[:50], mass[:50], dt[:50])
    assert short.velocity_variance() is None
    whole, parts = NoiseStatistics(2), NoiseStatistics(2)
    whole.add(residual, mass, dt)
    for a, b in ((0, 2), (2, 3), (3, 170), (170, 300)):
        parts.add(residual[a:b], mass[a:b], dt[a:b])
    assert whole.count == parts.count == 297
    assert np.allclose(whole.lag2, parts.lag2) and np.allclose(whole.gain, parts.gain)


def test_the_white_disturbance_is_learned_beside_the_velocity_noise():
    """e_k = w_k + D (n_k - n_{k-1}) + slow model error: W and s both come back (to ~10 %).

    (W is the small difference var(u) / 2 - 3 D^2 s: it is found while the velocity noise's
    share D^2 s is not far above it, as here; docs/calibration.md.)
    """
    rng = np.random.default_rng(3)
    count, dt = 200_000, 1e-3
    mass = np.array([[2.0, 0.3], [0.3, 0.5]])
    s = np.array([1e-9, 4e-9])
    white = np.array([0.04, 0.01])
    n = rng.normal(size=(count + 1, 2)) * np.sqrt(s)
    slow = 0.5 * np.sin(np.arange(count)[:, None] * 1e-3 * np.array([0.7, 1.3]))
    residual = (rng.normal(size=(count, 2)) * np.sqrt(white)
                + (mass @ np.diff(n, axis=0).T).T / dt + slow)
    stats = NoiseStatistics(2)
    stats.add(residual, np.tile(mass, (count, 1, 1)), np.full(count, dt))
    learned_s = stats.velocity_variance()
    assert np.allclose(learned_s, s, rtol=0.1)
    learned = stats.disturbance_variance(learned_s)
    assert np.allclose(learned, white.mean(), rtol=0.1)      # one level, the joints' mean
    assert stats.disturbance_variance(learned_s * 100.0).min() > 0.0   # floored, positive


def test_free_motion_calibration_learns_the_disturbance_level(nominal, synth):
    t, q, qd, qdd = synth.sines(4, 12.0, speed=2.0)
    d = synth.simulate(nominal, synth.perturbed(nominal, 1.1), t, q, qd, qdd,
                       np.zeros((len(t), 6)), jts_noise=0.2, velocity_noise=1e-5, seed=5)
    learned = make_estimator(nominal, EstimatorConfig())
    kept = make_estimator(nominal, EstimatorConfig(learn_disturbance_noise=False))
    for est in (learned, kept):
        est.set_calibrating(True)
        est.update_batch(d.t, d.q, d.qd, d.effort)
        est.set_calibrating(False)
    # The JTS noise (0.04 N m^2) is the white torque here; the configured 0.075 stays if asked.
    assert np.allclose(learned.disturbance_variance, 0.04, rtol=0.3)
    assert np.allclose(learned.torque_variance, learned.disturbance_variance + learned.r_v)
    assert np.allclose(kept.disturbance_variance, 0.075)
