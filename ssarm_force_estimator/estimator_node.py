"""ROS 2 node ssarm_estimator: /joint_states in, /estimated_wrench out, one estimate per sample."""

from __future__ import annotations

import bisect
import contextlib
import functools
import itertools
import math
import os
from pathlib import Path
import sys
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Header
from std_srvs.srv import Trigger
import yaml

from ssarm_force_estimator.cdr import (
    JointStateDecoder,
    JointStateEncoder,
    MessageError,
    WrenchEncoder,
)
from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.calibration_file import (
    apply_calibration_file,
    calibration_parameters,
    write_calibration_file,
)
from ssarm_force_estimator.estimation.config import NODE_NAME
from ssarm_force_estimator.estimation.contact import ContactDetector
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.factory import warm_up
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.node_description import PARAMETERS as DESCRIPTION_PARAMETERS
from ssarm_force_estimator.node_description import TOPIC as DESCRIPTION_TOPIC
from ssarm_force_estimator.node_description import RobotDescription
from ssarm_force_estimator.node_runtime import run_node
from ssarm_force_estimator.params_file import params_files, read_node_params

DESCRIPTIONS = {
    'method': 'kalman | sise | momentum_observer | paper (docs/estimator.md)',
    'force_rate': 'random-walk intensity of the wrench prior, N/sqrt(s) (kalman)',
    'disturbance_variance': 'white joint torque the model does not explain, (N m)^2 per sample '
                            '(kalman; 1 or n values)',
    'velocity_variance': 'noise variance of the measured joint velocity, (rad/s)^2 (kalman; 1 '
                         'or n values)',
    'learn_velocity_noise': 'a free-motion calibration measures velocity_variance (kalman)',
    'compensation': 'nominal model removed before estimation: none | gravity | full',
    'm_bar': 'diagonal of the constant inertia estimate M_bar, kg m^2 (1 or n values; empty: '
             'diag M(0))',
    'r_w': 'process noise variance per joint and sample, (N m)^2 (1 or n values)',
    'r_v': 'joint torque sensor noise variance, (N m)^2 (1 or n values)',
    'cutoff': 'cutoff of each section of the residual/acceleration low-pass, Hz',
    'filter_order': 'number of first-order sections of that low-pass (1 or 2)',
    'components': '[force] (3 components, n >= 3) | [wrench] (6, n >= 6) | names of fx fy fz '
                  'tx ty tz, e.g. [fz] for a contact of known normal',
    'stiction_uncertainty': 'a joint slower than stick_velocity may stick: its friction is '
                            'a torque uncertainty within +- its stiction band (kalman)',
    'stiction_torque': 'stiction band per joint, N m (1 or n values; empty: the calibrated '
                       'Coulomb + Stribeck)',
    'stiction_memory': 'a stuck joint\'s friction as one unknown while it sticks (variance '
                       'growing with the stuck time) rather than a fresh draw per sample',
    'stick_velocity': 'velocity scale of sticking, rad/s: the stiction band weighs '
                      'exp(-(qd / stick_velocity)^2) (0: from the calibrated friction model)',
    'uncertain_force_std': 'flag poorly_determined (~/status WARN) while the estimate\'s std, '
                           'sqrt of its covariance trace, exceeds this, N',
    'jump_detection': 'a normalised innovation above the chi-square quantile of '
                      'jump_false_alarm is a step of the wrench: its prior widens (kalman)',
    'jump_false_alarm': 'probability per sample that the model\'s own noise is taken for a '
                        'jump (sets the chi-square threshold)',
    'jump_confirm_false_alarm': 'probability that a false jump is confirmed by the next '
                                'sample\'s innovation (one-sided normal test), per detection',
    'jump_force_std': 'standard deviation of a force jump, N: added to each component\'s '
                      'prior when a jump is detected',
    'jump_consistency_time': 'time constant of the running mean of the normalised innovation '
                             'that scales the jump threshold up when the model is '
                             'chronically inconsistent (an uncalibrated arm), s',
    'transient_uncertainty': 'model error of a joint-torque transient that accelerates the '
                             'links (a backlash impact), as a fraction of it (0: off; kalman)',
    'transient_time': 'time constant of the decaying hold of that transient, s',
    'singular_threshold': 'smallest singular value of J^T below which the solution is damped, m',
    'tare_duration': 'seconds averaged by the start-up tare (0 = one sample)',
    'tare_request_duration': 'seconds averaged by a requested tare, ~/tare and ~/tare_from '
                             '(0 = tare_duration)',
    'calibration': 'off | startup (fit while the start-up window lasts) | manual (calibrating) '
                   '| online (refined in use, docs/calibration.md)',
    'online_calibration_window': 'calibration: online: the window of stamp time fitted, s',
    'online_calibration_period': 'calibration: online: refit period, s of stamp time',
    'online_calibration_guard': 'calibration: online: samples this close to a contact are used '
                                'in the null space of J^T only, s',
    'calibration_duration': 'length of the start-up free-motion fit, s',
    'calibration_terms': 'offset, gravity, inertia, viscous, coulomb, stribeck',
    'calibration_ridge': 'relative ridge of the calibration fit',
    'coulomb_velocity': 'velocity scale of the smooth Coulomb sign tanh(qd / v), rad/s',
    'stribeck_velocity': 'Stribeck velocity of the calibration regressor, rad/s',
    'calibration_friction_velocities': 'candidate coulomb / stribeck velocities a free-motion '
                                       'calibration chooses from by its held-out residual, '
                                       'rad/s (empty: keep the configured ones)',
    'calibrating': 'true while the tool is known to be free: the model residual is learned',
    'calibration_file': 'calibration loaded at start if it exists; ~/save_calibration writes '
                        'what was learned there (docs/calibration.md)',
    'calibration_theta': 'saved model correction of calibration_terms (ssarm_calibrate)',
    'calibration_tare': 'saved tare of the residual, N m per joint (ssarm_calibrate)',
    'calibration_joints': 'joints the saved calibration belongs to',
    'calibration_model': 'fingerprint of the nominal chain the saved calibration belongs to',
    'learn_disturbance_noise': 'a free-motion calibration measures disturbance_variance '
                               '(kalman)',
    'max_gap': 'a stamp step above this restarts the filters (s)',
    'contact_force_threshold': '~/contact: |F| above this is contact, N (docs/ros.md)',
    'contact_torque_threshold': '~/contact: external joint torque thresholds, N m (1 or n '
                                'values; empty: contact_noise_multiple x the residual noise)',
    'contact_noise_multiple': '~/contact: default joint threshold in standard deviations of '
                              'the residual noise r_v + disturbance_variance predict',
    'contact_release': '~/contact: a contact ends below this fraction of every threshold',
    'contact_inertia_error': '~/contact: relative inertia error of the model; a joint\'s '
                             'threshold grows with the inertial torque (0: off)',
    'contact_min_duration': '~/contact: a change only after its condition held this long, s',
    'contact_cusum': '~/contact: also a CUSUM per joint on the unfiltered, whitened residual',
    'contact_false_alarm_period': '~/contact: mean s between false alarms the CUSUM height is '
                                  'set for (from the noise settings)',
    'urdf': 'URDF file of the arm (empty: robot_description, docs/ros.md)',
    **{name: text for name, (_, text) in DESCRIPTION_PARAMETERS.items()},
    'base_link': 'first link of the chain; the base frame',
    'tip_link': 'tool link: the wrench acts at its origin',
    'frame': 'frame of /estimated_wrench: base (base_link) | tool (tip link)',
    'reliable': 'reliable QoS on /joint_states (default: sensor-data best effort)',
    'input_topic': 'JointState input topic',
    'output_topic': 'WrenchStamped output topic',
}
READ_ONLY = ('reliable', 'input_topic', 'output_topic', *DESCRIPTION_PARAMETERS)
RANGES = {'cutoff': (0.01, 1000.0), 'singular_threshold': (1e-6, 10.0),
          'tare_duration': (0.0, 60.0), 'tare_request_duration': (0.0, 60.0),
          'calibration_duration': (0.0, 3600.0),
          'max_gap': (1e-4, 3600.0), 'jump_false_alarm': (1e-15, 0.5),
          'jump_confirm_false_alarm': (1e-15, 0.49),
          'transient_uncertainty': (0.0, 10.0)}
