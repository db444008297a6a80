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

import numba
import numpy as np

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.model.kernels import chain_frames, symmetric_eigen, tip_jacobian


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
        self._tip_axis = np.ascontiguousarray(self.model.tip_offset[:3, 2])
        # Load (or, on a machine's first run, compile) the kernel now, not in a control cycle.
        middle = 0.5 * (self._lo + self._hi)
        self.solve(middle, self.tool(middle)[0], iterations=1)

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

    def solve(self, q_seed: np.ndarray, target: np.ndarray,
              iterations: int | None = None) -> IkResult:
        """Move from q_seed towards the joint values that put the tool at target."""
        cfg = self.config
        q0 = self.clamp(np.asarray(q_seed, dtype=float).copy())
        steps = cfg.max_iterations if iterations is None else iterations
        rest = self._rest if self._rest is not None else np.zeros(self.model.n)
        q, position, axis, done, limited = dls_ik(
            q0, np.ascontiguousarray(target, dtype=float), self.model.kernel_chain(),
            self._tip_axis, self._lo, self._hi, self._pointing, rest, self._rest is not None,
            max(int(steps), 1), float(cfg.tolerance), float(cfg.singular_threshold),
            float(cfg.damping), float(cfg.nullspace_gain), float(cfg.orientation_weight),
            float(cfg.rest_weight), float(cfg.limit_barrier), float(cfg.max_joint_step))
        cosine = axis @ self._pointing / np.linalg.norm(axis)
        tilt = float(np.arccos(min(max(cosine, -1.0), 1.0)))
        return IkResult(q=q, position=position,
                        error=float(np.linalg.norm(np.asarray(target, dtype=float) - position)),
                        iterations=int(done), limited=bool(limited), tilt=tilt)


@numba.njit(cache=True)
def dls_ik(q: np.ndarray, target: np.ndarray, chain: tuple, tip_axis: np.ndarray,
           lo: np.ndarray, hi: np.ndarray, pointing: np.ndarray, rest: np.ndarray,
           has_rest: bool, steps: int, tolerance: float, singular_threshold: float,
           damping: float, nullspace_gain: float, orientation_weight: float,
           rest_weight: float, limit_barrier: float, max_joint_step: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Damped least squares on the tool position with a null-space secondary task, compiled.

    Each iteration: primary dq = J^T (J J^T + lambda^2 I)^-1 e (the SVD form
    V diag(s / (s^2 + lambda^2)) U^T e), lambda^2 ramping in below the threshold singular value
    (Nakamura, Chiaverini); secondary -gain (I - V V^T) grad, grad of the tool-axis error
    (d a / d q_i = w_i x a), of the rest pose and of a quadratic barrier inside limit_barrier
    of the (margin-reduced) limits; the step scaled to max_joint_step, then clamped to the
    limits; the tool position and axis predicted to first order. Returns q, the predicted
    position and axis, the iterations done and whether a step was limited.
    """
    offset_rot, offset_pos, axes, prismatic, tip = chain
    n = q.shape[0]
    q = q.copy()
    limited = False
    done = 0
    position = np.zeros(3)
    axis = np.zeros(3)
    q_row = np.empty((1, n))
    for _ in range(steps):
        q_row[0] = q
        rotations, origins = chain_frames(q_row, offset_rot, offset_pos, axes, prismatic)
        jac = tip_jacobian(rotations, origins, axes, prismatic, tip)[0]
        last = rotations[0, n - 1]
        for a in range(3):
            position[a] = origins[0, n - 1, a] + last[a, 0] * tip[0] + last[a, 1] * tip[1] \
                + last[a, 2] * tip[2]
            axis[a] = last[a, 0] * tip_axis[0] + last[a, 1] * tip_axis[1] \
                + last[a, 2] * tip_axis[2]
        error = target - position
        if done > 0 and np.sqrt(np.sum(error * error)) < tolerance:
            break
        jl = jac[:3]
        ja = jac[3:]
        gram = np.zeros((3, 3))
        for a in range(3):
            for b in range(3):
                for j in range(n):
                    gram[a, b] += jl[a, j] * jl[b, j]
        values, u = symmetric_eigen(gram)
        s = np.sqrt(np.maximum(values, 0.0))
        sigma_min = np.min(s)
        lam2 = 0.0
        if sigma_min < singular_threshold:
            lam2 = (1.0 - (sigma_min / singular_threshold) ** 2) * damping ** 2
        primary = np.zeros(n)
        projector = np.eye(n)
        for i in range(3):
            ui = u[:, i]
            projection = ui[0] * error[0] + ui[1] * error[1] + ui[2] * error[2]
            weight = projection / (values[i] + lam2) if values[i] + lam2 > 0.0 else 0.0
            jtu = np.zeros(n)
            for j in range(n):
                jtu[j] = jl[0, j] * ui[0] + jl[1, j] * ui[1] + jl[2, j] * ui[2]
            primary += jtu * weight
            if s[i] > 1e-9 * (np.max(s) + 1e-300):
                vi = jtu / s[i]
                projector -= np.outer(vi, vi)
        # Secondary task gradient.
        pointing_error = axis - pointing
        grad = np.empty(n)
        for i in range(n):
            w = ja[:, i]
            da0 = w[1] * axis[2] - w[2] * axis[1]
            da1 = w[2] * axis[0] - w[0] * axis[2]
            da2 = w[0] * axis[1] - w[1] * axis[0]
            grad[i] = orientation_weight * (da0 * pointing_error[0] + da1 * pointing_error[1]
                                            + da2 * pointing_error[2])
            if has_rest:
                grad[i] += rest_weight * (q[i] - rest[i])
            low = min(q[i] - lo[i] - limit_barrier, 0.0)
            high = max(q[i] - hi[i] + limit_barrier, 0.0)
            grad[i] += (low + high) / (limit_barrier * limit_barrier)
        dq = primary.copy()
        for i in range(n):
            for j in range(n):
                dq[i] -= nullspace_gain * projector[i, j] * grad[j]
        biggest = np.max(np.abs(dq))
        if biggest > max_joint_step:
            dq *= max_joint_step / biggest
            limited = True
        q_new = np.minimum(np.maximum(q + dq, lo), hi)
        if np.any(q_new != q + dq):
            limited = True
        step = q_new - q
        rate = np.zeros(3)
        for a in range(3):
            for j in range(n):
                position[a] += jl[a, j] * step[j]
                rate[a] += ja[a, j] * step[j]
        axis = axis + np.array([rate[1] * axis[2] - rate[2] * axis[1],
                                rate[2] * axis[0] - rate[0] * axis[2],
                                rate[0] * axis[1] - rate[1] * axis[0]])
        q = q_new
        done += 1
    return q, position, axis, done, limited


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
