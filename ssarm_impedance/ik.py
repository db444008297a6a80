"""Damped-least-squares tool-position IK with a null-space task (tool pointing, rest pose).

The primary task is the tool position (3 of the arm's joints' worth); the remaining freedom of a
redundant arm (the SS-arm III has 4 joints) minimises, by gradient descent projected into the null
space of the position Jacobian,

    h(q) = w_o / 2 |a(q) - a_d|^2 + w_r / 2 |q - q_rest|^2 + limit barrier,

where a(q) is the tool's z axis (the axis of the last link) and a_d the desired pointing direction
(straight down for wiping a table). Joint limits are respected by a barrier in h near the limits
and a hard clamp with a margin; the joint step per call is limited.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.model.spatial import cross


@dataclass(frozen=True)
class IkConfig:
    """Tuning of :class:`PositionIK` (SI units)."""

    damping: float = 0.02               # largest DLS damping lambda [m], near singularities
    singular_threshold: float = 0.05    # smallest singular value [m] below which damping ramps in
    nullspace_gain: float = 0.2         # step along -grad h per call (scaled by the projector)
    orientation_weight: float = 1.0     # w_o
    rest_weight: float = 0.05           # w_r [1/rad^2]
    rest_pose: tuple[float, ...] = ()   # q_rest; empty: no rest-pose term
    pointing: tuple[float, float, float] = (0.0, 0.0, -1.0)  # a_d, desired tool z axis
    limit_margin: float = 0.05          # [rad] kept away from each joint limit
    limit_barrier: float = 0.2          # [rad] width of the barrier zone inside the margin
    max_joint_step: float = 0.01        # [rad] largest change of any joint per iteration
    max_iterations: int = 2
    tolerance: float = 1e-6             # [m] position residual that ends the iterations


@dataclass
class IkResult:
    """Outcome of one :meth:`PositionIK.solve` call."""

    q: np.ndarray
    position: np.ndarray          # tool position at q (first-order after the last iteration)
    error: float                  # residual |target - position| [m]
    iterations: int
    limited: bool = False         # a joint limit or the step limit was active
    tilt: float = field(default=0.0)  # angle between tool axis and the pointing direction [rad]




class PositionIK:
    """Tool-position IK on a :class:`RobotModel`, warm-started from the previous solution."""

    def __init__(self, model: RobotModel, config: IkConfig | None = None) -> None:
        self.model = model
        self.config = config or IkConfig()
        self.configure(self.config)

    def configure(self, config: IkConfig) -> None:
        """Apply new tuning (validated by :func:`validate_ik_config`)."""
        reasons = validate_ik_config(config, self.model)
        if reasons:
            raise ValueError('; '.join(reasons))
        self.config = config
        self._lo = self.model.lower + config.limit_margin
        self._hi = self.model.upper - config.limit_margin
        self._eye = np.eye(self.model.n)
        self._rest = np.asarray(config.rest_pose, dtype=float) if config.rest_pose else None
        axis = np.asarray(config.pointing, dtype=float)
        self._pointing = axis / np.linalg.norm(axis)

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """Return q clamped into the joint limits less the margin."""
        return np.minimum(np.maximum(q, self._lo), self._hi)

    def tool(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the tool position and tool z axis at q."""
        pose = self.model.fk(q)
        return pose[:3, 3].copy(), pose[:3, 2].copy()

    def tilt(self, q: np.ndarray) -> float:
        """Angle between the tool axis and the configured pointing direction [rad]."""
        _, axis = self.tool(q)
        return float(np.arccos(np.clip(axis @ self._pointing, -1.0, 1.0)))

    def _secondary_gradient(self, q: np.ndarray, axis: np.ndarray,
                            jac_ang: np.ndarray) -> np.ndarray:
        cfg = self.config
        # d a / d q_i = w_i x a for a revolute joint with world axis w_i.
        da = cross(jac_ang.T, axis)                      # (n, 3)
        grad = cfg.orientation_weight * (da @ (axis - self._pointing))
        if self._rest is not None:
            grad = grad + cfg.rest_weight * (q - self._rest)
        # Barrier: quadratic penalty inside limit_barrier of the (margin-reduced) limits.
        width = cfg.limit_barrier
        low = np.minimum(q - self._lo - width, 0.0)
        high = np.maximum(q - self._hi + width, 0.0)
        grad = grad + (low + high) / (width * width)
        return grad

    def solve(self, q_seed: np.ndarray, target: np.ndarray,
              iterations: int | None = None) -> IkResult:
        """Move from q_seed towards the joint values that put the tool at target."""
        cfg = self.config
        q = self.clamp(np.asarray(q_seed, dtype=float).copy())
        target = np.asarray(target, dtype=float)
        limited = False
        steps = cfg.max_iterations if iterations is None else iterations
        done = 0
        position = axis = None
        for _ in range(max(steps, 1)):
            pose, jac = self.model.fk_and_jacobian(q)
            position, axis = pose[:3, 3], pose[:3, 2]
            error_vec = target - position
            if done > 0 and math.sqrt(float(error_vec @ error_vec)) < cfg.tolerance:
                break
            jl, ja = jac[:3], jac[3:]
            u, s, vt = np.linalg.svd(jl, full_matrices=False)
            # Damping ramps in below the threshold singular value (Nakamura, Chiaverini).
            sigma_min = s[-1]
            lam2 = 0.0
            if sigma_min < cfg.singular_threshold:
                lam2 = (1.0 - (sigma_min / cfg.singular_threshold) ** 2) * cfg.damping ** 2
            inv_s = s / (s * s + lam2)
            primary = vt.T @ (inv_s * (u.T @ error_vec))
            # Null-space projector of the (undamped) position Jacobian.
            projector = self._eye - vt.T @ vt
            secondary = -cfg.nullspace_gain * (projector @ self._secondary_gradient(q, axis, ja))
            dq = primary + secondary
            biggest = float(np.max(np.abs(dq)))
            if biggest > cfg.max_joint_step:
                dq *= cfg.max_joint_step / biggest
                limited = True
            unclamped = q + dq
            q_new = self.clamp(unclamped)
            limited |= bool(np.any(q_new != unclamped))
            # First-order prediction of the new tool position and axis (exact to O(dq^2)).
            position = position + jl @ (q_new - q)
            axis = axis + cross(ja @ (q_new - q), axis)
            q = q_new
            done += 1
        tilt = float(np.arccos(np.clip(axis @ self._pointing / np.linalg.norm(axis), -1.0, 1.0)))
        return IkResult(q=q, position=np.array(position),
                        error=float(np.linalg.norm(target - position)),
                        iterations=done, limited=limited, tilt=tilt)

