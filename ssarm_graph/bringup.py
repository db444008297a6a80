"""ssarm_bringup: start ssarm_sim, ssarm_estimator and ssarm_impedance (there is no ros2 launch).

By default each node is its own process (its console script, with its config file through
`--ros-args --params-file`); `--in-process` puts all three on one executor in this process. The
simulator runs the `wiping` scenario in lockstep as fast as the loop allows (real_time_factor 0),
so a run takes as long as the computation, not the wall clock. Ctrl-C / SIGTERM stop every child
(SIGINT, then SIGTERM, then SIGKILL, each by PID); the exit status is non-zero if a child dies on
its own. `--duration` stops after that much sim time (watched on /clock).

`--sim-params-file` / `--estimator-params-file` / `--impedance-params-file FILE` (repeatable)
are read after the node's config/*.yaml (`--sim-params-file config/case_b.yaml`: case B).
`--nodes` starts a subset of sim, estimator, impedance, record (the rest runs elsewhere, e.g. on
another machine: README, "Two machines"). `--record BAG` starts ssarm_record first, subscribed
to the task's topics by type, and the simulator waits for it, so the bag starts at the first
step; the estimator's merged parameters go into the bag folder for ssarm_evaluate
(docs/bags.md).
"""

from __future__ import annotations

import argparse
import contextlib
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time
from typing import Any

from ssarm_force_estimator.cdr import MessageError, decode_stamp
from ssarm_force_estimator.node_runtime import make_executor
from ssarm_force_estimator.params_file import read_node_params
from ssarm_force_estimator.resources import config_dir

FEEDBACK = ('estimated', 'ft_sensor', 'none')
STOP_GRACE = 5.0  # s a child gets after SIGINT (and again after SIGTERM)
DONE_GRACE = 2.0  # s the controller keeps running after the task ends, when split (README)
RECORD_STOP_GRACE = 30.0   # s for the recorder: it takes what is still queued first
# What --record records, with the types the recorder subscribes with before the graph starts
# (ssarm_record --type). /joint_states comes last: the simulator's first step waits for its
# readers, and DDS announces a participant's readers in creation order, so once the simulator
# has matched the recorder's /joint_states reader it has matched all the others too.
RECORD_TYPES = {
    '/ft_sensor/wrench': 'geometry_msgs/msg/WrenchStamped',
    '/estimated_wrench': 'geometry_msgs/msg/WrenchStamped',
    '/joint_commands': 'sensor_msgs/msg/JointState',
    '/ssarm_impedance/desired_wrench': 'geometry_msgs/msg/WrenchStamped',
    '/ssarm_impedance/state': 'std_msgs/msg/String',
    '/ssarm_estimator/events': 'std_msgs/msg/Header',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/joint_states': 'sensor_msgs/msg/JointState',
}
RECORD_TOPICS = tuple(RECORD_TYPES)
ESTIMATOR_PARAMS = 'ssarm_estimator.params.yaml'   # written into the bag folder by --record
NODES = {'sim': 'ssarm_sim', 'estimator': 'ssarm_estimator', 'impedance': 'ssarm_impedance',
         'record': 'ssarm_record'}
JOINT_STATE_READERS = 2   # the estimator and the controller, wherever they run
RECORD_QOS_DEPTH = 1000   # the simulator's publisher history when recording (1 s at 1 kHz)
# Niceness of the graph's processes while recording in lockstep: the loop runs as fast as the
# CPU allows and the recorder is not in it, so on a busy machine it fell behind by more than
# a publisher's history (messages lost); with the recorder first in line it keeps up.
RECORD_NICENESS = 5
# And the recorder itself a little ahead of the rest of the machine where that is allowed
# (root or CAP_SYS_NICE): a DDS receive thread that waits too long for the CPU overflows its
# socket buffer, and a sample lost there is repaired only at the writer's next heartbeat
# (3 s in Fast DDS), by which time a 1 kHz writer has dropped it from its history.
RECORDER_NICENESS = -5


@dataclass
class NodeSpec:
    """One node of the graph: console script, params files and -p overrides."""

    name: str
    params_files: list[Path]
    overrides: dict[str, Any] = field(default_factory=dict)

    def ros_args(self) -> list[str]:
        """Return the `--ros-args ...` part of its command line."""
        args = ['--ros-args']
        for path in self.params_files:
            args += ['--params-file', str(path)]
        for key, value in self.overrides.items():
            args += ['-p', f'{key}:={_ros_value(value)}']
        return args


