"""Speed of the simulator: real-time factor of the bare core and of the publishing node, per case.

Usage: .venv/bin/python benchmarks/sim_speed.py [--sim-seconds 10] [--node-seconds 4]

Core: Simulator.step() in a loop (scenario `paper`, case files A-D over config/sim.yaml); also
the tracking error of the joint servo. Node: SimNode free-running (real_time_factor 0) in this
process on its own executor, publishing /joint_states, /ft_sensor/wrench and /clock every step,
with no reader, or to a /joint_states reader in another process that counts what it receives.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))

import numpy as np

from ssarm_sim.simulator import SimConfig, Simulator

CONFIG = Path(__file__).resolve().parent.parent / 'config'
CASES = ('a', 'b', 'c', 'd')

COUNTER = r'''
import sys, time, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
rclpy.init()
node = Node('sim_speed_counter')
count = [0]
node.create_subscription(JointState, '/joint_states', lambda m: count.__setitem__(0, count[0] + 1),
                         QoSProfile(depth=10))
print('ready', flush=True)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(count[0], flush=True)
node.destroy_node()
rclpy.try_shutdown()
'''


def config_for(case: str, **overrides) -> SimConfig:
    return SimConfig.from_yaml(CONFIG / 'sim.yaml', CONFIG / f'case_{case}.yaml',
                               overrides=overrides)


def bench_core(case: str, sim_seconds: float) -> tuple[float, float, float, float, float]:
    """Return (RTF by wall time, RTF by CPU time, us/step CPU, max and rms tracking error mrad)."""
    with Simulator(config_for(case)) as sim:
        steps = round(sim_seconds / sim.dt)
        errors = np.empty((steps, sim.n))
        start, cpu = time.perf_counter(), time.process_time()
        for k in range(steps):
            sample = sim.step()
            errors[k] = sample.q_true - sample.setpoint
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return (sim_seconds / elapsed, sim_seconds / cpu, cpu / steps * 1e6,
            1e3 * np.max(np.abs(errors)), 1e3 * np.sqrt(np.mean(errors**2)))


def bench_node(case: str, batch: int, wall_seconds: float,
               subscriber: bool = True) -> tuple[float, float, float, int]:
    """Return (RTF by wall, RTF by CPU time, CPU us/step, JointStates the other process got)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from ssarm_sim.node import SimNode

    params = {**config_for(case).to_dict(), 'real_time_factor': 0.0, 'max_batch_steps': batch,
              'wait_for_subscribers': int(subscriber)}
    counter = None
    if subscriber:
        counter = subprocess.Popen([sys.executable, '-c', COUNTER, str(wall_seconds + 8.0)],
                                   stdout=subprocess.PIPE, text=True)
    context = Context()
    rclpy.init(context=context)
    node = None
    try:
        while counter is not None and counter.stdout.readline().strip() not in ('ready', ''):
            pass  # Fast DDS may log to stdout before 'ready'
        node = SimNode(context=context, parameter_overrides=[
            Parameter(key, value=value) for key, value in params.items()])
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while node.sim.step_count == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        first = node.sim.step_count
        start, cpu = time.perf_counter(), time.process_time()
        while time.perf_counter() - start < wall_seconds:
            executor.spin_once(timeout_sec=0.01)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        steps = node.sim.step_count - first
        executor.remove_node(node)
        executor.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    received = 0
    if counter is not None:
        lines = counter.communicate(timeout=30.0)[0].split()
        received = int(lines[-1]) if lines and lines[-1].isdigit() else 0
    sim_seconds = steps * params['dt']
    return sim_seconds / elapsed, sim_seconds / cpu, cpu / max(steps, 1) * 1e6, received


def main() -> None:
    """Print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--sim-seconds', type=float, default=10.0,
                        help='simulated seconds per core run')
    parser.add_argument('--node-seconds', type=float, default=4.0,
                        help='wall seconds per node run')
    parser.add_argument('--cases', default='abcd', help='subset of the cases a, b, c, d')
    args = parser.parse_args()
    cases = [c for c in CASES if c in args.cases.lower()]

    load = os.getloadavg()[0]
    print(f'Bare core, scenario paper, {args.sim_seconds:g} s of sim time per case '
          f'(dt = 1 ms, {os.cpu_count()} cores, load average {load:.2f} at start)')
    print('RTF by CPU time = sim seconds per CPU second of this process (what it would reach '
          'on an idle core)')
    print('| case | RTF (wall) | RTF (CPU time) | CPU us/step | max tracking error, mrad | '
          'rms, mrad |')
    print('|---|---|---|---|---|---|')
    for case in cases:
        rtf, rtf_cpu, us, worst, rms = bench_core(case, args.sim_seconds)
        print(f'| {case.upper()} | {rtf:.1f} | {rtf_cpu:.1f} | {us:.0f} | {worst:.1f} | '
              f'{rms:.1f} |')
    print()
    print(f'Node free-running (real_time_factor 0), publishing 3 topics per step, with no reader '
          f'or with a /joint_states reader in another process, {args.node_seconds:g} s wall per '
          'run')
    print('| case | reader | max_batch_steps | RTF (wall) | RTF (CPU time) | CPU us/step | '
          'JointStates received |')
    print('|---|---|---|---|---|---|---|')
    for case in cases:
        for subscriber, batch in ((False, 20), (True, 1), (True, 20), (True, 100)):
            rtf, rtf_cpu, us, received = bench_node(case, batch, args.node_seconds, subscriber)
            print(f'| {case.upper()} | {"other process" if subscriber else "none"} | {batch} | '
                  f'{rtf:.1f} | {rtf_cpu:.1f} | {us:.0f} | {received if subscriber else "-"} |')
    print(f'load average at the end: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
