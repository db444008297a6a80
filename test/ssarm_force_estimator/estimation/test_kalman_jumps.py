"""kalman: force jumps detected from the innovation, torque transients as model uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.kalman import chi_square_quantile
from ssarm_force_estimator.estimation.kernels import torque_transient_variance

CENTER = np.array([0.0, 0.5, -1.2, -1.0])
STEP_AT = 0.5


def test_chi_square_quantile_known_values():
    """Tables: chi2(1) 0.05 3.841, chi2(3) 0.05 7.815, chi2(4) 1e-5 28.473, chi2(7) 0.01 18.475."""
    for dof, tail, expected in ((1, 0.05, 3.8415), (3, 0.05, 7.8147), (4, 1e-5, 28.4733),
                                (7, 0.01, 18.4753), (6, 1e-3, 22.4577)):
        assert chi_square_quantile(dof, tail) == pytest.approx(expected, abs=2e-4)


def test_torque_transient_variance_holds_and_decays():
    """(c hold)^2, hold = max(d, exp(-dt / T) hold), d = min(|d tau|, |d (M qdd)|), carried."""
    count = 8
    tau = np.zeros((count, 2))
    tau[2] = [3.0, 4.0]              # |d tau| = 5 at samples 2 and 3 ...
    tau[5:] = [6.0, 8.0]             # ... and 10 at sample 5, where the link does not react
    qd = np.zeros((count, 2))
    qd[2:, 0] = 0.03                 # qdd 30 at sample 2 only: |d (M qdd)| = 30 at 2 and 3
    mass = np.broadcast_to(np.eye(2), (count, 2, 2)).copy()
    dt = np.full(count, 1e-3)

    def fresh():
        state = np.full(7, np.nan)
        state[6] = 0.0
        return state

    state = fresh()
    out = torque_transient_variance(tau, qd, mass, dt, 0.2, 0.01, state)
    decay = np.exp(-0.1)
    hold = np.array([0.0, 0.0, 5.0, 5.0, *(5.0 * decay ** np.arange(1, 5))])
    assert np.allclose(out, (0.2 * hold) ** 2)
    again = fresh()
    parts = [torque_transient_variance(tau[a:b], qd[a:b], mass[a:b], dt[a:b], 0.2, 0.01, again)
             for a, b in ((0, 2), (2, 3), (3, count))]
    assert np.allclose(np.concatenate(parts), out) and np.allclose(again, state)


def _step_data(synth, nominal, wrench=(6.0, -4.0, 8.0), duration=1.2):
    """Joint sines; the wrench steps from zero at STEP_AT (a contact made)."""
    t, q, qd, qdd = synth.sines(nominal.n, duration, speed=2.0, center=CENTER)
    force = np.zeros((len(t), 6))
    force[t >= STEP_AT, :3] = wrench
    return synth.simulate(nominal, nominal, t, q, qd, qdd, force, jts_noise=0.05,
                          velocity_noise=0.001)


def _run(nominal, d, **overrides):
    est = make_estimator(nominal, EstimatorConfig(tare_duration=0.05, **overrides))
    return est.update_batch(d.t, d.q, d.qd, d.effort)[:, :3], est


def _settling_samples(estimate, d, within=0.2):
    """Samples from the step until the error stays within `within` of the step's size."""
    k0 = int(np.searchsorted(d.t, STEP_AT))
    size = np.linalg.norm(d.wrench[k0, :3])
    bad = np.flatnonzero(np.linalg.norm(estimate[k0:] - d.wrench[k0:, :3], axis=1)
                         > within * size)
    return 0 if bad.size == 0 else int(bad[-1]) + 1


def test_a_force_step_is_followed_within_a_few_samples(nominal, synth):
    """With detection the step is followed in a few ms, against tens without; same noise."""
    d = _step_data(synth, nominal)
    on, est = _run(nominal, d)
    off, _ = _run(nominal, d, jump_detection=False)
    fast, slow = _settling_samples(on, d), _settling_samples(off, d)
    assert fast <= 5 and slow >= 4 * fast + 10, (fast, slow)
    assert 1 <= est.jumps <= 3      # the step, not the noise
    # Between steps (before the step after the tare, and 0.1 s after it) no more noise.
    for lo, hi in ((0.1, STEP_AT), (STEP_AT + 0.1, d.t[-1] + 1.0)):
        keep = (d.t >= lo) & (d.t < hi)
        rms_on = np.sqrt(np.mean(np.sum((on[keep] - d.wrench[keep, :3]) ** 2, axis=1)))
        rms_off = np.sqrt(np.mean(np.sum((off[keep] - d.wrench[keep, :3]) ** 2, axis=1)))
        assert rms_on <= 1.02 * rms_off, (lo, rms_on, rms_off)


def test_no_jump_without_a_step(nominal, synth):
    """A constant force under the sensor noise: no jump fires, the estimate is the plain one."""
    d = _step_data(synth, nominal, wrench=(0.0, 0.0, 0.0), duration=1.5)
    on, est = _run(nominal, d)
    off, _ = _run(nominal, d, jump_detection=False)
    assert est.jumps == 0
    assert np.array_equal(on, off)


