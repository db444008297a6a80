"""The ssarm_estimator node under a 1 kHz JointState stream from another process.

Usage: .venv/bin/python benchmarks/estimator_node.py [--duration 60] [--executors single,events]

The estimator runs in a process of its own (reliable QoS); this process publishes JointState at
1 kHz (absolute schedule, stamps = send time) and records /estimated_wrench. Printed per
executor: share of samples answered after the first answer (discovery), round-trip latency
(publish -> estimate received here: two DDS hops, this process's own executor and the
estimator) p50/p99, the estimator's in-node latency (callback start -> publish done, from its
~/status) and the CPU of the estimator process (utime + stime from /proc over the run, % of one
core). The relay rows replace the estimator by a node that answers each JointState with an empty
WrenchStamped: what rclpy and DDS cost on this machine before any estimation (relay-raw: raw
bytes in and out, as the estimator does).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import random
import subprocess
import sys
import threading
import time

import numpy as np


def cpu_seconds(pid: int) -> float:
    """Return utime + stime of a process in seconds."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run(executor: str, duration: float, rate: float, method: str) -> dict[str, float]:
    """Run one estimator process and stream to it; return the measurements."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import WrenchStamped
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from ssarm_force_estimator.model import RobotModel
    from ssarm_force_estimator.resources import default_urdf_path

    if executor.startswith('relay-'):   # the floor: rclpy + DDS with no estimation at all
        command = [sys.executable, __file__, '--relay', executor.split('-', 1)[1]]
    else:
        command = [sys.executable, '-m', 'ssarm_force_estimator.estimator_node']
        command += ['--executor', executor]
        command += ['--ros-args', '-p', 'reliable:=true', '-p', f'method:={method}',
                    '-p', 'robot_description_timeout:=0.0', '--log-level', 'warn']
    proc = subprocess.Popen(command)
    rclpy.init()
    node = rclpy.create_node('estimator_bench')
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(JointState, '/joint_states', qos)
    sent: dict[int, float] = {}
    latencies: list[float] = []
    answered: list[int] = []

    def on_wrench(msg: WrenchStamped) -> None:
        key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        start = sent.get(key)
        if start is not None:
            latencies.append(time.perf_counter() - start)
            answered.append(key)

    node.create_subscription(WrenchStamped, '/estimated_wrench', on_wrench, qos)
    status: dict[str, str] = {}

    def on_status(msg: DiagnosticStatus) -> None:
        status.update({kv.key: kv.value for kv in msg.values})

    node.create_subscription(DiagnosticStatus, '/ssarm_estimator/status', on_status, 10)
    spinner = SingleThreadedExecutor()
    spinner.add_node(node)
    stop = threading.Event()
    thread = threading.Thread(target=lambda: [spinner.spin_once(0.01) for _ in iter(
        stop.is_set, True)], daemon=True)
    thread.start()
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    q0 = np.array([0.0, 0.5, -1.2, -1.0])
    effort = model.gravity_torques(q0)
    msg = JointState()
    msg.name = list(model.joint_names)
    try:
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        cpu0, wall0 = None, None
        period = 1.0 / rate
        start = time.perf_counter()
        count = int(duration * rate)
        for k in range(count):
            target = start + k * period
            now = time.perf_counter()
            if target > now:     # sleep, do not spin: the estimator needs the CPU
                time.sleep(target - now)
            t = time.time()
            msg.header.stamp.sec = int(t)
            msg.header.stamp.nanosec = int((t - int(t)) * 1e9)
            phase = 0.3 * np.sin(2 * np.pi * 0.2 * k * period)
            msg.position = [float(v) for v in q0 + phase]
            msg.velocity = [float(v) for v in np.full(4, 0.3 * 2 * np.pi * 0.2)]
            msg.effort = [float(v) for v in effort]
            key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            sent[key] = time.perf_counter()
            pub.publish(msg)
            if cpu0 is None and answered:
                cpu0, wall0 = cpu_seconds(proc.pid), time.perf_counter()
        time.sleep(0.5)
        cpu1, wall1 = cpu_seconds(proc.pid), time.perf_counter()
    finally:
        stop.set()
        thread.join(timeout=2.0)
        node.destroy_node()
        rclpy.try_shutdown()
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
    order = {key: i for i, key in enumerate(sent)}
    first = min((order[key] for key in answered), default=0)   # discovery done from here
    expected = count - first
    got = len({key for key in answered if order[key] >= first})
    lat = np.array(latencies[1:]) * 1e3
    return {'answered': 100.0 * got / max(expected, 1), 'expected': expected,
            'p50': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'p99': float(np.percentile(lat, 99)) if lat.size else float('nan'),
            'cpu': 100.0 * (cpu1 - cpu0) / (wall1 - wall0) if cpu0 is not None else float('nan'),
            'node_p50': float(status.get('latency_p50_ms', 'nan')),
            'node_p99': float(status.get('latency_p99_ms', 'nan'))}


def relay(executor: str) -> None:
    """A node that answers each JointState with an empty WrenchStamped: rclpy + DDS alone."""
    from geometry_msgs.msg import WrenchStamped
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from ssarm_force_estimator.cdr import WrenchEncoder, decode_stamp
    from ssarm_force_estimator.node_runtime import make_executor, spin_until_shutdown

    rclpy.init()
    node = rclpy.create_node('relay')
    pub = node.create_publisher(WrenchStamped, '/estimated_wrench', 10)

    def on_joint_state(msg: JointState) -> None:
        out = WrenchStamped()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = 'base_link'
        pub.publish(out)

    encoder = WrenchEncoder('base_link')
    zeros = [0.0] * 6    # Python floats, as the estimator packs its estimate

    def on_raw(raw: bytes) -> None:     # the estimator's I/O path, without the estimation
        pub.publish(encoder.encode(*decode_stamp(raw), zeros))

    raw = executor.startswith('raw-')
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(JointState, '/joint_states', on_raw if raw else on_joint_state, qos,
                             raw=raw)
    spinner = make_executor(executor.removeprefix('raw-'), None)
    spinner.add_node(node)
    try:
        spin_until_shutdown(spinner)
    finally:
        rclpy.try_shutdown()


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=60.0)
    parser.add_argument('--rate', type=float, default=1000.0)
    parser.add_argument('--executors',
                        default='single,events,relay-single,relay-events,relay-raw-events')
    parser.add_argument('--method', default='kalman')
    parser.add_argument('--one', help=argparse.SUPPRESS)     # internal: run one executor
    parser.add_argument('--relay', help=argparse.SUPPRESS)   # internal: be the relay node
    args = parser.parse_args()
    if args.relay:
        relay(args.relay)
        return
    if args.one:
        r = run(args.one, args.duration, args.rate, args.method)
        print(f'{args.one:12s} | {r["answered"]:8.2f}% | {r["p50"]:8.3f} ms | '
              f'{r["p99"]:7.3f} ms | {r["node_p50"]:8.3f} ms | {r["node_p99"]:7.3f} ms | '
              f'{r["cpu"]:5.1f} %   ({r["expected"]} samples)')
        return
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(100, 200)))
    print(f'{args.rate:g} Hz JointState for {args.duration:g} s, method {args.method}, '
          f'ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}')
    print(f'{"executor":12s} | {"answered":>9s} | {"round trip":>11s} | {"p99":>10s} | '
          f'{"in node p50":>11s} | {"p99":>10s} | {"CPU":>7s}')
    for name in args.executors.split(','):
        # Each executor in a fresh benchmark process (rclpy is initialised once per process).
        subprocess.run([sys.executable, __file__, '--one', name, '--duration',
                        str(args.duration), '--rate', str(args.rate), '--method', args.method],
                       check=False)


if __name__ == '__main__':
    main()
