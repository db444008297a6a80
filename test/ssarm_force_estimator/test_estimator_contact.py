"""ssarm_estimator's ~/external_joint_torques and ~/contact, with ssarm_sim pushing the forearm."""

from __future__ import annotations

import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
import yaml

from ssarm_force_estimator.estimator_node import EstimatorNode

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
PUSH = (1.0, 1.5)     # s: 5 N on the forearm (link_3), perpendicular to it


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_a_push_on_the_forearm_shows_in_the_joint_torques_and_as_contact(ros_context, tmp_path):
    pytest.importorskip('pybullet')
    from ssarm_sim.node import SimNode

    scenario = tmp_path / 'push.yaml'
    scenario.write_text(yaml.safe_dump({
        'name': 'push', 'initial_position': [0.3, 0.2, -0.8, -0.8],
        'force': {'segments': [{'start': PUSH[0], 'end': PUSH[1], 'link': 'link_3',
                                'point': [0.0, 0.0, 0.15], 'frame': 'tool',
                                'kind': 'constant', 'value': [0.0, 5.0, 0.0]}]}}))
    # Paced at real time, as an arm is: unpaced, the simulator outran the estimator's input queue
    # and a CI run lost 5.6 % of the samples (2092 of 2215 answered).
    sim = SimNode(context=ros_context, parameter_overrides=[
        Parameter('scenario', value=str(scenario)), Parameter('real_time_factor', value=1.0),
        Parameter('qos_reliable', value=True), Parameter('wait_for_subscribers', value=2)])
    est = EstimatorNode(context=ros_context, parameter_overrides=[
        Parameter('reliable', value=True)])          # the arm from the sim's /robot_description
    probe = Node('probe', context=ros_context)
    inputs: dict[float, JointState] = {}
    torques: list[JointState] = []
    contact: list[tuple[float, bool]] = []       # (last torque stamp seen, state)
    probe.create_subscription(JointState, '/joint_states',
                              lambda m: inputs.__setitem__(_stamp(m), m), RELIABLE)
    probe.create_subscription(JointState, '/ssarm_estimator/external_joint_torques',
                              torques.append, RELIABLE)
    probe.create_subscription(Bool, '/ssarm_estimator/contact', lambda m: contact.append(
        (_stamp(torques[-1]) if torques else 0.0, m.data)), 10)
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (sim, est, probe):
        executor.add_node(node)
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end and not (torques and _stamp(torques[-1]) > 2.2):
            executor.spin_once(timeout_sec=0.01)
        for _ in range(50):
            executor.spin_once(timeout_sec=0.01)
    finally:
        executor.shutdown()
        for node in (sim, est, probe):
            node.destroy_node()
    assert torques and _stamp(torques[-1]) > 2.2
    # One JointState per input, with the chain's names and the input's stamp and positions.
    assert len(torques) >= 0.95 * len(inputs)
    for msg in torques[::97]:
        source = inputs[_stamp(msg)]
        assert list(msg.name) == ['joint_1', 'joint_2', 'joint_3', 'joint_4']
        assert list(msg.position) == list(source.position)
        assert np.all(np.isfinite(msg.effort))
    t = np.array([_stamp(m) for m in torques])
    effort = np.array([m.effort for m in torques])
    free = (t > 0.3) & (t < PUSH[0])
    pushed = (t > PUSH[0] + 0.1) & (t < PUSH[1])
    assert np.abs(effort[free]).max() < 0.5          # the noise; the push: 0.6+
    assert np.abs(effort[pushed]).max(axis=0)[:3].max() > 0.6
    assert np.abs(effort[pushed, 3]).max() < 0.5                # joint_4 is beyond link_3
    # Contact: off before the push, on during it (within 20 ms), off again after it; the
    # state is repeated at 10 Hz of stamp time.
    states = [state for _, state in contact]
    assert states[0] is False and states[-1] is False and True in states
    first_on = next(stamp for stamp, state in contact if state)
    assert PUSH[0] <= first_on < PUSH[0] + 0.03
    assert all(not state for stamp, state in contact if stamp < PUSH[0] - 0.01)
    assert 20 <= len(contact) <= 30
