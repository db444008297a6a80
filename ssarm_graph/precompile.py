"""Compile every numba kernel once (make setup runs this): later runs load the machine code.

The kernels (model.kernels, estimation.kernels, the simulator's friction solve, the IK) are
compiled on first use and cached beside their sources (`__pycache__`, `cache=True`). Compiling
all of them takes about 20-30 s here; doing it at set-up keeps that pause out of the first
demo and out of a node's first callbacks. Usage: python -m ssarm_graph.precompile
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np


def main(args: list[str] | None = None) -> int:
    """Exercise each kernel with the argument types the package uses."""
    from ssarm_force_estimator.estimation import METHODS, EstimatorConfig
    from ssarm_force_estimator.estimation.factory import warm_up
    from ssarm_force_estimator.model import RobotModel
    from ssarm_force_estimator.resources import config_dir, default_urdf_path

    start = time.perf_counter()
    warnings.simplefilter('ignore', UserWarning)
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    model.mass_matrix(np.zeros(model.n))
    base = EstimatorConfig.from_yaml(config_dir() / 'estimator.yaml')
    for method in METHODS:
        for calibration in ('off', 'startup'):
            warm_up(model, base.replace(method=method, calibration=calibration))
    from ssarm_impedance.ik import PositionIK

    PositionIK(model).solve(np.array([0.0, 0.5, -1.2, -1.0]), np.array([0.45, 0.0, 0.05]))
    from ssarm_sim.simulator import SimConfig, Simulator

    root = config_dir()
    for case in ('a', 'd'):
        cfg = SimConfig.from_yaml(str(root / 'sim.yaml'), str(root / f'case_{case}.yaml'))
        with Simulator(cfg) as sim:
            for _ in range(20):
                sim.step()
    print(f'precompile: numba kernels ready in {time.perf_counter() - start:.1f} s',
          file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
