"""Kinematics and rigid-body dynamics of a fixed-base serial chain read from a URDF.

Every method takes joint arrays of shape (n,) or (..., n) and returns results with the same leading
(batch) dimensions, so the same code serves one sample in a 1 kHz node and a whole bag offline.
Frames: everything is expressed in the base link's frame; the tip Jacobian is [linear; angular].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ssarm_force_estimator.model.spatial import axis_angle
from ssarm_force_estimator.model.urdf import (
    MOVING_JOINT_TYPES,
    Inertial,
    Urdf,
    UrdfError,
    parse_urdf,
)

STANDARD_GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class Body:
    """The lumped rigid body moved by one chain joint, in that joint's (child link's) frame."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


def _combine(parts: list[tuple[Inertial, np.ndarray]]) -> Body:
    """Lump inertials, each given with the transform from its link frame, into one body."""
    mass = sum(inertial.mass for inertial, _ in parts)
    if mass <= 0.0:
        return Body(0.0, np.zeros(3), np.zeros((3, 3)))
    coms = [t[:3, :3] @ inertial.com + t[:3, 3] for inertial, t in parts]
    com = sum(inertial.mass * c for (inertial, _), c in zip(parts, coms, strict=True)) / mass
    inertia = np.zeros((3, 3))
    for (inertial, t), c in zip(parts, coms, strict=True):
        r = c - com
        rotation = t[:3, :3]
        inertia += rotation @ inertial.inertia @ rotation.T
        inertia += inertial.mass * (float(r @ r) * np.eye(3) - np.outer(r, r))
    return Body(mass, com, inertia)


