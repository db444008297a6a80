"""Calibration regressor: it reproduces the nominal model, and the fit recovers parameters."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation.calibration import CalibrationFit, Regressor


def test_gravity_regressor_reproduces_nominal_gravity(nominal, synth):
    reg = Regressor(nominal, ('gravity',), 0.01)
    q = np.random.default_rng(0).uniform(nominal.lower, nominal.upper, (50, 4))
    assert np.allclose(reg(q, q) @ reg.nominal_moments, nominal.gravity_torques(q), atol=1e-12)


def test_inertia_regressor_sums_to_mass_matrix(nominal, synth):
    reg = Regressor(nominal, ('inertia',), 0.01)
    rng = np.random.default_rng(1)
    q, qdd = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    m = nominal.mass_matrix(q)
    assert np.allclose(reg(q, q, qdd).sum(-1), np.einsum('kij,kj->ki', m, qdd))


def test_fit_recovers_mass_error_and_friction(nominal, synth):
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    reg = Regressor(nominal, ('offset', 'gravity', 'viscous', 'coulomb'), 0.01)
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.0, 1.0, (3000, 4))
    qd = rng.uniform(-1.0, 1.0, (3000, 4))
    residual = (true.gravity_torques(q) - nominal.gravity_torques(q) + 0.7 * qd
                + 0.4 * np.tanh(qd / 0.01) + 0.1)
    fit = CalibrationFit(reg, 4, 1e-8)
    fit.add(reg(q, qd), residual)
    theta = fit.solve()
    assert np.allclose(reg(q, qd) @ theta, residual, atol=1e-5)
    assert np.allclose(theta[-8:-4], 0.7, atol=1e-6)       # viscous
    assert np.allclose(theta[-4:], 0.4, atol=1e-6)         # Coulomb


def test_compiled_correction_equals_regressor_times_theta(nominal, synth):
    terms = ('offset', 'gravity', 'inertia', 'viscous', 'coulomb', 'stribeck')
    reg = Regressor(nominal, terms, 0.01, 0.05)
    rng = np.random.default_rng(2)
    q, qd, qdd = rng.normal(size=(3, 40, 4))
    theta = rng.normal(size=reg.size)
    assert np.allclose(reg.correction(q, qd, qdd, theta), reg(q, qd, qdd) @ theta,
                       atol=1e-12)
