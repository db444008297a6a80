"""ROS-free PyBullet simulator of the SS-arm III: servo, torque sensors, disturbances, contact.

One `Simulator.step()` is one physics and servo period (dt, 1 ms by default):

1. read the true link state (q, v) and the tool pose; sample the encoders;
2. scripted force (base or tool frame) + table contact force at the tool0 origin; scripted
   forces on other links (a contact on the arm: in the joint torques, not in the wrench);
3. joint servo torque (PD + nominal-model gravity feed-forward, saturated at the URDF effort
   limits). Without backlash the servo torque is what the joint torque sensor (JTS) carries;
   with backlash the servo drives a motor inertia and the JTS carries the dead-zone shaft torque;
4. link-side disturbances tau_d (Gaussian torques, LuGre friction): the link gets
   tau_sensor - tau_d, so tau_sensor = M(q) qdd + C(q, qd) qd + G(q) + tau_d - J^T F (eq. 1);
5. PyBullet integrates the link (semi-implicit Euler). The sample returned is what sensors
   sampled at t_k read, before the servo's new command takes effect (sense, then act): the
   encoders at t_k, and the joint torque and the wrench that acted during [t_{k-1}, t_k), the
   step that led to this state. The first sample (k = 0) reads the torque of its own step.

The servo's velocity feedback and the LuGre friction are stiff at 1 ms for the arm's small
effective inertias (down to ~0.04 kg m^2), so they are solved linearly-implicitly with the
true mass matrix: the applied torque is the one a much faster inner loop would produce.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
import os
from pathlib import Path
import tempfile
from typing import Any
import warnings

import numba
import numpy as np
import pybullet as p

from ssarm_force_estimator.model.kernels import spd_solve
from ssarm_force_estimator.model.robot_model import RobotModel
from ssarm_force_estimator.model.urdf import parse_urdf
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_sim.config import NODE_ONLY_KEYS, SimConfig
from ssarm_sim.contact import TableContact
from ssarm_sim.disturbances import GaussianTorque, LuGre, dead_zone, lugre_predict
from ssarm_sim.scenario import Scenario, ScenarioError, load_scenario
from ssarm_sim.true_model import true_urdf

__all__ = ['NODE_ONLY_KEYS', 'SimConfig', 'SimStep', 'Simulator']

BASE_LINK = 'base_link'
TIP_LINK = 'tool0'


@dataclass(frozen=True)
class SimStep:
    """One sample of the simulated robot at time t (what its sensors report, and ground truth)."""

    t: float                   # sim time of the sample, s
    q: np.ndarray              # encoder positions, rad (n,)
    qd: np.ndarray             # encoder velocities, rad/s (n,)
    effort: np.ndarray         # joint torque sensor readings, N m (n,), of the step ending at t
    wrench: np.ndarray         # (6,) [force; torque] the environment exerted on the tool during
    #                            the step ending at t, base_link frame, torque about tool0
    tool_position: np.ndarray  # tool0 origin in base_link, m (3,)
    in_contact: bool           # the tool touches the table
    # Ground truth beyond what a real robot reports (for tests and evaluation):
    q_true: np.ndarray | None = None       # true link positions
    qd_true: np.ndarray | None = None      # true link velocities
    effort_true: np.ndarray | None = None  # sensor torque without noise, bias, quantisation
    disturbance: np.ndarray | None = None  # link-side tau_d (Gaussian + friction)
    setpoint: np.ndarray | None = None     # servo position setpoint used in this step


@numba.njit(cache=True)
def solve_with_friction(matrix: np.ndarray, rhs: np.ndarray, v: np.ndarray, params: np.ndarray,
                        z: np.ndarray, dt: float, slope_guess: np.ndarray,
                        friction_guess: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Solve matrix dv = rhs - F(v + dv) for the velocity change, F the LuGre friction.

    Newton with backtracking (the bristle model has a kink at v = 0), from a first guess
    linearised about the last step's friction and slope (they change little between steps).
    Returns dv, the friction, the bristle state at the step's end and the clamped slope dF/dv.
    """
    n = v.shape[0]
    dv = spd_solve(matrix + np.diag(slope_guess), rhs - friction_guess)
    friction, z_new, slope = lugre_predict(params, v + dv, z, dt)
    residual = _residual(matrix, dv, rhs, friction)
    size = np.max(np.abs(residual))
    for _ in range(30):
        if size < 1e-7:  # N m, far below the sensor noise
            break
        direction = spd_solve(matrix + np.diag(np.maximum(slope, 0.0)), residual)
        scale = 1.0
        while True:
            trial = dv - scale * direction
            f_trial, z_trial, s_trial = lugre_predict(params, v + trial, z, dt)
            r_trial = _residual(matrix, trial, rhs, f_trial)
            size_trial = np.max(np.abs(r_trial))
            if size_trial < size or scale < 1e-3:
                break
            scale *= 0.5
        dv, friction, z_new, slope, residual, size = (
            trial, f_trial, z_trial, s_trial, r_trial, size_trial)
    clamped = np.empty(n)
    for i in range(n):
        clamped[i] = max(slope[i], 0.0)
    return dv, friction, z_new, clamped


