"""Contact detection core: hysteresis, thresholds from the noise settings, the stiction band."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.contact import (
    ContactDetector,
    cusum_height,
    inertia_bound,
    residual_noise_std,
    stiction_band,
    torque_thresholds,
    whitening_pole,
)
from ssarm_force_estimator.estimation.filters import lowpass_alpha


def test_hysteresis_on_the_joint_torques_and_on_the_force() -> None:
    detector = ContactDetector(5.0, [1.0, 2.0], release=0.5)
    assert not detector.update(0.000, 0.0, [0.9, -1.9])         # below both thresholds
    assert detector.update(0.001, 0.0, [0.0, -2.1])             # one joint above: contact
    assert detector.update(0.002, 0.0, [0.6, 0.0])              # above release (0.5): holds
    assert detector.update(0.003, 3.0, [0.0, 0.0])              # |F| above 2.5: holds
    assert not detector.update(0.004, 2.4, [0.4, -0.9])         # all below release: ends
    assert detector.update(0.005, 5.1, [0.0, 0.0])              # the force alone starts one
    detector.reset()
    assert not detector.in_contact


def test_min_duration_ignores_short_bursts() -> None:
    detector = ContactDetector(5.0, [1.0], release=0.5, min_duration=0.005)
    stamps = np.arange(20) * 1e-3
    burst = np.where((stamps >= 0.002) & (stamps < 0.006), 2.0, 0.0)   # 4 ms
    assert not detector.update_batch(stamps, np.zeros(20), burst[:, None]).any()
    push = np.where(stamps >= 0.002, 2.0, 0.0)
    flags = detector.update_batch(stamps, np.zeros(20), push[:, None])
    assert flags.argmax() == 7                 # 5 ms after it began (2 ms)


def test_batch_equals_one_sample_at_a_time() -> None:
    rng = np.random.default_rng(0)
    stamps = np.arange(2000) * 1e-3
    force = np.abs(rng.normal(0.0, 2.0, 2000))
    torque = rng.normal(0.0, 0.6, (2000, 3))
    qd = rng.normal(0.0, 0.1, (2000, 3))
    make = lambda: ContactDetector(4.0, [1.0, 1.2, 0.8], 0.6, 0.002, [0.5, 0.0, 0.3])  # noqa: E731
    one = make()
    expected = [one.update(t, f, tau, v)
                for t, f, tau, v in zip(stamps, force, torque, qd, strict=True)]
    assert make().update_batch(stamps, force, torque, qd).tolist() == expected
    assert 0 < sum(expected) < 2000


def test_a_slow_joint_gets_its_stiction_band_on_top() -> None:
    detector = ContactDetector(5.0, [0.5], release=0.5, stiction=[1.0], stick_velocity=0.05)
    stamps = np.arange(100) * 1e-3
    torque = np.full((100, 1), 1.2)
    at_rest = detector.update_batch(stamps, np.zeros(100), torque, np.zeros((100, 1)))
    assert not at_rest.any()                               # stuck: 0.5 + 1.0 = 1.5 N m
    # Sliding: the band fades as the residual sees it, through the residual's low-pass (40 Hz,
    # 2 sections at 1 kHz: the weight falls below 0.7 after 4 samples), not at once.
    sliding = detector.update_batch(0.1 + stamps, np.zeros(100), torque, np.full((100, 1), 0.5))
    assert not sliding[0] and sliding[-1]
    assert stamps[sliding.argmax()] == pytest.approx(0.003)


@pytest.mark.parametrize(('kwargs', 'reason'), [
    ({'contact_force_threshold': 0.0}, 'contact_force_threshold must be a positive'),
    ({'contact_force_threshold': -1.0}, 'contact_force_threshold must be a positive'),
    ({'contact_torque_threshold': (0.5, 0.0)}, 'contact_torque_threshold must be positive'),
    ({'contact_noise_multiple': 0.0}, 'contact_noise_multiple must be a positive'),
    ({'contact_release': 1.5}, 'contact_release must be in'),
    ({'contact_min_duration': -0.1}, 'contact_min_duration'),
    ({'contact_inertia_error': -0.01}, 'contact_inertia_error must be >= 0'),
    ({'contact_inertia_error': float('nan')}, 'contact_inertia_error must be >= 0'),
    ({'contact_false_alarm_period': 0.0}, 'contact_false_alarm_period must be a positive'),
    ({'contact_false_alarm_period': -60.0}, 'contact_false_alarm_period must be a positive'),
])
def test_non_positive_thresholds_are_rejected_with_the_reason(kwargs, reason) -> None:
    with pytest.raises(ValueError, match=reason):
        EstimatorConfig(**kwargs)


def test_detector_checks_its_own_arguments() -> None:
    with pytest.raises(ValueError, match='contact_force_threshold'):
        ContactDetector(0.0, [1.0])
    with pytest.raises(ValueError, match='contact_torque_threshold'):
        ContactDetector(1.0, [1.0, -1.0])
    with pytest.raises(ValueError, match='1 or 3 values'):
        ContactDetector.from_config(EstimatorConfig(contact_torque_threshold=(1.0, 2.0)), 3)


def test_default_thresholds_scale_with_the_noise_settings() -> None:
    config = EstimatorConfig()
    base = torque_thresholds(config, 4)
    assert np.allclose(base, config.contact_noise_multiple * residual_noise_std(config, 4))
    noisier = config.replace(r_v=[4.0 * config.r_v[0]],
                             disturbance_variance=[4.0 * config.disturbance_variance[0]])
    assert np.allclose(torque_thresholds(noisier, 4), 2.0 * base)
    # A wider low-pass lets more noise through: higher thresholds.
    assert np.all(torque_thresholds(config.replace(cutoff=80.0), 4) > base)
    given = config.replace(contact_torque_threshold=[0.3, 0.4, 0.5, 0.6])
    assert torque_thresholds(given, 4).tolist() == [0.3, 0.4, 0.5, 0.6]


def test_stiction_band_comes_from_the_kalman_stiction_model(nominal) -> None:
    config = EstimatorConfig(stiction_torque=(0.4,))
    assert np.allclose(stiction_band(make_estimator(nominal, config)), 0.4)
    sise = make_estimator(nominal, config.replace(method='sise'))
    assert not stiction_band(sise).any()


@pytest.mark.parametrize('method', ['kalman', 'sise', 'momentum_observer'])
def test_joint_torque_of_update_equals_update_batch(nominal, method, synth) -> None:
    # The node's per-sample path (Estimate.joint_torque, the fused kernel for kalman) and the
    # batch path (joint_torques=, the general path) give the same external joint torques.
    center = np.array([0.0, 0.5, -1.2, -1.0])
    t, q, qd, qdd = synth.sines(nominal.n, 1.0, speed=2.0, center=center)
    d = synth.simulate(nominal, synth.perturbed(nominal), t, q, qd, qdd,
                       synth.force_profile(t, 0.3), jts_noise=0.05, velocity_noise=0.001)
    effort = d.effort.copy()
    effort[400, 1] = np.nan                      # a bad row: skipped, keeps the last value
    config = EstimatorConfig(method=method, calibration='startup', calibration_duration=0.2,
                             tare_duration=0.05)
    loop = make_estimator(nominal, config)
    expected = []
    for k in range(len(t)):
        try:
            expected.append(loop.update(d.t[k], d.q[k], d.qd[k], effort[k]).joint_torque)
        except ValueError:
            expected.append(expected[-1])
    batch = make_estimator(nominal, config)
    got = np.zeros((len(t), nominal.n))
    cuts = [0, 1, 230, 401, 777, len(t)]
    for a, b in itertools.pairwise(cuts):
        batch.update_batch(d.t[a:b], d.q[a:b], d.qd[a:b], effort[a:b], joint_torques=got[a:b])
    assert np.allclose(got, np.array(expected), atol=1e-9)
    assert np.all(np.isfinite(got))


def test_joint_torque_is_the_external_torque_j_transpose_f(nominal) -> None:
    # A static force on the tool: after the tare the joint torque is J^T F, the wrench F.
    q = np.array([0.3, 0.8, -1.4, -1.2])
    gravity = nominal.gravity_torques(q)
    force = np.array([3.0, -2.0, -6.0])
    expected = nominal.jacobian(q)[:3].T @ force
    est = make_estimator(nominal, EstimatorConfig(method='sise', tare_duration=0.05))
    for k in range(600):
        estimate = est.update(k * 1e-3, q, np.zeros(4), gravity if k < 100
                              else gravity - expected)
    assert np.allclose(estimate.joint_torque, expected, atol=1e-6)
    assert np.allclose(estimate.wrench[:3], force, atol=1e-6)


def _ramp(stamps: np.ndarray, acceleration: float) -> np.ndarray:
    """Joint velocities (N, 2): joint 1 at constant acceleration, joint 2 at rest."""
    return np.stack([acceleration * stamps, np.zeros_like(stamps)], axis=1)


def test_the_inertial_term_raises_every_joint_threshold_while_the_arm_accelerates() -> None:
    # m = (4, 1) kg m^2, e = 0.05: at a = 10 rad/s^2 on joint 1, sqrt(sum m a^2) = 20, so
    # joint 1 gets 0.05 x 2 x 20 = 2 N m and joint 2 (at rest) 0.05 x 1 x 20 = 1 N m on top.
    make = lambda: ContactDetector(5.0, [0.5, 0.5], inertia=[4.0, 1.0],  # noqa: E731
                                   inertia_error=0.05, cutoff=40.0)
    stamps = np.arange(200) * 1e-3
    torque = np.tile([0.0, 1.2], (200, 1))   # 1.2 N m on joint 2: above 0.5, below 1.5
    torque[:50] = 0.0                        # from 50 ms on (the filtered acceleration has risen)
    assert not make().update_batch(stamps, np.zeros(200), torque, _ramp(stamps, 10.0)).any()
    # At constant velocity (no acceleration) the same torque is a contact at once.
    moving = np.tile([0.3, 0.0], (200, 1))
    flags = make().update_batch(stamps, np.zeros(200), torque, moving)
    assert flags[50:].all() and not flags[:50].any()
    # Off (inertia_error 0, or no inertia given): the plain threshold.
    off = ContactDetector(5.0, [0.5, 0.5], inertia=[4.0, 1.0], inertia_error=0.0)
    assert off.update_batch(stamps, np.zeros(200), torque, _ramp(stamps, 10.0))[50:].all()
    # The force threshold grows by the largest joint ratio: (0.5 + 2) / 0.5 = 5 -> 25 N.
    force = np.where(stamps >= 0.05, 20.0, 0.0)
    assert not make().update_batch(stamps, force, np.zeros((200, 2)), _ramp(stamps, 10.0)).any()
    assert make().update_batch(stamps, force, np.zeros((200, 2)), moving)[50:].all()


def test_a_gap_restarts_the_acceleration_filter() -> None:
    detector = ContactDetector(5.0, [0.5], inertia=[1.0], inertia_error=0.05, max_gap=0.1)
    assert not detector.update(0.0, 0.0, [0.0], [0.0])
    # 1 s later at 1 rad/s: a step over a gap is no acceleration, so 0.6 N m is contact.
    assert detector.update(1.0, 0.0, [0.6], [1.0])


def test_batch_equals_one_sample_at_a_time_with_the_inertial_term() -> None:
    rng = np.random.default_rng(1)
    stamps = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 3000))
    force = np.abs(rng.normal(0.0, 2.0, 3000))
    torque = rng.normal(0.0, 0.6, (3000, 3))
    qd = np.cumsum(rng.normal(0.0, 0.02, (3000, 3)), axis=0)
    make = lambda: ContactDetector(4.0, [1.0, 1.2, 0.8], 0.6, 0.0, [0.5, 0.0, 0.3],  # noqa: E731
                                   inertia=[2.0, 1.0, 0.5], inertia_error=0.05)
    one = make()
    expected = [one.update(t, f, tau, v)
                for t, f, tau, v in zip(stamps, force, torque, qd, strict=True)]
    assert make().update_batch(stamps, force, torque, qd).tolist() == expected
    assert 0 < sum(expected) < 3000


def test_inertia_bound_is_the_largest_diagonal_over_the_joint_range(nominal) -> None:
    estimator = make_estimator(nominal, EstimatorConfig())
    bound = inertia_bound(estimator)
    assert bound.shape == (nominal.n,)
    assert np.all(bound >= np.diag(nominal.mass_matrix(np.zeros(nominal.n))) - 1e-12)
    assert np.all(bound > 0.0)
    detector = ContactDetector.for_estimator(EstimatorConfig(), estimator)
    assert np.allclose(detector.inertia, bound)
    off = ContactDetector.for_estimator(
        EstimatorConfig(contact_inertia_error=0.0, contact_cusum=False), estimator)
    assert not any(off.inertia)
    # The sequential test needs the bound for its velocity noise term, the inertial term off.
    cusum = ContactDetector.for_estimator(EstimatorConfig(contact_inertia_error=0.0), estimator)
    assert np.allclose(cusum.inertia, bound) and not cusum._inertial


def test_the_stiction_weight_uses_the_estimators_stick_velocity(nominal) -> None:
    """The detector weighs the band on the kalman's velocity scale of sticking, as its filter."""
    estimator = make_estimator(nominal, EstimatorConfig(stiction_torque=(0.4,)))
    detector = ContactDetector.for_estimator(estimator.config, estimator)
    assert detector.stick_velocity == estimator.stick_velocity() == pytest.approx(
        2.0 * estimator.config.coulomb_velocity)   # the calibrated sign's width: 2 v_c
    estimator.regressor.coulomb_velocity = 0.0025   # as a calibration that chose it
    assert ContactDetector.for_estimator(estimator.config, estimator).stick_velocity == (
        pytest.approx(0.005))
    # An estimator without a stiction model: the config's scale (set, or 2 v_c).
    sise = make_estimator(nominal, EstimatorConfig(method='sise', stick_velocity=0.003))
    assert ContactDetector.for_estimator(sise.config, sise).stick_velocity == 0.003
    with pytest.raises(ValueError, match='stick_velocity'):
        EstimatorConfig(stick_velocity=-0.001)


