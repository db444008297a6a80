"""Online calibration in ordinary use: free motion with intermittent pushes, from the nominal URDF.

Usage: .venv/bin/python benchmarks/online_calibration.py [--arms kuka_iiwa,franka_panda,xarm6]
       [--use 30] [--free 30] [--after 10] [--seed 1] [--set KEY=YAML ...]

Each arm is simulated as in benchmarks/calibration_arms.py (benchmarks/arm_sim.py: 10 % mass and
inertia error, 1 cm COM shifts, link-side friction, torque-sensor offsets and noise, velocity
noise). The "use" run is ordinary use: multi-sine free motion with pushes at the tool part of
the time (`pushes`: from 2 s on, one every ~2.5 s, 1 s long, 5-10 N in a random direction).
The default estimator (kalman) is scored on the use run after `--after` s (100 RMSE / max |F|,
max error, non-finite estimates) with:
- none:        calibration off (nominal URDF, start-up tare);
- calibrated:  the offline fit on a SEPARATE 30 s free run (`calibrating` on), then the use run;
- online:      `calibration: online` from the nominal URDF, on the use run alone.
Goal (issue 11 item 7): online <= 1.5 x calibrated after 10 s of use. Also printed: the share of
the use run the online estimator's detector saw as contact (its samples were used only in the
null space of J^T), its refits taken / accepted, and the per-sample cost of `update` with and
without online calibration (median / p99 / max, the sample path; the worker process runs
beside). `--timing S`: also in real time at 1 kHz, with refits taken when ready (`online`, as
the node) and at their stamp, waited for (`online-wait`, as offline tools).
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

from arm_sim import ARMS, simulate_arm
from calibration_arms import parse_overrides, score, score_cells

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator

CONDITIONS = ('none', 'calibrated', 'online')


def pushes(t: np.ndarray, seed: int, peak: float = 10.0, start: float = 2.0,
           every: float = 2.5, length: float = 1.0) -> np.ndarray:
    """Intermittent tip pushes (N, 3): smooth 1 s bumps of 0.5-1 x `peak` N, random directions."""
    rng = np.random.default_rng(seed)
    force = np.zeros((t.shape[0], 3))
    begin = start
    while begin < t[-1]:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        size = peak * rng.uniform(0.5, 1.0)
        phase = (t - begin) / length
        bump = np.where((phase > 0.0) & (phase < 1.0), np.sin(np.pi * phase) ** 2, 0.0)
        force += size * bump[:, None] * direction
        begin += every * rng.uniform(0.8, 1.2)
    return force


def config_for(model, condition: str, overrides: dict) -> EstimatorConfig:
    changes = {'urdf': '', 'base_link': model.base_link, 'tip_link': model.tip_link,
               **overrides}
    if condition == 'none':
        changes['calibration'] = 'off'
    elif condition == 'online':
        changes.update(calibration='online', calibration_duration=1.0)
    return EstimatorConfig().replace(**changes)


def per_sample(estimator, run, start: float) -> tuple[np.ndarray, np.ndarray]:
    """Run `update` sample by sample; return the wrenches and each call's duration (s)."""
    out = np.empty((run.t.shape[0], 6))
    spent = np.empty(run.t.shape[0])
    for k in range(run.t.shape[0]):
        began = time.perf_counter()
        out[k] = estimator.update(run.t[k] + start, run.q[k], run.qd[k], run.effort[k]).wrench
        spent[k] = time.perf_counter() - began
    return out, spent


def paced(estimator, run, start: float, seconds: float) -> np.ndarray:
    """Feed `update` in real time, one sample per dt of the run; return each call's duration.

    Between samples the loop sleeps (releases the GIL) as a node's executor waits for the next
    message; the online worker thread runs beside it meanwhile.
    """
    count = min(run.t.shape[0], round(seconds / (run.t[1] - run.t[0])))
    spent = np.empty(count)
    began = time.perf_counter()
    for k in range(count):
        due = began + run.t[k] - run.t[0]
        wait = due - time.perf_counter()
        if wait > 0.0:
            time.sleep(wait)
        tick = time.perf_counter()
        estimator.update(run.t[k] + start, run.q[k], run.qd[k], run.effort[k])
        spent[k] = time.perf_counter() - tick
    return spent


