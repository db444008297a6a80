"""ROS 2 node around the simulator: /joint_states, /ft_sensor/wrench, /clock, lockstep, ~/reset."""

from __future__ import annotations

import math
import time
from typing import Any

from geometry_msgs.msg import WrenchStamped
import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ssarm_force_estimator.cdr import (
    JointStateDecoder,
    JointStateEncoder,
    MessageError,
    WrenchEncoder,
    encode_clock,
)
from ssarm_force_estimator.node_description import QOS as DESCRIPTION_QOS
from ssarm_force_estimator.node_description import TOPIC as DESCRIPTION_TOPIC
from ssarm_force_estimator.node_runtime import run_node
from ssarm_sim.config import DESCRIPTIONS, SimConfig
from ssarm_sim.scenario import ScenarioError, load_scenario
from ssarm_sim.simulator import SimStep, Simulator

NODE_NAME = 'ssarm_sim'

# Node-only parameters: default, description, (low, high) range or None, read-only.
NODE_PARAMETERS: dict[str, tuple[Any, str, tuple[float, float] | None, bool]] = {
    'real_time_factor': (1.0, 'sim seconds per wall second; 0 = as fast as possible',
                         (0.0, 1000.0), False),
    'lockstep': (False, 'each step waits for the /joint_commands whose stamp answers the last '
                 'JointState', None, False),
    'lockstep_timeout': (1.0, 'wall seconds to wait for that answer before stepping anyway',
                         (0.001, 600.0), False),
    'qos_depth': (10, 'history depth of publishers and the command subscription', (1, 1000),
                  True),
    'qos_reliable': (True, 'reliable QoS (else best effort)', None, True),
    'frame_id': ('base_link', 'frame_id of /ft_sensor/wrench (the wrench is in base_link)', None,
                 True),
    'clock_decimation': (1, 'publish /clock every N steps', (1, 1000), False),
    'timer_period': (0.001, 'wall seconds between paced stepping callbacks (real_time_factor > '
                     '0)', (0.0001, 1.0), True),
    'max_batch_steps': (1, 'steps per stepping callback at real_time_factor 0; 1 lets in-process '
                        'subscribers keep up, more is faster in a process of its own',
                        (1, 100000), False),
    'wait_for_subscribers': (0, 'do not start before /joint_states has this many subscribers '
                             '(in lockstep also a /joint_commands publisher)', (0, 1000), False),
    'wait_for_commands': (False, 'with wait_for_subscribers > 0, also wait for a '
                          '/joint_commands publisher when not in lockstep (a closed loop in '
                          'real time: the first states are then answered too)', None, False),
    'warn_period': (2.0, 'wall seconds between repeated warnings of one kind', (0.0, 3600.0),
                    False),
}

# Ranges of scalar simulator parameters (the rest is checked by SimConfig.validate).
SIM_RANGES: dict[str, tuple[float, float]] = {
    'dt': (1e-5, 0.01), 'gravity': (0.0, 20.0), 'force_scale': (0.0, 100.0),
    'seed': (0, 2**62), 'encoder_resolution': (0.0, 0.1), 'encoder_noise_std': (0.0, 0.1),
    'velocity_noise_std': (0.0, 10.0), 'jts_resolution': (0.0, 10.0),
    'disturbance_correlation_time': (0.0, 100.0), 'table_stiffness': (1.0, 1e7),
    'table_damping': (0.0, 1e5), 'table_friction': (0.0, 10.0),
    'table_friction_velocity': (1e-6, 1.0),
}


def _descriptor(name: str, description: str, bounds: tuple[float, float] | None,
                default: Any, read_only: bool = False) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if bounds is not None and not isinstance(default, bool):
        if isinstance(default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(bounds[0]),
                                                     to_value=int(bounds[1]), step=0)]
        elif isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(bounds[0]), to_value=float(bounds[1]), step=0.0)]
    return descriptor


def _stamp(t: float) -> tuple[int, int]:
    """Return sim time t as a stamp (sec, nanosec)."""
    return divmod(round(t * 1e9), 1_000_000_000)


ANSWER_WINDOW = 1000   # published stamps remembered for the answered count (1 s at 1 kHz)
COMMAND_QUEUE_DEPTH = 100   # least depth of the /joint_commands subscription


