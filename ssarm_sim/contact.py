"""Table contact: spring-damper normal force (eq. 40) and regularised Coulomb friction."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.model.spatial import rpy_to_matrix


class TableContact:
    """A static box; the tool point touches it through its top face only (it comes from above).

    Normal force k_e * penetration + d_e * penetration rate, never pulling; tangential friction
    -mu * F_n * v_t / sqrt(|v_t|^2 + v_eps^2), opposite to the sliding velocity v_t and smooth
    through zero (below v_eps it acts as a stiff viscous damper instead of a discontinuity).
    """

    def __init__(self, position: np.ndarray, rpy: np.ndarray, size: np.ndarray, stiffness: float,
                 damping: float, friction: float, friction_velocity: float) -> None:
        self.position = np.asarray(position, dtype=float)
        self.rotation = rpy_to_matrix(np.asarray(rpy, dtype=float))
        self.half = 0.5 * np.asarray(size, dtype=float)
        self.normal = self.rotation[:, 2]
        self.stiffness = stiffness
        self.damping = damping
        self.friction = friction
        self.friction_velocity = friction_velocity

    def top_height(self, point: np.ndarray) -> float:
        """Return the height of `point` above the top face along its normal (< 0 inside)."""
        local = self.rotation.T @ (np.asarray(point, dtype=float) - self.position)
        return float(local[2] - self.half[2])

    def force(self, point: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, bool]:
        """Return (force the table exerts on the tool point, base frame; in contact)."""
        local = self.rotation.T @ (point - self.position)
        penetration = self.half[2] - local[2]
        if (penetration <= 0.0 or local[2] < -self.half[2] or abs(local[0]) > self.half[0]
                or abs(local[1]) > self.half[1]):
            return np.zeros(3), False
        v_normal = float(velocity @ self.normal)
        normal_force = max(0.0, self.stiffness * penetration - self.damping * v_normal)
        v_tangent = velocity - v_normal * self.normal
        speed = np.sqrt(float(v_tangent @ v_tangent) + self.friction_velocity**2)
        return normal_force * self.normal - self.friction * normal_force * v_tangent / speed, True
