"""Calibration on arms beyond the SS-arm: no calibration vs a 1 s start-up vs a free-motion bag.

Usage: .venv/bin/python benchmarks/calibration_arms.py [--arms kuka_iiwa,franka_panda,xarm6]
       [--free 30] [--test 20] [--seed 1]

Each arm (benchmarks/arm_sim.py: PyBullet, any URDF chain) is simulated with 10 % mass and
inertia error (alternating sign), 1 cm COM shifts, link-side viscous + Coulomb friction, torque
sensor offsets and noise, velocity noise and ssarm_sim's sample timing. A SEPARATE free-motion
run (another reference) is the calibration data; the test run has a scripted tip force (zero for
the first 2 s, then up to ~12 N). The default estimator (kalman) is scored on the test run,
100 RMSE / max |F| and max error, after `--skip` s, with:
- none:       calibration off (nominal URDF, start-up tare);
- startup 1s: calibration: startup over the test run's first 1.0 s (no force then);
- calibrated: the free run with `calibrating` on first (what ssarm_calibrate fits);
- calib. fixed noise: the same without the learned noise levels (learn_* off);
- true URDF + calib.: calibrated as above, but from the TRUE inertials (the reference: what is
  left when the URDF's errors are gone; friction and offsets are still calibrated).
Goals (issue 11): calibrated <= 4 % on each arm, start-up never worse than none, no non-finite.
`--timing`: the free run of the first arm as a 1 kHz bag, `ssarm_calibrate` on it as a user runs
it (a fresh process, wall clock, second of two runs: compiled kernels cached); goal < 10 s for
30 s.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from arm_sim import ARMS, pybullet_urdf, scripted_force, simulate_arm

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator

CONDITIONS = ('none', 'startup 1s', 'calibrated', 'calib. fixed noise', 'true URDF + calib.')


def score(estimate: np.ndarray, truth: np.ndarray, t: np.ndarray, skip: float
          ) -> tuple[float, float, int]:
    """Return (100 RMSE / max |F|, max |error| N, non-finite count) after `skip` s."""
    bad = int((~np.isfinite(estimate[:, :3])).any(axis=1).sum())
    rows = (t >= t[0] + skip) & np.isfinite(estimate[:, :3]).all(axis=1)
    if not rows.any():
        return float('inf'), float('inf'), bad
    error = np.linalg.norm(estimate[rows, :3] - truth[rows, :3], axis=1)
    peak = float(np.max(np.linalg.norm(truth[rows, :3], axis=1)))
    return 100.0 * float(np.sqrt(np.mean(error ** 2))) / peak, float(error.max()), bad


def score_cells(results: dict, conditions) -> str:
    """Return a table row's cells: each condition's score as `pct % worst N (non-finite)`."""
    cells = []
    for condition in conditions:
        pct, worst, bad = results[condition]
        cells.append(f'{pct:7.2f} % {worst:6.2f} N ({bad})'.rjust(22))
    return ' | '.join(cells)


def parse_overrides(items: list[str]) -> dict:
    """Return the estimator settings of `--set KEY=YAML` items."""
    import yaml

    return {k: yaml.safe_load(v) for k, v in (item.split('=', 1) for item in items)}


def run_condition(model, condition: str, free, test, overrides: dict | None = None
                  ) -> np.ndarray:
    """Return the estimates of the test run under one condition."""
    changes = {'urdf': '', 'base_link': model.base_link, 'tip_link': model.tip_link,
               **(overrides or {})}
    if condition == 'none':
        changes['calibration'] = 'off'
    elif condition == 'startup 1s':
        changes.update(calibration='startup', calibration_duration=1.0)
    elif condition == 'calib. fixed noise':
        changes.update(learn_velocity_noise=False)
        if 'learn_disturbance_noise' in EstimatorConfig.parameter_names():
            changes['learn_disturbance_noise'] = False
    config = EstimatorConfig().replace(**changes)
    estimator = make_estimator(model, config)
    if condition.startswith(('calib', 'true')):
        estimator.set_calibrating(True)
        estimator.update_batch(free.t, free.q, free.qd, free.effort)
        estimator.set_calibrating(False)
    return estimator.update_batch(test.t + 1000.0, test.q, test.qd, test.effort)


def time_tool(name: str, sim, free, directory: Path) -> list[tuple[float, float]]:
    """Write `free` as a bag and time `ssarm_calibrate` on it twice: (wall, CPU) s."""
    import subprocess

    from ssarm_graph.sim_bag import write_bag

    relative, base, tip = ARMS[name]
    bag = directory / f'{name}_free'
    stamps = 1_700_000_000_000_000_000 + np.round(free.t * 1e9).astype(np.int64)
    write_bag(bag, stamps, sim.nominal.joint_names, free.q, free.qd, free.effort, free.wrench,
              frame_id=base, force=True)
    command = [sys.executable, '-m', 'ssarm_force_estimator.tools.calibrate', str(bag),
               '--urdf', str(pybullet_urdf(relative)), '--base-link', base, '--tip-link', tip,
               '-o', str(directory / 'calibration.yaml'), '--force', '--quiet']
    import resource

    times = []
    for _ in range(2):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        times.append((time.perf_counter() - started,
                      after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime))
    return times


def main(args: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--arms', default=','.join(ARMS))
    parser.add_argument('--free', type=float, default=30.0, help='s of free motion')
    parser.add_argument('--test', type=float, default=20.0, help='s of the test run')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--skip', type=float, default=1.0)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=YAML',
                        help='override an estimator setting, e.g. --set calibration_ridge=0.0')
    parser.add_argument('--timing', action='store_true',
                        help='also time ssarm_calibrate on the first arm\'s free run')
    ns = parser.parse_args(args)
    overrides = parse_overrides(ns.set)
    warnings.simplefilter('ignore', UserWarning)
    rows = []
    timing = None
    for name in ns.arms.split(','):
        started = time.perf_counter()
        sim, free, test = simulate_arm(name, ns.seed, ns.free, ns.test,
                                       lambda t: scripted_force(t, ns.seed + 20))
        if ns.timing and timing is None:
            import tempfile

            with tempfile.TemporaryDirectory() as directory:
                timing = (name, time_tool(name, sim, free, Path(directory)))
        simulated = time.perf_counter() - started
        results = {}
        for condition in CONDITIONS:
            model = sim.true if condition.startswith('true') else sim.nominal
            estimate = run_condition(model, condition, free, test, overrides)
            results[condition] = score(estimate, test.wrench, test.t, ns.skip)
        rows.append((name, sim.nominal.n, results, simulated))
        print(f'{name}: simulated {ns.free:g} + {ns.test:g} s in {simulated:.1f} s',
              file=sys.stderr)
    header = f'{"arm":<14}{"n":>3} | ' + ' | '.join(f'{c:>22}' for c in CONDITIONS)
    print('\n100 RMSE / max|F| [%], max error [N] (non-finite estimates)')
    print(header)
    print('-' * len(header))
    for name, n, results, _ in rows:
        print(f'{name:<14}{n:>3} | ' + score_cells(results, CONDITIONS))
    if timing is not None:
        name, times = timing
        print(f'\nssarm_calibrate on {name}\'s {ns.free:g} s 1 kHz free-motion bag: '
              f'{times[1][0]:.2f} s wall, {times[1][1]:.2f} s CPU (first run {times[0][0]:.2f} '
              f's wall, {times[0][1]:.2f} s CPU); load average {os.getloadavg()[0]:.1f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
