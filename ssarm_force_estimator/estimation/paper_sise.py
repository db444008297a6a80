"""The paper's method: TDE (eqs. 10-16) and Algorithm 1 (SISE) transcribed as printed.

x = tau (n joint torques), A = C = I, B = M* = [M_bar I] (n x 2n), u = [d; delta h_bar] (2n),
R_w, R_v the noise variances (eq. 34) and M_bar eq. 31. Algorithm 1 needs the inverse of
B^T C^T O^-1 C B (2n x 2n) whose rank is n: it is singular for every M_bar, O (rank(CB) = n < 2n,
so Gillijns and De Moor's condition rank(CG) = dim u fails). We detect it, say so, and use the
Moore-Penrose pseudo-inverse, which is what makes the printed recursion computable at all. Then:
- H = (B^T O^-1 B)^+ B^T O^-1 = B^+ for every O (B has full row rank), so B H = I,
- T = [A B] Q [C 0]^T = P^x + B P^ux = 0, hence L = 0 and x_{k+1} = y_{k+1}: no filtering,
- P^x_{k+1} = S - 0 + R_w = (R_w + R_v) + R_w = R_v + 2 R_w after one step: the paper's eq. 24,
- the split of delta tau into d and delta h_bar is B^+'s: d = M_bar (M_bar^2 + I)^-1 delta y.
The force follows from eq. 10: J_k^T F_k = J_{k-1}^T F_{k-1} + M_bar (qdd_k - qdd_{k-1} - d_k),
starting from F_0 = 0, mapped to the wrench components by damped least squares. This mode ignores
`compensation` and `calibration` (the paper has neither); qdd comes from the acceleration filter.
"""

from __future__ import annotations

import warnings

import numpy as np

from ssarm_force_estimator.estimation.compensation import Signals
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.projection import dls, input_matrix

INITIAL_COVARIANCE = 1e3   # p_0 of Algorithm 1 ("a large positive value")


def rank_report(b: np.ndarray, c: np.ndarray) -> tuple[int, int]:
    """Return (rank(C B), input dimension) for the input matrix B and output matrix C."""
    return int(np.linalg.matrix_rank(c @ b)), b.shape[1]


def truncated_pinv(matrix: np.ndarray, rank: int) -> np.ndarray:
    """Pseudo-inverse of a symmetric PSD matrix keeping only its `rank` largest eigenvalues.

    The rank is known (rank(C B) = n), so the null space is cut explicitly rather than by a
    floating-point tolerance (numpy's default pinv happens to give the same result here). The
    printed recursion is unstable for another reason, see `symmetrize` in Algorithm1.
    """
    values, vectors = np.linalg.eigh(matrix)
    keep = vectors[:, -rank:]
    return (keep / values[-rank:]) @ keep.T


