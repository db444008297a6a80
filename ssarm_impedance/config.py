"""Parameters of the impedance controller: names, defaults, descriptions and validation.

One flat table serves the ROS node (parameter names, descriptors, config/impedance.yaml) and the
ROS-free core (:class:`ImpedanceConfig`): a parameter `a.b` is the field `a_b` of the config.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
import math
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ssarm_force_estimator.params_file import read_node_params
from ssarm_impedance.admittance import (
    AdmittanceGains,
    InnerLoop,
    TrackingCorrection,
    damping_ratio,
    validate_gains,
)
from ssarm_impedance.contact_model import ContactModelConfig
from ssarm_impedance.dither import DitherConfig
from ssarm_impedance.ik import IkConfig

_Number = TypeVar('_Number', int, float)

FEEDBACK_SOURCES = ('estimated', 'ft_sensor', 'none')
MODES = ('admittance', 'paper')


@dataclass(frozen=True)
class Param:
    """One parameter: default value, description, whether it may change while running."""

    default: Any
    description: str
    read_only: bool = False
    bounds: tuple[float, float] | None = None  # inclusive range for the ROS descriptor


PARAMS: dict[str, Param] = {
    'feedback': Param('estimated', 'force feedback: estimated (/estimated_wrench), ft_sensor '
                      '(/ft_sensor/wrench) or none (position control only)', True),
    'mode': Param('admittance', 'outer force law: admittance (M x" + B x\' + K x = F - F_d '
                  'with integral action) or paper (eq. 41, x_d = x_e + (F_d - F)/k_e)', True),
    'urdf_path': Param('', 'URDF of the arm; empty = config/ssarm3.urdf', True),
    'base_link': Param('base_link', 'base link of the chain (frame of the wrenches)', True),
    'tip_link': Param('tool0', 'tool link whose position is controlled', True),
    'control_period': Param(0.001, 'nominal control period [s], used to validate the gains',
                            bounds=(0.0001, 0.1)),
    'autostart': Param(True, 'start the wiping task on the first JointState', True),
    'desired_force': Param(2.0, 'desired normal contact force F_d [N]', bounds=(0.01, 200.0)),
    'desired_force_rate': Param(20.0, 'largest rate of change of the force reference [N/s]',
                                bounds=(0.01, 10000.0)),
    'contact_threshold': Param(0.8, 'normal force that signals contact while approaching [N]',
                               bounds=(0.01, 200.0)),
    'estimated_contact_debounce': Param(10, 'contact_debounce with feedback estimated (a '
                                        'force estimate is noisier than a sensor; 0: '
                                        'contact_debounce)', bounds=(0, 1000)),
    'contact_debounce': Param(3, 'consecutive samples above the threshold to declare contact '
                              '(as a time: this many control periods of the force stamps, and '
                              'at least 3 samples if fewer arrive)', bounds=(1, 1000)),
    'max_force': Param(15.0, 'normal force beyond which the arm retracts and stops [N]',
                       bounds=(0.01, 1000.0)),
    'watchdog_timeout': Param(0.02, 'largest age of the wrench (sim time) before holding [s]',
                              bounds=(0.0001, 10.0)),
    'wrench_wait_timeout': Param(0.05, 'wall time a JointState waits for its wrench before it '
                                 'is answered with the last one [s]', bounds=(0.0001, 10.0)),
    'table.height': Param(0.0, 'nominal height x_e of the table surface in base_link [m]'),
    'table.stiffness': Param(5000.0, 'nominal (upper bound of the) contact stiffness k_e [N/m]',
                             bounds=(1.0, 1000000000.0)),
    'table.damping': Param(0.0, 'nominal contact damping d_e while the tool moves into the '
                           'surface [N s/m] (the contact model\'s identification; 0: none)',
                           bounds=(0.0, 1000000.0)),
    'contact_model.enabled': Param(False, 'with feedback estimated, feed back the force of a '
                                   'contact model, a stiffness fitted at contact (prior '
                                   'table.stiffness) times the depth of the tool '
                                   '(encoders) below a surface height identified online from '
                                   'the estimate while it is well determined (docs/impedance.md)'),
    'contact_model.time_constant': Param(2.0, 'forgetting time of the identified surface '
                                         'height (0: average every well-determined sample '
                                         'since contact) [s]', bounds=(0.0, 1000.0)),
    'contact_model.std_ratio': Param(1.03, 'an estimate whose standard deviation exceeds this '
                                     'times the lowest one seen since the approach began (the '
                                     'joints sliding) does not update the surface height',
                                     bounds=(1.0, 1000.0)),
    'contact_model.std_topic': Param('/ssarm_estimator/wrench_std', 'WrenchStamped of the '
                                     'estimate\'s standard deviations (the estimator\'s '
                                     '~/wrench_std); empty: none, every estimate is taken as '
                                     'well determined', True),
    'contact_model.stiffness_prior': Param(0.0, 'std of the prior on the surface stiffness '
                                           'fitted at contact, relative to table.stiffness '
                                           '(0: k = table.stiffness, not fitted)',
                                           bounds=(0.0, 1000.0)),
    'contact_model.stiffness_range': Param(20.0, 'the fitted surface stiffness is kept within '
                                           '[table.stiffness / this, table.stiffness]',
                                           bounds=(1.0, 1000000.0)),
    'contact_model.delay': Param(10, 'lag of the force estimate behind the encoders that the '
                                 'surface identification lines up [samples]', bounds=(0, 200)),
    'approach.height': Param(0.03, 'height above the table where the approach starts [m]'),
    'approach.speed': Param(0.02, 'descent speed while searching for contact [m/s]'),
    'approach.search_speed': Param(0.01, 'descent speed after the tare pause, until contact '
                                   '[m/s]'),
    'approach.max_depth': Param(0.02, 'depth below table.height at which the search gives up '
                                '[m]'),
    'approach.contact_margin': Param(0.01, 'height above table.height above which a force is '
                                     'not taken for contact (max_force still applies) [m]'),
    'approach.max_lead': Param(0.06, 'the descent\'s command leads the tool (encoders, less '
                               'its offset at the start of the approach) by at most this many '
                               'seconds of the descent speed: a starved or late controller, or a '
                               'slow servo, slows the search instead of pressing on (0: no '
                               'limit) [s]', bounds=(0.0, 10.0)),
    'approach.contact_after_tare': Param(True, 'with feedback estimated, take no force for '
                                         'contact before the tare (the estimate is re-zeroed '
                                         'near the surface first; a table higher than '
                                         'tare.height above its nominal height then trips '
                                         'max_force instead)'),
    'tare.height': Param(0.005, 'height above table.height where the approach pauses to '
                         're-zero the force estimate (0: no pause) [m]'),
    'tare.settle_time': Param(0.0, 'time still at the pause before the re-zeroing is '
                              'requested (the arm settles) [s]'),
    'tare.duration': Param(0.2, 'length of the pause after the request [s]'),
    'tare.estimated_duration': Param(2.0, 'length of the still pause after the request with '
                                     'feedback estimated (0: tare.duration): at least twice '
                                     'the estimator\'s tare_request_duration, so a late '
                                     'request still tares on the pause [s]'),
    'tare.moving': Param(False, 'take the tare while descending at approach.search_speed '
                         'instead of in a still pause (joints with friction: a stopped joint '
                         'holds any friction torque, which a tare would keep as an offset once '
                         'it moves again); no contact is taken for tare.duration after the '
                         'request'),
    'tare.sticking_ratio': Param(1.5, 'with the estimate\'s std reported (contact model): '
                                 'take the tare moving when the std at rest after the move to '
                                 'the start exceeds this times its lowest during the move '
                                 '(joints held by friction); 0: never, tare.moving decides',
                                 bounds=(0.0, 1000.0)),
    'tare.service': Param('/ssarm_estimator/tare', 'std_srvs/Trigger called at the pause '
                          '(the estimator\'s tare; empty: none)', True),
    'move.velocity_scale': Param(0.25, 'joint-space move to the start: fraction of the joint '
                                 'velocity limits'),
    'wipe.start': Param([0.45, -0.1], 'start point (x, y) of the wiping line [m]'),
    'wipe.end': Param([0.45, 0.1], 'end point (x, y) of the wiping line [m]'),
    'wipe.speed': Param(0.05, 'wiping speed along the line [m/s]'),
    'wipe.acceleration': Param(0.25, 'acceleration at the ends of each stroke [m/s^2]'),
    'wipe.strokes': Param(2, 'number of strokes (start->end counts one, end->start another)',
                          bounds=(1, 1000)),
    'wipe.settle_time': Param(0.5, 'time in contact before the first stroke [s]'),
    'wipe.slide_velocity': Param(0.02, 'with feedback estimated: warn if the normal-force '
                                 'joints (dither.force_share) move slower than this at '
                                 'wipe.speed along much of the wiping line (joints with '
                                 'friction stick there, the force is then not observable; a '
                                 'Stribeck velocity; 0: no check) [rad/s]',
                                 bounds=(0.0, 100.0)),
    'dither.amplitude': Param(0.0, 'largest amplitude of a tangential scrub superposed on the '
                              'tool target from the approach to the end of the wipe, along '
                              'the in-plane direction that moves the normal-force joints the '
                              'most (keeps joints with friction sliding; 0: off) [m]',
                              bounds=(0.0, 0.05)),
    'dither.frequency': Param(5.0, 'frequency of the scrub [Hz]', bounds=(0.01, 100.0)),
    'dither.joint_velocity': Param(0.0, 'peak rate the scrub aims for on the slowest '
                                   'normal-force joint (a few times the Stribeck velocity); '
                                   'the amplitude is sized for it, at most dither.amplitude '
                                   '(0: dither.amplitude always) [rad/s]',
                                   bounds=(0.0, 100.0)),
    'dither.direction': Param([0.0, 0.0, 0.0], 'fixed scrub direction in base_link, projected '
                              'into the table plane; [0, 0, 0]: from the Jacobian'),
    'dither.ramp_time': Param(0.4, 'fade-in and fade-out time of the scrub [s]',
                              bounds=(0.0, 100.0)),
    'dither.force_share': Param(0.3, 'joints whose torque per newton along the normal is at '
                                'least this share of the largest are the normal-force joints '
                                'the scrub direction is chosen for', bounds=(0.0, 1.0)),
    'lift.height': Param(0.05, 'height above the table after lift-off [m]'),
    'lift.speed': Param(0.05, 'lift-off speed [m/s]'),
    'retract.distance': Param(0.05, 'retreat along the normal after an over-force [m]'),
    'retract.speed': Param(0.05, 'retreat speed after an over-force [m/s]'),
    'admittance.mass': Param(AdmittanceGains.mass, 'admittance mass M_d [kg]'),
    'admittance.damping': Param(150.0, 'admittance damping B_d [N s/m] (with the lead of '
                                'admittance.rate_gain; 300 without it)'),
    'admittance.estimated_damping': Param(1500.0, 'admittance damping with feedback estimated '
                                          '[N s/m]: a slower force loop passes less of the '
                                          'estimate\'s noise (0: admittance.damping)',
                                          bounds=(0.0, 1000000.0)),
    'admittance.stiffness': Param(AdmittanceGains.stiffness, 'admittance stiffness K_d [N/m]'),
    'admittance.integral_gain': Param(AdmittanceGains.integral_gain,
                                      'integral gain K_i [1/s] of the force error'),
    'admittance.max_offset': Param(AdmittanceGains.max_offset,
                                   'largest admittance offset along the normal [m]'),
    'admittance.rate_gain': Param(1.3e-6, 'phase lead: the height command gets this times the '
                                  'rate of the measured normal force [m s/N] (damps what rings '
                                  'above the force loop\'s crossover; 0: off; checked with the '
                                  'servo model, table.stiffness and table.damping)',
                                  bounds=(0.0, 0.001)),
    'admittance.estimated_rate_gain': Param(0.0, 'admittance.rate_gain with feedback estimated '
                                            '(the rate of an estimate is mostly its noise; '
                                            '0: off) [m s/N]', bounds=(0.0, 0.001)),
    'admittance.rate_time_constant': Param(0.0, 'first-order low-pass of that force rate, for '
                                           'a noisy sensor (0: the plain difference) [s]',
                                           bounds=(0.0, 1.0)),
    'tracking.gain': Param(TrackingCorrection.gain, 'gain of the servo\'s measured tracking '
                           'error along the normal added to the command while the force law '
                           'runs (0: off; moves a sticking joint\'s setpoint across its '
                           'stiction band)', bounds=(0.0, 5.0)),
    'tracking.time_constant': Param(TrackingCorrection.time_constant, 'high-pass time constant '
                                    'of that tracking error: steadier offsets are left alone '
                                    '[s]', bounds=(0.01, 100.0)),
    'tracking.integral_time': Param(TrackingCorrection.integral_time, 'from the first stroke '
                                    'on, add the integral of the tracking error\'s change '
                                    'divided by this, so the tool follows the force law\'s '
                                    'height while the servo\'s offset drifts along the stroke '
                                    '(0: off) [s]', bounds=(0.0, 100.0)),
    'tracking.estimated_integral_time': Param(0.1, 'tracking.integral_time with feedback '
                                              'estimated (0: tracking.integral_time): its slow '
                                              'law follows a drifting offset with a force '
                                              'error of its damping x the drift rate [s]',
                                              bounds=(0.0, 100.0)),
    'inner_loop.natural_frequency': Param(InnerLoop.natural_frequency,
                                          'servo bandwidth assumed by the gain check [rad/s]'),
    'inner_loop.damping_ratio': Param(InnerLoop.damping_ratio,
                                      'servo damping ratio assumed by the gain check'),
    'inner_loop.delay': Param(InnerLoop.delay, 'force feedback delay assumed by the gain '
                              'check [samples]', bounds=(0, 200)),
    'ik.damping': Param(IkConfig.damping, 'largest DLS damping near singularities [m]'),
    'ik.nullspace_gain': Param(IkConfig.nullspace_gain, 'gain of the null-space task'),
    'ik.orientation_weight': Param(IkConfig.orientation_weight,
                                   'null-space weight of keeping the tool pointing down'),
    'ik.rest_weight': Param(IkConfig.rest_weight, 'null-space weight of the rest pose'),
    'ik.rest_pose': Param([0.0, 0.0, -1.2, -1.9], 'rest pose of the null-space task [rad]'),
    'ik.limit_margin': Param(IkConfig.limit_margin, 'distance kept from joint limits [rad]'),
    'ik.max_iterations': Param(1, 'DLS iterations per control cycle', bounds=(1, 50)),
    'workspace.min': Param([0.1, -0.5, -0.05], 'lower corner of the allowed tool box [m]'),
    'workspace.max': Param([0.8, 0.5, 0.7], 'upper corner of the allowed tool box [m]'),
    'max_cartesian_step': Param(0.0005, 'largest change of the tool target per cycle [m]'),
    'max_joint_velocity_scale': Param(0.5, 'largest joint command step per cycle, as a '
                                      'fraction of velocity limit x control_period'),
}


def field_name(param: str) -> str:
    """Return the ImpedanceConfig field of a parameter name (`a.b` -> `a_b`)."""
    return param.replace('.', '_')


def _to_field(value: Any) -> Any:
    return tuple(float(v) for v in value) if isinstance(value, list | tuple) else value


@dataclass(frozen=True)
class ImpedanceConfig:
    """All controller parameters (fields named after the ROS parameters, dots as underscores)."""

    feedback: str = PARAMS['feedback'].default
    mode: str = PARAMS['mode'].default
    urdf_path: str = PARAMS['urdf_path'].default
    base_link: str = PARAMS['base_link'].default
    tip_link: str = PARAMS['tip_link'].default
    control_period: float = PARAMS['control_period'].default
    autostart: bool = PARAMS['autostart'].default
    desired_force: float = PARAMS['desired_force'].default
    desired_force_rate: float = PARAMS['desired_force_rate'].default
    contact_threshold: float = PARAMS['contact_threshold'].default
    contact_debounce: int = PARAMS['contact_debounce'].default
    estimated_contact_debounce: int = PARAMS['estimated_contact_debounce'].default
    max_force: float = PARAMS['max_force'].default
    watchdog_timeout: float = PARAMS['watchdog_timeout'].default
    wrench_wait_timeout: float = PARAMS['wrench_wait_timeout'].default
    table_height: float = PARAMS['table.height'].default
    table_stiffness: float = PARAMS['table.stiffness'].default
    table_damping: float = PARAMS['table.damping'].default
    contact_model_enabled: bool = PARAMS['contact_model.enabled'].default
    contact_model_time_constant: float = PARAMS['contact_model.time_constant'].default
    contact_model_std_ratio: float = PARAMS['contact_model.std_ratio'].default
    contact_model_delay: int = PARAMS['contact_model.delay'].default
    contact_model_stiffness_prior: float = PARAMS['contact_model.stiffness_prior'].default
    contact_model_stiffness_range: float = PARAMS['contact_model.stiffness_range'].default
    contact_model_std_topic: str = PARAMS['contact_model.std_topic'].default
    approach_height: float = PARAMS['approach.height'].default
    approach_speed: float = PARAMS['approach.speed'].default
    approach_search_speed: float = PARAMS['approach.search_speed'].default
    approach_max_depth: float = PARAMS['approach.max_depth'].default
    approach_contact_margin: float = PARAMS['approach.contact_margin'].default
    approach_max_lead: float = PARAMS['approach.max_lead'].default
    approach_contact_after_tare: bool = PARAMS['approach.contact_after_tare'].default
    tare_height: float = PARAMS['tare.height'].default
    tare_settle_time: float = PARAMS['tare.settle_time'].default
    tare_duration: float = PARAMS['tare.duration'].default
    tare_estimated_duration: float = PARAMS['tare.estimated_duration'].default
    tare_moving: bool = PARAMS['tare.moving'].default
    tare_sticking_ratio: float = PARAMS['tare.sticking_ratio'].default
    tare_service: str = PARAMS['tare.service'].default
    move_velocity_scale: float = PARAMS['move.velocity_scale'].default
    wipe_start: tuple[float, ...] = tuple(PARAMS['wipe.start'].default)
    wipe_end: tuple[float, ...] = tuple(PARAMS['wipe.end'].default)
    wipe_speed: float = PARAMS['wipe.speed'].default
    wipe_acceleration: float = PARAMS['wipe.acceleration'].default
    wipe_strokes: int = PARAMS['wipe.strokes'].default
    wipe_settle_time: float = PARAMS['wipe.settle_time'].default
    wipe_slide_velocity: float = PARAMS['wipe.slide_velocity'].default
    dither_amplitude: float = PARAMS['dither.amplitude'].default
    dither_frequency: float = PARAMS['dither.frequency'].default
    dither_joint_velocity: float = PARAMS['dither.joint_velocity'].default
    dither_direction: tuple[float, ...] = tuple(PARAMS['dither.direction'].default)
    dither_ramp_time: float = PARAMS['dither.ramp_time'].default
    dither_force_share: float = PARAMS['dither.force_share'].default
    lift_height: float = PARAMS['lift.height'].default
    lift_speed: float = PARAMS['lift.speed'].default
    retract_distance: float = PARAMS['retract.distance'].default
    retract_speed: float = PARAMS['retract.speed'].default
    admittance_mass: float = PARAMS['admittance.mass'].default
    admittance_damping: float = PARAMS['admittance.damping'].default
    admittance_estimated_damping: float = PARAMS['admittance.estimated_damping'].default
    admittance_stiffness: float = PARAMS['admittance.stiffness'].default
    admittance_integral_gain: float = PARAMS['admittance.integral_gain'].default
    admittance_max_offset: float = PARAMS['admittance.max_offset'].default
    admittance_rate_gain: float = PARAMS['admittance.rate_gain'].default
    admittance_estimated_rate_gain: float = PARAMS['admittance.estimated_rate_gain'].default
    admittance_rate_time_constant: float = PARAMS['admittance.rate_time_constant'].default
    tracking_gain: float = PARAMS['tracking.gain'].default
    tracking_time_constant: float = PARAMS['tracking.time_constant'].default
    tracking_integral_time: float = PARAMS['tracking.integral_time'].default
    tracking_estimated_integral_time: float = PARAMS['tracking.estimated_integral_time'].default
    inner_loop_natural_frequency: float = PARAMS['inner_loop.natural_frequency'].default
    inner_loop_damping_ratio: float = PARAMS['inner_loop.damping_ratio'].default
    inner_loop_delay: int = PARAMS['inner_loop.delay'].default
    ik_damping: float = PARAMS['ik.damping'].default
    ik_nullspace_gain: float = PARAMS['ik.nullspace_gain'].default
    ik_orientation_weight: float = PARAMS['ik.orientation_weight'].default
    ik_rest_weight: float = PARAMS['ik.rest_weight'].default
    ik_rest_pose: tuple[float, ...] = tuple(PARAMS['ik.rest_pose'].default)
    ik_limit_margin: float = PARAMS['ik.limit_margin'].default
    ik_max_iterations: int = PARAMS['ik.max_iterations'].default
    workspace_min: tuple[float, ...] = tuple(PARAMS['workspace.min'].default)
    workspace_max: tuple[float, ...] = tuple(PARAMS['workspace.max'].default)
    max_cartesian_step: float = PARAMS['max_cartesian_step'].default
    max_joint_velocity_scale: float = PARAMS['max_joint_velocity_scale'].default

    @classmethod
    def from_params(cls, params: dict[str, Any], base: ImpedanceConfig | None = None
                    ) -> ImpedanceConfig:
        """Build a config from ROS parameter names and values over `base` (unknown: error)."""
        changes = {}
        known = {f.name: f for f in fields(cls)}
        for name, value in params.items():
            key = field_name(name)
            if key not in known:
                raise ValueError(f'unknown impedance parameter {name!r}')
            default = getattr(base or cls, key) if base else known[key].default
            changes[key] = _coerce(name, value, default)
        return replace(base or cls(), **changes)

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: dict[str, Any] | None = None
                  ) -> ImpedanceConfig:
        """Read the `ssarm_impedance` (or `/**`) section of a ROS 2 params file."""
        merged = _flatten(read_node_params(path, 'ssarm_impedance'))
        merged.update(overrides or {})
        return cls.from_params(merged)

    @property
    def uses_contact_model(self) -> bool:
        """True if the force law feeds back the contact model (feedback estimated only)."""
        return self.feedback == 'estimated' and self.contact_model_enabled \
            and self.mode == 'admittance'

    def contact_model(self) -> ContactModelConfig:
        """Return the contact model's settings."""
        return ContactModelConfig(stiffness=self.table_stiffness, damping=self.table_damping,
                                  time_constant=self.contact_model_time_constant,
                                  std_ratio=self.contact_model_std_ratio,
                                  delay=self.contact_model_delay,
                                  stiffness_prior=self.contact_model_stiffness_prior,
                                  stiffness_range=self.contact_model_stiffness_range,
                                  fallback_ratio=max(self.tare_sticking_ratio,
                                                     self.contact_model_std_ratio))

    def _for_feedback(self, value: _Number, estimated: _Number) -> _Number:
        """`estimated` with feedback estimated if it is set (> 0), else `value`."""
        return estimated if self.feedback == 'estimated' and estimated > 0 else value

    @property
    def damping(self) -> float:
        """The admittance damping for this feedback source [N s/m].

        With the contact model the force fed back is the encoders' (no noise): the damping of
        a clean force, admittance.damping.
        """
        if self.uses_contact_model:
            return self.admittance_damping
        return self._for_feedback(self.admittance_damping, self.admittance_estimated_damping)

    @property
    def rate_gain(self) -> float:
        """The force-rate lead for this feedback source [m s/N] (estimated: its own, 0)."""
        if self.feedback == 'estimated':
            return self.admittance_estimated_rate_gain
        return self.admittance_rate_gain

    @property
    def pause_duration(self) -> float:
        """The still tare pause after the request for this feedback source [s]."""
        return self._for_feedback(self.tare_duration, self.tare_estimated_duration)

    @property
    def debounce(self) -> int:
        """The contact debounce for this feedback source [samples]."""
        return self._for_feedback(self.contact_debounce, self.estimated_contact_debounce)

    def gains(self) -> AdmittanceGains:
        """Return the admittance gains (the damping of this feedback source)."""
        return AdmittanceGains(mass=self.admittance_mass, damping=self.damping,
                               stiffness=self.admittance_stiffness,
                               integral_gain=self.admittance_integral_gain,
                               max_offset=self.admittance_max_offset,
                               rate_gain=self.rate_gain,
                               rate_time_constant=self.admittance_rate_time_constant)

    def tracking(self) -> TrackingCorrection:
        """Return the tracking correction along the normal (the integral of this feedback)."""
        return TrackingCorrection(gain=self.tracking_gain,
                                  time_constant=self.tracking_time_constant,
                                  integral_time=self._for_feedback(
                                      self.tracking_integral_time,
                                      self.tracking_estimated_integral_time))

    def inner_loop(self) -> InnerLoop:
        """Return the inner-loop model of the gain check."""
        return InnerLoop(natural_frequency=self.inner_loop_natural_frequency,
                         damping_ratio=self.inner_loop_damping_ratio,
                         delay=self.inner_loop_delay)

    def ik(self) -> IkConfig:
        """Return the IK tuning."""
        return IkConfig(damping=self.ik_damping, nullspace_gain=self.ik_nullspace_gain,
                        orientation_weight=self.ik_orientation_weight,
                        rest_weight=self.ik_rest_weight, rest_pose=self.ik_rest_pose,
                        limit_margin=self.ik_limit_margin, max_iterations=self.ik_max_iterations)

    def dither(self) -> DitherConfig:
        """Return the tangential scrub's settings (a zero direction: from the Jacobian)."""
        direction = self.dither_direction if any(self.dither_direction) else ()
        return DitherConfig(amplitude=self.dither_amplitude, frequency=self.dither_frequency,
                            joint_velocity=self.dither_joint_velocity, direction=direction,
                            ramp_time=self.dither_ramp_time,
                            force_share=self.dither_force_share)

    def effective_damping_ratio(self) -> float:
        """Damping ratio of the admittance against the nominal contact (for logs and docs)."""
        return damping_ratio(self.gains(), self.table_stiffness)


