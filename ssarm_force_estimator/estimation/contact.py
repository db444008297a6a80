"""Contact detection: hysteresis thresholds on the wrench norm and on each external joint torque.

A contact anywhere on the arm shows in the external joint torques (the estimator's tared
joint residual, `Estimate.joint_torque`) even where the tool wrench estimate means nothing, so
the detector watches both: contact begins when |F| exceeds the force threshold or any
|tau_ext,i| exceeds its joint's threshold, for `min_duration` seconds of stamp time; it ends
once every signal has stayed below `release` x its threshold for `min_duration`.

Joint thresholds (docs/ros.md): given in N m, or by default `noise_multiple` standard
deviations of the residual noise the estimator's own noise model predicts: the joint torque
sensor noise plus the unexplained torque, r_v + disturbance_variance, through the residual's
low-pass. On top of that, two model uncertainties that vary with the motion:
- Stiction: a joint slower than the stick velocity may stick: its friction is then anything
  within +- its stiction band (the kalman's stiction model, `stiction_torque` or the calibrated
  Coulomb + Stribeck terms), added as band x L[exp(-(qd / stick_velocity)^2)]: the weight the
  kalman gives it, on the kalman's velocity scale of sticking (`stick_velocity`, by default
  twice the Coulomb velocity its calibration chose), through the residual's own low-pass L (the
  residual sees the friction error through L, so the bound must be delayed alike).
- Inertia: the residual subtracts the model's inertial torque M(q) qdd, right only as far as M
  is. With a relative inertia error `inertia_error` (-e M <= dM <= e M), joint i's error
  |dM_i. a| is at most e sqrt(M_ii) sqrt(a^T M a) (Cauchy-Schwarz in the M metric); M is
  bounded here by its diagonal `inertia` (the largest M_jj over the joint range,
  `inertia_bound`) and a is the joint acceleration through the residual's own low-pass. So
  joint i gets e sqrt(m_i) sqrt(sum_j m_j a_j^2) on top: nothing at constant velocity, a lot
  while a joint crosses a backlash dead band and hits the flank. The force threshold is scaled
  by the largest ratio (joint threshold with / without this term): the wrench is a linear map
  of the same residual, so its error bound grows at most by that factor.

Sequential test (`cusum`, docs/ros.md): the thresholds above act on the low-passed residual,
whose filter delays a step by 8 ms and spreads it over ~15. Beside them, a two-sided CUSUM
(Page 1954; Basseville & Nikiforov 1993) per joint runs on the residual with its low-pass
undone (the exact inverse of the estimator's sections) and whitened by the noise model: the
residual's noise is the white torque noise w (r_v + disturbance_variance, the noise settings
the thresholds come from) plus the velocity noise through the residual's derivative,
sum_j M_ij (n_j,k - n_j,k-1) / dt (velocity_variance; |M_ij| bounded
by its largest value over the joint range), an MA(1) process whose innovations are white. Its
whitening filter is a first-order low-pass with the MA pole theta_i, and L_theta[r] / sigma_w
has unit variance.
The stiction and inertia bounds pass through the same low-pass and are subtracted (a dead zone).
The drift is half the joint threshold (the step the test is designed for), the decision height
the one whose mean run length (Siegmund's approximation) puts the 2n one-sided tests' false
alarms `false_alarm_period` seconds apart; a statistic is capped at its height, and the contact
it starts ends once every statistic is below `release` x its height.
"""

from __future__ import annotations

from collections.abc import Sequence
import math

import numpy as np

from ssarm_force_estimator.estimation.calibration import check_configurations
from ssarm_force_estimator.estimation.config import (
    EstimatorConfig,
    joint_vector,
    stick_velocity_of,
)
from ssarm_force_estimator.estimation.filters import lowpass_alpha, lowpass_noise_factor

NOMINAL_DT = 1e-3   # s: the sample time the noise variances refer to (as the estimator's)


