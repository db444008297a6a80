"""Contact detection: hysteresis thresholds on the wrench norm and on each external joint torque.

A contact anywhere on the arm shows in the external joint torques (the estimator's tared
joint residual, `Estimate.joint_torque`) even where the tool wrench estimate means nothing, so
the detector watches both: contact begins when |F| exceeds the force threshold or any
|tau_ext,i| exceeds its joint's threshold, for `min_duration` seconds of stamp time; it ends
once every signal has stayed below `release` x its threshold for `min_duration`.

Joint thresholds (docs/ros.md): given in N m, or by default `noise_multiple` standard
deviations of the residual noise the estimator's own noise model predicts: the joint torque
sensor noise plus the unexplained torque, r_v + disturbance_variance, through the residual's
low-pass. A joint slower than the Stribeck velocity may stick: its friction is then anything
within +- its stiction band (the kalman's stiction model, `stiction_torque` or the calibrated
Coulomb + Stribeck terms), which is added to that joint's threshold as
band x exp(-(qd / stribeck_velocity)^2).
"""

from __future__ import annotations

from collections.abc import Sequence
import math

import numpy as np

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


class ContactDetector:
    """Contact or not, one sample at a time (`update`) or over a batch (`update_batch`)."""

    def __init__(self, force_threshold: float, torque_thresholds: Sequence[float],
                 release: float = 0.5, min_duration: float = 0.0,
                 stiction: Sequence[float] | None = None, stribeck_velocity: float = 0.05
                 ) -> None:
        torques = [float(v) for v in torque_thresholds]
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
        band = [0.0] * len(torques) if stiction is None else [float(v) for v in stiction]
        if len(band) != len(torques) or not all(math.isfinite(v) and v >= 0.0 for v in band):
            raise ValueError(f'stiction band must be {len(torques)} values >= 0, got {band}')
        self.force_threshold = float(force_threshold)
        self.torque_thresholds = tuple(torques)
        self.release = float(release)
        self.min_duration = float(min_duration)
        self.stiction = tuple(band)
        self.stribeck_velocity = float(stribeck_velocity)
        self._sticky = any(band)
        self.reset()

    @classmethod
    def from_config(cls, config: EstimatorConfig, n: int,
                    stiction: Sequence[float] | None = None) -> ContactDetector:
        """Build the detector of an estimator config (ValueError with the reason if bad)."""
        return cls(config.contact_force_threshold, torque_thresholds(config, n),
                   config.contact_release, config.contact_min_duration, stiction,
                   config.stribeck_velocity)

    def reset(self) -> None:
        """Forget the state: no contact."""
        self.in_contact = False
        self._since: float | None = None   # stamp since which the state has wanted to change

    def _level(self, force_norm: float, torque: Sequence[float], qd: Sequence[float] | None,
               scale: float) -> bool:
        """True if any signal is above scale x its threshold."""
        if force_norm > scale * self.force_threshold:
            return True
        if self._sticky and qd is not None:
            v = self.stribeck_velocity
            for tau, threshold, band, rate in zip(torque, self.torque_thresholds, self.stiction,
                                                  qd, strict=True):
                x = rate / v
                if abs(tau) > scale * (threshold + band * math.exp(-x * x)):
                    return True
            return False
        for tau, threshold in zip(torque, self.torque_thresholds, strict=True):
            if abs(tau) > scale * threshold:
                return True
        return False

    def update(self, stamp: float, force_norm: float, torque: Sequence[float],
               qd: Sequence[float] | None = None) -> bool:
        """Take one sample and return whether the arm is in contact.

        force_norm: |F| of the tool force estimate (0 when it is not usable, e.g. singular);
        torque: the external joint torques (n,), N m; qd: the joint velocities (for the
        stiction band; None: no band).
        """
        if self.in_contact:
            wants = not self._level(force_norm, torque, qd, self.release)   # all below release
        else:
            wants = self._level(force_norm, torque, qd, 1.0)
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
