"""The estimator node's stamped tare, ~/tare_from: the samples named, however late it comes."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from ssarm_force_estimator.estimator_node import EstimatorNode
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
DT = 1e-3
START = 10.0
DRIFT_AT = 10.1     # the torque sensors' offsets drift after the start-up tare
PAUSE = 10.25       # the requester's still pause starts (the tare: 0.05 s from here)
TARE = 0.05
CONTACT_AT = 10.4   # the tool touches: 3 N along z from here on
FORCE = np.array([0.0, 0.0, 3.0])
DRIFT = np.array([0.0, 0.3, -0.2, 0.1])


def _spin_until(executor, condition, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.01)
    return condition()


class _Rig:
    """The estimator in lockstep with a scripted static arm: drift, then a still pause, contact."""

    def __init__(self, context):
        self.estimator = EstimatorNode(context=context, parameter_overrides=[
            Parameter('urdf', value=str(default_urdf_path())), Parameter('reliable', value=True),
            Parameter('tare_duration', value=TARE)])
        self.node = Node('tare_probe', context=context)
        self.pub = self.node.create_publisher(JointState, '/joint_states', RELIABLE)
        self.request = self.node.create_publisher(Header, '/ssarm_estimator/tare_from',
                                                  RELIABLE)
        self.out: list[WrenchStamped] = []
        self.events: list[Header] = []
        self.node.create_subscription(WrenchStamped, '/estimated_wrench', self.out.append,
                                      RELIABLE)
        self.node.create_subscription(Header, '/ssarm_estimator/events', self.events.append,
                                      QoSProfile(depth=100,
                                                 reliability=ReliabilityPolicy.RELIABLE))
        self.tare = self.node.create_client(Trigger, '/ssarm_estimator/tare')
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.estimator)
        self.executor.add_node(self.node)
        assert _spin_until(self.executor, lambda: self.pub.get_subscription_count() > 0
                           and self.request.get_subscription_count() > 0
                           and self.estimator._pub.get_subscription_count() > 0)
        model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
        self.q = np.array([0.3, 0.8, -1.4, -1.2])
        self.free = model.gravity_torques(self.q)
        self.pressed = self.free - model.jacobian(self.q)[:3].T @ FORCE
        self.names = list(model.joint_names)
        self.k = 0

    def stamp(self, k: int) -> float:
        return START + k * DT

    def send_until(self, t: float) -> None:
        """Stream the samples stamped before `t`, each answered before the next (lockstep)."""
        while self.stamp(self.k) < t - 1e-9:
            s = self.stamp(self.k)
            effort = (self.pressed if s >= CONTACT_AT - 1e-9 else self.free) \
                + (DRIFT if s >= DRIFT_AT - 1e-9 else 0.0)
            msg = JointState()
            msg.header.stamp.sec = int(s)
            msg.header.stamp.nanosec = round((s - int(s)) * 1e9)
            msg.name = self.names
            msg.position = self.q.tolist()
            msg.velocity = [0.0] * 4
            msg.effort = effort.tolist()
            answered = len(self.out) + 1
            self.pub.publish(msg)
            assert _spin_until(self.executor, lambda n=answered: len(self.out) >= n)
            self.k += 1

    def request_from(self, start: float, handled) -> None:
        """Publish ~/tare_from stamped `start` and spin until the estimator handled it."""
        msg = Header()
        msg.stamp.sec = int(start)
        msg.stamp.nanosec = round((start - int(start)) * 1e9)
        self.request.publish(msg)
        assert _spin_until(self.executor, handled)

    def force(self, begin: float, end: float) -> np.ndarray:
        """The mean estimated force over the outputs stamped in [begin, end)."""
        rows = [[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in self.out
                if begin - 1e-9 <= m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                < end - 1e-9]
        assert rows
        return np.mean(rows, axis=0)

    def tare_events(self) -> list[float]:
        _spin_until(self.executor, lambda: False, timeout=0.05)
        return [e.stamp.sec + 1e-9 * e.stamp.nanosec for e in self.events
                if e.frame_id == 'tare']

    def close(self):
        self.executor.shutdown()
        self.estimator.destroy_node()
        self.node.destroy_node()


def test_a_stamped_tare_waits_for_an_estimator_that_lags(ros_context):
    """The estimator behind the requester (its input queued): taken from the named sample on."""
    rig = _Rig(ros_context)
    try:
        rig.send_until(10.2)
        drifted = rig.force(10.15, 10.2)
        assert np.linalg.norm(drifted) > 0.3                  # the drift reads as a force
        rig.request_from(PAUSE, lambda: rig.estimator._tare_due is not None)
        assert abs(rig.estimator._tare_due - PAUSE) < 1e-9
        rig.send_until(10.5)
        events = rig.tare_events()   # stamped with the sample before the window
        assert len(events) == 1 and abs(events[0] - (PAUSE - DT)) < 1e-6
        assert np.allclose(rig.force(PAUSE + TARE + 0.03, CONTACT_AT), 0.0, atol=0.02)
        assert np.allclose(rig.force(10.45, 10.5), FORCE, atol=0.05)        # contact kept
    finally:
        rig.close()


def test_a_stamped_tare_a_little_late_is_taken_from_the_next_sample(ros_context):
    rig = _Rig(ros_context)
    try:
        rig.send_until(PAUSE + 0.02)                 # the request comes 20 ms late
        rig.request_from(PAUSE, lambda: len(rig.tare_events()) == 1)
        assert rig.estimator._tare_due is None
        assert abs(rig.tare_events()[0] - (PAUSE + 0.02 - DT)) < 1e-6
        rig.send_until(10.5)
        assert len(rig.tare_events()) == 1
        assert np.allclose(rig.force(PAUSE + 0.02 + TARE + 0.03, CONTACT_AT), 0.0, atol=0.02)
        assert np.allclose(rig.force(10.45, 10.5), FORCE, atol=0.05)
    finally:
        rig.close()


def test_a_late_stamped_tare_is_refused_not_taken_on_contact_samples(ros_context):
    rig = _Rig(ros_context)
    try:
        rig.send_until(10.6)                         # in contact for 0.2 s already
        before = rig.force(10.58, 10.6)
        # The request for the pause of 10.25 s arrives now (delayed under load).
        rig.request_from(PAUSE, lambda: 'tare_late' in rig.estimator._warned)
        assert rig.estimator._tare_due is None
        rig.send_until(10.7)
        assert rig.tare_events() == []                       # not taken, nothing recorded
        after = rig.force(10.68, 10.7)
        assert np.allclose(after, before, atol=0.02) and after[2] > 2.0
        # What the unstamped ~/tare does with the same late request: zero in contact.
        assert rig.tare.wait_for_service(timeout_sec=2.0)
        future = rig.tare.call_async(Trigger.Request())
        assert _spin_until(rig.executor, future.done) and future.result().success
        rig.send_until(10.8)
        assert np.allclose(rig.force(10.78, 10.8), 0.0, atol=0.05)
    finally:
        rig.close()
