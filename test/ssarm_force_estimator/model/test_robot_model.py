"""Tests of the URDF chain model against the paper's twists, finite differences and PyBullet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet
import pybullet_data
import pytest

from ssarm_force_estimator.model import RobotModel, UrdfError
from ssarm_force_estimator.model.spatial import twist_exp
from ssarm_force_estimator.resources import default_urdf_path

# Table 1 of the paper, the reference these tests hold the URDF to.
L1, L2, L3, L4 = 0.319, 0.1727, 0.3005, 0.3997
MASSES = (6.9, 4.7, 4.7, 3.3)
# Eq. 26 read as 6-vector twists [v; w] (the printed 7-vectors carry a stray zero).
TWISTS = np.array([
    [0, 0, 0, 0, 0, 1],
    [0, L1, 0, 1, 0, 0],
    [L1, 0, -L2, 0, -1, 0],
    [L1 + L3, 0, -L2, 0, -1, 0],
], dtype=float)
TOOL_HOME = np.array([L2, 0.0, L1 + L3 + L4])

PYBULLET_DATA = Path(pybullet_data.getDataPath())
CHAINS = [
    (default_urdf_path(), 'base_link', 'tool0'),
    (PYBULLET_DATA / 'kuka_iiwa' / 'model.urdf', 'lbr_iiwa_link_0', 'lbr_iiwa_link_7'),
    (PYBULLET_DATA / 'franka_panda' / 'panda.urdf', 'panda_link0', 'panda_hand'),
]


@pytest.fixture(scope='module')
def ssarm() -> RobotModel:
    return RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')


def random_q(model: RobotModel, rng: np.random.Generator) -> np.ndarray:
    lower = np.maximum(model.lower, -np.pi)
    upper = np.minimum(model.upper, np.pi)
    return rng.uniform(lower, upper)


def product_of_exponentials(q: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    for twist, angle in zip(TWISTS, q, strict=True):
        pose = pose @ twist_exp(twist, angle)
    home = np.eye(4)
    home[:3, 3] = TOOL_HOME
    return pose @ home


def test_chain_matches_table_1(ssarm: RobotModel) -> None:
    assert ssarm.joint_names == ('joint_1', 'joint_2', 'joint_3', 'joint_4')
    # tool0's 1 g pad is lumped into link_4.
    np.testing.assert_allclose(ssarm.masses, np.array(MASSES) + [0, 0, 0, 0.001])
    np.testing.assert_allclose(ssarm.fk(np.zeros(4))[:3, 3], TOOL_HOME, atol=1e-12)


def test_forward_kinematics_equals_product_of_exponentials(ssarm: RobotModel) -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = random_q(ssarm, rng)
        np.testing.assert_allclose(ssarm.fk(q), product_of_exponentials(q), atol=1e-9)


@pytest.mark.parametrize(('path', 'base', 'tip'), CHAINS, ids=lambda v: str(v)[-20:])
def test_jacobian_equals_finite_differences(path: Path, base: str, tip: str) -> None:
    model = RobotModel.from_urdf(path, base, tip)
    rng = np.random.default_rng(2)
    eps = 1e-6
    for _ in range(5):
        q = random_q(model, rng)
        jac = model.jacobian(q)
        pose = model.fk(q)
        for i in range(model.n):
            dq = np.zeros(model.n)
            dq[i] = eps
            plus, minus = model.fk(q + dq), model.fk(q - dq)
            linear = (plus[:3, 3] - minus[:3, 3]) / (2 * eps)
            # Angular velocity from dR R^T (skew-symmetric part).
            d_rot = (plus[:3, :3] - minus[:3, :3]) / (2 * eps) @ pose[:3, :3].T
            angular = np.array([d_rot[2, 1], d_rot[0, 2], d_rot[1, 0]])
            np.testing.assert_allclose(jac[:3, i], linear, atol=1e-7)
            np.testing.assert_allclose(jac[3:, i], angular, atol=1e-7)


class PyBulletOracle:
    """PyBullet's dynamics of the same URDF, joints mapped by name (a test oracle only)."""

    def __init__(self, path: Path, model: RobotModel) -> None:
        self.client = pybullet.connect(pybullet.DIRECT)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=self.client)
        self.body = pybullet.loadURDF(str(path), useFixedBase=True,
                                      flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                      physicsClientId=self.client)
        joints = [pybullet.getJointInfo(self.body, j, physicsClientId=self.client)
                  for j in range(pybullet.getNumJoints(self.body, physicsClientId=self.client))]
        movable = [info[1].decode() for info in joints if info[2] != pybullet.JOINT_FIXED]
        self.size = len(movable)
        self.index = [movable.index(name) for name in model.joint_names]

    def _full(self, values: np.ndarray) -> list[float]:
        full = np.zeros(self.size)
        full[self.index] = values
        return full.tolist()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        m = np.array(pybullet.calculateMassMatrix(self.body, self._full(q),
                                                  physicsClientId=self.client))
        return m[np.ix_(self.index, self.index)]

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        tau = pybullet.calculateInverseDynamics(self.body, self._full(q), self._full(qd),
                                                self._full(qdd), physicsClientId=self.client)
        return np.array(tau)[self.index]

    def close(self) -> None:
        pybullet.disconnect(self.client)


