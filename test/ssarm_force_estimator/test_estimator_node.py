"""The ssarm_estimator node: parameters, mapping, bad inputs, tare, health, ~/wrench_std, sim."""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ssarm_force_estimator.estimator_node import (
    STD_CHECK_PERIOD,
    EstimatorNode,
    LatencyHistogram,
)
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
JOINTS = ['joint_1', 'joint_2', 'joint_3', 'joint_4']
URDF = Parameter('urdf', value=str(default_urdf_path()))   # else it waits for /robot_description


def _spin_until(executor, condition, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.01)
    return condition()


@pytest.mark.parametrize(('name', 'value', 'reason'), [
    ('method', 'ekf', 'method must be one of'),
    ('tip_link', 'hand', "unknown tip link 'hand'"),
    ('m_bar', [1.0, 0.0, 1.0, 1.0], 'positive-definite'),
    ('r_v', [0.1, 0.1], 'one per joint'),
])
def test_bad_parameters_rejected_on_start_and_on_set(ros_context, name, value, reason):
    with pytest.raises(ValueError, match=reason):
        EstimatorNode(context=ros_context,
                      parameter_overrides=[URDF, Parameter(name, value=value)])
    node = EstimatorNode(context=ros_context, parameter_overrides=[URDF])
    try:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and reason.split("'")[0] in result.reason
        assert node.set_parameters([Parameter('cutoff', value=30.0)])[0].successful
        assert node.config.cutoff == 30.0
    finally:
        node.destroy_node()


def test_latency_histogram_percentiles():
    hist = LatencyHistogram()
    assert math.isnan(hist.percentile(50.0))
    for k in range(1, 101):
        hist.add(k * 1e-5)                       # 10 us .. 1 ms
    # The upper edge of the bin (40 a decade) holding the 50th value, 0.5 ms.
    assert 5e-4 <= hist.percentile(50.0) <= 5e-4 * 10 ** (1 / 40)
    assert hist.percentile(100.0) == hist.maximum == 1e-3
    hist.add(0.0)                                # below 1 us and above 10 s: the end bins
    hist.add(100.0)
    assert hist.counts[0] == 1 and hist.counts[-1] == 1 and hist.count == 102


def test_joint_names_mapping(ros_context):
    node = EstimatorNode(context=ros_context, parameter_overrides=[URDF])
    try:
        assert node._indices(tuple(JOINTS)) is None           # chain order: used as it is
        reordered = ('joint_4', 'joint_2', 'joint_1', 'joint_3', 'gripper')
        assert list(node._indices(reordered)) == [2, 1, 3, 0]
        assert 'lacks joints' in node._indices(('joint_1', 'joint_2'))
        assert 'repeat' in node._indices((*JOINTS, 'joint_1'))
    finally:
        node.destroy_node()


class _Harness:
    """A publisher of scripted JointStates and a recorder of the estimator's outputs."""

    def __init__(self, context, overrides):
        self.estimator = EstimatorNode(context=context, parameter_overrides=[URDF, *overrides])
        self.node = Node('harness', context=context)
        self.pub = self.node.create_publisher(JointState, '/joint_states', RELIABLE)
        self.out: list[WrenchStamped] = []
        self.status: list[DiagnosticStatus] = []
        self.node.create_subscription(WrenchStamped, '/estimated_wrench', self.out.append,
                                      RELIABLE)
        self.node.create_subscription(DiagnosticStatus, '/ssarm_estimator/status',
                                      self.status.append, 10)
        self.tare = self.node.create_client(Trigger, '/ssarm_estimator/tare')
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.estimator)
        self.executor.add_node(self.node)
        assert _spin_until(self.executor, lambda: self.pub.get_subscription_count() > 0
                           and self.estimator._pub.get_subscription_count() > 0)

    def send(self, t, q, qd, effort, names=JOINTS, expect=True):
        msg = JointState()
        msg.header.stamp.sec = int(t)
        msg.header.stamp.nanosec = round((t - int(t)) * 1e9)
        msg.name = list(names)
        msg.position = [float(v) for v in q]
        msg.velocity = [float(v) for v in qd]
        msg.effort = [float(v) for v in effort]
        count = len(self.out)
        self.pub.publish(msg)
        if expect:      # lockstep, as the closed loop runs: wait for the answer
            assert _spin_until(self.executor, lambda: len(self.out) > count)
        else:
            self.executor.spin_once(timeout_sec=0.01)

    def close(self):
        self.executor.shutdown()
        self.estimator.destroy_node()
        self.node.destroy_node()


