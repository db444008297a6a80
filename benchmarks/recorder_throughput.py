"""Does ssarm_record lose messages? Count what it writes while topics are published at 1 kHz.

Usage: .venv/bin/python benchmarks/recorder_throughput.py [--seconds 60] [--rate 1000]
       [--storage mcap|sqlite3] [--compression-mode none|message|file]

A publisher process sends /joint_states and /ft_sensor/wrench (reliable, depth 10, as ssarm_sim
does) at `--rate` Hz each for `--seconds`, numbering every message in its header stamp. The
recorder runs as its own process (ssarm_record, stopped with SIGINT like ssarm_bringup does).
Afterwards the bag is read back: per topic, messages published, recorded, missing, duplicated,
out of order, and the recorder's CPU use. Goal: 0 missing at 1 kHz over >= 60 s.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import resource
import shutil
import signal
import subprocess
import sys
import tempfile

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))

import numpy as np

from ssarm_force_estimator.cdr import decode_joint_states, decode_wrenches
from ssarm_force_estimator.tools.bag_io import open_reader

REPO = Path(__file__).resolve().parent.parent
TOPICS = ('/joint_states', '/ft_sensor/wrench')

PUBLISHER = r'''
import sys, time, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from geometry_msgs.msg import WrenchStamped
seconds, rate = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = Node('recorder_throughput_publisher')
qos = QoSProfile(depth=10)
js_pub = node.create_publisher(JointState, '/joint_states', qos)
w_pub = node.create_publisher(WrenchStamped, '/ft_sensor/wrench', qos)
deadline = time.monotonic() + 30
while js_pub.get_subscription_count() == 0 or w_pub.get_subscription_count() == 0:
    if time.monotonic() > deadline:
        sys.exit('recorder did not subscribe')
    time.sleep(0.01)
time.sleep(0.5)
js = JointState()
js.name = ['joint_1', 'joint_2', 'joint_3', 'joint_4']
ws = WrenchStamped()
ws.header.frame_id = 'base_link'
count = int(seconds * rate)
late = 0
start = time.perf_counter()
for i in range(count):
    target = start + i / rate
    while True:
        remaining = target - time.perf_counter()
        if remaining <= 0:
            break
        time.sleep(remaining if remaining > 0.0005 else 0)
    if time.perf_counter() - target > 0.005:
        late += 1
    js.header.stamp.sec, js.header.stamp.nanosec = divmod(i, 1_000_000_000)
    js.position = [i * 1e-3, 0.1, 0.2, 0.3]
    js.velocity = [0.0, 0.1, 0.2, 0.3]
    js.effort = [1.0, 2.0, 3.0, 4.0]
    js_pub.publish(js)
    ws.header.stamp = js.header.stamp
    ws.wrench.force.z = float(i)
    w_pub.publish(ws)
elapsed = time.perf_counter() - start
print(f'{count} {elapsed:.3f} {late}', flush=True)
time.sleep(1.0)
node.destroy_node()
rclpy.shutdown()
'''


def main() -> int:
    """Run publisher and recorder, read the bag back and print the counts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--rate', type=float, default=1000.0)
    parser.add_argument('--storage', default='mcap', choices=('mcap', 'sqlite3'))
    parser.add_argument('--compression-mode', default='none',
                        choices=('none', 'message', 'file'))
    ns = parser.parse_args()

    folder = Path(tempfile.mkdtemp(prefix='recorder_throughput_'))
    bag = folder / 'bag'
    recorder = subprocess.Popen(
        [sys.executable, '-m', 'ssarm_force_estimator.tools.record', '-o', str(bag),
         '-s', ns.storage, '--compression-mode', ns.compression_mode, *TOPICS],
        cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        publisher = subprocess.run([sys.executable, '-c', PUBLISHER, str(ns.seconds),
                                    str(ns.rate)], cwd=REPO, capture_output=True, text=True,
                                   timeout=ns.seconds + 120, check=False)
        if publisher.returncode != 0:
            print(publisher.stderr, file=sys.stderr)
            return 1
        sent, elapsed, late = publisher.stdout.split()
        sent = int(sent)
        recorder.send_signal(signal.SIGINT)
        _, err = recorder.communicate(timeout=60)
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        reader = open_reader(bag)
        try:
            raws: dict[str, list[bytes]] = {t: [] for t in TOPICS}
            for connection, _, data in reader.messages():
                raws[connection.topic].append(data)
        finally:
            reader.close()
        size_mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6

        print(f'published {sent} messages per topic in {float(elapsed):.2f} s '
              f'({sent / float(elapsed):.0f} Hz each, {late} sent > 5 ms late); storage '
              f'{ns.storage}, compression {ns.compression_mode}, bag {size_mb:.1f} MB')
        print(f'recorder exit code {recorder.returncode}; CPU of child processes '
              f'{usage.ru_utime + usage.ru_stime:.1f} s')
        header = (f'{"topic":<20} {"published":>10} {"recorded":>9} {"missing":>8} '
                  f'{"duplicate":>9} {"reordered":>9}')
        print(header)
        print('-' * len(header))
        lost = 0
        for topic in TOPICS:
            if topic == '/joint_states':
                numbers = decode_joint_states(raws[topic], ('joint_1',)).stamps
            else:
                numbers = decode_wrenches(raws[topic]).stamps
            unique = np.unique(numbers)
            missing = sent - int(np.isin(np.arange(sent), unique).sum())
            duplicate = len(numbers) - len(unique)
            reordered = int(np.sum(np.diff(numbers) < 0))
            lost += missing
            print(f'{topic:<20} {sent:>10} {len(numbers):>9} {missing:>8} {duplicate:>9} '
                  f'{reordered:>9}')
        print(f'\ngoal: 0 missing at 1 kHz over >= 60 s: '
              f'{"ok" if lost == 0 and ns.seconds >= 60 and ns.rate >= 1000 else "see above"}')
        print(err.strip().splitlines()[-1] if err.strip() else '', file=sys.stderr)
        return 0 if lost == 0 else 1
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == '__main__':
    sys.exit(main())
