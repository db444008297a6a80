"""Compiled (numba) sample-by-sample recursions of the estimators: what cannot be vectorised.

A Kalman filter is a recursion over samples, so in numpy it costs a Python loop iteration and a
dozen small-array calls per sample (13-22 us). Compiled, the same arithmetic costs well under
1 us per sample, for one sample in the node and for a whole bag offline alike: both call these
functions on a chunk of samples. `cache=True` keeps the machine code beside the sources
(`__pycache__`), so only the very first run on a machine pays the compilation (a few seconds).
"""

from __future__ import annotations

import numba
import numpy as np

from ssarm_force_estimator.model.kernels import (
    chain_frames,
    newton_euler,
    spd_inverse,
    symmetric_eigen,
    tip_jacobian,
)


@numba.njit(cache=True)
def random_walk_kalman(g_all: np.ndarray, rho: np.ndarray, variance: np.ndarray, q_f: float,
                       force: np.ndarray, p: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the wrench Kalman filter over N samples; return (forces (N, m), force, P).

    Model: F_k = F_{k-1} + w (var q_f I), rho_k = G_k F_k + v (var diag(variance)), G (N, n, m).
    Information form, the same algebra as the covariance form with an m x m inverse only:
    P = (P^-^-1 + G^T R^-1 G)^-1, K = P G^T R^-1, F += K (rho - G F).
    """
    count, n, m = g_all.shape
    out = np.empty((count, m))
    force = force.copy()
    p = p.copy()
    prior = np.empty((m, m))
    info = np.empty((m, m))
    innovation = np.empty(n)
    for k in range(count):
        g = g_all[k]
        for i in range(m):
            for j in range(m):
                prior[i, j] = p[i, j]
            prior[i, i] += q_f
        info[:, :] = spd_inverse(prior)
        for i in range(m):
            for j in range(m):
                s = 0.0
                for a in range(n):
                    s += g[a, i] * g[a, j] / variance[a]
                info[i, j] += s
        p = spd_inverse(info)
        for a in range(n):
            s = rho[k, a]
            for j in range(m):
                s -= g[a, j] * force[j]
            innovation[a] = s / variance[a]
        for i in range(m):
            s = 0.0
            for a in range(n):
                gi = 0.0
                for j in range(m):
                    gi += p[i, j] * g[a, j]
                s += gi * innovation[a]
            out[k, i] = force[i] + s
        for i in range(m):
            force[i] = out[k, i]
    return out, force, p


COMPENSATIONS = {'none': 0, 'gravity': 1, 'full': 2}


@numba.njit(cache=True)
def model_correction(rotations: np.ndarray, origins: np.ndarray, qd: np.ndarray,
                     qdd: np.ndarray, axes: np.ndarray, prismatic: np.ndarray, bodies: tuple,
                     terms: tuple) -> np.ndarray:
    """Return Y(q, qd, qdd) theta (N, n), the calibrated model correction, without forming Y.

    terms = (offset, gravity mass, gravity moments, inertia scale, viscous, coulomb, stribeck,
    coulomb velocity, stribeck velocity) from calibration.Regressor.correction_terms. The
    gravity and inertia terms are parameter corrections of the bodies and run through the
    Newton-Euler recursion (linear in the parameters): the first-moment corrections at rest
    with gravity, and each body scaled by its theta at (qd = 0, qdd) without gravity, which is
    sum_k theta_k M_k(q) qdd.
    """
    masses, moments, inertias, minus_g = bodies
    (c_offset, c_mass, c_moment, c_scale, c_visc, c_coul, c_strib, v_c, v_s) = terms
    count, n = qd.shape
    y = np.empty((count, n))
    for s in range(count):
        for i in range(n):
            v = qd[s, i]
            sign = np.tanh(v / v_c)
            y[s, i] = (c_offset[i] + c_visc[i] * v + c_coul[i] * sign
                       + c_strib[i] * sign * np.exp(-(v / v_s) ** 2))
    zeros = np.zeros((count, n))
    if np.any(c_mass != 0.0) or np.any(c_moment != 0.0):
        y += newton_euler(rotations, origins, zeros, zeros, axes, prismatic, c_mass, c_moment,
                          np.zeros((n, 3, 3)), minus_g)
    if np.any(c_scale != 0.0):
        y += newton_euler(rotations, origins, zeros, qdd, axes, prismatic, c_scale * masses,
                          moments * c_scale.reshape(n, 1),
                          inertias * c_scale.reshape(n, 1, 1), np.zeros(3))
    return y


@numba.njit(cache=True)
def acceleration_residual(q: np.ndarray, qd: np.ndarray, tau: np.ndarray, dt: np.ndarray,
                          alpha: np.ndarray, chain: tuple, bodies: tuple, compensation: int,
                          m_bar: np.ndarray, correct: bool, correction_terms: tuple,
                          order: int, state: np.ndarray, primed: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The acceleration-form residual pipeline (compensation.py) over N samples.

    Per sample: joint frames, tip Jacobian, qdd = backward difference of qd, the nominal model
    torque (none: M_bar qdd, gravity: + G(q), full: RNEA), x = model - tau and, if `correct`,
    the calibrated correction Y theta; each low-passed by `order` first-order sections.
    chain = (offset rotations, offset positions, axes, prismatic, tip position), bodies =
    (masses, first moments, origin inertias, minus gravity), correction_terms as
    model_correction takes them. state (6, n): qd, r1, r2, c1, c2, spare, updated in place;
    primed (6,) flags which rows hold a value (a fresh filter starts from its first input).
    Returns the Jacobians (N, 6, n), residuals (N, n), corrections (N, n) and raw qdd (N, n).
    """
    offset_rot, offset_pos, axes, prismatic, tip = chain
    masses, moments, inertias, minus_g = bodies
    count, n = q.shape
    rotations, origins = chain_frames(q, offset_rot, offset_pos, axes, prismatic)
    jac = tip_jacobian(rotations, origins, axes, prismatic, tip)
    qdd = np.empty((count, n))
    for s in range(count):
        for i in range(n):
            prev = state[0, i] if primed[0] else qd[s, i]
            qdd[s, i] = (qd[s, i] - prev) / dt[s]
            state[0, i] = qd[s, i]
        primed[0] = True
    zeros = np.zeros((count, n))
    if compensation == 2:
        model_tau = newton_euler(rotations, origins, qd, qdd, axes, prismatic, masses, moments,
                                 inertias, minus_g)
    else:
        model_tau = qdd * m_bar
        if compensation == 1:
            model_tau += newton_euler(rotations, origins, zeros, zeros, axes, prismatic, masses,
                                      moments, inertias, minus_g)
    x = model_tau - tau
    y = model_correction(rotations, origins, qd, qdd, axes, prismatic, bodies,
                         correction_terms) if correct else zeros
    residual = np.empty((count, n))
    correction = np.zeros((count, n))
    for s in range(count):
        a = alpha[s]
        for row, source, out in ((1, x, residual), (3, y, correction)):
            if row == 3 and not correct:
                continue
            value = source[s]
            for section in range(order):
                r = row + section
                if not primed[r]:
                    for i in range(n):
                        state[r, i] = value[i]
                    primed[r] = True
                for i in range(n):
                    state[r, i] = a * state[r, i] + (1.0 - a) * value[i]
                value = state[r]
            for i in range(n):
                out[s, i] = value[i]
    return jac, residual, correction, qdd


@numba.njit(cache=True)
def smallest_singular_values(g: np.ndarray) -> np.ndarray:
    """Return the smallest singular value of each G (N, n, m), m <= n: sqrt of min eig(G^T G)."""
    count, n, m = g.shape
    out = np.empty(count)
    gram = np.empty((m, m))
    for k in range(count):
        for i in range(m):
            for j in range(m):
                s = 0.0
                for a in range(n):
                    s += g[k, a, i] * g[k, a, j]
                gram[i, j] = s
        out[k] = np.sqrt(max(np.min(symmetric_eigen(gram)[0]), 0.0))
    return out


@numba.njit(cache=True)
def acceleration_kalman(q: np.ndarray, qd: np.ndarray, tau: np.ndarray, dt: np.ndarray,
                        alpha: np.ndarray, chain: tuple, bodies: tuple, compensation: int,
                        m_bar: np.ndarray, correct: bool, correction_terms: tuple, order: int,
                        state: np.ndarray, primed: np.ndarray, r_tare: np.ndarray,
                        indices: np.ndarray, variance: np.ndarray, q_f: float,
                        force: np.ndarray, p: np.ndarray, threshold: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the kalman method's steady state over N samples in one compiled call.

    Fused: acceleration_residual, the tare, G = J^T S, the singularity flags and
    random_walk_kalman.
    Returns the wrenches (N, 6), singular flags (N,), the filter's force and P, and the last
    raw residual. Start-up, tare and calibration windows run the general (unfused) path.
    """
    jac, residual, correction, _ = acceleration_residual(
        q, qd, tau, dt, alpha, chain, bodies, compensation, m_bar, correct, correction_terms,
        order, state, primed)
    count, n = q.shape
    m = indices.shape[0]
    rho = residual + correction
    last_raw = rho[count - 1].copy()
    for s in range(count):
        for i in range(n):
            rho[s, i] -= r_tare[i]
    g = np.empty((count, n, m))
    for s in range(count):
        for i in range(n):
            for j in range(m):
                g[s, i, j] = jac[s, indices[j], i]
    singular = smallest_singular_values(g) < threshold
    forces, force, p = random_walk_kalman(g, rho, variance, q_f, force, p)
    wrench = np.zeros((count, 6))
    for s in range(count):
        for j in range(m):
            wrench[s, indices[j]] = forces[s, j]
    return wrench, singular, force, p, last_raw