STATUS_PERIOD = 0.1      # s of stamp time between ~/status messages
CONTACT_PERIOD = 0.1     # s of stamp time between ~/contact messages without a change
STD_CHECK_PERIOD = 0.1   # s of wall time between counts of ~/wrench_std's subscribers
WARN_PERIOD = 2.0        # s between repeated warnings of one kind
QUEUE_DEPTH = 1000       # samples of /joint_states queued while a callback runs (1 s at 1 kHz)


class LatencyHistogram:
    """Percentiles of durations from a log-spaced histogram (1 us .. 10 s, 40 bins a decade).

    Counts in a Python list: `add` runs once a sample, and list arithmetic on Python ints is
    several times cheaper than a numpy scalar update.
    """

    BINS_PER_DECADE = 40
    BINS = 7 * BINS_PER_DECADE + 1

    def __init__(self) -> None:
        self.counts = [0] * self.BINS
        self.count = 0
        self.maximum = 0.0

    def add(self, seconds: float) -> None:
        """Count one duration."""
        index = int(math.log10(seconds * 1e6) * self.BINS_PER_DECADE) if seconds > 1e-6 else 0
        self.counts[index if index < self.BINS else self.BINS - 1] += 1
        self.count += 1
        if seconds > self.maximum:
            self.maximum = seconds

    def percentile(self, percent: float) -> float:
        """Return the upper edge of the bin holding the given percentile, in seconds."""
        if not self.count:
            return math.nan
        index = bisect.bisect_left(list(itertools.accumulate(self.counts)),
                                   percent / 100.0 * self.count)
        return min(10.0 ** ((index + 1) / self.BINS_PER_DECADE) * 1e-6, self.maximum)


