"""Shared node runtime: the console-script main, executor choice, a spin that ends on signals.

rclpy 7.1's `EventsExecutor.spin()` does not return when the context is shut down by a signal
(measured: a node under it ignored SIGINT and SIGTERM until SIGKILL), while `spin_once` with a
timeout does; so every node spins through `spin_until_shutdown`.
"""

from __future__ import annotations

from collections.abc import Callable
import contextlib
import gc
import signal
import sys

import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import get_default_context, remove_ros_args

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
    # spin_once returns after each callback: the check runs once a sample, so straight on the
    # context rather than through rclpy.ok's default-context lookup.
    ok = (context or get_default_context()).ok
    try:
        while ok():
            executor.spin_once(timeout_sec=period)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rclpy's RCLError too
        if ok():
            raise  # a real failure, not the context going away under a signal


def _shutdown_by_rclpy(signum: int, frame: object) -> None:
    """SIGINT: nothing to do here, rclpy's own handler has shut the context down."""


def run_node(node_class: Callable[[], Node], name: str, args: list[str] | None = None,
             default_executor: str = 'events') -> int:
    """Run one node as a console script and return its exit status.

    `args` is argv-like (None: sys.argv). Before `--ros-args` the only option is
    `--executor single|events`. Invalid parameters print one line and give status 2; Ctrl-C and
    SIGTERM end it cleanly with status 0.
    """
    argv = list(sys.argv if args is None else args)
    own = remove_ros_args(argv)[1:]
    kind = default_executor
    if own[:1] == ['--executor'] and len(own) == 2 and own[1] in EXECUTORS:
        kind = own[1]
    elif own:
        print(f'{name}: unknown arguments {own} (only --executor {"|".join(EXECUTORS)} before '
              '--ros-args)', file=sys.stderr)
        return 2
    # rclpy's SIGINT handler shuts the context down (which ends spin_until_shutdown) and then
    # chains to Python's, whose KeyboardInterrupt would surface inside whatever callback runs;
    # the EventsExecutor (C++) logs that as a FATAL callback exception. A Python-level handler
    # that does nothing, installed before rclpy.init so that rclpy chains to it, avoids that.
    signal.signal(signal.SIGINT, _shutdown_by_rclpy)
    rclpy.init(args=argv)
    node = None
    try:
        node = node_class()
        # Everything built so far lives as long as the node: keep the cyclic garbage collector
        # from scanning it again (shorter collections, fewer pauses in a 1 kHz loop).
        gc.collect()
        gc.freeze()
        executor = make_executor(kind)
        executor.add_node(node)
        spin_until_shutdown(executor)
    except (ValueError, ParameterException) as error:
        print(f'{name}: invalid parameters: {error}', file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rclpy's RCLError: a signal shut the context down mid-start-up
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        # rclpy's signal handler may shut the context down between ok() and here (measured:
        # 'rcl_shutdown already called' about one SIGTERM in three): that is the same outcome.
        with contextlib.suppress(RuntimeError):
            rclpy.try_shutdown()
    return 0