def validate_ik_config(config: IkConfig, model: RobotModel) -> list[str]:
    """Return the reasons why an IK configuration is unusable for model (empty: accepted)."""
    reasons = []
    positive = {'damping': config.damping, 'singular_threshold': config.singular_threshold,
                'limit_barrier': config.limit_barrier, 'max_joint_step': config.max_joint_step,
                'tolerance': config.tolerance}
    for name, value in positive.items():
        if not (np.isfinite(value) and value > 0.0):
            reasons.append(f'ik.{name} must be finite and > 0, got {value}')
    non_negative = {'nullspace_gain': config.nullspace_gain,
                    'orientation_weight': config.orientation_weight,
                    'rest_weight': config.rest_weight, 'limit_margin': config.limit_margin}
    for name, value in non_negative.items():
        if not (np.isfinite(value) and value >= 0.0):
            reasons.append(f'ik.{name} must be finite and >= 0, got {value}')
    if config.max_iterations < 1:
        reasons.append(f'ik.max_iterations must be >= 1, got {config.max_iterations}')
    if config.rest_pose:
        rest = np.asarray(config.rest_pose, dtype=float)
        if rest.shape != (model.n,) or not np.all(np.isfinite(rest)):
            reasons.append(f'ik.rest_pose must hold {model.n} finite values, got '
                           f'{list(config.rest_pose)}')
        elif np.any(rest < model.lower) or np.any(rest > model.upper):
            reasons.append('ik.rest_pose lies outside the joint limits')
    pointing = np.asarray(config.pointing, dtype=float)
    if pointing.shape != (3,) or not np.all(np.isfinite(pointing)) or \
            np.linalg.norm(pointing) < 1e-9:
        reasons.append(f'ik.pointing must be a non-zero 3-vector, got {list(config.pointing)}')
    if np.isfinite(config.limit_margin) and \
            np.any(model.upper - model.lower <= 2.0 * config.limit_margin):
        reasons.append('ik.limit_margin leaves no joint range')
    return reasons
