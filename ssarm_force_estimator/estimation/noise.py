"""Velocity-noise identification from a force-free window (the kalman method's R_n).

While the force is known to be zero (free-motion calibration), the unfiltered residual is
e_k = w_k + D_k (n_k - n_{k-1}) + (model error), with n the velocity noise (variance s_j per
joint), D = M(q) / dt and w the joint torque the model does not explain. Its first difference
u_k = e_k - e_{k-1} removes the slowly varying model error. The velocity noise enters u through
the second difference n_k - 2 n_{k-1} + n_{k-2}, whose lag-2 autocovariance is s, so per joint i
  cov(u_i,k, u_i,k-2) = sum_j D_ij^2 s_j    (+ the lag-2 autocovariance of w_k - w_{k-1})
n equations for the n unknowns s. A white w has no lag-2 term. The joint torque in a servoed
arm is not quite white (the servo reacts to the disturbance), so the torque variance itself is
not identified this way: on the simulator var(u) - 6 cov_2 came out negative on one joint.

What the kalman filter needs is the WHITE part W of w (its model: v_k = v_{k-1} + dt M^-1 (...
+ w_k)); slowly varying torque the model does not explain is removed by the differences and is
what the wrench random walk and the tare absorb. For a white w, var(Delta w) = 2 W, so
  var(u_i) = 2 W_i + 6 sum_j D_ij^2 s_j,
and W_i = (var(u_i) - 6 sum_j D_ij^2 s_j) / 2 given s. A non-white (servo-correlated) w has a
smaller var(Delta w) than 2 var(w): its white part is smaller, which is what is estimated; it
is floored at DISTURBANCE_FLOOR of var(u) / 2, and the filter gets the mean over the joints
(disturbance_variance()).
"""

from __future__ import annotations

import numpy as np

DISTURBANCE_FLOOR = 1e-3   # the white torque's variance is at least this share of var(u) / 2


class NoiseStatistics:
    """Accumulate the lag-2 statistics of a residual's difference over chunks; solve for s."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.clear()

    def clear(self) -> None:
        """Forget everything (a new window)."""
        self.count = 0
        self.lag2 = np.zeros(self.n)              # sum u_i,k u_i,k-2
        self.lag0 = np.zeros(self.n)              # sum u_i,k^2
        self.gain = np.zeros((self.n, self.n))    # sum D_ij^2
        self.break_chain()

    def break_chain(self) -> None:
        """The next sample does not follow the last one (a gap or restart)."""
        self._history = np.zeros((0, self.n))     # the last residuals (at most 3)

    def add(self, residual: np.ndarray, mass: np.ndarray, dt: np.ndarray) -> None:
        """Add N consecutive samples: unfiltered residual (N, n), M(q) (N, n, n), dt (N,)."""
        e = np.concatenate([self._history, residual])
        self._history = e[-3:].copy()
        if e.shape[0] < 4:
            return
        u = np.diff(e, axis=0)
        start = e.shape[0] - residual.shape[0]   # u[k] ends at e[k + 1]; count new ones only
        first = max(start - 1, 2)
        self.lag2 += (u[first:] * u[first - 2:-2]).sum(axis=0)
        self.lag0 += (u[first:] * u[first:]).sum(axis=0)
        rows = slice(first + 1 - start, None)    # the samples whose u was counted
        self.gain += ((mass[rows] / dt[rows, None, None]) ** 2).sum(axis=0)
        self.count += u.shape[0] - first

    def velocity_variance(self, floor: float = 1e-12) -> np.ndarray | None:
        """Return the per-joint velocity noise variance s (n,); None below 100 samples."""
        if self.count < 100:
            return None
        solution = np.linalg.lstsq(self.gain / self.count, self.lag2 / self.count, rcond=None)
        return np.maximum(solution[0], floor)

    def disturbance_variance(self, velocity_variance: np.ndarray) -> np.ndarray | None:
        """Return the white joint torque variance W (n,) given s; None below 100 samples."""
        if self.count < 100:
            return None
        variance = self.lag0 / self.count
        noise = 6.0 * (self.gain / self.count) @ np.asarray(velocity_variance, dtype=float)
        floor = DISTURBANCE_FLOOR * 0.5 * variance + 1e-12
        white = np.maximum(0.5 * (variance - noise), floor)
        # One level for every joint, the mean: per joint, what is left of the model error on a
        # poorly modelled joint is not white and makes its own level unreliable (measured on
        # three arms, docs/calibration.md: per joint 6.05 / 2.87 / 2.16 %, the mean 4.98 /
        # 2.97 / 2.16 %, the fixed default 5.31 / 4.00 / 3.22 %). Where the velocity noise's
        # share dominates var(u_i) (heavy links) the level is mostly these floors, i.e. larger
        # than the white torque; the white part alone (the joints' estimates weighted by their
        # precision, a lower bound where none resolves it) was tried and is worse on the
        # SS-arm, whose residual is far from white (A-D 4.31 / 4.77 / 4.75 / 5.32 % -> 6.47 /
        # 7.20 / 7.72 / 8.51 %), better on the Panda (3.73 -> 3.22 %): docs/calibration.md.
        return np.full(self.n, float(np.mean(white)))
