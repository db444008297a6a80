"""The estimator node's ~/wrench_std: published only while it has a subscriber (the 1 kHz path)."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from ssarm_force_estimator import estimator_node
from ssarm_force_estimator.estimator_node import EstimatorNode
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
URDF = str(default_urdf_path())
STD_TOPIC = '/ssarm_estimator/wrench_std'


def _spin_until(executor, condition, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.01)
    return condition()


class _Counting:
    """Wraps the node's WrenchEncoder and counts what it encodes (the estimate and its std)."""

    def __init__(self, encoder):
        self.encoder = encoder
        self.calls = 0

    def encode(self, *args):
        self.calls += 1
        return self.encoder.encode(*args)


class _Rig:
    """The estimator (reliable input) and a node that streams a static pose to it."""

    def __init__(self, context, *nodes):
        self.estimator = EstimatorNode(context=context, parameter_overrides=[
            Parameter('urdf', value=URDF), Parameter('reliable', value=True)])
        self.node = Node('std_probe', context=context)
        self.pub = self.node.create_publisher(JointState, '/joint_states', RELIABLE)
        self.out: list[WrenchStamped] = []
        self.node.create_subscription(WrenchStamped, '/estimated_wrench', self.out.append,
                                      RELIABLE)
        self.executor = SingleThreadedExecutor(context=context)
        for node in (self.estimator, self.node, *nodes):
            self.executor.add_node(node)
        assert _spin_until(self.executor, lambda: self.pub.get_subscription_count() > 0
                           and self.estimator._pub.get_subscription_count() > 0)
        model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
        self.q = np.array([0.3, 0.8, -1.4, -1.2])
        self.effort = model.gravity_torques(self.q)
        self.names = list(model.joint_names)
        self.t = 10.0
        self.counting = _Counting(self.estimator._encoder)
        self.estimator._encoder = self.counting

    def send(self, count: int) -> None:
        """Stream `count` samples in lockstep (each answered before the next)."""
        for _ in range(count):
            self.t += 1e-3
            msg = JointState()
            msg.header.stamp.sec = int(self.t)
            msg.header.stamp.nanosec = round((self.t - int(self.t)) * 1e9)
            msg.name = self.names
            msg.position = self.q.tolist()
            msg.velocity = [0.0] * 4
            msg.effort = self.effort.tolist()
            answered = len(self.out) + 1
            self.pub.publish(msg)
            assert _spin_until(self.executor, lambda n=answered: len(self.out) >= n)

    def close(self, *nodes):
        self.executor.shutdown()
        for node in (self.estimator, self.node, *nodes):
            node.destroy_node()


def test_wrench_std_only_while_subscribed(ros_context, monkeypatch):
    rig = _Rig(ros_context)
    counts = []
    publisher = rig.estimator._std_pub
    original = publisher.get_subscription_count
    monkeypatch.setattr(publisher, 'get_subscription_count',
                        lambda: counts.append(1) or original())
    try:
        # Nobody subscribed: each sample encodes its estimate and nothing else.
        began = time.monotonic()
        rig.send(200)
        spent = time.monotonic() - began
        assert len(rig.out) == 200 and rig.counting.calls == 200
        # The subscriber count is taken once per STD_CHECK_PERIOD of wall time, not per sample.
        assert 1 <= len(counts) <= 2 + spent / estimator_node.STD_CHECK_PERIOD < 200
        # A subscriber: within STD_CHECK_PERIOD it gets the std of every estimate.
        got: list[WrenchStamped] = []
        sub = rig.node.create_subscription(WrenchStamped, STD_TOPIC, got.append, RELIABLE)
        assert _spin_until(rig.executor, lambda: publisher.get_subscription_count() > 0)
        time.sleep(estimator_node.STD_CHECK_PERIOD)
        calls = rig.counting.calls
        rig.send(100)
        assert rig.counting.calls == calls + 200                  # estimate and std
        assert _spin_until(rig.executor, lambda: len(got) >= 100)
        stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in rig.out[-100:]}
        assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in got} == stamps
        std = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z,
                         m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z]
                        for m in got])
        assert np.all(np.isfinite(std)) and np.all(std[:, :3] > 0.0)
        assert np.all(std[:, 3:] == 0.0)      # 4 joints: the force only, torques not estimated
        # The subscriber leaves: after STD_CHECK_PERIOD nothing is encoded for it again.
        rig.node.destroy_subscription(sub)
        assert _spin_until(rig.executor, lambda: publisher.get_subscription_count() == 0)
        time.sleep(estimator_node.STD_CHECK_PERIOD)
        rig.send(1)                           # the count is taken on this sample
        calls = rig.counting.calls
        rig.send(100)
        assert rig.counting.calls == calls + 100
    finally:
        rig.close()


def test_impedance_contact_model_still_reads_the_std(ros_context):
    from ssarm_impedance.node import ImpedanceNode

    impedance = ImpedanceNode(context=ros_context, parameter_overrides=[
        Parameter('urdf_path', value=URDF), Parameter('contact_model.enabled', value=True)])
    rig = _Rig(ros_context, impedance)
    try:
        assert _spin_until(rig.executor,
                           lambda: rig.estimator._std_pub.get_subscription_count() > 0)
        time.sleep(estimator_node.STD_CHECK_PERIOD)
        rig.send(50)
        last = rig.out[-1].header.stamp
        assert _spin_until(rig.executor, lambda: impedance._std_stamp is not None
                           and impedance._std_stamp >= last.sec + 1e-9 * last.nanosec - 1e-9)
        assert impedance._force_std is not None and impedance._force_std > 0.0
    finally:
        rig.close(impedance)
