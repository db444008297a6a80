"""Beyond the paper: a Kalman filter of the wrench (random walk) on the compensated residual.

Measurement: rho_k = G_k F_k + v_k with G_k = J_k^T S, v the (low-passed) joint noise of
variance R = r_v * (filter factor) per joint; model: F_k = F_{k-1} + w_k, var w = q_F I, with
q_F = force_rate^2 dt. Unlike the unbiased input estimate of SISE (which must follow an
arbitrary input and so cannot average), the random-walk prior gives each direction of F its own
bandwidth: directions J^T barely reaches (small singular values, the 4-DOF arm has one at
~0.13 m) are smoothed more, well-measured ones follow fast. The same residual pipeline, tare
and calibration as the other methods.
"""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.compensation import Signals
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.kernels import acceleration_kalman, random_walk_kalman
from ssarm_force_estimator.estimation.projection import damping, input_matrix

NOMINAL_DT = 1e-3


class KalmanEstimator(Estimator):
    """Random-walk Kalman filter of the wrench components on the joint residual."""

    form = 'acceleration'   # one RNEA per sample (the momentum form needs M(q) as well)

    _indices_array: np.ndarray | None = None

    def _method_restart(self) -> None:
        self._started = False

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        g_all = input_matrix(sig.jacobian[start:stop], self.indices)
        _, singular = damping(g_all, self.config.singular_threshold)
        out = np.empty((stop - start, self.m))
        k0 = 0
        if not self._started:
            self._force, self._p = self._first_estimate(g_all[0], rho[0])
            out[0] = self._force
            self._started = True
            k0 = 1
        forces, self._force, self._p = random_walk_kalman(
            np.ascontiguousarray(g_all[k0:]), np.ascontiguousarray(rho[k0:]),
            self._measurement_variance(), self._q_f, self._force, self._p)
        out[k0:] = forces
        self._last_cov = self._p
        return out, singular

    @property
    def _q_f(self) -> float:
        """Variance of the wrench's random walk per (nominal) sample."""
        return float(self.config.force_rate ** 2 * NOMINAL_DT)

    def _steady_run(self, dt: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if not self._started:
            return None
        arguments = self.pipeline.steady_arguments(dt, self.theta)
        if arguments is None:
            return None
        if self._indices_array is None:
            self._indices_array = np.array(self.indices, dtype=np.int64)
        wrench, singular, self._force, self._p, last_raw = acceleration_kalman(
            np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float),
            np.ascontiguousarray(tau, dtype=float), dt, *arguments, self.r_tare,
            self._indices_array, self._measurement_variance(), self._q_f, self._force, self._p,
            self.config.singular_threshold)
        self._last_cov = self._p
        return wrench, singular, last_raw