def test_a_noise_outlier_is_not_published(nominal, synth):
    """A one-sample velocity outlier (20 sigma: NIS ~ 400 >> 28.5) fires the first test only.

    Its jump branch is dropped at the next sample (that innovation does not agree), so the
    estimate is the plain filter's, sample for sample: no spike (docs/estimator.md 2d).
    """
    d = _step_data(synth, nominal, wrench=(0.0, 0.0, 0.0), duration=1.0)
    k = int(np.searchsorted(d.t, 0.6))
    d.qd[k, 1] += 0.02
    on, est = _run(nominal, d)
    off, _ = _run(nominal, d, jump_detection=False)
    assert est.jumps == 0
    assert np.array_equal(on, off)
    # The same outlier published at once (the first test alone) would be a spike of newtons.
    assert np.abs(off[k]).max() < 1.0


def test_a_torque_transient_is_not_a_jump(nominal, synth):
    """A torque burst the model's inertia explains only to 80 % is no jump (transient model).

    5 ms of torque that accelerates the links, like a backlash impact (docs/estimator.md 2d):
    without the transient uncertainty it is taken for a jump of the force, with it not.
    """
    t, q, qd, qdd = synth.sines(nominal.n, 1.0, speed=2.0, center=CENTER)
    burst = (t >= 0.6) & (t < 0.605)
    kick = np.array([0.0, 30.0, -10.0, 0.0])
    extra = np.zeros_like(qdd)
    extra[burst] = np.linalg.solve(nominal.mass_matrix(q[burst]), 0.8 * kick)
    dt = t[1] - t[0]
    qd_extra = np.cumsum(extra, axis=0) * dt
    q, qd, qdd = q + np.cumsum(qd_extra, axis=0) * dt, qd + qd_extra, qdd + extra
    d = synth.simulate(nominal, nominal, t, q, qd, qdd, np.zeros((len(t), 6)), jts_noise=0.05,
                       velocity_noise=0.001)
    d.effort[burst] += 0.2 * kick     # the measured torque: the whole kick
    plain_force, plain = _run(nominal, d, transient_uncertainty=0.0)
    force, est = _run(nominal, d)
    assert plain.jumps >= 1 and est.jumps == 0
    after = (t >= 0.6) & (t < 0.65)
    assert np.abs(force[after]).max() < np.abs(plain_force[after]).max()


@pytest.mark.parametrize('components', [('force',), ('fz',)])
def test_update_equals_batch_and_fused_with_jumps(nominal, synth, components):
    d = _step_data(synth, nominal)
    config = EstimatorConfig(tare_duration=0.05, components=components)
    loop = make_estimator(nominal, config)
    expected = np.array([loop.update(d.t[k], d.q[k], d.qd[k], d.effort[k]).wrench
                         for k in range(len(d.t))])
    assert loop.jumps >= 1
    cuts = [0, 1, 57, 300, 499, 500, 501, 760, len(d.t)]
    batch = make_estimator(nominal, config)
    got = synth.in_pieces(batch, d, cuts)
    assert np.allclose(got, expected, atol=1e-8, rtol=1e-8)
    general = make_estimator(nominal, config)
    general._steady_run = lambda *args: None
    slow = synth.in_pieces(general, d, cuts)
    assert np.allclose(got, slow, atol=1e-10, rtol=1e-10)
    assert batch.jumps == general.jumps == loop.jumps


def test_jump_settings_are_validated():
    with pytest.raises(ValueError, match='jump_false_alarm'):
        EstimatorConfig(jump_false_alarm=0.0)
    with pytest.raises(ValueError, match='jump_force_std'):
        EstimatorConfig(jump_force_std=-1.0)
    with pytest.raises(ValueError, match='transient_uncertainty'):
        EstimatorConfig(transient_uncertainty=-0.1)
    with pytest.raises(ValueError, match='jump_consistency_time'):
        EstimatorConfig(jump_consistency_time=0.0)
    with pytest.raises(ValueError, match='jump_confirm_false_alarm'):
        EstimatorConfig(jump_confirm_false_alarm=0.5)


def test_a_chronically_inconsistent_model_is_not_a_train_of_jumps(nominal, synth):
    """Velocity noise set 100x too small: the running mean of the NIS raises the threshold."""
    d = _step_data(synth, nominal, wrench=(0.0, 0.0, 0.0), duration=1.5)
    wrong = dict(velocity_variance=(1e-8,), learn_velocity_noise=False)
    _, adaptive = _run(nominal, d, **wrong)
    _, fixed = _run(nominal, d, jump_consistency_time=1e9, **wrong)
    # (confirmed jumps: 922 before the next-sample confirmation, 83 with it, 3 with both)
    assert fixed.jumps > 50 and adaptive.jumps < 0.1 * fixed.jumps, (adaptive.jumps,
                                                                      fixed.jumps)
