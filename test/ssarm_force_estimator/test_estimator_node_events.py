"""The estimator node's ~/events (tare, calibrating on/off, start) and their offline replay."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from ssarm_force_estimator.estimation import make_estimator
from ssarm_force_estimator.estimator_node import EstimatorNode
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_force_estimator.tools.evaluate import (
    Progress,
    event_positions,
    run_estimator,
    stamp_seconds,
)

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
START_NS = 5_000_000_000


def spin_until(executor, condition, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.01)
    return condition()


def samples(count: int) -> tuple[np.ndarray, ...]:
    """A moving arm with a force that turns on: stamps (ns), q, qd, effort of the model."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    t = np.arange(count) * 1e-3
    w, amp = np.array([1.1, 0.7, 1.3, 0.9]), np.array([0.3, 0.2, 0.3, 0.4])
    q = np.array([0.0, 0.3, -1.0, -0.8]) + amp * np.sin(w * t[:, None])
    qd = amp * w * np.cos(w * t[:, None])
    qdd = -amp * w**2 * np.sin(w * t[:, None])
    force = np.zeros((count, 3))
    force[:, 2] = -4.0 * np.clip((t - 0.3) / 0.1, 0.0, 1.0)
    effort = model.rnea(q, qd, qdd) - np.einsum('kij,ki->kj', model.jacobian(q)[:, :3], force)
    return START_NS + np.arange(count, dtype=np.int64) * 1_000_000, q, qd, effort


class Harness:
    """Feeds JointStates one at a time (lockstep) and keeps the estimates and the events."""

    def __init__(self, context, overrides) -> None:
        self.estimator = EstimatorNode(context=context, parameter_overrides=overrides)
        self.node = Node('events_harness', context=context)
        self.pub = self.node.create_publisher(JointState, '/joint_states', RELIABLE)
        self.out: dict[int, np.ndarray] = {}
        self.events: list[Header] = []
        self.node.create_subscription(WrenchStamped, '/estimated_wrench', self._on_wrench,
                                      RELIABLE)
        self.node.create_subscription(Header, '/ssarm_estimator/events', self.events.append,
                                      QoSProfile(depth=100,
                                                 reliability=ReliabilityPolicy.RELIABLE))
        self.tare = self.node.create_client(Trigger, '/ssarm_estimator/tare')
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.estimator)
        self.executor.add_node(self.node)
        assert spin_until(self.executor, lambda: self.pub.get_subscription_count() > 0)

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f = msg.wrench.force
        self.out[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = np.array(
            [f.x, f.y, f.z])

    def send(self, ns: int, q, qd, effort, expect: bool = True) -> None:
        msg = JointState(name=['joint_1', 'joint_2', 'joint_3', 'joint_4'],
                         position=list(map(float, q)), velocity=list(map(float, qd)),
                         effort=list(map(float, effort)))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(ns), 10**9)
        self.pub.publish(msg)
        if expect:
            assert spin_until(self.executor, lambda: ns in self.out)
        else:
            self.executor.spin_once(timeout_sec=0.02)

    def call_tare(self) -> None:
        assert self.tare.wait_for_service(timeout_sec=5.0)
        future = self.tare.call_async(Trigger.Request())
        assert spin_until(self.executor, future.done) and future.result().success

    def close(self) -> None:
        self.executor.shutdown()
        self.estimator.destroy_node()
        self.node.destroy_node()


def offline(harness: Harness, stamps_ns, q, qd, effort) -> np.ndarray:
    """ssarm_evaluate's re-run of the same samples with the events the node published."""
    node = harness.estimator
    events = [(e.stamp.sec * 10**9 + e.stamp.nanosec, e.frame_id) for e in harness.events]
    estimate, _ = run_estimator(
        make_estimator(node.model, node.config), lambda: make_estimator(node.model, node.config),
        stamp_seconds(stamps_ns), q, qd, effort, event_positions(stamps_ns, events),
        Progress(False))
    return estimate[:, :3]


def test_tare_and_calibrating_events_and_the_offline_replay(ros_context):
    stamps, q, qd, effort = samples(700)
    h = Harness(ros_context, [Parameter('urdf', value=str(default_urdf_path())),
                              Parameter('reliable', value=True),
                              Parameter('calibration', value='manual'),
                              Parameter('tare_duration', value=0.05)])
    try:
        for k in range(700):
            h.send(stamps[k], q[k], qd[k], effort[k])
            if k == 99:
                assert h.estimator.set_parameters([Parameter('calibrating', value=True)])[
                    0].successful
                # Already on: no second event.
                assert h.estimator.set_parameters([Parameter('calibrating', value=True)])[
                    0].successful
            elif k == 249:
                assert h.estimator.set_parameters([Parameter('calibrating', value=False)])[
                    0].successful
            elif k == 499:   # while the force acts: the estimate drops to zero
                h.call_tare()
        assert spin_until(h.executor, lambda: len(h.events) >= 3)
        kinds = [(e.frame_id, e.stamp.sec * 10**9 + e.stamp.nanosec) for e in h.events]
        assert kinds == [('calibrating_on', stamps[99]), ('calibrating_off', stamps[249]),
                         ('tare', stamps[499])]
        live = np.array([h.out[int(ns)] for ns in stamps])
        assert abs(live[-1, 2]) < 0.1 < abs(live[490, 2])   # the tare zeroed the force
        assert np.max(np.abs(offline(h, stamps, q, qd, effort) - live)) < 1e-9
    finally:
        h.close()


def test_a_start_event_when_the_arm_arrives_after_samples(ros_context):
    stamps, q, qd, effort = samples(300)
    h = Harness(ros_context, [Parameter('reliable', value=True),
                              Parameter('robot_description_timeout', value=60.0)])
    description = h.node.create_publisher(String, '/robot_description', LATCHED)
    try:
        for k in range(50):   # no arm yet: skipped, no estimate
            h.send(stamps[k], q[k], qd[k], effort[k], expect=False)
        assert not h.out and h.estimator.estimator is None
        description.publish(String(data=default_urdf_path().read_text()))
        assert spin_until(h.executor, lambda: h.estimator.estimator is not None)
        for k in range(50, 300):
            h.send(stamps[k], q[k], qd[k], effort[k])
        assert spin_until(h.executor, lambda: len(h.events) >= 1)
        assert [(e.frame_id, e.stamp.sec * 10**9 + e.stamp.nanosec) for e in h.events] == [
            ('start', stamps[49])]
        live = np.array([h.out[int(ns)] for ns in stamps[50:]])
        rerun = offline(h, stamps, q, qd, effort)
        assert np.isnan(rerun[:50]).all()   # before the live start: nothing, as live
        assert np.max(np.abs(rerun[50:] - live)) < 1e-9
    finally:
        h.close()
