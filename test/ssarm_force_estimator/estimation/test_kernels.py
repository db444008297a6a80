"""Compiled recursions: the kalman method's filter and inertia matrix, against textbook forms."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.calibration import Regressor
from ssarm_force_estimator.estimation.kernels import (
    COMPENSATIONS,
    dynamics_kalman,
    filter_mass,
    joint_torque_variance,
    jump_state_size,
)


def test_joint_torque_variance_grows_while_a_joint_sticks():
    """variance + w K stiction, w = exp(-(qd / v_s)^2), K = w (K + 1); or K = 1 (memory 0)."""
    qd = np.array([[0.0, 0.05, -0.05, 1.0]] * 3)
    base = np.array([0.1, 0.1, 0.1, 0.1])
    stiction = np.array([2.0, 2.0, 0.0, 2.0])
    stuck = np.zeros(4)
    out = joint_torque_variance(qd, base, stiction, 0.05, 1.0, stuck)
    w = np.exp(-1.0)
    k1, k2 = w, w * (w + 1.0)
    k3 = w * (k2 + 1.0)
    assert np.allclose(out[:, 0], 0.1 + 2.0 * np.array([1.0, 2.0, 3.0]))   # at rest: K = 1, 2, 3
    assert np.allclose(out[:, 1], 0.1 + 2.0 * w * np.array([k1, k2, k3]))
    assert np.allclose(out[:, 2:], 0.1, atol=1e-12)                         # no band; sliding
    assert np.allclose(stuck[:2], [3.0, k3])
    # Carried between calls: the same as one call over the whole run.
    again = np.zeros(4)
    parts = [joint_torque_variance(qd[a:b], base, stiction, 0.05, 1.0, again) for a, b in
             ((0, 1), (1, 3))]
    assert np.allclose(np.concatenate(parts), out) and np.allclose(again, stuck)
    assert np.array_equal(joint_torque_variance(qd, base, np.zeros(4), 0.05, 1.0, np.zeros(4)),
                          np.broadcast_to(base, (3, 4)))
    # memory 0: a fresh draw each sample, variance + w stiction.
    fresh = joint_torque_variance(qd, base, stiction, 0.05, 0.0, np.zeros(4))
    assert np.allclose(fresh[:, 0], 2.1) and np.allclose(fresh[:, 1], 0.1 + 2.0 * w)


def test_dynamics_kalman_equals_the_textbook_velocity_and_wrench_filter():
    """The residual-form kernel = a covariance-form Kalman filter of [v; F] on measured qd."""
    rng = np.random.default_rng(1)
    count, n, m = 300, 4, 3
    dt = np.full(count, 1e-3)
    dt[100] = 2e-3
    a = rng.normal(size=(count, n, n))
    mass = np.einsum('kij,klj->kil', a, a) * 0.1 + 0.05 * np.eye(n)
    g = rng.normal(size=(count, n, m))
    # Per-sample torque variance (a stuck joint's friction band comes and goes).
    torque_var = np.array([0.05, 0.06, 0.07, 0.08]) * np.random.default_rng(2).uniform(
        1.0, 3.0, size=(count, n))
    velocity_var = np.array([1e-6, 2e-6, 1e-6, 3e-6])
    q_f = 0.01
    # A true motion and wrench, and the measurements the residual is built from.
    force_true = np.cumsum(rng.normal(scale=0.1, size=(count, m)), axis=0)
    push = rng.normal(size=(count, n))          # tau - h, known to the filter
    v = np.zeros((count, n))
    for k in range(1, count):
        v[k] = v[k - 1] + dt[k] * np.linalg.solve(
            mass[k], push[k] + g[k] @ force_true[k] + rng.normal(size=n) * np.sqrt(torque_var[k]))
    qd = v + rng.normal(size=(count, n)) * np.sqrt(velocity_var)
    rho = np.zeros((count, n))
    rho[1:] = (np.einsum('kij,kj->ki', mass[1:], qd[1:] - qd[:-1]) / dt[1:, None]
               - push[1:])
    force0, p0 = np.zeros(m), np.zeros((n + m, n + m))
    p0[:n, :n] = np.diag(velocity_var)
    p0[n:, n:] = np.eye(m)
    out, delta, force, p, jumped = dynamics_kalman(
        mass[1:], g[1:], rho[1:], dt[1:], torque_var[1:], velocity_var, q_f, np.zeros(n),
        force0, p0, 0.0, 0.0, 1.0, 3.09,
        np.zeros(jump_state_size(n, m)) + 4.0)   # no jump detection: the plain filter
    assert not jumped.any()
    # Textbook: x = [v; F], predict with the known input, update with H = [I 0].
    x = np.concatenate([qd[0], force0])
    cov = p0.copy()
    for k in range(1, count):
        inv = np.linalg.inv(mass[k])
        phi = np.eye(n + m)
        phi[:n, n:] = dt[k] * inv @ g[k]
        cov[n:, n:] += q_f * np.eye(m)
        x = phi @ x
        x[:n] += dt[k] * inv @ push[k]
        cov = phi @ cov @ phi.T
        cov[:n, :n] += dt[k] ** 2 * inv @ np.diag(torque_var[k]) @ inv.T
        gain = cov[:, :n] @ np.linalg.inv(cov[:n, :n] + np.diag(velocity_var))
        x = x + gain @ (qd[k] - x[:n])
        cov = cov - gain @ cov[:n, :]
        assert np.allclose(out[k - 1], x[n:], atol=1e-8)
    assert np.allclose(force, x[n:], atol=1e-8) and np.allclose(delta, x[:n] - qd[-1], atol=1e-9)
    assert np.allclose(p, cov, atol=1e-10)
    # And it estimates: the error is well below the wrench's own spread.
    assert np.sqrt(np.mean((out[50:] - force_true[51:]) ** 2)) < 0.3 * force_true.std()


def test_filter_mass_is_the_calibrated_inertia_matrix(nominal):
    """full: M(q) + sum_k s_k M_k(q); none/gravity: diag(M_bar) + the same correction."""
    rng = np.random.default_rng(2)
    n = nominal.n
    q = rng.uniform(-1.0, 1.0, size=(5, n))
    scale = np.array([0.1, -0.05, 0.2, 0.0])
    regressor = Regressor(nominal, ('inertia',), 0.01)
    correction = np.stack([regressor.inertia_regressor(q, np.tile(np.eye(n)[j], (5, 1))) @ scale
                           for j in range(n)], axis=-1)
    frames = (*nominal.joint_frames(q), nominal.axes, nominal.prismatic)
    bodies = nominal.kernel_bodies()
    m_bar = np.array([1.0, 2.0, 3.0, 4.0])
    full = filter_mass(*frames, bodies, COMPENSATIONS['full'], m_bar, scale)
    assert np.allclose(full, nominal.mass_matrix(q) + correction, atol=1e-12)
    pure = filter_mass(*frames, bodies, COMPENSATIONS['none'], m_bar, scale)
    assert np.allclose(pure, np.diag(m_bar) + correction, atol=1e-12)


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
