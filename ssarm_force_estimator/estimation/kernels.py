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
    mass_matrices,
    newton_euler,
    spd_inverse_into,
    symmetric_eigen,
    tip_jacobian,
)

COMPENSATIONS = {'none': 0, 'gravity': 1, 'full': 2}


@numba.njit(cache=True)
def scaled_bodies(bodies: tuple, scale: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the bodies' (masses, first moments, origin inertias), link k's times scale[k]."""
    masses, moments, inertias, _ = bodies
    n = masses.shape[0]
    return (masses * scale, moments * scale.reshape(n, 1),
            inertias * scale.reshape(n, 1, 1))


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
    minus_g = bodies[3]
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
        masses, moments, inertias = scaled_bodies(bodies, c_scale)
        y += newton_euler(rotations, origins, zeros, qdd, axes, prismatic, masses, moments,
                          inertias, np.zeros(3))
    return y


@numba.njit(cache=True)
def acceleration_residual(q: np.ndarray, qd: np.ndarray, tau: np.ndarray, dt: np.ndarray,
                          alpha: np.ndarray, chain: tuple, bodies: tuple, compensation: int,
                          m_bar: np.ndarray, correct: bool, correction_terms: tuple,
                          order: int, state: np.ndarray, primed: np.ndarray) -> tuple:
    """The acceleration-form residual pipeline (compensation.py) over N samples.

    Per sample: joint frames, tip Jacobian, qdd = backward difference of qd, the nominal model
    torque (none: M_bar qdd, gravity: + G(q), full: RNEA), x = model - tau and, if `correct`,
    the calibrated correction Y theta; each low-passed by `order` first-order sections.
    chain = (offset rotations, offset positions, axes, prismatic, tip position), bodies =
    (masses, first moments, origin inertias, minus gravity), correction_terms as
    model_correction takes them. state (6, n): qd, r1, r2, c1, c2, spare, updated in place;
    primed (6,) flags which rows hold a value (a fresh filter starts from its first input).
    Returns the Jacobians (N, 6, n), residuals (N, n), corrections (N, n), raw qdd (N, n),
    the unfiltered residual plus correction (N, n) and the joint frames (rotations, origins).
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
    return jac, residual, correction, qdd, x + y, (rotations, origins)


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
        smallest = -1.0
        if m == 3:   # closed form, unless near zero where it loses digits
            smallest = _smallest_eigenvalue_3(gram)
            if smallest < 1e-6 * (gram[0, 0] + gram[1, 1] + gram[2, 2]):
                smallest = -1.0
        if smallest < 0.0:
            smallest = np.min(symmetric_eigen(gram)[0])
        out[k] = np.sqrt(max(smallest, 0.0))
    return out


@numba.njit(cache=True)
def _smallest_eigenvalue_3(a: np.ndarray) -> float:
    """Return the smallest eigenvalue of a symmetric 3 x 3 matrix (closed form, Smith 1961)."""
    off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
    if off == 0.0:
        return min(a[0, 0], a[1, 1], a[2, 2])
    mean = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    d0, d1, d2 = a[0, 0] - mean, a[1, 1] - mean, a[2, 2] - mean
    scale = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
    det = (d0 * (d1 * d2 - a[1, 2] * a[1, 2]) - a[0, 1] * (a[0, 1] * d2 - a[1, 2] * a[0, 2])
           + a[0, 2] * (a[0, 1] * a[1, 2] - d1 * a[0, 2]))
    half = min(max(det / (2.0 * scale ** 3), -1.0), 1.0)
    return mean + 2.0 * scale * np.cos(np.arccos(half) / 3.0 + 2.0 * np.pi / 3.0)


@numba.njit(cache=True)
def filter_mass(rotations: np.ndarray, origins: np.ndarray, axes: np.ndarray,
                prismatic: np.ndarray, bodies: tuple, compensation: int, m_bar: np.ndarray,
                inertia_scale: np.ndarray) -> np.ndarray:
    """Return the inertia matrix the residual uses, per sample (N, n, n), from the joint frames.

    full: the nominal M(q) with the calibrated inertia scales (link k's inertial parameters
    times 1 + s_k: M is linear in them); none / gravity: diag(M_bar) plus the calibrated
    sum of s_k M_k(q).
    """
    full = compensation == 2
    masses, moments, inertias = scaled_bodies(
        bodies, inertia_scale + 1.0 if full else inertia_scale)
    out = mass_matrices(rotations, origins, axes, prismatic, masses, moments, inertias)
    if not full:
        for s in range(out.shape[0]):
            for i in range(out.shape[1]):
                out[s, i, i] += m_bar[i]
    return out


@numba.njit(cache=True)
def joint_torque_variance(qd: np.ndarray, variance: np.ndarray, stiction: np.ndarray,
                          stick_velocity: float, memory: float, stuck: np.ndarray
                          ) -> np.ndarray:
    """Return the kalman's white joint-torque variance per sample (N, n) at the velocities qd.

    variance (n,): the unexplained torque in motion; stiction (n,): the variance of the
    friction torque of a stuck joint, (Coulomb + Stribeck)^2 / 3 (uniform within the stiction
    band), weighted by w = exp(-(qd / stick_velocity)^2) (1 at rest, 0 sliding; the velocity
    scale of sticking, KalmanEstimator.stick_velocity).
    memory 0: variance + w stiction, a fresh draw each sample. memory 1: variance
    + w K stiction with K = w (K + 1) per sample: a stuck joint's friction is one unknown for
    as long as it sticks; white noise of variance K s averages over K samples to the variance
    s of that one unknown, so K counts the samples the joint has stuck. stuck (n,): K,
    carried between calls.
    """
    count, n = qd.shape
    out = np.empty((count, n))
    for k in range(count):
        for i in range(n):
            out[k, i] = variance[i]
            if stiction[i] > 0.0:
                x = qd[k, i] / stick_velocity
                w = np.exp(-x * x)
                stuck[i] = w * (memory * stuck[i] + 1.0)
                out[k, i] += w * (stuck[i] if memory > 0.0 else 1.0) * stiction[i]
    return out


@numba.njit(cache=True)
def torque_transient_variance(tau: np.ndarray, qd: np.ndarray, mass: np.ndarray,
                              dt: np.ndarray, coefficient: float, time_constant: float,
                              state: np.ndarray) -> np.ndarray:
    """Return the model-error variance of joint-torque transients per sample (N,), every joint.

    A torque transient that accelerates the links (a backlash impact, a collision of the
    links) is cancelled in the residual M qdd + h - tau only as far as the model's inertia is
    right, and through the inertia coupling the error reaches every joint. Its size per sample
    is d_k = min(|tau_k - tau_{k-1}|, |a_k - a_{k-1}|), the change of the measured torque
    where the inertial torque a = M (qd_k - qd_{k-1}) / dt changes as much (norms over the
    joints): a step of an external force changes one of them, not both. d is held with a
    decaying maximum, hold_k = max(d_k, exp(-dt_k / time_constant) hold_{k-1}), and the
    variance is (coefficient hold_k)^2. state (3 n + 1,): the previous torque, velocity and
    inertial torque (NaN: none yet) and the hold, carried between calls.
    """
    count, n = tau.shape
    out = np.empty(count)
    accel = np.empty(n)
    for k in range(count):
        d_tau = 0.0
        d_acc = 0.0
        have_tau = not np.isnan(state[0])
        have_acc = have_tau and not np.isnan(state[2 * n])
        if have_tau:
            for i in range(n):
                acc = 0.0
                for c in range(n):
                    acc += mass[k, i, c] * (qd[k, c] - state[n + c])
                accel[i] = acc / dt[k]
        for i in range(n):
            x = tau[k, i] - state[i]
            d_tau += x * x
            if have_acc:
                y = accel[i] - state[2 * n + i]
                d_acc += y * y
            state[i] = tau[k, i]
            state[n + i] = qd[k, i]
            state[2 * n + i] = accel[i] if have_tau else np.nan
        d = np.sqrt(min(d_tau, d_acc)) if have_acc else 0.0
        hold = state[3 * n] * np.exp(-dt[k] / time_constant)
        state[3 * n] = d if d > hold else hold
        out[k] = (coefficient * state[3 * n]) ** 2
    return out


@numba.njit(cache=True)
def _kalman_predict(p: np.ndarray, b: np.ndarray, inv: np.ndarray, torque_variance: np.ndarray,
                    h: float, q_f: float, a: np.ndarray) -> None:
    """P <- Phi (P + diag(0, q_f I)) Phi^T + diag(h^2 M^-1 W M^-T, 0), Phi = [[I, B], [0, I]]."""
    n, m = b.shape
    size = n + m
    for j in range(m):
        p[n + j, n + j] += q_f
    for r in range(size):
        for c in range(size):
            acc = p[r, c]
            if r < n:
                for j in range(m):
                    acc += b[r, j] * p[n + j, c]
            a[r, c] = acc
    for r in range(size):
        for c in range(size):
            acc = a[r, c]
            if c < n:
                for j in range(m):
                    acc += a[r, n + j] * b[c, j]
            p[r, c] = acc
    for r in range(n):
        for c in range(n):
            acc = 0.0
            for i in range(n):
                acc += inv[r, i] * torque_variance[i] * inv[c, i]
            p[r, c] += h * h * acc


@numba.njit(cache=True)
def _kalman_innovation(inv: np.ndarray, g: np.ndarray, rho: np.ndarray, force: np.ndarray,
                       delta: np.ndarray, h: float, e: np.ndarray) -> None:
    """e = h M^-1 (rho - G F) - delta: the innovation qd - v^- in the residual form."""
    n, m = g.shape
    for i in range(n):
        acc = 0.0
        for c in range(n):
            r_c = rho[c]
            for j in range(m):
                r_c -= g[c, j] * force[j]
            acc += inv[i, c] * r_c
        e[i] = h * acc - delta[i]


@numba.njit(cache=True)
def _kalman_s_inverse(p: np.ndarray, velocity_variance: np.ndarray, s_matrix: np.ndarray,
                      s_inv: np.ndarray, work_a: np.ndarray, work_b: np.ndarray) -> None:
    """s_inv = (P^-_vv + R_n)^-1."""
    n = s_matrix.shape[0]
    for r in range(n):
        for c in range(n):
            s_matrix[r, c] = 0.5 * (p[r, c] + p[c, r])
        s_matrix[r, r] += velocity_variance[r]
    spd_inverse_into(s_matrix, s_inv, work_a, work_b)


@numba.njit(cache=True)
def _kalman_widen(p: np.ndarray, b: np.ndarray, jump_variance: float) -> None:
    """P^- += Phi diag(0, jump_variance I) Phi^T: the wrench's prior of a jump at this sample."""
    n, m = b.shape
    for r in range(n):
        for c in range(n):
            acc = 0.0
            for j in range(m):
                acc += b[r, j] * b[c, j]
            p[r, c] += jump_variance * acc
        for j in range(m):
            p[r, n + j] += jump_variance * b[r, j]
            p[n + j, r] += jump_variance * b[r, j]
    for j in range(m):
        p[n + j, n + j] += jump_variance


@numba.njit(cache=True)
def _kalman_update(p: np.ndarray, s_inv: np.ndarray, e: np.ndarray, force: np.ndarray,
                   delta: np.ndarray, gain: np.ndarray, pk: np.ndarray) -> None:
    """The measurement update of [v; F] with H = [I 0], in place (delta = v_hat - qd)."""
    size = p.shape[0]
    n = e.shape[0]
    m = size - n
    for r in range(size):
        for c in range(n):
            acc = 0.0
            for i in range(n):
                acc += p[r, i] * s_inv[i, c]
            gain[r, c] = acc
    for j in range(m):
        acc = 0.0
        for c in range(n):
            acc += gain[n + j, c] * e[c]
        force[j] += acc
    for i in range(n):
        acc = -e[i]
        for c in range(n):
            acc += gain[i, c] * e[c]
        delta[i] = acc
    for r in range(size):
        for c in range(size):
            acc = p[r, c]
            for i in range(n):
                acc -= gain[r, i] * p[i, c]
            pk[r, c] = acc
    for r in range(size):
        for c in range(size):
            p[r, c] = 0.5 * (pk[r, c] + pk[c, r])


def jump_state_size(n: int, m: int) -> int:
    """Length of dynamics_kalman's jump_state for n joints and m wrench components."""
    return 2 + n + m + (n + m) ** 2


@numba.njit(cache=True)
def dynamics_kalman(mass: np.ndarray, g_all: np.ndarray, rho: np.ndarray, dt: np.ndarray,
                    torque_variance: np.ndarray, velocity_variance: np.ndarray, q_f: float,
                    delta: np.ndarray, force: np.ndarray, p: np.ndarray,
                    jump_threshold: float, jump_variance: float, jump_time: float,
                    jump_confirm: float, jump_state: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the Kalman filter of joint velocity and wrench over N samples.

    State [v; F] (n + m): v_k = v_{k-1} + dt M^-1 (tau - h + G F_k + w), w white joint torque
    (var diag(torque_variance[k]) at sample k, joint_torque_variance); F_k = F_{k-1} + (var
    q_f I); measured qd_k = v_k + (var diag(velocity_variance)). In terms of the unfiltered
    residual rho_k = M (qd_k - qd_{k-1}) / dt + h - tau (minus the tare), the innovation is
    qd_k - v_k^- = -delta_{k-1} + dt M^-1 (rho_k - G F), with delta = v_hat - qd the filtered
    minus the measured velocity, so neither v nor h is needed.
    Jumps, two hypotheses over two samples: when the normalised innovation squared
    e^T S^-1 e exceeds jump_threshold (a chi-square(n) quantile) at sample k, a second filter
    (the jump branch) starts from this sample's prior with jump_variance I more for the wrench
    (P^- += Phi diag(0, jump_variance I) Phi^T) and takes this sample's innovation; the
    filter itself (the no-jump branch) and its output go on as without. At sample k + 1 both
    predict: u = e_0 - e_1, the innovation the jump branch explains away, and the no-jump
    innovation's component along it, z = u^T S^-1 e_0 / sqrt(u^T S^-1 u), is N(0, 1) without
    a jump (u depends on the data up to k only) and about sqrt(u^T S^-1 u) with one. z >
    jump_confirm (a normal quantile) confirms the jump: the jump branch becomes the filter
    (its force, published from sample k + 1: one sample of lag) and jumped[k + 1] is set;
    otherwise it is dropped, so a false alarm of the first test never reaches the output, and
    the innovation that dropped it does not start a branch itself (a one-sample outlier's
    return, which is as large as the outlier, is not a new jump).
    jump_threshold <= 0: never. The threshold is scaled by max(1, c / n), c = jump_state[0]
    a running mean (time constant jump_time) of the normalised innovation squared capped at
    that scaled threshold: a model whose innovations are chronically larger than its noise
    says (an uncalibrated arm) raises c as far as they go and does not take every sample for
    a jump, while one jump moves c by at most dt / jump_time of the threshold.
    jump_state (jump_state_size(n, m)): c, a pending jump branch (0 / 1), its delta, force
    and P, carried between calls and updated in place. Returns (forces (N, m), delta, force,
    P, jumped (N,) bool).
    """
    count, n, m = g_all.shape
    size = n + m
    out = np.empty((count, m))
    jumped = np.zeros(count, dtype=np.bool_)
    delta = delta.copy()
    force = force.copy()
    p = p.copy()
    b = np.empty((n, m))
    a = np.empty((size, size))
    e = np.empty(n)
    gain = np.empty((size, n))
    pk = np.empty((size, size))
    inv = np.empty((n, n))
    s_matrix = np.empty((n, n))
    s_inv = np.empty((n, n))
    work_a = np.empty((n, n))
    work_b = np.empty((n, n))
    # The pending jump branch, stored flat in jump_state: [c, pending, delta, force, P].
    delta_j = jump_state[2:2 + n].copy()
    force_j = jump_state[2 + n:2 + n + m].copy()
    p_j = np.empty((size, size))
    for r in range(size):
        for c in range(size):
            p_j[r, c] = jump_state[2 + n + m + r * size + c]
    e_j = np.empty(n)
    s_inv_j = np.empty((n, n))
    for k in range(count):
        h = dt[k]
        spd_inverse_into(mass[k], inv, work_a, work_b)
        g = g_all[k]
        for i in range(n):
            for j in range(m):
                acc = 0.0
                for c in range(n):
                    acc += inv[i, c] * g[c, j]
                b[i, j] = h * acc
        _kalman_predict(p, b, inv, torque_variance[k], h, q_f, a)
        _kalman_innovation(inv, g, rho[k], force, delta, h, e)
        _kalman_s_inverse(p, velocity_variance, s_matrix, s_inv, work_a, work_b)
        if jump_threshold > 0.0:
            nis = 0.0
            for r in range(n):
                acc = 0.0
                for c in range(n):
                    acc += s_inv[r, c] * e[c]
                nis += e[r] * acc
            consistency = jump_state[0]
            threshold = jump_threshold * (consistency / n if consistency > n else 1.0)
            rate = h / jump_time if h < jump_time else 1.0
            jump_state[0] = consistency + rate * (min(nis, threshold) - consistency)
            tested = jump_state[1] > 0.0
            if tested:   # a jump branch from the last sample: confirm or drop
                jump_state[1] = 0.0
                _kalman_predict(p_j, b, inv, torque_variance[k], h, q_f, a)
                _kalman_innovation(inv, g, rho[k], force_j, delta_j, h, e_j)
                along = 0.0
                norm = 0.0
                for r in range(n):
                    acc_e = 0.0
                    acc_u = 0.0
                    for c in range(n):
                        acc_e += s_inv[r, c] * e[c]
                        acc_u += s_inv[r, c] * (e[c] - e_j[c])
                    along += (e[r] - e_j[r]) * acc_e
                    norm += (e[r] - e_j[r]) * acc_u
                if norm > 0.0 and along > jump_confirm * np.sqrt(norm):
                    jumped[k] = True
                    _kalman_s_inverse(p_j, velocity_variance, s_matrix, s_inv, work_a, work_b)
                    for r in range(size):
                        for c in range(size):
                            p[r, c] = p_j[r, c]
                    for i in range(n):
                        delta[i] = delta_j[i]
                        e[i] = e_j[i]
                    for j in range(m):
                        force[j] = force_j[j]
            # Start a jump branch at this sample, unless this innovation has just been the
            # evidence against one (the return of a one-sample outlier is no new jump).
            if nis > threshold and not tested:
                jump_state[1] = 1.0
                for r in range(size):
                    for c in range(size):
                        p_j[r, c] = p[r, c]
                for i in range(n):
                    delta_j[i] = delta[i]
                for j in range(m):
                    force_j[j] = force[j]
                _kalman_widen(p_j, b, jump_variance)
                _kalman_s_inverse(p_j, velocity_variance, s_matrix, s_inv_j, work_a, work_b)
                _kalman_update(p_j, s_inv_j, e, force_j, delta_j, gain, pk)
        _kalman_update(p, s_inv, e, force, delta, gain, pk)
        for j in range(m):
            out[k, j] = force[j]
    jump_state[2:2 + n] = delta_j
    jump_state[2 + n:2 + n + m] = force_j
    for r in range(size):
        for c in range(size):
            jump_state[2 + n + m + r * size + c] = p_j[r, c]
    return out, delta, force, p, jumped


@numba.njit(cache=True)
def acceleration_dynamics_kalman(q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
                                 dt: np.ndarray, alpha: np.ndarray, chain: tuple, bodies: tuple,
                                 compensation: int, m_bar: np.ndarray, correct: bool,
                                 correction_terms: tuple, order: int, state: np.ndarray,
                                 primed: np.ndarray, r_tare: np.ndarray, indices: np.ndarray,
                                 torque_variance: np.ndarray, velocity_variance: np.ndarray,
                                 q_f: float, delta: np.ndarray, force: np.ndarray,
                                 p: np.ndarray, threshold: float, stiction: np.ndarray,
                                 stick_velocity: float, memory: float,
                                 stuck: np.ndarray, transient: float, transient_time: float,
                                 transient_state: np.ndarray, jump_threshold: float,
                                 jump_variance: float, jump_time: float,
                                 jump_confirm: float, jump_state: np.ndarray) -> tuple:
    """Run the kalman method's steady state over N samples in one compiled call.

    Fused: acceleration_residual, the tare, G = J^T S, the singularity flags, filter_mass,
    joint_torque_variance (+ torque_transient_variance if transient > 0) and dynamics_kalman
    on the unfiltered residual. Returns the wrenches (N, 6), singular flags (N,), the
    filter's delta, force and P, the last low-passed residual (what a tare takes) and the
    jump flags (N,); `stuck`, `transient_state` and `jump_state` are updated in place.
    Start-up, tare and calibration windows run the general (unfused) path.
    """
    jac, residual, correction, _, unfiltered, frames = acceleration_residual(
        q, qd, tau, dt, alpha, chain, bodies, compensation, m_bar, correct, correction_terms,
        order, state, primed)
    count, n = q.shape
    m = indices.shape[0]
    last_raw = residual[count - 1] + correction[count - 1]
    for s in range(count):
        for i in range(n):
            unfiltered[s, i] -= r_tare[i]
    g = np.empty((count, n, m))
    for s in range(count):
        for i in range(n):
            for j in range(m):
                g[s, i, j] = jac[s, indices[j], i]
    singular = smallest_singular_values(g) < threshold
    mass = filter_mass(frames[0], frames[1], chain[2], chain[3], bodies, compensation, m_bar,
                       correction_terms[3])
    variance = joint_torque_variance(qd, torque_variance, stiction, stick_velocity, memory,
                                     stuck)
    if transient > 0.0:
        extra = torque_transient_variance(tau, qd, mass, dt, transient, transient_time,
                                          transient_state)
        for s in range(count):
            for i in range(n):
                variance[s, i] += extra[s]
    forces, delta, force, p, jumped = dynamics_kalman(
        mass, g, unfiltered, dt, variance, velocity_variance, q_f, delta, force, p,
        jump_threshold, jump_variance, jump_time, jump_confirm, jump_state)
    wrench = np.zeros((count, 6))
    for s in range(count):
        for j in range(m):
            wrench[s, indices[j]] = forces[s, j]
    return wrench, singular, delta, force, p, last_raw, jumped