def main(args: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--arms', default=','.join(ARMS))
    parser.add_argument('--use', type=float, default=30.0, help='s of ordinary use')
    parser.add_argument('--free', type=float, default=30.0, help='s of the offline free run')
    parser.add_argument('--after', type=float, default=10.0, help='score after this many s')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--timing', type=float, default=0.0, metavar='S',
                        help='also time update in real time (1 kHz) for S s on the first arm')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=YAML',
                        help='override an estimator setting (every condition)')
    ns = parser.parse_args(args)
    overrides = parse_overrides(ns.set)
    warnings.simplefilter('ignore', UserWarning)
    rows = []
    timing: dict = {}
    for name in ns.arms.split(','):
        started = time.perf_counter()
        sim, free, use = simulate_arm(name, ns.seed, ns.free, ns.use,
                                      lambda t: pushes(t, ns.seed + 40))
        print(f'{name}: simulated {ns.free:g} + {ns.use:g} s in '
              f'{time.perf_counter() - started:.1f} s', file=sys.stderr)
        model = sim.nominal
        results, costs, extra = {}, {}, {}
        for condition in CONDITIONS:
            estimator = make_estimator(model, config_for(model, condition, overrides))
            if condition == 'calibrated':
                estimator.set_calibrating(True)
                estimator.update_batch(free.t, free.q, free.qd, free.effort)
                estimator.set_calibrating(False)
            began = time.perf_counter()
            estimate, spent = per_sample(estimator, use, 1000.0)
            wall = time.perf_counter() - began
            results[condition] = score(estimate, use.wrench, use.t, ns.after)
            costs[condition] = (np.median(spent) * 1e3, np.percentile(spent, 99) * 1e3,
                                spent.max() * 1e3, wall)
            online = getattr(estimator, 'online', None)
            if online is not None:
                online.wait()
                extra = {'refits': online.refits, 'accepted': online.accepted,
                         'contact': online.contact_share(), 'errors': len(online.errors),
                         'message': estimator.calibration_message}
                online.close()
        rows.append((name, model.n, results, costs, extra))
        if ns.timing > 0.0 and len(rows) == 1:
            for condition in ('none', 'online', 'online-wait'):
                estimator = make_estimator(model, config_for(model, condition.split('-')[0],
                                                             overrides))
                if estimator.online is not None:   # as the node: refits taken when ready
                    estimator.online.wait_for_refits = condition == 'online-wait'
                spent = paced(estimator, use, 2000.0, ns.timing)[1000:]
                timing[condition] = (np.median(spent) * 1e3, np.percentile(spent, 99) * 1e3,
                                     np.percentile(spent, 99.9) * 1e3, spent.max() * 1e3)
                if getattr(estimator, 'online', None) is not None:
                    timing[condition + ' refits'] = (estimator.online.accepted,
                                                     estimator.online.refits)
                    estimator.online.close()
            timing['arm'] = name
    header = (f'{"arm":<14}{"n":>3} | ' + ' | '.join(f'{c:>22}' for c in CONDITIONS)
              + f' | {"online/calib.":>13} | {"contact":>7} | {"refits":>9}')
    print(f'\n100 RMSE / max|F| [%], max error [N] (non-finite estimates) over the use run '
          f'after {ns.after:g} s of {ns.use:g} s')
    print(header)
    print('-' * len(header))
    for name, n, results, _, extra in rows:
        ratio = results['online'][0] / results['calibrated'][0]
        print(f'{name:<14}{n:>3} | ' + score_cells(results, CONDITIONS) + f' | {ratio:12.2f}x'
              f' | {100 * extra.get("contact", 0.0):6.1f}%'
              f' | {extra.get("accepted", 0):>3}/{extra.get("refits", 0):<3}  ')
        if extra.get('message') or extra.get('errors'):
            print(f'    online: {extra.get("message")} ({extra.get("errors")} worker errors)')
    print('\nper-sample cost of Estimator.update [ms]: median / p99 / max (wall of the run)')
    for name, _, _, costs, _ in rows:
        cells = [f'{c}: {m:.3f} / {p:.3f} / {x:.2f} ({w:.1f} s)'
                 for c, (m, p, x, w) in costs.items()]
        print(f'{name:<14} ' + ' | '.join(cells))
    if timing:
        print(f'\nreal time (1 kHz, {ns.timing:g} s of {timing["arm"]}\'s use run, after its '
              f'first second): Estimator.update [ms] median / p99 / p99.9 / max')
        for condition in ('none', 'online', 'online-wait'):
            m, p, p3, x = timing[condition]
            refits = timing.get(condition + ' refits')
            taken = f'   refits accepted / taken {refits[0]} / {refits[1]}' if refits else ''
            print(f'  {condition:<12} {m:.3f} / {p:.3f} / {p3:.3f} / {x:.2f}{taken}')
        print(f'  (online: refits taken when ready, as the node does; online-wait: at their '
              f'stamp, waited for if late); load average {os.getloadavg()[0]:.1f}, '
              f'{os.getloadavg()[1]:.1f}, {os.getloadavg()[2]:.1f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
