"""Synthetic data for the estimator tests: a 'true' robot from the nominal URDF, known forces."""

from __future__ import annotations

import copy
from dataclasses import dataclass
import itertools

import numpy as np
import pytest

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

PAPER_M_BAR = (5.11, 4.06, 3.17, 1.25)


@dataclass
class Data:
    """A synthetic recording: what the estimator sees and the true wrench."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    wrench: np.ndarray


def perturbed(model: RobotModel, mass_scale: float = 1.1, com_shift: float = 0.0) -> RobotModel:
    """Return a copy of `model` whose links are `mass_scale` heavier (inertias alike)."""
    true = copy.copy(model)
    scale = np.full(model.n, mass_scale)
    scale[1::2] = 2.0 - mass_scale          # alternate heavier / lighter links
    true.masses = model.masses * scale
    true.inertias = model.inertias * scale[:, None, None]
    true.coms = model.coms + com_shift
    return true


def simulate(nominal: RobotModel, true: RobotModel, t: np.ndarray, q: np.ndarray,
             qd: np.ndarray, qdd: np.ndarray, wrench: np.ndarray, jts_noise: float = 0.0,
             velocity_noise: float = 0.0, friction: tuple[float, float] = (0.0, 0.0),
             bias: float = 0.0, seed: int = 0) -> Data:
    """Eq. 1: effort = M qdd + h (true model) + viscous/Coulomb friction + bias - J^T F."""
    rng = np.random.default_rng(seed)
    jac = nominal.jacobian(q)
    effort = true.rnea(q, qd, qdd) - np.einsum('kji,kj->ki', jac, wrench)
    effort = effort + friction[0] * qd + friction[1] * np.tanh(qd / 0.01) + bias
    effort = effort + rng.normal(0.0, jts_noise, effort.shape) if jts_noise else effort
    qd_meas = qd + rng.normal(0.0, velocity_noise, qd.shape) if velocity_noise else qd
    return Data(t=t, q=q, qd=qd_meas, effort=effort, wrench=wrench)


def in_pieces(estimator, d: Data, cuts: list[int]) -> np.ndarray:
    """Run `estimator.update_batch` over `d` cut at `cuts`; the wrenches, concatenated."""
    return np.concatenate([estimator.update_batch(d.t[a:b], d.q[a:b], d.qd[a:b], d.effort[a:b])
                           for a, b in itertools.pairwise(cuts)])


def sines(n: int, duration: float, dt: float = 1e-3, speed: float = 1.0,
          center: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Smooth joint sinusoids (q, qd, qdd) like the paper's Fig. 3."""
    t = np.arange(0.0, duration, dt)
    amp = np.linspace(0.6, 0.3, n)
    omega = 2.0 * np.pi * speed * np.linspace(0.10, 0.21, n)
    base = np.zeros(n) if center is None else center
    arg = omega * t[:, None]
    return (t, base + amp * np.sin(arg), amp * omega * np.cos(arg),
            -amp * omega**2 * np.sin(arg))


def force_profile(t: np.ndarray, start: float) -> np.ndarray:
    """Steps and a sinusoid up to about 8 N after `start`."""
    wrench = np.zeros((t.shape[0], 6))
    on = t >= start
    wrench[on, 2] = -5.0 + 3.0 * np.sin(2.0 * np.pi * 0.4 * (t[on] - start))
    wrench[on, 0] = 3.0 * np.sin(2.0 * np.pi * 0.25 * (t[on] - start))
    wrench[t >= start + 2.0, 1] = 2.0
    return wrench


@pytest.fixture(scope='session')
def nominal() -> RobotModel:
    """The SS-arm III nominal model."""
    return RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')


def chain_urdf(n: int) -> str:
    """Return the URDF text of an n-joint arm with alternating z / y axes (a generic chain)."""
    links = ['<link name="base_link"/>']
    joints = []
    for i in range(n):
        axis = '0 0 1' if i % 3 == 0 else ('0 1 0' if i % 3 == 1 else '1 0 0')
        parent = 'base_link' if i == 0 else f'l{i}'
        z = 0.1 if i == 0 else 0.25
        joints.append(f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/>'
                      f'<child link="l{i + 1}"/><origin xyz="0 0 {z}"/><axis xyz="{axis}"/>'
                      f'<limit lower="-3" upper="3" velocity="2" effort="100"/></joint>')
        mass = 3.0 - 0.3 * i
        links.append(f'<link name="l{i + 1}"><inertial><origin xyz="0.01 0 0.12"/>'
                     f'<mass value="{mass}"/><inertia ixx="0.02" iyy="0.02" izz="0.005" '
                     f'ixy="0" ixz="0" iyz="0"/></inertial></link>')
    joints.append(f'<joint name="tool" type="fixed"><parent link="l{n}"/><child link="tip"/>'
                  f'<origin xyz="0 0 0.15"/></joint>')
    links.append('<link name="tip"/>')
    return '<robot name="chain">' + ''.join(links + joints) + '</robot>'


class Synthetic:
    """The helpers above, handed to tests through the `synth` fixture."""

    Data = Data
    perturbed = staticmethod(perturbed)
    simulate = staticmethod(simulate)
    sines = staticmethod(sines)
    in_pieces = staticmethod(in_pieces)
    force_profile = staticmethod(force_profile)
    chain_urdf = staticmethod(chain_urdf)


@pytest.fixture(scope='session')
def synth() -> type[Synthetic]:
    """Synthetic-data helpers (tests cannot import conftest under --import-mode=importlib)."""
    return Synthetic
