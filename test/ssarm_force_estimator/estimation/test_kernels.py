"""Compiled recursions: the wrench Kalman filter equals its textbook covariance form."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.kernels import random_walk_kalman


def test_random_walk_kalman_equals_covariance_form():
    rng = np.random.default_rng(1)
    count, n, m = 200, 4, 3
    g = rng.normal(size=(count, n, m))
    truth = np.cumsum(rng.normal(scale=0.1, size=(count, m)), axis=0)
    variance = np.array([0.01, 0.02, 0.03, 0.04])
    rho = np.einsum('knm,km->kn', g, truth) + rng.normal(size=(count, n)) * np.sqrt(variance)
    q_f = 0.01
    force, p = np.zeros(m), np.eye(m)
    out, force_k, p_k = random_walk_kalman(g, rho, variance, q_f, force, p)
    r = np.diag(variance)
    for k in range(count):
        prior = p + q_f * np.eye(m)
        s = g[k] @ prior @ g[k].T + r
        gain = prior @ g[k].T @ np.linalg.inv(s)
        force = force + gain @ (rho[k] - g[k] @ force)
        p = (np.eye(m) - gain @ g[k]) @ prior
        assert np.allclose(out[k], force, atol=1e-9)
    assert np.allclose(force_k, force) and np.allclose(p_k, p, atol=1e-12)


def test_smallest_singular_values_match_numpy():
    from ssarm_force_estimator.estimation.kernels import smallest_singular_values
    rng = np.random.default_rng(3)
    g = rng.normal(size=(100, 6, 3))
    g[0, :, 2] = g[0, :, 1]     # rank deficient: zero
    expected = np.linalg.svd(g, compute_uv=False)[:, -1]
    assert np.allclose(smallest_singular_values(g), expected, atol=1e-9)
    g6 = rng.normal(size=(20, 6, 6))
    assert np.allclose(smallest_singular_values(g6), np.linalg.svd(g6, compute_uv=False)[:, -1],
                       atol=1e-9)
