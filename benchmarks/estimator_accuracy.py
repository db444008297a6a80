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
ORACLE_RATES = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 1.0)   # N^2 per sample: random-walk variances tried


def sim_noise(overrides: dict) -> tuple[np.ndarray, float]:
    """Return the simulator's white joint torque variance (n,) and velocity noise std."""
    from ssarm_sim.simulator import SimConfig

    root = config_dir()
    cfg = SimConfig.from_yaml(str(root / 'sim.yaml'), str(root / 'case_a.yaml'),
                              overrides=overrides)
    torque = (np.array(cfg.disturbance_std) ** 2 + np.array(cfg.jts_noise_std) ** 2
              + cfg.jts_resolution ** 2 / 12.0)
    return torque, float(cfg.velocity_noise_std)


def oracle_floor(model: RobotModel, est, paper: dict[str, np.ndarray], torque_var: np.ndarray,
                 velocity_std: float) -> float:
    """Percentage error of a Kalman filter given what no estimator knows: a lower reference.

    State [qd; F]: qd_k = qd_{k-1} + dt M^-1 (tau_k - h + J^T F_k + w), qd measured with the
    simulator's velocity noise, w its white joint torque (link disturbance, JTS noise), F a
    random walk whose covariance is reset (25 N^2) at the TRUE instants of the force steps, and
    the random-walk rate chosen after the fact (best of ORACLE_RATES on this very run). M and h
    come from the nominal URDF with the free-motion calibration `est` learned.
    """
    q, qd, tau, t = paper['q'], paper['qd'], paper['effort'], paper['t']
    count, n = q.shape
    reg, theta = est.pipeline.regressor, est.theta
    mass = model.mass_matrix(q)
    start = 0
    for term in reg.terms:   # the calibrated inertia scales change M
        size = 4 * n if term == 'gravity' else n
        if term == 'inertia':
            for j in range(n):
                unit = np.zeros((count, n))
                unit[:, j] = 1.0
                mass[:, :, j] += reg.inertia_regressor(q, unit) @ theta[start:start + size]
        start += size
    zeros = np.zeros_like(qd)
    bias = model.rnea(q, qd, zeros) + reg.correction(q, qd, zeros, theta)
    g = np.swapaxes(model.jacobian(q)[:, :3, :], 1, 2)
    qdd = np.vstack([zeros[:1], np.diff(qd, axis=0) / np.diff(t)[:, None]])
    raw = np.einsum('kij,kj->ki', mass, qdd) + bias - tau
    tare = raw[1:100].mean(axis=0)          # the force is zero for the first 0.5 s
    truth = paper['wrench'][:, :3]
    jumps = set((np.flatnonzero(np.linalg.norm(np.diff(truth, axis=0), axis=1) > 0.5)
                 + 1).tolist())
    r_meas = max(velocity_std, 1e-5) ** 2 * np.eye(n)
    best = math.inf
    for rate in ORACLE_RATES:
        x = np.concatenate([qd[0], np.zeros(3)])
        cov = np.diag([r_meas[0, 0]] * n + [100.0] * 3)
        out = np.zeros((count, 3))
        for k in range(1, count):
            dt = t[k] - t[k - 1]
            inv = np.linalg.inv(mass[k])
            cov[n:, n:] += (rate + (25.0 if k in jumps else 0.0)) * np.eye(3)
            phi = np.eye(n + 3)
            phi[:n, n:] = dt * inv @ g[k]
            x = phi @ x
            x[:n] += dt * inv @ (tau[k] + tare - bias[k])
            cov = phi @ cov @ phi.T
            cov[:n, :n] += dt * dt * (inv * torque_var) @ inv.T
            gain = cov[:, :n] @ np.linalg.inv(cov[:n, :n] + r_meas)
            x = x + gain @ (qd[k] - x[:n])
            cov = cov - gain @ cov[:n, :]
            cov = 0.5 * (cov + cov.T)
            out[k] = x[n:]
        wrench = np.zeros((count, 6))
        wrench[:, :3] = out
        best = min(best, score(wrench, paper)[1])
    return best


def ablation(model: RobotModel, base: EstimatorConfig, duration: float, seed: int) -> None:
    """Print case A's error with parts of the noise removed, default vs unfiltered estimator."""
    print('\nCase A ablation (calibrated on a free run with the same noise): default '
          f'kalman ({base.cutoff:g} Hz x {base.filter_order}) vs well-posed sise with a '
          '500 Hz single-section filter (no smoothing to speak of)')
    print('oracle: Kalman filter told the true noise levels and the true instants of the '
          'force steps, best random-walk rate chosen on the scored run (oracle_floor)')
    print(f'{"simulated":46s} | {"default":>17s} | {"unfiltered sise":>17s} | oracle')
    for label, overrides in ABLATIONS:
        paper = simulate('a', 'paper', duration, seed, overrides)
        free = simulate('a', 'free', duration, seed + 100, overrides)
        cells, calibrated = [], []
        for config in (base, base.replace(**UNFILTERED)):
            est = make_estimator(model, config)
            est.set_calibrating(True)
            est.update_batch(free['t'], free['q'], free['qd'], free['effort'])
            est.set_calibrating(False)
            rmse, percent, _ = score(est.update_batch(paper['t'], paper['q'], paper['qd'],
                                                      paper['effort']), paper)
            cells.append(f'{rmse:6.3f} N {percent:5.2f} %')
            calibrated.append(est)
        floor = oracle_floor(model, calibrated[0], paper, *sim_noise(overrides))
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
