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
    `joint_torque` (n,) is the external joint torque estimate, N m per joint in chain order:
    the tared, low-passed joint residual (measured minus model torque) the wrench is fitted
    to. It shows a contact anywhere on the arm, where the tool wrench cannot.
    """

    stamp: float
    wrench: np.ndarray
    valid: bool
    covariance: np.ndarray
    estimated: np.ndarray
    frame: str = 'base'
    flags: tuple[str, ...] = field(default_factory=tuple)
    joint_torque: np.ndarray | None = None

    @property
    def covariance_trace(self) -> float:
        """Return the trace of the wrench covariance."""
        return float(np.trace(self.covariance))
