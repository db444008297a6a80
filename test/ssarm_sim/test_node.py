"""In-process tests of the ssarm_sim node on one executor (no subprocess)."""

from __future__ import annotations

import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ssarm_sim.node import SimNode
from ssarm_sim.simulator import SimConfig, Simulator

QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Probe(Node):
    """Records what the simulator publishes."""

    def __init__(self, context) -> None:
        super().__init__('probe', context=context)
        self.states: list[JointState] = []
        self.wrenches: list[WrenchStamped] = []
        self.clocks: list[ClockMsg] = []
        self.create_subscription(JointState, '/joint_states', self.states.append, QOS)
        self.create_subscription(WrenchStamped, '/ft_sensor/wrench', self.wrenches.append, QOS)
        self.create_subscription(ClockMsg, '/clock', self.clocks.append, QOS)
        self.commands = self.create_publisher(JointState, '/joint_commands', QOS)


def make_sim(context, **params) -> SimNode:
    overrides = [Parameter(key, value=value) for key, value in params.items()]
    return SimNode(context=context, parameter_overrides=overrides)


def publish_until(executor, publish, condition, timeout: float = 10.0) -> bool:
    """Publish (again every 0.5 s, in case discovery was not complete) until condition()."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        publish()
        if spin_until(executor, condition, timeout=0.5):
            return True
    return condition()


def spin_until(executor, condition, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.01)
    return condition()


@pytest.fixture
def graph(ros_context):
    executor = SingleThreadedExecutor(context=ros_context)
    nodes = []

    def add(node):
        nodes.append(node)
        executor.add_node(node)
        return node

    yield executor, add
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()


def test_publishes_1khz_sim_time_and_scripted_wrench(ros_context, graph):
    executor, add = graph
    probe = add(Probe(ros_context))
    sim = add(make_sim(ros_context, real_time_factor=0.0, scenario='paper',
                       wait_for_subscribers=1))
    assert spin_until(executor, lambda: len(probe.states) >= 800 and len(probe.wrenches) >= 700
                      and len(probe.clocks) >= 100)
    states = probe.states[:800]
    stamps = np.array([stamp_ns(m) for m in states])
    assert stamps[0] == 0  # waited for the subscriber
    assert np.all(np.diff(stamps) == 1_000_000)  # 1 kHz of sim time, nothing lost
    for msg in states[::50]:
        assert list(msg.name) == ['joint_1', 'joint_2', 'joint_3', 'joint_4']
        values = np.array([msg.position, msg.velocity, msg.effort])
        assert values.shape == (3, 4) and np.all(np.isfinite(values))
    # The wrench subscription may match a little later; from then on nothing is lost and every
    # wrench has the stamp of a JointState.
    wrench_stamps = np.array([stamp_ns(m) for m in probe.wrenches])
    assert np.all(np.diff(wrench_stamps) == 1_000_000)
    assert all(m.header.frame_id == 'base_link' for m in probe.wrenches)
    clock_ns = [c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in probe.clocks]
    assert np.all(np.diff(clock_ns) == 1_000_000)  # /clock every step
    # The wrench is the scripted profile: zero, then -6 N along z from t = 0.5 s, read by the
    # F/T sensor one sample later (a sample reads the step that ended at its stamp).
    force = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z]
                      for m in probe.wrenches])
    early = wrench_stamps <= 500_000_000
    assert np.all(force[early] == 0.0)
    assert np.allclose(force[~early & (wrench_stamps < 3_000_000_000)], [0.0, 0.0, -6.0])
    # And it is the same run as the bare core's.
    with Simulator(SimConfig(scenario='paper')) as core:
        expected = core.run(800)
    assert np.array_equal([list(m.effort) for m in states], [s.effort for s in expected])
    assert sim.sim.scenario.name == 'paper'


def test_bad_commands_are_rejected_and_publishing_goes_on(ros_context, graph):
    executor, add = graph
    probe = add(Probe(ros_context))
    sim = add(make_sim(ros_context, real_time_factor=0.0, scenario='wiping', warn_period=0.0))
    assert spin_until(executor, lambda: len(probe.states) >= 10)
    start = sim.sim.setpoint
    names = ['joint_1', 'joint_2', 'joint_3', 'joint_4']
    bad = [
        JointState(name=['joint_1', 'elbow', 'joint_3', 'joint_4'], position=[0.0] * 4),
        JointState(name=names, position=[0.0, 0.1]),
        JointState(position=[0.0, 0.1, 0.2]),
        JointState(name=names, position=[0.0, float('nan'), -1.0, -2.0]),
        JointState(name=names, position=[0.0, 0.0, float('inf'), -2.0]),
    ]

    def send_bad():
        for msg in bad:
            probe.commands.publish(msg)

    assert publish_until(executor, send_bad, lambda: sim.rejected_commands >= len(bad))
    assert np.array_equal(sim.sim.setpoint, start)
    rejected = sim.rejected_commands
    count = len(probe.states)
    # Beyond the limits: clamped, not rejected; a subset of joints by name is fine.
    assert publish_until(executor, lambda: probe.commands.publish(JointState(
        name=['joint_1', 'joint_3'], position=[5.0, -1.1])),
        lambda: sim.sim.setpoint[0] == sim.sim.upper[0])
    assert sim.sim.setpoint[2] == pytest.approx(-1.1)
    assert sim.sim.setpoint[3] == pytest.approx(start[3])
    assert sim.rejected_commands == rejected
    assert spin_until(executor, lambda: len(probe.states) > count + 100)
    assert all(np.all(np.isfinite(m.effort)) for m in probe.states)


class Answerer(Node):
    """A controller that answers every JointState with a command carrying its stamp."""

    def __init__(self, context, target) -> None:
        super().__init__('answerer', context=context)
        self.target = np.asarray(target, dtype=float)
        self.answered = 0
        self.pub = self.create_publisher(JointState, '/joint_commands', QOS)
        self.create_subscription(JointState, '/joint_states', self.on_state, QOS)

    def on_state(self, msg: JointState) -> None:
        # A position-dependent command, so the loop result depends on the lockstep timing.
        q = np.array(msg.position)
        command = q + 0.2 * (self.target - q)
        self.pub.publish(JointState(header=msg.header, name=list(msg.name),
                                    position=command.tolist()))
        self.answered += 1


def test_lockstep_closed_loop_on_one_executor_matches_the_core(ros_context, graph):
    executor, add = graph
    target = [0.1, 0.05, -1.0, -2.0]
    answerer = add(Answerer(ros_context, target))
    sim = add(make_sim(ros_context, scenario='wiping', lockstep=True, real_time_factor=0.0,
                       lockstep_timeout=5.0, wait_for_subscribers=1))
    assert spin_until(executor, lambda: sim.sim.step_count >= 300, timeout=20.0)
    assert sim.lockstep_timeouts == 0
    steps = sim.sim.step_count
    # The same loop in plain Python: command k answers state k and acts from step k + 1.
    with Simulator(SimConfig(scenario='wiping')) as core:
        command = None
        for _ in range(steps):
            sample = core.step(command)
            command = sample.q + 0.2 * (np.array(target) - sample.q)
    assert answerer.answered >= steps - 1
    assert np.allclose(core.setpoint, sim.sim.setpoint, atol=1e-12)


def test_lockstep_times_out_and_reset_restarts(ros_context, graph):
    executor, add = graph
    probe = add(Probe(ros_context))
    sim = add(make_sim(ros_context, scenario='static', lockstep=True, real_time_factor=0.0,
                       lockstep_timeout=0.02, warn_period=0.0))
    assert spin_until(executor, lambda: sim.lockstep_timeouts >= 3)
    assert len(probe.states) >= 3
    assert sim.set_parameters([Parameter('force_scale', value=0.5)])[0].successful
    assert sim.sim.config.force_scale == 1.0
    client = add(Node('resetter', context=ros_context)).create_client(Trigger, '/ssarm_sim/reset')
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    assert spin_until(executor, future.done)
    assert future.result().success
    before = len(probe.states)
    assert spin_until(executor, lambda: len(probe.states) > before)
    assert stamp_ns(probe.states[before]) == 0  # restarted at t = 0
    assert sim.sim.config.force_scale == 0.5  # with the new physics parameters


def test_parameters_are_validated(ros_context, graph):
    _, add = graph
    sim = add(make_sim(ros_context, real_time_factor=0.0))
    assert not sim.set_parameters([Parameter('dt', value=-1.0)])[0].successful
    result = sim.set_parameters([Parameter('kp', value=[1.0, 2.0])])[0]
    assert not result.successful and 'kp' in result.reason
    result = sim.set_parameters([Parameter('scenario', value='/no/such/file.yaml')])[0]
    assert not result.successful
    assert sim.set_parameters([Parameter('real_time_factor', value=2.0)])[0].successful
    assert sim.set_parameters([Parameter('force_scale', value=0.5)])[0].successful
    assert sim.sim.config.force_scale == 1.0  # physics changes wait for ~/reset
    with pytest.raises(ValueError, match='lugre_stiction'):
        make_sim(ros_context, lugre_stiction=[0.1, 0.1, 0.1, 0.1])