def _ros_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, list | tuple):
        return '[' + ', '.join(_ros_value(v) for v in value) + ']'
    return str(value)


def graph(feedback: str = 'estimated', gui: bool = False,
          sim_overrides: dict[str, Any] | None = None,
          estimator_overrides: dict[str, Any] | None = None,
          impedance_overrides: dict[str, Any] | None = None,
          extra_params_files: dict[str, list[Path]] | None = None) -> list[NodeSpec]:
    """Return the three nodes of the wiping task, in start order (the simulator last).

    `extra_params_files` maps a node name (ssarm_sim, ...) to params files read after its
    config/*.yaml (later files win, as with repeated `--params-file`).
    """
    folder = config_dir()
    extra = extra_params_files or {}

    def files(node: str, name: str) -> list[Path]:
        own = [folder / name] if (folder / name).is_file() else []
        return own + list(extra.get(node, []))

    # The estimator and the controller read /joint_states: the first step waits for both to
    # be matched (and for the command publisher), so no answer is lost to discovery.
    sim = {'scenario': 'wiping', 'lockstep': True, 'real_time_factor': 0.0,
           'wait_for_subscribers': JOINT_STATE_READERS, 'wait_for_commands': True}
    if gui:
        sim['gui'] = True
    return [
        NodeSpec('ssarm_estimator', files('ssarm_estimator', 'estimator.yaml'),
                 dict(estimator_overrides or {})),
        NodeSpec('ssarm_impedance', files('ssarm_impedance', 'impedance.yaml'),
                 {'feedback': feedback, **(impedance_overrides or {})}),
        NodeSpec('ssarm_sim', files('ssarm_sim', 'sim.yaml'), {**sim, **(sim_overrides or {})}),
    ]


def merged_params(spec: NodeSpec) -> dict[str, Any]:
    """Return the parameters a node gets from its params files and overrides, merged."""
    values: dict[str, Any] = {}
    for path in spec.params_files:
        values.update(read_node_params(path, spec.name))
    values.update(spec.overrides)
    return values


def write_params_file(spec: NodeSpec, path: Path) -> None:
    """Write the node's merged parameters as one ROS 2 params file (for ssarm_evaluate)."""
    import yaml

    text = yaml.safe_dump({spec.name: {'ros__parameters': merged_params(spec)}},
                          sort_keys=False, default_flow_style=None)
    path.write_text(f'# {spec.name} parameters of this recording (ssarm_bringup --record)\n'
                    + text, encoding='utf-8')


def parse_nodes(text: str | None, record: bool) -> list[str]:
    """Return the node names of `--nodes` (None: the whole graph), ValueError if malformed."""
    if text is None:
        chosen = ['sim', 'estimator', 'impedance']
    else:
        chosen = [part.strip() for part in text.split(',') if part.strip()]
        unknown = [part for part in chosen if part not in NODES]
        if unknown or not chosen:
            raise ValueError(f'--nodes takes a comma-separated subset of {", ".join(NODES)}; '
                             f'got {text!r}')
    if 'record' in chosen and not record:
        raise ValueError('--nodes record needs --record BAG')
    if record and 'record' not in chosen:
        chosen.append('record')
    return [name for name in NODES if name in chosen]


def check_params_files(node: str, paths: list[Path]) -> None:
    """Raise ValueError (one line) unless every path is a readable params file for `node`."""
    for path in paths:
        try:
            read_node_params(path, node)
        except ValueError as exc:
            text = ' '.join(str(exc).split())
            raise ValueError(f'{node} params file: {text}') from None


def executable(name: str) -> list[str]:
    """Return the command that runs console script `name` (next to this Python, else PATH)."""
    here = Path(sys.executable).parent
    found = shutil.which(name, path=f'{here}{os.pathsep}{os.environ.get("PATH", "")}')
    if found is None:
        raise FileNotFoundError(f'console script {name!r} not found next to {sys.executable} '
                                'nor on PATH (is the package installed?)')
    return [found]


def node_class(name: str) -> type:
    """Return the Node subclass behind console script `name`."""
    if name == 'ssarm_sim':
        from ssarm_sim.node import SimNode
        return SimNode
    if name == 'ssarm_estimator':
        from ssarm_force_estimator.estimator_node import EstimatorNode
        return EstimatorNode
    if name == 'ssarm_impedance':
        from ssarm_impedance.node import ImpedanceNode
        return ImpedanceNode
    raise ValueError(f'unknown node {name!r}')