# --- the sequential test (CUSUM) -------------------------------------------------------------

def test_the_whitening_pole_turns_torque_plus_differenced_velocity_noise_white() -> None:
    rng = np.random.default_rng(2)
    sigma, c = 0.28, 1.2                       # N m; m sigma_v / dt, N m
    w, v = rng.normal(0.0, sigma, 400_000), rng.normal(0.0, 1.0, 400_001)
    r = w + c * np.diff(v)                     # the residual's noise: an MA(1) process
    theta = whitening_pole(sigma, c)
    assert 0.0 < theta < 1.0
    z = np.empty_like(r)
    state = 0.0
    for k, x in enumerate(r.tolist()):
        state = z[k] = theta * state + (1.0 - theta) * x
    assert np.std(z) == pytest.approx(sigma, rel=0.02)          # white, of the torque's std
    for lag in (1, 2, 5):
        assert abs(np.corrcoef(z[:-lag], z[lag:])[0, 1]) < 0.01
    assert whitening_pole(sigma, 0.0) == 0.0   # no velocity noise: nothing to whiten


def test_the_cusum_height_gives_the_stated_mean_run_length() -> None:
    # Monte Carlo: 4000 one-sided CUSUMs on N(0, 1) increments, drift 0.5, ARL0 500 samples.
    rng = np.random.default_rng(3)
    drift, run_length = 0.5, 500.0
    height = cusum_height(drift, run_length)
    g = np.zeros(4000)
    alive = np.ones(4000, dtype=bool)
    stopped = np.zeros(4000)
    for k in range(1, 6000):
        g = np.maximum(0.0, g + rng.normal(size=4000) - drift)
        hit = alive & (g >= height)
        stopped[hit] = k
        alive &= ~hit
    stopped[alive] = 6000
    assert np.mean(stopped) == pytest.approx(run_length, rel=0.15)
    assert cusum_height(1.0, 1e7) > cusum_height(1.0, 1e5) > 0.0


