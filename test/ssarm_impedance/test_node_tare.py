"""The impedance node's tare request: the pause's samples named on ~/tare_from, else Trigger."""

from __future__ import annotations

import time

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from ssarm_force_estimator.resources import default_urdf_path
from ssarm_impedance.node import ImpedanceNode

URDF = Parameter('urdf_path', value=str(default_urdf_path()))
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def _spin_until(executor, condition, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not condition():
        executor.spin_once(timeout_sec=0.01)
    return condition()


def test_the_request_names_the_pause_end_and_falls_back_to_the_service(ros_context):
    impedance = ImpedanceNode(context=ros_context, parameter_overrides=[
        URDF, Parameter('tare.service', value='/arm/tare')])
    peer = Node('tare_peer', context=ros_context)
    stamped: list[Header] = []
    calls = []

    def on_tare(request, response):
        calls.append(1)
        response.success = True
        return response

    sub = peer.create_subscription(Header, '/arm/tare_from', stamped.append, RELIABLE)
    peer.create_service(Trigger, '/arm/tare', on_tare)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(impedance)
    executor.add_node(peer)
    try:
        assert _spin_until(executor, lambda: impedance._tare_from_pub.get_subscription_count()
                           > 0 and impedance._tare_client.service_is_ready())
        # The pause starts at the JointState of 12.9 s: named to the nanosecond.
        impedance._request_tare((12, 900_000_001))
        assert _spin_until(executor, lambda: len(stamped) == 1)
        assert (stamped[0].stamp.sec, stamped[0].stamp.nanosec) == (12, 900_000_001)
        assert calls == [] and impedance.tares_requested == 1
        # No estimator listens to the stamped topic: the std_srvs/Trigger call, as before.
        peer.destroy_subscription(sub)
        assert _spin_until(executor, lambda: impedance._tare_from_pub.get_subscription_count()
                           == 0)
        impedance._request_tare((14, 0))
        assert _spin_until(executor, lambda: calls == [1])
        assert len(stamped) == 1 and impedance.tares_requested == 2
    finally:
        executor.shutdown()
        impedance.destroy_node()
        peer.destroy_node()


def test_the_default_names_reach_the_estimator_s_stamped_tare(ros_context):
    from ssarm_force_estimator.estimator_node import EstimatorNode

    impedance = ImpedanceNode(context=ros_context, parameter_overrides=[URDF])
    estimator = EstimatorNode(context=ros_context, parameter_overrides=[
        Parameter('urdf', value=str(default_urdf_path()))])
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(impedance)
    executor.add_node(estimator)
    try:
        assert _spin_until(executor, lambda: impedance._tare_from_pub.get_subscription_count()
                           > 0)
        impedance._request_tare((20, 0))
        # The estimator (no sample yet) waits for the pause's first sample.
        assert _spin_until(executor, lambda: estimator._tare_due is not None)
        assert estimator._tare_due == 20.0
    finally:
        executor.shutdown()
        impedance.destroy_node()
        estimator.destroy_node()