def residual_noise_std(config: EstimatorConfig, n: int, filtered: bool = True) -> np.ndarray:
    """Std (n,) of the low-passed joint residual at rest, from the config's noise settings.

    filtered=False: of the white torque noise itself (per sample, before the low-pass).
    """
    variance = (joint_vector(config.r_v, n, 'r_v')
                + joint_vector(config.disturbance_variance, n, 'disturbance_variance'))
    if not filtered:
        return np.sqrt(variance)
    alpha = float(lowpass_alpha(NOMINAL_DT, config.cutoff))
    return np.sqrt(variance * lowpass_noise_factor(alpha, config.filter_order))


def torque_thresholds(config: EstimatorConfig, n: int) -> np.ndarray:
    """Per-joint contact thresholds (n,), N m: contact_torque_threshold, or the noise default."""
    if config.contact_torque_threshold:
        return joint_vector(config.contact_torque_threshold, n, 'contact_torque_threshold')
    return config.contact_noise_multiple * residual_noise_std(config, n)


def stiction_band(estimator: object) -> np.ndarray:
    """The stiction band (n,), N m, of an estimator: from its stiction model, else zero."""
    variance = getattr(estimator, 'stiction_variance', None)
    n = estimator.n  # type: ignore[attr-defined]
    if variance is None:
        return np.zeros(n)
    return np.sqrt(3.0 * np.asarray(variance, dtype=float))   # uniform in +- band: band^2 / 3


def inertia_coupling(estimator: object) -> np.ndarray:
    """The largest |M_ij(q)| (n, n), kg m^2, over configurations within the joint limits."""
    model = estimator.model  # type: ignore[attr-defined]
    return np.abs(model.mass_matrix(check_configurations(model))).max(axis=0)


def inertia_bound(estimator: object) -> np.ndarray:
    """The largest diagonal of M(q) (n,), kg m^2, over configurations within the joint limits."""
    return np.diagonal(inertia_coupling(estimator)).copy()


def velocity_noise_std(config: EstimatorConfig, n: int) -> np.ndarray:
    """Std (n,) of the measured joint velocity noise, rad/s, from the config's noise settings."""
    return np.sqrt(joint_vector(config.velocity_variance, n, 'velocity_variance'))


def whitening_pole(noise_std: float, velocity_term: float) -> float:
    """The MA(1) pole theta of w_k + c (n_k - n_{k-1}): std(w) noise_std, c std(n) velocity_term.

    The process is e_k - theta e_{k-1} with white e: theta / (1 + theta^2) = c^2 / (s^2 + 2 c^2)
    (lag-1 / lag-0 covariance), and (1 - theta) std(e) = s, so a first-order low-pass of pole
    theta turns it into white noise of std s.
    """
    rho = velocity_term ** 2 / (noise_std ** 2 + 2.0 * velocity_term ** 2)
    if rho <= 0.0:
        return 0.0
    return (1.0 - math.sqrt(max(0.0, 1.0 - 4.0 * rho * rho))) / (2.0 * rho)


def cusum_height(drift: float, run_length: float) -> float:
    """The decision height of a one-sided CUSUM (unit-variance Gaussian increments, drift k).

    Siegmund's approximation of the mean run length without a change,
    ARL0 = (exp(2 k (h + 1.166)) - 1 - 2 k (h + 1.166)) / (2 k^2), solved for h.
    """
    low, high = 0.0, 1e3
    for _ in range(80):
        h = 0.5 * (low + high)
        x = 2.0 * drift * (h + 1.166)
        if x > 700.0 or (math.exp(x) - 1.0 - x) / (2.0 * drift * drift) > run_length:
            high = h
        else:
            low = h
    return 0.5 * (low + high)


