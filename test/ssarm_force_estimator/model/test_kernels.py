"""Small SPD algebra of the compiled kernels (test_robot_model tests the chain recursions)."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.model.kernels import spd_inverse, spd_solve


def test_spd_inverse_and_solve():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    a = a @ a.T + 0.1 * np.eye(5)
    assert np.allclose(spd_inverse(a) @ a, np.eye(5), atol=1e-10)
    b = rng.normal(size=5)
    assert np.allclose(a @ spd_solve(a, b), b, atol=1e-10)


def test_symmetric_eigen():
    from ssarm_force_estimator.model.kernels import symmetric_eigen
    rng = np.random.default_rng(1)
    for m in (1, 3, 6):
        a = rng.normal(size=(m, m))
        a = a + a.T
        values, vectors = symmetric_eigen(a)
        assert np.allclose(vectors @ np.diag(values) @ vectors.T, a, atol=1e-10)
        assert np.allclose(vectors.T @ vectors, np.eye(m), atol=1e-10)
        assert np.allclose(np.sort(values), np.linalg.eigvalsh(a), atol=1e-10)
