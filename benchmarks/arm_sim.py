"""A generic PyBullet arm for the calibration benchmarks: any URDF chain, model error, friction.

`ssarm_sim` simulates the 4-joint SS-arm only; this harness runs any fixed-base serial chain of a
URDF (pybullet_data's KUKA iiwa, Franka Panda, xArm6, ...) the way a user's arm would look to
the estimator:
- the TRUE robot is the nominal URDF with perturbed inertials (masses and inertias x (1 +- e),
  centres of mass shifted), written to a temporary URDF (ssarm_sim.true_model.true_urdf), since
  PyBullet's dynamics read the URDF;
- a joint servo in torque control: PD on a reference plus the NOMINAL model's gravity
  feed-forward, gains from the nominal M(q0) diagonal (a bandwidth, not per-arm numbers);
- smooth multi-sine free motion within the joint limits (ramped in over `ramp` seconds);
- link-side friction (viscous + Coulomb, between the torque sensor and the link), torque
  sensor offsets and noise, velocity noise;
- an optional scripted force at the tip (the environment on the tool, base frame);
- sample timing as ssarm_sim's: the sample at t_k carries q, qd at t_k and the joint torque that
  acted over [t_k-1, t_k) (sense after the step).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
import os
from pathlib import Path
import tempfile

import numpy as np

from ssarm_force_estimator.model import RobotModel
from ssarm_sim.true_model import true_urdf

ARMS = {   # name: (URDF in pybullet_data, base link, tip link)
    'kuka_iiwa': ('kuka_iiwa/model.urdf', 'lbr_iiwa_link_0', 'lbr_iiwa_link_7'),
    'franka_panda': ('franka_panda/panda.urdf', 'panda_link0', 'panda_link8'),
    'xarm6': ('xarm/xarm6_robot.urdf', 'link_base', 'link6'),
}


@dataclass
class ArmError:
    """What differs between the nominal URDF and the simulated arm, and the sensors' faults."""

    mass_error: float = 0.10          # relative, alternating sign along the chain
    com_shift: float = 0.01           # m, random direction per link
    viscous: float = 0.05             # s/rad x the joint's gravity load: link-side viscous
    coulomb: float = 0.05             # x the joint's gravity load: link-side Coulomb
    jts_offset: float = 0.3           # N m std of the constant torque-sensor offsets
    jts_noise: float = 0.05           # N m std per sample
    velocity_noise: float = 1e-3      # rad/s std per sample
    seed: int = 0


@dataclass
class Run:
    """One simulated run: what the estimator sees and the true wrench at the tip."""

    t: np.ndarray        # (N,) s
    q: np.ndarray        # (N, n)
    qd: np.ndarray       # (N, n) measured (noisy)
    effort: np.ndarray   # (N, n) torque sensor reading (offset, noise)
    wrench: np.ndarray   # (N, 6) the environment on the tool, base frame


