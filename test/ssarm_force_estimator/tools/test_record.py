"""Tests of ssarm_record: bag contents, metadata, QoS, late topics, signals, overwrite, storage."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest
import yaml

from ssarm_force_estimator.tools import record
from ssarm_force_estimator.tools.bag_io import open_reader

REPO = Path(__file__).resolve().parents[3]


def start_recorder(*args: str) -> subprocess.Popen:
    """Start ssarm_record as a child process (it inherits the test's ROS_DOMAIN_ID)."""
    return subprocess.Popen(
        [sys.executable, '-m', 'ssarm_force_estimator.tools.record', '--poll-interval', '0.1',
         '--drain', '0.3', *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=dict(os.environ))


def stop(process: subprocess.Popen, sig: int = signal.SIGINT) -> tuple[int, str]:
    """Send `sig` to the child by PID and return its exit code and stderr."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        _, err = process.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
        pytest.fail(f'process {process.pid} ignored signal {sig}: {err}')
    return process.returncode, err


def wait_matched(publisher, timeout: float = 15.0) -> None:
    """Wait until `publisher` has a subscriber (the recorder found the topic)."""
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() == 0:
        assert time.monotonic() < deadline, 'recorder did not subscribe'
        time.sleep(0.02)


def joint_state(i: int):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(i * 1_000_000, 1_000_000_000)
    msg.header.frame_id = 'base_link'
    msg.name = ['joint_1', 'joint_2', 'joint_3', 'joint_4']
    msg.position = [0.001 * i, -0.5, 1.0 + i, 2.0]
    msg.velocity = [0.1, 0.2, 0.3, 0.4 * i]
    msg.effort = [] if i % 2 else [1.5, -2.5, 3.5, float(i)]
    return msg


def wrench(i: int):
    from geometry_msgs.msg import WrenchStamped

    msg = WrenchStamped()
    msg.header.stamp.sec = i
    msg.header.frame_id = 'base_link'
    msg.wrench.force.x = float(i)
    msg.wrench.torque.z = -0.5 * i
    return msg


def test_records_topics_qos_and_late_topics(ros_context, tmp_path):
    """Every message arrives decoded as sent, a topic created later is picked up, QoS kept."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    bag = tmp_path / 'bag'
    recorder = start_recorder('-o', str(bag))
    node = Node('record_test_publisher', context=ros_context)
    try:
        js_pub = node.create_publisher(JointState, '/joint_states', 10)
        wait_matched(js_pub)
        sent = [joint_state(i) for i in range(300)]
        for i, msg in enumerate(sent):
            js_pub.publish(msg)
            if i % 10 == 0:
                time.sleep(0.005)
        # A best-effort topic that appears only now.
        best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        w_pub = node.create_publisher(WrenchStamped, '/ft_sensor/wrench', best_effort)
        wait_matched(w_pub)
        time.sleep(0.3)
        for i in range(20):
            w_pub.publish(wrench(i))
            time.sleep(0.002)
        time.sleep(0.5)
        code, err = stop(recorder)
    finally:
        node.destroy_node()
    assert code == 0, err
    assert 'wrote 320 messages' in err

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9
    assert meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == 320
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert topics['/joint_states']['message_count'] == 300
    assert topics['/joint_states']['topic_metadata']['type'] == 'sensor_msgs/msg/JointState'
    offered = topics['/ft_sensor/wrench']['topic_metadata']['offered_qos_profiles']
    assert [q['reliability'] for q in offered] == ['best_effort']
    assert topics['/joint_states']['topic_metadata']['offered_qos_profiles'][0][
        'reliability'] == 'reliable'

    reader = open_reader(bag)
    try:
        got = {'/joint_states': [], '/ft_sensor/wrench': []}
        for connection, _, data in reader.messages():
            got[connection.topic].append(reader.deserialize(data, connection.msgtype))
    finally:
        reader.close()
    assert len(got['/joint_states']) == 300
    for msg, out in zip(sent, got['/joint_states'], strict=True):
        assert (out.header.stamp.sec, out.header.stamp.nanosec) == (
            msg.header.stamp.sec, msg.header.stamp.nanosec)
        assert out.header.frame_id == msg.header.frame_id
        assert list(out.name) == list(msg.name)
        assert list(out.position) == list(msg.position)
        assert list(out.velocity) == list(msg.velocity)
        assert list(out.effort) == list(msg.effort)
    assert [w.wrench.force.x for w in got['/ft_sensor/wrench']] == [float(i) for i in range(20)]


@pytest.mark.parametrize(('storage', 'compression'), [('sqlite3', 'message'), ('mcap', 'file')])
def test_sigterm_closes_bag_in_storage(ros_context, tmp_path, storage, compression):
    """SIGTERM leaves a readable bag with metadata, for sqlite3 and compressed bags too."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    bag = tmp_path / 'bag'
    recorder = start_recorder('-o', str(bag), '-s', storage, '--compression-mode', compression,
                              '/joint_states')
    node = Node('record_test_sigterm', context=ros_context)
    try:
        pub = node.create_publisher(JointState, '/joint_states', 100)   # the burst (see below)
        wait_matched(pub)
        for i in range(50):
            pub.publish(joint_state(i))
        time.sleep(0.5)
        code, err = stop(recorder, signal.SIGTERM)
    finally:
        node.destroy_node()
    assert code == 0, err
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == storage
    assert meta['compression_mode'] == compression
    assert meta['compression_format'] == 'zstd'
    reader = open_reader(bag)
    try:
        positions = [reader.deserialize(d, c.msgtype).position[2]
                     for c, _, d in reader.messages()]
    finally:
        reader.close()
    assert positions == [1.0 + i for i in range(50)]


def test_types_given_up_front_are_subscribed_before_any_publisher(ros_context, tmp_path):
    """--type: subscribed at start (no graph poll needed), every message from the first kept."""
    from rclpy.node import Node
    from std_msgs.msg import Header

    bag = tmp_path / 'bag'
    # The graph is polled only at start, when no publisher exists: only --type can subscribe.
    recorder = start_recorder('-o', str(bag), '--poll-interval', '1000',
                              '--type', '/h2_early=std_msgs/msg/Header')
    node = Node('record_test_early', context=ros_context)
    try:
        deadline = time.monotonic() + 15.0
        while not any(i.node_name == 'ssarm_record'
                      for i in node.get_subscriptions_info_by_topic('/h2_early')):
            assert time.monotonic() < deadline and recorder.poll() is None, 'no subscription'
            time.sleep(0.02)
        # A history as deep as the burst: the writer may match before the reader has matched
        # it back, and the reader then drops what arrives; reliable repair resends only what
        # is still in the writer's history (measured: 10 deep, only the last 10 of 50 arrived).
        pub = node.create_publisher(Header, '/h2_early', 100)
        wait_matched(pub)
        for i in range(50):
            pub.publish(Header(frame_id=str(i)))
        time.sleep(0.5)
        code, err = stop(recorder)
    finally:
        node.destroy_node()
    assert code == 0, err
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    (topic,) = meta['topics_with_message_count']
    assert topic['topic_metadata']['type'] == 'std_msgs/msg/Header'
    assert [q['reliability'] for q in topic['topic_metadata']['offered_qos_profiles']] == [
        'reliable']   # the publisher's offer, known at the first message
    reader = open_reader(bag)
    try:
        got = [reader.deserialize(d, c.msgtype).frame_id for c, _, d in reader.messages()]
    finally:
        reader.close()
    assert got == [str(i) for i in range(50)]


def test_a_stop_signal_takes_the_backlog_first(ros_context, tmp_path):
    """Stopped while far behind its publisher, the recorder writes every message it is owed."""
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    bag = tmp_path / 'bag'
    # The default --drain: a sample lost in the burst is repaired at the next heartbeat.
    recorder = start_recorder('-o', str(bag), '--drain', str(record.DRAIN_IDLE),
                              '/joint_states')
    node = Node('record_test_backlog', context=ros_context)
    count = 4000
    try:
        pub = node.create_publisher(JointState, '/joint_states', QoSProfile(
            depth=count, reliability=ReliabilityPolicy.RELIABLE))
        wait_matched(pub)
        time.sleep(0.3)
        for i in range(count):   # as fast as it goes: the recorder falls behind
            pub.publish(JointState(name=['a'], position=[float(i)]))
        code, err = stop(recorder)   # at once
    finally:
        node.destroy_node()
    assert code == 0, err
    assert f'wrote {count} messages' in err, err


def test_refuses_to_overwrite_without_force(tmp_path, capsys):
    """An existing bag is kept unless --force; a non-bag folder is never deleted."""
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'metadata.yaml').write_text('x')
    assert record.main(['-o', str(bag)]) == 1
    assert 'exists; pass --force' in capsys.readouterr().err
    assert (bag / 'metadata.yaml').read_text() == 'x'

    other = tmp_path / 'notes'
    other.mkdir()
    (other / 'thesis.tex').write_text('keep me')
    assert record.main(['-o', str(other), '--force']) == 1
    assert 'not a bag folder' in capsys.readouterr().err
    assert (other / 'thesis.tex').exists()


def test_force_overwrites_an_old_bag(tmp_path):
    """With --force an old bag is replaced by a new, valid (here empty) one."""
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'bag_0.db3').write_bytes(b'old')
    recorder = start_recorder('-o', str(bag), '--force', '/nobody_publishes_this')
    time.sleep(1.5)
    code, err = stop(recorder)
    assert code == 0, err
    assert not (bag / 'bag_0.db3').exists()
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['message_count'] == 0


def test_bad_options(tmp_path, capsys):
    """Option errors are one line and a non-zero exit code."""
    assert record.main(['-o', str(tmp_path / 'b'), '--poll-interval', '0']) == 2
    assert 'must be positive' in capsys.readouterr().err
    assert record.main(['-o', str(tmp_path / 'b'), '--drain', '-1']) == 2
    assert '--drain must be within' in capsys.readouterr().err
    for spec in ('/x', 'x=std_msgs/msg/Header', '/x=Header'):
        assert record.main(['-o', str(tmp_path / 'd'), '--type', spec]) == 2
        assert 'expected /TOPIC=package/msg/Type' in capsys.readouterr().err
    assert not (tmp_path / 'd').exists()
    assert record.main(['-o', str(tmp_path / 'c'), '-s', 'sqlite3',
                        '--storage-preset-profile', 'zstd']) == 1
    assert 'needs --storage mcap' in capsys.readouterr().err
