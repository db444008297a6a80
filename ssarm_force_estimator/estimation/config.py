"""Estimator configuration: one flat set of keys shared by the node's parameters and the tools."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
import math
from pathlib import Path
from typing import Any

import numpy as np

from ssarm_force_estimator.params_file import read_node_params

METHODS = ('sise', 'kalman', 'momentum_observer', 'paper')
COMPENSATIONS = ('none', 'gravity', 'full')
CALIBRATIONS = ('off', 'startup', 'manual', 'online')
CALIBRATION_TERMS = ('offset', 'gravity', 'inertia', 'viscous', 'coulomb', 'stribeck')
COMPONENTS = ('force', 'wrench')
WRENCH_NAMES = ('fx', 'fy', 'fz', 'tx', 'ty', 'tz')   # components: a subset, e.g. [fz]
FRAMES = ('base', 'tool')
NODE_NAME = 'ssarm_estimator'
STICK_SCALE = 2.0   # stick velocity / Coulomb velocity of the friction model (stick_velocity_of)


@dataclass(frozen=True)
class EstimatorConfig:
    """All settings of the estimator and its node; see config/estimator.yaml for the meaning.

    Vector settings (m_bar, r_w, r_v, disturbance_variance, velocity_variance) are per-joint
    diagonals; one value applies to every joint and an empty m_bar means "diagonal of the
    nominal M(q) at q = 0".
    """

    method: str = 'kalman'
    compensation: str = 'full'
    m_bar: tuple[float, ...] = ()
    r_w: tuple[float, ...] = (1e-6,)
    r_v: tuple[float, ...] = (2.5e-3,)
    cutoff: float = 40.0
    filter_order: int = 2
    force_rate: float = 3.0
    disturbance_variance: tuple[float, ...] = (0.075,)
    velocity_variance: tuple[float, ...] = (1e-6,)
    learn_velocity_noise: bool = True
    stiction_uncertainty: bool = True
    stiction_torque: tuple[float, ...] = ()
    stiction_memory: bool = False
    # rad/s: the velocity scale of sticking, the stiction band's weight exp(-(qd / v)^2)
    # (kalman, contact.py); 0: twice the friction model's Coulomb velocity (stick_velocity_of).
    stick_velocity: float = 0.0
    uncertain_force_std: float = 1.0
    # kalman: a step of the wrench (contact made or broken) detected from the innovation.
    jump_detection: bool = True
    jump_false_alarm: float = 1e-5
    jump_confirm_false_alarm: float = 1e-3
    jump_force_std: float = 5.0
    jump_consistency_time: float = 0.2
    transient_uncertainty: float = 0.2
    transient_time: float = 0.01
    components: tuple[str, ...] = ('force',)
    singular_threshold: float = 0.05
    tare_duration: float = 0.1
    tare_request_duration: float = 0.0   # a requested tare's window [s]; 0: tare_duration
    calibration: str = 'manual'
    calibration_duration: float = 0.0
    calibration_terms: tuple[str, ...] = CALIBRATION_TERMS
    calibration_ridge: float = 1e-4
    coulomb_velocity: float = 0.01
    stribeck_velocity: float = 0.05
    # Candidate friction shape velocities (rad/s) a free-motion calibration chooses
    # coulomb_velocity / stribeck_velocity from (held-out residual); empty: keep the configured.
    calibration_friction_velocities: tuple[float, ...] = (0.0025, 0.005, 0.01, 0.02, 0.05)
    calibrating: bool = False
    # calibration: online (estimation/online_calibration.py): the window of stamp time fitted,
    # the refit period, and how long before / after a detected contact only the equations in
    # the null space of J^T are used.
    online_calibration_window: float = 20.0
    online_calibration_period: float = 1.0
    online_calibration_guard: float = 0.2
    # A stamp step above max_gap restarts the filters. Below it they step over lost samples,
    # which after 0.1-1 s gaps measured 0.2-1.0 N where a restart gave 2-10 N for a few samples
    # (docs/ros.md, "Two hosts").
    max_gap: float = 1.0
    # Contact detection (estimation/contact.py, docs/ros.md): hysteresis on |F| and on each
    # external joint torque; empty contact_torque_threshold: contact_noise_multiple x the
    # residual noise std the noise settings predict (plus the stiction band of a slow joint).
    contact_force_threshold: float = 5.0
    contact_torque_threshold: tuple[float, ...] = ()
    contact_noise_multiple: float = 8.0
    contact_release: float = 0.5
    contact_min_duration: float = 0.0
    # Relative inertia error of the model (contact.py): a joint's threshold grows by this x the
    # bound of its inertial torque error; 0: off.
    contact_inertia_error: float = 0.02
    # A CUSUM per joint on the residual with its low-pass undone, whitened by the noise
    # settings (contact.py); its height puts false alarms this many seconds apart.
    contact_cusum: bool = True
    contact_false_alarm_period: float = 3600.0
    # A saved calibration (ssarm_calibrate, ~/save_calibration; estimation/calibration_file.py):
    # theta of calibration_terms, the tare, and the chain it belongs to.
    calibration_file: str = ''          # node: loaded at start, written by ~/save_calibration
    calibration_theta: tuple[float, ...] = ()
    calibration_tare: tuple[float, ...] = ()
    calibration_joints: tuple[str, ...] = ()
    calibration_model: str = ''         # fingerprint of the nominal chain (calibration_file)
    learn_disturbance_noise: bool = True
    # Node-level settings (same flat namespace as the ROS parameters).
    urdf: str = ''
    robot_description: str = ''            # URDF XML; the arm's source order: docs/ros.md
    robot_description_timeout: float = 5.0  # s waited for /robot_description (0: none)
    base_link: str = 'base_link'
    tip_link: str = 'tool0'
    frame: str = 'base'
    reliable: bool = False
    input_topic: str = '/joint_states'
    output_topic: str = '/estimated_wrench'

    def __post_init__(self) -> None:
        """Reject any value the estimator cannot use, with the reason."""
        _one_of('method', self.method, METHODS)
        _one_of('compensation', self.compensation, COMPENSATIONS)
        _one_of('calibration', self.calibration, CALIBRATIONS)
        if isinstance(self.components, str):   # EstimatorConfig(components='force')
            object.__setattr__(self, 'components', (self.components,))
        component_indices(self.components)   # raises with the reason
        if not all(math.isfinite(v) and v >= 0.0 for v in self.stiction_torque):
            raise ValueError(f'stiction_torque must be non-negative finite numbers (N m per '
                             f'joint; empty: from the calibration), got '
                             f'{list(self.stiction_torque)}')
        if not all(math.isfinite(v) and v > 0.0 for v in self.calibration_friction_velocities):
            raise ValueError(f'calibration_friction_velocities must be positive finite numbers '
                             f'(rad/s; empty: keep coulomb_velocity / stribeck_velocity), got '
                             f'{list(self.calibration_friction_velocities)}')
        if not (math.isfinite(self.stick_velocity) and self.stick_velocity >= 0.0):
            raise ValueError(f'stick_velocity must be a non-negative finite number (rad/s; 0: '
                             f'from the friction model), got {self.stick_velocity}')
        _one_of('frame', self.frame, FRAMES)
        if not (math.isfinite(self.jump_false_alarm) and 0.0 < self.jump_false_alarm < 1.0):
            raise ValueError(f'jump_false_alarm must be a probability in (0, 1) (per sample), '
                             f'got {self.jump_false_alarm}')
        if not (math.isfinite(self.jump_confirm_false_alarm)
                and 0.0 < self.jump_confirm_false_alarm < 0.5):
            raise ValueError(f'jump_confirm_false_alarm must be a probability in (0, 0.5) (per '
                             f'detected jump), got {self.jump_confirm_false_alarm}')
        if not (math.isfinite(self.transient_uncertainty) and self.transient_uncertainty >= 0.0):
            raise ValueError(f'transient_uncertainty must be a non-negative finite number (0: '
                             f'off), got {self.transient_uncertainty}')
        for name in ('m_bar', 'r_w', 'r_v', 'disturbance_variance', 'velocity_variance'):
            values = getattr(self, name)
            if not all(math.isfinite(v) and v > 0.0 for v in values):
                raise ValueError(f'{name} must be positive finite numbers (a positive-definite '
                                 f'diagonal), got {list(values)}')
            if name != 'm_bar' and not values:
                raise ValueError(f'{name} needs at least one value')
        for name in ('cutoff', 'singular_threshold', 'max_gap', 'coulomb_velocity', 'force_rate',
                     'stribeck_velocity', 'uncertain_force_std', 'jump_force_std',
                     'jump_consistency_time', 'transient_time'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a positive finite number, got {value}')
        for name in ('contact_force_threshold', 'contact_noise_multiple',
                     'contact_false_alarm_period'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a positive number, got {value}: a contact '
                                 f'threshold of zero or less would report contact always')
        if not all(math.isfinite(v) and v > 0.0 for v in self.contact_torque_threshold):
            raise ValueError(f'contact_torque_threshold must be positive numbers (N m, 1 or n '
                             f'values; empty: from the noise settings), got '
                             f'{list(self.contact_torque_threshold)}: a threshold of zero or '
                             f'less would report contact always')
        if not (math.isfinite(self.contact_inertia_error) and self.contact_inertia_error >= 0.0):
            raise ValueError(f'contact_inertia_error must be >= 0 (a relative inertia error; 0: '
                             f'off), got {self.contact_inertia_error}')
        if not 0.0 < self.contact_release <= 1.0:
            raise ValueError(f'contact_release must be in (0, 1] (the fraction of a threshold '
                             f'below which a contact ends), got {self.contact_release}')
        if not (math.isfinite(self.contact_min_duration) and self.contact_min_duration >= 0.0):
            raise ValueError(f'contact_min_duration must be >= 0 s, got '
                             f'{self.contact_min_duration}')
        if self.filter_order not in (1, 2):
            raise ValueError(f'filter_order must be 1 or 2, got {self.filter_order}')
        for name in ('online_calibration_window', 'online_calibration_period'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a positive finite number of seconds, got '
                                 f'{value}')
        for name in ('tare_duration', 'tare_request_duration', 'calibration_duration',
                     'calibration_ridge',
                     'online_calibration_guard', 'robot_description_timeout'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be a non-negative finite number, got {value}')
        unknown = [t for t in self.calibration_terms if t not in CALIBRATION_TERMS]
        if unknown:
            raise ValueError(f'calibration_terms: unknown {unknown}, '
                             f'known {list(CALIBRATION_TERMS)}')
        values = self.calibration_theta + self.calibration_tare
        if not all(math.isfinite(v) for v in values):
            raise ValueError('calibration_theta and calibration_tare must be finite numbers')
        if self.calibration_theta and not (self.calibration_joints and self.calibration_model
                                           and self.calibration_tare):
            raise ValueError('calibration_theta needs calibration_tare, calibration_joints and '
                             'calibration_model (a file written by ssarm_calibrate)')
        for name in ('base_link', 'tip_link', 'input_topic', 'output_topic'):
            if not getattr(self, name):
                raise ValueError(f'{name} must not be empty')

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """Return the flat parameter names."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EstimatorConfig:
        """Build a config from flat keys; an unknown key or a bad value raises ValueError."""
        known = set(cls.parameter_names())
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f'unknown estimator parameter(s) {unknown}; known: {sorted(known)}')
        defaults = cls()
        values: dict[str, Any] = {}
        for key, value in data.items():
            values[key] = _coerce(key, value, getattr(defaults, key))
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: Mapping[str, Any] | None = None
                  ) -> EstimatorConfig:
        """Read a ROS 2 params file (`ssarm_estimator:` or `/**:` with `ros__parameters`)."""
        params = read_node_params(path, NODE_NAME)
        params.update(overrides or {})
        return cls.from_dict(params)

    def to_dict(self) -> dict[str, Any]:
        """Return the flat keys and values (lists for vectors), as ROS parameters take them."""
        out = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    def replace(self, **changes: Any) -> EstimatorConfig:
        """Return a copy with some keys changed (validated like from_dict)."""
        data = self.to_dict()
        data.update(changes)
        return EstimatorConfig.from_dict(data)


