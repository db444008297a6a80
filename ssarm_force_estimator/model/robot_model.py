"""Kinematics and rigid-body dynamics of a fixed-base serial chain read from a URDF.

Every method takes joint arrays of shape (n,) or (..., n) and returns results with the same leading
(batch) dimensions, so the same code serves one sample in a 1 kHz node and a whole bag offline.
Frames: everything is expressed in the base link's frame; the tip Jacobian is [linear; angular].
The chain recursions (frames, Jacobian, RNEA) are compiled loops in model.kernels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ssarm_force_estimator.model import kernels
from ssarm_force_estimator.model.spatial import cross
from ssarm_force_estimator.model.urdf import (
    MOVING_JOINT_TYPES,
    Inertial,
    Urdf,
    UrdfError,
    parse_urdf,
)

STANDARD_GRAVITY = np.array([0.0, 0.0, -9.81])

Frames = tuple[np.ndarray, np.ndarray]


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
        self.axes = np.array([j.axis for j in moving], dtype=float)
        self.prismatic = np.array([j.type == 'prismatic' for j in moving])
        # _lower[k, j]: joint j moves body k (j <= k).
        self._lower = np.tril(np.ones((self.n, self.n)))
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
        self._offset_rotations = np.ascontiguousarray(self.offsets[:, :3, :3])
        self._offset_positions = np.ascontiguousarray(self.offsets[:, :3, 3])
        self._tip_position = np.ascontiguousarray(self.tip_offset[:3, 3])
        self._minus_gravity = -self.gravity
        self._no_gravity = np.zeros(3)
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
        self._bodies_key: tuple[int, int, int] | None = None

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

    def joint_frames(self, q: np.ndarray) -> Frames:
        """Return rotations (..., n, 3, 3) and origins (..., n, 3) of the joint frames.

        Every method below accepts these as `frames` so that a caller needing several terms of
        the same configuration (Jacobian, gravity, RNEA) walks the chain once.
        """
        q = np.asarray(q, dtype=float)
        if q.shape[-1] != self.n:
            raise ValueError(f'expected {self.n} joint values, got shape {q.shape}')
        batch = q.shape[:-1]
        rotations, origins = kernels.chain_frames(
            _rows(q, (self.n,)), self._offset_rotations, self._offset_positions, self.axes,
            self.prismatic)
        rotations = rotations.reshape(*batch, self.n, 3, 3)
        origins = origins.reshape(*batch, self.n, 3)
        return rotations, origins

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Return the tip link's pose in the base frame as homogeneous transforms (..., 4, 4)."""
        rotations, origins = self.joint_frames(q)
        return self._tip_pose(rotations, origins)

    def _tip_pose(self, rotations: np.ndarray, origins: np.ndarray) -> np.ndarray:
        rot = rotations[..., -1, :, :]
        out = np.zeros((*rot.shape[:-2], 4, 4))
        out[..., :3, :3] = rot @ self.tip_offset[:3, :3]
        out[..., :3, 3] = origins[..., -1, :] + rot @ self.tip_offset[:3, 3]
        out[..., 3, 3] = 1.0
        return out

    def _axes_world(self, rotations: np.ndarray) -> np.ndarray:
        return np.einsum('...kij,kj->...ki', rotations, self.axes)

    def _tip_jacobian(self, rotations: np.ndarray, origins: np.ndarray) -> np.ndarray:
        batch = origins.shape[:-2]
        jac = kernels.tip_jacobian(_rows(rotations, (self.n, 3, 3)), _rows(origins, (self.n, 3)),
                                   self.axes, self.prismatic, self._tip_position)
        return jac.reshape(*batch, 6, self.n)

    def jacobian(self, q: np.ndarray, frames: Frames | None = None) -> np.ndarray:
        """Return the tip's geometric Jacobian (..., 6, n): rows [v; w] in the base frame."""
        rotations, origins = frames if frames is not None else self.joint_frames(q)
        return self._tip_jacobian(rotations, origins)

    def fk_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the tip pose (..., 4, 4) and Jacobian (..., 6, n) from one chain pass."""
        rotations, origins = self.joint_frames(q)
        pose = self._tip_pose(rotations, origins)
        return pose, self._tip_jacobian(rotations, origins)

    # --- dynamics ---------------------------------------------------------------------------

    def com_jacobians(self, q: np.ndarray, frames: Frames | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return COM linear Jacobians (..., n, 3, n), angular Jacobians and body rotations."""
        rotations, origins = frames if frames is not None else self.joint_frames(q)
        z = self._axes_world(rotations)
        coms = origins + np.einsum('...kij,kj->...ki', rotations, self.coms)
        # lin[k, :, j]: velocity of body k's COM per unit speed of joint j (zero for j > k).
        lever = coms[..., :, None, :] - origins[..., None, :, :]
        z_all = z[..., None, :, :]
        lin = np.where(self.prismatic[:, None], z_all, cross(z_all, lever))
        lin = np.swapaxes(lin * self._lower[:, :, None], -1, -2)
        zr = np.where(self.prismatic[:, None], 0.0, z)
        ang = np.swapaxes(zr[..., None, :, :] * self._lower[:, :, None], -1, -2)
        return lin, ang, rotations

    def mass_matrix(self, q: np.ndarray, frames: Frames | None = None) -> np.ndarray:
        """Return the joint-space inertia matrix M(q) (..., n, n) (composite rigid bodies)."""
        rotations, origins = frames if frames is not None else self.joint_frames(q)
        n = self.n
        masses, moments, inertias, _ = self.kernel_bodies()
        m = kernels.mass_matrices(_rows(rotations, (n, 3, 3)), _rows(origins, (n, 3)),
                                  self.axes, self.prismatic, masses, moments, inertias)
        return m.reshape(*origins.shape[:-2], n, n)

    def gravity_torques(self, q: np.ndarray, frames: Frames | None = None) -> np.ndarray:
        """Return G(q) (..., n): the joint torques that hold the chain still against gravity."""
        rotations, origins = frames if frames is not None else self.joint_frames(q)
        zeros = np.zeros(origins.shape[:-1])
        return self.rnea(None, zeros, zeros, frames=(rotations, origins))

    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, gravity: bool = True,
             frames: Frames | None = None) -> np.ndarray:
        """Return tau = M(q) qdd + C(q, qd) qd + G(q) by recursive Newton-Euler."""
        masses, moments, inertias, _ = self.kernel_bodies()
        return self.newton_euler(q, qd, qdd, masses, moments, inertias, gravity, frames)

    def newton_euler(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, masses: np.ndarray,
                     moments: np.ndarray, origin_inertias: np.ndarray, gravity: bool = True,
                     frames: Frames | None = None) -> np.ndarray:
        """Return the RNEA torques of the chain with other inertial parameters per body.

        masses (n,), first moments m c (n, 3) and rotational inertias about each joint frame's
        origin (n, 3, 3), all in the joint frames (`kernel_bodies` gives the nominal
        ones). The torque is linear in them, so a parameter correction runs through here too.
        """
        rotations, origins = frames if frames is not None else self.joint_frames(q)
        n = self.n
        shape = origins.shape[:-1]
        tau = kernels.newton_euler(
            _rows(rotations, (n, 3, 3)), _rows(origins, (n, 3)), _rows(qd, (n,), shape),
            _rows(qdd, (n,), shape), self.axes, self.prismatic, _floats(masses),
            _floats(moments), _floats(origin_inertias),
            self._minus_gravity if gravity else self._no_gravity)
        return tau.reshape(shape)

    def kernel_chain(self) -> tuple[np.ndarray, ...]:
        """Return the chain geometry as the kernels take it.

        (offset rotations, offset positions, axes, prismatic flags, tip position in the last
        joint frame)
        """
        return (self._offset_rotations, self._offset_positions, self.axes, self.prismatic,
                self._tip_position)

    def kernel_bodies(self) -> tuple[np.ndarray, ...]:
        """Return the nominal bodies as kernels.newton_euler takes them.

        (masses, first moments, inertias about the joint origins, minus gravity)
        """
        key = (id(self.masses), id(self.coms), id(self.inertias))
        if key != self._bodies_key:   # derived once, again if the inertials were replaced
            masses, coms = np.asarray(self.masses, dtype=float), self.coms
            self._moments = np.ascontiguousarray(masses[:, None] * coms)
            self._origin_inertias = np.ascontiguousarray(self.inertias + masses[:, None, None] * (
                np.einsum('ka,ka->k', coms, coms)[:, None, None] * np.eye(3)
                - np.einsum('ka,kb->kab', coms, coms)))
            self._masses = np.ascontiguousarray(masses)
            self._bodies_key = key
        return self._masses, self._moments, self._origin_inertias, self._minus_gravity


def _floats(values: np.ndarray) -> np.ndarray:
    """Return values as a C-contiguous float array (no copy when it already is one)."""
    return np.ascontiguousarray(values, dtype=float)


def _rows(values: np.ndarray, tail: tuple[int, ...], shape: tuple[int, ...] | None = None
          ) -> np.ndarray:
    """Return values as C-contiguous float rows (N, *tail) for a kernel.

    `shape` (..., n), if given, is the full shape to broadcast a shorter input to.
    """
    values = np.asarray(values, dtype=float)
    if shape is not None and values.shape != shape:
        values = np.broadcast_to(values, shape)
    return np.ascontiguousarray(values.reshape((-1, *tail)))
