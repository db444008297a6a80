"""Shared node runtime: the console-script main, executor choice, a spin that ends on signals.

rclpy 7.1's `EventsExecutor.spin()` does not return when the context is shut down by a signal
(measured: a node under it ignored SIGINT and SIGTERM until SIGKILL), while `spin_once` with a
timeout does; so every node spins through `spin_until_shutdown`.

Signals: rclpy's own SIGINT/SIGTERM handler shuts the context down from its signal thread,
asynchronously, i.e. possibly while a callback runs on the executor: that callback's next
`publish` then raises "publisher's context is invalid" and the EventsExecutor (C++) logs the
exception as FATAL with a traceback (measured on SIGTERM: ssarm_sim at 1 kHz, about every time).
So rclpy installs no handler here (`SignalHandlerOptions.NO`); a Python handler only records
the signal (`StopRequest`), the spin loop ends after the callback in progress, and the node is
destroyed and the context shut down from the main thread, when no callback runs.
"""

from __future__ import annotations

from collections.abc import Callable
import contextlib
import gc
import signal
import sys
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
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


class StopRequest:
    """A signal handler for SIGINT and SIGTERM that only records the signal (see the module).

    A second signal while the first is being handled restores the default action and
    re-raises it: a node stuck in its shutdown can still be stopped.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __call__(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
        self.signum = signum

    def install(self) -> StopRequest:
        """Install the handler for SIGINT and SIGTERM (restored by `restore`)."""
        self._previous = {s: signal.signal(s, self) for s in self.SIGNALS}
        return self

    def restore(self) -> None:
        """Put the previous handlers back."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


def spin_until_shutdown(executor: Executor, context: Context | None = None,
                        period: float = 0.1, stop: StopRequest | None = None) -> None:
    """Spin until the context shuts down or `stop` is set (a signal), and return quietly."""
    # spin_once returns after each callback: the checks run once a sample, so straight on the
    # context rather than through rclpy.ok's default-context lookup.
    ok = (context or get_default_context()).ok
    stop = stop if stop is not None else StopRequest()
    try:
        while stop.signum is None and ok():
            executor.spin_once(timeout_sec=period)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rclpy's RCLError too
        if ok():
            raise  # a real failure, not the context going away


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
    stop = StopRequest().install()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = node_class()
        # Everything built so far lives as long as the node: keep the cyclic garbage collector
        # from scanning it again (shorter collections, fewer pauses in a 1 kHz loop).
        gc.collect()
        gc.freeze()
        executor = make_executor(kind)
        executor.add_node(node)
        spin_until_shutdown(executor, stop=stop)
    except (ValueError, ParameterException) as error:
        print(f'{name}: invalid parameters: {error}', file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        with contextlib.suppress(RuntimeError):
            rclpy.try_shutdown()
        stop.restore()
    return 0
