"""Tests of ssarm_replay: record -> replay round trip, other tools' bags, options and errors."""

from __future__ import annotations

import itertools
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from ssarm_force_estimator.tools import replay
from ssarm_force_estimator.tools.bag_io import typestore

REPO = Path(__file__).resolve().parents[3]


def run_tool(module: str, *args: str) -> subprocess.Popen:
    """Start a bag tool as a child process (it inherits the test's ROS_DOMAIN_ID)."""
    return subprocess.Popen([sys.executable, '-m', f'ssarm_force_estimator.tools.{module}',
                             *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ))


def finish(process: subprocess.Popen, sig: int | None = None, timeout: float = 30.0):
    """Optionally signal the child by PID, then return its exit code and stderr."""
    if sig is not None and process.poll() is None:
        process.send_signal(sig)
    try:
        _, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
        pytest.fail(f'process {process.pid} did not finish: {err}')
    return process.returncode, err


class Listener:
    """Subscribe to topics in a background executor and keep what arrives, with arrival times."""

    def __init__(self, context, subscriptions: dict[str, type]) -> None:
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.node = Node('replay_test_listener', context=context)
        self.received: dict[str, list] = {topic: [] for topic in subscriptions}
        self.times: dict[str, list[float]] = {topic: [] for topic in subscriptions}
        for topic, cls in subscriptions.items():
            self.node.create_subscription(cls, topic, self._keep(topic), 1000)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.running = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _keep(self, topic: str):
        def callback(msg) -> None:
            self.received[topic].append(msg)
            self.times[topic].append(time.monotonic())
        return callback

    def _spin(self) -> None:
        while self.running:
            self.executor.spin_once(timeout_sec=0.05)

    def wait_for(self, topic: str, count: int, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.received[topic]) < count and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        self.running = False
        self.thread.join(timeout=5)
        self.node.destroy_node()


def joint_state(i: int, names: list[str]):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(i * 2_000_000, 1_000_000_000)
    msg.name = list(names)
    msg.position = [0.01 * i + k for k in range(len(names))]
    msg.velocity = [0.5 * k - i for k in range(len(names))]
    msg.effort = [float(i * k) for k in range(len(names))]
    return msg


def fields(msg) -> tuple:
    """Decoded JointState fields, comparable between rclpy and rosbags messages."""
    return (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id,
            list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort))