class SimNode(Node):
    """Publishes the simulated robot's sensors and follows /joint_commands."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        defaults = SimConfig().to_dict()
        for key, value in defaults.items():
            self.declare_parameter(key, value, _descriptor(
                key, DESCRIPTIONS[key], SIM_RANGES.get(key), value))
        for key, (value, description, bounds, read_only) in NODE_PARAMETERS.items():
            self.declare_parameter(key, value, _descriptor(key, description, bounds, value,
                                                           read_only))
        values = {key: self.get_parameter(key).value for key in (*defaults, *NODE_PARAMETERS)}
        reason = self._check(values)
        if reason:
            raise ValueError(reason)
        self._node_values = {key: values[key] for key in NODE_PARAMETERS}
        self._pending = SimConfig.from_dict({key: values[key] for key in defaults})
        self.sim = Simulator(self._pending)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=int(values['qos_depth']),
            reliability=ReliabilityPolicy.RELIABLE if values['qos_reliable']
            else ReliabilityPolicy.BEST_EFFORT)
        self._joint_pub = self.create_publisher(JointState, '/joint_states', qos)
        self._wrench_pub = self.create_publisher(WrenchStamped, '/ft_sensor/wrench', qos)
        self._clock_pub = self.create_publisher(ClockMsg, '/clock', qos)
        self._command_decoder = JointStateDecoder()
        # Commands queue while a stepping callback runs (up to qos_depth catch-up steps in real
        # time, each answered): a deeper queue than the publishers' keeps them all.
        command_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                                 depth=max(COMMAND_QUEUE_DEPTH, int(values['qos_depth'])),
                                 reliability=qos.reliability)
        self._command_sub = self.create_subscription(JointState, '/joint_commands',
                                                     self._on_command, command_qos, raw=True)
        self.create_service(Trigger, '~/reset', self._on_reset)
        # The nominal URDF, latched as robot_state_publisher does: the other nodes' arm.
        self._description_pub = self.create_publisher(String, DESCRIPTION_TOPIC,
                                                      DESCRIPTION_QOS)
        self._publish_description()
        self._qos_depth = int(values['qos_depth'])
        self._joint_encoder = JointStateEncoder(tuple(self.sim.joint_names))
        self._wrench_encoder = WrenchEncoder(str(values['frame_id']))   # read-only
        self._warned: dict[str, tuple[float, int]] = {}
        self.rejected_commands = 0
        self.lockstep_timeouts = 0
        # Which published JointStates a /joint_commands answered (by stamp), for the summary
        # logged at shutdown: in real time nothing waits, so this is how a run shows its rate.
        self.published_states = 0
        self.answered_states = 0
        self._unanswered: dict[tuple[int, int], None] = {}
        self._before_first_answer: int | None = None
        self._restart()
        self._timer = self.create_timer(self._timer_period(), self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'simulating scenario {self.sim.scenario.name!r} at dt = {self.sim.dt * 1e3:g} ms, '
            f'real_time_factor {self._node_values["real_time_factor"]:g}, '
            f'lockstep {self._node_values["lockstep"]}')

    # --- parameters -------------------------------------------------------------------------

    @staticmethod
    def _check(values: dict[str, Any]) -> str:
        """Return why these parameter values are unusable, or '' if they are fine."""
        try:
            SimConfig.from_dict({k: v for k, v in values.items() if k not in NODE_PARAMETERS})
        except ValueError as error:
            return str(error)
        for key, (_, _, bounds, _) in NODE_PARAMETERS.items():
            value = values.get(key)
            if isinstance(value, float) and not math.isfinite(value):
                return f'parameter {key!r} must be finite (got {value!r})'
            if bounds is not None and not bounds[0] <= value <= bounds[1]:
                return f'parameter {key!r} must be within {bounds} (got {value!r})'
        try:
            load_scenario(str(values.get('scenario', 'paper')), 4)
        except ScenarioError as error:
            return str(error)
        return ''

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        values = {key: self.get_parameter(key).value
                  for key in (*SimConfig.parameter_names(), *NODE_PARAMETERS)}
        for parameter in parameters:
            if parameter.name not in values:
                continue  # e.g. use_sim_time: not ours
            values[parameter.name] = parameter.value
        reason = self._check(values)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        self._node_values = {key: values[key] for key in NODE_PARAMETERS}
        self._timer.timer_period_ns = round(self._timer_period() * 1e9)
        pending = SimConfig.from_dict({k: values[k] for k in SimConfig.parameter_names()})
        if pending != self._pending:
            self._pending = pending
            self.get_logger().info('simulator parameters changed: they take effect on ~/reset')
        self._anchor()
        return SetParametersResult(successful=True)

    # --- helpers ----------------------------------------------------------------------------

    def _warn(self, kind: str, message: str) -> None:
        """Log a warning at most once per warn_period for each kind (counting the others)."""
        now = time.monotonic()
        last, suppressed = self._warned.get(kind, (-math.inf, 0))
        if now - last >= float(self._node_values['warn_period']):
            extra = f' ({suppressed} more since the last warning)' if suppressed else ''
            self.get_logger().warning(message + extra)
            self._warned[kind] = (now, 0)
        else:
            self._warned[kind] = (last, suppressed + 1)

    def _anchor(self) -> None:
        """Restart the wall-clock pacing from the current sim time."""
        self._wall0 = time.monotonic()
        self._steps0 = self.sim.step_count

    def _restart(self) -> None:
        self._command: np.ndarray | None = None
        self._command_velocity: np.ndarray | None = None
        self._last_stamp: tuple[int, int] | None = None  # stamp awaiting an answer (lockstep)
        self._answered = True
        self._waiting_since = time.monotonic()
        self._anchor()

    def _subscribers_ready(self) -> bool:
        """True once /joint_states has enough readers and, if asked, a command writer.

        (In lockstep or with wait_for_commands: a /joint_commands publisher matched.)

        Waiting for a known /joint_commands publisher too keeps the answer to the first state
        from being lost to discovery.
        """
        wanted = int(self._node_values['wait_for_subscribers'])
        if wanted <= 0:
            return True
        if self._joint_pub.get_subscription_count() < wanted:
            return False
        commander = self._node_values['lockstep'] or self._node_values['wait_for_commands']
        # Matched to this subscription, not merely seen in the graph: a command sent before the
        # match would be lost.
        return not commander or self._command_sub.get_publisher_count() > 0

    def _timer_period(self) -> float:
        """Wall period of the stepping timer: always ready when running as fast as possible."""
        if float(self._node_values['real_time_factor']) <= 0.0:
            return 1e-5
        return float(self._node_values['timer_period'])

    def _due_steps(self) -> int:
        """Number of steps to take now: pacing by real_time_factor, in fair batches.

        An rclpy subscriber takes one message per executor cycle, so a node sharing our
        executor keeps up only if we publish about one sample per cycle: at real_time_factor 0
        a callback takes max_batch_steps (default 1) steps; when paced, a late callback catches
        up by at most qos_depth steps (what a subscriber's queue holds) and a simulation more
        than 0.5 s behind the wall clock stops trying to catch up.
        """
        if self.sim.step_count == 0 and not self._subscribers_ready():
            self._anchor()
            return 0
        rtf = float(self._node_values['real_time_factor'])
        if rtf <= 0.0:
            return int(self._node_values['max_batch_steps'])
        elapsed = time.monotonic() - self._wall0
        due = int(elapsed * rtf / self.sim.dt) - (self.sim.step_count - self._steps0)
        if due * self.sim.dt > 0.5 * rtf:
            self._anchor()
            return 1
        return max(0, min(due, int(self._qos_depth)))

    # --- stepping ---------------------------------------------------------------------------

    def _advance(self) -> SimStep:
        """Step the simulator once and publish the sample."""
        sample = self.sim.step(self._command, self._command_velocity)
        self._publish(sample)
        return sample

    def _publish(self, sample: SimStep) -> None:
        if not (np.isfinite(sample.q).all() and np.isfinite(sample.qd).all()
                and np.isfinite(sample.effort).all() and np.isfinite(sample.wrench).all()):
            self._warn('nan', f'the simulation produced non-finite values at t = {sample.t:.3f} s '
                       '(unstable parameters?); nothing published, call ~/reset')
            return
        sec, nanosec = _stamp(sample.t)
        # Raw CDR bytes from templates (cdr.py): no message objects to fill and convert.
        self._joint_pub.publish(self._joint_encoder.encode(
            sec, nanosec, sample.q.tolist(), sample.qd.tolist(), sample.effort.tolist()))
        self._wrench_pub.publish(self._wrench_encoder.encode(sec, nanosec, sample.wrench))
        if (self.sim.step_count - 1) % int(self._node_values['clock_decimation']) == 0:
            self._clock_pub.publish(encode_clock(sec, nanosec))
        self._last_stamp = (sec, nanosec)
        self.published_states += 1
        self._unanswered[self._last_stamp] = None
        if len(self._unanswered) > ANSWER_WINDOW:   # older than that counts as unanswered
            del self._unanswered[next(iter(self._unanswered))]
        self._answered = False
        self._waiting_since = time.monotonic()

    def _on_timer(self) -> None:
        if not self.context.ok():  # shutting down (SIGINT/SIGTERM): publishing would fail
            return
        if self._node_values['lockstep']:
            if self._last_stamp is None or self._answered:
                if self._due_steps() > 0:
                    self._advance()
            elif time.monotonic() - self._waiting_since > float(
                    self._node_values['lockstep_timeout']):
                self.lockstep_timeouts += 1
                self._warn('timeout', f'lockstep: no /joint_commands answered the JointState '
                           f'of t = {self.sim.t - self.sim.dt:.3f} s within '
                           f'{self._node_values["lockstep_timeout"]:g} s; stepping with the '
                           'last setpoint')
                self._advance()
            return
        for _ in range(self._due_steps()):
            if not self.context.ok():
                return
            self._advance()

    # --- commands and services --------------------------------------------------------------

    def _parse_command(self, names: tuple[str, ...], positions: np.ndarray,
                       velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray | None] | str:
        """Return (positions, velocities or None) in joint order, or the reason to reject."""
        n = self.sim.n
        joint_names = self.sim.joint_names
        if names:
            if len(names) != positions.size:
                return f'{len(names)} names but {positions.size} positions'
            unknown = [name for name in names if name not in joint_names]
            if unknown:
                return f'unknown joint names {unknown}'
            if len(set(names)) != len(names):
                return 'duplicate joint names'
            order = [joint_names.index(name) for name in names]
        else:
            if positions.size != n:
                return f'{positions.size} positions without names (expected {n})'
            order = list(range(n))
        if not np.all(np.isfinite(positions)):
            return 'positions contain NaN or inf'
        target = self.sim.setpoint if self._command is None else self._command.copy()
        target[order] = positions
        velocity = None
        if velocities.size == positions.size and np.all(np.isfinite(velocities)):
            velocity = np.zeros(n)
            velocity[order] = velocities
        return target, velocity

    def _on_command(self, raw: bytes) -> None:
        """A /joint_commands JointState (raw CDR bytes, decoded by cdr.JointStateDecoder)."""
        try:
            sec, nanosec, names, positions, velocities, _ = self._command_decoder.decode(raw)
        except MessageError as error:
            parsed: tuple[np.ndarray, np.ndarray | None] | str = f'not decoded ({error})'
            sec = nanosec = None
        else:
            parsed = self._parse_command(names, positions, velocities)
        if isinstance(parsed, str):
            self.rejected_commands += 1
            self._warn('command', f'/joint_commands rejected: {parsed}; holding the last '
                       'valid setpoint')
        else:
            target, velocity = parsed
            clamped = self.sim.clamp_to_limits(target)
            if not np.array_equal(clamped, target):
                self._warn('limits', f'/joint_commands beyond the joint limits: {target} '
                           f'clamped to {clamped}')
            self._command, self._command_velocity = clamped, velocity
        stamp = (sec, nanosec)
        if self._unanswered.pop(stamp, False) is None:
            self.answered_states += 1
            if self._before_first_answer is None:   # what discovery cost at the start
                self._before_first_answer = self.published_states - 1
        if self._node_values['lockstep'] and not self._answered and stamp == self._last_stamp:
            self._answered = True
            if self._due_steps() > 0:
                self._advance()  # answer received: take the next step right away

    def _publish_description(self) -> None:
        self._description_pub.publish(String(data=self.sim.nominal_urdf_path.read_text()))

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            if self._pending != self.sim.config:
                replacement = Simulator(self._pending)
                self.sim.close()
                self.sim = replacement
                self._publish_description()
            else:
                self.sim.reset()
        except (ValueError, ScenarioError, RuntimeError) as error:
            response.success = False
            response.message = f'reset failed, simulation unchanged: {error}'
            self.get_logger().error(response.message)
            return response
        self._restart()
        response.success = True
        response.message = f'scenario {self.sim.scenario.name!r} restarted at t = 0'
        self.get_logger().info(response.message)
        return response

    def destroy_node(self) -> None:
        """Log what the run did, close the simulator with the node."""
        if self.published_states:
            share = 100.0 * self.answered_states / self.published_states
            self.get_logger().info(
                f'published {self.published_states} JointStates; {self.answered_states} '
                f'({share:.2f} %) answered by a /joint_commands of the same stamp '
                f'({self._before_first_answer or 0} before the first answer); '
                f'{self.lockstep_timeouts} lockstep timeouts, {self.rejected_commands} '
                'commands rejected')
        self.sim.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the simulator node until shutdown (argv-like `args`, `--executor` as the others)."""
    return run_node(SimNode, 'ssarm_sim', args)


if __name__ == '__main__':
    raise SystemExit(main())
