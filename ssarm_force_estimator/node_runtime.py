"""Shared node runtime: executor choice and a spin that ends on SIGINT/SIGTERM for every executor.

rclpy 7.1's `EventsExecutor.spin()` does not return when the context is shut down by a signal
(measured: a node under it ignored SIGINT and SIGTERM until SIGKILL), while `spin_once` with a
timeout does; so every node spins through `spin_until_shutdown`.
"""

from __future__ import annotations

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor

EXECUTORS = ('single', 'events')


def make_executor(kind: str = 'single', context: Context | None = None) -> Executor:
    """Return a SingleThreadedExecutor ('single') or rclpy's EventsExecutor ('events')."""
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    raise ValueError(f'unknown executor {kind!r}: expected one of {", ".join(EXECUTORS)}')


def spin_until_shutdown(executor: Executor, context: Context | None = None,
                        period: float = 0.1) -> None:
    """Spin until the context shuts down (Ctrl-C, SIGTERM, rclpy.shutdown) and return quietly."""
    try:
        while rclpy.ok(context=context):
            executor.spin_once(timeout_sec=period)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