class Algorithm1:
    """Algorithm 1 of the paper, one iteration per new measurement, literally."""

    def __init__(self, m_bar: np.ndarray, r_w: np.ndarray, r_v: np.ndarray,
                 p0: float = INITIAL_COVARIANCE, symmetrize: bool = True) -> None:
        n = m_bar.shape[0]
        self.symmetrize = symmetrize
        self.n = n
        self.a = np.eye(n)
        self.c = np.eye(n)
        self.b = np.hstack([np.diag(m_bar), np.eye(n)])
        self.r_w = np.diag(r_w)
        self.r_v = np.diag(r_v)
        self.p0 = p0
        self.rank, self.input_dim = rank_report(self.b, self.c)
        self.rank_deficient = self.rank < self.input_dim
        self.x = None
        self.p = None
        self.y_prev = None

    def start(self, y0: np.ndarray) -> None:
        """Initialise: x_0 = E(x_0) (the first reading), P_0 = p_0 I."""
        self.x = np.array(y0, dtype=float)
        self.p = self.p0 * np.eye(self.n)
        self.y_prev = np.array(y0, dtype=float)

    def step(self, y_next: np.ndarray) -> np.ndarray:
        """Run iteration k with y_k = the previous reading and y_{k+1} = `y_next`; return u_k."""
        a, b, c, r_w, r_v = self.a, self.b, self.c, self.r_w, self.r_v
        p, x = self.p, self.x
        o = c @ p @ c.T + c @ r_w @ c.T + r_v
        o_inv = np.linalg.inv(o)
        gram = b.T @ c.T @ o_inv @ c @ b
        inverse = (truncated_pinv(gram, self.rank) if self.rank_deficient
                   else np.linalg.inv(gram))
        h = inverse @ b.T @ c.T @ o_inv
        p_u = h @ o @ h.T
        p_ux = -h @ c @ a @ p
        q = np.block([[p, p_ux.T], [p_ux, p_u]])
        ab = np.hstack([a, b])
        c0 = np.hstack([c, np.zeros_like(b)])
        s = ab @ q @ ab.T
        t = ab @ q @ c0.T
        u_mat = c0 @ q @ c0.T + r_v
        gain = t @ np.linalg.inv(u_mat)
        u_hat = h @ (y_next - c @ a @ x)
        self.x = a @ x + b @ u_hat + gain @ (self.y_prev - c @ x)
        p_next = s - gain @ u_mat.T + r_w
        # Symmetrise: exact in exact arithmetic, but the printed recursion doubles any
        # antisymmetric part of P^x every step (S = O - P^T once B H = I), so without this
        # rounding errors overflow within a few hundred steps.
        self.p = 0.5 * (p_next + p_next.T) if self.symmetrize else p_next
        self.y_prev = np.array(y_next, dtype=float)
        self.last_gain = gain
        return u_hat


class PaperEstimator(Estimator):
    """Eqs. 10-16 + Algorithm 1 (pseudo-inverse), force from eqs. 10 and 13."""

    form = 'acceleration'

    def __init__(self, model, config) -> None:
        config = config.replace(compensation='none', calibration='off', calibrating=False,
                                tare_duration=0.0)
        super().__init__(model, config)
        self.pipeline.keep_acceleration = True
        self.algorithm = Algorithm1(self.m_bar, self.r_w, self.r_v)
        if self.algorithm.rank_deficient:
            warnings.warn(
                f'paper method: rank(C B) = {self.algorithm.rank} < {self.algorithm.input_dim} '
                f'(input dimension): Algorithm 1 is singular as printed; using the pseudo-'
                f'inverse, which makes x_hat = y (no filtering) and P^x = R_v + 2 R_w (eq. 24)',
                stacklevel=2)

    def _method_restart(self) -> None:
        self._started = False

    def _method_flags(self) -> tuple[str, ...]:
        return ('rank_deficient',) if self.algorithm.rank_deficient else ()

    def tare(self) -> None:
        """Set F_ext = 0 now (Algorithm 1's initial condition)."""
        self._tau_ext = np.zeros(self.n)
        self._last_wrench = np.zeros(6)

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        g_all = input_matrix(sig.jacobian[start:stop], self.indices)
        tau = sig.tau[start:stop]
        qdd = sig.qdd[start:stop]
        count = stop - start
        ext = np.empty((count, self.n))
        k0 = 0
        alg = self.algorithm
        if not self._started:
            alg.start(tau[0])
            self._tau_ext = np.zeros(self.n)
            self._qdd_prev = qdd[0]
            ext[0] = self._tau_ext
            self._started = True
            k0 = 1
        tau_ext = self._tau_ext
        qdd_prev = self._qdd_prev
        n = self.n
        for k in range(k0, count):
            u_hat = alg.step(tau[k])
            d_hat = u_hat[:n]
            tau_ext = tau_ext + self.m_bar * (qdd[k] - qdd_prev - d_hat)
            qdd_prev = qdd[k]
            ext[k] = tau_ext
        self._tau_ext = tau_ext
        self._qdd_prev = qdd_prev
        weight = 1.0 / self.r_v
        forces, gain, singular = dls(g_all, ext, weight, self.config.singular_threshold)
        self._last_cov = (gain[-1] * np.diag(alg.p)) @ gain[-1].T
        return forces, singular
