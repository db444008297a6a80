"""The result of one estimator update."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Estimate:
    """Wrench exerted BY THE ENVIRONMENT ON THE TOOL: [force (N); torque (N m)].

    `wrench` is in `frame` ('base' = base_link, 'tool' = tip link). Components the method does
    not estimate are 0 and False in `estimated`. `valid` is False while the estimator starts,
    calibrates or tares, and near a singularity of J^T. `covariance` (6, 6) is the model-based
    covariance of the estimated components (zero rows for the others); `flags` says why.
    """

    stamp: float
    wrench: np.ndarray
    valid: bool
    covariance: np.ndarray
    estimated: np.ndarray
    frame: str = 'base'
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def covariance_trace(self) -> float:
        """Return the trace of the wrench covariance."""
        return float(np.trace(self.covariance))
