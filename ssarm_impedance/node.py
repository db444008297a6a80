"""ROS 2 node ssarm_impedance: one /joint_commands per /joint_states from the wiping controller.

Subscribes /joint_states and, by the `feedback` parameter, /estimated_wrench or
/ft_sensor/wrench (or nothing). The command answering JointState k carries JointState k's stamp
and uses the wrench stamped k as soon as it arrives (lockstep simulators wait for exactly that).
No callback ever blocks: the command is published from whichever callback completes the pair,
and a wall-clock timer answers a JointState whose wrench does not come (the controller's
watchdog then holds the arm). Publishes ~/state (std_msgs/String, latched, on every phase
change) and ~/desired_wrench (the force reference, stamped like the command). At the `tare`
pause just above the table it asks the estimator to tare over the samples of the pause: a
std_msgs/Header stamped with the pause's first JointState on `<tare.service>_from`
(ssarm_estimator's ~/tare_from) if the node serving `tare.service` subscribes to it (a recorder
listening does not count), else a call of `tare.service`
(std_srvs/Trigger: from when the estimator handles it). Service ~/start (std_srvs/Trigger)
restarts a finished task.
"""

from __future__ import annotations

import sys
import time

from geometry_msgs.msg import WrenchStamped
import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node, NodeNameNonExistentError
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from ssarm_force_estimator.cdr import (
    JointStateDecoder,
    JointStateEncoder,
    MessageError,
    WrenchDecoder,
    WrenchEncoder,
)
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.node_description import TOPIC as DESCRIPTION_TOPIC
from ssarm_force_estimator.node_description import RobotDescription
from ssarm_force_estimator.node_runtime import run_node
from ssarm_impedance.config import PARAMS, ImpedanceConfig, validate
from ssarm_impedance.controller import NORMAL, ImpedanceController, Phase

QUEUE_DEPTH = 100   # commands (0.1 s at 1 kHz) a reliable writer keeps for a slow reader
# Samples queued per input while a callback runs: in real time a controller that falls behind
# answers the newest, at most 10 ms old, rather than a backlog (docs/impedance.md, "Steps
# longer than the control period"); in lockstep one sample waits at a time.
INPUT_DEPTH = 10
WRENCH_TOPICS = {'estimated': '/estimated_wrench', 'ft_sensor': '/ft_sensor/wrench'}
WARN_PERIOD = 2.0  # s of wall time between repeats of one kind of warning


