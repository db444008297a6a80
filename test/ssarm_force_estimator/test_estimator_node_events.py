"""The estimator node's ~/events (tare, calibrating on/off, start), their replay, ~/tare_from."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
import pytest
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


# The stamped tare, ~/tare_from: an arm at rest whose torque sensors drift after the start-up
# tare (sample 100), a still pause from sample 250 (the tare: 50 samples), 3 N of contact from
# sample 400.
PAUSE, TARE, CONTACT = 250, 0.05, 400
FORCE = np.array([0.0, 0.0, 3.0])


def paused(count: int) -> tuple[np.ndarray, ...]:
    """Stamps (ns), q, qd, effort of the drift, pause and contact above."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    q = np.tile([0.3, 0.8, -1.4, -1.2], (count, 1))
    effort = model.gravity_torques(q[0]) + np.zeros((count, 4))
    effort[100:] += [0.0, 0.3, -0.2, 0.1]
    effort[CONTACT:] -= model.jacobian(q[0])[:3].T @ FORCE
    return START_NS + np.arange(count, dtype=np.int64) * 1_000_000, q, np.zeros_like(q), effort


class StampedTare(Harness):
    """The harness with a requester on ~/tare_from."""

    def __init__(self, context) -> None:
        super().__init__(context, [Parameter('urdf', value=str(default_urdf_path())),
                                   Parameter('reliable', value=True),
                                   Parameter('tare_duration', value=TARE)])
        self.request = self.node.create_publisher(Header, '/ssarm_estimator/tare_from',
                                                  QoSProfile(depth=10, reliability=(
                                                      ReliabilityPolicy.RELIABLE)))
        assert spin_until(self.executor, lambda: self.request.get_subscription_count() > 0)
        self.data = paused(800)
        self.k = 0

    def send_until(self, stop: int) -> None:
        stamps, q, qd, effort = self.data
        for k in range(self.k, stop):
            self.send(stamps[k], q[k], qd[k], effort[k])
        self.k = stop

    def request_from(self, k: int, handled) -> None:
        """Ask for the tare from sample k's stamp; spin until the estimator handled it."""
        msg = Header()
        msg.stamp.sec, msg.stamp.nanosec = divmod(int(self.data[0][k]), 10**9)
        self.request.publish(msg)
        assert spin_until(self.executor, handled)

    def force(self, begin: int, end: int) -> np.ndarray:
        return np.mean([self.out[int(ns)] for ns in self.data[0][begin:end]], axis=0)

    def tares(self) -> list[int]:
        spin_until(self.executor, lambda: False, timeout=0.05)
        return [e.stamp.sec * 10**9 + e.stamp.nanosec for e in self.events
                if e.frame_id == 'tare']

    def replayed(self) -> bool:
        stamps = self.data[0][:self.k]
        live = np.array([self.out[int(ns)] for ns in stamps])
        rerun = offline(self, stamps, *(v[:self.k] for v in self.data[1:]))
        return float(np.max(np.abs(rerun - live))) < 1e-9


@pytest.mark.parametrize('arrival', [PAUSE - 50, PAUSE + 20])
def test_a_stamped_tare_takes_the_named_samples_early_or_a_little_late(ros_context, arrival):
    """Early (the estimator lags, its input queued) or 20 ms late: the named samples, replayed.

    Early: from the named sample on; 20 ms late: from the next one. Re-zeroed, the contact
    force kept, and the offline re-run from the recorded events the same.
    """
    h = StampedTare(ros_context)
    try:
        h.send_until(arrival)
        assert np.linalg.norm(h.force(arrival - 50, arrival)) > 0.3   # the drift reads as force
        h.request_from(PAUSE, lambda: h.estimator._tare_due is not None or h.tares())
        h.send_until(500)
        begins = max(arrival, PAUSE)
        assert h.tares() == [h.data[0][begins - 1]]   # stamped with the sample before it
        assert np.allclose(h.force(begins + 80, CONTACT), 0.0, atol=0.02)   # re-zeroed
        assert np.allclose(h.force(450, 500), FORCE, atol=0.05)            # contact kept
        assert h.replayed()
    finally:
        h.close()


def test_a_late_stamped_tare_is_refused_not_taken_on_contact_samples(ros_context):
    h = StampedTare(ros_context)
    try:
        h.send_until(600)                            # in contact for 0.2 s already
        before = h.force(580, 600)
        # The request for the pause at sample 250 arrives now (delayed under load).
        h.request_from(PAUSE, lambda: 'tare_late' in h.estimator._warned)
        assert h.estimator._tare_due is None
        h.send_until(650)
        assert h.tares() == []                                 # not taken, nothing recorded
        after = h.force(630, 650)
        assert np.allclose(after, before, atol=0.02) and after[2] > 2.0
        # What the unstamped ~/tare does with the same late request: zero in contact.
        h.call_tare()
        h.send_until(800)
        assert np.allclose(h.force(780, 800), 0.0, atol=0.05)
    finally:
        h.close()