def _filtered(residual: np.ndarray, cutoff: float = 40.0) -> np.ndarray:
    """The estimator's residual low-pass (two first-order sections at 1 kHz) of (N, n) rows."""
    a = float(lowpass_alpha(1e-3, cutoff))
    out = residual.copy()
    for _ in range(2):
        state = out[0].copy()
        for k in range(len(out)):
            state = out[k] = a * state + (1.0 - a) * out[k]
    return out


def _sequential(**kwargs) -> ContactDetector:
    """A 2-joint detector with the thresholds and noise of the default config."""
    config = EstimatorConfig()
    return ContactDetector(5.0, torque_thresholds(config, 2), cusum=True,
                           noise_std=residual_noise_std(config, 2, filtered=False),
                           velocity_noise=[0.001, 0.001], inertia=[1.0, 0.2], **kwargs)


def test_the_cusum_finds_a_step_before_the_thresholds_and_stays_quiet_in_noise() -> None:
    rng = np.random.default_rng(4)
    count = 60_000
    stamps = np.arange(count) * 1e-3
    sigma = float(residual_noise_std(EstimatorConfig(), 1, filtered=False)[0])
    noise = rng.normal(0.0, sigma, (count, 2)) + 1.0 * np.diff(
        rng.normal(0.0, 1.0, (count + 1, 2)), axis=0) * np.array([1.0, 0.2])
    noise[:100] = 0.0   # a quiet start (the level path's filter starts at the first sample)
    quiet = _sequential().update_batch(stamps, np.zeros(count), _filtered(noise))
    assert not quiet.any()                     # 60 s of the modelled noise: no alarm
    step = noise[:2000].copy()
    step[1000:, 1] += 0.7                      # a 0.7 N m contact on joint 2 at 1 s
    torque = _filtered(step)
    seq = _sequential().update_batch(stamps[:2000], np.zeros(2000), torque)
    level = ContactDetector(5.0, torque_thresholds(EstimatorConfig(), 2)).update_batch(
        stamps[:2000], np.zeros(2000), torque)
    assert not seq[:1000].any() and seq[1100:].all()
    assert int(seq.argmax()) - 1000 < 10       # samples: ms
    assert int(seq.argmax()) < int(level.argmax())
    assert _sequential().heights[0] > 0.0


