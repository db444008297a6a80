"""Speed of the impedance controller: core step cost, node CPU and JointState-to-command latency.

Usage: .venv/bin/python benchmarks/impedance_node.py [--seconds 20] [--core-steps 20000]
(environment: BENCH_EXECUTORS='events single' selects the node's executors, BENCH_DEBUG=1 shows
the node's log)

Core: ImpedanceController.step() on a kinematic arm pressing on a spring table (the whole task:
joint move, approach, tare pause, contact, strokes), microseconds per call.
Node: ssarm_impedance runs in its own process (feedback ft_sensor, its console script and
config/impedance.yaml). This process plays the robot at 1 kHz of wall time: it publishes a
JointState (the arm follows the last command, a first-order servo) and the WrenchStamped of a
5000 N/m table with the same stamp, and receives /joint_commands. Reported: share of samples
answered, latency from publishing the pair to receiving the command with that stamp (a DDS
round trip plus the node's callbacks; p50/p99/max), and the node's CPU time over the run (from
/proc, in percent of one core).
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

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import config_dir, default_urdf_path
from ssarm_impedance.config import ImpedanceConfig
from ssarm_impedance.controller import ImpedanceController, Phase

START = np.array([0.0, 0.0, -1.0471976, -2.0943951])
STIFFNESS = 5000.0
TAU = 0.01  # s, servo time constant of the kinematic arm


class Arm:
    """Joints following the command with a first-order lag; a spring table at z = 0."""

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self.q = START.copy()

    def force(self) -> float:
        return max(0.0, -STIFFNESS * self.model.fk(self.q)[2, 3])

    def follow(self, command: np.ndarray, dt: float) -> None:
        self.q = self.q + (command - self.q) * min(dt / TAU, 1.0)


def core(steps: int) -> dict[str, float]:
    """Time ImpedanceController.step over a task on the kinematic arm."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    config = ImpedanceConfig.from_yaml(config_dir() / 'impedance.yaml',
                                       overrides={'feedback': 'ft_sensor'})
    controller = ImpedanceController(model, config)
    arm = Arm(model)
    costs = np.zeros(steps)
    phases: dict[str, float] = {}
    for k in range(steps):
        t = k * 1e-3
        force = arm.force()
        start = time.perf_counter()
        out = controller.step(t, arm.q, force, t)
        costs[k] = time.perf_counter() - start
        phases.setdefault(out.phase.value, t)
        arm.follow(out.q, 1e-3)
        if out.phase in (Phase.DONE, Phase.ERROR):
            costs = costs[:k + 1]
            break
    return {'steps': costs.size, 'mean_us': 1e6 * costs.mean(),
            'p99_us': 1e6 * np.percentile(costs, 99), 'max_us': 1e6 * costs.max(),
            'final': out.phase.value}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, s."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def node(seconds: float, executor: str) -> dict[str, float]:
    """Drive the node process at 1 kHz for `seconds`; return the measurements."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import WrenchStamped
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    script = Path(sys.executable).parent / 'ssarm_impedance'
    command = [str(script)] if script.exists() else \
        [sys.executable, '-c', 'from ssarm_impedance.node import main; main()']
    command += ['--executor', executor, '--ros-args',
                '--params-file', str(config_dir() / 'impedance.yaml'),
                '-p', 'feedback:=ft_sensor', '-p', 'wrench_wait_timeout:=0.002']
    quiet = None if os.environ.get('BENCH_DEBUG') else subprocess.DEVNULL
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=quiet)
    rclpy.init()
    bench = rclpy.create_node('impedance_bench')
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    joint_pub = bench.create_publisher(JointState, '/joint_states', qos)
    wrench_pub = bench.create_publisher(WrenchStamped, '/ft_sensor/wrench', qos)
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    arm = Arm(model)
    sent: dict[int, float] = {}
    latency: list[float] = []
    last_command = [arm.q.copy()]

    def on_command(msg: JointState) -> None:
        key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if key in sent:
            latency.append(time.perf_counter() - sent.pop(key))
        last_command[0] = np.asarray(msg.position, dtype=float)

    bench.create_subscription(JointState, '/joint_commands', on_command, qos)
    try:
        deadline = time.monotonic() + 20.0
        while bench.count_subscribers('/joint_states') < 1 or \
                bench.count_publishers('/joint_commands') < 1:
            rclpy.spin_once(bench, timeout_sec=0.05)
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError('the impedance node did not come up')
        time.sleep(1.0)
        cpu0 = cpu_seconds(process.pid)
        own0 = cpu_seconds(os.getpid())
        wall0 = time.perf_counter()
        n = int(seconds * 1000)
        joint = JointState()
        joint.name = list(model.joint_names)
        wrench = WrenchStamped()
        wrench.header.frame_id = 'base_link'
        for k in range(n):
            target = wall0 + k * 1e-3
            while (remaining := target - time.perf_counter()) > 0.0:
                rclpy.spin_once(bench, timeout_sec=remaining)
            arm.follow(last_command[0], 1e-3)
            stamp = Time(sec=k // 1000, nanosec=(k % 1000) * 1_000_000)
            joint.header.stamp = stamp
            joint.position = arm.q.tolist()
            joint.velocity = [0.0] * 4
            joint.effort = [0.0] * 4
            wrench.header.stamp = stamp
            wrench.wrench.force.z = arm.force()
            joint_pub.publish(joint)
            sent[k * 1_000_000] = time.perf_counter()
            wrench_pub.publish(wrench)
        end = time.perf_counter() + 0.5
        while time.perf_counter() < end:
            rclpy.spin_once(bench, timeout_sec=0.01)
        wall = time.perf_counter() - wall0
        cpu = cpu_seconds(process.pid) - cpu0
        own = cpu_seconds(os.getpid()) - own0
    finally:
        bench.destroy_node()
        rclpy.try_shutdown()
        process.send_signal(2)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
    lat = np.array(latency) * 1e3
    return {'sent': n, 'answered': lat.size, 'share': lat.size / n, 'p50_ms': np.median(lat),
            'p99_ms': np.percentile(lat, 99), 'max_ms': lat.max(),
            'cpu_percent': 100.0 * cpu / wall, 'bench_percent': 100.0 * own / wall,
            'wall': wall, 'load': os.getloadavg()[0]}


def main() -> int:
    """Run both measurements and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='node run, wall s')
    parser.add_argument('--core-steps', type=int, default=20000)
    ns = parser.parse_args()
    c = core(ns.core_steps)
    print('Impedance controller core (ImpedanceController.step, kinematic arm on a spring table)')
    print(f'{"steps":>8}{"mean [us]":>12}{"p99 [us]":>12}{"max [us]":>12}  final phase')
    print(f'{c["steps"]:>8d}{c["mean_us"]:>12.1f}{c["p99_us"]:>12.1f}{c["max_us"]:>12.1f}  '
          f'{c["final"]}')
    print()
    print(f'ssarm_impedance node at 1 kHz for {ns.seconds:g} s per executor (feedback ft_sensor)')
    print(f'{"executor":<10}{"sent":>8}{"answered":>10}{"share":>8}{"p50 [ms]":>10}'
          f'{"p99 [ms]":>10}{"max [ms]":>10}{"CPU [% core]":>14}{"robot CPU":>11}{"load":>7}')
    for executor in os.environ.get('BENCH_EXECUTORS', 'events single').split():
        r = node(ns.seconds, executor)
        print(f'{executor:<10}{r["sent"]:>8d}{r["answered"]:>10d}{100 * r["share"]:>7.1f}%'
              f'{r["p50_ms"]:>10.3f}{r["p99_ms"]:>10.3f}{r["max_ms"]:>10.3f}'
              f'{r["cpu_percent"]:>14.1f}{r["bench_percent"]:>11.1f}{r["load"]:>7.1f}')
    print('latency: publish(JointState k, wrench k) -> receipt of /joint_commands stamped k, '
          'including both DDS hops; robot CPU: this process (publisher at 1 kHz); load: 1-min '
          'load average of the machine (2 cores).')
    return 0


if __name__ == '__main__':
    sys.exit(main())
