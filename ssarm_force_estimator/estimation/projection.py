"""Damped least squares from joint residual torques to the estimable wrench components."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation import kernels


def input_matrix(jacobian: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """Return G = J^T S (..., n, m): how the selected wrench components enter the joints."""
    return np.swapaxes(jacobian[..., list(indices), :], -1, -2)


def smallest_singular_value(g: np.ndarray) -> np.ndarray:
    """Return the smallest singular value of each G (..., n, m) (m <= n)."""
    g = np.asarray(g, dtype=float)
    rows = np.ascontiguousarray(g.reshape(-1, *g.shape[-2:]))
    return kernels.smallest_singular_values(rows).reshape(g.shape[:-2])


def damping(g: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the variable damping mu^2 = max(0, eps^2 - sigma_min^2) and the singular flags."""
    sigma = smallest_singular_value(g)
    mu2 = np.maximum(threshold * threshold - sigma * sigma, 0.0)
    return mu2, sigma < threshold


def dls(g: np.ndarray, residual: np.ndarray, weight: np.ndarray, threshold: float
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve G w = r for w by weighted damped least squares, batched over the leading axis.

    w = (G^T W G + mu^2 wbar I)^-1 G^T W r with W = diag(weight) (inverse noise variances) and
    wbar their mean, so the damping is in the same units as the weighted normal matrix. Returns
    the components, the gain matrices (..., m, n) and the singular flags.
    """
    mu2, singular = damping(g, threshold)
    gtw = np.swapaxes(g, -1, -2) * weight
    normal = gtw @ g
    m = g.shape[-1]
    normal = normal + (mu2 * float(np.mean(weight)))[..., None, None] * np.eye(m)
    gain = np.linalg.solve(normal, gtw)
    return np.einsum('...mn,...n->...m', gain, residual), gain, singular
