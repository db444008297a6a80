"""kalman: stiction as a joint-torque uncertainty, fewer wrench components, poorly determined."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.config import component_indices

CENTER = np.array([0.0, 0.5, -1.2, -1.0])


def _data(synth, nominal, stuck=(), bias=0.0, duration=1.5, wrench=(2.0, -1.0, 3.0)):
    """Joint sines with the `stuck` joints held still; `bias` N m of friction on them."""
    t, q, qd, qdd = synth.sines(nominal.n, duration, speed=2.0, center=CENTER)
    for j in stuck:
        q[:, j], qd[:, j], qdd[:, j] = CENTER[j], 0.0, 0.0
    force = np.zeros((len(t), 6))
    force[t > 0.5, :3] = wrench
    d = synth.simulate(nominal, nominal, t, q, qd, qdd, force, jts_noise=0.05,
                       velocity_noise=0.001)
    for j in stuck:
        d.effort[t > 0.5, j] += bias     # the friction that holds the joint, unknown
    return d


@pytest.mark.parametrize(('components', 'memory'), [(('force',), False), (('force',), True),
                                                  (('fz',), False), (('fx', 'fz'), True)])
def test_update_equals_batch_and_fused_with_stiction(nominal, synth, components, memory):
    d = _data(synth, nominal, stuck=(0,), bias=1.0)
    config = EstimatorConfig(stiction_torque=(2.0, 1.0, 1.0, 0.5), components=components,
                             tare_duration=0.05, stiction_memory=memory)
    loop = make_estimator(nominal, config)
    expected = np.array([loop.update(d.t[k], d.q[k], d.qd[k], d.effort[k]).wrench
                         for k in range(len(d.t))])
    batch = make_estimator(nominal, config)
    cuts = [0, 1, 57, 300, 301, 760, len(d.t)]
    got = synth.in_pieces(batch, d, cuts)
    assert np.allclose(got, expected, atol=1e-8, rtol=1e-8)
    general = make_estimator(nominal, config)
    general._steady_run = lambda *args: None
    slow = synth.in_pieces(general, d, cuts)
    assert np.allclose(got, slow, atol=1e-10, rtol=1e-10)
    unestimated = [i for i in range(6) if i not in component_indices(components)]
    assert np.all(got[:, unestimated] == 0.0)


def test_stuck_joint_friction_is_not_taken_for_force(nominal, synth):
    """A joint held by 1.5 N m of friction: its stiction band moves the estimate to the others.

    (Joint 2 stuck: joint 1 and the other two pitch joints still span the force.)
    """
    d = _data(synth, nominal, stuck=(1,), bias=1.5)
    settled = d.t > 1.0
    errors = {}
    for band in ((), (2.0,)):
        est = make_estimator(nominal, EstimatorConfig(stiction_torque=band, tare_duration=0.1))
        w = est.update_batch(d.t, d.q, d.qd, d.effort)
        errors[band] = np.sqrt(np.mean(np.sum((w[settled, :3] - d.wrench[settled, :3]) ** 2,
                                              axis=1)))
    assert errors[()] > 1.0                   # the unmodelled friction reads as newtons
    assert errors[(2.0,)] < 0.3 * errors[()]


def test_a_slowly_sliding_joint_is_not_taken_for_stuck(nominal, synth):
    """The band weighs exp(-(qd / v)^2) on the stick velocity v (2 v_c), not the Stribeck one.

    Every joint creeps at 0.03 rad/s: above 2 v_c = 0.02 it slides (its friction is then the
    calibrated model's), though below the Stribeck velocity 0.05, where the band's old weight
    kept 70 % of it: the force's covariance was twice as large and flagged poorly determined.
    """
    t = np.arange(0.0, 0.8, 1e-3)
    rate = np.array([0.03, -0.03, 0.03, -0.03])
    q = CENTER + t[:, None] * rate
    qd = np.tile(rate, (len(t), 1))
    force = np.zeros((len(t), 6))
    force[t > 0.3, :3] = (2.0, -1.0, 3.0)
    d = synth.simulate(nominal, nominal, t, q, qd, np.zeros_like(q), force, jts_noise=0.05,
                       velocity_noise=0.001)
    config = EstimatorConfig(stiction_torque=(4.0,), tare_duration=0.05)
    results = {}
    for stick in (0.0, config.stribeck_velocity):
        est = make_estimator(nominal, config.replace(stick_velocity=stick))
        w = est.update_batch(d.t, d.q, d.qd, d.effort)
        e = est.update(d.t[-1] + 1e-3, d.q[-1], d.qd[-1], d.effort[-1])
        results[stick] = (est.stick_velocity(), e.flags, e.covariance_trace)
        assert np.sqrt(np.mean((w[t > 0.6, :3] - d.wrench[t > 0.6, :3]) ** 2)) < 0.2
    assert results[0.0][0] == pytest.approx(2.0 * config.coulomb_velocity)
    assert results[config.stribeck_velocity][0] == config.stribeck_velocity
    assert 'poorly_determined' not in results[0.0][1]
    assert 'poorly_determined' in results[config.stribeck_velocity][1]
    assert results[config.stribeck_velocity][2] > 2.0 * results[0.0][2]


def test_calibrated_coulomb_and_stribeck_size_the_band(nominal, synth):
    config = EstimatorConfig(calibration='startup', calibration_duration=0.5)
    est = make_estimator(nominal, config)
    terms = est.regressor.terms
    theta = np.zeros(est.p)
    start = {t: sum({'offset': 4, 'gravity': 16, 'inertia': 4, 'viscous': 4, 'coulomb': 4,
                     'stribeck': 4}[u] for u in terms[:terms.index(t)]) for t in terms}
    theta[start['coulomb']:start['coulomb'] + 4] = [1.5, 1.5, 1.0, -0.5]
    theta[start['stribeck']:start['stribeck'] + 4] = [0.75, 0.0, 0.5, 0.25]
    assert np.allclose(est._stiction(theta), np.array([2.25, 1.5, 1.5, 0.75]) ** 2 / 3.0)
    off = make_estimator(nominal, config.replace(stiction_uncertainty=False))
    assert np.all(off._stiction(theta) == 0.0)
    assert np.all(est._stiction(None) == 0.0)          # nothing calibrated: nothing assumed


def test_fz_only_uses_the_redundant_joints(nominal, synth):
    """components [fz] on a 4-joint arm: one unknown, known answer, the rest reported 0."""
    d = _data(synth, nominal, wrench=(0.0, 0.0, 3.0))
    est = make_estimator(nominal, EstimatorConfig(components=['fz'], tare_duration=0.1))
    w = est.update_batch(d.t, d.q, d.qd, d.effort)
    e = est.update(d.t[-1] + 1e-3, d.q[-1], d.qd[-1], d.effort[-1])
    assert list(e.estimated) == [False, False, True, False, False, False]
    settled = d.t > 1.0
    assert np.all(w[:, [0, 1, 3, 4, 5]] == 0.0)
    assert np.sqrt(np.mean((w[settled, 2] - 3.0) ** 2)) < 0.15
    assert e.covariance[2, 2] > 0.0 and e.covariance[0, 0] == 0.0


def test_poorly_determined_when_every_joint_may_stick(nominal, synth):
    """At rest with wide stiction bands no joint tells friction from force: flagged."""
    q = np.tile(CENTER, (400, 1))
    zero = np.zeros_like(q)
    effort = nominal.gravity_torques(q)
    t = np.arange(400) * 1e-3
    config = EstimatorConfig(stiction_torque=(2.0,), tare_duration=0.05)
    est = make_estimator(nominal, config)
    flags = [est.update(t[k], q[k], zero[k], effort[k]).flags for k in range(400)]
    assert 'poorly_determined' in flags[-1]
    # With stiction_memory the friction of a joint stuck for K samples counts as one unknown:
    # the force's covariance keeps growing instead of settling.
    traces = {}
    for memory in (False, True):
        est = make_estimator(nominal, config.replace(stiction_memory=memory))
        for k in range(400):
            e = est.update(t[k], q[k], zero[k], effort[k])
        traces[memory] = e.covariance_trace
        # ... naming each component whose own std is above uncertain_force_std.
        std = np.sqrt(np.diagonal(e.covariance)[:3])
        named = {f'uncertain_{name}' for name, s in zip(('fx', 'fy', 'fz'), std, strict=True)
                 if s > config.uncertain_force_std}
        assert named == {f for f in e.flags if f.startswith('uncertain_')}
        assert bool(named) == memory   # the fresh draw: the trace only; memory: each grows
    assert traces[True] > 3.0 * traces[False]
    moving = _data(synth, nominal)
    est = make_estimator(nominal, EstimatorConfig(tare_duration=0.05))
    for k in range(600):
        e = est.update(moving.t[k], moving.q[k], moving.qd[k], moving.effort[k])
    assert 'poorly_determined' not in e.flags and e.valid


def test_components_option():
    assert component_indices(('force',)) == (0, 1, 2)
    assert component_indices(('wrench',)) == (0, 1, 2, 3, 4, 5)
    assert component_indices(('tz', 'fz')) == (2, 5)
    assert EstimatorConfig.from_dict({'components': 'force'}).components == ('force',)
    assert EstimatorConfig.from_dict({'components': ['fz']}).components == ('fz',)
    for bad in (['fq'], ['fz', 'fz'], [], ['force', 'fz']):
        with pytest.raises(ValueError, match='components'):
            EstimatorConfig.from_dict({'components': bad})
    with pytest.raises(ValueError, match='stiction_torque'):
        EstimatorConfig.from_dict({'stiction_torque': [-1.0]})


@pytest.mark.parametrize('sliding', [0.0, 0.9])
def test_the_calibrations_stiction_band_sizes_the_band_and_is_saved(nominal, synth, sliding,
                                                                    monkeypatch, tmp_path):
    # With the reversal test (calibration.SLIDING) the calibration fits the stiction band apart
    # from theta (FitReport.stiction_band): the kalman (and so the contact detector) take it,
    # and the calibration file carries it as stiction_torque, so a loaded file gives the same
    # band. Without it the band is theta's Coulomb + Stribeck and nothing extra is saved.
    from ssarm_force_estimator.estimation import calibration
    from ssarm_force_estimator.estimation.calibration_file import (
        apply_calibration_file,
        calibration_parameters,
        write_calibration_file,
    )
    from ssarm_force_estimator.estimation.contact import stiction_band

    monkeypatch.setattr(calibration, 'SLIDING', sliding)
    t, q, qd, qdd = synth.sines(nominal.n, 4.0, center=CENTER)
    free = synth.simulate(nominal, nominal, t, q, qd, qdd, np.zeros((len(t), 6)),
                          jts_noise=0.01, velocity_noise=1e-3, friction=(0.4, 0.3))
    est = make_estimator(nominal, EstimatorConfig(calibration='startup',
                                                  calibration_duration=3.5))
    est.update_batch(free.t, free.q, free.qd, free.effort)
    assert est.calibrated
    report = est.fit.report
    params = calibration_parameters(est)
    if sliding:
        band = report.stiction_band
        assert band is not None and np.all(np.isfinite(band)) and np.all(band >= 0.0)
        assert np.allclose(est.fitted_stiction, band)
        assert np.allclose(est.stiction_variance, band ** 2 / 3.0)
        assert np.allclose(stiction_band(est), band)
        assert np.allclose(params['stiction_torque'], band)
        path = write_calibration_file(tmp_path / 'cal.yaml', params)
        loaded = make_estimator(nominal, apply_calibration_file(path, EstimatorConfig(),
                                                                nominal))
        assert np.allclose(loaded.stiction_variance, est.stiction_variance)
        # A band the user set is theirs: kept, not replaced by the fit's.
        own = make_estimator(nominal, est.config.replace(stiction_torque=(1.0,) * nominal.n))
        own.fitted_stiction = band
        assert np.allclose(own._stiction(est.theta), 1.0 / 3.0)
    else:
        assert report.stiction_band is None and est.fitted_stiction is None
        assert 'stiction_torque' not in params
        assert np.allclose(est.stiction_variance, est._stiction(est.theta))
