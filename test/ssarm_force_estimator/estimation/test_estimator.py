"""Common estimator behaviour: update == update_batch, time line, bad rows, calibration, chains."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ssarm_force_estimator.estimation import METHODS, EstimatorConfig, make_estimator
from ssarm_force_estimator.model import RobotModel

pytestmark = pytest.mark.filterwarnings('ignore:paper method')


def _data(synth, nominal, duration=1.2, **kw):
    center = np.array([0.0, 0.5, -1.2, -1.0])
    t, q, qd, qdd = synth.sines(nominal.n, duration, speed=2.0, center=center)
    return synth.simulate(nominal, synth.perturbed(nominal), t, q, qd, qdd,
                          synth.force_profile(t, 0.3), jts_noise=0.05, velocity_noise=0.001,
                          **kw)


@pytest.mark.parametrize('method', METHODS)
@pytest.mark.parametrize('calibration', ['off', 'startup'])
def test_update_batch_equals_update_loop(nominal, method, calibration, synth):
    d = _data(synth, nominal)
    # Bad rows and time-line events inside the data.
    effort = d.effort.copy()
    effort[100, 2] = np.nan
    stamps = d.t.copy()
    stamps[500:] += 0.2                 # a gap: filters restart
    stamps[900] = stamps[899]           # a repeated stamp: skipped
    config = EstimatorConfig(method=method, calibration=calibration, calibration_duration=0.25,
                             tare_duration=0.05)
    loop = make_estimator(nominal, config)
    expected = []
    for k in range(len(stamps)):
        try:
            expected.append(loop.update(stamps[k], d.q[k], d.qd[k], effort[k]).wrench)
        except ValueError:
            expected.append(expected[-1] if expected else np.zeros(6))
    batch = make_estimator(nominal, config)
    # In uneven chunks, so that state carried between calls is exercised too.
    cuts = [0, 1, 57, 300, 301, 760, len(stamps)]
    got = np.concatenate([batch.update_batch(stamps[a:b], d.q[a:b], d.qd[a:b], effort[a:b])
                          for a, b in itertools.pairwise(cuts)])
    assert np.allclose(got, np.array(expected), atol=1e-8, rtol=1e-8)
    assert np.all(np.isfinite(got))


@pytest.mark.parametrize(('calibration', 'frame'),
                         [('off', 'base'), ('startup', 'base'), ('startup', 'tool')])
def test_fused_steady_run_equals_general_path(nominal, calibration, frame, synth, monkeypatch):
    d = _data(synth, nominal)
    config = EstimatorConfig(method='kalman', calibration=calibration, calibration_duration=0.25,
                             tare_duration=0.05, frame=frame)
    cuts = list(range(0, len(d.t), 97)) + [len(d.t)]

    def run(est):
        return np.concatenate([est.update_batch(d.t[a:b], d.q[a:b], d.qd[a:b], d.effort[a:b])
                               for a, b in itertools.pairwise(cuts)])

    fused = make_estimator(nominal, config)
    taken = []
    steady = fused._steady_run
    monkeypatch.setattr(fused, '_steady_run', lambda *args: taken.append(1) or steady(*args))
    got = run(fused)
    general = make_estimator(nominal, config)
    monkeypatch.setattr(general, '_steady_run', lambda *args: None)
    expected = run(general)
    assert len(taken) > len(cuts) // 2         # most chunks ran fused
    assert np.allclose(got, expected, atol=1e-10, rtol=1e-10)
    assert np.allclose(fused._p, general._p, atol=1e-14)


def test_update_rejects_bad_samples_without_changing_state(nominal, synth):
    est = make_estimator(nominal, EstimatorConfig(method='sise'))
    q = np.array([0.3, 0.8, -1.4, -1.2])
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    first = est.update(0.0, q, zero, g)
    with pytest.raises(ValueError, match='non-finite'):
        est.update(0.001, q, zero, np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match='shape'):
        est.update(0.001, q[:3], zero, g)
    with pytest.raises(ValueError, match='repeats'):
        est.update(0.0, q, zero, g)
    assert est.stamp == first.stamp
    e = est.update(0.001, q, zero, g)
    assert np.all(np.isfinite(e.wrench))
    # A stamp going backwards resets (as a bag replayed from the start would).
    resets = est.resets
    e = est.update(0.0, q, zero, g)
    assert 'reset' in e.flags and est.resets == resets + 1


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize('where', ['stamp', 'q', 'qd', 'effort'])
def test_update_rejects_every_non_finite_value(nominal, where, bad):
    est = make_estimator(nominal, EstimatorConfig(method='kalman'))
    q = np.array([0.3, 0.8, -1.4, -1.2])
    vectors = {'q': q, 'qd': np.zeros(4), 'effort': nominal.gravity_torques(q)}
    first = est.update(0.0, **vectors)
    for joint in range(4):
        bad_vectors = dict(vectors)
        stamp = 0.001
        if where == 'stamp':
            stamp = bad
        else:
            bad_vectors[where] = vectors[where].copy()
            bad_vectors[where][joint] = bad
        with pytest.raises(ValueError, match='non-finite'):
            est.update(stamp, **bad_vectors)
    assert est.stamp == first.stamp
    # Any array-like of n values per vector is a sample (a column, a row, a list).
    e = est.update(0.001, q.reshape(4, 1), list(vectors['qd']), vectors['effort'][None])
    assert np.all(np.isfinite(e.wrench)) and e.stamp == 0.001


def test_tare_zeroes_a_constant_bias(nominal, synth):
    est = make_estimator(nominal, EstimatorConfig(method='momentum_observer', tare_duration=0.0))
    q = np.array([0.3, 0.8, -1.4, -1.2])
    zero = np.zeros(4)
    g = nominal.gravity_torques(q) + np.array([0.0, 0.3, -0.2, 0.1])   # sensor bias
    for k in range(100):
        e = est.update(k * 1e-3, q, zero, g)
    assert np.allclose(e.wrench, 0.0, atol=1e-9)          # start-up tare took the bias
    force = np.array([0.0, 4.0, -3.0])
    tau = g - nominal.jacobian(q)[:3].T @ force
    for k in range(100, 300):
        e = est.update(k * 1e-3, q, zero, tau)
    assert np.allclose(e.wrench[:3], force, atol=1e-3)
    est.tare()
    e = est.update(0.3, q, zero, tau)
    assert np.allclose(e.wrench, 0.0, atol=1e-3)


def test_a_requested_tare_averages_tare_request_duration_the_start_up_tare_duration(nominal):
    est = make_estimator(nominal, EstimatorConfig(method='momentum_observer', tare_duration=0.01,
                                                  tare_request_duration=0.2))
    assert est.tare_request_duration == 0.2
    q = np.array([0.3, 0.8, -1.4, -1.2])
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    jt = nominal.jacobian(q)[:3].T
    for k in range(20):   # the start-up tare: 10 samples
        e = est.update(k * 1e-3, q, zero, g)
    assert np.allclose(e.wrench, 0.0, atol=1e-9)
    # A requested tare averages 0.2 s: half of it with one bias, half with another.
    est.tare()
    for k in range(20, 120):
        est.update(k * 1e-3, q, zero, g - jt @ np.array([0.0, 0.0, 2.0]))
    for k in range(120, 221):
        e = est.update(k * 1e-3, q, zero, g)
    # Zeroed on the mean of the window (1 N), not on its last samples (0 N) or its first (2 N).
    assert e.wrench[2] == pytest.approx(-1.0, abs=0.05)
    # 0: the start-up tare's duration.
    other = make_estimator(nominal, EstimatorConfig(method='momentum_observer',
                                                    tare_duration=0.05))
    assert other.tare_request_duration == 0.05
    with pytest.raises(ValueError, match='tare_request_duration'):
        EstimatorConfig(tare_request_duration=-1.0)


def test_free_motion_calibration_learns_friction_and_bias(nominal, synth):
    """Calibrate on free motion, then estimate a force under mass error, friction and bias."""
    t, q, qd, qdd = synth.sines(4, 6.0, speed=2.0, center=np.array([0.0, 0.5, -1.2, -1.0]))
    true = synth.perturbed(nominal, 1.1, com_shift=0.01)
    kw = dict(jts_noise=0.02, friction=(0.8, 0.6), bias=0.2)
    free = synth.simulate(nominal, true, t, q, qd, qdd, np.zeros((len(t), 6)), seed=1, **kw)
    loaded = synth.simulate(nominal, true, t, q, qd, qdd, synth.force_profile(t, 0.5), seed=2,
                            **kw)
    errors = {}
    for mode in ('off', 'manual'):
        est = make_estimator(nominal, EstimatorConfig(method='sise', calibration=mode))
        if mode == 'manual':
            est.set_calibrating(True)
            est.update_batch(free.t, free.q, free.qd, free.effort)
            est.set_calibrating(False)
            assert est.calibrated
        w = est.update_batch(loaded.t, loaded.q, loaded.qd, loaded.effort)
        keep = loaded.t > 0.8
        err = w[keep, :3] - loaded.wrench[keep, :3]
        errors[mode] = float(np.sqrt((err**2).sum(1).mean()))
    assert errors['off'] > 1.0
    assert errors['manual'] < 0.3 * errors['off'] and errors['manual'] < 0.5


def test_tool_frame_rotates_the_wrench(nominal, synth):
    d = _data(synth, nominal, duration=0.6)
    base = make_estimator(nominal, EstimatorConfig(method='momentum_observer'))
    tool = make_estimator(nominal, EstimatorConfig(method='momentum_observer', frame='tool'))
    wb = base.update_batch(d.t, d.q, d.qd, d.effort)
    wt = tool.update_batch(d.t, d.q, d.qd, d.effort)
    rot = nominal.fk(d.q)[:, :3, :3]
    assert np.allclose(np.einsum('kij,kj->ki', rot, wt[:, :3]), wb[:, :3], atol=1e-9)
    e = tool.update(d.t[-1] + 1e-3, d.q[-1], d.qd[-1], d.effort[-1])
    assert e.frame == 'tool'


@pytest.mark.parametrize('method', ['sise', 'kalman', 'momentum_observer'])
def test_any_chain_full_wrench_on_six_joints(method, synth):
    """A generic 6-joint URDF: all six wrench components, noise-free known answer."""
    model = RobotModel.from_urdf(synth.chain_urdf(6), 'base_link', 'tip')
    t = np.arange(0.0, 1.5, 1e-3)
    center = np.array([0.2, 0.6, 0.4, -0.5, 0.7, 0.3])
    q = center + 0.05 * np.sin(2 * np.pi * 0.5 * t)[:, None]
    qd = 0.05 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)[:, None] * np.ones(6)
    qdd = -0.05 * (2 * np.pi * 0.5) ** 2 * np.sin(2 * np.pi * 0.5 * t)[:, None] * np.ones(6)
    wrench = np.zeros((len(t), 6))
    wrench[t > 0.5] = [3.0, -2.0, 4.0, 0.3, -0.2, 0.1]
    d = synth.simulate(model, model, t, q, qd, qdd, wrench)
    est = make_estimator(model, EstimatorConfig(method=method, components='wrench',
                                                singular_threshold=0.01))
    w = est.update_batch(d.t, d.q, d.qd, d.effort)
    # kalman's random-walk prior (tuned for the simulator's noise) settles later after the step.
    settled = t > (1.1 if method == 'kalman' else 0.8)
    assert np.allclose(w[settled], wrench[settled], atol=0.05)
    with pytest.raises(ValueError, match='observable'):
        make_estimator(RobotModel.from_urdf(synth.chain_urdf(4), 'base_link', 'tip'),
                       EstimatorConfig(components='wrench'))


def test_sign_convention_force_on_tool(nominal, synth):
    """A downward push of the environment on the tool (F_z < 0) is estimated as F_z < 0."""
    q = np.array([0.0, 0.5, -1.2, -1.0])
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    push = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    # Eq. 1 at rest: tau_JTS = G(q) - J^T F_ext.
    tau = g - nominal.jacobian(q).T @ push
    est = make_estimator(nominal, EstimatorConfig(method='momentum_observer', tare_duration=0.0))
    est.update(0.0, q, zero, g)
    for k in range(1, 200):
        e = est.update(k * 1e-3, q, zero, tau)
    assert e.wrench[2] == pytest.approx(-5.0, abs=1e-3)