def test_record_replay_round_trip(ros_context, tmp_path):
    """What a node publishes is recorded, replayed and received with equal decoded fields."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    bag = tmp_path / 'roundtrip'
    names = ['joint_1', 'joint_2', 'joint_3', 'joint_4']
    sent = [joint_state(i, names) for i in range(200)]
    recorder = run_tool('record', '-o', str(bag), '--poll-interval', '0.1', '/joint_states')
    node = Node('replay_test_publisher', context=ros_context)
    try:
        pub = node.create_publisher(JointState, '/joint_states', 10)
        deadline = time.monotonic() + 15
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline, 'recorder did not subscribe'
            time.sleep(0.02)
        for msg in sent:
            pub.publish(msg)
            time.sleep(0.002)
        time.sleep(0.5)
        code, err = finish(recorder, signal.SIGINT)
        assert code == 0, err
    finally:
        node.destroy_node()

    listener = Listener(ros_context, {'/replayed/joint_states': JointState})
    try:
        player = run_tool('replay', str(bag), '--rate', '4', '--remap',
                          '/joint_states:=/replayed/joint_states', '--wait-for-subscribers', '10')
        code, err = finish(player)
        assert code == 0, err
        listener.wait_for('/replayed/joint_states', len(sent))
    finally:
        listener.close()
    got = listener.received['/replayed/joint_states']
    assert [fields(m) for m in got] == [fields(m) for m in sent]
    assert 'published /replayed/joint_states: 200' in err


def write_foreign_bag(path: Path, storage: str) -> list:
    """Write a bag as another tool would: rosbags directly, a 7-joint arm, other topics too."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    joint_state_t = store.types['sensor_msgs/msg/JointState']
    header_t = store.types['std_msgs/msg/Header']
    time_t = store.types['builtin_interfaces/msg/Time']
    string_t = store.types['std_msgs/msg/String']
    names = [f'panda_joint{k}' for k in range(1, 8)]
    sent = []
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        js = writer.add_connection('/arm/joint_states', joint_state_t.__msgtype__, typestore=store)
        note = writer.add_connection('/notes', string_t.__msgtype__, typestore=store)
        for i in range(100):
            stamp = 1_000_000_000 + i * 10_000_000  # 100 Hz for 1 s
            msg = joint_state_t(
                header=header_t(stamp=time_t(sec=stamp // 10**9, nanosec=stamp % 10**9),
                              frame_id='panda_link0'),
                name=names, position=np.full(7, 0.1 * i), velocity=np.zeros(7),
                effort=np.full(7, 1.0 * i))
            writer.write(js, stamp, store.serialize_cdr(msg, msg.__msgtype__))
            sent.append(msg)
            if i % 10 == 0:
                writer.write(note, stamp, store.serialize_cdr(string_t(data=f'n{i}'),
                                                              string_t.__msgtype__))
    return sent


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_replays_other_tools_bags_with_timing_clock_and_topic_filter(ros_context, tmp_path,
                                                                      storage):
    """A foreign 7-joint bag replays at --rate with /clock from bag time, only --topics."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    bag = tmp_path / f'foreign_{storage}'
    sent = write_foreign_bag(bag, storage)
    listener = Listener(ros_context, {'/arm/joint_states': JointState, '/notes': String,
                                      '/clock': Clock})
    try:
        player = run_tool('replay', str(bag), '--rate', '2', '--clock', '50',
                          '--topics', '/arm/joint_states', '--wait-for-subscribers', '10')
        code, err = finish(player)
        assert code == 0, err
        listener.wait_for('/arm/joint_states', len(sent))
        time.sleep(0.2)
    finally:
        listener.close()
    got = listener.received['/arm/joint_states']
    assert [fields(m) for m in got] == [fields(m) for m in sent]
    assert listener.received['/notes'] == []
    # 0.99 s of bag time at rate 2 takes about 0.5 s of wall time (loose bounds: shared CPU).
    times = listener.times['/arm/joint_states']
    assert 0.35 < times[-1] - times[0] < 2.0
    clocks = [c.clock.sec * 10**9 + c.clock.nanosec for c in listener.received['/clock']]
    assert clocks, 'no /clock published'
    assert clocks == sorted(clocks)
    assert clocks[0] >= 1_000_000_000 and clocks[-1] <= 1_990_000_000
    # 50 Hz of wall time at rate 2: one tick every 40 ms of bag time.
    assert all(b - a == 40_000_000 for a, b in itertools.pairwise(clocks))


def test_loop_plays_until_signal(ros_context, tmp_path):
    """--loop starts over at the end and stops cleanly on SIGINT."""
    from sensor_msgs.msg import JointState

    bag = tmp_path / 'loop'
    sent = write_foreign_bag(bag, 'mcap')
    listener = Listener(ros_context, {'/arm/joint_states': JointState})
    try:
        player = run_tool('replay', str(bag), '--rate', '10', '--loop', '--topics',
                          '/arm/joint_states', '--wait-for-subscribers', '10')
        listener.wait_for('/arm/joint_states', 2 * len(sent) + 10)
        code, err = finish(player, signal.SIGINT)
    finally:
        listener.close()
    assert code == 0, err
    assert len(listener.received['/arm/joint_states']) > 2 * len(sent)


def test_errors(tmp_path, capsys):
    """A missing or corrupt bag, a missing topic or a bad option: one line, non-zero exit."""
    assert replay.main([str(tmp_path / 'nope')]) == 1
    assert 'does not exist' in capsys.readouterr().err

    corrupt = tmp_path / 'corrupt'
    corrupt.mkdir()
    (corrupt / 'metadata.yaml').write_text('rosbag2_bagfile_information: [oops')
    assert replay.main([str(corrupt)]) == 1
    err = capsys.readouterr().err
    assert err.startswith('ssarm_replay: cannot read bag') and err.count('\n') == 1

    bag = tmp_path / 'ok'
    write_foreign_bag(bag, 'mcap')
    assert replay.main([str(bag), '--topics', '/not_there']) == 1
    assert 'topics not in the bag: /not_there' in capsys.readouterr().err
    assert replay.main([str(bag), '--remap', 'nonsense']) == 2
    assert 'malformed remap' in capsys.readouterr().err
    assert replay.main([str(bag), '--rate', '0']) == 2
    assert '--rate must be positive' in capsys.readouterr().err
