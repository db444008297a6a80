"""ssarm_model: print the SS-arm III model (forward kinematics, gravity, mass matrix) of a URDF."""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import numpy as np

from ssarm_force_estimator.model import RobotModel, UrdfError
from ssarm_force_estimator.resources import default_urdf_path

POSES = {
    'zero (arm up)': [0.0, 0.0, 0.0, 0.0],
    'elbow 90 deg': [0.0, 0.0, np.pi / 2, 0.0],
    'reach forward': [0.0, 0.0, -np.pi / 2, 0.0],
    'wiping pose': [0.0, 0.0, -1.0, -1.6],
    'shoulder rolled': [0.5, 0.6, -0.8, 0.4],
}


def main(args: list[str] | None = None) -> int:
    """Print the chain, then tool position, gravity torques and M(q) for a few poses."""
    parser = argparse.ArgumentParser(prog='ssarm_model', description=__doc__)
    parser.add_argument('--urdf', type=Path, default=default_urdf_path())
    parser.add_argument('--base-link', default='base_link')
    parser.add_argument('--tip-link', default='tool0')
    ns = parser.parse_args(args)
    try:
        model = RobotModel.from_urdf(ns.urdf, ns.base_link, ns.tip_link)
    except UrdfError as exc:
        print(f'ssarm_model: {exc}', file=sys.stderr)
        return 2
    np.set_printoptions(precision=4, suppress=True)
    joints = ', '.join(model.joint_names)
    print(f'{ns.urdf.name}: {ns.base_link} -> {ns.tip_link}, joints {joints}')
    print(f'link masses [kg]: {model.masses}')
    for name, pose in POSES.items():
        if model.n != len(pose):
            break
        q = np.asarray(pose)
        position = model.fk(q)[:3, 3]
        eig = np.linalg.eigvalsh(model.mass_matrix(q))
        print(f'\n{name}: q = {q} rad')
        print(f'  tool0 position [m]   {position}')
        print(f'  gravity torques [Nm] {model.gravity_torques(q)}')
        print(f'  M(q) eigenvalues     {eig}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
