"""Tests of the disturbance models: LuGre friction, dead zone, Gaussian torques."""

from __future__ import annotations

import numpy as np

from ssarm_sim.config import SimConfig
from ssarm_sim.disturbances import GaussianTorque, LuGre, dead_zone


def default_lugre(size: int = 1) -> LuGre:
    c = SimConfig()
    return LuGre(*[np.full(size, getattr(c, key)[0]) for key in (
        'lugre_sigma0', 'lugre_sigma1', 'lugre_viscous', 'lugre_coulomb', 'lugre_stiction',
        'lugre_stribeck_velocity')])


def test_lugre_steady_state_follows_the_stribeck_curve():
    velocities = np.array([-0.5, -0.05, -0.02, -0.005, -1e-3, 1e-3, 0.005, 0.02, 0.05, 0.5])
    lugre = default_lugre(velocities.size)
    for _ in range(3000):  # 3 s at 1 ms, constant velocity per joint
        force = lugre.step(velocities, 1e-3)
    expected = (1.5 + 0.75 * np.exp(-(velocities / 0.02) ** 2)) * np.sign(velocities) \
        + 1.0 * velocities
    assert np.allclose(force, expected, rtol=1e-6, atol=1e-9)
    assert np.allclose(lugre.steady_state(velocities), expected)
    # Stribeck: friction drops from stiction towards Coulomb as sliding speeds up.
    assert abs(force[5]) > abs(force[7]) > abs(force[8]) > 1.5


def test_lugre_exact_step_is_stable_where_explicit_euler_diverges():
    dt = 1e-3
    t = np.arange(0.0, 2.0, dt)
    velocity = 0.05 * np.sin(2.0 * np.pi * 1.5 * t)  # reversals through the stick regime
    lugre = default_lugre()
    forces = np.array([lugre.step(np.array([v]), dt)[0] for v in velocity])
    assert np.all(np.isfinite(forces))
    assert np.max(np.abs(lugre.z)) <= 2.25 / 1e5 * (1 + 1e-12)  # |z| <= Fs / sigma0
    assert np.max(np.abs(forces)) < 2.25 + 1.0 * 0.05 + 316.0 * 0.05 + 1e-6
    # Explicit Euler of dz/dt at the same step: sigma0 |v| dt / g ~ 2 at 0.05 rad/s, unstable.
    z = 0.0
    g = 1.5 + 0.75 * np.exp(-(velocity / 0.02) ** 2)
    for v, gv in zip(velocity, g, strict=True):
        z = z + dt * (v - 1e5 * abs(v) / gv * z)
    assert not np.isfinite(z) or abs(z) > 1.0


def test_lugre_slope_matches_finite_differences():
    lugre = default_lugre(5)
    lugre.z = np.array([1e-5, -2e-5, 0.0, 1.5e-5, 2e-5])
    v = np.array([0.001, -0.03, 1e-9, 0.2, -0.0005])
    _, _, slope = lugre.predict(v, 1e-3)
    h = 1e-9
    numeric = (lugre.predict(v + h, 1e-3)[0] - lugre.predict(v - h, 1e-3)[0]) / (2 * h)
    assert np.allclose(slope, numeric, rtol=1e-4)


def test_dead_zone_is_eq_38():
    x = np.array([-0.2, -0.05, -0.01, 0.0, 0.03, 0.05, 0.07])
    assert np.allclose(dead_zone(x, 0.05), [-0.15, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02])


def test_gaussian_torque_statistics():
    rng = np.random.default_rng(1)
    white = GaussianTorque(np.array([0.27, 0.1]), 0.0, 1e-3, rng)
    samples = np.array([white.sample() for _ in range(20000)])
    assert np.allclose(samples.std(axis=0), [0.27, 0.1], rtol=0.03)
    assert abs(np.corrcoef(samples[1:, 0], samples[:-1, 0])[0, 1]) < 0.03
    # var(tau_k - tau_k-1) = 2 std^2 = 0.15: the paper's R_w.
    assert abs(np.var(np.diff(samples[:, 0])) - 0.1458) < 0.01
    coloured = GaussianTorque(np.array([0.27]), 0.05, 1e-3, rng)
    samples = np.array([coloured.sample()[0] for _ in range(40000)])
    assert abs(samples.std() - 0.27) < 0.03
    assert np.corrcoef(samples[1:], samples[:-1])[0, 1] > 0.95
