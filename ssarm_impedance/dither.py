"""Tangential scrub: an in-plane oscillation of the tool that keeps normal-force joints sliding.

While a joint sticks its friction is anything within its stiction band; if that joint is one
that carries the normal force, the force is not observable from the joint torques
(docs/impedance.md, "Keeping the joints sliding"). A scrub superposed on the task moves the tool
back and forth in the plane of the surface, along the direction that moves those joints the
most, so they slide in both directions in turn: their friction is then the kinetic friction a
calibrated model knows, and what the model gets wrong flips sign with the velocity and averages
out over a period (the force loop and the tare see the mean).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class DitherConfig:
    """Tuning of :class:`Dither` (SI units)."""

    amplitude: float = 0.0          # largest scrub amplitude [m]; 0: off
    frequency: float = 5.0          # scrub frequency [Hz]
    joint_velocity: float = 0.0     # peak rate wanted of the normal-force joints [rad/s]; 0: the
    #                                 amplitude as given
    direction: tuple[float, ...] = ()  # fixed scrub direction (base frame); empty: the Jacobian's
    ramp_time: float = 0.4          # fade in and out [s]
    force_share: float = 0.3        # joints whose normal-force torque is at least this share of
    #                                 the largest count as the normal-force joints


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal vectors spanning the plane normal to `normal` (3 x 2)."""
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - n * (helper @ n)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(n, e1)])


def force_joints(jacobian: np.ndarray, normal: np.ndarray, share: float) -> np.ndarray:
    """Weights of the joints that carry a force along `normal`: |J_i^T n| / max, 0 below share."""
    torque = np.abs(np.asarray(jacobian)[:3].T @ normal)
    top = float(np.max(torque)) if torque.size else 0.0
    if top <= 0.0:
        return np.zeros(torque.shape)
    weight = torque / top
    return np.where(weight >= share, weight, 0.0)


def scrub_direction(jacobian: np.ndarray, normal: np.ndarray, share: float = 0.3
                    ) -> tuple[np.ndarray, float]:
    """In-plane unit direction that moves the normal-force joints the most, and their rate.

    Maximises sum_i w_i^2 (J^+ d)_i^2 over unit d normal to `normal` (w: :func:`force_joints`),
    the largest right singular vector of W J^+ P; the rate [rad/s per m/s] is the slowest
    normal-force joint's |(J^+ d)_i| along it, what an amplitude has to be sized for.
    """
    position = np.asarray(jacobian, dtype=float)[:3]
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    weight = force_joints(position, n, share)
    basis = plane_basis(n)
    rates = np.linalg.pinv(position) @ basis            # joint rates per in-plane tool speed
    if not np.any(weight > 0.0):
        return basis[:, 0].copy(), 0.0
    _, _, vt = np.linalg.svd(weight[:, None] * rates)
    d = basis @ vt[0]
    moving = np.abs(rates @ vt[0])[weight > 0.0]
    return d / np.linalg.norm(d), float(np.min(moving))


def slowest_force_joint(jacobian: np.ndarray, normal: np.ndarray, direction: np.ndarray,
                        share: float = 0.3) -> tuple[float, int]:
    """Rate [rad/s per m/s] and index of the normal-force joint a tool motion moves the least."""
    weight = force_joints(jacobian, normal, share)
    if not np.any(weight > 0.0):
        return 0.0, -1
    rates = np.abs(np.linalg.pinv(np.asarray(jacobian, dtype=float)[:3]) @ direction)
    rates = np.where(weight > 0.0, rates, np.inf)
    index = int(np.argmin(rates))
    return float(rates[index]), index


class Dither:
    """The scrub offset of the tool target, started and stopped smoothly."""

    def __init__(self, config: DitherConfig, normal: np.ndarray) -> None:
        self.config = config
        self.normal = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        self._direction: np.ndarray | None = None
        self.amplitude = 0.0        # the amplitude in use [m]
        self.rate = 0.0             # slowest normal-force joint's rate per tool speed
        self._level = 0.0           # fade 0..1
        self._phase = 0.0           # [rad]

    @property
    def enabled(self) -> bool:
        """True if the scrub is configured on."""
        return self.config.amplitude > 0.0

    @property
    def active(self) -> bool:
        """True while an offset is being applied (including the fade out)."""
        return self._level > 0.0

    def reset(self) -> None:
        """Stop at once (no offset) and forget the direction."""
        self._level = 0.0
        self._phase = 0.0
        self._direction = None

    def direction(self, jacobian: np.ndarray) -> np.ndarray:
        """The scrub direction now (fixed, or the Jacobian's, its sign kept continuous)."""
        c = self.config
        if len(c.direction) == 3:
            d = np.asarray(c.direction, dtype=float)
            d = d - self.normal * (d @ self.normal)
            d /= np.linalg.norm(d)
            rates = np.linalg.pinv(np.asarray(jacobian)[:3]) @ d
            weight = force_joints(jacobian, self.normal, c.force_share)
            self.rate = float(np.min(np.abs(rates)[weight > 0.0])) if np.any(weight) else 0.0
        else:
            d, self.rate = scrub_direction(jacobian, self.normal, c.force_share)
        if self._direction is not None and d @ self._direction < 0.0:
            d = -d
        self._direction = d
        return d

    def offset(self, on: bool, dt: float, jacobian: np.ndarray) -> np.ndarray:
        """Advance by dt and return the tool offset (3,); `on` False fades the scrub out."""
        c = self.config
        if not self.enabled or (not on and self._level <= 0.0):
            self._level = 0.0
            return np.zeros(3)
        step = dt / c.ramp_time if c.ramp_time > 0.0 else 1.0
        self._level = min(1.0, self._level + step) if on else max(0.0, self._level - step)
        self._phase = (self._phase + 2.0 * math.pi * c.frequency * dt) % (2.0 * math.pi)
        d = self.direction(jacobian)
        amplitude = c.amplitude
        if c.joint_velocity > 0.0 and self.rate > 0.0:
            amplitude = min(amplitude, c.joint_velocity / (2.0 * math.pi * c.frequency
                                                           * self.rate))
        self.amplitude = amplitude
        fade = 0.5 - 0.5 * math.cos(math.pi * self._level)
        return d * (fade * amplitude * math.sin(self._phase))
