"""The wiping task in real time: ssarm_sim, ssarm_estimator, ssarm_impedance as separate processes.

Usage: .venv/bin/python benchmarks/closed_loop_realtime.py [--rates 1.0] [--feedback estimated]

For each real-time factor R, runs `ssarm_bringup --real-time-factor R --until-done --record BAG`
(no lockstep: the simulator is paced at R x wall-clock time and steps whether or not the
controller has answered; the recorder is a fourth process), then judges the run from the bag
as `make demo` does (tools.wiping_demo.evaluate: ground-truth contact force from 1 s after the
first contact to 1 s before lift-off) and counts what real time costs: JointStates without a
command answering them, and the controller's watchdog holds (no wrench fresher than 20 ms of
sim time).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import random
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from ssarm_force_estimator.cdr import JointStateDecoder, WrenchDecoder
from ssarm_force_estimator.tools.bag_io import open_reader
from ssarm_force_estimator.tools.wiping_demo import Trace, evaluate


def trace_from_bag(path: Path) -> tuple[Trace, dict[str, int]]:
    """Rebuild the demo's trace from a recorded run; also count states, commands and holds."""
    trace = Trace()
    joints, wrench = JointStateDecoder(), WrenchDecoder()
    state_stamps: set[tuple[int, int]] = set()
    command_stamps: set[tuple[int, int]] = set()
    holds = 0
    reader = open_reader(path)
    try:
        for connection, _, raw in reader.messages():
            topic = connection.topic
            if topic in ('/ft_sensor/wrench', '/estimated_wrench',
                         '/ssarm_impedance/desired_wrench'):
                sec, nanosec, _, values = wrench.decode(raw)
                stamp = round(sec + 1e-9 * nanosec, 6)
                if topic == '/ft_sensor/wrench':
                    trace.truth[stamp] = values[:3].copy()
                    trace.last_stamp = max(trace.last_stamp, stamp)
                elif topic == '/estimated_wrench':
                    trace.estimate[stamp] = values[:3].copy()
                else:
                    trace.desired[stamp] = float(values[2])
            elif topic == '/joint_states':
                state_stamps.add(joints.decode(raw)[:2])
            elif topic == '/joint_commands':
                command_stamps.add(joints.decode(raw)[:2])
            elif topic == '/ssarm_impedance/state':
                phase = reader.deserialize(raw, connection.msgtype).data
                trace.phases.append((trace.last_stamp, phase))
                holds += phase == 'hold'
    finally:
        reader.close()
    counts = {'joint_states': len(state_stamps),
              'unanswered': len(state_stamps - command_stamps), 'holds': holds}
    return trace, counts


def run(rate: float, feedback: str, workdir: Path) -> str:
    """Run the task at one real-time factor and return its table row."""
    bag = workdir / f'rt_{rate:g}_{feedback}'
    shutil.rmtree(bag, ignore_errors=True)
    command = [sys.executable, '-m', 'ssarm_force_estimator.tools.bringup', '--feedback',
               feedback, '--real-time-factor', str(rate), '--until-done', '--record', str(bag)]
    start = time.perf_counter()
    log = workdir / f'{bag.name}.log'
    with log.open('w') as out:
        code = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, timeout=600,
                              check=False).returncode
    wall = time.perf_counter() - start
    trace, counts = trace_from_bag(bag)
    result = evaluate(trace, feedback, 'admittance')
    share = 100.0 * (1.0 - counts['unanswered'] / max(counts['joint_states'], 1))
    return (f'| {rate:g} | {feedback} | {code} | {result.final_phase} | {wall:.1f} | '
            f'{trace.last_stamp:.1f} | {result.mean_force:.3f} | {result.rms_percent:.2f} | '
            f'{result.min_force:.3f} | {result.lost_contact_samples} | '
            f'{result.estimator_rmse_z:.3f} | {counts["joint_states"]} | {share:.2f} | '
            f'{counts["holds"]} |')


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--rates', default='1.0', help='comma-separated real-time factors')
    parser.add_argument('--feedback', default='estimated',
                        choices=('estimated', 'ft_sensor', 'none'))
    parser.add_argument('--keep', type=Path, default=None, help='keep bags and logs here')
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(100, 200)))
    workdir = args.keep or Path(tempfile.mkdtemp(prefix='ssarm_rt_'))
    workdir.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    print(f'wiping task, separate processes, no lockstep; load average {load:.2f}, '
          f'{os.cpu_count()} cores')
    print('| RTF | feedback | exit | final phase | wall s | sim s | mean F [N] | RMS err [% of '
          '2 N] | min F [N] | lost contact | estimator RMSE z [N] | JointStates | answered % | '
          'holds |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|---|---|')
    try:
        for rate in (float(r) for r in args.rates.split(',')):
            print(run(rate, args.feedback, workdir), flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(workdir, ignore_errors=True)
    print('holds: entries into the watchdog hold (no wrench fresher than 20 ms of sim time); '
          'answered: JointStates with a /joint_commands of the same stamp')


if __name__ == '__main__':
    np.seterr(all='ignore')
    main()
