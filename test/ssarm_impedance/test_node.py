"""ssarm_impedance node in-process with ssarm_sim in lockstep (wrench relayed or from the F/T)."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from ssarm_force_estimator.node_runtime import make_executor
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_graph.bringup import graph, make_nodes

# A short task: 6 cm strokes, approach from 1 cm.
SHORT = {'wipe.start': [0.45, -0.03], 'wipe.end': [0.45, 0.03], 'approach.height': 0.01,
         'wipe.settle_time': 0.2, 'lift.height': 0.02, 'wrench_wait_timeout': 0.005}


class Probe(Node):
    """Records the ground truth and the task phases; optionally relays the F/T as an estimate."""

    def __init__(self, context, relay: bool = False) -> None:
        super().__init__('probe', context=context)
        self.truth: dict[float, float] = {}
        self.estimate: dict[float, float] = {}
        self.joints: dict[float, list[float]] = {}
        self.phases: list[tuple[float, str]] = []
        self.last = 0.0
        self.relay_on = relay
        self.extra_force = 0.0
        self.relay = self.create_publisher(WrenchStamped, '/estimated_wrench', 10)
        self.create_subscription(WrenchStamped, '/ft_sensor/wrench', self._on_truth, 100)
        if not relay:
            self.create_subscription(WrenchStamped, '/estimated_wrench', self._on_estimate, 100)
        self.create_subscription(JointState, '/joint_states', self._on_joints, 100)
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, '/ssarm_impedance/state', self._on_state, latched)

    def _on_truth(self, msg: WrenchStamped) -> None:
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        self.truth[t] = msg.wrench.force.z
        self.last = t
        if self.relay_on:
            msg.wrench.force.z += self.extra_force
            self.relay.publish(msg)

    def _on_estimate(self, msg: WrenchStamped) -> None:
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        self.estimate[t] = msg.wrench.force.z

    def _on_joints(self, msg: JointState) -> None:
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        self.joints[t] = list(msg.position)

    def _on_state(self, msg: String) -> None:
        self.phases.append((self.last, msg.data))

    @property
    def phase(self) -> str:
        return self.phases[-1][1] if self.phases else ''


@pytest.fixture
def start(ros_context):
    """Start sim (lockstep) and impedance, without the estimator; destroy everything after."""
    created = []

    def make(feedback: str, relay: bool = False, estimator: bool = False, **impedance):
        specs = [s for s in graph(feedback, impedance_overrides={**SHORT, **impedance})
                 if estimator or s.name != 'ssarm_estimator']
        nodes = make_nodes(specs, ros_context)
        probe = Probe(ros_context, relay)
        executor = make_executor('events', ros_context)
        for node in (*nodes, probe):
            executor.add_node(node)
        created.append((executor, [*nodes, probe]))
        impedance_node, sim = nodes[-2:]
        # The arm comes from the simulator's /robot_description.
        spin_until(executor, lambda: impedance_node.controller is not None)
        return executor, impedance_node, sim, probe

    yield make
    for executor, nodes in created:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def spin_until(executor, condition, wall_limit: float = 60.0) -> None:
    start = time.monotonic()
    while not condition() and time.monotonic() - start < wall_limit:
        executor.spin_once(timeout_sec=0.05)
    assert condition(), 'timed out'


def test_closed_loop_on_the_estimated_force_reaches_the_table_holds_2_n_and_strokes(
        start) -> None:
    """The product: sim, estimator and impedance on one executor in lockstep, no F/T in loop."""
    executor, impedance, sim, probe = start('estimated', estimator=True)
    spin_until(executor, lambda: probe.phase == 'wipe', wall_limit=120.0)
    spin_until(executor, lambda: probe.last > probe.phases[-1][0] + 0.4)
    # Retune online while pressing: K x 20, other damping (the estimated feedback's) and
    # integral gain.
    retuned_at = probe.last
    result = impedance.set_parameters_atomically([
        Parameter('admittance.stiffness', value=2000.0),
        Parameter('admittance.estimated_damping', value=1200.0),
        Parameter('admittance.integral_gain', value=8.0)])
    assert result.successful, result.reason
    spin_until(executor, lambda: probe.phase in ('done', 'error'), wall_limit=120.0)
    seen = [p for _, p in probe.phases]
    assert seen[-6:] == ['tare', 'approach', 'contact', 'wipe', 'lift', 'done']
    assert impedance.tares_requested == 1
    # Lockstep: one command per JointState, none late enough for the sim to give up.
    assert sim.lockstep_timeouts == 0
    assert impedance.commands_sent >= sim.sim.step_count - 1
    contact = next(t for t, p in probe.phases if p == 'contact')
    lift = next(t for t, p in probe.phases if p == 'lift')
    stamps = np.array(sorted(probe.truth))
    force = np.array([probe.truth[t] for t in stamps])
    window = (stamps > contact + 0.5) & (stamps < lift - 0.2)
    assert window.sum() > 1000
    # Stated tolerance, judged by the ground truth: mean within 0.1 N of 2 N, every sample
    # within 0.3 N, never off the table.
    assert abs(np.mean(force[window]) - 2.0) < 0.1
    assert np.max(np.abs(force[window] - 2.0)) < 0.3
    assert np.min(force[window]) > 0.0
    # Bumpless: no jump of the contact force around the gain change. The estimated feedback's
    # slower loop (admittance.estimated_damping) may still be settling from the contact 0.4 s
    # into the wipe, so the force after the change is held to what it was before it.
    before = (stamps > retuned_at - 0.3) & (stamps < retuned_at)
    after = (stamps >= retuned_at) & (stamps < retuned_at + 0.3)
    assert np.max(np.abs(force[after] - 2.0)) < max(
        0.15, np.max(np.abs(force[before] - 2.0)) + 0.02)
    # The strokes: the tool went from one end of the line to the other while in contact.
    pressing = (stamps > contact) & (stamps < lift) & (force > 0.0)
    y = np.array([impedance.model.fk(np.array(probe.joints[t]))[1, 3]
                  for t in stamps[pressing][::20] if t in probe.joints])
    assert y.min() < -0.025 and y.max() > 0.025


def test_the_watchdog_holds_when_the_wrench_stops_and_resumes(start, ros_context) -> None:
    executor, impedance, _sim, probe = start('estimated', relay=True, **{'wipe.strokes': 1})
    spin_until(executor, lambda: probe.phase == 'wipe')
    probe.relay_on = False
    spin_until(executor, lambda: probe.phase == 'hold')
    held_at = probe.last
    q_hold = impedance.controller.q_cmd.copy()
    spin_until(executor, lambda: probe.last > held_at + 0.05)
    assert probe.phase == 'hold'
    assert np.array_equal(impedance.controller.q_cmd, q_hold)
    probe.relay_on = True
    spin_until(executor, lambda: probe.phase == 'wipe')
    spin_until(executor, lambda: probe.phase in ('done', 'error'))
    assert probe.phase == 'done'
    stale = next(t for t, p in probe.phases if p == 'hold')
    assert stale - held_at < 0.001  # probe.last at the change is the hold time itself


def test_over_force_retracts_and_stops_with_an_error(start, ros_context) -> None:
    executor, impedance, _sim, probe = start('estimated', relay=True, **{'wipe.strokes': 1})
    spin_until(executor, lambda: probe.phase == 'wipe')
    probe.extra_force = 20.0
    spin_until(executor, lambda: probe.phase in ('error', 'done'))
    seen = [p for _, p in probe.phases]
    assert seen[-2:] == ['retract', 'error']
    assert 'max_force' in impedance.controller.error_message
    z = impedance.model.fk(impedance.controller.q_cmd)[2, 3]
    assert z > 0.04  # retracted by retract.distance (5 cm) from the table


def test_invalid_gains_are_rejected_on_set_and_on_start(start, ros_context) -> None:
    _executor, impedance, _sim, _probe = start('ft_sensor')
    damping = impedance.controller.admittance.gains.damping
    unstable = [Parameter('admittance.damping', value=50.0),
                Parameter('admittance.integral_gain', value=50.0)]
    results = impedance.set_parameters_atomically(unstable)
    assert not results.successful and 'unstable' in results.reason
    assert impedance.controller.admittance.gains.damping == damping
    results = impedance.set_parameters([Parameter('admittance.mass', value=-1.0)])
    assert not results[0].successful and 'mass must be > 0' in results[0].reason
    ok = impedance.set_parameters([Parameter('admittance.damping', value=500.0)])
    assert ok[0].successful and impedance.controller.admittance.gains.damping == 500.0
    read_only = impedance.set_parameters([Parameter('feedback', value='none')])
    assert not read_only[0].successful
    out_of_range = impedance.set_parameters([Parameter('desired_force', value=-1.0)])
    assert not out_of_range[0].successful  # the descriptor's range
    too_high = impedance.set_parameters([Parameter('desired_force', value=20.0)])
    assert not too_high[0].successful and 'max_force' in too_high[0].reason
    with pytest.raises(ValueError, match='unstable'):
        make_nodes(graph('ft_sensor', impedance_overrides={
            'admittance.damping': 50.0, 'admittance.integral_gain': 50.0})[1:2], ros_context)


def test_the_tare_request_names_the_pause_s_first_stamp_else_calls_the_service(
        ros_context) -> None:
    """The estimate re-zeroed over the pause's samples (~/tare_from), else std_srvs/Trigger.

    The stamped topic counts only if the node serving the tare listens to it: a recorder of
    every topic subscribing to it does not make the controller skip the Trigger.
    """
    from ssarm_impedance.node import ImpedanceNode

    impedance = ImpedanceNode(context=ros_context, parameter_overrides=[
        Parameter('urdf_path', value=str(default_urdf_path())),
        Parameter('tare.service', value='/arm/tare')])
    arm = Node('arm', context=ros_context)           # serves /arm/tare, as an estimator's ~/tare
    recorder = Node('recorder', context=ros_context)
    stamped: list[Header] = []
    recorded: list[Header] = []
    calls = []

    def on_tare(request, response):
        calls.append(1)
        response.success = True
        return response

    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    recorder.create_subscription(Header, '/arm/tare_from', recorded.append, reliable)
    arm.create_service(Trigger, '/arm/tare', on_tare)
    executor = make_executor('single', ros_context)
    for node in (impedance, arm, recorder):
        executor.add_node(node)
    try:
        spin_until(executor, lambda: impedance._tare_from_pub.get_subscription_count() > 0
                   and impedance._tare_client.service_is_ready(), 5.0)
        # Only the recorder listens to the stamped topic: the Trigger call.
        assert not impedance._stamped_tare_listened()
        impedance._request_tare((11, 0))
        spin_until(executor, lambda: calls == [1], 5.0)
        assert recorded == [] and impedance.tares_requested == 1
        # The tare's server listens too: the pause starts at the JointState of 12.9 s, named
        # to the nanosecond, and no Trigger.
        sub = arm.create_subscription(Header, '/arm/tare_from', stamped.append, reliable)
        spin_until(executor, impedance._stamped_tare_listened, 5.0)
        impedance._request_tare((12, 900_000_001))
        spin_until(executor, lambda: len(stamped) == 1, 5.0)
        assert (stamped[0].stamp.sec, stamped[0].stamp.nanosec) == (12, 900_000_001)
        assert calls == [1] and impedance.tares_requested == 2
        # No estimator listens to the stamped topic any more: the std_srvs/Trigger call again.
        arm.destroy_subscription(sub)
        spin_until(executor, lambda: not impedance._stamped_tare_listened(), 5.0)
        impedance._request_tare((14, 0))
        spin_until(executor, lambda: calls == [1, 1], 5.0)
        assert len(stamped) == 1 and impedance.tares_requested == 3
    finally:
        executor.shutdown()
        impedance.destroy_node()
        arm.destroy_node()
        recorder.destroy_node()


def test_the_default_tare_names_reach_the_estimator_s_stamped_tare(ros_context) -> None:
    from ssarm_force_estimator.estimator_node import EstimatorNode
    from ssarm_impedance.node import ImpedanceNode

    urdf = str(default_urdf_path())
    impedance = ImpedanceNode(context=ros_context,
                              parameter_overrides=[Parameter('urdf_path', value=urdf)])
    estimator = EstimatorNode(context=ros_context,
                              parameter_overrides=[Parameter('urdf', value=urdf)])
    executor = make_executor('single', ros_context)
    executor.add_node(impedance)
    executor.add_node(estimator)
    try:
        spin_until(executor, impedance._stamped_tare_listened, 5.0)
        impedance._request_tare((20, 0))
        # The estimator (no sample yet) waits for the pause's first sample.
        spin_until(executor, lambda: estimator._tare_due is not None, 5.0)
        assert estimator._tare_due == 20.0
    finally:
        executor.shutdown()
        impedance.destroy_node()
        estimator.destroy_node()
