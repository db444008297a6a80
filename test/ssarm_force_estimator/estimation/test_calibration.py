"""Calibration regressor: it reproduces the nominal model, and the fit recovers parameters."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.calibration import (
    CalibrationFit,
    Regressor,
    check_configurations,
    dynamics_model,
)
from ssarm_force_estimator.model import RobotModel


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


def _free_and_loaded(synth, nominal, true, duration=8.0, seed=0, moving=None):
    """Free-motion and loaded synthetic runs of `true` seen through `nominal`."""
    n = nominal.n
    t, q, qd, qdd = synth.sines(n, duration, center=np.array([0.0, 0.4, -0.9, 0.6, 0.3, -0.5,
                                                              0.2])[:n])
    if moving is not None:
        still = ~np.isin(np.arange(n), moving)
        q[:, still] = q[0, still]
        qd[:, still] = 0.0
        qdd[:, still] = 0.0
    free = synth.simulate(nominal, true, t, q, qd, qdd, np.zeros((len(t), 6)), jts_noise=0.01,
                          velocity_noise=1e-3, friction=(0.4, 0.3), bias=0.1, seed=seed)
    t2, q2, qd2, qdd2 = synth.sines(n, 6.0, speed=1.3, center=np.array(
        [0.2, 0.3, -0.7, 0.4, 0.1, -0.3, 0.0])[:n])
    loaded = synth.simulate(nominal, true, t2, q2, qd2, qdd2, synth.force_profile(t2, 1.5),
                            jts_noise=0.01, velocity_noise=1e-3, friction=(0.4, 0.3),
                            bias=0.1, seed=seed + 1)
    return free, loaded


def _error(estimate, data, skip=1.0):
    keep = data.t >= skip
    err = np.linalg.norm(estimate[keep, :3] - data.wrench[keep, :3], axis=1)
    return float(np.sqrt(np.mean(err ** 2)))


def _calibrated(model, free, config=None):
    est = make_estimator(model, config or EstimatorConfig())
    est.set_calibrating(True)
    est.update_batch(free.t, free.q, free.qd, free.effort)
    est.set_calibrating(False)
    return est


def test_unexcited_parameters_stay_at_the_nominal_model(nominal, synth):
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    free, _ = _free_and_loaded(synth, nominal, true, moving=[0, 1])   # joints 3, 4 still
    est = _calibrated(nominal, free)
    report = est.fit.report
    names = report.names
    # The still joints' friction: only velocity noise was seen; it stays near nominal (zero;
    # the true viscous is 0.4 and Coulomb 0.3), where the moving joints' is found.
    for term in ('viscous', 'coulomb', 'stribeck'):
        for joint in ('joint_3', 'joint_4'):
            k = names.index(f'{term}[{joint}]')
            assert abs(est.theta[k]) < 0.03, (term, joint, est.theta[k])
            assert not report.excited[k], (term, joint)
    for joint in ('joint_1', 'joint_2'):
        assert report.excited[names.index(f'viscous[{joint}]')]
        assert est.theta[names.index(f"viscous[{joint}]")] > 0.2


def test_placeholder_inertias_stay_positive_definite_and_finite(synth, tmp_path):
    # The nominal URDF carries 0.5 kg m^2 placeholders for every link's inertia (far too big);
    # the true arm's are realistic. An unconstrained inertia scale fit goes below -1.
    text = synth.chain_urdf(6)
    nominal = RobotModel.from_urdf(text.replace('ixx="0.02" iyy="0.02" izz="0.005"',
                                                'ixx="0.5" iyy="0.5" izz="0.5"'),
                                   'base_link', 'tip')
    true = RobotModel.from_urdf(text, 'base_link', 'tip')
    free, loaded = _free_and_loaded(synth, nominal, true)
    est = _calibrated(nominal, free)
    assert est.calibrated and not est.calibration_message
    where = est.regressor.slices()['inertia']
    assert np.all(est.theta[where] >= -0.95 - 1e-12)
    assert est.fit.report.min_mass_eigenvalue > 0.0
    assert est.fit.report.at_bound                       # the bound did bind
    q = check_configurations(nominal, 200, seed=3)
    mass = est.pipeline._mass(nominal.joint_frames(q), 0, est.theta)
    assert np.linalg.eigvalsh(mass).min() > 0.0
    estimate = est.update_batch(loaded.t + 100.0, loaded.q, loaded.qd, loaded.effort)
    assert np.all(np.isfinite(estimate))
    none = make_estimator(nominal, EstimatorConfig(calibration='off')).update_batch(
        loaded.t, loaded.q, loaded.qd, loaded.effort)
    assert _error(estimate, loaded) < _error(none, loaded)


def test_a_short_start_up_calibration_is_not_worse_than_none(nominal, synth):
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    _, loaded = _free_and_loaded(synth, nominal, true)
    errors = {}
    for name, config in (('none', EstimatorConfig(calibration='off')),
                         ('startup', EstimatorConfig(calibration='startup',
                                                     calibration_duration=1.0))):
        est = make_estimator(nominal, config)
        errors[name] = _error(est.update_batch(loaded.t, loaded.q, loaded.qd, loaded.effort),
                              loaded, skip=1.5)
    assert errors['startup'] <= errors['none'], errors


def test_a_refused_fit_keeps_the_last_good_model(nominal, synth):
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    free, loaded = _free_and_loaded(synth, nominal, true)
    est = _calibrated(nominal, free)
    good = est.theta.copy()
    est.fit.mass_matrices = lambda theta: -np.eye(nominal.n)[None]   # "indefinite"
    est.set_calibrating(True)
    est.update_batch(free.t + 50.0, free.q, free.qd, free.effort + 5.0)
    est.set_calibrating(False)
    assert 'refused' in est.calibration_message and 'positive definite' in est.calibration_message
    assert np.array_equal(est.theta, good)
    assert np.all(np.isfinite(est.update_batch(loaded.t + 100.0, loaded.q, loaded.qd,
                                               loaded.effort)))


def test_a_saved_calibration_must_be_physical_and_of_this_chain(nominal, synth):
    from ssarm_force_estimator.estimation.calibration_file import calibration_parameters

    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    free, _ = _free_and_loaded(synth, nominal, true)
    params = calibration_parameters(_calibrated(nominal, free))
    assert make_estimator(nominal, EstimatorConfig().replace(**params)).calibrated
    bad = dict(params)
    theta = list(params['calibration_theta'])
    theta[Regressor(nominal, EstimatorConfig().calibration_terms, 0.01).slices()[
        'inertia'].start] = -2.0                                  # a negative inertia
    bad['calibration_theta'] = theta
    with pytest.raises(ValueError, match='not physical'):
        make_estimator(nominal, EstimatorConfig().replace(**bad))
    other = RobotModel.from_urdf(synth.chain_urdf(4), 'base_link', 'tip')
    with pytest.raises(ValueError, match='joints'):
        make_estimator(other, EstimatorConfig().replace(**params))


def test_an_inertia_less_link_gets_a_floor_and_no_estimate_is_non_finite(synth):
    # The last link has no <inertial> at all: the URDF's M(q) is singular (zero last row).
    text = synth.chain_urdf(6)
    start = text.rindex('<link name="l6">')
    stop = text.index('</link>', start) + len('</link>')
    model = RobotModel.from_urdf(text[:start] + '<link name="l6"/>' + text[stop:],
                                 'base_link', 'tip')
    assert abs(np.linalg.det(model.mass_matrix(np.zeros(6)))) < 1e-12
    dynamics = dynamics_model(model)
    assert dynamics is not model and np.linalg.eigvalsh(
        dynamics.mass_matrix(check_configurations(model))).min() > 0.0
    sane = RobotModel.from_urdf(text, 'base_link', 'tip')
    assert dynamics_model(sane) is sane                    # a complete URDF is not touched
    free, loaded = _free_and_loaded(synth, model, synth.perturbed(model, 1.1))
    for config in (EstimatorConfig(calibration='off'), EstimatorConfig(),
                   EstimatorConfig(calibration='startup', calibration_duration=1.0)):
        est = make_estimator(model, config)
        if config.calibration == 'manual':
            est.set_calibrating(True)
            est.update_batch(free.t, free.q, free.qd, free.effort)
            est.set_calibrating(False)
            assert est.calibrated and not est.calibration_message
        estimate = est.update_batch(loaded.t + 100.0, loaded.q, loaded.qd, loaded.effort)
        assert np.all(np.isfinite(estimate)), config.calibration


def test_the_fit_chooses_the_friction_shape_the_data_has(nominal, synth):
    # Coulomb tanh(qd / 0.005) and Stribeck exp(-(qd / 0.02)^2) in the data: of the candidate
    # pairs, the held-out residual picks that one and recovers the coefficients.
    reg = Regressor(nominal, ('offset', 'viscous', 'coulomb', 'stribeck'), 0.01, 0.05,
                    friction_velocities=(0.0025, 0.005, 0.01, 0.02, 0.05))
    rng = np.random.default_rng(3)
    qd = np.concatenate([rng.uniform(-0.5, 0.5, (2000, 4)), rng.uniform(-0.05, 0.05, (2000, 4))])
    q = np.zeros_like(qd)
    sign = np.tanh(qd / 0.005)
    residual = 0.3 * qd + 0.5 * sign + 0.4 * sign * np.exp(-(qd / 0.02) ** 2) + 0.05
    residual = residual + rng.normal(0.0, 0.02, residual.shape)
    fit = CalibrationFit(reg, 4, 1e-8)
    fit.add(reg(q, qd), residual, reg.shapes(qd))
    theta = fit.solve()
    assert fit.selected == (0.005, 0.02)
    assert fit.report.friction_errors[(0.005, 0.02)] < fit.report.friction_errors[(0.01, 0.05)]
    where = reg.slices()
    assert np.allclose(theta[where['coulomb']], 0.5, atol=0.02)
    assert np.allclose(theta[where['stribeck']], 0.4, atol=0.03)
    # The regressor's columns for the chosen pair are the shapes of that pair.
    reg.set_friction_velocities(*fit.selected)
    ext = np.concatenate([Regressor(nominal, reg.terms, 0.01, 0.05)(q, qd), reg.shapes(qd)], -1)
    assert np.allclose(reg.select(ext, reg.friction_pairs.index(fit.selected)), reg(q, qd))


@pytest.mark.parametrize('sliding', [0.0, 0.9])
def test_a_chosen_friction_shape_keeps_update_equal_to_update_batch(nominal, synth, sliding,
                                                                    monkeypatch):
    # With the reversal test (SLIDING) too: its rows and their sample counts span the calls.
    from ssarm_force_estimator.estimation import calibration

    monkeypatch.setattr(calibration, 'SLIDING', sliding)
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    free, _ = _free_and_loaded(synth, nominal, true, duration=3.0)
    config = EstimatorConfig(calibration='startup', calibration_duration=1.5)
    batch = make_estimator(nominal, config)
    expected = batch.update_batch(free.t, free.q, free.qd, free.effort)
    assert (batch.regressor.coulomb_velocity, batch.regressor.stribeck_velocity) != (0.01, 0.05)
    loop = make_estimator(nominal, config)
    got = np.array([loop.update(free.t[k], free.q[k], free.qd[k], free.effort[k]).wrench
                    for k in range(len(free.t))])
    assert np.allclose(got, expected, atol=1e-9)
    assert np.all(np.isfinite(expected))


@pytest.mark.parametrize('sliding', [True, False])
def test_friction_near_a_velocity_reversal_does_not_bias_the_stribeck_term(nominal, synth,
                                                                           sliding,
                                                                           monkeypatch):
    # Near a reversal the friction is not the static curve: a joint in pre-sliding or held by
    # stiction still carries the friction of its previous direction (LuGre's bristles). Those
    # samples (|qd| < 0.003 rad/s here, each shorter than calibration.REVERSAL) are kept out of
    # the sliding fit (calibration.SLIDING), so the Stribeck term is the sliding data's; fitted
    # on them it is not.
    # Off by default (calibration.SLIDING = 0: every sample fitted); 0.9 leaves reversals out
    # of the first pass and weights them by how well its fit predicts them (here: hardly).
    # calibration.SPLIT_BAND False: theta is that sliding fit (the default: see below).
    from ssarm_force_estimator.estimation import calibration

    monkeypatch.setattr(calibration, 'SPLIT_BAND', False)
    fit, theta, where = _reversal_fit(nominal, monkeypatch, 0.9 if sliding else 0.0, lag=True)
    close = (np.allclose(theta[where['coulomb']], 0.5, atol=0.03)
             and np.allclose(theta[where['stribeck']], 0.4, atol=0.05))
    assert close == sliding, (fit.selected, theta[where['coulomb']], theta[where['stribeck']])
    if sliding:
        assert np.all(fit.report.reversal_weight < 0.05), fit.report.reversal_weight
    else:
        assert fit.report.reversal_weight is None
    assert fit.report.stiction_band is None


def test_the_stiction_band_is_the_sliding_fits_and_theta_every_equations(nominal, monkeypatch):
    # SPLIT_BAND (default): the sliding fit's Coulomb + Stribeck is the stiction band (the
    # true 0.5 + 0.4 despite the held samples), and theta, the compensation, is fitted on every
    # equation at full weight: the same curve as without the reversal test.
    fit, theta, where = _reversal_fit(nominal, monkeypatch, 0.9, lag=True)
    assert np.allclose(fit.report.stiction_band, 0.9, atol=0.06), fit.report.stiction_band
    assert np.all(fit.report.reversal_weight < 0.05), fit.report.reversal_weight
    off, every, _ = _reversal_fit(nominal, monkeypatch, 0.0, lag=True)
    assert off.report.stiction_band is None
    band = np.abs(theta[where['coulomb']]) + np.abs(theta[where['stribeck']])
    band_every = np.abs(every[where['coulomb']]) + np.abs(every[where['stribeck']])
    assert not np.allclose(band, 0.9, atol=0.06), band
    assert np.allclose(band, band_every, atol=0.05), (band, band_every)
    assert np.allclose(theta[where['offset']], every[where['offset']], atol=0.02)


def _reversal_fit(nominal, monkeypatch, sliding, lag, samples=5000):
    """Fit friction data whose slowest samples are held (lag) or on the static curve."""
    from ssarm_force_estimator.estimation import calibration

    monkeypatch.setattr(calibration, 'SLIDING', sliding)
    reg = Regressor(nominal, ('offset', 'viscous', 'coulomb', 'stribeck'), 0.01, 0.05,
                    friction_velocities=(0.0025, 0.005, 0.01, 0.02, 0.05))
    rng = np.random.default_rng(4)
    qd = np.concatenate([rng.uniform(-0.5, 0.5, (2000, 4)), rng.uniform(-0.05, 0.05, (2000, 4)),
                         rng.uniform(-0.003, 0.003, (1000, 4))])
    q = np.zeros_like(qd)
    order = rng.permutation(len(qd))       # the held samples spread between sliding ones
    qd = qd[order][:samples]
    q = q[:samples]
    held = np.abs(qd) < 0.003
    sign = np.tanh(qd / 0.0025)   # a smooth sign of a candidate's shape: the curve is a model's
    friction = 0.5 * sign + 0.4 * sign * np.exp(-(qd / 0.02) ** 2)
    if lag:
        friction[held] = -0.9 * sign[held]     # the previous direction's friction, still held
    residual = 0.3 * qd + friction + 0.05 + rng.normal(0.0, 0.02, qd.shape)
    fit = CalibrationFit(reg, 4, 1e-8)
    # Equations per sample (dt given, window of one sample): the reversal test needs the steps.
    monkeypatch.setattr(calibration, 'FIT_WINDOW', 1e-3)
    fit.add(reg(q, qd), residual, reg.shapes(qd), np.full(len(qd), 1e-3))
    return fit, fit.solve(), reg.slices()


def test_reversals_on_the_static_curve_keep_their_weight(nominal, monkeypatch):
    # Friction that IS the static curve near reversals (an arm without pre-sliding): the
    # sliding equations' fit predicts the near-reversal ones, so they count (nearly) fully and
    # the fit is the one with every equation.
    fit, theta, where = _reversal_fit(nominal, monkeypatch, 0.9, lag=False)
    assert np.all(fit.report.reversal_weight > 0.5), fit.report.reversal_weight
    _, every, _ = _reversal_fit(nominal, monkeypatch, 0.0, lag=False)
    for term in ('viscous', 'coulomb', 'stribeck', 'offset'):
        assert np.allclose(theta[where[term]], every[where[term]], atol=0.03), term


def test_a_short_window_does_not_down_weight_reversals(nominal, monkeypatch):
    # 1 s (4 blocks) is too little to judge the near-reversal equations: they count fully.
    from ssarm_force_estimator.estimation import calibration

    fit, _, _ = _reversal_fit(nominal, monkeypatch, 0.9, lag=True, samples=1000)
    assert len(fit.blocks) < calibration.REVERSAL_BLOCKS
    assert np.all(fit.report.reversal_weight == 1.0)
    assert fit.report.stiction_band is None   # one fit on every equation: theta's band