PRISMATIC_URDF = """<robot name="rpr">
  <link name="base"/>
  <joint name="a" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0.1 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1" effort="1"/></joint>
  <link name="l1"><inertial><origin xyz="0.05 0 0.1" rpy="0 0.3 0"/><mass value="2"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0" izz="0.02"/></inertial></link>
  <joint name="b" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.1 0 0.2" rpy="0 0.4 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" velocity="1" effort="1"/></joint>
  <link name="l2"><inertial><origin xyz="0 0.05 0" rpy="0 0 0"/><mass value="1.5"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.015"/></inertial></link>
  <joint name="c" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" velocity="1" effort="1"/></joint>
  <link name="l3"><inertial><origin xyz="0 0 0.15" rpy="0 0 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.002"/></inertial></link>
</robot>
"""


@pytest.fixture(scope='module')
def prismatic_urdf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('urdf') / 'rpr.urdf'
    path.write_text(PRISMATIC_URDF)
    return path


@pytest.mark.parametrize(('path', 'base', 'tip'),
                         [*CHAINS, (None, 'base', 'l3')], ids=lambda v: str(v)[-20:])
def test_dynamics_equal_pybullet(path: Path | None, base: str, tip: str,
                                 prismatic_urdf: Path) -> None:
    path = path or prismatic_urdf
    model = RobotModel.from_urdf(path, base, tip)
    oracle = PyBulletOracle(path, model)
    rng = np.random.default_rng(3)
    try:
        for _ in range(10):
            q = random_q(model, rng)
            qd = rng.uniform(-2, 2, model.n)
            qdd = rng.uniform(-5, 5, model.n)
            zero = np.zeros(model.n)
            np.testing.assert_allclose(model.mass_matrix(q), oracle.mass_matrix(q), atol=1e-6)
            np.testing.assert_allclose(model.gravity_torques(q),
                                       oracle.inverse_dynamics(q, zero, zero), atol=1e-6)
            np.testing.assert_allclose(model.rnea(q, qd, qdd),
                                       oracle.inverse_dynamics(q, qd, qdd), atol=1e-6)
    finally:
        oracle.close()


@pytest.mark.parametrize(('path', 'base', 'tip'), CHAINS, ids=lambda v: str(v)[-20:])
def test_mass_matrix_symmetric_positive_definite(path: Path, base: str, tip: str) -> None:
    model = RobotModel.from_urdf(path, base, tip)
    rng = np.random.default_rng(4)
    q = np.array([random_q(model, rng) for _ in range(20)])
    m = model.mass_matrix(q)
    np.testing.assert_allclose(m, np.swapaxes(m, -1, -2), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(m) > 0.0)


def test_rnea_consistent_with_mass_matrix_and_gravity(ssarm: RobotModel) -> None:
    rng = np.random.default_rng(5)
    q = random_q(ssarm, rng)
    qdd = rng.normal(size=4)
    zero = np.zeros(4)
    np.testing.assert_allclose(ssarm.rnea(q, zero, qdd),
                               ssarm.mass_matrix(q) @ qdd + ssarm.gravity_torques(q), atol=1e-12)
    np.testing.assert_allclose(ssarm.rnea(q, zero, qdd, gravity=False),
                               ssarm.mass_matrix(q) @ qdd, atol=1e-12)


def test_batched_equals_per_sample(ssarm: RobotModel) -> None:
    rng = np.random.default_rng(6)
    q = np.array([random_q(ssarm, rng) for _ in range(7)])
    qd = rng.normal(size=(7, 4))
    qdd = rng.normal(size=(7, 4))
    batched = (ssarm.fk(q), ssarm.jacobian(q), ssarm.mass_matrix(q), ssarm.gravity_torques(q),
               ssarm.rnea(q, qd, qdd))
    for k in range(7):
        single = (ssarm.fk(q[k]), ssarm.jacobian(q[k]), ssarm.mass_matrix(q[k]),
                  ssarm.gravity_torques(q[k]), ssarm.rnea(q[k], qd[k], qdd[k]))
        for b, s in zip(batched, single, strict=True):
            np.testing.assert_allclose(b[k], s, atol=1e-12)


def test_static_force_maps_through_jacobian_transpose(ssarm: RobotModel) -> None:
    # Virtual work: a tool force F needs joint torques J^T F; check with a lever-arm example.
    q = np.array([0.0, 0.0, -np.pi / 2, 0.0])  # links 3-4 horizontal along +x
    force = np.array([0.0, 0.0, -10.0])
    tau = ssarm.jacobian(q)[:3].T @ force
    # joint_3's axis is -y through (l2, 0, l1); the lever to the tool is (l3 + l4, 0, 0), so the
    # moment r x F = (0, 10 (l3 + l4), 0) and its component on the -y axis is -10 (l3 + l4).
    assert tau[2] == pytest.approx(-10.0 * (L3 + L4), rel=1e-9)
    assert tau[3] == pytest.approx(-10.0 * L4, rel=1e-9)
    assert tau[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(('base', 'tip', 'message'), [
    ('nope', 'tool0', 'unknown base link'),
    ('base_link', 'nope', 'unknown tip link'),
    ('tool0', 'base_link', 'not below base link'),
])
def test_bad_chain_is_rejected(base: str, tip: str, message: str) -> None:
    with pytest.raises(UrdfError, match=message):
        RobotModel.from_urdf(default_urdf_path(), base, tip)


def test_bad_urdf_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(UrdfError, match='cannot read URDF'):
        RobotModel.from_urdf(tmp_path / 'missing.urdf', 'a', 'b')
    with pytest.raises(UrdfError, match='root element'):
        RobotModel.from_urdf('<notarobot/>', 'a', 'b')
    with pytest.raises(UrdfError, match='unknown link'):
        RobotModel.from_urdf('<robot><link name="a"/><joint name="j" type="fixed">'
                             '<parent link="a"/><child link="b"/></joint></robot>', 'a', 'b')
