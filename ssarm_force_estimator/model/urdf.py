"""URDF parsing into plain data: links with inertials, joints with origins, axes and limits."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import xml.etree.ElementTree as ET

import numpy as np

from ssarm_force_estimator.model.spatial import rpy_to_matrix, transform

MOVING_JOINT_TYPES = ('revolute', 'continuous', 'prismatic')
KNOWN_JOINT_TYPES = (*MOVING_JOINT_TYPES, 'fixed')


class UrdfError(ValueError):
    """A URDF that cannot be read or does not describe what was asked of it."""


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia of a link: mass, centre of mass and inertia about it (link frame)."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class Joint:
    """One URDF joint: its type, parent and child links, origin transform, axis and limits."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    velocity: float
    effort: float


@dataclass(frozen=True)
class Urdf:
    """A parsed URDF: inertials by link name (None where a link has none) and all joints."""

    name: str
    links: dict[str, Inertial | None]
    joints: tuple[Joint, ...]

    def joint_to_child(self, child: str) -> Joint | None:
        """Return the joint whose child is `child`, or None for the root link."""
        for joint in self.joints:
            if joint.child == child:
                return joint
        return None

    def joints_from_parent(self, parent: str) -> list[Joint]:
        """Return the joints whose parent is `parent`, in file order."""
        return [joint for joint in self.joints if joint.parent == parent]


def _floats(text: str | None, count: int, default: float, what: str) -> np.ndarray:
    if text is None:
        return np.full(count, default, dtype=float)
    try:
        values = np.array([float(v) for v in text.split()], dtype=float)
    except ValueError as exc:
        raise UrdfError(f'{what}: cannot read numbers from {text!r}') from exc
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise UrdfError(f'{what}: expected {count} finite numbers, got {text!r}')
    return values


def _origin(element: ET.Element | None, what: str) -> np.ndarray:
    if element is None:
        return np.eye(4)
    xyz = _floats(element.get('xyz'), 3, 0.0, f'{what} origin xyz')
    rpy = _floats(element.get('rpy'), 3, 0.0, f'{what} origin rpy')
    return transform(rpy_to_matrix(rpy), xyz)


def _inertial(link: ET.Element) -> Inertial | None:
    element = link.find('inertial')
    if element is None:
        return None
    name = link.get('name')
    origin = _origin(element.find('origin'), f'link {name} inertial')
    mass_el = element.find('mass')
    mass = float(mass_el.get('value', 0.0)) if mass_el is not None else 0.0
    if not np.isfinite(mass) or mass < 0.0:
        raise UrdfError(f'link {name}: mass must be finite and non-negative, got {mass}')
    inertia = np.zeros((3, 3))
    inertia_el = element.find('inertia')
    if inertia_el is not None:
        get = {k: float(inertia_el.get(k, 0.0)) for k in
               ('ixx', 'ixy', 'ixz', 'iyy', 'iyz', 'izz')}
        inertia = np.array([
            [get['ixx'], get['ixy'], get['ixz']],
            [get['ixy'], get['iyy'], get['iyz']],
            [get['ixz'], get['iyz'], get['izz']],
        ])
    rotation = origin[:3, :3]
    return Inertial(mass=mass, com=origin[:3, 3].copy(),
                    inertia=rotation @ inertia @ rotation.T)


def _joint(element: ET.Element) -> Joint:
    name = element.get('name', '')
    kind = element.get('type', '')
    if kind not in KNOWN_JOINT_TYPES:
        raise UrdfError(f'joint {name}: unsupported type {kind!r}')
    parent = element.find('parent')
    child = element.find('child')
    if parent is None or child is None:
        raise UrdfError(f'joint {name}: needs a parent and a child link')
    axis_el = element.find('axis')
    axis = _floats(axis_el.get('xyz') if axis_el is not None else None, 3, 0.0,
                   f'joint {name} axis')
    if axis_el is None:
        axis = np.array([1.0, 0.0, 0.0])
    if kind in MOVING_JOINT_TYPES:
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise UrdfError(f'joint {name}: zero axis')
        axis = axis / norm
    limit = element.find('limit')
    lower, upper = -np.inf, np.inf
    velocity, effort = np.inf, np.inf
    if limit is not None:
        if kind != 'continuous':
            lower = float(limit.get('lower', 0.0))
            upper = float(limit.get('upper', 0.0))
        velocity = float(limit.get('velocity', np.inf))
        effort = float(limit.get('effort', np.inf))
    return Joint(name=name, type=kind, parent=parent.get('link', ''), child=child.get('link', ''),
                 origin=_origin(element.find('origin'), f'joint {name}'), axis=axis,
                 lower=lower, upper=upper, velocity=velocity, effort=effort)


def parse_urdf(source: str | Path) -> Urdf:
    """Parse a URDF from a file path, or from XML text when `source` starts with '<'."""
    text = str(source)
    if text.lstrip().startswith('<'):
        return parse_urdf_text(text)
    try:
        root = ET.parse(text).getroot()
    except (OSError, ET.ParseError) as exc:
        raise UrdfError(f'cannot read URDF {text[:80]!r}: {exc}') from exc
    return _from_root(root)


def parse_urdf_text(text: str) -> Urdf:
    """Parse a URDF from its XML text (a robot_description string), never from a file."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise UrdfError(f'not a URDF: XML error {exc}') from exc
    return _from_root(root)


def _from_root(root: ET.Element) -> Urdf:
    if root.tag != 'robot':
        raise UrdfError(f'not a URDF: root element is <{root.tag}>, expected <robot>')
    links = {link.get('name', ''): _inertial(link) for link in root.findall('link')}
    joints = tuple(_joint(element) for element in root.findall('joint'))
    for joint in joints:
        for link in (joint.parent, joint.child):
            if link not in links:
                raise UrdfError(f'joint {joint.name} names unknown link {link!r}')
    return Urdf(name=root.get('name', ''), links=links, joints=joints)
