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
- Stiction: a joint slower than the Stribeck velocity may stick: its friction is then anything
  within +- its stiction band (the kalman's stiction model, `stiction_torque` or the calibrated
  Coulomb + Stribeck terms), added as band x L[exp(-(qd / stribeck_velocity)^2)]: the weight
  the kalman gives it, with the Stribeck velocity of the estimator's friction model (the one its
  calibration chose), through the residual's own low-pass L (the residual sees the friction
  error through L, so the bound must be delayed alike).
- Inertia: the residual subtracts the model's inertial torque M(q) qdd, right only as far as M
  is. With a relative inertia error `inertia_error` (-e M <= dM <= e M), joint i's error
  |dM_i. a| is at most e sqrt(M_ii) sqrt(a^T M a) (Cauchy-Schwarz in the M metric); M is
  bounded here by its diagonal `inertia` (the largest M_jj over the joint range,
  `inertia_bound`) and a is the joint acceleration through the residual's own low-pass. So
  joint i gets e sqrt(m_i) sqrt(sum_j m_j a_j^2) on top: nothing at constant velocity, a lot
  while a joint crosses a backlash dead band and hits the flank. The force threshold is scaled
  by the largest ratio (joint threshold with / without this term): the wrench is a linear map
  of the same residual, so its error bound grows at most by that factor.
"""

from __future__ import annotations

from collections.abc import Sequence
import math

import numpy as np

from ssarm_force_estimator.estimation.calibration import check_configurations
from ssarm_force_estimator.estimation.config import EstimatorConfig
from ssarm_force_estimator.estimation.estimator import joint_vector
from ssarm_force_estimator.estimation.filters import lowpass_alpha, lowpass_noise_factor

NOMINAL_DT = 1e-3   # s: the sample time the noise variances refer to (as the estimator's)


def residual_noise_std(config: EstimatorConfig, n: int) -> np.ndarray:
    """Std (n,) of the low-passed joint residual at rest, from the config's noise settings."""
    variance = (joint_vector(config.r_v, n, 'r_v')
                + joint_vector(config.disturbance_variance, n, 'disturbance_variance'))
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


def inertia_bound(estimator: object) -> np.ndarray:
    """The largest diagonal of M(q) (n,), kg m^2, over configurations within the joint limits."""
    model = estimator.model  # type: ignore[attr-defined]
    mass = model.mass_matrix(check_configurations(model))
    return np.einsum('kii->ki', mass).max(axis=0)


class ContactDetector:
    """Contact or not, one sample at a time (`update`) or over a batch (`update_batch`)."""

    def __init__(self, force_threshold: float, torque_thresholds: Sequence[float],
                 release: float = 0.5, min_duration: float = 0.0,
                 stiction: Sequence[float] | None = None, stribeck_velocity: float = 0.05,
                 inertia: Sequence[float] | None = None, inertia_error: float = 0.0,
                 cutoff: float = 40.0, filter_order: int = 2, max_gap: float = 0.1) -> None:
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
        if not (math.isfinite(stribeck_velocity) and stribeck_velocity > 0.0):
            raise ValueError(f'stribeck_velocity must be a positive number, got '
                             f'{stribeck_velocity}')
        self.stribeck_velocity = float(stribeck_velocity)
        self.inertia = tuple(mass)
        self.inertia_error = float(inertia_error)
        self.cutoff = float(cutoff)
        self.filter_order = int(filter_order)
        self.max_gap = float(max_gap)
        self._sticky = any(band)
        self._inertial = self.inertia_error > 0.0 and any(mass)
        # Joint i's inertial term is gain_i x sqrt(sum_j m_j a_j^2).
        self._gain = tuple(self.inertia_error * math.sqrt(m) for m in mass)
        self.reset()

    @classmethod
    def from_config(cls, config: EstimatorConfig, n: int,
                    stiction: Sequence[float] | None = None,
                    inertia: Sequence[float] | None = None,
                    stribeck_velocity: float | None = None) -> ContactDetector:
        """Build the detector of an estimator config (ValueError with the reason if bad)."""
        return cls(config.contact_force_threshold, torque_thresholds(config, n),
                   config.contact_release, config.contact_min_duration, stiction,
                   stribeck_velocity or config.stribeck_velocity, inertia,
                   config.contact_inertia_error, config.cutoff, config.filter_order,
                   config.max_gap)

    @classmethod
    def for_estimator(cls, config: EstimatorConfig, estimator: object) -> ContactDetector:
        """The detector of `config` for an estimator: its stiction band and inertia bound.

        The Stribeck velocity is the one of the estimator's friction model (its calibration's
        regressor, which may have chosen it), else the config's.
        """
        inertia = inertia_bound(estimator) if config.contact_inertia_error > 0.0 else None
        regressor = getattr(estimator, 'regressor', None)
        return cls.from_config(config, estimator.n,  # type: ignore[attr-defined]
                               stiction_band(estimator), inertia,
                               getattr(regressor, 'stribeck_velocity', None))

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

    def _motion(self, stamp: float, qd: Sequence[float]) -> float:
        """Advance the filters on qd; return sqrt(sum_j m_j a_j^2) (0 without the term).

        Also sets `_weight`: each joint's stiction weight exp(-(qd / stribeck_velocity)^2)
        through the residual's low-pass. The residual sees a friction error through that
        low-pass (non-negative impulse response), so band x L[w] bounds it where band x w,
        taken at the current velocity, would be ahead of the residual by the filter's delay.
        """
        last, prev = self._last_stamp, self._last_qd
        self._last_stamp, self._last_qd = stamp, list(qd)
        step = 0.0 if last is None else stamp - last
        v = self.stribeck_velocity
        exp = math.exp
        weight = [exp(-(rate / v) * (rate / v)) for rate in qd] if self._sticky else None
        if prev is None or not 0.0 < step <= self.max_gap:   # start or gap: at rest, qdd = 0
            self._acc1 = [0.0] * len(self._acc1)
            self._acc2 = [0.0] * len(self._acc2)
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
        total = 0.0
        c = b / step
        for j, m in enumerate(self.inertia):
            x = acc1[j] = a * acc1[j] + c * (qd[j] - prev[j])
            if second:
                x = acc2[j] = a * acc2[j] + b * x
            total += m * x * x
        return math.sqrt(total)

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
        if self.in_contact:   # all below release
            wants = not self._level(force_norm, torque, sticky, self.release, inertial)
        else:
            wants = self._level(force_norm, torque, sticky, 1.0, inertial)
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