def test_the_cusum_restarts_on_a_gap_and_its_bound_covers_a_stuck_joint() -> None:
    detector = _sequential(stiction=[1.0, 0.0])
    stamps = np.arange(400) * 1e-3
    # The residual jumping by 0.25 N m (below the drift, 0.28) over a gap, where the
    # estimator's filter restarts: no alarm. Without the restart the inverse filter would
    # read the jump as a 5 N m spike.
    assert not detector.update_batch(stamps, np.zeros(400), np.zeros((400, 2))).any()
    jump = np.tile([0.0, 0.25], (400, 1))
    assert not detector.update_batch(1.0 + stamps, np.zeros(400), jump).any()
    assert _sequential().update_batch(np.r_[stamps, 0.4 + stamps], np.zeros(800),
                                      np.vstack([np.zeros((400, 2)), jump])).any()
    # A new model (online refit) makes the residual jump without a gap: restart() at it.
    refit = _sequential()
    assert not refit.update_batch(stamps, np.zeros(400), np.zeros((400, 2))).any()
    refit.restart()
    assert not refit.update_batch(0.4 + stamps, np.zeros(400), jump).any()
    # 0.9 N m on a stuck joint whose band is 1 N m: friction, not contact ...
    stuck = np.tile([0.9, 0.0], (400, 1))
    torque = _filtered(np.vstack([np.zeros((100, 2)), stuck[100:]]))
    at_rest = _sequential(stiction=[1.0, 0.0]).update_batch(stamps, np.zeros(400), torque,
                                                            np.zeros((400, 2)))
    assert not at_rest.any()
    # ... while the joint slides it is one.
    sliding = _sequential(stiction=[1.0, 0.0]).update_batch(
        stamps, np.zeros(400), torque, np.full((400, 2), 0.5))
    assert sliding[120:].all()


