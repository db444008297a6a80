"""Test-wide setup: DDS stays on this machine and every run gets a ROS domain of its own."""

from __future__ import annotations

import os

# Before anything imports rclpy: no traffic leaves the machine, and parallel runs do not cross.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 200))

import pytest


@pytest.fixture
def ros_context():
    """Yield a fresh, initialised rclpy Context and shut it down after the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
