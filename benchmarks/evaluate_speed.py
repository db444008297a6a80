"""Speed of ssarm_evaluate: JointState samples per second on a long 1 kHz bag, per method.

Usage: .venv/bin/python benchmarks/evaluate_speed.py [--minutes 10] [--methods sise ...]

Writes a bag of `--minutes` of 1 kHz /joint_states and /ft_sensor/wrench (the nominal model's
own dynamics with a known force, so the numbers are meaningful), then times evaluate_bag (the
code path of ssarm_evaluate: read the bag, decode, run update_batch, align, score) and, apart,
each stage. Goal: >= 100 000 samples/s with the default method (10 minutes in <= 6 s).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import shutil
import sys
import tempfile
import time

import numpy as np

from ssarm_force_estimator.cdr import decode_joint_states
from ssarm_force_estimator.estimation import METHODS, EstimatorConfig, make_estimator
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_force_estimator.tools.evaluate import Progress, evaluate_bag, read_bag
from ssarm_graph.sim_bag import write_bag

NAMES = ('joint_1', 'joint_2', 'joint_3', 'joint_4')


def synthetic(minutes: float, model: RobotModel) -> dict[str, np.ndarray]:
    """Sinusoidal joint motion, effort = RNEA - J^T F with a slowly varying force."""
    t = np.arange(round(minutes * 60_000)) * 1e-3
    w = np.array([1.1, 0.7, 1.3, 0.9])
    amp = np.array([0.4, 0.3, 0.4, 0.5])
    q = np.array([0.0, 0.3, -1.0, -0.8]) + amp * np.sin(w * t[:, None])
    qd = amp * w * np.cos(w * t[:, None])
    qdd = -amp * w**2 * np.sin(w * t[:, None])
    force = np.zeros((len(t), 6))
    on = np.clip((t - 0.5) / 0.2, 0.0, 1.0)
    force[:, 0] = 3.0 * on * np.sin(0.5 * t)
    force[:, 2] = -5.0 * on * (1.0 + 0.3 * np.sin(0.2 * t))
    effort = model.rnea(q, qd, qdd) - np.einsum('kij,ki->kj', model.jacobian(q), force)
    stamps = np.arange(len(t), dtype=np.int64) * 1_000_000
    return {'stamps_ns': stamps, 'q': q, 'qd': qd, 'effort': effort, 'wrench': force}


def main() -> int:
    """Write the bag, time the stages and the whole evaluation, print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--minutes', type=float, default=10.0)
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    parser.add_argument('--keep', type=Path, help='keep the bag here')
    ns = parser.parse_args()

    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    folder = Path(tempfile.mkdtemp(prefix='evaluate_speed_'))
    bag = ns.keep or folder / 'bag'
    try:
        started = time.perf_counter()
        data = synthetic(ns.minutes, model)
        count = write_bag(bag, data['stamps_ns'], NAMES, data['q'], data['qd'], data['effort'],
                          data['wrench'], force=True)
        print(f'wrote {count} JointState + {count} WrenchStamped messages '
              f'({ns.minutes:g} min at 1 kHz) in {time.perf_counter() - started:.1f} s',
              file=sys.stderr)

        started = time.perf_counter()
        raws, _, truth = read_bag(bag, '/joint_states', '/ft_sensor/wrench', Progress(False))
        read_s = time.perf_counter() - started
        started = time.perf_counter()
        states = decode_joint_states(raws, model.joint_names)
        decode_s = time.perf_counter() - started
        del raws, truth

        rows = []
        for method in ns.methods:
            estimator = make_estimator(model, EstimatorConfig(method=method))
            started = time.perf_counter()
            estimator.update_batch(states.stamps * 1e-9, states.position, states.velocity,
                                   states.effort)
            core_s = time.perf_counter() - started
            started = time.perf_counter()
            result = evaluate_bag(bag, method=method)
            total_s = time.perf_counter() - started
            rows.append((method, core_s, total_s, result.metrics))

        print(f'\nbag: {count} JointState samples ({ns.minutes:g} min at 1 kHz)')
        print(f'read bag (both topics): {read_s:6.2f} s   decode JointStates: {decode_s:6.2f} s '
              f'({count / decode_s:,.0f} /s)')
        header = (f'{"method":<18} {"update_batch [s]":>16} {"core [samples/s]":>17} '
                  f'{"ssarm_evaluate [s]":>18} {"end-to-end [samples/s]":>22} '
                  f'{"RMSE [N]":>9} {"goal":>5}')
        print(header)
        print('-' * len(header))
        for method, core_s, total_s, metrics in rows:
            rate = count / total_s
            goal = 'ok' if rate >= 100_000 else 'MISS'
            if method != EstimatorConfig().method:
                goal = '-'
            print(f'{method:<18} {core_s:16.2f} {count / core_s:17,.0f} {total_s:18.2f} '
                  f'{rate:22,.0f} {metrics["rmse_n"]:9.4f} {goal:>5}')
        print(f'\ngoal: >= 100,000 samples/s end-to-end with the default method '
              f'({EstimatorConfig().method})')
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
