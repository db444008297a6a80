"""Compiled (numba) chain recursions (frames, Jacobian, Newton-Euler) and small SPD algebra.

Each kernel loops over samples (N, n) and, inside, over the joints of the chain, all in the
base frame. A recursion over joints is inherently sequential; in numpy it costs a few dozen
small-array calls per sample whatever the batch (85-105 us for one RNEA sample), compiled it
costs about a microsecond. RobotModel calls these for every batch size, so one sample in a
1 kHz node and a whole bag offline run the same code. `cache=True` keeps the machine code in
`__pycache__`: only the first run on a machine compiles (a few seconds).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def chain_frames(q: np.ndarray, offset_rotations: np.ndarray, offset_positions: np.ndarray,
                 axes: np.ndarray, prismatic: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Return the joint frames' rotations (N, n, 3, 3) and origins (N, n, 3) for q (N, n).

    Joint i's frame is the previous one composed with the fixed offset (rotation, position) and
    the joint's own motion: a Rodrigues rotation about `axes[i]` or a translation along it.
    """
    count, n = q.shape
    rotations = np.empty((count, n, 3, 3))
    origins = np.empty((count, n, 3))
    step = np.empty((3, 3))
    local = np.empty((3, 3))
    for s in range(count):
        rot = np.eye(3)
        pos = np.zeros(3)
        for i in range(n):
            for a in range(3):
                acc = 0.0
                for b in range(3):
                    acc += rot[a, b] * offset_positions[i, b]
                pos[a] += acc
            kx, ky, kz = axes[i, 0], axes[i, 1], axes[i, 2]
            if prismatic[i]:
                sn, vr = 0.0, 0.0
            else:
                sn, vr = np.sin(q[s, i]), 1.0 - np.cos(q[s, i])
            # R = I + sin K + (1 - cos) K^2 with K the cross-product matrix of the axis.
            local[0, 0] = 1.0 - vr * (ky * ky + kz * kz)
            local[0, 1] = -sn * kz + vr * kx * ky
            local[0, 2] = sn * ky + vr * kx * kz
            local[1, 0] = sn * kz + vr * kx * ky
            local[1, 1] = 1.0 - vr * (kx * kx + kz * kz)
            local[1, 2] = -sn * kx + vr * ky * kz
            local[2, 0] = -sn * ky + vr * kx * kz
            local[2, 1] = sn * kx + vr * ky * kz
            local[2, 2] = 1.0 - vr * (kx * kx + ky * ky)
            for a in range(3):
                for b in range(3):
                    acc = 0.0
                    for c in range(3):
                        acc += offset_rotations[i, a, c] * local[c, b]
                    step[a, b] = acc
            new = np.empty((3, 3))
            for a in range(3):
                for b in range(3):
                    acc = 0.0
                    for c in range(3):
                        acc += rot[a, c] * step[c, b]
                    new[a, b] = acc
            rot = new
            if prismatic[i]:
                for a in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += rot[a, b] * axes[i, b]
                    pos[a] += acc * q[s, i]
            rotations[s, i] = rot
            origins[s, i] = pos
    return rotations, origins