class RobotModel:
    """Forward kinematics, tip Jacobian, mass matrix, gravity and RNEA of a URDF serial chain.

    The chain runs from `base_link` to `tip_link`. Links rigidly attached to a chain link (through
    fixed joints, or through moving joints that are not on the chain, which are frozen at zero)
    are lumped into that link's body; links before the first moving joint belong to the base.
    """

    def __init__(self, urdf: Urdf, base_link: str, tip_link: str,
                 gravity: np.ndarray = STANDARD_GRAVITY) -> None:
        if base_link not in urdf.links:
            raise UrdfError(f'unknown base link {base_link!r}')
        if tip_link not in urdf.links:
            raise UrdfError(f'unknown tip link {tip_link!r}')
        path = []
        link = tip_link
        while link != base_link:
            joint = urdf.joint_to_child(link)
            if joint is None:
                raise UrdfError(f'tip link {tip_link!r} is not below base link {base_link!r}')
            path.append(joint)
            link = joint.parent
        path.reverse()
        moving = [j for j in path if j.type in MOVING_JOINT_TYPES]
        if not moving:
            raise UrdfError(f'no moving joint between {base_link!r} and {tip_link!r}')
        self.urdf = urdf
        self.base_link = base_link
        self.tip_link = tip_link
        self.gravity = np.asarray(gravity, dtype=float)
        self.joint_names: tuple[str, ...] = tuple(j.name for j in moving)
        self.n = len(moving)
        self.lower = np.array([j.lower for j in moving])
        self.upper = np.array([j.upper for j in moving])
        self.velocity_limits = np.array([j.velocity for j in moving])
        self.effort_limits = np.array([j.effort for j in moving])
        self.axes = np.array([j.axis for j in moving])
        self.prismatic = np.array([j.type == 'prismatic' for j in moving])
        # Fixed transform from the previous moving joint's frame (the base for the first) to
        # each moving joint's frame at zero angle, composed through the fixed joints between.
        self.offsets = np.zeros((self.n, 4, 4))
        chain_links = {base_link} | {j.child for j in path}
        index = -1
        accumulated = np.eye(4)
        for joint in path:
            accumulated = accumulated @ joint.origin
            if joint.type in MOVING_JOINT_TYPES:
                index += 1
                self.offsets[index] = accumulated
                accumulated = np.eye(4)
        self.tip_offset = accumulated
        # Lumped body of each moving joint: its child link plus everything rigidly attached.
        bodies = []
        for i, joint in enumerate(moving):
            following = moving[i + 1].name if i + 1 < self.n else None
            parts: list[tuple[Inertial, np.ndarray]] = []
            self._collect(joint.child, np.eye(4), following, chain_links, parts)
            bodies.append(_combine(parts))
        self.masses = np.array([b.mass for b in bodies])
        self.coms = np.array([b.com for b in bodies])
        self.inertias = np.array([b.inertia for b in bodies])

    def _collect(self, link: str, pose: np.ndarray, stop_joint: str | None,
                 chain_links: set[str], parts: list[tuple[Inertial, np.ndarray]]) -> None:
        inertial = self.urdf.links[link]
        if inertial is not None:
            parts.append((inertial, pose))
        for joint in self.urdf.joints_from_parent(link):
            if joint.name == stop_joint:
                continue
            if joint.type in MOVING_JOINT_TYPES and joint.child in chain_links:
                continue
            self._collect(joint.child, pose @ joint.origin, stop_joint, chain_links, parts)

    @classmethod
    def from_urdf(cls, source: str | Path, base_link: str, tip_link: str,
                  gravity: np.ndarray = STANDARD_GRAVITY) -> RobotModel:
        """Build the model of the chain `base_link` -> `tip_link` of a URDF file or XML text."""
        return cls(parse_urdf(source), base_link, tip_link, gravity)

    # --- kinematics -------------------------------------------------------------------------

    def _joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return rotations (..., n, 3, 3) and origins (..., n, 3) of the joint frames."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1] != self.n:
            raise ValueError(f'expected {self.n} joint values, got shape {q.shape}')
        batch = q.shape[:-1]
        rotations = np.empty((*batch, self.n, 3, 3))
        origins = np.empty((*batch, self.n, 3))
        rot = np.broadcast_to(np.eye(3), (*batch, 3, 3))
        pos = np.zeros((*batch, 3))
        for i in range(self.n):
            offset = self.offsets[i]
            pos = pos + rot @ offset[:3, 3]
            rot = rot @ offset[:3, :3]
            if self.prismatic[i]:
                pos = pos + (rot @ self.axes[i]) * q[..., i, None]
            else:
                rot = rot @ axis_angle(self.axes[i], q[..., i])
            rotations[..., i, :, :] = rot
            origins[..., i, :] = pos
        return rotations, origins

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Return the tip link's pose in the base frame as homogeneous transforms (..., 4, 4)."""
        rotations, origins = self._joint_frames(q)
        rot = rotations[..., -1, :, :]
        out = np.zeros((*rot.shape[:-2], 4, 4))
        out[..., :3, :3] = rot @ self.tip_offset[:3, :3]
        out[..., :3, 3] = origins[..., -1, :] + rot @ self.tip_offset[:3, 3]
        out[..., 3, 3] = 1.0
        return out

    def _axes_world(self, rotations: np.ndarray) -> np.ndarray:
        return np.einsum('...kij,kj->...ki', rotations, self.axes)

    def _point_jacobian(self, z: np.ndarray, origins: np.ndarray, point: np.ndarray,
                        upto: int) -> np.ndarray:
        """Linear Jacobian (..., 3, n) of a point moving with joint `upto`'s body."""
        lin = np.cross(z, point[..., None, :] - origins)
        lin = np.where(self.prismatic[:, None], z, lin)
        lin[..., upto + 1:, :] = 0.0
        return np.swapaxes(lin, -1, -2)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Return the tip's geometric Jacobian (..., 6, n): rows [v; w] in the base frame."""
        rotations, origins = self._joint_frames(q)
        z = self._axes_world(rotations)
        tip = origins[..., -1, :] + rotations[..., -1, :, :] @ self.tip_offset[:3, 3]
        jac = np.zeros((*z.shape[:-2], 6, self.n))
        jac[..., :3, :] = self._point_jacobian(z, origins, tip, self.n - 1)
        ang = np.where(self.prismatic[:, None], 0.0, z)
        jac[..., 3:, :] = np.swapaxes(ang, -1, -2)
        return jac

    def fk_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the tip pose and Jacobian from one pass over the chain."""
        return self.fk(q), self.jacobian(q)

    # --- dynamics ---------------------------------------------------------------------------

    def _com_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return COM linear Jacobians (..., n, 3, n), angular Jacobians and body rotations."""
        rotations, origins = self._joint_frames(q)
        z = self._axes_world(rotations)
        coms = origins + np.einsum('...kij,kj->...ki', rotations, self.coms)
        lin = np.zeros((*z.shape[:-2], self.n, 3, self.n))
        ang = np.zeros_like(lin)
        zr = np.where(self.prismatic[:, None], 0.0, z)
        for k in range(self.n):
            lin[..., k, :, :] = self._point_jacobian(z, origins, coms[..., k, :], k)
            ang[..., k, :, : k + 1] = np.swapaxes(zr[..., : k + 1, :], -1, -2)
        return lin, ang, rotations

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Return the joint-space inertia matrix M(q) (..., n, n)."""
        lin, ang, rotations = self._com_jacobians(q)
        inertia_world = rotations @ self.inertias @ np.swapaxes(rotations, -1, -2)
        m = np.einsum('k,...kai,...kaj->...ij', self.masses, lin, lin)
        m += np.einsum('...kai,...kab,...kbj->...ij', ang, inertia_world, ang)
        return 0.5 * (m + np.swapaxes(m, -1, -2))

    def gravity_torques(self, q: np.ndarray) -> np.ndarray:
        """Return G(q) (..., n): the joint torques that hold the chain still against gravity."""
        lin, _, _ = self._com_jacobians(q)
        return -np.einsum('k,...kai,a->...i', self.masses, lin, self.gravity)

    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
             gravity: bool = True) -> np.ndarray:
        """Return tau = M(q) qdd + C(q, qd) qd + G(q) by recursive Newton-Euler."""
        qd = np.asarray(qd, dtype=float)
        qdd = np.asarray(qdd, dtype=float)
        rotations, origins = self._joint_frames(q)
        z = self._axes_world(rotations)
        batch = z.shape[:-2]
        w = np.zeros((*batch, 3))
        dw = np.zeros((*batch, 3))
        acc = np.broadcast_to(-self.gravity if gravity else np.zeros(3), (*batch, 3)).copy()
        prev = np.zeros((*batch, 3))
        forces = np.empty((*batch, self.n, 3))
        moments = np.empty((*batch, self.n, 3))
        coms = np.empty((*batch, self.n, 3))
        for i in range(self.n):
            d = origins[..., i, :] - prev
            acc = acc + np.cross(dw, d) + np.cross(w, np.cross(w, d))
            zi = z[..., i, :]
            if self.prismatic[i]:
                acc = acc + zi * qdd[..., i, None] + 2.0 * np.cross(w, zi) * qd[..., i, None]
            else:
                dw = dw + zi * qdd[..., i, None] + np.cross(w, zi) * qd[..., i, None]
                w = w + zi * qd[..., i, None]
            rot = rotations[..., i, :, :]
            r = rot @ self.coms[i]
            acc_com = acc + np.cross(dw, r) + np.cross(w, np.cross(w, r))
            inertia = rot @ self.inertias[i] @ np.swapaxes(rot, -1, -2)
            iw = (inertia @ w[..., None])[..., 0]
            forces[..., i, :] = self.masses[i] * acc_com
            moments[..., i, :] = (inertia @ dw[..., None])[..., 0] + np.cross(w, iw)
            coms[..., i, :] = origins[..., i, :] + r
            prev = origins[..., i, :]
        tau = np.empty((*batch, self.n))
        force = np.zeros((*batch, 3))
        moment = np.zeros((*batch, 3))
        for i in reversed(range(self.n)):
            o = origins[..., i, :]
            if i + 1 < self.n:
                # Carry the distal moment from the next joint's origin to this one's.
                moment = moment + np.cross(origins[..., i + 1, :] - o, force)
            force = force + forces[..., i, :]
            moment = moment + moments[..., i, :] + np.cross(coms[..., i, :] - o,
                                                            forces[..., i, :])
            tau[..., i] = np.einsum('...a,...a->...', z[..., i, :],
                                    force if self.prismatic[i] else moment)
        return tau