def parameter_value(value: Any) -> Any:
    """Return an override as a ROS parameter takes it: a list of numbers as doubles."""
    if isinstance(value, list) and all(isinstance(x, int | float) and not isinstance(x, bool)
                                       for x in value):
        return [float(x) for x in value]
    return value


def make_nodes(specs: list[NodeSpec], context: Any) -> list[Any]:
    """Construct the nodes of `specs` in this process (for one executor), in order."""
    from rclpy.parameter import Parameter

    nodes = []
    try:
        for spec in specs:
            cli = ['--ros-args'] + [a for path in spec.params_files
                                    for a in ('--params-file', str(path))]
            overrides = [Parameter(k, value=parameter_value(v))
                         for k, v in spec.overrides.items()]
            nodes.append(node_class(spec.name)(context=context, cli_args=cli,
                                               parameter_overrides=overrides))
    except BaseException:
        for node in nodes:
            node.destroy_node()
        raise
    return nodes


class Watch:
    """Sim time (/clock) and task phase (/ssarm_impedance/state) seen by a small node."""

    def __init__(self, context: Any, clock: bool = True) -> None:
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String

        self.node = Node('ssarm_bringup', context=context)
        self.sim_time: float | None = None
        self.phase = ''
        # Only when sim time matters (--duration): each /clock reader costs the simulator a
        # DDS write per step (measured here: about 10 % of a core at 1 kHz, and as much again
        # in this process). Raw: the stamp is parsed from the bytes.
        if clock:
            self.node.create_subscription(Clock, '/clock', self._on_clock, 10, raw=True)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(String, '/ssarm_impedance/state', self._on_state, latched)

    def _on_clock(self, raw: bytes) -> None:
        with contextlib.suppress(MessageError):
            sec, nanosec = decode_stamp(raw)
            self.sim_time = sec + 1e-9 * nanosec

    def _on_state(self, msg: Any) -> None:
        if msg.data != self.phase:
            self.phase = msg.data
            print(f'ssarm_bringup: task phase {self.phase}', flush=True)


def stop_process(process: subprocess.Popen, name: str, grace: float = STOP_GRACE) -> int:
    """Stop one child by PID: SIGINT, then SIGTERM, then SIGKILL; return its exit code."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if process.poll() is not None:
            break
        try:
            os.kill(process.pid, sig)
        except ProcessLookupError:
            break
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            print(f'ssarm_bringup: {name} (pid {process.pid}) ignored {signal.Signals(sig).name}',
                  file=sys.stderr, flush=True)
    return process.wait()


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ssarm_bringup."""
    parser = argparse.ArgumentParser(prog='ssarm_bringup', description=__doc__.split('\n')[0])
    parser.add_argument('--feedback', choices=FEEDBACK, default='estimated',
                        help='force feedback of the impedance controller (default estimated)')
    parser.add_argument('--duration', type=float, default=None, metavar='SIM_SECONDS',
                        help='stop after this much sim time (default: run until Ctrl-C)')
    parser.add_argument('--until-done', action='store_true',
                        help='stop once the wiping task reports done or error')
    parser.add_argument('--record', type=Path, default=None, metavar='BAG',
                        help='record the run with ssarm_record into this bag folder')
    parser.add_argument('--in-process', action='store_true',
                        help='run the three nodes on one executor in this process')
    parser.add_argument('--nodes', default=None, metavar='LIST',
                        help='start only these nodes here: a comma-separated subset of sim, '
                             'estimator, impedance, record (default: sim,estimator,impedance, '
                             'and record with --record); the others run elsewhere, e.g. on '
                             'another machine (README, "Two machines")')
    parser.add_argument('--gui', action='store_true', help='open the PyBullet viewer')
    for node in ('sim', 'estimator', 'impedance'):
        parser.add_argument(f'--{node}-params-file', type=Path, action='append', default=[],
                            metavar='FILE', dest=f'{node}_params_files',
                            help=f'ROS params file for ssarm_{node}, read after '
                                 f'config/{node}.yaml (repeatable; later files win)')
    parser.add_argument('--real-time-factor', type=float, default=0.0, metavar='R',
                        help='0 (default): lockstep, as fast as the loop allows; R > 0: no '
                             'lockstep, the simulator paced at R x wall-clock time')
    return parser


class _Stop:
    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: Any) -> None:
        self.signal = signum