def pybullet_urdf(relative: str) -> Path:
    """Return the path of a file in pybullet_data."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / relative


class ArmSimulator:
    """A true arm in PyBullet (DIRECT), its nominal model, a servo and the sensors."""

    def __init__(self, urdf: Path, base_link: str, tip_link: str, error: ArmError,
                 dt: float = 1e-3, bandwidth_hz: float = 3.0,
                 cartesian_stiffness: float = 3000.0) -> None:
        import pybullet

        self.p = pybullet
        self.nominal = RobotModel.from_urdf(urdf, base_link, tip_link)
        self.error = error
        self.dt = dt
        n = self.nominal.n
        rng = np.random.default_rng(error.seed)
        # The chain's bodies are the child links of its moving joints (lumped in the model).
        by_joint = {j.name: j for j in self.nominal.urdf.joints}
        links = [by_joint[name].child for name in self.nominal.joint_names]
        sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        scale = 1.0 + error.mass_error * sign
        shift = rng.normal(size=(n, 3))
        shift *= error.com_shift / np.linalg.norm(shift, axis=1, keepdims=True)
        text = true_urdf(urdf, links, scale, scale, shift)
        # Relative mesh paths resolve against the URDF's folder: write the true URDF there.
        handle, path = tempfile.mkstemp(suffix='.urdf', prefix='.true_', dir=urdf.parent)
        with os.fdopen(handle, 'w') as f:
            f.write(text)
        self.true_path = Path(path)
        self.true = RobotModel.from_urdf(self.true_path, base_link, tip_link)
        # Friction in proportion to each joint's load: its largest nominal gravity torque
        # over the joint range (plus 0.2 N m), times U(0.5, 1.5).
        from ssarm_force_estimator.estimation.calibration import check_configurations

        load = np.abs(self.nominal.gravity_torques(check_configurations(self.nominal, 256)))
        load = load.max(axis=0) + 0.2
        self.viscous = error.viscous * load * rng.uniform(0.5, 1.5, n)
        self.coulomb = error.coulomb * load * rng.uniform(0.5, 1.5, n)
        self.offset = rng.normal(0.0, error.jts_offset, n)
        self.client = pybullet.connect(pybullet.DIRECT)
        pybullet.setTimeStep(dt, physicsClientId=self.client)
        pybullet.setGravity(*self.nominal.gravity, physicsClientId=self.client)
        self.body = pybullet.loadURDF(str(self.true_path), useFixedBase=True,
                                      flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                      physicsClientId=self.client)
        self.true_path.unlink()
        by_name = {}
        for j in range(pybullet.getNumJoints(self.body, physicsClientId=self.client)):
            info = pybullet.getJointInfo(self.body, j, physicsClientId=self.client)
            by_name[info[1].decode()] = j
            by_name['link:' + info[12].decode()] = j
            pybullet.changeDynamics(self.body, j, jointDamping=0.0, linearDamping=0.0,
                                    angularDamping=0.0, physicsClientId=self.client)
        self.joints = [by_name[name] for name in self.nominal.joint_names]
        self.tip = by_name['link:' + tip_link]
        pybullet.setJointMotorControlArray(self.body, self.joints, pybullet.VELOCITY_CONTROL,
                                           forces=[0.0] * n, physicsClientId=self.client)
        low, high = self.nominal.lower, self.nominal.upper
        finite = np.isfinite(low) & np.isfinite(high) & (high > low)
        self.low = np.where(finite, low, -np.pi)
        self.high = np.where(finite, high, np.pi)
        omega = 2.0 * np.pi * bandwidth_hz
        self.center = self._home()
        # Joint stiffness: the bandwidth on the joint's inertia, plus a Cartesian stiffness
        # seen through the Jacobian (so that light wrist joints still hold a tip force).
        inertia = np.diag(self.nominal.mass_matrix(self.center))
        lever = (self.nominal.jacobian(self.center)[:3] ** 2).sum(axis=0)
        self.kp = inertia * omega ** 2 + cartesian_stiffness * lever
        self.kd = 2.0 * np.sqrt(self.kp * inertia)

    def _home(self) -> np.ndarray:
        """A configuration mid-range, bent away from the stretched-out singularity."""
        mid = 0.5 * (self.low + self.high)
        bend = np.where(np.arange(self.nominal.n) % 2 == 1, 0.35, 0.0)
        return np.clip(mid + bend * (self.high - self.low) * 0.5, self.low, self.high)

    def close(self) -> None:
        """Disconnect PyBullet."""
        self.p.disconnect(physicsClientId=self.client)

    def reference(self, t: np.ndarray, seed: int, amplitude: float = 0.35, ramp: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Smooth multi-sine (q_ref, qd_ref) within the limits: 3 sines a joint, 0.07-0.4 Hz."""
        rng = np.random.default_rng(seed)
        n = self.nominal.n
        room = np.minimum(self.center - self.low, self.high - self.center) * 0.8
        amp = np.minimum(amplitude, room)[:, None] * rng.uniform(0.3, 1.0, (n, 3)) / 1.8
        freq = rng.uniform(0.07, 0.4, (n, 3))
        phase = rng.uniform(0.0, 2.0 * np.pi, (n, 3))
        arg = 2.0 * np.pi * freq[None] * t[:, None, None] + phase[None]
        wave = (amp[None] * (np.sin(arg) - np.sin(phase)[None])).sum(-1)
        dwave = (amp[None] * 2.0 * np.pi * freq[None] * np.cos(arg)).sum(-1)
        s = np.clip(t / ramp, 0.0, 1.0) if ramp > 0 else np.ones_like(t)
        env = s * s * (3.0 - 2.0 * s)
        denv = np.where((t > 0) & (t < ramp), 6.0 * s * (1.0 - s) / max(ramp, 1e-9), 0.0)
        q = self.center + env[:, None] * wave
        qd = env[:, None] * dwave + denv[:, None] * wave
        return np.clip(q, self.low, self.high), qd

    def run(self, duration: float, seed: int, force: np.ndarray | None = None) -> Run:
        """Simulate `duration` s of servoed motion (reference of `seed`), force (N, 3) or none."""
        p, client, body, joints = self.p, self.client, self.body, self.joints
        n = self.nominal.n
        count = round(duration / self.dt)
        t = np.arange(count + 1) * self.dt
        q_ref, qd_ref = self.reference(t, seed)
        for j, index in enumerate(joints):
            p.resetJointState(body, index, q_ref[0, j], qd_ref[0, j], physicsClientId=client)
        rng = np.random.default_rng(seed + 1000)
        q = np.empty((count, n))
        qd = np.empty((count, n))
        effort = np.empty((count, n))
        wrench = np.zeros((count, 6))
        q_now = q_ref[0].copy()
        qd_now = qd_ref[0].copy()
        gravity = self.nominal.gravity_torques
        for k in range(count):
            tau = (gravity(q_now) + self.kp * (q_ref[k] - q_now)
                   + self.kd * (qd_ref[k] - qd_now))
            friction = self.viscous * qd_now + self.coulomb * np.tanh(qd_now / 0.01)
            p.setJointMotorControlArray(body, joints, p.TORQUE_CONTROL,
                                        forces=(tau - friction).tolist(),
                                        physicsClientId=client)
            if force is not None and np.any(force[k]):
                tip = p.getLinkState(body, self.tip, computeForwardKinematics=True,
                                     physicsClientId=client)[4]
                p.applyExternalForce(body, self.tip, force[k].tolist(), tip, p.WORLD_FRAME,
                                     physicsClientId=client)
                wrench[k, :3] = force[k]
            p.stepSimulation(physicsClientId=client)
            states = p.getJointStates(body, joints, physicsClientId=client)
            q_now = np.array([s[0] for s in states])
            qd_now = np.array([s[1] for s in states])
            q[k], qd[k], effort[k] = q_now, qd_now, tau
        e = self.error
        effort = effort + self.offset + rng.normal(0.0, e.jts_noise, effort.shape)
        qd_measured = qd + rng.normal(0.0, e.velocity_noise, qd.shape)
        return Run(t=t[1:], q=q, qd=qd_measured, effort=effort, wrench=wrench)