def test_the_cusum_contact_ends_after_the_push_and_batch_equals_one_at_a_time() -> None:
    rng = np.random.default_rng(5)
    stamps = np.cumsum(rng.uniform(0.8e-3, 1.2e-3, 3000))
    raw = rng.normal(0.0, 0.25, (3000, 2))
    raw[1000:1500, 0] += 1.0
    torque = _filtered(raw)
    qd = np.cumsum(rng.normal(0.0, 0.02, (3000, 2)), axis=0)
    one = _sequential(stiction=[0.3, 0.0], inertia_error=0.05)
    expected = [one.update(t, 0.0, tau, v) for t, tau, v in zip(stamps, torque, qd, strict=True)]
    got = _sequential(stiction=[0.3, 0.0], inertia_error=0.05).update_batch(
        stamps, np.zeros(3000), torque, qd)
    assert got.tolist() == expected
    assert got[1030:1500].all() and not got[1600:].any()


def test_the_sequential_test_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match='contact_false_alarm_period must be a positive'):
        _sequential(false_alarm_period=0.0)
    with pytest.raises(ValueError, match='residual noise stds'):
        ContactDetector(5.0, [0.5], cusum=True, noise_std=[0.0])
    off = ContactDetector.from_config(EstimatorConfig(contact_cusum=False), 4)
    assert not off.cusum
    on = ContactDetector.from_config(EstimatorConfig(), 4)
    assert on.cusum and len(on.heights) == 4
    with pytest.raises(ValueError, match='coupling must be 2 x 2'):
        _sequential(coupling=[[1.0, 0.0]])


