"""The estimator's common machinery (timing, start-up, tare, calibration) and the factory."""

from __future__ import annotations

import math

import numpy as np

from ssarm_force_estimator.estimation.calibration import (
    ONE_SE,
    CalibrationFit,
    Regressor,
    check_configurations,
    check_saved,
    dynamics_model,
)
from ssarm_force_estimator.estimation.compensation import ResidualPipeline, Signals
from ssarm_force_estimator.estimation.config import (
    EstimatorConfig,
    component_indices,
    joint_vector,
)
from ssarm_force_estimator.estimation.estimate import Estimate
from ssarm_force_estimator.estimation.filters import lowpass_alpha, lowpass_noise_factor
from ssarm_force_estimator.estimation.projection import dls
from ssarm_force_estimator.model import RobotModel


class Estimator:
    """Base class: turns JointState samples into wrench estimates, one per sample.

    Subclasses provide the residual form and `_forces` (the method proper). This class handles
    the time line: stamps (dt, gaps, restarts), the start-up window (tare, optional free-motion
    calibration), tare requests, the `calibrating` flag, frames and the skipping of bad rows.
    The per-sample `update` runs the same code as `update_batch` on a chunk of one sample.
    """

    form = 'acceleration'
    _torques_out: np.ndarray | None = None   # update_batch's joint_torques rows of a run

    def __init__(self, model: RobotModel, config: EstimatorConfig) -> None:
        self.model = model
        self.config = config
        n = model.n
        self.n = n
        self.indices = component_indices(config.components)
        self.m = len(self.indices)
        if self.m > n:
            raise ValueError(f'components={list(config.components)} needs {self.m} joints, '
                             f'the chain has {n}: at most n wrench components are observable '
                             f'from n joint torques')
        if config.m_bar:
            self.m_bar = joint_vector(config.m_bar, n, 'm_bar')
        else:
            self.m_bar = np.diag(model.mass_matrix(np.zeros(n))).copy()
        self.r_w = joint_vector(config.r_w, n, 'r_w')
        self.r_v = joint_vector(config.r_v, n, 'r_v')
        self.estimated = np.zeros(6, dtype=bool)
        self.estimated[list(self.indices)] = True
        self._cov_index = np.ix_(self.indices, self.indices)
        self._zeros = np.zeros(3 * n)   # the finiteness test of one sample (`update`)
        calibrating = (config.calibration != 'off' or config.calibrating
                       or bool(config.calibration_theta))
        dynamics = dynamics_model(model)   # inertia floors where the URDF has none
        self.regressor = (Regressor(dynamics, config.calibration_terms, config.coulomb_velocity,
                                    config.stribeck_velocity,
                                    config.calibration_friction_velocities)
                          if calibrating and config.calibration_terms else None)
        self.p = self.regressor.size if self.regressor is not None else 0
        self.pipeline = ResidualPipeline(dynamics, self.form, config.compensation, self.m_bar,
                                         config.cutoff, self.regressor, config.filter_order)
        self.fit = CalibrationFit(self.regressor, n, config.calibration_ridge,
                                  self._check_mass_matrices if self.p else None, ONE_SE)
        self.calibration_message = ''   # why the last fit was refused ('' if it was not)
        self.calibrating = config.calibrating
        self._load_saved()
        self.reset()
        self.online = None   # calibration: online (estimation/online_calibration.py)
        if config.calibration == 'online' and self.p:
            from ssarm_force_estimator.estimation.online_calibration import OnlineCalibration

            self.online = OnlineCalibration(self)

    def _load_saved(self) -> None:
        """Start from a saved calibration (config.calibration_theta), checked; else ValueError."""
        config = self.config
        if not config.calibration_theta:
            return
        check_saved(self.model, config, self.p)
        theta = np.array(config.calibration_theta, dtype=float)
        lower, upper = self.regressor.bounds()
        outside = [name for name, v, lo, hi in zip(self.regressor.parameter_names(), theta,
                                                   lower, upper, strict=True)
                   if not lo - 1e-9 <= v <= hi + 1e-9]
        if outside:
            raise ValueError(f'the calibration is not physical: {", ".join(outside)} outside '
                             f'the bounds (negative mass or inertia)')
        smallest = float(np.min(np.linalg.eigvalsh(self._check_mass_matrices(theta))))
        if not smallest > 0.0:
            raise ValueError(f'the calibration makes M(q) indefinite within the joint limits '
                             f'(smallest eigenvalue {smallest:.3g})')
        self.theta = theta
        self.calibrated = True
        self.r_tare = np.array(config.calibration_tare, dtype=float)

    def _check_mass_matrices(self, theta: np.ndarray) -> np.ndarray:
        """Return the residual's calibrated M(q) for theta at configurations within the limits."""
        if getattr(self, '_check_frames', None) is None:
            self._check_frames = self.model.joint_frames(check_configurations(self.model))
        return self.pipeline._mass(self._check_frames, 0, theta)

    # --- public API -------------------------------------------------------------------------

    def reset(self, calibration: bool = False) -> None:
        """Forget filters and tare and start over as at start-up; and theta if `calibration`.

        The learned model correction survives a plain reset (a restart of the same robot)
        unless calibration='startup', whose start-up window fits it again anyway.
        """
        self.pipeline.reset()
        if calibration or not hasattr(self, 'theta'):
            self.theta = np.zeros(self.p)
            self.calibrated = False
            self.r_tare: np.ndarray | None = None
        keep = self.calibrated and self.config.calibration in ('manual', 'online')
        if not keep:
            self.r_tare = None
        self._last_stamp: float | None = None
        self._last_wrench = np.zeros(6)
        self._last_raw: np.ndarray | None = None
        self._last_cov = np.zeros((self.m, self.m))
        self._last_singular = False
        self._last_rotation = np.eye(3)
        self._last_in_window = ''
        durations = [self.config.tare_duration]
        startup_fit = (self.config.calibration in ('startup', 'online')
                       and self.config.calibration_duration > 0)
        if startup_fit:
            durations.append(self.config.calibration_duration)
        if keep:   # a fitted model and its tare survive a restart: no start-up tare
            self._start_window(0.0, fit=False)
            self._pending_instant_tare = False
        else:
            self._start_window(max(durations), fit=startup_fit)
        self._method_reset()
        self.resets = getattr(self, 'resets', -1) + 1

    @property
    def tare_request_duration(self) -> float:
        """Seconds a requested tare averages: tare_request_duration, else tare_duration."""
        return self.config.tare_request_duration or self.config.tare_duration

    def tare(self) -> None:
        """Declare the force zero now: over the next tare_request_duration s, at once if 0."""
        duration = self.tare_request_duration
        if duration <= 0.0 and self._last_raw is not None:
            self.r_tare = self._last_raw.copy()
            self._method_restart()
        else:
            self._start_window(duration, fit=False)

    def close(self) -> None:
        """Stop what runs beside the estimator (`calibration: online`'s worker process).

        Idempotent; the estimator keeps working on its current model (no more learning).
        """
        if self.online is not None:
            self.online.close()

    def set_calibrating(self, on: bool) -> None:
        """Start (True) or end (False) free-motion calibration: the force must be zero meanwhile.

        Ending it fits the model residual to the samples seen and tares on them.
        """
        if on and not self.calibrating:
            self.fit.clear()
            self._stats_clear()
        if not on and self.calibrating:
            self._finish(fit=True)
            ly, ly2 = self.pipeline.regressor_states()
            if ly is not None:
                self.pipeline.set_correction_state(ly, ly2, self.theta)
        self.calibrating = bool(on)

    @property
    def stamp(self) -> float | None:
        """Return the stamp of the last processed sample."""
        return self._last_stamp

    def update(self, stamp_s: float, q: np.ndarray, qd: np.ndarray, effort: np.ndarray
               ) -> Estimate:
        """Process one sample; raise ValueError for a bad one (nothing is changed then)."""
        stamp = float(stamp_s)
        try:   # three vectors of n values, in one copy (else _sample says what is wrong)
            sample = np.array((q, qd, effort), dtype=float).reshape(3, 1, self.n)
        except ValueError:
            sample = self._sample(q, qd, effort)
        # sample . 0 is 0 if every value is finite, else nan (0 inf = nan): one call for all.
        if not (math.isfinite(stamp) and math.isfinite(np.vdot(sample, self._zeros))):
            raise ValueError('non-finite stamp, position, velocity or effort')
        flags: list[str] = []
        if self._last_stamp is not None:
            if stamp == self._last_stamp:
                raise ValueError(f'stamp {stamp} repeats the previous one')
            if stamp < self._last_stamp:
                self.reset()
                flags.append('reset')
            elif stamp - self._last_stamp > self.config.max_gap:
                self._restart()
                flags.append('gap')
        step = 0.0 if self._last_stamp is None else stamp - self._last_stamp
        q, qd, effort = sample[0], sample[1], sample[2]
        wrench = self._run(np.array([stamp]), np.array([step]), q, qd, effort)[0]
        if self._last_in_window:
            flags.append(self._last_in_window)
        if self._last_singular:
            flags.append('singular')
        flags.extend(self._method_flags())
        cov = np.zeros((6, 6))
        cov[self._cov_index] = self._last_cov    # at the estimated components' indices
        if self.config.frame == 'tool':
            rotate = np.zeros((6, 6))
            rotate[:3, :3] = self._last_rotation.T
            rotate[3:, 3:] = self._last_rotation.T
            cov = rotate @ cov @ rotate.T
        # Invalid while calibrating or taring (the window's flag) and near a singularity.
        valid = not (self._last_in_window or self._last_singular)
        estimate = Estimate(stamp=stamp, wrench=wrench, valid=valid, covariance=cov,
                            joint_torque=self._last_raw - self.r_tare,
                            estimated=self.estimated.copy(), frame=self.config.frame,
                            flags=tuple(flags))
        if self.online is not None:   # learns from it; may switch the model for the next
            self.online.add(estimate, q[0], qd[0], self._last_raw)
        return estimate

    def update_batch(self, stamps: np.ndarray, q: np.ndarray, qd: np.ndarray,
                     effort: np.ndarray, joint_torques: np.ndarray | None = None
                     ) -> np.ndarray:
        """Process N samples; return the wrenches (N, 6), the same as looping `update`.

        Rows `update` would reject (non-finite values, repeated stamps) are skipped and keep
        the previous output; a stamp going backwards resets, a gap above max_gap restarts the
        filters. Runs between such events are computed vectorised. `joint_torques`, an (N, n)
        array, receives `Estimate.joint_torque` of every row (the method's fused kernel, which
        returns only the last, is then not used: slower, the same values).
        """
        stamps = np.asarray(stamps, dtype=float).reshape(-1)
        q, qd, effort = (np.asarray(v, dtype=float) for v in (q, qd, effort))
        count = stamps.shape[0]
        ok = self._check(stamps, q, qd, effort)
        if self.online is not None:   # the model may switch at any sample: one at a time
            return self._update_rows(stamps, q, qd, effort, ok, joint_torques)
        out = np.empty((count, 6))
        # Break the data into runs of good rows with increasing stamps and no gaps.
        good = np.flatnonzero(ok)
        i = 0
        while i < count:
            if not ok[i] or (self._last_stamp is not None and stamps[i] == self._last_stamp):
                out[i] = self._last_wrench
                if joint_torques is not None:
                    joint_torques[i] = (0.0 if self._last_raw is None
                                        else self._last_raw - self.r_tare)
                i += 1
                continue
            stamp = stamps[i]
            if self._last_stamp is not None:
                if stamp < self._last_stamp:
                    self.reset()
                elif stamp - self._last_stamp > self.config.max_gap:
                    self._restart()
            # The run continues while the next row is good and its step is in (0, max_gap].
            start = int(np.searchsorted(good, i))
            j = i + 1
            if start + 1 < len(good):
                rows = good[start:]
                contiguous = rows - rows[0] == np.arange(len(rows))
                steps = np.diff(stamps[rows])
                breaks = ~contiguous[1:] | (steps <= 0.0) | (steps > self.config.max_gap)
                stop = np.flatnonzero(breaks)
                j = int(rows[stop[0]]) + 1 if stop.size else int(rows[-1]) + 1
            self._torques_out = None if joint_torques is None else joint_torques[i:j]
            try:
                out[i:j] = self._run(stamps[i:j], self._steps(stamps[i:j]), q[i:j], qd[i:j],
                                     effort[i:j])
            finally:
                self._torques_out = None
            i = j
        return out

    def _update_rows(self, stamps: np.ndarray, q: np.ndarray, qd: np.ndarray,
                     effort: np.ndarray, ok: np.ndarray, joint_torques: np.ndarray | None
                     ) -> np.ndarray:
        """update_batch as a loop of `update` (rows it rejects keep the previous output)."""
        out = np.empty((stamps.shape[0], 6))
        for i in range(stamps.shape[0]):
            if ok[i] and (self._last_stamp is None or stamps[i] != self._last_stamp):
                estimate = self.update(stamps[i], q[i], qd[i], effort[i])
                out[i] = estimate.wrench
                if joint_torques is not None:
                    joint_torques[i] = estimate.joint_torque
                continue
            out[i] = self._last_wrench
            if joint_torques is not None:
                joint_torques[i] = 0.0 if self._last_raw is None else self._last_raw - self.r_tare
        return out

    # --- time line --------------------------------------------------------------------------

    def _check(self, stamps: np.ndarray, q: np.ndarray, qd: np.ndarray, effort: np.ndarray
               ) -> np.ndarray:
        """Check the shapes (ValueError) and return which rows are finite."""
        self._check_shapes(stamps.shape[0], q, qd, effort)
        return (np.isfinite(stamps) & np.isfinite(q).all(1) & np.isfinite(qd).all(1)
                & np.isfinite(effort).all(1))

    def _check_shapes(self, rows: int, q: np.ndarray, qd: np.ndarray, effort: np.ndarray
                      ) -> None:
        """Raise ValueError naming the first of q, qd, effort that is not (rows, n)."""
        n = self.n
        for name, v in (('q', q), ('qd', qd), ('effort', effort)):
            if v.ndim != 2 or v.shape != (rows, n):
                raise ValueError(f'{name} must have shape ({rows}, {n}) in joint '
                                 f'order {list(self.model.joint_names)}, got {v.shape}')

    def _sample(self, q: np.ndarray, qd: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Return q, qd and effort of other shapes as one sample (3, 1, n), or ValueError why not.

        Each may have any shape of n values (a column, a row); one of another size is named.
        """
        rows = [np.asarray(v, dtype=float).reshape(1, -1) for v in (q, qd, effort)]
        self._check_shapes(1, *rows)
        return np.array(rows)

    def _steps(self, stamps: np.ndarray) -> np.ndarray:
        """Return the steps dt to each stamp of a run from the last one processed (0 at start)."""
        dt = np.empty(stamps.shape[0])
        dt[0] = stamps[0] - (self._last_stamp if self._last_stamp is not None else stamps[0])
        dt[1:] = stamps[1:] - stamps[:-1]
        return dt

    def _start_window(self, duration: float, fit: bool) -> None:
        self._window = duration if duration > 0.0 else None
        self._window_end: float | None = None
        self._window_fit = fit and duration > 0.0
        if fit:
            self.fit.clear()
        self._stats_clear()
        if self._window is None:
            self._pending_instant_tare = True
        else:
            self._pending_instant_tare = False

    def _stats_clear(self) -> None:
        self._sum_r = np.zeros(self.n)
        self._sum_y = np.zeros((self.n, self.p))
        self._sum_s = np.zeros((self.n, self.fit.extra))   # the candidate friction shapes
        self._count = 0

    def _finish(self, fit: bool) -> None:
        """End a tare/calibration window: fit theta (if asked), then tare on the same samples."""
        self._reshaped = False
        if fit:
            before = (self.regressor.coulomb_velocity, self.regressor.stribeck_velocity) \
                if self.regressor is not None else None
            theta = self.fit.solve()
            report = self.fit.report
            if theta is None:   # refused: keep the last good model (and say why)
                self.calibration_message = f'calibration refused: {report.refused}'
            else:
                self.theta = theta
                self.calibrated = True
                self.calibration_message = ''
                pairs = self.regressor.friction_pairs if self.regressor is not None else []
                if pairs and self.fit.selected != before:   # the fit chose another shape
                    self.regressor.set_friction_velocities(*self.fit.selected)
                    k = pairs.index(self.fit.selected)
                    ext = np.concatenate([self._sum_y, self._sum_s], axis=-1)
                    self._sum_y = self.regressor.select(ext, k)
                    self._reshaped = True   # L[Y]'s filter states take the chosen shape
                    self._reshaped_pair = k
                    self.pipeline.reshape(k)
        if self._count:
            self.r_tare = (self._sum_r + self._sum_y @ self.theta) / self._count
        self._window = None
        self._window_end = None
        self._window_fit = False
        self._method_restart()

    def _restart(self) -> None:
        """A gap: restart the filters from the next sample, keep tare and calibration."""
        self.pipeline.reset()
        self._method_restart()

    def _run(self, stamps: np.ndarray, dt: np.ndarray, q: np.ndarray, qd: np.ndarray,
             tau: np.ndarray) -> np.ndarray:
        """Process a run of good samples with increasing stamps (no gap, no reset inside).

        `_torques_out` (count, n), if set (update_batch), receives each row's tared low-passed
        residual.
        """
        count = stamps.shape[0]
        torques = self._torques_out
        if (self._window is None and not self.calibrating and self.r_tare is not None
                and not self._pending_instant_tare and torques is None):
            fused = self._steady_run(dt, q, qd, tau)
            if fused is not None:   # the method's steady running in one compiled call
                wrench, singular, last_raw = fused
                self._last_in_window = ''
                return self._record(stamps, q, wrench, singular, last_raw)
        keep = self.p > 0 and ((self._window is not None and self._window_fit)
                               or self.calibrating)
        sig = self.pipeline.run(dt, q, qd, tau, self.theta, keep)
        raw = sig.residual + sig.correction
        if self.r_tare is None or self._pending_instant_tare:
            self.r_tare = raw[0].copy()
            self._pending_instant_tare = False
        forces = np.empty((count, self.m))
        singular = np.zeros(count, dtype=bool)
        k = 0
        while k < count:
            stop = count
            window = self._window is not None
            if window and self._window_end is None:
                self._window_end = float(stamps[k]) + float(self._window)
            if window:
                stop = k + int(np.searchsorted(stamps[k:], self._window_end, side='left'))
                stop = max(stop, k)
            if window or self.calibrating:
                self._accumulate(sig, k, stop)
                if stop > k and stop == count:
                    self._last_in_window = ('calibrating' if self._window_fit or self.calibrating
                                            else 'taring')
            if stop == count and not (window or self.calibrating):
                self._last_in_window = ''
            if stop > k:
                rho = raw[k:stop] - self.r_tare
                if torques is not None:
                    torques[k:stop] = rho
                f, s = self._forces(sig, rho, k, stop)
                forces[k:stop] = f
                singular[k:stop] = s
            if window and stop < count:
                fit = self._window_fit
                self._finish(fit=fit)
                if self._reshaped:   # another friction shape: L[Y] of the rest follows it
                    self.pipeline.reshape(self._reshaped_pair, sig, stop, qd)
                if fit and sig.regressor is not None:
                    raw[stop:] = sig.residual[stop:] + sig.regressor[stop:] @ self.theta
                    self.pipeline.refit(sig, stop, self.theta)
                    self.pipeline.set_correction_state(*self.pipeline.regressor_states(),
                                                       self.theta)
            k = stop
        wrench = np.zeros((count, 6))
        wrench[:, list(self.indices)] = forces
        return self._record(stamps, q, wrench, singular, raw[-1].copy())

    def _record(self, stamps: np.ndarray, q: np.ndarray, wrench: np.ndarray,
                singular: np.ndarray, last_raw: np.ndarray) -> np.ndarray:
        """Keep what the next run and `update` need; rotate to the tool frame if asked."""
        self._last_raw = last_raw
        self._last_stamp = float(stamps[-1])
        self._last_singular = bool(singular[-1])
        if self.config.frame == 'tool':
            rot = self.model.fk(q)[:, :3, :3]
            wrench[:, :3] = np.einsum('kji,kj->ki', rot, wrench[:, :3])
            wrench[:, 3:] = np.einsum('kji,kj->ki', rot, wrench[:, 3:])
            self._last_rotation = rot[-1]
        self._last_wrench = wrench[-1].copy()
        return wrench

    def _accumulate(self, sig: Signals, start: int, stop: int) -> None:
        if stop <= start:
            return
        r = sig.residual[start:stop]
        self._count += stop - start
        if sig.regressor is None:   # a tare only: theta is fixed, L[Y theta] is enough
            self._sum_r += (r + sig.correction[start:stop]).sum(axis=0)
            return
        y = sig.regressor[start:stop]
        self._sum_r += r.sum(axis=0)
        self._sum_y += y.sum(axis=0)
        shapes = sig.shapes[start:stop] if sig.shapes is not None else None
        if shapes is not None:
            self._sum_s += shapes.sum(axis=0)
        self.fit.add(y, -r, shapes, sig.dt[start:stop])   # averaged over FIT_WINDOW

    def _first_estimate(self, g0: np.ndarray, rho0: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Return the wrench of one sample by weighted DLS and its covariance (filters' start)."""
        variance = self._measurement_variance()
        f0, gain, _ = dls(g0[None], rho0[None], 1.0 / variance, self.config.singular_threshold)
        return f0[0], (gain[0] * variance) @ gain[0].T

    def _measurement_variance(self) -> np.ndarray:
        """Variance of the low-passed torque noise at the nominal sample time (1 kHz)."""
        if getattr(self, '_variance_cache', None) is None:
            alpha = float(lowpass_alpha(1e-3, self.config.cutoff))
            self._variance_cache = self.r_v * lowpass_noise_factor(alpha,
                                                                   self.config.filter_order)
        return self._variance_cache

    # --- method hooks -----------------------------------------------------------------------

    def _method_reset(self) -> None:
        self._method_restart()

    def _method_restart(self) -> None:
        """The residual jumped (tare, calibration, gap): restart the method's own state."""

    def _method_flags(self) -> tuple[str, ...]:
        return ()

    def _forces(self, sig: Signals, rho: np.ndarray, start: int, stop: int
                ) -> tuple[np.ndarray, np.ndarray]:
        """Return the estimated components (stop - start, m) and singular flags."""
        raise NotImplementedError

    def _steady_run(self, dt: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Optionally run pipeline and method fused (no window, tare known).

        Return (wrenches (N, 6), singular flags (N,), last raw residual) with every state
        advanced exactly as the general path would, or None to take the general path.
        """
        return None

