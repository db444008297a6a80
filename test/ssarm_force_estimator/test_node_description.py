"""The arm of the estimator and impedance nodes: urdf file, robot_description param or topic."""

from __future__ import annotations

import time

import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from ssarm_force_estimator.estimator_node import EstimatorNode
from ssarm_force_estimator.node_description import QOS, TOPIC, model_from_text
from ssarm_force_estimator.resources import default_urdf_path

IIWA_LINKS = [Parameter('base_link', value='lbr_iiwa_link_0'),
              Parameter('tip_link', value='lbr_iiwa_link_7')]


@pytest.fixture(scope='module')
def iiwa_urdf() -> str:
    pybullet_data = pytest.importorskip('pybullet_data')
    with open(pybullet_data.getDataPath() + '/kuka_iiwa/model.urdf') as file:
        return file.read()


def _spin_until(executor, condition, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.02)
    return condition()


class _Graph:
    """Nodes on one executor and a latched /robot_description publisher (robot_state_publisher)."""

    def __init__(self, context) -> None:
        self.context = context
        self.source = Node('description_source', context=context)
        self.pub = self.source.create_publisher(String, TOPIC, QOS)
        self.joints = self.source.create_publisher(
            JointState, '/joint_states', QoSProfile(depth=10,
                                                    reliability=ReliabilityPolicy.RELIABLE))
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.source)
        self.nodes = [self.source]

    def add(self, node: Node) -> Node:
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def publish(self, text: str) -> None:
        self.pub.publish(String(data=text))

    def spin(self, seconds: float) -> None:
        _spin_until(self.executor, lambda: False, seconds)

    def close(self) -> None:
        self.executor.shutdown()
        for node in self.nodes:
            node.destroy_node()


@pytest.fixture
def graph(ros_context):
    g = _Graph(ros_context)
    yield g
    g.close()


def test_estimator_takes_the_arm_from_the_topic_skipping_joint_states_meanwhile(graph,
                                                                                iiwa_urdf):
    # The node starts first and waits; samples that come meanwhile are skipped, not fatal.
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        *IIWA_LINKS, Parameter('robot_description_timeout', value=30.0),
        Parameter('reliable', value=True)]))
    assert est.model is None and est.estimator is None
    assert _spin_until(graph.executor, lambda: graph.joints.get_subscription_count() > 0)
    graph.joints.publish(JointState(name=[f'lbr_iiwa_joint_{i}' for i in range(1, 8)],
                                    position=[0.0] * 7, velocity=[0.0] * 7, effort=[0.0] * 7))
    assert _spin_until(graph.executor, lambda: est.received == 1)
    assert est.skipped == 1 and est.published == 0
    graph.publish(iiwa_urdf)    # latched: published after the node subscribed, or before
    assert _spin_until(graph.executor, lambda: est.model is not None)
    assert est.model.n == 7 and est.model.joint_names[0] == 'lbr_iiwa_joint_1'
    assert est.estimator is not None and est._description.source == TOPIC


def test_a_bad_description_is_ignored_and_the_node_waits_for_a_good_one(graph, iiwa_urdf):
    graph.publish('this is not a URDF')     # latched before the node exists
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        *IIWA_LINKS, Parameter('robot_description_timeout', value=30.0)]))
    graph.spin(0.5)
    assert est.model is None
    # A URDF without the links asked for: still no model, still alive.
    graph.publish(default_urdf_path().read_text())
    graph.spin(0.5)
    assert est.model is None
    graph.publish(iiwa_urdf)
    assert _spin_until(graph.executor, lambda: est.model is not None)
    assert est.model.n == 7
    # Parameters that need the chain are checked against the new one.
    result = est.set_parameters([Parameter('tip_link', value='lbr_iiwa_link_4')])[0]
    assert result.successful and est.model.n == 4
    result = est.set_parameters([Parameter('tip_link', value='tool0')])[0]
    assert not result.successful and "unknown tip link 'tool0'" in result.reason


def test_bad_descriptions_are_named_in_one_line() -> None:
    urdf = default_urdf_path().read_text()
    cases = [('hello', 'is not a URDF'), ('<robot', 'XML error'),
             ('<launch/>', 'root element is <launch>'),
             (urdf, "unknown base link 'lbr_iiwa_link_0'")]
    for text, reason in cases:
        with pytest.raises(ValueError, match=reason) as info:
            model_from_text(text, 'lbr_iiwa_link_0', 'tool0', TOPIC)
        message = str(info.value)
        assert message.startswith(TOPIC) and '\n' not in message


def test_the_urdf_and_robot_description_parameters_come_first(graph, iiwa_urdf):
    graph.publish(default_urdf_path().read_text())   # on the topic: not used
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        *IIWA_LINKS, Parameter('robot_description', value=iiwa_urdf)]))
    assert est.model is not None and est.model.n == 7       # at once, no waiting
    graph.spin(0.3)
    assert est.model.n == 7
    with pytest.raises(ValueError, match='robot_description'):
        EstimatorNode(context=graph.context, parameter_overrides=[
            Parameter('robot_description', value=iiwa_urdf)])       # no base_link there
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        Parameter('urdf', value=str(default_urdf_path())),
        Parameter('robot_description', value=iiwa_urdf)]))
    assert est.model.n == 4


def test_no_description_falls_back_to_the_ss_arm_iii_after_the_timeout(graph, iiwa_urdf):
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        Parameter('robot_description_timeout', value=0.3)]))
    assert est.model is None
    assert _spin_until(graph.executor, lambda: est.model is not None, timeout=3.0)
    assert est.model.n == 4 and est._description.source.startswith('SS-arm III')
    # The SS-arm III lacks these links: the node goes on waiting rather than failing.
    other = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        *IIWA_LINKS, Parameter('robot_description_timeout', value=0.2)]))
    graph.spin(0.6)
    assert other.model is None
    graph.publish(iiwa_urdf)
    assert _spin_until(graph.executor, lambda: other.model is not None)
    assert other.model.n == 7


def test_impedance_node_reads_the_arm_the_same_way(graph):
    from ssarm_impedance.node import ImpedanceNode

    imp = graph.add(ImpedanceNode(context=graph.context, parameter_overrides=[
        Parameter('robot_description_timeout', value=30.0)]))
    assert imp.controller is None
    graph.publish('<robot name="empty"/>')
    graph.spin(0.3)
    assert imp.controller is None
    graph.publish(default_urdf_path().read_text())
    assert _spin_until(graph.executor, lambda: imp.controller is not None)
    assert imp.model.n == 4


def test_simulator_publishes_its_nominal_urdf(ros_context):
    pytest.importorskip('pybullet')
    from ssarm_sim.node import SimNode

    sim = SimNode(context=ros_context, parameter_overrides=[
        Parameter('real_time_factor', value=0.0), Parameter('wait_for_subscribers', value=9)])
    probe = Node('probe', context=ros_context)
    seen: list[str] = []
    probe.create_subscription(String, TOPIC, lambda msg: seen.append(msg.data), QOS)
    est = EstimatorNode(context=ros_context)     # defaults: waits for /robot_description
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (sim, probe, est):
        executor.add_node(node)
    try:
        assert _spin_until(executor, lambda: seen and est.model is not None)
        assert seen == [sim.sim.nominal_urdf_path.read_text()]
        assert est._description.source == TOPIC and est.model.n == 4
    finally:
        executor.shutdown()
        for node in (sim, probe, est):
            node.destroy_node()
