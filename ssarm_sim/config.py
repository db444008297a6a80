"""Simulator configuration: the flat parameter set shared by the core, the node and YAML files."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
import math
from pathlib import Path
from typing import Any

from ssarm_force_estimator.params_file import read_node_params

N_JOINTS = 4

# Parameters of the ROS node that are not simulator physics. SimConfig accepts and ignores them,
# so one params file (config/sim.yaml) serves both the node and SimConfig.from_yaml.
NODE_ONLY_KEYS = frozenset({
    'use_sim_time', 'real_time_factor', 'lockstep', 'lockstep_timeout', 'qos_depth',
    'qos_reliable', 'frame_id', 'clock_decimation', 'timer_period', 'max_batch_steps',
    'warn_period', 'wait_for_subscribers', 'wait_for_commands',
})

# Keys holding one value per joint; a scalar given to from_dict is broadcast to all joints.
PER_JOINT_KEYS = frozenset({
    'kp', 'kd', 'jts_noise_std', 'jts_bias', 'true_mass_scale', 'true_inertia_scale',
    'disturbance_std', 'lugre_sigma0', 'lugre_sigma1', 'lugre_viscous', 'lugre_coulomb',
    'lugre_stiction', 'lugre_stribeck_velocity', 'backlash_alpha', 'shaft_stiffness',
    'shaft_damping', 'motor_inertia',
})

# Keys holding a fixed number of values (not per joint).
VECTOR_KEYS = {
    'true_com_shift': 3 * N_JOINTS, 'table_position': 3, 'table_rpy': 3, 'table_size': 3,
}

# One-line description of every key, used for the ROS ParameterDescriptors and in the docs.
DESCRIPTIONS: dict[str, str] = {
    'urdf_path': 'nominal URDF of the arm; empty = config/ssarm3.urdf',
    'dt': 'physics and servo step, s',
    'gravity': 'gravitational acceleration along -z, m/s^2',
    'gui': 'open the PyBullet viewer (needs a display)',
    'seed': 'seed of the random generator of all noise and disturbances',
    'scenario': 'paper, static, wiping, free, or the path of a scenario YAML file',
    'force_scale': 'factor on the scripted external force profile',
    'kp': 'joint servo stiffness per joint, N m/rad (motor side when backlash is on)',
    'kd': 'joint servo damping per joint, N m s/rad',
    'gravity_feedforward': 'servo adds the NOMINAL model gravity torque (the robot knows only it)',
    'encoder_resolution': 'encoder position quantum, rad (0 = none)',
    'encoder_noise_std': 'Gaussian noise on the measured position, rad',
    'velocity_noise_std': 'Gaussian noise on the measured velocity, rad/s',
    'jts_noise_std': 'Gaussian noise of each joint torque sensor, N m',
    'jts_bias': 'constant offset of each joint torque sensor, N m',
    'jts_resolution': 'joint torque sensor quantum, N m (0 = none)',
    'true_mass_scale': 'true mass / nominal mass of link_1..link_4',
    'true_inertia_scale': 'true rotational inertia / nominal of link_1..link_4',
    'true_com_shift': 'true minus nominal centre of mass of link_1..link_4, 3 values each, m',
    'disturbance_std': 'std of the Gaussian disturbance torque on each joint (link side), N m',
    'disturbance_correlation_time': 'correlation time of the Gaussian disturbance, s (0 = white)',
    'friction': 'LuGre joint friction on (link side of the torque sensor)',
    'lugre_sigma0': 'LuGre bristle stiffness per joint, N m/rad',
    'lugre_sigma1': 'LuGre bristle damping per joint, N m s/rad',
    'lugre_viscous': 'LuGre viscous coefficient sigma2 per joint, N m s/rad',
    'lugre_coulomb': 'Coulomb friction torque per joint, N m',
    'lugre_stiction': 'static (break-away) friction torque per joint, N m',
    'lugre_stribeck_velocity': 'Stribeck velocity per joint, rad/s',
    'backlash': 'backlash dead-zone shaft between a motor inertia and each link on',
    'backlash_alpha': 'half width of the dead band per joint, rad',
    'shaft_stiffness': 'shaft stiffness k_s per joint outside the dead band, N m/rad',
    'shaft_damping': 'shaft damping per joint outside the dead band, N m s/rad',
    'motor_inertia': 'motor-side inertia per joint (reflected through the gear), kg m^2',
    'table_position': 'centre of the table box in base_link, m',
    'table_rpy': 'orientation of the table box (roll, pitch, yaw), rad',
    'table_size': 'size of the table box (x, y, z), m',
    'table_stiffness': 'table contact stiffness k_e (eq. 40), N/m',
    'table_damping': 'table contact damping, N s/m',
    'table_friction': 'Coulomb friction coefficient between tool and table',
    'table_friction_velocity': 'sliding speed below which friction is regularised, m/s',
}


def _joints(*values: float) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class SimConfig:
    """All physics, sensor, servo and environment parameters of the simulator (flat keys)."""

    urdf_path: str = ''
    dt: float = 0.001
    gravity: float = 9.81
    gui: bool = False
    seed: int = 0
    scenario: str = 'paper'
    force_scale: float = 1.0
    # Joint servo (natural frequency ~60 rad/s on the nominal diagonal inertia, damping ~0.9).
    kp: tuple[float, ...] = _joints(3600.0, 1800.0, 3200.0, 650.0)
    kd: tuple[float, ...] = _joints(110.0, 55.0, 100.0, 20.0)
    gravity_feedforward: bool = True
    # Encoders (20-bit absolute) and joint torque sensors.
    encoder_resolution: float = 2.0 * math.pi / 2**20
    encoder_noise_std: float = 0.0
    velocity_noise_std: float = 0.001
    jts_noise_std: tuple[float, ...] = _joints(0.05, 0.05, 0.05, 0.05)
    jts_bias: tuple[float, ...] = _joints(0.0, 0.0, 0.0, 0.0)
    jts_resolution: float = 0.005
    # Model mismatch: the simulated robot's TRUE inertials versus the nominal URDF.
    true_mass_scale: tuple[float, ...] = _joints(1.1, 0.9, 1.1, 0.9)
    true_inertia_scale: tuple[float, ...] = _joints(1.1, 0.9, 1.1, 0.9)
    true_com_shift: tuple[float, ...] = _joints(0.005, 0.0, 0.016, 0.009, 0.004, 0.0,
                                                0.0, 0.005, 0.015, 0.0, 0.005, 0.02)
    # Case A: Gaussian joint disturbance torques (off unless a case file turns them on).
    disturbance_std: tuple[float, ...] = _joints(0.0, 0.0, 0.0, 0.0)
    disturbance_correlation_time: float = 0.0
    # Case B: LuGre friction.
    friction: bool = False
    lugre_sigma0: tuple[float, ...] = _joints(1e5, 1e5, 1e5, 1e5)
    lugre_sigma1: tuple[float, ...] = _joints(316.0, 316.0, 316.0, 316.0)
    lugre_viscous: tuple[float, ...] = _joints(1.0, 1.0, 0.6, 0.3)
    lugre_coulomb: tuple[float, ...] = _joints(1.5, 1.5, 1.0, 0.5)
    lugre_stiction: tuple[float, ...] = _joints(2.25, 2.25, 1.5, 0.75)
    lugre_stribeck_velocity: tuple[float, ...] = _joints(0.02, 0.02, 0.02, 0.02)
    # Case C: backlash (dead-zone shaft, eqs. 37-38) between a motor inertia and the link.
    backlash: bool = False
    backlash_alpha: tuple[float, ...] = _joints(0.05, 0.05, 0.05, 0.05)
    shaft_stiffness: tuple[float, ...] = _joints(1e4, 1e4, 1e4, 1e4)
    shaft_damping: tuple[float, ...] = _joints(5.0, 5.0, 5.0, 5.0)
    motor_inertia: tuple[float, ...] = _joints(0.3, 0.3, 0.15, 0.08)
    # Table (used by scenarios that have one, e.g. wiping): top face at z = 0 by default.
    table_position: tuple[float, ...] = (0.45, 0.0, -0.1)
    table_rpy: tuple[float, ...] = (0.0, 0.0, 0.0)
    table_size: tuple[float, ...] = (0.6, 0.8, 0.2)
    table_stiffness: float = 5000.0
    table_damping: float = 50.0
    table_friction: float = 0.3
    table_friction_velocity: float = 0.005

    def __post_init__(self) -> None:
        self.validate()

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        """Return the names of all physics keys (the node adds NODE_ONLY_KEYS)."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: dict[str, Any], base: SimConfig | None = None) -> SimConfig:
        """Build a config from flat keys (those of the node's ROS parameters) over `base`.

        Unknown keys raise ValueError naming the key; node-only keys are accepted and ignored.
        """
        known = set(cls.parameter_names())
        values: dict[str, Any] = {}
        for key, value in d.items():
            if key in NODE_ONLY_KEYS:
                continue
            if key not in known:
                raise ValueError(f'unknown simulator parameter {key!r}')
            values[key] = _coerce(key, value, cls.__dataclass_fields__[key].default)
        return replace(base or cls(), **values)

    @classmethod
    def from_yaml(cls, *paths: str | Path, overrides: dict[str, Any] | None = None) -> SimConfig:
        """Read ROS 2 params files in order (later files win), then apply `overrides`."""
        config = cls()
        for path in paths:
            config = cls.from_dict(read_params_file(path), base=config)
        if overrides:
            config = cls.from_dict(overrides, base=config)
        return config

    def to_dict(self) -> dict[str, Any]:
        """Return the flat keys and values (tuples as lists), as a params file would hold them."""
        out: dict[str, Any] = {}
        for key in self.parameter_names():
            value = getattr(self, key)
            out[key] = list(value) if isinstance(value, tuple) else value
        return out

    # --- validation -------------------------------------------------------------------------

    def validate(self) -> None:
        """Raise ValueError naming the first parameter whose value makes no physical sense."""
        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise ValueError(f'parameter {key!r} {what} (got {getattr(self, key)!r})')

        for key in PER_JOINT_KEYS:
            need(len(getattr(self, key)) == N_JOINTS, key, f'needs {N_JOINTS} values')
        for key, size in VECTOR_KEYS.items():
            need(len(getattr(self, key)) == size, key, f'needs {size} values')
        for key in self.parameter_names():
            value = getattr(self, key)
            items = value if isinstance(value, tuple) else (value,)
            for item in items:
                if isinstance(item, float):
                    need(math.isfinite(item), key, 'must be finite')
        need(1e-5 <= self.dt <= 0.01, 'dt', 'must be within [1e-5, 0.01] s')
        need(0.0 <= self.gravity <= 20.0, 'gravity', 'must be within [0, 20] m/s^2')
        need(self.force_scale >= 0.0, 'force_scale', 'must be >= 0')
        need(0 <= self.seed < 2**63, 'seed', 'must be a non-negative 63-bit integer')
        need(bool(self.scenario.strip()), 'scenario', 'must not be empty')
        for key in ('encoder_resolution', 'encoder_noise_std', 'velocity_noise_std',
                    'jts_resolution', 'disturbance_correlation_time', 'table_damping',
                    'table_friction'):
            need(getattr(self, key) >= 0.0, key, 'must be >= 0')
        for key in ('kp', 'kd', 'jts_noise_std', 'disturbance_std', 'lugre_viscous',
                    'lugre_coulomb', 'lugre_sigma1', 'backlash_alpha', 'shaft_damping'):
            need(min(getattr(self, key)) >= 0.0, key, 'must be >= 0')
        for key in ('true_mass_scale', 'true_inertia_scale', 'lugre_sigma0',
                    'lugre_stribeck_velocity', 'shaft_stiffness', 'motor_inertia', 'table_size'):
            need(min(getattr(self, key)) > 0.0, key, 'must be > 0')
        need(all(s >= c for s, c in zip(self.lugre_stiction, self.lugre_coulomb, strict=True)),
             'lugre_stiction', 'must be >= lugre_coulomb')
        need(min(self.lugre_stiction) > 0.0, 'lugre_stiction', 'must be > 0')
        need(self.table_stiffness > 0.0, 'table_stiffness', 'must be > 0')
        need(self.table_friction_velocity > 0.0, 'table_friction_velocity', 'must be > 0')
        need(max(abs(v) for v in self.true_com_shift) <= 0.2, 'true_com_shift',
             'must be within 0.2 m')


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Convert a params-file value to the type of the field's default, or raise ValueError."""
    try:
        if isinstance(default, tuple):
            if isinstance(value, int | float) and not isinstance(value, bool):
                if key in PER_JOINT_KEYS:
                    return (float(value),) * N_JOINTS
                raise ValueError('expects a list')
            if isinstance(value, str | bytes | dict | bool):
                raise ValueError('expects a list of numbers')
            items = tuple(value)
            if any(isinstance(v, bool) for v in items):
                raise ValueError('expects numbers')
            return tuple(float(v) for v in items)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError('expects true or false')
            return value
        if isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError('expects an integer')
            return int(value)
        if isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError('expects a number')
            return float(value)
        if isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError('expects a string')
            return value
    except (TypeError, ValueError) as error:
        raise ValueError(f'parameter {key!r}: {error} (got {value!r})') from None
    raise ValueError(f'parameter {key!r}: unsupported type')  # pragma: no cover


def read_params_file(path: str | Path) -> dict[str, Any]:
    """Return the flat ros__parameters of a ROS 2 params file (node key `ssarm_sim` or `/**`)."""
    return read_node_params(path, 'ssarm_sim')
