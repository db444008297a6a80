"""calibration: online: the null-space projection, convergence in use, refusals, determinism."""

from __future__ import annotations

import functools
import gc
import os

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.online_calibration import null_space_projector
from ssarm_force_estimator.model import RobotModel

# learn_disturbance_noise off: since 1eea302 the 1 s start-up fit's learned disturbance level
# makes the start-up estimate on this chain worse than none (16.9 vs 7.0 N; 2.7 N before), and
# the online refits start from that fit; the noise levels are not learned online anyway.
ONLINE = dict(calibration='online', calibration_duration=1.0, base_link='base_link',
              tip_link='tip', learn_disturbance_noise=False)


@pytest.fixture(scope='module')
def chain7(synth):
    return RobotModel.from_urdf(synth.chain_urdf(7), 'base_link', 'tip')


def _use(synth, nominal, true, duration, seed=0):
    """Free motion with intermittent pushes at the tool (1 s bumps of ~6 N every 3 s)."""
    n = nominal.n
    t, q, qd, qdd = synth.sines(n, duration, speed=1.5, center=np.array(
        [0.0, 0.4, -0.9, 0.6, 0.3, -0.5, 0.2])[:n])
    wrench = np.zeros((t.shape[0], 6))
    rng = np.random.default_rng(seed)
    for begin in np.arange(2.0, duration - 1.0, 3.0):
        phase = t - begin
        bump = np.where((phase > 0.0) & (phase < 1.0), np.sin(np.pi * phase) ** 2, 0.0)
        direction = rng.normal(size=3)
        wrench[:, :3] += 6.0 * bump[:, None] * direction / np.linalg.norm(direction)
    return synth.simulate(nominal, true, t, q, qd, qdd, wrench, jts_noise=0.01,
                          velocity_noise=1e-3, friction=(0.4, 0.3), bias=0.1, seed=seed)


def _rmse(estimate, data, start):
    keep = data.t >= start
    return float(np.sqrt(np.mean(np.sum((estimate[keep, :3] - data.wrench[keep, :3]) ** 2,
                                        axis=1))))


def test_the_null_space_projection_removes_a_known_contact_force_exactly(chain7):
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, (20, 7))
    jac = chain7.jacobian(q)[:, :3, :]
    proj = null_space_projector(jac)
    force = rng.normal(0.0, 10.0, (20, 3))
    contact = np.einsum('kji,kj->ki', jac, force)                    # J^T F
    assert np.abs(np.einsum('kij,kj->ki', proj, contact)).max() < 1e-12
    assert np.allclose(proj, np.swapaxes(proj, -1, -2))                # a projector
    assert np.allclose(proj @ proj, proj)
    assert np.allclose(np.trace(proj, axis1=1, axis2=2), 4.0)          # 4 of 7 directions
    # Through the online equations: a contact sample's target Y theta - J^T F becomes
    # N Y theta (the force drops out), a free one is used whole.
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    online = est.online
    qd = rng.normal(0.0, 0.5, (20, 7))
    qdd = rng.normal(0.0, 1.0, (20, 7))
    y = np.concatenate([online.regressor(q, qd, qdd), online.regressor.shapes(qd)], axis=-1)
    theta = rng.normal(0.0, 0.1, y.shape[-1])
    target = y @ theta - contact
    near = np.arange(20) % 2 == 0
    ly, tgt = online.equations(q, qd, qdd, target, y, near)
    assert np.allclose(tgt[near], ly[near] @ theta, atol=1e-9)
    assert np.array_equal(tgt[~near], target[~near]) and np.array_equal(ly[~near], y[~near])
    online.close()


def test_online_calibration_converges_in_use_from_the_nominal_model(chain7, synth):
    true = synth.perturbed(chain7, 1.1, com_shift=0.01)
    data = _use(synth, chain7, true, 16.0)
    none = make_estimator(chain7, EstimatorConfig(**{**ONLINE, 'calibration': 'off'}))
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    online_estimate = est.update_batch(data.t, data.q, data.qd, data.effort)
    assert np.all(np.isfinite(online_estimate))
    assert est.online.accepted >= 3 and not est.online.errors
    assert 0.1 < est.online.contact_share() < 0.9     # both kinds of equations were used
    err_none = _rmse(none.update_batch(data.t, data.q, data.qd, data.effort), data, 10.0)
    err_startup = _rmse(make_estimator(chain7, EstimatorConfig(**{
        **ONLINE, 'calibration': 'startup'})).update_batch(data.t, data.q, data.qd,
                                                          data.effort), data, 10.0)
    err_online = _rmse(online_estimate, data, 10.0)
    assert err_online < 0.2 * err_none, (err_online, err_none)
    assert err_online < err_startup, (err_online, err_startup)
    est.online.close()


