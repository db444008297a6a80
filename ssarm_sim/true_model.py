"""The simulated robot's TRUE inertials: the nominal URDF with scaled masses, inertias and COMs."""

from __future__ import annotations

from pathlib import Path
import xml.etree.ElementTree as ET

import numpy as np


def true_urdf(nominal: str | Path, links: list[str], mass_scale: np.ndarray,
              inertia_scale: np.ndarray, com_shift: np.ndarray) -> str:
    """Return URDF text whose link inertials differ from the nominal ones.

    For links[i]: mass x mass_scale[i], rotational inertia about the COM x inertia_scale[i],
    COM moved by com_shift[i] (3,) in the link frame. Everything else is unchanged.
    """
    root = ET.parse(str(nominal)).getroot()
    by_name = {link.get('name'): link for link in root.findall('link')}
    com_shift = np.asarray(com_shift, dtype=float).reshape(len(links), 3)
    for i, name in enumerate(links):
        link = by_name.get(name)
        inertial = None if link is None else link.find('inertial')
        if inertial is None:
            raise ValueError(f'link {name!r} has no inertial to change')
        mass = inertial.find('mass')
        mass.set('value', repr(float(mass.get('value')) * float(mass_scale[i])))
        origin = inertial.find('origin')
        if origin is None:
            origin = ET.SubElement(inertial, 'origin', {'xyz': '0 0 0', 'rpy': '0 0 0'})
        xyz = np.array([float(v) for v in origin.get('xyz', '0 0 0').split()])
        origin.set('xyz', ' '.join(repr(float(v)) for v in xyz + com_shift[i]))
        inertia = inertial.find('inertia')
        for key in ('ixx', 'ixy', 'ixz', 'iyy', 'iyz', 'izz'):
            inertia.set(key, repr(float(inertia.get(key, '0')) * float(inertia_scale[i])))
    return ET.tostring(root, encoding='unicode')