def _wait_until(executor: Any, ready: Any, stop: _Stop,
                children: list[tuple[str, subprocess.Popen]], timeout: float = 20.0) -> bool:
    """Spin until `ready()` (or timeout, a signal, a dead child); return ready()."""
    start = time.monotonic()
    while not ready() and stop.signal is None and time.monotonic() - start < timeout and \
            all(process.poll() is None for _, process in children):
        executor.spin_once(timeout_sec=0.05)
    return bool(ready())


def hold_simulator(executor: Any, node: Any, timeout: float = 5.0) -> bool:
    """Make ssarm_sim wait (lockstep, 600 s timeout) for an answer; True once it took it."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(node, 'ssarm_sim')
    if not client.wait_for_services(timeout_sec=timeout):
        return False
    future = client.set_parameters([Parameter('lockstep', value=True),
                                    Parameter('lockstep_timeout', value=600.0)])
    end = time.monotonic() + timeout
    while not future.done() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    return future.done() and all(r.successful for r in future.result().results)


def recorder_ready(node: Any, topics: tuple[str, ...] = RECORD_TOPICS) -> bool:
    """Tell whether ssarm_record's subscriptions to every topic are in the graph."""
    return all(any(info.node_name == 'ssarm_record'
                   for info in node.get_subscriptions_info_by_topic(topic))
               for topic in topics)


def _finished(watch: Watch, ns: argparse.Namespace) -> str:
    if ns.duration is not None and watch.sim_time is not None and watch.sim_time >= ns.duration:
        return f'{watch.sim_time:.3f} s of sim time reached'
    if ns.until_done and watch.phase in ('done', 'error'):
        return f'task {watch.phase}'
    return ''