def simulate_arm(name: str, seed: int, free: float, test: float,
                 force: Callable[[np.ndarray], np.ndarray]) -> tuple[ArmSimulator, Run, Run]:
    """Simulate arm `name` of ARMS with ArmError(seed=seed): (simulator, free run, test run).

    The free run is `free` s of motion without force (reference seed + 10), the test run `test`
    s (reference seed + 30) under the tip force `force(t)` (N, 3) at the sample times t. The
    simulator is closed on return (its nominal and true models stay usable).
    """
    relative, base, tip = ARMS[name]
    sim = ArmSimulator(pybullet_urdf(relative), base, tip, ArmError(seed=seed))
    try:
        free_run = sim.run(free, seed=seed + 10)
        steps = round(test / sim.dt)
        test_run = sim.run(test, seed=seed + 30, force=force(np.arange(1, steps + 1) * sim.dt))
    finally:
        sim.close()
    return sim, free_run, test_run


def scripted_force(t: np.ndarray, seed: int, peak: float = 12.0, start: float = 2.0
                   ) -> np.ndarray:
    """A smooth 3-D tip force (N, 3): zero until `start`, then slow sines up to ~`peak` N."""
    rng = np.random.default_rng(seed)
    freq = rng.uniform(0.1, 0.5, 3)
    phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    s = np.clip((t - start) / 1.0, 0.0, 1.0)
    env = s * s * (3.0 - 2.0 * s)
    force = peak / np.sqrt(3.0) * np.sin(2.0 * np.pi * freq * t[:, None] + phase)
    return env[:, None] * force