def _flatten(tree: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, f'{name}.'))
        else:
            out[name] = value
    return out


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Convert a parameter value to the type of the field's default, or raise ValueError."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f'parameter {name!r} expects true or false, got {value!r}')
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f'parameter {name!r} expects an integer, got {value!r}')
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f'parameter {name!r} expects a number, got {value!r}')
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f'parameter {name!r} expects a string, got {value!r}')
        return value
    if isinstance(default, tuple):
        if isinstance(value, str | bytes | dict | bool) or not hasattr(value, '__iter__'):
            raise ValueError(f'parameter {name!r} expects a list of numbers, got {value!r}')
        items = list(value)
        if any(isinstance(v, bool) or not isinstance(v, int | float) for v in items):
            raise ValueError(f'parameter {name!r} expects a list of numbers, got {value!r}')
        return _to_field(items)
    raise ValueError(f'parameter {name!r}: unsupported type')  # pragma: no cover


def validate(config: ImpedanceConfig, n_joints: int | None = None,
             joint_lower: np.ndarray | None = None,
             joint_upper: np.ndarray | None = None) -> list[str]:
    """Return every reason why config is unusable (empty list: accepted)."""
    c = config
    reasons: list[str] = []
    if c.feedback not in FEEDBACK_SOURCES:
        reasons.append(f'feedback must be one of {FEEDBACK_SOURCES}, got {c.feedback!r}')
    if c.mode not in MODES:
        reasons.append(f'mode must be one of {MODES}, got {c.mode!r}')
    for f in fields(c):
        value = getattr(c, f.name)
        items = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, float) and not math.isfinite(v) for v in items):
            reasons.append(f'{_param(f.name)} must be finite, got {value}')
    if reasons:
        return reasons
    positive = ('control_period', 'desired_force', 'desired_force_rate', 'contact_threshold',
                'max_force', 'watchdog_timeout', 'wrench_wait_timeout', 'table_stiffness',
                'approach_height', 'approach_speed', 'approach_search_speed',
                'approach_max_depth', 'approach_contact_margin', 'move_velocity_scale',
                'wipe_speed', 'wipe_acceleration', 'lift_height', 'lift_speed',
                'retract_distance', 'retract_speed', 'max_cartesian_step',
                'max_joint_velocity_scale')
    for key in positive:
        if getattr(c, key) <= 0.0:
            reasons.append(f'{_param(key)} must be > 0, got {getattr(c, key)}')
    for key in ('wipe_settle_time', 'tare_height', 'tare_duration', 'tare_estimated_duration',
                'tare_settle_time', 'admittance_rate_gain', 'admittance_estimated_rate_gain',
                'admittance_rate_time_constant', 'approach_max_lead'):
        if getattr(c, key) < 0.0:
            reasons.append(f'{_param(key)} must be >= 0, got {getattr(c, key)}')
    if c.tare_height >= c.approach_height:
        reasons.append('tare.height must be below approach.height')
    if c.approach_contact_margin <= c.tare_height:
        reasons.append('approach.contact_margin must be above tare.height (a contact during '
                       'the tare pause must count)')
    if c.contact_debounce < 1:
        reasons.append(f'contact_debounce must be >= 1, got {c.contact_debounce}')
    if c.wipe_strokes < 1:
        reasons.append(f'wipe.strokes must be >= 1, got {c.wipe_strokes}')
    if c.move_velocity_scale > 1.0 or c.max_joint_velocity_scale > 1.0:
        reasons.append('move.velocity_scale and max_joint_velocity_scale must be <= 1')
    if not c.contact_threshold < c.desired_force < c.max_force:
        reasons.append('need contact_threshold < desired_force < max_force, got '
                       f'{c.contact_threshold} / {c.desired_force} / {c.max_force}')
    reasons += validate_dither(c)
    for key in ('wipe_start', 'wipe_end'):
        if len(getattr(c, key)) != 2:
            reasons.append(f'{_param(key)} needs 2 values (x, y), got {list(getattr(c, key))}')
    for key in ('workspace_min', 'workspace_max'):
        if len(getattr(c, key)) != 3:
            reasons.append(f'{_param(key)} needs 3 values, got {list(getattr(c, key))}')
    if not reasons:
        lo, hi = np.array(c.workspace_min), np.array(c.workspace_max)
        if np.any(lo >= hi):
            reasons.append('workspace.min must be below workspace.max on every axis')
        for key in ('wipe_start', 'wipe_end'):
            point = np.array([*getattr(c, key), c.table_height])
            if np.any(point < lo) or np.any(point > hi):
                reasons.append(f'{_param(key)} on the table lies outside the workspace box')
        top = c.table_height + max(c.approach_height, c.lift_height)
        if top > hi[2] or c.table_height - c.approach_max_depth < lo[2]:
            reasons.append('the approach and lift heights leave the workspace box')
        if np.linalg.norm(np.subtract(c.wipe_end, c.wipe_start)) < 1e-3:
            reasons.append('wipe.start and wipe.end must be at least 1 mm apart')
    reasons += [f'admittance: {r}' for r in
                validate_gains(c.gains(), c.control_period, c.table_stiffness,
                               c.inner_loop(), c.tracking(), c.table_damping)]
    if c.ik_max_iterations < 1:
        reasons.append(f'ik.max_iterations must be >= 1, got {c.ik_max_iterations}')
    for key in ('ik_damping',):
        if getattr(c, key) <= 0.0:
            reasons.append(f'{_param(key)} must be > 0')
    for key in ('ik_nullspace_gain', 'ik_orientation_weight', 'ik_rest_weight',
                'ik_limit_margin'):
        if getattr(c, key) < 0.0:
            reasons.append(f'{_param(key)} must be >= 0')
    if n_joints is not None and c.ik_rest_pose:
        rest = np.array(c.ik_rest_pose)
        if rest.shape != (n_joints,):
            reasons.append(f'ik.rest_pose needs {n_joints} values, got {list(c.ik_rest_pose)}')
        elif joint_lower is not None and joint_upper is not None and \
                (np.any(rest < joint_lower) or np.any(rest > joint_upper)):
            reasons.append('ik.rest_pose lies outside the joint limits')
    return reasons


