"""Baseline: the generalized-momentum observer on the nominal URDF (De Luca and Mattone 2005).

r = K (p - p0 - integral(tau + C^T qd - G + r) dt) with p = M(q) qd obeys r' = K (tau_ext - r):
a first-order filter of the external joint torque tau_ext = J^T F, built without accelerations.
Here K = 2 pi cutoff and the exact discretisation of that filter is used (compensation.py, form
`momentum`); the wrench is the damped least-squares solution of J^T S F = r - r_tare + L[Y] theta.
orocos KDL's ChainExternalWrenchEstimator is the same observer (SVD pseudo-inverse of J^T).
"""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.compensation import Signals
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.projection import dls, input_matrix


class MomentumObserverEstimator(Estimator):
    """Momentum observer + damped least squares; always uses the full nominal model."""

    form = 'momentum'

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        g = input_matrix(sig.jacobian[start:stop], self.indices)
        variance = self._measurement_variance()
        forces, gain, singular = dls(g, rho, 1.0 / variance, self.config.singular_threshold)
        last = gain[-1]
        self._last_cov = (last * variance) @ last.T
        return forces, singular