class ImpedanceNode(Node):
    """Wraps :class:`ImpedanceController`; see the module docstring for the wiring."""

    def __init__(self, **kwargs) -> None:
        super().__init__('ssarm_impedance', **kwargs)
        for name, spec in PARAMS.items():
            descriptor = ParameterDescriptor(description=spec.description,
                                             read_only=spec.read_only)
            if spec.bounds is not None:
                low, high = spec.bounds
                if isinstance(spec.default, int):
                    descriptor.integer_range = [IntegerRange(from_value=int(low),
                                                             to_value=int(high), step=1)]
                else:
                    descriptor.floating_point_range = [FloatingPointRange(
                        from_value=float(low), to_value=float(high), step=0.0)]
            if not spec.read_only:
                descriptor.additional_constraints = 'checked with all others on every set: ' \
                    'see docs/impedance.md'
            default = spec.default
            if isinstance(default, list):
                default = [float(v) for v in default]
            self.declare_parameter(name, default, descriptor)
        values = {name: self.get_parameter(name).value for name in PARAMS}
        config = ImpedanceConfig.from_params(values)  # raises ValueError on bad types
        reasons = validate(config)   # what needs no arm now; the rest once the arm is known
        if reasons:
            raise ValueError('; '.join(reasons))
        # None until the arm is known (urdf_path, robot_description: docs/ros.md): _use_model.
        self.model: RobotModel | None = None
        self.controller: ImpedanceController | None = None
        self.config = config
        self._warned: dict[str, float] = {}
        self._index_cache: tuple[tuple[str, ...], np.ndarray | None] = ((), None)
        self._pending: tuple[float, object, np.ndarray, float] | None = None
        self._force: float | None = None
        self._force_stamp: float | None = None
        self._force_std: float | None = None   # std of the estimate along the normal [N]
        self._std_stamp: float | None = None   # its stamp (None: no ~/wrench_std seen yet)
        self._last_phase: Phase | None = None
        self.commands_sent = 0

        # Latched; depth 10 so that a subscriber never misses a quick sequence of phases.
        state_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL,
                               history=HistoryPolicy.KEEP_LAST)
        self.state_pub = self.create_publisher(String, '~/state', state_qos)
        self.desired_pub = self.create_publisher(WrenchStamped, '~/desired_wrench', 10)
        self.command_pub = self.create_publisher(JointState, '/joint_commands', QUEUE_DEPTH)
        # Raw subscriptions and publications: CDR bytes decoded and encoded by cdr.py.
        self._desired_encoder = WrenchEncoder(config.base_link)
        self._desired = np.zeros(6)
        self._joint_decoder = JointStateDecoder()
        self._wrench_decoder = WrenchDecoder()
        # Sensor-data QoS (best effort), INPUT_DEPTH deep: a stall of a few ms is answered in
        # order (each sample carries its own stamp); after a longer one the stale samples are
        # dropped and the law steps over the gap.
        sensor = QoSProfile(depth=INPUT_DEPTH, reliability=qos_profile_sensor_data.reliability,
                            durability=qos_profile_sensor_data.durability)
        self.create_subscription(JointState, '/joint_states', self._on_joint_state, sensor,
                                 raw=True)
        if config.feedback in WRENCH_TOPICS:
            self.create_subscription(WrenchStamped, WRENCH_TOPICS[config.feedback],
                                     self._on_wrench, sensor, raw=True)
            self.create_timer(0.005, self._on_timer)   # answers a JointState whose wrench
            #                                            does not come (wrench_wait_timeout)
        if config.uses_contact_model and config.contact_model_std_topic:
            self.create_subscription(WrenchStamped, config.contact_model_std_topic,
                                     self._on_wrench_std, sensor, raw=True)
        self.create_service(Trigger, '~/start', self._on_start)
        self._tare_client = None
        self._tare_from_pub = None
        if config.tare_service:
            self._tare_client = self.create_client(Trigger, config.tare_service)
            self._tare_from_pub = self.create_publisher(
                Header, config.tare_service + '_from',
                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.tares_requested = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._description = RobotDescription(self, config.urdf_path, config.base_link,
                                              config.tip_link, self._use_model)
        self.get_logger().info(
            f'feedback={config.feedback} mode={config.mode} F_d={config.desired_force} N, '
            f'admittance M={config.admittance_mass} B={config.damping} '
            f'K={config.admittance_stiffness} Ki={config.admittance_integral_gain} '
            f'(damping ratio {config.effective_damping_ratio():.2f} against '
            f'{config.table_stiffness:g} N/m)')

    def _use_model(self, model: RobotModel, source: str) -> None:
        """Control this arm from now on (ValueError if the parameters do not fit it)."""
        controller = ImpedanceController(model, self.config)  # raises on invalid values
        self.model, self.controller = model, controller
        self._command_encoder = JointStateEncoder(tuple(model.joint_names), fields=1)
        self._index_cache = ((), None)
        self._pending = None
        self._last_phase = None
        self._publish_state()
        self.get_logger().info(f'controlling {model.n} joints {list(model.joint_names)} '
                               f'(from {source})')

    # --- helpers ----------------------------------------------------------------------------

    def _warn(self, key: str, message: str) -> None:
        now = time.monotonic()
        if now - self._warned.get(key, -1e9) >= WARN_PERIOD:
            self._warned[key] = now
            self.get_logger().warning(message)

    def _publish_state(self) -> None:
        phase = self.controller.phase
        if phase != self._last_phase:
            self._last_phase = phase
            self.state_pub.publish(String(data=phase.value))

    def _joint_indices(self, names: tuple[str, ...]) -> np.ndarray | None:
        key = names
        if key != self._index_cache[0]:
            try:
                index = np.array([key.index(n) for n in self.model.joint_names])
            except ValueError:
                index = None
            self._index_cache = (key, index)
        return self._index_cache[1]

    # --- callbacks --------------------------------------------------------------------------

    def _on_joint_state(self, raw: bytes) -> None:
        try:
            sec, nanosec, names, position, _, _ = self._joint_decoder.decode(raw)
        except MessageError as error:
            self._warn('format', f'JointState not decoded ({error}): holding the last command')
            return
        if self.controller is None:
            self._warn('model', f'no arm model yet (waiting for {DESCRIPTION_TOPIC}): '
                       'JointState not answered')
            return
        stamp_msg = (sec, nanosec)
        stamp = sec + 1e-9 * nanosec
        index = self._joint_indices(names)
        if index is None or position.size != len(names):
            self._warn('names', f'JointState without all of {list(self.model.joint_names)} '
                       'or with mismatched lengths: holding the last command')
            self._send_hold(stamp_msg)
            return
        q = position[index]
        if not np.all(np.isfinite(q)):
            self._warn('nan', 'non-finite joint positions: holding the last command')
            self._send_hold(stamp_msg)
            return
        if not self.controller.uses_force:
            self._control(stamp, stamp_msg, q)
            return
        if self._pending is not None:  # its wrench never came: answer it before moving on
            self._answer_pending()
        self._pending = (stamp, stamp_msg, q, time.monotonic())
        if self._inputs_ready(stamp):
            self._answer_pending()

    def _on_wrench(self, raw: bytes) -> None:
        try:
            sec, nanosec, frame, wrench = self._wrench_decoder.decode(raw)
        except MessageError as error:
            self._warn('wrench_format', f'wrench not decoded ({error}): ignored')
            return
        f = wrench[:3]
        if not np.all(np.isfinite(f)):
            self._warn('wrench_nan', 'non-finite wrench ignored')
            return
        if frame and frame != self.config.base_link:
            if frame != self.config.tip_link or self._pending is None:
                self._warn('frame', f'wrench in frame {frame!r} ignored: expected '
                           f'{self.config.base_link!r} or {self.config.tip_link!r}')
                return
            f = self.model.fk(self._pending[2])[:3, :3] @ f
        self._force = float(f @ NORMAL)
        self._force_stamp = sec + 1e-9 * nanosec
        if self._pending is not None and self._inputs_ready(self._pending[0]):
            self._answer_pending()

    def _on_wrench_std(self, raw: bytes) -> None:
        """The estimate's standard deviations (~/wrench_std), for the contact model."""
        try:
            sec, nanosec, frame, std = self._wrench_decoder.decode(raw)
        except MessageError:
            return
        f = std[:3]
        if not np.all(np.isfinite(f)):
            return
        if frame and frame != self.config.base_link:
            self._force_std = float(np.linalg.norm(f))   # another frame: an upper bound
        else:
            self._force_std = float(abs(f @ NORMAL))
        self._std_stamp = sec + 1e-9 * nanosec
        if self._pending is not None and self._inputs_ready(self._pending[0]):
            self._answer_pending()

    def _inputs_ready(self, stamp: float) -> bool:
        """True once the wrench (and its std, once the std topic has spoken) of `stamp` came.

        The std is published just before its estimate, but two topics need not arrive in
        order; the wall-clock timer answers anyway if one does not come.
        """
        if self._force_stamp is None or self._force_stamp < stamp:
            return False
        return self._std_stamp is None or self._std_stamp >= stamp

    def _on_timer(self) -> None:
        pending = self._pending
        if pending is not None and \
                time.monotonic() - pending[3] > self.config.wrench_wait_timeout:
            self._warn('wait', f'no wrench for the JointState at {pending[0]:.3f} s within '
                       f'{self.config.wrench_wait_timeout} s: answering with the last one')
            self._answer_pending()

    def _answer_pending(self) -> None:
        stamp, stamp_msg, q, _ = self._pending
        self._pending = None
        self._control(stamp, stamp_msg, q)

    def _control(self, stamp: float, stamp_msg, q: np.ndarray) -> None:
        try:
            out = self.controller.step(stamp, q, self._force, self._force_stamp,
                                       self._force_std)
        except ValueError as error:
            self._warn('step', f'control step failed: {error}')
            self._send_hold(stamp_msg)
            return
        for level, text in out.events:
            if level == 'error':
                self.get_logger().error(text)
            elif level == 'warn':
                self._warn(' '.join(text.split(' ')[:2]), text)
            else:
                self.get_logger().info(text)
        self._publish_state()
        self._send(stamp_msg, out.q, out.force_reference)
        if out.tare_requested:
            self._request_tare(stamp_msg)

    def _request_tare(self, stamp_msg: tuple[int, int]) -> None:
        """Ask for the tare at the pause that starts at the JointState stamped `stamp_msg`."""
        client = self._tare_client
        if client is None:
            return
        stamped = self._tare_from_pub
        if stamped is not None and self._stamped_tare_listened():
            # The pause lasts tare.duration from this JointState: the estimator tares over the
            # samples from its stamp, however late this arrives (refused there once the
            # estimator is a whole tare_duration past it).
            msg = Header()
            msg.stamp.sec, msg.stamp.nanosec = stamp_msg
            stamped.publish(msg)
            self.tares_requested += 1
            self.get_logger().info(f'tare requested from {stamp_msg[0] + 1e-9 * stamp_msg[1]:.3f}'
                                   ' s')
            return
        if not client.service_is_ready():
            log = self.get_logger().warning if self.config.feedback == 'estimated' \
                else self.get_logger().info
            log(f'{self.config.tare_service} not available: approaching without re-zeroing '
                'the force estimate')
            return
        self.tares_requested += 1
        future = client.call_async(Trigger.Request())

        def done(fut) -> None:
            result = fut.result()
            if result is None or not result.success:
                message = 'no response' if result is None else result.message
                self.get_logger().warning(f'tare request failed: {message}')
            else:
                self.get_logger().info(f'force estimate re-zeroed: {result.message}')

        future.add_done_callback(done)

    def _stamped_tare_listened(self) -> bool:
        """Whether the node serving tare.service subscribes to its stamped topic.

        Another subscriber (a recorder of every topic, a monitor) does not tare anything: with
        only such listeners the request is the std_srvs/Trigger call.
        """
        stamped = self._tare_from_pub
        if stamped is None or stamped.get_subscription_count() == 0:
            return False
        service = self._tare_client.service_name
        for info in self.get_subscriptions_info_by_topic(stamped.topic_name):
            try:
                services = self.get_service_names_and_types_by_node(info.node_name,
                                                                    info.node_namespace)
            except (NodeNameNonExistentError, RuntimeError):   # it left between the queries
                continue
            if any(name == service for name, _ in services):
                return True
        return False

    def _send(self, stamp_msg: tuple[int, int], q: np.ndarray, force_reference: float) -> None:
        # Raw CDR from templates (cdr.py): no message objects to build and convert.
        sec, nanosec = stamp_msg
        self.command_pub.publish(self._command_encoder.encode(sec, nanosec, q.tolist()))
        self._desired[2] = float(force_reference)
        self.desired_pub.publish(self._desired_encoder.encode(sec, nanosec, self._desired))
        self.commands_sent += 1

    def _send_hold(self, stamp_msg) -> None:
        if self.controller.q_cmd is not None:
            self._send(stamp_msg, self.controller.q_cmd, self.controller.force_reference)

    def _on_start(self, _request, response):
        if self.controller is None:
            response.success = False
            response.message = f'no arm model yet (waiting for {DESCRIPTION_TOPIC})'
            return response
        response.success = self.controller.start()
        response.message = 'started' if response.success else \
            f'task running (phase {self.controller.phase.value})'
        return response

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes = {}
        for p in params:
            if p.name not in PARAMS:
                continue
            value = p.value
            if isinstance(value, list | tuple):
                value = [float(v) for v in value]
            changes[p.name] = value
        if not changes:
            return SetParametersResult(successful=True)
        try:
            config = ImpedanceConfig.from_params(changes, base=self.config)
            if self.controller is not None:
                self.controller.reconfigure(config)
            elif validate(config):   # the rest is checked when the arm is known
                raise ValueError('; '.join(validate(config)))
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        self.config = config
        changed = ', '.join(f'{k}={v}' for k, v in changes.items())
        self.get_logger().info(f'parameters changed: {changed}')
        return SetParametersResult(successful=True)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C; `--executor single` selects rclpy's SingleThreadedExecutor."""
    return run_node(ImpedanceNode, 'ssarm_impedance', args)


if __name__ == '__main__':
    sys.exit(main())