def validate_dither(c: ImpedanceConfig) -> list[str]:
    """Reasons why the dither (tangential scrub) settings are unusable."""
    reasons = []
    for key in ('dither_amplitude', 'dither_joint_velocity', 'dither_ramp_time',
                'wipe_slide_velocity'):
        if getattr(c, key) < 0.0:
            reasons.append(f'{_param(key)} must be >= 0, got {getattr(c, key)}')
    if c.dither_frequency <= 0.0:
        reasons.append(f'dither.frequency must be > 0, got {c.dither_frequency}')
    if not 0.0 <= c.dither_force_share <= 1.0:
        reasons.append(f'dither.force_share must be within [0, 1], got {c.dither_force_share}')
    if len(c.dither_direction) != 3:
        reasons.append(f'dither.direction needs 3 values, got {list(c.dither_direction)}')
    elif any(c.dither_direction):
        d = np.array(c.dither_direction)
        if np.linalg.norm(d - np.array([0.0, 0.0, 1.0]) * d[2]) < 1e-6 * np.linalg.norm(d):
            reasons.append('dither.direction must not be along the table normal')
    if c.dither_amplitude > 0.0 and 2.0 * math.pi * c.dither_frequency * c.dither_amplitude \
            > c.max_cartesian_step / c.control_period:
        reasons.append('dither.amplitude x 2 pi dither.frequency exceeds the tool speed limit '
                       'max_cartesian_step / control_period')
    return reasons


def _param(key: str) -> str:
    """Return the parameter name of a config field (inverse of field_name)."""
    for name in PARAMS:
        if field_name(name) == key:
            return name
    return key