def test_static_force_bad_inputs_tare_and_status(ros_context):
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    h = _Harness(ros_context, [Parameter('reliable', value=True),
                               Parameter('method', value='sise'),
                               Parameter('tare_duration', value=0.05)])
    try:
        q = np.array([0.3, 0.8, -1.4, -1.2])
        g = model.gravity_torques(q)
        force = np.array([3.0, -2.0, -6.0])
        tau = g - model.jacobian(q)[:3].T @ force
        order = [3, 1, 0, 2]                      # the message lists joints in another order
        names = [JOINTS[i] for i in order]
        good = 0
        for k in range(400):
            effort = g if k < 100 else tau
            h.send(10.0 + k * 1e-3, q[order], np.zeros(4), effort[order], names)
            good += 1
        # Bad inputs: none of them may produce an output, none may kill the node.
        t = 10.4
        h.send(t, q[order], np.zeros(4), [np.nan, 0, 0, 0], names, expect=False)  # NaN
        h.send(t + 0.001, q[order], np.zeros(4), tau[order][:3], names, expect=False)  # lengths
        h.send(t + 0.002, q[:3], np.zeros(3), tau[:3], JOINTS[:3], expect=False)  # missing
        h.send(t + 0.003, q[order], np.zeros(4), [], names, expect=False)  # no effort
        repeated = 10.0 + 399 * 1e-3
        h.send(repeated, q[order], np.zeros(4), tau[order], names, expect=False)
        h.send(t + 0.004, q[order], np.zeros(4), tau[order], names)
        good += 1
        assert _spin_until(h.executor, lambda: len(h.out) >= good), (len(h.out), good)
        time.sleep(0.05)
        h.executor.spin_once(timeout_sec=0.05)
        assert len(h.out) == good                            # one output per good input
        last = h.out[-1]
        assert last.header.frame_id == 'base_link'
        assert last.header.stamp.sec == 10 and last.header.stamp.nanosec == 404_000_000
        w = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in h.out])
        assert np.all(np.isfinite(w))
        assert np.allclose(w[-50:].mean(0), force, atol=0.05)
        assert h.estimator.skipped == 5
        assert h.status and h.status[-1].level == DiagnosticStatus.OK
        keys = {kv.key: kv.value for kv in h.status[-1].values}
        assert keys['valid'] == 'true' and float(keys['covariance_trace']) >= 0.0
        assert 0.0 < float(keys['latency_p50_ms']) <= float(keys['latency_p99_ms']) \
            <= float(keys['latency_max_ms'])
        # ~/tare: the present force becomes the zero.
        assert h.tare.wait_for_service(timeout_sec=2.0)
        future = h.tare.call_async(Trigger.Request())
        assert _spin_until(h.executor, future.done)
        assert future.result().success
        for k in range(100):
            h.send(10.5 + k * 1e-3, q[order], np.zeros(4), tau[order], names)
        assert _spin_until(h.executor, lambda: len(h.out) >= good + 100)
        f = h.out[-1].wrench.force
        assert abs(f.x) < 0.05 and abs(f.y) < 0.05 and abs(f.z) < 0.05
        # A stamp going back resets the estimator (and still answers).
        h.send(1.0, q[order], np.zeros(4), tau[order], names)
        assert _spin_until(h.executor, lambda: len(h.out) >= good + 101)
        assert h.estimator.estimator.resets == 1
    finally:
        h.close()