def test_the_cusum_uses_the_noise_settings_and_the_inertia_coupling(nominal) -> None:
    config = EstimatorConfig()
    estimator = make_estimator(nominal, config)
    detector = ContactDetector.for_estimator(config, estimator)
    # Given joint thresholds and 4 x the torque noise: half the drift in its units.
    given = config.replace(contact_torque_threshold=[0.56])
    noisier = given.replace(r_v=[4.0 * config.r_v[0]],
                            disturbance_variance=[4.0 * config.disturbance_variance[0]])
    assert np.allclose(np.array(ContactDetector.for_estimator(noisier, estimator)._drift),
                       0.5 * np.array(ContactDetector.for_estimator(given, estimator)._drift))
    # What a calibration learns does not move it (the thresholds' noise settings).
    estimator.torque_variance = estimator.torque_variance / 20.0
    assert ContactDetector.for_estimator(config, estimator)._drift == detector._drift
    # The velocity noise reaches a joint through its whole row of M: a pole at least that of
    # its own inertia alone; less velocity noise, less to whiten.
    diagonal = ContactDetector.from_config(config, nominal.n, inertia=inertia_bound(estimator))
    assert all(a >= b for a, b in zip(detector._theta, diagonal._theta, strict=True))
    quiet = ContactDetector.for_estimator(config.replace(velocity_variance=[1e-12]), estimator)
    assert all(a < b for a, b in zip(quiet._theta, detector._theta, strict=True))
