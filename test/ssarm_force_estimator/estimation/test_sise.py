"""Well-posed SISE (Gillijns-De Moor filter), and the known static answer of each method."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.sise import GillijnsDeMoorFilter


def test_gdm_input_unbiased_and_covariance_exact():
    """Monte Carlo: the input estimate is unbiased; P^x matches the empirical covariance."""
    rng = np.random.default_rng(0)
    n, m, runs, steps = 4, 3, 400, 60
    g = rng.normal(size=(n, m))
    q = np.array([1e-3, 2e-3, 1e-3, 5e-4])
    r = np.array([0.01, 0.02, 0.015, 0.01])
    assert np.linalg.matrix_rank(g) == m              # rank(C G) = m: identifiable
    errors_x, errors_d = [], []
    for _ in range(runs):
        filt = GillijnsDeMoorFilter(q, r, 0.0)
        x = rng.normal(size=n)
        filt.start(x + rng.normal(0.0, np.sqrt(r)), np.diag(r))
        for k in range(steps):
            d = np.array([np.sin(0.3 * k), 5.0, -2.0 * k])     # arbitrary, not random
            x = x + g @ d + rng.normal(0.0, np.sqrt(q))
            y = x + rng.normal(0.0, np.sqrt(r))
            d_hat, _ = filt.step(y, np.zeros(n), g)
        errors_x.append(x - filt.x)
        errors_d.append(d - d_hat)
    ex, ed = np.array(errors_x), np.array(errors_d)
    assert np.all(np.abs(ed.mean(0)) < 4 * ed.std(0) / np.sqrt(runs))
    empirical = np.cov(ex.T)
    assert np.allclose(empirical, filt.p, atol=0.25 * np.abs(filt.p).max())
    # Noise really is removed where the input does not reach (the n - m = 1 free direction):
    null = np.linalg.svd(g)[0][:, -1]
    assert null @ filt.p @ null < 0.6 * (null * r) @ null


@pytest.mark.parametrize('method', ['sise', 'kalman', 'momentum_observer'])
def test_static_force_recovered(nominal, method):
    est = make_estimator(nominal, EstimatorConfig(method=method, calibration='off',
                                                  tare_duration=0.15, force_rate=20.0))
    q = np.array([0.3, 0.8, -1.4, -1.2])      # sigma_min(J^T) = 0.17 m
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    force = np.array([5.0, 0.0, -8.0])
    tau = g - nominal.jacobian(q)[:3].T @ force
    rng = np.random.default_rng(2)
    out = []
    for k in range(600):
        effort = (g if k < 200 else tau) + rng.normal(0.0, 0.05, 4)
        out.append(est.update(k * 1e-3, q, zero, effort))
    assert not out[10].valid and out[-1].valid          # taring at start
    settled = np.array([e.wrench[:3] for e in out[300:]])
    assert np.allclose(settled.mean(0), force, atol=0.15)
    assert np.all(settled.std(0) < 0.15)
    assert np.all(out[-1].wrench[3:] == 0.0) and not out[-1].estimated[3:].any()
    assert out[-1].covariance_trace > 0.0


def test_sise_near_singularity_is_damped_and_flagged(nominal):
    est = make_estimator(nominal, EstimatorConfig(method='sise', calibration='off',
                                                  tare_duration=0.0))
    q = np.zeros(4)          # arm straight up: J^T loses rank
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    for k in range(20):
        e = est.update(k * 1e-3, q, zero, g + 0.01 * np.sin(k))
    assert 'singular' in e.flags and not e.valid
    assert np.all(np.isfinite(e.wrench)) and np.abs(e.wrench).max() < 50.0