@numba.njit(cache=True)
def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@numba.njit(cache=True)
def _rotate(rot: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    for a in range(3):
        out[a] = rot[a, 0] * v[0] + rot[a, 1] * v[1] + rot[a, 2] * v[2]


@numba.njit(cache=True)
def tip_jacobian(rotations: np.ndarray, origins: np.ndarray, axes: np.ndarray,
                 prismatic: np.ndarray, tip_position: np.ndarray) -> np.ndarray:
    """Return the geometric Jacobian (N, 6, n), rows [v; w], of a point of the last body.

    `tip_position` (3,) is that point in the last joint's frame.
    """
    count, n = origins.shape[0], origins.shape[1]
    jac = np.zeros((count, 6, n))
    z = np.empty(3)
    tip = np.empty(3)
    lever = np.empty(3)
    lin = np.empty(3)
    for s in range(count):
        _rotate(rotations[s, n - 1], tip_position, tip)
        for a in range(3):
            tip[a] += origins[s, n - 1, a]
        for i in range(n):
            _rotate(rotations[s, i], axes[i], z)
            if prismatic[i]:
                for a in range(3):
                    jac[s, a, i] = z[a]
            else:
                for a in range(3):
                    lever[a] = tip[a] - origins[s, i, a]
                _cross(z, lever, lin)
                for a in range(3):
                    jac[s, a, i] = lin[a]
                    jac[s, 3 + a, i] = z[a]
    return jac


@numba.njit(cache=True)
def newton_euler(rotations: np.ndarray, origins: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                 axes: np.ndarray, prismatic: np.ndarray, masses: np.ndarray,
                 moments: np.ndarray, inertias: np.ndarray, base_acceleration: np.ndarray
                 ) -> np.ndarray:
    """Return the joint torques (N, n) that produce qdd at qd: recursive Newton-Euler.

    The bodies are given by inertial parameters that enter linearly, so that a parameter
    correction (masses may be zero) runs through the same recursion: per body, in its joint's
    frame, the mass (n,), the first moment m c (n, 3) and the rotational inertia about the
    joint frame's ORIGIN (n, 3, 3). `base_acceleration` is minus gravity (or zero).
    Forward pass: body velocities and accelerations; backward pass: the wrench the distal
    bodies need, about each joint's origin, projected on the joint axis.
    """
    count, n = qd.shape
    tau = np.empty((count, n))
    z = np.empty((n, 3))
    w = np.zeros(3)
    dw = np.zeros(3)
    acc = np.empty(3)
    h = np.empty((n, 3))
    force = np.empty((n, 3))
    moment = np.empty((n, 3))
    t1 = np.empty(3)
    t2 = np.empty(3)
    t3 = np.empty(3)
    d = np.empty(3)
    iw = np.empty(3)
    idw = np.empty(3)
    for s in range(count):
        for a in range(3):
            w[a] = 0.0
            dw[a] = 0.0
            acc[a] = base_acceleration[a]
        for i in range(n):
            rot = rotations[s, i]
            _rotate(rot, axes[i], t1)
            for a in range(3):
                z[i, a] = t1[a]
                d[a] = origins[s, i, a] - (origins[s, i - 1, a] if i > 0 else 0.0)
            # Origin acceleration from the previous body's motion (w, dw still of body i-1).
            _cross(dw, d, t1)
            _cross(w, d, t2)
            _cross(w, t2, t3)
            for a in range(3):
                acc[a] += t1[a] + t3[a]
            if prismatic[i]:
                _cross(w, z[i], t1)
                for a in range(3):
                    acc[a] += z[i, a] * qdd[s, i] + 2.0 * t1[a] * qd[s, i]
            else:
                _cross(w, z[i], t1)
                for a in range(3):
                    dw[a] += z[i, a] * qdd[s, i] + t1[a] * qd[s, i]
                    w[a] += z[i, a] * qd[s, i]
            # Body i: first moment and inertia (about its origin) in the base frame.
            _rotate(rot, moments[i], t1)
            for a in range(3):
                h[i, a] = t1[a]
            _cross(w, t1, t2)
            _cross(w, t2, t3)
            _cross(dw, t1, t2)
            for a in range(3):
                force[i, a] = masses[i] * acc[a] + t2[a] + t3[a]
            # I_w = R I R^T applied to w and dw, without forming I_w.
            for a in range(3):
                t2[a] = rot[0, a] * w[0] + rot[1, a] * w[1] + rot[2, a] * w[2]
                t3[a] = rot[0, a] * dw[0] + rot[1, a] * dw[1] + rot[2, a] * dw[2]
            for a in range(3):
                iw[a] = inertias[i, a, 0] * t2[0] + inertias[i, a, 1] * t2[1] \
                    + inertias[i, a, 2] * t2[2]
                idw[a] = inertias[i, a, 0] * t3[0] + inertias[i, a, 1] * t3[1] \
                    + inertias[i, a, 2] * t3[2]
            _rotate(rot, iw, t2)
            _rotate(rot, idw, t3)
            _cross(w, t2, iw)
            _cross(t1, acc, idw)
            for a in range(3):
                moment[i, a] = t3[a] + iw[a] + idw[a]
        # Backward: accumulate the distal wrench, moments about each joint's origin.
        total_f = np.zeros(3)
        total_m = np.zeros(3)
        for i in range(n - 1, -1, -1):
            if i < n - 1:
                # Move the accumulated moment from origin i+1 to origin i.
                for a in range(3):
                    d[a] = origins[s, i + 1, a] - origins[s, i, a]
                _cross(d, total_f, t1)
                for a in range(3):
                    total_m[a] += t1[a]
            for a in range(3):
                total_f[a] += force[i, a]
                total_m[a] += moment[i, a]
            if prismatic[i]:
                tau[s, i] = z[i, 0] * total_f[0] + z[i, 1] * total_f[1] + z[i, 2] * total_f[2]
            else:
                tau[s, i] = z[i, 0] * total_m[0] + z[i, 1] * total_m[1] + z[i, 2] * total_m[2]
    return tau


@numba.njit(cache=True)
def mass_matrices(rotations: np.ndarray, origins: np.ndarray, axes: np.ndarray,
                  prismatic: np.ndarray, masses: np.ndarray, moments: np.ndarray,
                  inertias: np.ndarray) -> np.ndarray:
    """Return M(q) (N, n, n) by composite rigid bodies, the bodies as newton_euler takes them.

    Bodies k..n-1 are summed into one composite about the base origin (mass, first moment,
    inertia: additive there). Column j is the composite's momentum for a unit rate of joint j
    (revolute: w = z_j, v_0 = o_j x z_j; prismatic: w = 0, v_0 = z_j), projected on each joint
    i <= j: z_i . (L_0 - o_i x p) (revolute) or z_i . p (prismatic).
    """
    count, n = rotations.shape[0], rotations.shape[1]
    out = np.empty((count, n, n))
    z = np.empty((n, 3))
    c_mass = np.empty(n)
    c_first = np.empty((n, 3))
    c_inertia = np.empty((n, 3, 3))
    h = np.empty(3)
    v0 = np.empty(3)
    w = np.empty(3)
    lin = np.empty(3)
    ang = np.empty(3)
    t1 = np.empty(3)
    t2 = np.empty(3)
    first = np.empty(3)
    inertia = np.empty((3, 3))
    for s in range(count):
        mass_sum = 0.0
        first[:] = 0.0
        inertia[:, :] = 0.0
        for k in range(n - 1, -1, -1):
            rot = rotations[s, k]
            o = origins[s, k]
            _rotate(rot, axes[k], t1)
            for a in range(3):
                z[k, a] = t1[a]
            _rotate(rot, moments[k], h)
            m = masses[k]
            # Inertia about o_k in the base frame, R I R^T, then moved to the base origin.
            bh = o[0] * h[0] + o[1] * h[1] + o[2] * h[2]
            bb = o[0] * o[0] + o[1] * o[1] + o[2] * o[2]
            for a in range(3):
                for b in range(3):
                    acc = 0.0
                    for c in range(3):
                        for d in range(3):
                            acc += rot[a, c] * inertias[k, c, d] * rot[b, d]
                    acc += -m * o[a] * o[b] - o[a] * h[b] - h[a] * o[b]
                    if a == b:
                        acc += m * bb + 2.0 * bh
                    inertia[a, b] += acc
                first[a] += m * o[a] + h[a]
            mass_sum += m
            c_mass[k] = mass_sum
            for a in range(3):
                c_first[k, a] = first[a]
                for b in range(3):
                    c_inertia[k, a, b] = inertia[a, b]
        for j in range(n):
            if prismatic[j]:
                for a in range(3):
                    w[a] = 0.0
                    v0[a] = z[j, a]
            else:
                for a in range(3):
                    w[a] = z[j, a]
                _cross(origins[s, j], z[j], v0)
            _cross(w, c_first[j], t1)
            _cross(c_first[j], v0, t2)
            for a in range(3):
                lin[a] = c_mass[j] * v0[a] + t1[a]
                ang[a] = t2[a] + c_inertia[j, a, 0] * w[0] + c_inertia[j, a, 1] * w[1] \
                    + c_inertia[j, a, 2] * w[2]
            for i in range(j + 1):
                if prismatic[i]:
                    value = z[i, 0] * lin[0] + z[i, 1] * lin[1] + z[i, 2] * lin[2]
                else:
                    _cross(origins[s, i], lin, t1)
                    value = 0.0
                    for a in range(3):
                        value += z[i, a] * (ang[a] - t1[a])
                out[s, i, j] = value
                out[s, j, i] = value
    return out


@numba.njit(cache=True)
def spd_inverse(a: np.ndarray) -> np.ndarray:
    """Return the inverse of a symmetric positive definite matrix (m, m) by Cholesky."""
    m = a.shape[0]
    out = np.empty((m, m))
    spd_inverse_into(a, out, np.empty((m, m)), np.empty((m, m)))
    return out


@numba.njit(cache=True)
def spd_inverse_into(a: np.ndarray, out: np.ndarray, low: np.ndarray, inv_low: np.ndarray
                     ) -> None:
    """Write the inverse of the SPD matrix a (m, m) into out; low, inv_low: (m, m) work arrays.

    (The allocation-free form for per-sample loops.)
    """
    m = a.shape[0]
    low[:, :] = 0.0
    for i in range(m):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            if i == j:
                low[i, i] = np.sqrt(max(s, 1e-300))
            else:
                low[i, j] = s / low[j, j]
    # inv(L) by forward substitution, then inv(A) = inv(L)^T inv(L).
    inv_low[:, :] = 0.0
    for j in range(m):
        inv_low[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for k in range(j, i):
                s -= low[i, k] * inv_low[k, j]
            inv_low[i, j] = s / low[i, i]
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, m):
                s += inv_low[k, i] * inv_low[k, j]
            out[i, j] = s
            out[j, i] = s


@numba.njit(cache=True)
def spd_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return x with a x = b for a symmetric positive definite a (m, m) and b (m,)."""
    inverse = spd_inverse(a)
    m = b.shape[0]
    x = np.zeros(m)
    for i in range(m):
        for j in range(m):
            x[i] += inverse[i, j] * b[j]
    return x


@numba.njit(cache=True)
def symmetric_eigen(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return eigenvalues (m,) and eigenvectors (columns, (m, m)) of a symmetric matrix.

    Cyclic Jacobi rotations (numba's LAPACK bindings need scipy; for the m <= 6 matrices here a
    few sweeps are exact to rounding). Eigenvalues in no particular order.
    """
    m = a.shape[0]
    w = a.copy()
    vectors = np.eye(m)
    for _ in range(50):
        off = 0.0
        for i in range(m):
            for j in range(i + 1, m):
                off += w[i, j] * w[i, j]
        if off <= 1e-30 * (1.0 + np.sum(w * w)):
            break
        for p in range(m):
            for q in range(p + 1, m):
                if w[p, q] == 0.0:
                    continue
                theta = (w[q, q] - w[p, p]) / (2.0 * w[p, q])
                t = np.sign(theta) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta == 0.0:
                    t = 1.0
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(m):   # columns p, q
                    wkp, wkq = w[k, p], w[k, q]
                    w[k, p] = c * wkp - s * wkq
                    w[k, q] = s * wkp + c * wkq
                for k in range(m):   # rows p, q
                    wpk, wqk = w[p, k], w[q, k]
                    w[p, k] = c * wpk - s * wqk
                    w[q, k] = s * wpk + c * wqk
                for k in range(m):
                    vkp, vkq = vectors[k, p], vectors[k, q]
                    vectors[k, p] = c * vkp - s * vkq
                    vectors[k, q] = s * vkp + c * vkq
    values = np.empty(m)
    for i in range(m):
        values[i] = w[i, i]
    return values, vectors
