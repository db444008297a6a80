"""Accuracy of every estimator method on the simulator, cases A-D, beside the paper's Table 2.

Usage: .venv/bin/python benchmarks/estimator_accuracy.py [--duration 20] [--cases abcd]
       .venv/bin/python benchmarks/estimator_accuracy.py --ablation   (case A, noise removed)

For each disturbance case the simulator core (ssarm_sim.simulator) runs the `paper` scenario
(smooth joint sines, Fig. 4-like force up to ~10 N, 10 % inertial mismatch of the true robot)
and, for the calibrated rows, a `free` run first (same trajectory, no force, other seed) during
which the estimator's `calibrating` flag is on. Error: RMSE of the force vector |F_hat - F| [N]
after a 0.3 s settling window, and 100 RMSE / max|F|. Also printed: the delay of the estimate
(cross-correlation lag against the true force) and the filter's analytic group delay.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
import warnings

import numpy as np

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import config_dir, default_urdf_path

PAPER_TABLE_2 = {'a': (1.72, 0.1541), 'b': (2.48, 0.2538), 'c': (2.63, 0.2913),
                 'd': (3.27, 0.3712)}
CASE_NAMES = {'a': 'A noise', 'b': 'B +friction', 'c': 'C +backlash', 'd': 'D all'}
SETTLE = 0.3
PAPER = {'method': 'paper', 'm_bar': [5.11, 4.06, 3.17, 1.25], 'r_w': [0.15], 'r_v': [0.15]}

# (label, overrides of config/estimator.yaml, calibrate on a free run first)
ROWS = [
    ('paper: TDE + Algorithm 1 as printed (pinv)', PAPER, False),
    ('TDE + SISE, model-free (compensation none)', {'method': 'sise', 'compensation': 'none',
                                                    'calibration': 'off'}, False),
    ('TDE + SISE + nominal gravity', {'method': 'sise', 'compensation': 'gravity',
                                      'calibration': 'off'}, False),
    ('momentum observer, nominal URDF (baseline)', {'method': 'momentum_observer',
                                                    'calibration': 'off'}, False),
    ('TDE + SISE, full nominal model', {'method': 'sise', 'calibration': 'off'}, False),
    ('kalman, full nominal model', {'method': 'kalman', 'calibration': 'off'}, False),
    ('momentum observer + free-motion calibration', {'method': 'momentum_observer'}, True),
    ('TDE + SISE + free-motion calibration', {'method': 'sise'}, True),
    ('kalman + free-motion calibration', {'method': 'kalman'}, True),
    ('kalman + calibration, no jump detection', {'method': 'kalman', 'jump_detection': False},
     True),
    ('kalman + calibration, no transient uncertainty', {'method': 'kalman',
                                                        'transient_uncertainty': 0.0}, True),
    ('kalman + calibration, neither (before 2d)', {'method': 'kalman', 'jump_detection': False,
                                                   'transient_uncertainty': 0.0}, True),
]


def simulate(case: str, scenario: str, duration: float, seed: int,
             overrides: dict | None = None) -> dict[str, np.ndarray]:
    """Run the simulator core and return the recorded arrays."""
    from ssarm_sim.simulator import SimConfig, Simulator

    root = config_dir()
    cfg = SimConfig.from_yaml(str(root / 'sim.yaml'), str(root / f'case_{case}.yaml'),
                              overrides={'scenario': scenario, 'seed': seed,
                                         **(overrides or {})})
    sim = Simulator(cfg)
    try:
        steps = [sim.step() for _ in range(round(duration / cfg.dt))]
    finally:
        sim.close()
    return {'t': np.array([s.t for s in steps]), 'q': np.array([s.q for s in steps]),
            'qd': np.array([s.qd for s in steps]), 'effort': np.array([s.effort for s in steps]),
            'wrench': np.array([s.wrench for s in steps])}


def score(estimate: np.ndarray, data: dict[str, np.ndarray]) -> tuple[float, float, float]:
    """Return (RMSE N, percent of peak, delay s) after the settling window."""
    keep = data['t'] >= SETTLE
    truth = data['wrench'][keep, :3]
    error = estimate[keep, :3] - truth
    rmse = float(np.sqrt((error**2).sum(1).mean()))
    peak = float(np.linalg.norm(truth, axis=1).max())
    lags = np.arange(0, 60)
    costs = [np.mean((estimate[keep, :3][lag:] - truth[:len(truth) - lag]) ** 2) for lag in lags]
    dt = float(np.median(np.diff(data['t'])))
    return rmse, 100.0 * rmse / peak, float(lags[int(np.argmin(costs))] * dt)


def group_delay(config: EstimatorConfig, frequency: float = 1.0) -> float:
    """Analytic delay of the residual low-pass at `frequency` (order sections at cutoff)."""
    w, wc = 2 * math.pi * frequency, 2 * math.pi * config.cutoff
    return config.filter_order * math.atan(w / wc) / w


# Where the error of case A comes from: the same runs with parts of the noise switched off.
ABLATIONS = [
    ('case A as simulated', {}),
    ('no link disturbance', {'disturbance_std': [0.0] * 4}),
    ('no disturbance, no velocity noise', {'disturbance_std': [0.0] * 4,
                                           'velocity_noise_std': 0.0}),
    ('noise-free (no disturbance, no sensor noise)', {
        'disturbance_std': [0.0] * 4, 'velocity_noise_std': 0.0, 'jts_noise_std': [0.0] * 4,
        'jts_resolution': 0.0}),
]
UNFILTERED = {'method': 'sise', 'cutoff': 500.0, 'filter_order': 1}
ORACLE_RATES = (1.0, 2.0, 3.0, 5.0, 10.0, 30.0)   # force_rate values tried, N/sqrt(s)


def sim_noise(overrides: dict) -> tuple[float, float]:
    """Return the simulator's white link disturbance and velocity noise variances."""
    from ssarm_sim.simulator import SimConfig

    root = config_dir()
    cfg = SimConfig.from_yaml(str(root / 'sim.yaml'), str(root / 'case_a.yaml'),
                              overrides=overrides)
    disturbance = float(np.mean(np.array(cfg.disturbance_std) ** 2))
    return disturbance, float(cfg.velocity_noise_std) ** 2


