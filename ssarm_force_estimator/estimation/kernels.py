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


@numba.njit(cache=True)
def spd_inverse(a: np.ndarray) -> np.ndarray:
    """Return the inverse of a symmetric positive definite matrix (m, m) by Cholesky."""
    m = a.shape[0]
    low = np.zeros((m, m))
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
    inv_low = np.zeros((m, m))
    for j in range(m):
        inv_low[j, j] = 1.0 / low[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for k in range(j, i):
                s -= low[i, k] * inv_low[k, j]
            inv_low[i, j] = s / low[i, i]
    out = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, m):
                s += inv_low[k, i] * inv_low[k, j]
            out[i, j] = s
            out[j, i] = s
    return out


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
