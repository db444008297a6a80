"""Beyond the paper: a Kalman filter of the joint velocity and the wrench on the arm's dynamics.

State [v; F] (n + m): the joint velocity and the estimated wrench components. Model, with the
nominal (calibrated) inverse dynamics M(q) qdd + h(q, qd) and G = J^T S:
  v_k = v_{k-1} + dt M^-1 (tau_k - h + G F_k + w_k),  var w = disturbance_variance + r_v
  F_k = F_{k-1} + u_k,                                var u = force_rate^2 dt
  qd_measured_k = v_k + n_k,                          var n = velocity_variance
The filter runs on the UNFILTERED residual rho_k = M (qd_k - qd_{k-1}) / dt + h - tau, so the
velocity noise is what it is, a measurement noise, not a differentiated one, and no low-pass
delay is added. The residual low-pass (`cutoff`) still serves the tare and the free-motion
calibration, which average or fit it.
Jumps (`jump_detection`): an innovation too large for the model (normalised innovation squared
above the chi-square(n) quantile of `jump_false_alarm`) is taken for a step of the wrench at
that sample, whose prior then gets `jump_force_std^2` more, so the filter follows a contact
made or broken within a sample or two instead of lagging it by the random walk's time constant.
That jump branch is published only when the next sample's innovation agrees with it (a
one-sided normal test at `jump_confirm_false_alarm`); otherwise it is dropped, so a false alarm
(a noise outlier) never shows in the estimate.
Torque transients (`transient_uncertainty`) add a model-error variance to every joint so that
a backlash impact (which the residual cancels only as far as M is right) is not such a jump.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from ssarm_force_estimator.estimation.compensation import Signals
from ssarm_force_estimator.estimation.config import (
    WRENCH_NAMES,
    EstimatorConfig,
    stick_velocity_of,
)
from ssarm_force_estimator.estimation.estimator import Estimator, joint_vector
from ssarm_force_estimator.estimation.kernels import (
    acceleration_dynamics_kalman,
    dynamics_kalman,
    joint_torque_variance,
    jump_state_size,
    torque_transient_variance,
)
from ssarm_force_estimator.estimation.noise import NoiseStatistics
from ssarm_force_estimator.estimation.projection import damping, input_matrix
from ssarm_force_estimator.model import RobotModel

NOMINAL_DT = 1e-3


def chi_square_quantile(dof: int, tail: float) -> float:
    """Return x with P(chi-square(dof) > x) = tail (0 < tail < 1), by bisection."""
    def survival(x: float) -> float:
        half = 0.5 * x
        if dof % 2 == 0:
            term, total = 1.0, 1.0
            for i in range(1, dof // 2):
                term *= half / i
                total += term
            return math.exp(-half) * total
        total = math.erfc(math.sqrt(half))
        term = math.sqrt(half) / math.gamma(1.5)
        for i in range(1, (dof + 1) // 2):
            total += math.exp(-half) * term
            term *= half / (i + 0.5)
        return total
    low, high = 0.0, 1.0
    while survival(high) > tail:
        high *= 2.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        if survival(mid) > tail:
            low = mid
        else:
            high = mid
    return 0.5 * (low + high)


class KalmanEstimator(Estimator):
    """Kalman filter of joint velocity and wrench components on the unfiltered residual."""

    form = 'acceleration'   # one RNEA per sample (the momentum form needs M(q) as well)

    _indices_array: np.ndarray | None = None

    def __init__(self, model: RobotModel, config: EstimatorConfig) -> None:
        self.noise = NoiseStatistics(model.n)
        # (n,) N m: the calibration's stiction band (its sliding fit, `FitReport.
        # stiction_band`); None: theta's Coulomb + Stribeck. Saved as `stiction_torque`.
        self.fitted_stiction: np.ndarray | None = None
        super().__init__(model, config)
        self.pipeline.keep_mass = True
        self.disturbance_variance = joint_vector(config.disturbance_variance, self.n,
                                                 'disturbance_variance')
        self.torque_variance = self.disturbance_variance + self.r_v
        self.velocity_variance = joint_vector(config.velocity_variance, self.n,
                                              'velocity_variance')
        self.noise_learned = False
        # (a saved calibration loaded at construction sizes it too)
        self.stiction_variance = self._stiction(self.theta if self.calibrated else None)
        self._qd_run = np.zeros((0, self.n))
        self._tau_run = np.zeros((0, self.n))
        self.jumps = 0   # force jumps detected since construction (jump_detection)
        self._jump_threshold = (chi_square_quantile(self.n, config.jump_false_alarm)
                                if config.jump_detection else 0.0)
        self._jump_confirm = NormalDist().inv_cdf(1.0 - config.jump_confirm_false_alarm)
        self._transient = np.full(3 * self.n + 1, np.nan)
        self._transient[3 * self.n] = 0.0
        self._jump_memory = self._jump_state()

    def _jump_state(self) -> np.ndarray:
        """dynamics_kalman's jump state: the NIS's running mean at its expectation n, no branch."""
        state = np.zeros(jump_state_size(self.n, self.m))
        state[0] = float(self.n)
        return state

    def _method_restart(self) -> None:
        self._started = False
        self.noise.break_chain()

    def _stats_clear(self) -> None:
        super()._stats_clear()
        self.noise.clear()

    def _accumulate(self, sig: Signals, start: int, stop: int) -> None:
        super()._accumulate(sig, start, stop)
        if sig.regressor is not None and stop > start:   # a fit collects: the force is zero
            self.noise.add(sig.unfiltered[start:stop], sig.mass[start:stop],
                           sig.dt[start:stop])

    def _finish(self, fit: bool) -> None:
        if fit and self.config.learn_velocity_noise:
            learned = self.noise.velocity_variance()
            if learned is not None:
                self.velocity_variance = learned
                self.noise_learned = True
        if fit and self.config.learn_disturbance_noise:   # its white part (noise.py)
            learned = self.noise.disturbance_variance(self.velocity_variance)
            if learned is not None:
                self.disturbance_variance = learned
                self.torque_variance = learned + self.r_v
        super()._finish(fit)
        if fit:
            report = self.fit.report
            if report is not None and not report.refused:   # a refused fit keeps the last
                self.fitted_stiction = report.stiction_band
            self.stiction_variance = self._stiction(self.theta)

    def stick_velocity(self) -> float:
        """The velocity scale of sticking (rad/s) of the stiction band's weight (docs 2c).

        `stick_velocity` if set, else from the friction model's Coulomb velocity (the
        calibration's, which may choose one; the config's without a regressor).
        """
        coulomb = (self.regressor.coulomb_velocity if self.regressor is not None
                   else self.config.coulomb_velocity)
        return stick_velocity_of(self.config, float(coulomb))

    def _stiction(self, theta: np.ndarray | None) -> np.ndarray:
        """Variance of a stuck joint's friction torque (n,): uniform within +- its band.

        The band is `stiction_torque` if given, else the calibration's band (`fitted_stiction`:
        its sliding fit's, SLIDING), else the calibrated Coulomb + Stribeck coefficients (zero
        before a calibration, or without those terms).
        """
        config = self.config
        if not config.stiction_uncertainty:
            return np.zeros(self.n)
        if config.stiction_torque:
            band = joint_vector(config.stiction_torque, self.n, 'stiction_torque')
        elif self.fitted_stiction is not None:
            band = np.asarray(self.fitted_stiction, dtype=float)
        elif theta is None or self.regressor is None:
            return np.zeros(self.n)
        else:
            terms = self.regressor.correction_terms(theta)
            band = np.abs(terms[5]) + np.abs(terms[6])
        return band * band / 3.0

    def _method_flags(self) -> tuple[str, ...]:
        """'poorly_determined' while the force's std (sqrt of the covariance trace) is large.

        Then also 'uncertain_<component>' (e.g. uncertain_fy) for each estimated component
        whose own std exceeds `uncertain_force_std`: a task that uses one component (F_z of a
        wiping tool) can tell its own from another one the stuck joints leave undetermined.
        """
        limit = self.config.uncertain_force_std ** 2
        if not (self._started and np.trace(self._last_cov) > limit):
            return ()
        variances = np.diagonal(self._last_cov)
        return ('poorly_determined', *(f'uncertain_{WRENCH_NAMES[index]}'
                                       for index, variance in zip(self.indices, variances,
                                                                  strict=True)
                                       if variance > limit))

    def _run(self, stamps: np.ndarray, dt: np.ndarray, q: np.ndarray, qd: np.ndarray,
             tau: np.ndarray) -> np.ndarray:
        self._qd_run = qd
        self._tau_run = tau
        return super()._run(stamps, dt, q, qd, tau)

    def _start(self, g0: np.ndarray, rho0: np.ndarray) -> np.ndarray:
        """Start the filter from one low-passed sample (DLS force, measured velocity): F."""
        force, cov = self._first_estimate(g0, rho0)
        n, m = self.n, self.m
        self._force = force
        self._delta = np.zeros(n)
        self._p = np.zeros((n + m, n + m))
        self._p[:n, :n] = np.diag(self.velocity_variance)
        self._p[n:, n:] = cov
        self._stuck = np.zeros(n)   # samples each joint has stuck (joint_torque_variance)
        self._transient = np.full(3 * n + 1, np.nan)   # torque_transient_variance's state
        self._transient[3 * n] = 0.0
        self._jump_memory = self._jump_state()
        self._started = True
        return force

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        g_all = input_matrix(sig.jacobian[start:stop], self.indices)
        _, singular = damping(g_all, self.config.singular_threshold)
        unfiltered = sig.unfiltered[start:stop] - self.r_tare
        out = np.empty((stop - start, self.m))
        k0 = 0
        if not self._started:   # from the low-passed residual: one raw sample is too noisy
            out[0] = self._start(g_all[0], rho[0])
            k0 = 1
        qd = self._qd_run[start + k0:stop]
        if qd.shape[0] != stop - start - k0:
            raise RuntimeError('kalman: _forces needs the velocities of its run (_run)')
        variance = joint_torque_variance(
            np.ascontiguousarray(qd, dtype=float),
            self.torque_variance, self.stiction_variance, self.stick_velocity(),
            float(self.config.stiction_memory), self._stuck)
        dt = np.ascontiguousarray(sig.dt[start + k0:stop])
        if self.config.transient_uncertainty > 0.0:
            tau = np.ascontiguousarray(self._tau_run[start + k0:stop], dtype=float)
            variance += torque_transient_variance(
                tau, np.ascontiguousarray(qd, dtype=float),
                np.ascontiguousarray(sig.mass[start + k0:stop]), dt,
                self.config.transient_uncertainty, self.config.transient_time,
                self._transient)[:, None]
        forces, self._delta, self._force, self._p, jumped = dynamics_kalman(
            np.ascontiguousarray(sig.mass[start + k0:stop]), np.ascontiguousarray(g_all[k0:]),
            np.ascontiguousarray(unfiltered[k0:]), dt, variance, self.velocity_variance,
            self._q_f, self._delta, self._force, self._p, self._jump_threshold,
            self._jump_variance, float(self.config.jump_consistency_time), self._jump_confirm,
            self._jump_memory)
        self.jumps += int(np.count_nonzero(jumped))
        out[k0:] = forces
        self._last_cov = self._p[self.n:, self.n:]
        return out, singular

    @property
    def _jump_variance(self) -> float:
        """Variance added to each wrench component's prior at a detected jump."""
        return float(self.config.jump_force_std ** 2)

    @property
    def _q_f(self) -> float:
        """Variance of the wrench's random walk per (nominal) sample."""
        return float(self.config.force_rate ** 2 * NOMINAL_DT)

    def _steady_run(self, dt: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if not self._started:
            return None
        arguments = self.pipeline.steady_arguments(dt, self.theta)
        if arguments is None:
            return None
        if self._indices_array is None:
            self._indices_array = np.array(self.indices, dtype=np.int64)
        wrench, singular, self._delta, self._force, self._p, last_raw, jumped = \
            acceleration_dynamics_kalman(
                np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float),
                np.ascontiguousarray(tau, dtype=float), dt, *arguments, self.r_tare,
                self._indices_array, self.torque_variance, self.velocity_variance, self._q_f,
                self._delta, self._force, self._p, self.config.singular_threshold,
                self.stiction_variance, self.stick_velocity(),
                float(self.config.stiction_memory), self._stuck,
                float(self.config.transient_uncertainty), float(self.config.transient_time),
                self._transient, self._jump_threshold, self._jump_variance,
                float(self.config.jump_consistency_time), self._jump_confirm, self._jump_memory)
        self.jumps += int(np.count_nonzero(jumped))
        self._last_cov = self._p[self.n:, self.n:]
        return wrench, singular, last_raw
