"""Contact detection on the simulator: 5 N pushes on the forearm, false contacts in free motion.

Usage: .venv/bin/python benchmarks/contact_detection.py [--cases abc] [--duration 60]
       [--pushes 40] [--set key=value ...]   (estimator overrides, e.g. contact_noise_multiple=6)

Per disturbance case (config/case_*.yaml over config/sim.yaml; the estimator as in
config/estimator.yaml): the `free` motion (the paper's joint sines, no force) for 20 s with the
estimator's `calibrating` on (free-motion calibration, seed 1); then from that state

- free: `--duration` s of the same motion (seed 2): every contact reported is false;
- push: the same motion with `--pushes` pushes of 5 N, 0.3 s each, one a second, on link_3
  (the forearm) 15 cm along it, perpendicular to it (+x, +y, -x, -y of its frame in turn;
  seed 3). Latency: first sample reported in contact minus the push's start; a push not
  reported while it lasts is missed. Contacts reported outside a push (and the 0.3 s after it
  for the release) are false.

The estimator runs `update_batch` with `joint_torques` (the values `update` gives the node) and
the detector is estimation.contact.ContactDetector, as the node builds it.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import yaml

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.contact import (
    ContactDetector,
    stiction_band,
    torque_thresholds,
)
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import config_dir, default_urdf_path

PUSH_FORCE = 5.0     # N
PUSH_LENGTH = 0.3    # s
PUSH_PERIOD = 1.0    # s
PUSH_LINK, PUSH_POINT = 'link_3', [0.0, 0.0, 0.15]
DIRECTIONS = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0])
GOAL_LATENCY = 0.020  # s
SETTLE = 0.3          # s at the start of a run not scored (the start-up tare)


def push_scenario(count: int) -> dict:
    """The free motion with `count` scripted pushes on the forearm (link frame directions)."""
    from ssarm_sim.scenario import BUILTIN

    scenario = copy.deepcopy(BUILTIN['free'])
    scenario['name'] = 'forearm_pushes'
    scenario['force'] = {'segments': [
        {'start': 1.0 + k * PUSH_PERIOD, 'end': 1.0 + k * PUSH_PERIOD + PUSH_LENGTH,
         'link': PUSH_LINK, 'point': PUSH_POINT, 'frame': 'tool', 'kind': 'constant',
         'value': [PUSH_FORCE * v for v in DIRECTIONS[k % len(DIRECTIONS)]]}
        for k in range(count)]}
    return scenario


def simulate(case: str, scenario: dict, duration: float, seed: int) -> dict[str, np.ndarray]:
    """Run the simulator core; return t, q, qd, effort."""
    from ssarm_sim.scenario import parse_scenario
    from ssarm_sim.simulator import SimConfig, Simulator

    root = config_dir()
    cfg = SimConfig.from_yaml(str(root / 'sim.yaml'), str(root / f'case_{case}.yaml'),
                              overrides={'seed': seed})
    sim = Simulator(cfg, parse_scenario(scenario, 4, scenario['name']))
    try:
        steps = [sim.step() for _ in range(round(duration / cfg.dt))]
    finally:
        sim.close()
    return {'t': np.array([s.t for s in steps]), 'q': np.array([s.q for s in steps]),
            'qd': np.array([s.qd for s in steps]), 'effort': np.array([s.effort for s in steps])}


def detect(estimator, config: EstimatorConfig, data: dict[str, np.ndarray]) -> np.ndarray:
    """Run a copy of the calibrated estimator and a fresh detector; return the contact flags."""
    est = copy.deepcopy(estimator)
    torques = np.zeros_like(data['q'])
    wrench = est.update_batch(data['t'], data['q'], data['qd'], data['effort'],
                              joint_torques=torques)
    detector = ContactDetector.for_estimator(config, est)
    return detector.update_batch(data['t'], np.linalg.norm(wrench[:, :3], axis=1), torques,
                                 data['qd'])


def onsets(flags: np.ndarray) -> np.ndarray:
    """Indices where the flags turn on."""
    return np.flatnonzero(np.diff(np.r_[False, flags].astype(int)) == 1)


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--cases', default='abc')
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--pushes', type=int, default=40)
    parser.add_argument('--set', nargs='*', default=[], metavar='KEY=VALUE')
    ns = parser.parse_args()
    overrides = {k: yaml.safe_load(v) for k, v in (item.split('=', 1) for item in ns.set)}
    config = EstimatorConfig.from_yaml(config_dir() / 'estimator.yaml', overrides)
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    from ssarm_sim.scenario import BUILTIN

    rows = []
    for case in ns.cases:
        started = time.perf_counter()
        estimator = make_estimator(model, config)
        calibration = simulate(case, BUILTIN['free'], 20.0, 1)
        estimator.set_calibrating(True)
        estimator.update_batch(calibration['t'], calibration['q'], calibration['qd'],
                               calibration['effort'])
        estimator.set_calibrating(False)
        thresholds = torque_thresholds(config, model.n)
        band = stiction_band(estimator)
        stick = getattr(estimator, 'stick_velocity', lambda: float('nan'))()

        free = simulate(case, BUILTIN['free'], ns.duration + SETTLE, 2)
        flags = detect(estimator, config, free)
        scored = free['t'] >= SETTLE
        false_free = len(onsets(flags & scored))
        share_free = 100.0 * float(np.mean(flags[scored]))

        pushed = simulate(case, push_scenario(ns.pushes), 1.0 + ns.pushes * PUSH_PERIOD, 3)
        flags = detect(estimator, config, pushed)
        t = pushed['t']
        latencies, missed, late = [], 0, []
        busy = np.zeros(len(t), dtype=bool)   # in a push or its release window
        for k in range(ns.pushes):
            start = 1.0 + k * PUSH_PERIOD
            inside = (t >= start) & (t < start + PUSH_LENGTH)
            busy |= (t >= start) & (t < start + PUSH_LENGTH + 0.3)
            hits = np.flatnonzero(inside & flags)
            # A contact reported just before the push began counts from the push's start.
            if hits.size:   # rounded to 1 us: stamps summed from 1 ms steps are 20.000000003 ms
                latencies.append(max(0.0, round(float(t[hits[0]]) - start, 6)))
            else:
                missed += 1
            if not hits.size or latencies[-1] > GOAL_LATENCY:
                rate = pushed['qd'][np.searchsorted(t, start)]
                late.append(f'{start:g} s ({"missed" if not hits.size else "late"}, '
                            f'|qd| {np.array2string(np.abs(rate), precision=2)} rad/s)')
        false_push = len(onsets(flags & ~busy & (t >= SETTLE)))
        lat = np.array(latencies) * 1e3
        within = int(np.sum(lat <= GOAL_LATENCY * 1e3))
        if late:
            print(f'case {case.upper()}: pushes missed or over 20 ms: {"; ".join(late)}')
        rows.append((case.upper(), thresholds, band, stick, false_free, share_free, len(lat),
                     missed,
                     float(np.median(lat)) if lat.size else float('nan'),
                     float(np.percentile(lat, 95)) if lat.size else float('nan'),
                     float(lat.max()) if lat.size else float('nan'), within, false_push,
                     time.perf_counter() - started))

    print(f'\nContact detection: {PUSH_FORCE:g} N pushes on {PUSH_LINK} ({ns.pushes}), '
          f'{ns.duration:g} s of free motion; force threshold {config.contact_force_threshold} '
          f'N, release {config.contact_release}, min duration {config.contact_min_duration} s')
    print('| case | joint thresholds N m | stiction band N m | stick velocity rad/s | '
          'false contacts, free '
          f'{ns.duration:g} s | time in contact, free | pushes detected | missed | latency '
          'median ms | p95 ms | max ms | within 20 ms | false contacts between pushes | run s |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|---|---|')
    for (case, thresholds, band, stick, false_free, share, detected, missed, median, p95, worst,
         within, false_push, seconds) in rows:
        print(f'| {case} | {np.array2string(thresholds, precision=2)} | '
              f'{np.array2string(band, precision=2)} | {stick:.4g} | {false_free} | '
              f'{share:.2f} % | '
              f'{detected}/{detected + missed} | {missed} | {median:.1f} | {p95:.1f} | '
              f'{worst:.1f} | {within}/{detected + missed} | {false_push} | {seconds:.0f} |')


if __name__ == '__main__':
    main()
