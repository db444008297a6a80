"""Well-posed TDE+SISE: the force increment is the unknown input, entering through J^T.

State s_k (n): the delay-matched joint residual tau_model - tau (compensation.py), which is
J^T F plus whatever the model misses. With the wrench components F (m <= n) of the tool:

    s_k = s_{k-1} + (G_k - G_{k-1}) F_{k-1} + G_k dF_k + w_k,   G_k = J_k^T S   (n x m)
    rho_k = s_k + v_k                                            (the measured residual)

A = C = I and the unknown input dF_k enters through G_k, so rank(C G_k) = rank(J_k^T S) = m
whenever the arm is away from a singularity: the input is identifiable, which is exactly
the condition of Gillijns and De Moor (2007) that the paper's B = [M_bar I] violates
(rank n of 2n). Near a singularity the input gain is damped (damped least squares).
The filter below is theirs: unbiased minimum-variance input estimate, then the state update
with K = P^- R~^-1, and the exact error covariance of that update.
"""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.compensation import Signals
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.projection import damping, input_matrix


class GillijnsDeMoorFilter:
    """Input and state estimation for x_k = x_{k-1} + u_k + G_k d_k + w_k, y_k = x_k + v_k."""

    def __init__(self, q: np.ndarray, r: np.ndarray, threshold: float) -> None:
        self.q = np.diag(q)
        self.r = np.diag(r)
        self.threshold = threshold
        self.x = None
        self.p = None

    def start(self, x0: np.ndarray, p0: np.ndarray) -> None:
        """Set the state and its covariance."""
        self.x = np.array(x0, dtype=float)
        self.p = np.array(p0, dtype=float)

    def step(self, y: np.ndarray, u: np.ndarray, g: np.ndarray, mu2: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray]:
        """One step; return the input estimate d_k and its covariance (m x m)."""
        n = self.x.shape[0]
        x_prior = self.x + u
        p_prior = self.p + self.q
        r_tilde = p_prior + self.r
        r_inv = np.linalg.inv(r_tilde)
        gt_ri = g.T @ r_inv
        normal = gt_ri @ g
        if mu2 > 0.0:
            normal = normal + mu2 * np.trace(r_inv) / n * np.eye(g.shape[1])
        p_d = np.linalg.inv(normal)
        gain_d = p_d @ gt_ri
        d = gain_d @ (y - x_prior)
        x_star = x_prior + g @ d
        k = p_prior @ r_inv
        self.x = x_star + k @ (y - x_star)
        gm = g @ gain_d
        psi = np.eye(n) - gm
        left = (np.eye(n) - k) @ psi
        lam = (np.eye(n) - k) @ gm + k
        self.p = left @ p_prior @ left.T + lam @ self.r @ lam.T
        return d, p_d


class SiseEstimator(Estimator):
    """TDE + Gillijns-De Moor SISE on the compensated, delay-matched joint residual."""

    form = 'acceleration'

    def __init__(self, model, config) -> None:
        self.filter = None
        super().__init__(model, config)
        variance = self._measurement_variance()
        self.filter = GillijnsDeMoorFilter(self.r_w, variance, config.singular_threshold)

    def _method_restart(self) -> None:
        self._started = False

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        g_all = input_matrix(sig.jacobian[start:stop], self.indices)
        mu2_all, singular = damping(g_all, self.config.singular_threshold)
        count = stop - start
        out = np.empty((count, self.m))
        k0 = 0
        filt = self.filter
        if not self._started:
            self._force, self._cov = self._first_estimate(g_all[0], rho[0])
            self._g_prev = g_all[0]
            filt.start(rho[0], np.diag(self._measurement_variance()))
            out[0] = self._force
            self._started = True
            k0 = 1
        force = self._force
        g_prev = self._g_prev
        cov = self._cov
        for k in range(k0, count):
            g = g_all[k]
            u = (g - g_prev) @ force
            d, cov_d = filt.step(rho[k], u, g, float(mu2_all[k]))
            force = force + d
            cov = cov_d
            out[k] = force
            g_prev = g
        self._force = force
        self._g_prev = g_prev
        self._cov = cov
        self._last_cov = cov
        return out, singular
