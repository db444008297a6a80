"""Discrete first-order filters and a vectorised linear-recurrence scan shared by all methods.

The acceleration filter is the first-order filtered derivative of the measured velocity,
    qdd_f[k] = a qdd_f[k-1] + (1 - a) (qd[k] - qd[k-1]) / dt[k],   a = exp(-2 pi fc dt[k]),
i.e. s / (1 + s / (2 pi fc)) applied to qd. Its delay at low frequency is 1 / (2 pi fc) (8.0 ms
at fc = 20 Hz) plus half a sample from the backward difference; every other signal that enters a
residual goes through the same low-pass, so the residual is delay-matched (see docs/estimator.md).
"""

from __future__ import annotations

import math

import numpy as np


def lowpass_alpha(dt: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Return the pole a = exp(-2 pi fc dt) of a first-order low-pass for each step dt."""
    return np.exp(-2.0 * math.pi * cutoff_hz * np.asarray(dt, dtype=float))


def linear_scan(a: np.ndarray, b: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """Return y with y[k] = a[k] y[k-1] + b[k] and y[-1] = y0, for a (N,) and b (N, ...).

    Computed by recursive doubling (log2 N vectorised passes), so a whole recording is filtered
    without a Python loop. Only products of the a's (all in [0, 1]) are formed: no growth.
    """
    n = b.shape[0]
    if n == 1:    # the per-sample path: no copies
        return np.asarray(a, dtype=float).reshape((1,) + (1,) * (b.ndim - 1)) * y0 + b
    b = np.array(b, dtype=float, copy=True)
    if n == 0:
        return b
    shape = (n,) + (1,) * (b.ndim - 1)
    a = np.array(a, dtype=float, copy=True).reshape(shape)
    b[0] = b[0] + a[0] * y0
    a[0] = 0.0
    step = 1
    while step < n:
        b[step:] = b[step:] + a[step:] * b[:-step]
        a[step:] = a[step:] * a[:-step]
        step *= 2
    return b


def lowpass(x: np.ndarray, alpha: np.ndarray, y_prev: np.ndarray) -> np.ndarray:
    """First-order low-pass y[k] = a[k] y[k-1] + (1 - a[k]) x[k] over the leading axis."""
    shape = (x.shape[0],) + (1,) * (x.ndim - 1)
    return linear_scan(alpha, (1.0 - alpha).reshape(shape) * x, y_prev)


def derivative(x: np.ndarray, dt: np.ndarray, alpha: np.ndarray, x_prev: np.ndarray,
               y_prev: np.ndarray) -> np.ndarray:
    """Filtered derivative y[k] = a y[k-1] + (1 - a) (x[k] - x[k-1]) / dt[k]."""
    previous = np.concatenate([x_prev[None], x[:-1]], axis=0)
    shape = (x.shape[0],) + (1,) * (x.ndim - 1)
    return linear_scan(alpha, ((1.0 - alpha) / dt).reshape(shape) * (x - previous), y_prev)


def lowpass_noise_factor(alpha: float, order: int = 1) -> float:
    """Return var(filtered) / var(input) of `order` cascaded first-order sections, white input."""
    if order == 1:
        return (1.0 - alpha) / (1.0 + alpha)
    # Two equal poles: sum_k ((1 - a)^2 (k + 1) a^k)^2 = (1 - a)^4 (1 + a^2) / (1 - a^2)^3.
    return (1.0 - alpha) ** 4 * (1.0 + alpha * alpha) / (1.0 - alpha * alpha) ** 3