def stick_velocity_of(config: EstimatorConfig, coulomb_velocity: float) -> float:
    """The velocity scale of sticking, rad/s: `stick_velocity`, or if 0 derived (docs 2c).

    Derived: STICK_SCALE x the Coulomb velocity v_c of the calibrated friction model, the
    width of its smooth sign tanh(qd / v_c). Beyond 2 v_c (tanh 2 = 0.96) the model has
    committed to the sliding direction and its Coulomb + Stribeck curve is the friction of a
    sliding joint, however slow (the Stribeck velocity is a sliding joint's scale, not a stuck
    one's); below it the model interpolates the sign and the joint may stick: its friction is
    then anything within the band.
    """
    if config.stick_velocity > 0.0:
        return float(config.stick_velocity)
    return STICK_SCALE * float(coulomb_velocity)


def joint_vector(values: tuple[float, ...], n: int, name: str) -> np.ndarray:
    """Expand a per-joint setting (one value, or n values) to an array of n."""
    if len(values) == 1:
        return np.full(n, float(values[0]))
    if len(values) != n:
        raise ValueError(f'{name} needs 1 or {n} values (one per joint), got {len(values)}')
    return np.asarray(values, dtype=float)


def component_indices(components: tuple[str, ...]) -> tuple[int, ...]:
    """Return the wrench indices (ascending) of `components`, or ValueError why not.

    [force] = fx, fy, fz; [wrench] = all six; or any subset of the names fx fy fz tx ty tz
    (e.g. [fz] for a contact of known normal: fewer unknowns, more redundancy).
    """
    names = tuple(components)
    if names == ('force',):
        return (0, 1, 2)
    if names == ('wrench',):
        return (0, 1, 2, 3, 4, 5)
    unknown = [c for c in names if c not in WRENCH_NAMES]
    if unknown or not names or len(set(names)) != len(names):
        raise ValueError(f'components must be [force], [wrench] or distinct names of '
                         f'{list(WRENCH_NAMES)}, got {list(names)}')
    return tuple(sorted(WRENCH_NAMES.index(c) for c in names))


def _one_of(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f'{name} must be one of {list(allowed)}, got {value!r}')


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Convert a YAML/ROS value to the type of the default, or raise ValueError."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f'{key} must be true or false, got {value!r}')
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f'{key} must be an integer, got {value!r}')
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f'{key} must be a number, got {value!r}')
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f'{key} must be a string, got {value!r}')
        return value
    if isinstance(default, tuple):
        items = list(value) if isinstance(value, list | tuple) else [value]
        if key == 'calibration_joints':
            if not all(isinstance(v, str) for v in items):
                raise ValueError(f'{key} must be a list of strings, got {value!r}')
            return tuple(items)
        if key in ('calibration_terms', 'components'):
            if not all(isinstance(v, str) for v in items):
                raise ValueError(f'{key} must be a list of strings, got {value!r}')
            return tuple(items)
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
            raise ValueError(f'{key} must be a list of numbers, got {value!r}')
        return tuple(float(v) for v in items)
    raise ValueError(f'{key}: unsupported value {value!r}')  # pragma: no cover