def _descriptor(name: str, value: Any) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(description=DESCRIPTIONS.get(name, name),
                                     read_only=name in READ_ONLY)
    if name in RANGES and isinstance(value, float):
        low, high = RANGES[name]
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


class EstimatorNode(Node):
    """Thin wrapper around the estimation core: parameters, mapping, QoS, health, tare."""

    def __init__(self, argv: list[str] | None = None, **kwargs: Any) -> None:
        # The params files of the command line (`argv`, else sys.argv) and of `cli_args`: a
        # refused calibration given by `--params-file FILE` names FILE.
        self._params_files = (params_files(sys.argv if argv is None else argv)
                              + params_files(kwargs.get('cli_args') or []))
        super().__init__(NODE_NAME, **kwargs)
        defaults = EstimatorConfig().to_dict()
        for key, value in defaults.items():
            if isinstance(value, list) and not value:
                self.declare_parameter(key, Parameter.Type.STRING_ARRAY
                                       if key == 'calibration_joints'
                                       else Parameter.Type.DOUBLE_ARRAY,
                                       _descriptor(key, value))
            else:
                self.declare_parameter(key, value, _descriptor(key, value))
        self.config = EstimatorConfig.from_dict(self._values())   # raises with the reason
        # None until the arm is known (docs/ros.md): set by _use_model, from RobotDescription.
        self.model: RobotModel | None = None
        self.estimator: Any = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._warned: dict[str, float] = {}
        self._index_cache: dict[tuple[str, ...], np.ndarray | str | None] = {}
        self.received = 0
        self.published = 0
        self.skipped = 0
        self._last_status = -math.inf
        self._last_valid: bool | None = None
        self._latency = LatencyHistogram()   # callback start to publish done, since start
        # Sensor-data QoS (best effort, volatile) by default, but a deeper queue than its 5
        # samples: at 1 kHz a 5 ms stall of the executor would already drop data.
        qos = QoSProfile(depth=QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE
                         if self.config.reliable else qos_profile_sensor_data.reliability,
                         durability=qos_profile_sensor_data.durability)
        # A reliable writer keeps only `depth` unacknowledged samples for a slow reader (a
        # recorder on a busy machine): 1 s at 1 kHz.
        self._pub = self.create_publisher(WrenchStamped, self.config.output_topic, QUEUE_DEPTH)
        self._status_pub = self.create_publisher(DiagnosticStatus, '~/status', 10)
        # The standard deviation of every estimated component (the diagonal of its covariance,
        # 0 for the others), stamped like the estimate and published just before it: what a
        # controller needs to tell a well-determined estimate from one friction may hide.
        # Computed and published only while it has a subscriber (counted every STD_CHECK_PERIOD
        # of wall time, not every sample: a new subscriber gets it within that period).
        self._std_pub = self.create_publisher(WrenchStamped, '~/wrench_std', QUEUE_DEPTH)
        self._std_wanted = False
        self._std_check = -math.inf   # perf_counter time of the next subscriber count
        # The external joint torques (effort; position and velocity: the input's) of every
        # sample, and contact on every change and every CONTACT_PERIOD of stamp time.
        self._torque_pub = self.create_publisher(JointState, '~/external_joint_torques',
                                                 QUEUE_DEPTH)
        self._contact_pub = self.create_publisher(Bool, '~/contact', 10)
        self._torque_encoder: JointStateEncoder | None = None
        self._detector: ContactDetector | None = None
        self._contact_theta: Any = None   # the estimator's model the detector last saw
        self._contact: bool | None = None
        self._last_contact = -math.inf
        # Tare, calibrating on/off and start (a new estimator, e.g. once the arm is known),
        # stamped with the last sample taken before they took effect, so that an offline re-run
        # of a recording (ssarm_evaluate) applies them alike (docs/bags.md).
        self._events_pub = self.create_publisher(
            Header, '~/events', QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self._sample_stamp = (0, 0)   # (sec, nanosec) of the last sample the estimator took
        # Raw: the CDR bytes go straight to a layout-cached decoder (cdr.JointStateDecoder) and
        # the estimate goes out as bytes (cdr.WrenchEncoder), with no message objects between.
        self._decoder = JointStateDecoder()
        self._sub = self.create_subscription(JointState, self.config.input_topic,
                                             self._on_joint_state, qos, raw=True)
        self._tare_srv = self.create_service(Trigger, '~/tare', self._on_tare)
        # A stamped tare (docs/ros.md "Tare"): over the tare_request_duration of samples from the
        # header's stamp (the requester's still pause), whenever the request arrives.
        self._tare_due: float | None = None   # that window's start, while not yet reached
        self._tare_from_sub = self.create_subscription(
            Header, '~/tare_from', self._on_tare_from,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self._save_srv = self.create_service(Trigger, '~/save_calibration',
                                             self._on_save_calibration)
        self._frame_id = (self.config.base_link if self.config.frame == 'base'
                          else self.config.tip_link)
        self._encoder = WrenchEncoder(self._frame_id)
        self._description = RobotDescription(self, self.config.urdf, self.config.base_link,
                                              self.config.tip_link, self._use_model)

    def destroy_node(self) -> None:
        """Stop the estimator's worker (calibration: online), then the node."""
        if getattr(self, 'estimator', None) is not None:
            self.estimator.close()
        super().destroy_node()

    def _install(self, model: RobotModel, estimator: Estimator) -> None:
        """Run `estimator` on `model` from the next sample; stop the old one's worker, if any."""
        if estimator.online is not None:   # real time: an online refit is taken when ready
            estimator.online.wait_for_refits = False
        old, self.model, self.estimator = self.estimator, model, estimator
        if old is not None:
            old.close()   # its online calibration worker (calibration: online)
        self._index_cache.clear()

    def _use_model(self, model: RobotModel, source: str) -> None:
        """Run on this arm from now on (ValueError if the parameters do not fit it)."""
        config = self._calibrated_config(model)
        try:
            estimator = make_estimator(model, config)
        except ValueError as exc:
            raise self._calibration_error(model, config, exc) from None
        warm_up(model, self.config)   # compiled kernels ready before the first sample
        self._detector = self._contact_detector(self.config, estimator)
        self._torque_encoder = JointStateEncoder(tuple(model.joint_names))
        self._install(model, estimator)
        if self.received:   # samples came before: the estimate starts after the last of them
            self._event('start')
        self.get_logger().info(
            f'{self.config.method} estimator on {model.n} joints '
            f'{list(model.joint_names)} ({self.config.base_link} -> '
            f'{self.config.tip_link}, from {source}); {self.config.input_topic} -> '
            f'{self.config.output_topic} in {self._frame_id}')

    # --- parameters -------------------------------------------------------------------------

    def _values(self, changes: list[Parameter] | None = None) -> dict[str, Any]:
        values = {}
        for key in EstimatorConfig.parameter_names():
            param = self.get_parameter_or(key, Parameter(key, Parameter.Type.NOT_SET))
            if param.type_ != Parameter.Type.NOT_SET:
                values[key] = param.value
        for param in changes or []:
            values[param.name] = param.value
        return {k: list(v) if not isinstance(v, str | bool | int | float) else v
                for k, v in values.items()}

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        try:
            config = EstimatorConfig.from_dict(self._values(parameters))
            model = self.model
            links = (config.urdf, config.base_link, config.tip_link)
            changed = {p.name for p in parameters}
            if self.model is not None:   # contact thresholds of the chain: checked first
                ContactDetector.from_config(config, self.model.n)
            if self.estimator is None:   # still waiting for the arm: remember what to build
                self._description.set_links(*links)
            elif links != (self.config.urdf, self.config.base_link, self.config.tip_link):
                model = self._description.rebuild(*links)
            if self.estimator is None:
                pass
            elif changed == {'calibrating'}:
                if config.calibrating != self.estimator.calibrating:
                    self._event('calibrating_on' if config.calibrating else 'calibrating_off')
                self.estimator.set_calibrating(config.calibrating)
                if self.estimator.calibration_message:   # refused: the last model is kept
                    self.get_logger().warning(self.estimator.calibration_message)
            else:
                estimator = make_estimator(model, config)
                estimator.calibrating = self.estimator.calibrating
                old = self.estimator
                if model is self.model and old.calibrated and old.p == estimator.p \
                        and config.calibration in ('manual', 'online'):
                    # Keep what free-motion (or online) calibration learned across a re-tuning.
                    estimator.theta = old.theta.copy()
                    estimator.calibrated = True
                    estimator.r_tare = None if old.r_tare is None else old.r_tare.copy()
                    estimator.reset()
                self._install(model, estimator)
                self._description.set_links(*links)
            if self.estimator is not None:   # thresholds, or the stiction band of a new fit
                self._detector = self._contact_detector(config, self.estimator)
                self._torque_encoder = JointStateEncoder(tuple(self.model.joint_names))
            self.config = config
            self._frame_id = config.base_link if config.frame == 'base' else config.tip_link
            self._encoder = WrenchEncoder(self._frame_id)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.get_logger().info(f'parameters {sorted(changed)} set')
        return SetParametersResult(successful=True)

    # --- samples ----------------------------------------------------------------------------

    def _warn(self, kind: str, message: str) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        if now - self._warned.get(kind, -math.inf) >= WARN_PERIOD:
            self._warned[kind] = now
            self.get_logger().warning(message)

    def _indices(self, names: tuple[str, ...]) -> np.ndarray | str | None:
        """Map a message's `names` to the chain's joints (cached per names).

        None: the message is in chain order already; else the chain's indices in it, or the
        reason why it does not fit.
        """
        cache = self._index_cache
        if names not in cache:
            where = {name: i for i, name in enumerate(names)}
            missing = [j for j in self.model.joint_names if j not in where]
            if missing:
                entry: np.ndarray | str | None = (f'JointState lacks joints {missing} '
                                                  f'(has {list(names)})')
            elif len(where) != len(names):
                entry = f'JointState names repeat: {list(names)}'
            else:
                entry = (None if names == self.model.joint_names
                         else np.array([where[j] for j in self.model.joint_names]))
            if len(cache) > 64:
                cache.clear()
            cache[names] = entry
        return cache[names]

    def _on_joint_state(self, raw: bytes) -> None:
        """Turn one JointState (raw CDR bytes, no message object) into one wrench estimate."""
        started = time.perf_counter()
        self.received += 1
        try:
            sec, nanosec, names, position, velocity, effort = self._decoder.decode(raw)
        except MessageError as exc:
            return self._skip('format', f'JointState not decoded ({exc}): sample skipped')
        if self.estimator is None:
            self._sample_stamp = (sec, nanosec)   # skipped: a later 'start' event tells so
            return self._skip('model', f'no arm model yet (waiting for {DESCRIPTION_TOPIC}): '
                              'JointState skipped')
        index = self._indices(names)
        if isinstance(index, str):
            return self._skip('names', index)
        if not (position.size and velocity.size and effort.size):
            field = next(name for name, values in (('position', position),
                                                   ('velocity', velocity), ('effort', effort))
                         if not values.size)
            return self._skip(field, f'JointState {field} missing: sample skipped')
        stamp = sec + nanosec * 1e-9
        if index is not None:
            position, velocity, effort = position[index], velocity[index], effort[index]
        estimator = self.estimator
        previous = estimator.stamp
        if self._tare_due is not None and stamp >= self._tare_due:
            self._tare_due = None   # the stamped window begins with this sample
            self._tare()
        try:
            estimate = estimator.update(stamp, position, velocity, effort)
        except ValueError as exc:
            return self._skip('value', f'sample skipped: {exc}')
        self._sample_stamp = (sec, nanosec)
        flags = estimate.flags
        if 'reset' in flags:
            self._tare_due = None   # a window of the old time line
            self.get_logger().warning(
                f'stamp went back from {previous:.6f} to {stamp:.6f} s: estimator reset')
        elif 'gap' in flags:
            self._warn('gap', f'{stamp - previous:.3f} s gap in {self.config.input_topic} '
                       f'(max_gap {self.config.max_gap} s): filters restarted')
        wrench = estimate.wrench.tolist()   # Python floats: checked and packed cheaply
        if not all(map(math.isfinite, wrench)):
            return self._skip('nonfinite', 'non-finite estimate not published (estimator reset)',
                              reset=True)
        if started >= self._std_check:
            self._std_check = started + STD_CHECK_PERIOD
            self._std_wanted = self._std_pub.get_subscription_count() > 0
        if self._std_wanted:
            std = np.sqrt(np.maximum(np.diagonal(estimate.covariance), 0.0)).tolist()
            self._std_pub.publish(self._encoder.encode(sec, nanosec, std))
        self._pub.publish(self._encoder.encode(sec, nanosec, wrench))
        self.published += 1
        self._publish_contact(stamp, sec, nanosec, estimate, wrench, position, velocity)
        self._latency.add(time.perf_counter() - started)
        if stamp - self._last_status >= STATUS_PERIOD or estimate.valid != self._last_valid \
                or stamp < self._last_status:
            self._publish_status(estimate)
        return None

    def _contact_detector(self, config: EstimatorConfig, estimator: Any) -> ContactDetector:
        """The detector of `config` for `estimator`, in the current contact state."""
        detector = ContactDetector.for_estimator(config, estimator)
        if self._detector is not None:
            detector.in_contact = self._detector.in_contact
        return detector

    def _publish_contact(self, stamp: float, sec: int, nanosec: int, estimate: Any,
                         wrench: list[float], position: np.ndarray, velocity: np.ndarray
                         ) -> None:
        """Publish the external joint torques and, on a change or every 0.1 s, the contact."""
        torque = estimate.joint_torque.tolist()
        rates = velocity.tolist()
        self._torque_pub.publish(self._torque_encoder.encode(sec, nanosec, position.tolist(),
                                                             rates, torque))
        flags = estimate.flags
        theta = getattr(self.estimator, 'theta', None)
        if theta is not self._contact_theta:   # a new model (online refit): the residual jumps
            self._contact_theta = theta
            self._detector.restart()
        if 'taring' in flags or 'calibrating' in flags:   # declared free: no contact
            self._detector.reset()
            contact = False
        else:   # the wrench counts where it is valid (not near a singularity)
            force = math.hypot(wrench[0], wrench[1], wrench[2]) if estimate.valid else 0.0
            contact = self._detector.update(stamp, force, torque, rates)
        if contact != self._contact or stamp - self._last_contact >= CONTACT_PERIOD \
                or stamp < self._last_contact:
            self._contact = contact
            self._last_contact = stamp
            self._contact_pub.publish(Bool(data=contact))

    def _skip(self, kind: str, message: str, reset: bool = False) -> None:
        self.skipped += 1
        if reset:
            self.estimator.reset()
        self._warn(kind, message)

    def _publish_status(self, estimate: Any) -> None:
        self._last_status = estimate.stamp
        self._last_valid = estimate.valid
        status = DiagnosticStatus()
        status.name = f'{self.get_name()}: external wrench estimate'
        status.hardware_id = self.config.tip_link
        status.level = (DiagnosticStatus.OK if estimate.valid
                        and 'poorly_determined' not in estimate.flags else DiagnosticStatus.WARN)
        status.message = ', '.join(estimate.flags) or 'ok'
        values = {'valid': str(estimate.valid).lower(), 'method': self.config.method,
                  'covariance_trace': f'{estimate.covariance_trace:.6g}',
                  'received': str(self.received), 'published': str(self.published),
                  'skipped': str(self.skipped), 'resets': str(self.estimator.resets),
                  'calibrated': str(self.estimator.calibrated).lower()}
        if self._latency.count:
            values.update(latency_p50_ms=f'{self._latency.percentile(50.0) * 1e3:.3f}',
                          latency_p99_ms=f'{self._latency.percentile(99.0) * 1e3:.3f}',
                          latency_max_ms=f'{self._latency.maximum * 1e3:.3f}')
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        self._status_pub.publish(status)

    def _event(self, kind: str) -> None:
        """Publish an event on ~/events: frame_id = kind, stamp = the last sample's stamp."""
        event = Header(frame_id=kind)
        event.stamp.sec, event.stamp.nanosec = self._sample_stamp
        self._events_pub.publish(event)

    def _calibrated_config(self, model: RobotModel) -> EstimatorConfig:
        """The config with the `calibration_file` applied if it exists (ValueError if refused)."""
        path = self.config.calibration_file
        if not path:
            return self.config
        if not os.path.exists(path):
            self.get_logger().info(f'calibration_file {path} does not exist yet: nominal model '
                                   f'until ~/save_calibration writes it')
            return self.config
        config = apply_calibration_file(path, self.config, model)   # refused: ValueError
        self.get_logger().info(f'calibration loaded from {path}')
        return config

    def _calibration_error(self, model: RobotModel, config: EstimatorConfig,
                           exc: ValueError) -> ValueError:
        """The error of a refused saved calibration, naming the params file that gave it."""
        if not config.calibration_theta or config is not self.config:
            return exc   # no saved calibration, or calibration_file's (it names the file)
        try:
            make_estimator(model, config.replace(calibration_theta=(), calibration_tare=()))
        except ValueError:
            return exc   # not the calibration's fault
        sources = []
        for path in self._params_files:
            with contextlib.suppress(ValueError):
                if 'calibration_theta' in read_node_params(path, NODE_NAME):
                    sources.append(path)
        reason = ' '.join(str(exc).split())
        if sources:   # the last file that sets it is the one in effect
            return ValueError(f'calibration file {sources[-1]}: {reason}')
        return ValueError(f'calibration parameters (calibration_theta, ...): {reason}')

    def _on_save_calibration(self, request: Trigger.Request, response: Trigger.Response
                             ) -> Trigger.Response:
        """Write what the estimator learned (model correction, tare, noise) to calibration_file."""
        path = self.config.calibration_file
        response.success = False
        if not path:
            response.message = 'calibration_file is not set: nowhere to save the calibration'
        elif self.estimator is None:
            response.message = f'no arm model yet (waiting for {DESCRIPTION_TOPIC})'
        else:
            try:
                write_calibration_file(path, calibration_parameters(self.estimator),
                                       'Saved by the ssarm_estimator node (~/save_calibration).')
                response.success = True
                response.message = f'calibration saved to {path}'
            except ValueError as exc:
                response.message = f'calibration not saved: {exc}'
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().warning(response.message)
        return response

    def _on_tare(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        if self.estimator is None:
            response.success = False
            response.message = f'no arm model yet (waiting for {DESCRIPTION_TOPIC})'
            return response
        self._tare()
        response.success = True
        duration = self.estimator.tare_request_duration
        response.message = (f'tare over the next {duration} s' if duration > 0
                            else 'tared on the last sample')
        self.get_logger().info(response.message)
        return response

    def _tare(self) -> None:
        """Tare from the next sample on (the event stamped with the last one taken)."""
        self.estimator.tare()
        self._event('tare')

    def _on_tare_from(self, msg: Header) -> None:
        """~/tare_from: tare over the tare_request_duration of samples from msg.stamp on.

        Not reached yet: taken from the first sample stamped msg.stamp or later. Within that
        window: from the next sample (the window as late as the request, less than one
        tare_request_duration). Past it: refused, the zero kept (the samples since may be in
        contact).
        """
        start = msg.stamp.sec + 1e-9 * msg.stamp.nanosec
        if self.estimator is None:
            return self._warn('tare', f'tare from {start:.3f} s not taken: no arm model yet')
        last = self.estimator.stamp
        if last is None or last < start:
            self._tare_due = start
            self.get_logger().info(f'tare over the samples from {start:.3f} s')
        elif last < start + self.estimator.tare_request_duration:
            self._tare_due = None
            self._tare()
            self.get_logger().info(f'tare from {start:.3f} s: from the sample after '
                                   f'{last:.3f} s')
        else:
            self._warn('tare_late', f'tare from {start:.3f} s not taken: it came after the '
                       f'sample of {last:.3f} s, past its tare_request_duration (the '
                       f'estimate keeps its zero)')
        return None


def main(args: list[str] | None = None) -> int:
    """Run the node (argv-like `args`; `--executor single` before --ros-args: rclpy's default)."""
    for path in params_files(list(sys.argv if args is None else args)):
        try:   # rcl's own parse error of a corrupt file is a traceback
            yaml.safe_load(Path(path).read_text(encoding='utf-8'))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            reason = ' '.join(str(getattr(exc, 'strerror', None) or exc).split())
            print(f'{NODE_NAME}: cannot read params file {path}: {reason}', file=sys.stderr,
                  flush=True)
            return 2
    return run_node(functools.partial(EstimatorNode, argv=args), NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