def test_a_fit_breaking_physical_consistency_is_refused_and_the_last_good_model_kept(
        chain7, synth):
    true = synth.perturbed(chain7, 1.1, com_shift=0.01)
    data = _use(synth, chain7, true, 10.0, seed=1)
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    half = data.t.shape[0] // 2
    est.update_batch(data.t[:half], data.q[:half], data.qd[:half], data.effort[:half])
    assert est.online.accepted >= 1
    good = est.theta.copy()
    accepted = est.online.accepted
    est.online.wait()
    # An "indefinite M(q)": sum(theta) diag(-1, 1, ..., 1), for any theta not summing to 0
    # (picklable: the check runs in the worker process, which cannot import this module).
    sign = np.diag(np.r_[-1.0, np.ones(chain7.n - 1)])[None]
    indefinite = functools.partial(np.einsum, 'kij,p->kij', sign)
    est.online.configure_worker('_mass_matrices', indefinite)
    rest = est.update_batch(data.t[half:], data.q[half:], data.qd[half:], data.effort[half:])
    assert est.online.refits > accepted and est.online.accepted == accepted
    assert 'refused' in est.calibration_message
    assert 'positive definite' in est.calibration_message
    assert np.array_equal(est.theta, good)
    assert np.all(np.isfinite(rest))
    est.online.close()


def test_online_estimates_depend_on_the_data_only(chain7, synth):
    true = synth.perturbed(chain7, 1.1, com_shift=0.01)
    data = _use(synth, chain7, true, 5.0, seed=2)
    data.effort[1500, 2] = np.nan                   # a bad row is skipped alike
    config = EstimatorConfig(**{**ONLINE, 'online_calibration_period': 0.5})
    batch = make_estimator(chain7, config)
    out_batch = batch.update_batch(data.t, data.q, data.qd, data.effort)
    loop = make_estimator(chain7, config)
    rows = []
    for k in range(data.t.shape[0]):
        try:
            rows.append(loop.update(data.t[k], data.q[k], data.qd[k], data.effort[k]).wrench)
        except ValueError:
            rows.append(rows[-1])
    assert batch.online.accepted >= 1
    assert np.array_equal(out_batch, np.array(rows))
    assert np.all(np.isfinite(out_batch))
    batch.online.close()
    loop.online.close()


def test_the_worker_process_stops_on_close_and_with_the_estimator(chain7, synth):
    data = _use(synth, chain7, synth.perturbed(chain7, 1.1, com_shift=0.01), 3.0, seed=3)
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    process = est.online._process
    assert process.is_alive() and process.pid != os.getpid()   # its own interpreter, own GIL
    est.update_batch(data.t[:2000], data.q[:2000], data.qd[:2000], data.effort[:2000])
    est.close()
    assert not process.is_alive() and not est.online.running
    est.close()                                                 # idempotent
    rest = est.update_batch(data.t[2000:], data.q[2000:], data.qd[2000:], data.effort[2000:])
    assert np.all(np.isfinite(rest))                           # runs on, no more learning
    # Dropped without close(): collected, its process stops too.
    other = make_estimator(chain7, EstimatorConfig(**ONLINE))
    process = other.online._process
    del other
    gc.collect()
    process.join(10.0)
    assert not process.is_alive()


def test_a_dead_worker_leaves_the_last_good_model_and_says_why(chain7, synth):
    data = _use(synth, chain7, synth.perturbed(chain7, 1.1, com_shift=0.01), 6.0, seed=4)
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    half = data.t.shape[0] // 2
    est.update_batch(data.t[:half], data.q[:half], data.qd[:half], data.effort[:half])
    theta = est.theta.copy()
    est.online._process.kill()
    est.online._process.join(10.0)
    rest = est.update_batch(data.t[half:], data.q[half:], data.qd[half:], data.effort[half:])
    assert np.all(np.isfinite(rest)) and np.array_equal(est.theta, theta)
    assert 'worker process ended' in est.calibration_message
    assert not est.online.running


def test_refits_taken_when_ready_do_not_wait_and_still_switch_the_model(chain7, synth):
    data = _use(synth, chain7, synth.perturbed(chain7, 1.1, com_shift=0.01), 8.0, seed=5)
    est = make_estimator(chain7, EstimatorConfig(**ONLINE))
    est.online.wait_for_refits = False        # as the node
    first = est.update_batch(data.t[:-1000], data.q[:-1000], data.qd[:-1000],
                             data.effort[:-1000])
    est.online.wait()                         # the worker has caught up: its answers are in
    rest = est.update_batch(data.t[-1000:], data.q[-1000:], data.qd[-1000:],
                            data.effort[-1000:])
    assert est.online.refits >= 1 and est.online.accepted >= 1 and not est.online.errors
    assert np.all(np.isfinite(first)) and np.all(np.isfinite(rest))
    est.close()


def test_online_settings_are_checked():
    assert EstimatorConfig(calibration='online').calibration == 'online'
    for key, value in (('online_calibration_window', 0.0), ('online_calibration_period', -1.0),
                       ('online_calibration_guard', float('nan'))):
        with pytest.raises(ValueError, match=key):
            EstimatorConfig(**{key: value})