def oracle_floor(model: RobotModel, base: EstimatorConfig, paper: dict[str, np.ndarray],
                 free: dict[str, np.ndarray], overrides: dict) -> float:
    """Percentage error of the default filter given what no estimator knows: a reference.

    The `kalman` method (its own code path), told the simulator's true noise levels
    (link disturbance, velocity noise), with its force covariance reset (25 N^2) at the TRUE
    instants of the force steps, and the random-walk rate chosen after the fact (the best of
    ORACLE_RATES on this very run).
    """
    disturbance, velocity = sim_noise(overrides)
    truth = paper['wrench'][:, :3]
    jumps = np.flatnonzero(np.linalg.norm(np.diff(truth, axis=0), axis=1) > 0.5) + 1
    cuts = [0, *jumps.tolist(), len(truth)]
    best = math.inf
    for rate in ORACLE_RATES:
        config = base.replace(method='kalman', force_rate=rate,
                              disturbance_variance=[max(disturbance, 1e-8)],
                              velocity_variance=[max(velocity, 1e-12)])
        est = make_estimator(model, config)
        est.set_calibrating(True)
        est.update_batch(free['t'], free['q'], free['qd'], free['effort'])
        est.set_calibrating(False)
        parts = []
        for a, b in itertools.pairwise(cuts):
            if a > 0:   # a step of the true force here: tell the filter
                est._p[est.n:, est.n:] += 25.0 * np.eye(est.m)
            parts.append(est.update_batch(paper['t'][a:b], paper['q'][a:b], paper['qd'][a:b],
                                          paper['effort'][a:b]))
        best = min(best, score(np.concatenate(parts), paper)[1])
    return best


