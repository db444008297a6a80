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
