"""CDR codec: what it encodes rclpy decodes, and it decodes what rclpy serialises."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.cdr import (
    JointStateDecoder,
    JointStateEncoder,
    MessageError,
    WrenchDecoder,
    WrenchEncoder,
    decode_wrenches,
    encode_clock,
    encode_wrenches,
)


def _joint_state(names, position, velocity, effort, frame='', sec=5, nanosec=7):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = list(position), list(velocity), list(effort)
    return msg


@pytest.mark.parametrize('frame', ['', 'a', 'base_link', 'tool0_with_a_longer_name'])
def test_wrench_encoding_equals_rclpy(frame):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message

    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    msg.header.frame_id = frame
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = 1.0, -2.0, 3.5, 0.25, -0.5, 9.0
    expected = serialize_message(msg)     # its padding bytes are not zeroed: compare decoded
    wrench = np.array([1.0, -2.0, 3.5, 0.25, -0.5, 9.0])
    for raw in (WrenchEncoder(frame).encode(12, 345, wrench),
                WrenchEncoder(frame).encode(12, 345, wrench.tolist()),
                encode_wrenches(np.array([12 * 10**9 + 345]), wrench[None], frame)[0]):
        assert len(raw) == len(expected)
        assert deserialize_message(raw, WrenchStamped) == msg
    assert WrenchDecoder().decode(expected)[2:3] == (frame,)
    assert np.array_equal(WrenchDecoder().decode(expected)[3], wrench)
    decoded = decode_wrenches([expected])
    assert decoded.frames == {frame} and np.array_equal(decoded.wrench[0], wrench)


def test_joint_state_decoder_follows_layout_changes():
    from rclpy.serialization import serialize_message

    decoder = JointStateDecoder()
    cases = [
        _joint_state(['j1', 'j2'], [0.1, 0.2], [1.0, 2.0], [3.0, 4.0]),
        _joint_state(['j1', 'j2'], [0.3, 0.4], [1.5, 2.5], [3.5, 4.5], sec=6),
        _joint_state(['j1', 'j2'], [0.3, 0.4], [1.5, 2.5], []),           # no effort
        _joint_state(['j1', 'j2'], [0.3, 0.4], [], [3.5, 4.5]),           # same size, no velocity
        _joint_state(['joint_a', 'b', 'c'], [1, 2, 3], [4, 5, 6], [7, 8, 9], frame='x'),
        _joint_state([], [], [], []),
    ]
    for msg in cases:
        sec, nanosec, names, q, qd, effort = decoder.decode(serialize_message(msg))
        assert (sec, nanosec) == (msg.header.stamp.sec, msg.header.stamp.nanosec)
        assert names == tuple(msg.name)
        assert np.array_equal(q, msg.position) and np.array_equal(qd, msg.velocity)
        assert np.array_equal(effort, np.asarray(msg.effort, dtype=float))


def test_joint_state_decoder_rejects_bad_bytes():
    from rclpy.serialization import serialize_message

    decoder = JointStateDecoder()
    raw = serialize_message(_joint_state(['j1', 'j2'], [0.1, 0.2], [1.0], [3.0, 4.0]))
    with pytest.raises(MessageError, match='velocity has 1 values for 2'):
        decoder.decode(raw)
    with pytest.raises(MessageError):
        decoder.decode(b'\x00\x00\x00')
    with pytest.raises(MessageError):
        decoder.decode(raw[:30])


@pytest.mark.parametrize('names', [('joint_1', 'joint_2', 'joint_3', 'joint_4'), ('a',), ()])
def test_joint_state_and_clock_encoding_decode_in_rclpy(names):
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    n = len(names)
    values = [np.arange(n) + k for k in (0.5, 10.25, -3.0)]
    raw = JointStateEncoder(names, 'frame').encode(3, 99, *values)
    msg = deserialize_message(raw, JointState)
    assert msg == _joint_state(names, *values, frame='frame', sec=3, nanosec=99)
    assert JointStateDecoder().decode(raw)[2] == tuple(names)
    command = deserialize_message(JointStateEncoder(names, fields=1).encode(1, 2, values[0]),
                                  JointState)
    assert list(command.position) == list(values[0])
    assert len(command.velocity) == 0 and len(command.effort) == 0
    clock = deserialize_message(encode_clock(7, 123), Clock)
    assert (clock.clock.sec, clock.clock.nanosec) == (7, 123)