def test_with_simulator_static_scenario(ros_context):
    """ssarm_sim (static scenario, 10 % mass error) and ssarm_estimator on one executor."""
    pytest.importorskip('pybullet')
    from ssarm_sim.node import SimNode

    sim = SimNode(context=ros_context, parameter_overrides=[
        Parameter('scenario', value='static'), Parameter('real_time_factor', value=0.0),
        Parameter('max_batch_steps', value=1), Parameter('qos_reliable', value=True),
        Parameter('wait_for_subscribers', value=2)])
    est = EstimatorNode(context=ros_context, parameter_overrides=[      # default method
        Parameter('reliable', value=True)])
    probe = Node('probe', context=ros_context)
    estimates: dict[tuple[int, int], np.ndarray] = {}
    truth: dict[tuple[int, int], np.ndarray] = {}

    def keep(store):
        def callback(msg):
            f = msg.wrench.force
            store[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = np.array([f.x, f.y, f.z])
        return callback

    probe.create_subscription(WrenchStamped, '/estimated_wrench', keep(estimates), RELIABLE)
    probe.create_subscription(WrenchStamped, '/ft_sensor/wrench', keep(truth), RELIABLE)
    probe.create_subscription(JointState, '/joint_states', lambda _: None, RELIABLE)
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (sim, est, probe):
        executor.add_node(node)
    try:
        assert _spin_until(executor, lambda: len(estimates) >= 3400, timeout=40.0)
    finally:
        executor.shutdown()
        for node in (sim, est, probe):
            node.destroy_node()
    stamps = sorted(set(estimates) & set(truth))
    t = np.array([s + ns * 1e-9 for s, ns in stamps])
    est_f = np.array([estimates[s] for s in stamps])
    true_f = np.array([truth[s] for s in stamps])
    # Settled parts of the constant segments: F = (5, 0, 0) on [0.5, 2), (0, 5, 0) on [2, 3.5).
    for start, end in ((0.8, 2.0), (2.3, 3.4)):
        window = (t >= start) & (t < end)
        assert window.sum() > 500
        error = np.linalg.norm(est_f[window] - true_f[window], axis=1)
        rms = float(np.sqrt((error**2).mean()))
        print(f'segment [{start}, {end}) s: RMS error {rms:.3f} N')
        assert rms < 0.5, (start, rms)


class _Counting:
    """Wraps the node's WrenchEncoder and counts what it encodes (the estimate and its std)."""

    def __init__(self, encoder):
        self.encoder = encoder
        self.calls = 0

    def encode(self, *args):
        self.calls += 1
        return self.encoder.encode(*args)


def _still(h: _Harness, count: int) -> None:
    """Stream `count` samples of the arm at rest after the harness's last one (lockstep)."""
    model = h.estimator.model
    q = np.array([0.3, 0.8, -1.4, -1.2])
    start = getattr(h, 't', 10.0)
    for k in range(1, count + 1):
        h.send(start + k * 1e-3, q, np.zeros(4), model.gravity_torques(q))
    h.t = start + count * 1e-3


def test_wrench_std_only_while_subscribed(ros_context, monkeypatch):
    """~/wrench_std costs the 1 kHz path nothing while nobody reads it."""
    h = _Harness(ros_context, [Parameter('reliable', value=True)])
    counting = _Counting(h.estimator._encoder)
    h.estimator._encoder = counting
    counts = []
    publisher = h.estimator._std_pub
    original = publisher.get_subscription_count
    monkeypatch.setattr(publisher, 'get_subscription_count',
                        lambda: counts.append(1) or original())
    try:
        # Nobody subscribed: each sample encodes its estimate and nothing else.
        began = time.monotonic()
        _still(h, 200)
        spent = time.monotonic() - began
        assert len(h.out) == 200 and counting.calls == 200
        # The subscriber count is taken once per STD_CHECK_PERIOD of wall time, not per sample.
        assert 1 <= len(counts) <= 2 + spent / STD_CHECK_PERIOD < 200
        # A subscriber: within STD_CHECK_PERIOD it gets the std of every estimate.
        got: list[WrenchStamped] = []
        sub = h.node.create_subscription(WrenchStamped, '/ssarm_estimator/wrench_std',
                                         got.append, RELIABLE)
        assert _spin_until(h.executor, lambda: publisher.get_subscription_count() > 0)
        time.sleep(STD_CHECK_PERIOD)
        calls = counting.calls
        _still(h, 100)
        assert counting.calls == calls + 200                      # estimate and std
        assert _spin_until(h.executor, lambda: len(got) >= 100)
        stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in h.out[-100:]}
        assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in got} == stamps
        std = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z,
                         m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z]
                        for m in got])
        assert np.all(np.isfinite(std)) and np.all(std[:, :3] > 0.0)
        assert np.all(std[:, 3:] == 0.0)      # 4 joints: the force only, torques not estimated
        # The subscriber leaves: after STD_CHECK_PERIOD nothing is encoded for it again.
        h.node.destroy_subscription(sub)
        assert _spin_until(h.executor, lambda: publisher.get_subscription_count() == 0)
        time.sleep(STD_CHECK_PERIOD)
        _still(h, 1)                          # the count is taken on this sample
        calls = counting.calls
        _still(h, 100)
        assert counting.calls == calls + 100
    finally:
        h.close()


def test_the_impedance_contact_model_still_reads_the_wrench_std(ros_context):
    from ssarm_impedance.node import ImpedanceNode

    impedance = ImpedanceNode(context=ros_context, parameter_overrides=[
        Parameter('urdf_path', value=str(default_urdf_path())),
        Parameter('contact_model.enabled', value=True)])
    h = _Harness(ros_context, [Parameter('reliable', value=True)])
    h.executor.add_node(impedance)
    try:
        assert _spin_until(h.executor,
                           lambda: h.estimator._std_pub.get_subscription_count() > 0)
        time.sleep(STD_CHECK_PERIOD)
        _still(h, 50)
        last = h.out[-1].header.stamp
        assert _spin_until(h.executor, lambda: impedance._std_stamp is not None
                           and impedance._std_stamp >= last.sec + 1e-9 * last.nanosec - 1e-9)
        assert impedance._force_std is not None and impedance._force_std > 0.0
    finally:
        h.close()
        impedance.destroy_node()