@numba.njit(cache=True)
def _residual(matrix: np.ndarray, dv: np.ndarray, rhs: np.ndarray, friction: np.ndarray
              ) -> np.ndarray:
    n = dv.shape[0]
    out = np.empty(n)
    for i in range(n):
        acc = -rhs[i] + friction[i]
        for j in range(n):
            acc += matrix[i, j] * dv[j]
        out[i] = acc
    return out


def _quantise(x: np.ndarray, quantum: float) -> np.ndarray:
    return np.round(x / quantum) * quantum if quantum > 0.0 else x


class Simulator:
    """The SS-arm III in PyBullet, steppable from plain Python (one physics client each)."""

    def __init__(self, config: SimConfig | None = None,
                 scenario: Scenario | None = None) -> None:
        self._clients: list[int] = []
        self._tmpdir: tempfile.TemporaryDirectory | None = None
        self.config = config if config is not None else SimConfig()
        cfg = self.config
        self.nominal_urdf_path = Path(cfg.urdf_path) if cfg.urdf_path else default_urdf_path()
        gravity = np.array([0.0, 0.0, -cfg.gravity])
        self.model = RobotModel.from_urdf(self.nominal_urdf_path, BASE_LINK, TIP_LINK, gravity)
        self.joint_names: tuple[str, ...] = self.model.joint_names
        self.n = self.model.n
        if self.n != len(cfg.kp):
            raise ValueError(f'the URDF has {self.n} joints, the configuration is for '
                             f'{len(cfg.kp)}')
        urdf = parse_urdf(self.nominal_urdf_path)
        self.link_names = [next(j.child for j in urdf.joints if j.name == name)
                           for name in self.joint_names]
        self.true_urdf = true_urdf(self.nominal_urdf_path, self.link_names,
                                   np.array(cfg.true_mass_scale), np.array(cfg.true_inertia_scale),
                                   np.array(cfg.true_com_shift))
        self.true_model = RobotModel.from_urdf(self.true_urdf, BASE_LINK, TIP_LINK, gravity)
        self.lower = self.model.lower.copy()
        self.upper = self.model.upper.copy()
        self.effort_limits = self.model.effort_limits.copy()
        self._scenario_override = scenario
        self._tmpdir = tempfile.TemporaryDirectory(prefix='ssarm_sim_')
        true_path = Path(self._tmpdir.name) / 'ssarm3_true.urdf'
        true_path.write_text(self.true_urdf)

        mode = p.DIRECT
        if cfg.gui:
            if os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY'):
                mode = p.GUI
            else:
                warnings.warn('gui requested but no display: running headless', stacklevel=2)
        self._client = p.connect(mode)
        if self._client < 0:
            raise RuntimeError('cannot connect to PyBullet')
        self._clients.append(self._client)
        self._body, self._joints, self._tool = self._load(self._client, true_path)
        self._link_index = {p.getJointInfo(self._body, j, physicsClientId=self._client)[12]
                            .decode(): j
                            for j in range(p.getNumJoints(self._body,
                                                          physicsClientId=self._client))}
        self._nominal_client = -1
        if cfg.gravity_feedforward:
            self._nominal_client = p.connect(p.DIRECT)
            self._clients.append(self._nominal_client)
            self._nominal_body, _, _ = self._load(self._nominal_client, self.nominal_urdf_path)
        self.dt = cfg.dt
        self._kp = np.array(cfg.kp)
        self._kd = np.array(cfg.kd)
        self._table_body = -1
        self._zeros = np.zeros(self.n)
        self._zero_list = [0.0] * self.n
        self._jts_bias = np.array(cfg.jts_bias)
        self._jts_std = np.array(cfg.jts_noise_std)
        self._jts_noisy = bool(np.any(self._jts_std > 0.0))
        self.reset()

    # --- set-up -----------------------------------------------------------------------------

    def _load(self, client: int, path: Path) -> tuple[int, list[int], int]:
        p.setGravity(0.0, 0.0, -self.config.gravity, physicsClientId=client)
        p.setTimeStep(self.config.dt, physicsClientId=client)
        body = p.loadURDF(str(path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                          physicsClientId=client)
        index = {}
        tool = -1
        for j in range(p.getNumJoints(body, physicsClientId=client)):
            info = p.getJointInfo(body, j, physicsClientId=client)
            index[info[1].decode()] = j
            if info[12].decode() == TIP_LINK:
                tool = j
        joints = [index[name] for name in self.joint_names]
        for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=client)
        p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL, forces=[0.0] * self.n,
                                    physicsClientId=client)
        return body, joints, tool

    def _make_table_visual(self) -> None:
        if self._table_body >= 0 or not self.config.gui:
            return
        cfg = self.config
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.5 * s for s in cfg.table_size],
                                    rgbaColor=[0.55, 0.4, 0.25, 1.0], physicsClientId=self._client)
        self._table_body = p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
            basePosition=list(cfg.table_position),
            baseOrientation=p.getQuaternionFromEuler(list(cfg.table_rpy)),
            physicsClientId=self._client)

    def reset(self) -> None:
        """Restart the scenario from its initial state (same seed: the same run again)."""
        cfg = self.config
        self.rng = np.random.default_rng(cfg.seed)
        self.scenario = self._scenario_override or load_scenario(cfg.scenario, self.n)
        self.scenario.check_limits(self.lower, self.upper)
        unknown = [link for link in self.scenario.force.links if link not in self._link_index]
        if unknown:
            raise ScenarioError(f'scenario {self.scenario.name!r}: force on unknown links '
                                f'{unknown} (links: {sorted(self._link_index)})')
        self._k = 0
        self._held: tuple[np.ndarray, ...] | None = None   # the last step's torque and wrench
        q0 = np.array(self.scenario.initial_position, dtype=float)
        self._setpoint = q0.copy()
        self._alpha = np.array(cfg.backlash_alpha)
        self._ks = np.array(cfg.shaft_stiffness)
        self._ds = np.array(cfg.shaft_damping)
        self._jm = np.array(cfg.motor_inertia)
        q_link, self.motor_position = self._static_equilibrium(q0)
        self.motor_velocity = np.zeros(self.n)
        for j, value in zip(self._joints, q_link, strict=True):
            p.resetJointState(self._body, j, float(value), 0.0, physicsClientId=self._client)
        self._gaussian = GaussianTorque(np.array(cfg.disturbance_std),
                                        cfg.disturbance_correlation_time, cfg.dt, self.rng)
        self._lugre = None
        self._friction_slope = np.zeros(self.n)
        self._friction_last = np.zeros(self.n)
        if cfg.friction:
            self._lugre = LuGre(np.array(cfg.lugre_sigma0), np.array(cfg.lugre_sigma1),
                                np.array(cfg.lugre_viscous), np.array(cfg.lugre_coulomb),
                                np.array(cfg.lugre_stiction),
                                np.array(cfg.lugre_stribeck_velocity))
        self.table = None
        if self.scenario.table:
            self.table = TableContact(np.array(cfg.table_position), np.array(cfg.table_rpy),
                                      np.array(cfg.table_size), cfg.table_stiffness,
                                      cfg.table_damping, cfg.table_friction,
                                      cfg.table_friction_velocity)
            self._make_table_visual()

    def _static_equilibrium(self, setpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (link, motor) positions where the servo holding `setpoint` is at rest.

        The servo's stiffness makes up for the nominal model's gravity error, and with backlash
        the shaft is wound up against gravity (past the dead band), so a run starts without a
        transient instead of with the link dropping through the dead band.
        """
        kp = np.where(self._kp > 0.0, self._kp, np.inf)
        q = setpoint.copy()
        motor = setpoint.copy()
        for _ in range(4):
            g_true = self.true_model.gravity_torques(q)
            g_ff = self.model.gravity_torques(q) if self.config.gravity_feedforward else 0.0
            motor = setpoint + (g_ff - g_true) / kp
            if self.config.backlash:
                q = motor - np.sign(g_true) * (self._alpha + np.abs(g_true) / self._ks)
            else:
                q = motor
        return self.clamp_to_limits(q), motor

    # --- properties -------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Sim time of the next sample, s."""
        return self._k * self.dt

    @property
    def step_count(self) -> int:
        """Number of steps since the last reset."""
        return self._k

    @property
    def setpoint(self) -> np.ndarray:
        """The servo's current position setpoint (last command or trajectory sample)."""
        return self._setpoint.copy()

    def clamp_to_limits(self, q: np.ndarray) -> np.ndarray:
        """Return q clipped to the joint position limits."""
        return np.minimum(np.maximum(q, self.lower), self.upper)   # np.clip: 3x slower

    # --- stepping ---------------------------------------------------------------------------

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self._body, self._joints, physicsClientId=self._client)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def _solve_link(self, mass: np.ndarray, v: np.ndarray, rhs: np.ndarray,
                    damping: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Velocity change dv and friction F of one step: (M/dt + D) dv = rhs - F(v + dv).

        `damping` D holds the servo's velocity feedback solved implicitly; F is LuGre friction
        with its bristle state advanced exactly over the step (Newton, a few iterations); also
        returns the bristle state at the end of the step (None without friction).
        """
        dt = self.dt
        matrix = mass / dt
        matrix.flat[::self.n + 1] += damping
        if self._lugre is None:
            return np.linalg.solve(matrix, rhs), np.zeros(self.n), None
        dv, friction, z_new, slope = solve_with_friction(
            matrix, rhs, v, self._lugre.params, self._lugre.z, dt, self._friction_slope,
            self._friction_last)
        self._friction_slope = slope
        self._friction_last = friction
        return dv, friction, z_new

    def step(self, command: np.ndarray | None = None,
             velocity: np.ndarray | None = None) -> SimStep:
        """Advance one step and return the sample at the step's start time.

        `command`: position setpoint (n,) for the servo (clipped to the joint limits), held until
        the next command; `velocity`: optional velocity feed-forward for it. None: follow the
        scenario's trajectory, or hold the last setpoint if the scenario has none.
        """
        cfg = self.config
        dt = self.dt
        client, body = self._client, self._body
        t = self._k * dt
        n = self.n

        # Setpoint.
        if command is not None:
            command = np.asarray(command, dtype=float)
            if command.shape != (n,) or not np.all(np.isfinite(command)):
                raise ValueError(f'command must be {n} finite joint positions, got {command!r}')
            self._setpoint = self.clamp_to_limits(command)
            v_des = np.zeros(n)
            if velocity is not None:
                velocity = np.asarray(velocity, dtype=float)
                if velocity.shape != (n,) or not np.all(np.isfinite(velocity)):
                    raise ValueError(f'velocity must be {n} finite values, got {velocity!r}')
                v_des = velocity
        elif self.scenario.trajectory is not None:
            q_des, v_des = self.scenario.trajectory.position_velocity(t)
            self._setpoint = self.clamp_to_limits(q_des)
        else:
            v_des = np.zeros(n)
        setpoint = self._setpoint

        # True state and encoders.
        q, v = self._state()
        rng = self.rng
        q_meas = q
        if cfg.encoder_noise_std > 0.0:
            q_meas = q_meas + cfg.encoder_noise_std * rng.standard_normal(n)
        if cfg.encoder_resolution > 0.0:
            q_meas = np.round(q_meas / cfg.encoder_resolution) * cfg.encoder_resolution
        qd_meas = v + cfg.velocity_noise_std * rng.standard_normal(n) \
            if cfg.velocity_noise_std > 0.0 else v.copy()

        # Environment: scripted force and table contact at the tool0 origin.
        link = p.getLinkState(body, self._tool, computeLinkVelocity=1,
                              computeForwardKinematics=1, physicsClientId=client)
        tool_position = np.array(link[4])
        force = np.zeros(3)
        profile = self.scenario.force
        if not profile.empty:
            f_base, f_tool = profile.at(t)
            if f_tool.any():
                rotation = np.array(p.getMatrixFromQuaternion(link[5])).reshape(3, 3)
                f_base = f_base + rotation @ f_tool
            force = cfg.force_scale * f_base
        in_contact = False
        if self.table is not None:
            contact, in_contact = self.table.force(tool_position, np.array(link[6]))
            force = force + contact

        # Link dynamics terms of the TRUE robot (for the implicit part of the step).
        ql, vl, zeros = q.tolist(), v.tolist(), self._zero_list
        mass = np.array(p.calculateMassMatrix(body, ql, physicsClientId=client))
        bias = np.array(p.calculateInverseDynamics(body, ql, vl, zeros, physicsClientId=client))
        has_force = bool(force.any())
        external = self._zeros
        if has_force:
            jac = p.calculateJacobian(body, self._tool, [0.0, 0.0, 0.0], ql, zeros, zeros,
                                      physicsClientId=client)[0]
            external = np.array(jac).T @ force
        # Scripted forces on other links (a contact on the arm): in the joint torques, not in
        # the tool's wrench.
        on_links = []
        for name, point, link_frame, value in profile.on_links(t):
            index = self._link_index[name]
            state = p.getLinkState(body, index, computeForwardKinematics=1,
                                   physicsClientId=client)
            frame = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            world = np.array(state[4]) + frame @ point
            f_link = cfg.force_scale * (frame @ value if link_frame else value)
            # calculateJacobian takes the point about the link's centre of mass, in its frame.
            com = np.array(p.getMatrixFromQuaternion(state[1])).reshape(3, 3)
            local = com.T @ (world - np.array(state[0]))
            jac = p.calculateJacobian(body, index, local.tolist(), ql, zeros, zeros,
                                      physicsClientId=client)[0]
            external = external + np.array(jac).T @ f_link
            on_links.append((index, f_link, world))
        tau_gauss = self._gaussian.sample()

        # Servo: PD (+ nominal gravity), the damping part implicit.
        feedforward = self._zeros
        if self._nominal_client >= 0:
            feedforward = np.array(p.calculateInverseDynamics(
                self._nominal_body, q_meas.tolist(), zeros, zeros,
                physicsClientId=self._nominal_client))
        kp, kd, limit = self._kp, self._kd, self.effort_limits
        implicit = kd + dt * kp
        if cfg.backlash:
            theta, omega = self.motor_position, self.motor_velocity
            twist = theta - q
            engaged = np.abs(twist) > self._alpha
            sensor = self._ks * dead_zone(twist, self._alpha) + self._ds * (omega - v) * engaged
            motor_cmd = kp * (setpoint - _quantise(theta, cfg.encoder_resolution)) \
                + kd * (v_des - omega) + feedforward
            d_omega = dt * (motor_cmd - sensor) / (self._jm + dt * implicit)
            servo = np.minimum(np.maximum(motor_cmd - implicit * d_omega, -limit), limit)
            d_omega = dt * (servo - sensor) / self._jm
            self.motor_velocity = omega + d_omega
            self.motor_position = theta + dt * self.motor_velocity
            rhs = sensor - tau_gauss + external - bias
            _, friction, z_new = self._solve_link(mass, v, rhs, np.zeros(n))
        else:
            servo_explicit = kp * (setpoint - q_meas) + kd * (v_des - qd_meas) + feedforward
            rhs = servo_explicit - tau_gauss + external - bias
            dv, friction, z_new = self._solve_link(mass, v, rhs, implicit)
            sensor = servo_explicit - implicit * dv
            saturated = np.abs(sensor) > limit
            if saturated.any():
                fixed = np.minimum(np.maximum(sensor, -limit), limit)
                servo_explicit = np.where(saturated, fixed, servo_explicit)
                rhs = servo_explicit - tau_gauss + external - bias
                damping = np.where(saturated, 0.0, implicit)
                dv, friction, z_new = self._solve_link(mass, v, rhs, damping)
                sensor = np.minimum(np.maximum(servo_explicit - damping * dv, -limit), limit)
        if z_new is not None:
            self._lugre.z = z_new

        disturbance = tau_gauss + friction
        p.setJointMotorControlArray(body, self._joints, p.TORQUE_CONTROL,
                                    forces=(sensor - disturbance).tolist(),
                                    physicsClientId=client)
        if has_force:
            p.applyExternalForce(body, self._tool, force.tolist(), tool_position.tolist(),
                                 p.WORLD_FRAME, physicsClientId=client)
        for index, f_link, world in on_links:
            p.applyExternalForce(body, index, f_link.tolist(), world.tolist(), p.WORLD_FRAME,
                                 physicsClientId=client)
        p.stepSimulation(physicsClientId=client)
        self._k += 1

        effort = sensor + self._jts_bias
        if self._jts_noisy:
            effort += self._jts_std * rng.standard_normal(n)
        if cfg.jts_resolution > 0.0:
            effort = np.round(effort / cfg.jts_resolution) * cfg.jts_resolution
        wrench = np.zeros(6)
        wrench[:3] = force
        # Sampled at t_k: the torque and wrench of the step that ended at t_k (this step's are
        # read at t_{k+1}).
        held = self._held if self._held is not None else (effort, wrench, sensor, disturbance)
        self._held = (effort, wrench, sensor, disturbance)
        return SimStep(t=t, q=q_meas, qd=qd_meas, effort=held[0], wrench=held[1],
                       tool_position=tool_position, in_contact=in_contact, q_true=q, qd_true=v,
                       effort_true=held[2], disturbance=held[3], setpoint=setpoint.copy())

    def run(self, steps: int, command: np.ndarray | None = None) -> list[SimStep]:
        """Step `steps` times with the same command (None: the scenario) and return the samples."""
        return [self.step(command) for _ in range(steps)]

    # --- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect the PyBullet clients and remove the temporary true URDF."""
        clients, self._clients = getattr(self, '_clients', []), []
        for client in clients:
            try:
                if p.isConnected(client):
                    p.disconnect(client)
            except Exception:  # at interpreter exit pybullet may be half gone
                pass
        tmpdir, self._tmpdir = getattr(self, '_tmpdir', None), None
        if tmpdir is not None:
            with contextlib.suppress(OSError):
                tmpdir.cleanup()

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
