"""The wiping task in real time: ssarm_sim, ssarm_estimator, ssarm_impedance as separate processes.

Usage: .venv/bin/python benchmarks/closed_loop_realtime.py [--rates 1.0] [--feedback estimated]

For each real-time factor R, runs `ssarm_bringup --real-time-factor R --until-done` (no
lockstep: the simulator is paced at R x wall-clock time and steps whether or not the controller
has answered) beside an `ssarm_record` of the ground truth, the estimate and the task phase (a
fourth process), then judges the run from that bag as `make demo` does (ssarm_graph.wiping_demo:
ground-truth contact force from 1 s after the first contact to 1 s before lift-off) and counts
what real time costs: JointStates no command answered (the simulator's shutdown summary) and
the controller's watchdog holds (no wrench fresher than 20 ms of sim time).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from ssarm_force_estimator.cdr import WrenchDecoder
from ssarm_force_estimator.tools.bag_io import open_reader
from ssarm_graph.wiping_demo import Trace, evaluate


def trace_from_bag(path: Path) -> tuple[Trace, dict[str, int]]:
    """Rebuild the demo's trace from a recorded run; also count the watchdog holds."""
    trace = Trace()
    wrench = WrenchDecoder()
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
            elif topic == '/ssarm_impedance/state':
                phase = reader.deserialize(raw, connection.msgtype).data
                trace.phases.append((trace.last_stamp, phase))
                holds += phase == 'hold'
    finally:
        reader.close()
    counts = {'holds': holds}
    return trace, counts


JUDGED_TOPICS = ('/ft_sensor/wrench', '/estimated_wrench', '/ssarm_impedance/state')


def run(rate: float, feedback: str, workdir: Path) -> str:
    """Run the task at one real-time factor and return its table row."""
    bag = workdir / f'rt_{rate:g}_{feedback}'
    shutil.rmtree(bag, ignore_errors=True)
    log = workdir / f'{bag.name}.log'
    with log.open('w') as out:
        # A recorder of just what the judgement needs (each reader costs its publisher a DDS
        # write per message), started first so that it sees the whole run.
        recorder = subprocess.Popen(
            [sys.executable, '-m', 'ssarm_force_estimator.tools.record', '-o', str(bag),
             *JUDGED_TOPICS], stdout=out, stderr=subprocess.STDOUT)
        time.sleep(2.0)
        command = [sys.executable, '-m', 'ssarm_graph.bringup', '--feedback',
                   feedback, '--real-time-factor', str(rate), '--until-done']
        start = time.perf_counter()
        try:
            code = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, timeout=600,
                                  check=False).returncode
        finally:
            wall = time.perf_counter() - start
            time.sleep(0.5)
            recorder.send_signal(signal.SIGINT)
            recorder.wait(timeout=30)
    trace, counts = trace_from_bag(bag)
    result = evaluate(trace, feedback, 'admittance')
    summary = re.search(r'published (\d+) JointStates; (\d+) \(([\d.]+) %\) answered',
                        log.read_text())
    answered = f'{summary.group(3)} % of {summary.group(1)}' if summary else 'n/a'
    return (f'| {rate:g} | {feedback} | {code} | {result.final_phase} | {wall:.1f} | '
            f'{trace.last_stamp:.1f} | {result.mean_force:.3f} | {result.rms_percent:.2f} | '
            f'{result.min_force:.3f} | {result.lost_contact_samples} | '
            f'{result.estimator_rmse_z:.3f} | {answered} | {counts["holds"]} |')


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
          '2 N] | min F [N] | lost contact | estimator RMSE z [N] | JointStates answered | '
          'holds |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|---|')
    try:
        for rate in (float(r) for r in args.rates.split(',')):
            print(run(rate, args.feedback, workdir), flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(workdir, ignore_errors=True)
    print('answered: JointStates for which the simulator received a /joint_commands of the same '
          'stamp (its shutdown log); holds: entries into the watchdog hold (no wrench fresher '
          'than 20 ms of sim time)')


if __name__ == '__main__':
    np.seterr(all='ignore')
    main()
