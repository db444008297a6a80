"""Per-sample cost of each method, against a literal numpy transcription of Algorithm 1.

Usage: .venv/bin/python benchmarks/estimator_speed.py [--samples 20000]

Three costs per method, all in one run on the same synthetic data (SS-arm III, 1 kHz):
- core: the method's own step on precomputed model terms (what the method adds per sample),
- batch: update_batch over the whole recording, per sample (offline path: tools/evaluate),
- update: one update() call per sample (the node's path; dominated by RobotModel calls).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from ssarm_force_estimator.estimation import METHODS, EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.paper_sise import Algorithm1
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import config_dir, default_urdf_path


def literal_algorithm1(ys: np.ndarray, m_bar: np.ndarray, r: float) -> float:
    """Time Algorithm 1 as printed (paper_sise.Algorithm1: numpy, inverses per step) per sample."""
    n = ys.shape[1]
    algorithm = Algorithm1(np.asarray(m_bar, dtype=float), np.full(n, r), np.full(n, r))
    algorithm.start(ys[0])
    start = time.perf_counter()
    for y in ys[1:]:
        algorithm.step(y)
    return (time.perf_counter() - start) / (len(ys) - 1)


def data(model: RobotModel, count: int) -> tuple[np.ndarray, ...]:
    """Smooth synthetic motion with noise."""
    rng = np.random.default_rng(0)
    t = np.arange(count) * 1e-3
    w = 2 * np.pi * np.array([0.1, 0.13, 0.17, 0.21])
    q = np.array([0.0, 0.5, -1.2, -1.0]) + 0.4 * np.sin(w * t[:, None])
    qd = 0.4 * w * np.cos(w * t[:, None]) + rng.normal(0, 1e-3, q.shape)
    qdd = -0.4 * w * w * np.sin(w * t[:, None])
    effort = model.rnea(q, qd, qdd) + rng.normal(0, 0.05, q.shape)
    return t, q, qd, effort


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--samples', type=int, default=20000)
    parser.add_argument('--update-samples', type=int, default=2000)
    args = parser.parse_args()
    warnings.simplefilter('ignore', UserWarning)
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    base = EstimatorConfig.from_yaml(config_dir() / 'estimator.yaml')
    t, q, qd, effort = data(model, args.samples)
    literal = literal_algorithm1(effort[: min(5000, args.samples)], np.array(base.m_bar), 0.15)
    print(f'literal numpy Algorithm 1 (filter only, no model): {literal * 1e6:7.1f} us/sample')
    print(f'default method: {base.method}; goal <= 10 us/sample\n')
    print(f'{"method":18s} | {"core":>9s} | {"batch":>9s} | {"update":>9s} | batch samples/s')
    runs = [(method, base.replace(method=method, calibration='off')) for method in METHODS]
    # the default without its jump detection and torque-transient term (docs/estimator.md 2d)
    runs.append(('kalman, no 2d', base.replace(method='kalman', calibration='off',
                                               jump_detection=False, transient_uncertainty=0.0)))
    for method, config in runs:
        est = make_estimator(model, config)
        # core: the method step on precomputed signals
        est.reset()
        dt = np.diff(t, prepend=t[0])
        sig = est.pipeline.run(dt, q, qd, effort, est.theta, False)
        est.r_tare = sig.residual[0] + sig.correction[0]
        rho = sig.residual + sig.correction - est.r_tare
        est._qd_run = qd    # what _run hands the method (kalman's stiction uncertainty)
        est._tau_run = effort   # (and its torque-transient term)
        start = time.perf_counter()
        est._forces(sig, rho, 0, len(t))  # the method step alone
        core = (time.perf_counter() - start) / len(t)
        est = make_estimator(model, config)
        start = time.perf_counter()
        est.update_batch(t, q, qd, effort)
        batch = (time.perf_counter() - start) / len(t)
        est = make_estimator(model, config)
        m = min(args.update_samples, len(t))
        start = time.perf_counter()
        for k in range(m):
            est.update(t[k], q[k], qd[k], effort[k])
        single = (time.perf_counter() - start) / m
        print(f'{method:18s} | {core * 1e6:6.1f} us | {batch * 1e6:6.1f} us | '
              f'{single * 1e6:6.1f} us | {1.0 / batch:10.0f}')
    # Where the per-sample time goes: the RobotModel calls of one update.
    print('\nRobotModel single-sample calls (the node path):')
    for name, call in (('jacobian', lambda: model.jacobian(q[0])),
                       ('mass_matrix', lambda: model.mass_matrix(q[0])),
                       ('rnea', lambda: model.rnea(q[0], qd[0], qd[0]))):
        start = time.perf_counter()
        for _ in range(500):
            call()
        print(f'  {name:12s} {(time.perf_counter() - start) / 500 * 1e6:6.1f} us')


if __name__ == '__main__':
    main()