class ContactDetector:
    """Contact or not, one sample at a time (`update`) or over a batch (`update_batch`)."""

    def __init__(self, force_threshold: float, torque_thresholds: Sequence[float],
                 release: float = 0.5, min_duration: float = 0.0,
                 stiction: Sequence[float] | None = None, stick_velocity: float = 0.005,
                 inertia: Sequence[float] | None = None, inertia_error: float = 0.0,
                 cutoff: float = 40.0, filter_order: int = 2, max_gap: float = 0.1,
                 cusum: bool = False, noise_std: Sequence[float] | None = None,
                 velocity_noise: Sequence[float] | None = None,
                 false_alarm_period: float = 3600.0,
                 coupling: Sequence[Sequence[float]] | None = None) -> None:
        torques = [float(v) for v in torque_thresholds]
        n = len(torques)
        if not (math.isfinite(force_threshold) and force_threshold > 0.0):
            raise ValueError(f'contact_force_threshold must be a positive number (N), got '
                             f'{force_threshold}')
        if not torques or not all(math.isfinite(v) and v > 0.0 for v in torques):
            raise ValueError(f'contact_torque_threshold must be positive numbers (N m per '
                             f'joint), got {torques}')
        if not (0.0 < release <= 1.0):
            raise ValueError(f'contact_release must be in (0, 1], got {release}')
        if not (math.isfinite(min_duration) and min_duration >= 0.0):
            raise ValueError(f'contact_min_duration must be >= 0 s, got {min_duration}')
        band = [0.0] * n if stiction is None else [float(v) for v in stiction]
        if len(band) != n or not all(math.isfinite(v) and v >= 0.0 for v in band):
            raise ValueError(f'stiction band must be {n} values >= 0, got {band}')
        if not (math.isfinite(inertia_error) and inertia_error >= 0.0):
            raise ValueError(f'contact_inertia_error must be >= 0 (a relative inertia error), '
                             f'got {inertia_error}')
        mass = [0.0] * n if inertia is None else [float(v) for v in inertia]
        if len(mass) != n or not all(math.isfinite(v) and v >= 0.0 for v in mass):
            raise ValueError(f'inertia must be {n} values >= 0 (kg m^2), got {mass}')
        if filter_order not in (1, 2):
            raise ValueError(f'filter order must be 1 or 2, got {filter_order}')
        self.force_threshold = float(force_threshold)
        self.torque_thresholds = tuple(torques)
        self.release = float(release)
        self.min_duration = float(min_duration)
        self.stiction = tuple(band)
        if not (math.isfinite(stick_velocity) and stick_velocity > 0.0):
            raise ValueError(f'stick_velocity must be a positive number, got '
                             f'{stick_velocity}')
        self.stick_velocity = float(stick_velocity)
        self.inertia = tuple(mass)
        self.inertia_error = float(inertia_error)
        self.cutoff = float(cutoff)
        self.filter_order = int(filter_order)
        self.max_gap = float(max_gap)
        if not (math.isfinite(false_alarm_period) and false_alarm_period > 0.0):
            raise ValueError(f'contact_false_alarm_period must be a positive number of seconds, '
                             f'got {false_alarm_period}: the sequential test needs a false '
                             f'alarm rate to set its height')
        self.cusum = bool(cusum)
        self.false_alarm_period = float(false_alarm_period)
        if self.cusum:
            sigma = [] if noise_std is None else [float(v) for v in noise_std]
            if len(sigma) != n or not all(math.isfinite(v) and v > 0.0 for v in sigma):
                raise ValueError(f'the sequential test needs {n} residual noise stds > 0 (N m), '
                                 f'got {sigma}')
            vel = [0.0] * n if velocity_noise is None else [float(v) for v in velocity_noise]
            if len(vel) != n or not all(math.isfinite(v) and v >= 0.0 for v in vel):
                raise ValueError(f'velocity noise must be {n} stds >= 0 (rad/s), got {vel}')
            # Joint j's velocity noise reaches joint i's residual as M_ij (n_k - n_{k-1}) / dt:
            # std c_i = sqrt(sum_j M_ij^2 var_j) / dt, M_ij bounded by `coupling` (default
            # the diagonal bound `inertia` alone).
            bound = np.diag(mass) if coupling is None else np.abs(np.asarray(coupling, float))
            if bound.shape != (n, n) or not np.all(np.isfinite(bound)):
                raise ValueError(f'coupling must be {n} x {n} finite values (kg m^2)')
            velocity_term = np.sqrt(bound ** 2 @ np.square(vel)) / NOMINAL_DT
            # Joint i: increments (L_theta[r] -/+ L_theta[bound]) / sigma - drift, height h_i.
            self._theta = tuple(whitening_pole(sg, float(c))
                                for sg, c in zip(sigma, velocity_term, strict=True))
            self._inv_sigma = tuple(1.0 / sg for sg in sigma)
            self._drift = tuple(0.5 * tau / sg for tau, sg in zip(torques, sigma, strict=True))
            tests = 2.0 * n * self.false_alarm_period / NOMINAL_DT   # ARL0 of one test, samples
            self.heights = tuple(cusum_height(k, tests) for k in self._drift)
        self._sticky = any(band)
        self._inertial = self.inertia_error > 0.0 and any(mass)
        # Joint i's inertial term is gain_i x sqrt(sum_j m_j a_j^2).
        self._gain = tuple(self.inertia_error * math.sqrt(m) for m in mass)
        self.reset()

    @classmethod
    def from_config(cls, config: EstimatorConfig, n: int,
                    stiction: Sequence[float] | None = None,
                    inertia: Sequence[float] | None = None,
                    stick_velocity: float | None = None,
                    noise_std: Sequence[float] | None = None,
                    velocity_noise: Sequence[float] | None = None,
                    coupling: Sequence[Sequence[float]] | None = None) -> ContactDetector:
        """Build the detector of an estimator config (ValueError with the reason if bad).

        noise_std, velocity_noise: the white torque and velocity noise stds of the sequential
        test (default: the config's r_v + disturbance_variance and velocity_variance).
        """
        return cls(config.contact_force_threshold, torque_thresholds(config, n),
                   config.contact_release, config.contact_min_duration, stiction,
                   stick_velocity or stick_velocity_of(config, config.coulomb_velocity),
                   inertia,
                   config.contact_inertia_error, config.cutoff, config.filter_order,
                   config.max_gap, config.contact_cusum,
                   residual_noise_std(config, n, filtered=False) if noise_std is None
                   else noise_std,
                   velocity_noise_std(config, n) if velocity_noise is None else velocity_noise,
                   config.contact_false_alarm_period, coupling)

    @classmethod
    def for_estimator(cls, config: EstimatorConfig, estimator: object) -> ContactDetector:
        """The detector of `config` for an estimator: its stiction band and inertia bound.

        The stick velocity is the estimator's (`KalmanEstimator.stick_velocity`: from its
        calibrated friction model), else the config's. The sequential test's noise levels are
        the config's noise settings, as the thresholds' (not what a calibration
        learned: the detector stays independent of the noise learner).
        """
        coupling = (inertia_coupling(estimator)
                    if config.contact_inertia_error > 0.0 or config.contact_cusum else None)
        inertia = None if coupling is None else np.diagonal(coupling).copy()
        return cls.from_config(config, estimator.n,  # type: ignore[attr-defined]
                               stiction_band(estimator), inertia,
                               getattr(estimator, 'stick_velocity', lambda: None)(),
                               coupling=coupling)

    def reset(self) -> None:
        """Forget the state: no contact, the acceleration filter restarts."""
        self.in_contact = False
        self._since: float | None = None   # stamp since which the state has wanted to change
        self._last_stamp: float | None = None
        self._last_qd: list[float] | None = None
        n = len(self.torque_thresholds)
        self._acc1 = [0.0] * n             # the acceleration through the residual's low-pass
        self._acc2 = [0.0] * n
        self._alpha = (math.nan, 0.0)      # (dt, pole) of the last step
        self._w1 = [1.0] * n               # the stiction weights through the low-pass
        self._weight = [1.0] * n
        self._raw_weight = [1.0] * n       # ... and at the current velocity
        self._inertial1 = 0.0              # the inertial bound through the first section
        # The sequential test: its stamp, the residual's inverse filter states (the residual
        # and its first section's output), the whitened residual and bound, the statistics.
        self._c_stamp: float | None = None
        self._y = [0.0] * n
        self._u = [0.0] * n
        self._z = [0.0] * n
        self._bz = [0.0] * n
        self._gp = [0.0] * n
        self._gm = [0.0] * n

    def restart(self) -> None:
        """Start the sequential test again from the next sample: the residual jumped.

        A new model (e.g. an online refit) makes the residual jump, which the inverse filter
        would read as a spike. The contact state and the threshold path's filters are kept.
        """
        self._c_stamp = None

    def _motion(self, stamp: float, qd: Sequence[float]) -> float:
        """Advance the filters on qd; return sqrt(sum_j m_j a_j^2) (0 without the term).

        Also sets `_weight`: each joint's stiction weight exp(-(qd / stick_velocity)^2)
        through the residual's low-pass. The residual sees a friction error through that
        low-pass (non-negative impulse response), so band x L[w] bounds it where band x w,
        taken at the current velocity, would be ahead of the residual by the filter's delay.
        """
        last, prev = self._last_stamp, self._last_qd
        self._last_stamp, self._last_qd = stamp, list(qd)
        step = 0.0 if last is None else stamp - last
        v = self.stick_velocity
        exp = math.exp
        weight = [exp(-(rate / v) * (rate / v)) for rate in qd] if self._sticky else None
        if weight is not None:
            self._raw_weight = weight
        if prev is None or not 0.0 < step <= self.max_gap:   # start or gap: at rest, qdd = 0
            self._acc1 = [0.0] * len(self._acc1)
            self._acc2 = [0.0] * len(self._acc2)
            self._inertial1 = 0.0
            if weight is not None:
                self._w1 = list(weight)
                self._weight = list(weight)
            return 0.0
        if self._alpha[0] != step:
            self._alpha = (step, math.exp(-2.0 * math.pi * self.cutoff * step))
        a = self._alpha[1]
        b = 1.0 - a
        second = self.filter_order == 2
        if weight is not None:
            w1, w2 = self._w1, self._weight
            for j, x in enumerate(weight):
                x = w1[j] = a * w1[j] + b * x
                w2[j] = a * w2[j] + b * x if second else x
        if not self._inertial:
            return 0.0
        acc1, acc2 = self._acc1, self._acc2
        total = total1 = 0.0
        c = b / step
        for j, m in enumerate(self.inertia):
            x = acc1[j] = a * acc1[j] + c * (qd[j] - prev[j])
            total1 += m * x * x
            if second:
                x = acc2[j] = a * acc2[j] + b * x
            total += m * x * x
        self._inertial1 = math.sqrt(total1)
        return math.sqrt(total)

    def _sequential(self, stamp: float, torque: Sequence[float], sticky: bool
                    ) -> tuple[bool, bool]:
        """Advance the CUSUMs on one sample; return (any at its height, any above release).

        The residual's low-pass is undone section by section (y = a y_prev + (1 - a) u, so
        u = (y - a y_prev) / (1 - a)), whitened by the joint's first-order low-pass of pole
        theta, and so is its bound (stiction band x the weight at the current velocity, plus
        the inertial bound of the first section's acceleration: the raw residual sees both
        without the filter's delay).
        """
        last = self._c_stamp
        self._c_stamp = stamp
        step = 0.0 if last is None else stamp - last
        n = len(self._z)
        band, weight = self.stiction, self._raw_weight
        inertial = self._inertial1 if self._inertial else 0.0
        gain = self._gain
        if last is None or not 0.0 < step <= self.max_gap:   # the residual's filter restarts
            self._y = list(torque)
            self._u = list(torque)
            self._z = list(torque)
            self._bz = [(band[j] * weight[j] if sticky else 0.0) + gain[j] * inertial
                        for j in range(n)]
            self._gp = [0.0] * n
            self._gm = [0.0] * n
            return False, False
        if self._alpha[0] != step:
            self._alpha = (step, math.exp(-2.0 * math.pi * self.cutoff * step))
        a = self._alpha[1]
        inv_b = 1.0 / (1.0 - a)
        second = self.filter_order == 2
        ys, us, zs, bzs, gps, gms = self._y, self._u, self._z, self._bz, self._gp, self._gm
        release = self.release
        fired = held = False
        for j, y in enumerate(torque):
            r = (y - a * ys[j]) * inv_b
            ys[j] = y
            if second:
                r, us[j] = (r - a * us[j]) * inv_b, r
            th = self._theta[j]
            bound = gain[j] * inertial
            if sticky:
                bound += band[j] * weight[j]
            z = zs[j] = th * zs[j] + (1.0 - th) * r
            bz = bzs[j] = th * bzs[j] + (1.0 - th) * bound
            inv_sigma, height = self._inv_sigma[j], self.heights[j]
            x = z * inv_sigma
            c = bz * inv_sigma + self._drift[j]
            gp = gps[j] + x - c
            gp = gps[j] = height if gp > height else (gp if gp > 0.0 else 0.0)
            gm = gms[j] - x - c
            gm = gms[j] = height if gm > height else (gm if gm > 0.0 else 0.0)
            if gp >= height or gm >= height:
                fired = True
            if gp > release * height or gm > release * height:
                held = True
        return fired, held

    def _level(self, force_norm: float, torque: Sequence[float], sticky: bool,
               scale: float, inertial: float) -> bool:
        """True if any signal is above scale x its threshold."""
        weight = self._weight
        ratio = 1.0   # the largest joint threshold with / without the inertial term
        above = False
        for j, (tau, threshold) in enumerate(zip(torque, self.torque_thresholds, strict=True)):
            level = threshold
            if sticky:
                level += self.stiction[j] * weight[j]
            if inertial:
                extra = self._gain[j] * inertial
                level += extra
                ratio = max(ratio, 1.0 + extra / threshold)
            if abs(tau) > scale * level:
                above = True
        return above or force_norm > scale * ratio * self.force_threshold

    def update(self, stamp: float, force_norm: float, torque: Sequence[float],
               qd: Sequence[float] | None = None) -> bool:
        """Take one sample and return whether the arm is in contact.

        force_norm: |F| of the tool force estimate (0 when it is not usable, e.g. singular);
        torque: the external joint torques (n,), N m; qd: the joint velocities (for the
        stiction band and the inertial term; None: neither).
        """
        moving = qd is not None and (self._sticky or self._inertial)
        inertial = self._motion(stamp, qd) if moving else 0.0
        sticky = self._sticky and qd is not None
        fired = held = False
        if not moving:
            self._inertial1 = 0.0
        if self.cusum:
            fired, held = self._sequential(stamp, torque, sticky)
        if self.in_contact:   # all below release
            wants = not (held or self._level(force_norm, torque, sticky, self.release,
                                             inertial))
        else:
            wants = fired or self._level(force_norm, torque, sticky, 1.0, inertial)
        if not wants:
            self._since = None
            return self.in_contact
        if self._since is None:
            self._since = stamp
        if stamp - self._since >= self.min_duration:
            self.in_contact = not self.in_contact
            self._since = None
        return self.in_contact

    def update_batch(self, stamps: np.ndarray, force_norm: np.ndarray, torque: np.ndarray,
                     qd: np.ndarray | None = None) -> np.ndarray:
        """Take N samples; return the contact state after each (N,), as looping `update`."""
        out = np.empty(len(stamps), dtype=bool)
        rows_qd = [None] * len(stamps) if qd is None else np.asarray(qd, dtype=float).tolist()
        for k, (stamp, f, tau, rate) in enumerate(zip(
                np.asarray(stamps, dtype=float).tolist(),
                np.asarray(force_norm, dtype=float).tolist(),
                np.asarray(torque, dtype=float).tolist(), rows_qd, strict=True)):
            out[k] = self.update(stamp, f, tau, rate)
        return out