def main(args: list[str] | None = None) -> int:
    """Start the graph, wait for the end (duration, Ctrl-C, a dead child), stop everything."""
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.signals import SignalHandlerOptions

    ns = build_parser().parse_args(sys.argv[1:] if args is None else args)
    if ns.duration is not None and ns.duration <= 0.0:
        print('ssarm_bringup: --duration must be positive', file=sys.stderr)
        return 2
    if not math.isfinite(ns.real_time_factor) or ns.real_time_factor < 0.0:
        print('ssarm_bringup: --real-time-factor must be >= 0', file=sys.stderr)
        return 2
    extra = {f'ssarm_{node}': [path.absolute() for path in getattr(ns, f'{node}_params_files')]
             for node in ('sim', 'estimator', 'impedance')}
    try:
        for node, paths in extra.items():
            check_params_files(node, paths)
    except ValueError as error:
        print(f'ssarm_bringup: {error}', file=sys.stderr)
        return 2
    try:
        chosen = parse_nodes(ns.nodes, ns.record is not None)
    except ValueError as error:
        print(f'ssarm_bringup: {error}', file=sys.stderr)
        return 2
    paced = {'lockstep': False, 'real_time_factor': ns.real_time_factor}
    readers = JOINT_STATE_READERS + ('record' in chosen)
    sim = {**(paced if ns.real_time_factor > 0.0 else {}), 'wait_for_subscribers': readers}
    if 'record' in chosen and ns.real_time_factor == 0.0:
        # A reliable writer keeps only qos_depth samples for a reader that has not acknowledged
        # them: a recorder starved of CPU for more than 10 steps would lose messages. (Paced,
        # qos_depth also bounds the simulator's catch-up bursts: left alone there.)
        sim['qos_depth'] = RECORD_QOS_DEPTH
    all_specs = graph(ns.feedback, ns.gui, sim, extra_params_files=extra)
    specs = [spec for spec in all_specs if spec.name in {NODES[name] for name in chosen}]
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    children: list[tuple[str, subprocess.Popen]] = []
    context = rclpy.context.Context()
    rclpy.init(args=['ssarm_bringup'], context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    status = 0
    nodes: list[Any] = []
    executor = None
    try:
        watch = Watch(context, clock=ns.duration is not None)
        executor = make_executor('events', context)
        executor.add_node(watch.node)
        if 'record' in chosen:
            # The recorder subscribes to every topic first; the graph starts once it has.
            types = [f'--type={topic}={msgtype}' for topic, msgtype in RECORD_TYPES.items()]
            command = [*executable('ssarm_record'), '-o', str(ns.record), *types]
            print(f'ssarm_bringup: starting {" ".join(command)}', flush=True)
            children.append(('ssarm_record', subprocess.Popen(command, start_new_session=True)))
            with contextlib.suppress(OSError):   # before it starts its DDS threads
                os.setpriority(os.PRIO_PROCESS, children[-1][1].pid, RECORDER_NICENESS)
            ready = _wait_until(executor, lambda: recorder_ready(watch.node), stop, children)
            if not ready and stop.signal is None and children[-1][1].poll() is None:
                raise RuntimeError('ssarm_record did not subscribe to its topics within 20 s')
            if ready and 'estimator' in chosen:   # (its parameters are known only here)
                estimator = next(spec for spec in all_specs if spec.name == 'ssarm_estimator')
                write_params_file(estimator, ns.record / ESTIMATOR_PARAMS)
        if stop.signal is not None or any(process.poll() is not None for _, process in children):
            pass   # the loop below reports it
        elif ns.in_process:
            nodes = make_nodes(specs, context)
            for node in nodes:
                executor.add_node(node)
        else:
            for spec in specs:
                if spec.name == 'ssarm_sim':
                    # Lockstep: let the listeners be discovered before the first step (the
                    # simulator waits for them too; they may run on another machine).
                    _wait_until(executor, lambda: watch.node.count_subscribers(
                        '/joint_states') >= readers, stop, children)
                command = [*executable(spec.name), *spec.ros_args()]
                print(f'ssarm_bringup: starting {" ".join(command)}', flush=True)
                process = subprocess.Popen(command, start_new_session=True)
                children.append((spec.name, process))
                if 'record' in chosen and ns.real_time_factor == 0.0:
                    with contextlib.suppress(OSError):   # before it starts its DDS threads
                        os.setpriority(os.PRIO_PROCESS, process.pid, RECORD_NICENESS)
        reason = ''
        while not reason:
            executor.spin_once(timeout_sec=0.05)
            if stop.signal is not None:
                reason = f'{signal.Signals(stop.signal).name} received'
            reason = reason or _finished(watch, ns)
            for name, process in children:
                if process.poll() is not None:
                    reason = f'{name} (pid {process.pid}) exited with {process.returncode}'
                    status = 1
                    break
        print(f'ssarm_bringup: stopping ({reason})', flush=True)
        if reason.startswith('task ') and 'impedance' in chosen and \
                set(chosen) - {'record'} != set(NODES) - {'record'}:
            # Split over machines: the controller's last phase (latched, reliable) must reach
            # the other machine's ssarm_bringup before the controller's writer goes away.
            deadline = time.monotonic() + DONE_GRACE
            while time.monotonic() < deadline and stop.signal is None:
                executor.spin_once(timeout_sec=0.05)
    except (ValueError, FileNotFoundError, ImportError, ParameterException) as error:
        print(f'ssarm_bringup: {error}', file=sys.stderr, flush=True)
        status = 2
    except (RuntimeError, OSError) as error:
        print(f'ssarm_bringup: {error}', file=sys.stderr, flush=True)
        status = 1
    finally:
        # Stop in reverse order: the simulator first, the recorder last (it flushes the bag).
        # But a recorder lags behind a busy graph, and what a publisher has not delivered is
        # lost when it exits: so first hold the graph (in-process: it is no longer spun;
        # separate processes: stop the controller and let the simulator wait for its answer),
        # let the recorder take what it is owed, then stop the rest.
        order = list(reversed(children))
        names = {name for name, _ in children}
        recorder = next((child for child in children if child[0] == 'ssarm_record'), None)
        if recorder is not None and executor is not None and \
                (nodes or {'ssarm_sim', 'ssarm_impedance'} <= names):
            order.remove(recorder)
            if not nodes:
                impedance = next(child for child in order if child[0] == 'ssarm_impedance')
                order.remove(impedance)
                order = [impedance, ('pause', None), recorder, *order]
            else:
                order = [recorder, *order]
        if recorder is None:
            for node in nodes:
                node.destroy_node()
        for name, process in order:
            if process is None:
                hold_simulator(executor, watch.node)
                continue
            code = stop_process(process, name, RECORD_STOP_GRACE if name == 'ssarm_record'
                                else STOP_GRACE)
            if code not in (0, -signal.SIGINT, 130) and status == 0 and stop.signal is None:
                print(f'ssarm_bringup: {name} exited with {code}', file=sys.stderr)
                status = 1
        if recorder is not None:
            for node in nodes:
                node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


if __name__ == '__main__':
    sys.exit(main())