def ablation(model: RobotModel, base: EstimatorConfig, duration: float, seed: int) -> None:
    """Print case A's error with parts of the noise removed, default vs unfiltered estimator."""
    print('\nCase A ablation (calibrated on a free run with the same noise): default '
          f'{base.method} vs well-posed sise with a 500 Hz single-section filter (no '
          'smoothing to speak of)')
    print('oracle: the kalman filter told the true noise levels and the true instants of the '
          'force steps, best force_rate chosen on the scored run (oracle_floor)')
    print(f'{"simulated":46s} | {"default":>17s} | {"unfiltered sise":>17s} | oracle')
    for label, overrides in ABLATIONS:
        paper = simulate('a', 'paper', duration, seed, overrides)
        free = simulate('a', 'free', duration, seed + 100, overrides)
        cells = []
        for config in (base, base.replace(**UNFILTERED)):
            est = make_estimator(model, config)
            est.set_calibrating(True)
            est.update_batch(free['t'], free['q'], free['qd'], free['effort'])
            est.set_calibrating(False)
            rmse, percent, _ = score(est.update_batch(paper['t'], paper['q'], paper['qd'],
                                                      paper['effort']), paper)
            cells.append(f'{rmse:6.3f} N {percent:5.2f} %')
        floor = oracle_floor(model, base, paper, free, overrides)
        print(f'{label:46s} | {" | ".join(cells)} | {floor:5.2f} %')


def main() -> None:
    """Run the benchmark and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=20.0, help='s of each sim run')
    parser.add_argument('--cases', default='abcd')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--ablation', action='store_true',
                        help='only the case A ablation (which noise costs how much)')
    args = parser.parse_args()
    warnings.simplefilter('ignore', UserWarning)
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    base = EstimatorConfig.from_yaml(config_dir() / 'estimator.yaml')
    if args.ablation:
        ablation(model, base, args.duration, args.seed)
        return
    print(f'estimator defaults: config/estimator.yaml (method {base.method}, cutoff '
          f'{base.cutoff} Hz x {base.filter_order}, analytic delay at 1 Hz '
          f'{group_delay(base) * 1e3:.1f} ms)')
    t0 = time.perf_counter()
    runs = {c: (simulate(c, 'paper', args.duration, args.seed),
                simulate(c, 'free', args.duration, args.seed + 100)) for c in args.cases}
    print(f'simulated {len(args.cases)} cases x 2 runs of {args.duration:g} s in '
          f'{time.perf_counter() - t0:.1f} s\n')
    header = ' | '.join(f'{CASE_NAMES[c]:>17s}' for c in args.cases)
    print(f'{"method":46s} | {header} | delay  | us/sample')
    print('-' * (46 + 20 * len(args.cases) + 22))
    paper_row = ' | '.join(f'{PAPER_TABLE_2[c][1]:6.3f} N {PAPER_TABLE_2[c][0]:5.2f} %'
                           for c in args.cases)
    print(f'{"paper, Table 2 (their simulation)":46s} | {paper_row} |')
    for label, overrides, calibrate in ROWS:
        config = base.replace(**overrides)
        cells, delays, costs = [], [], []
        for case in args.cases:
            paper, free = runs[case]
            est = make_estimator(model, config)
            if calibrate:
                est.set_calibrating(True)
                est.update_batch(free['t'], free['q'], free['qd'], free['effort'])
                est.set_calibrating(False)
            start = time.perf_counter()
            w = est.update_batch(paper['t'], paper['q'], paper['qd'], paper['effort'])
            costs.append((time.perf_counter() - start) / len(paper['t']) * 1e6)
            rmse, percent, delay = score(w, paper)
            cells.append(f'{rmse:6.3f} N {percent:5.2f} %')
            delays.append(delay)
        print(f'{label:46s} | {" | ".join(cells)} | {np.median(delays) * 1e3:4.0f} ms '
              f'| {np.median(costs):6.1f}')


if __name__ == '__main__':
    main()
