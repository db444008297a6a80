"""Online calibration: the free-motion fit refined in use, in contact on the null space of J^T.

`calibration: online` (docs/calibration.md, "Online calibration"). The estimator keeps
accumulating the normal equations of the SAME fit as a free-motion calibration
(`calibration.CalibrationFit`: regressor, prior, h-block cross-validation, bounds, friction
shape choice, M(q) check) over a sliding window of stamp time, and refits periodically:
- while the contact detector (`contact.ContactDetector`, the estimator's own, fed with its
  estimates) reports no contact within `online_calibration_guard` s, a sample's equations are
  used whole: r = -Y theta (the force is zero);
- otherwise only their projection onto the complement of range(J^T) of the estimated
  components, N = I - J^T (J^T)^+: N r = -N Y theta, in which the contact force J^T F drops
  out (4 of 7 directions on a 7-joint arm for a 3-D force);
- every `online_calibration_period` s of stamp time the window's blocks are fitted; the model
  switches, `APPLY_AFTER` periods of stamp time later, only to a fit the checks accept (else
  the last good model stays and `Estimator.calibration_message` says why).
Cost: the sample path only buffers the sample and runs the contact detector; the regressor,
the projection, the normal equations and the refits run in one worker PROCESS (multiprocessing,
'spawn' context: its own interpreter and GIL, so its Python and numpy work never holds up the
sample path), fed with chunks of samples through a pipe, in order. A refit's result is taken
at a fixed stamp (waiting for it only if it is not done), so the estimates depend on the data
only, not on the timing: `update_batch` == looping `update`; or, with `wait_for_refits` False
(the node), at the first sample after that stamp at which it is ready, never waiting. The
process is started (and waited for) when the estimator is built and stopped by `close()`
(also when the OnlineCalibration is collected, at interpreter exit, or when its parent dies).
"""

from __future__ import annotations

from collections import deque
import contextlib
import copy
from dataclasses import dataclass, field
import fcntl
import math
import multiprocessing
import os
import signal
import sys
import time
import types
from typing import Any
import weakref

import numpy as np

from ssarm_force_estimator.estimation.calibration import (
    CalibrationFit,
    _Block,
    check_configurations,
)
from ssarm_force_estimator.estimation.contact import ContactDetector
from ssarm_force_estimator.estimation.filters import lowpass, lowpass_alpha

BLOCK_SECONDS = 0.25   # s of stamp time per cross-validation block (the offline fit: 250 samples)
CHUNK = 50             # samples handed to the worker at a time
SETTLE = 20            # samples after a filter restart or a model switch left out (transient)
MIN_FREE = 100         # free samples in the window needed to re-tare with a new model
APPLY_AFTER = 0.9      # periods of stamp time between a refit's start and its use (a refit of
                       # a 20 s window takes ~0.4-0.8 s on a loaded machine: measured)
WORKER_NICE = 5        # added niceness of the worker process (the sample path first)
RESTART_AT_SWITCH = False  # restart the method (kalman) at a switch (measured: no gain)
START_TIMEOUT = 120.0  # s: the worker process's start-up (imports) before giving up
STOP_TIMEOUT = 5.0     # s: a worker process's orderly stop before it is terminated
PIPE_SETSIZE = 1031    # fcntl F_SETPIPE_SZ (Linux)
PIPE_BYTES = 1 << 20   # the job pipe's buffer: ~100 chunks (s of data) if the worker is busy
UNREACHABLE = 1e12     # N m: the online detector's joint thresholds (the force decides)
FIT_BLOCKS = 10        # at most this many cross-validation blocks per refit (merged)
HELD_TOLERANCE = 0.0   # standard errors of the held-out comparison a new model may lose by
                       # (measured at 1.0: KUKA 2.12x -> 2.08x, Panda 2.91x -> 4.07x, xArm6
                       # 4.34 % -> 7.61 %: worse; the rejections were not within the noise)
HOLDOUT = 250          # newest free samples held out to validate a new fit against the current
FREE_HISTORY = 16      # blocks out of the window whose free samples the tare may still use


def null_space_projector(jacobian: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """Return N = I - J^T (J^T)^+ (..., n, n) for Jacobians (..., m, n) of the estimated rows.

    N J^T = 0: the projection of a joint torque onto the complement of range(J^T), where no
    tip wrench of these components acts. Near a singularity the pseudo-inverse drops the
    directions below rcond x the largest singular value (their torque is kept: J^T hardly
    reaches them).
    """
    jt = np.swapaxes(np.asarray(jacobian, dtype=float), -1, -2)     # (..., n, m)
    n = jt.shape[-2]
    return np.eye(n) - jt @ np.linalg.pinv(jt, rcond=rcond)


@dataclass
class _WindowBlock:
    """One block of the window: its fit equations, its free samples' sums, its time span."""

    start: float
    end: float
    block: _Block
    sum_r: np.ndarray          # (n,) sum of the nominal residual over the free samples
    sum_y: np.ndarray          # (n, p + S) sum of L[Y, shapes] over them
    free_block: _Block          # the free samples' equations alone (they score the fit)
    free: int = 0


@dataclass
class OnlineResult:
    """What a refit gave: theta (None: refused), the friction pair, the tare, the report."""

    theta: np.ndarray | None
    pair: tuple[float, float] | None
    tare: np.ndarray | None
    message: str = ''
    samples: int = 0
    free: int = 0
    report: Any = None
    stats: dict = field(default_factory=dict)


class OnlineCalibration:
    """The online refinement of one estimator's model (see the module docstring)."""

    def __init__(self, estimator: Any) -> None:
        config = estimator.config
        self.estimator = estimator
        self.n = estimator.n
        self.period = float(config.online_calibration_period)
        self.guard = float(config.online_calibration_guard)
        # The worker's state: a copy here (for `equations`, tests) and one in the process.
        self.worker = _Worker(estimator)
        self.regressor = self.worker.regressor
        # The tool force decides (the joint torques' null-space part is what is learned).
        self._detector_config = config.replace(contact_torque_threshold=[UNREACHABLE],
                                               contact_cusum=False)
        self.detector = ContactDetector.for_estimator(self._detector_config, estimator)
        self.refits = 0          # refits taken (accepted or not)
        self.accepted = 0
        self.last: OnlineResult | None = None
        self.errors: list[str] = []   # the worker's, as of its latest answer
        self.handed = 0           # samples handed to the worker, and those near a contact
        self.handed_contact = 0
        self._rows: list[tuple] = []
        self._model = self._current_model()
        self._theta = estimator.theta
        self._settle = 0
        self._last_contact = -math.inf      # stamp of the latest contact already handed on
        self._next_refit: float | None = None
        self._pending: tuple[float, int] | None = None   # (stamp to apply at, job id)
        self._seen = False
        self._jobs_sent = 0
        self._answers: dict[int, tuple] = {}   # answers read ahead (`_ready`)
        # True: a refit's result is taken at its stamp, waited for if late (the estimates
        # depend on the data only). False (a real-time node): taken at the first sample at or
        # after that stamp at which it is ready; no wait, the next refit starts after it.
        self.wait_for_refits = True
        self._process: Any = None
        self._start_worker()

    # --- the worker process ------------------------------------------------------------------

    def _start_worker(self) -> None:
        """Start the worker process and wait until it is ready (its imports take seconds)."""
        context = multiprocessing.get_context('spawn')
        # Pipes, written by the caller's thread (no feeder thread to share the GIL with); the
        # job pipe's buffer enlarged so that a busy worker does not block the sample path.
        job_reader, self._jobs = context.Pipe(duplex=False)
        self._results, result_writer = context.Pipe(duplex=False)
        with contextlib.suppress(OSError, AttributeError):
            fcntl.fcntl(self._jobs.fileno(), PIPE_SETSIZE, PIPE_BYTES)
        self._process = context.Process(target=_serve, args=(self.worker, job_reader,
                                                             result_writer),
                                        name='online_calibration', daemon=True)
        # The child must not re-run the host's main script (spawn does, to find what the
        # arguments need: an unguarded script would recurse, a guarded one costs its imports);
        # the worker needs only this package: hide __main__ while the process is started.
        main = sys.modules.get('__main__')
        sys.modules['__main__'] = types.ModuleType('__main__')
        try:
            self._process.start()
        finally:
            if main is not None:
                sys.modules['__main__'] = main
        job_reader.close()
        result_writer.close()
        self._finalizer = weakref.finalize(self, _stop, self._process, self._jobs,
                                           self._results)
        kind, *_ = self._receive(START_TIMEOUT)
        if kind != 'ready':
            self.close()
            raise RuntimeError('online calibration: the worker process did not start')

    def _send(self, *job: Any) -> int:
        """Queue a job for the worker (not waiting); return its id."""
        self._jobs_sent += 1
        if self._process is not None:
            with contextlib.suppress(OSError):   # the worker is gone: its next answer says so
                self._jobs.send((self._jobs_sent, *job))
        return self._jobs_sent

    def _receive(self, timeout: float | None = None) -> tuple:
        """The worker's next answer; ('dead', reason) if it stopped or did not answer."""
        process = self._process
        waited = 0.0
        while process is not None:
            try:
                if self._results.poll(1.0):
                    return self._results.recv()
            except (EOFError, OSError):
                return ('dead', f'the worker process ended (exit code {process.exitcode})')
            else:
                waited += 1.0
                if not process.is_alive():
                    return ('dead', f'the worker process ended (exit code {process.exitcode})')
                if timeout is not None and waited >= timeout:
                    return ('dead', f'the worker process did not answer in {timeout:g} s')
        return ('dead', 'the worker process is stopped')

    def _ready(self, job: int) -> bool:
        """Whether the answer to job `job` is in (reading what has come, not waiting)."""
        try:
            while job not in self._answers and self._results.poll(0.0):
                answer = self._results.recv()
                self._answers[answer[1]] = answer
        except (EOFError, OSError):
            return True   # the worker is gone: `_answer` says so
        return job in self._answers

    def _answer(self, job: int) -> tuple:
        """Wait for the answer to job `job` (answers come in order)."""
        while True:
            answer = self._answers.pop(job, None) or self._receive()
            if answer[0] == 'dead':
                if self._process is not None:
                    self.errors.append(answer[1])
                    self.close()
                    self._rows.clear()
                return answer
            if answer[1] == job:
                self.errors = list(answer[3])
                return answer
            self._answers[answer[1]] = answer   # another job's (a pending refit's): kept

    def configure_worker(self, name: str, value: Any) -> None:
        """Set one attribute of the worker's state in the process (tests: a picklable value)."""
        setattr(self.worker, name, value)
        self._send('set', name, value)

    # --- sample path (the estimator's thread) ------------------------------------------------

    def _current_model(self) -> tuple[np.ndarray, int]:
        """(theta, index of the friction pair it is meant for) of the estimator now."""
        est = self.estimator
        reg = est.regressor
        pair = (float(reg.coulomb_velocity), float(reg.stribeck_velocity))
        pairs = self.regressor.friction_pairs
        return est.theta.copy(), (pairs.index(pair) if pair in pairs else -1)

    def add(self, estimate: Any, q: np.ndarray, qd: np.ndarray, raw: np.ndarray) -> None:
        """Take one processed sample: its estimate, q, qd (n,) and the raw residual (n,)."""
        if self._process is None:   # closed (or the worker died): no more learning
            return
        stamp = float(estimate.stamp)
        flags = estimate.flags
        if self.estimator.theta is not self._theta:   # fitted outside (start-up, calibrating)
            self._model_changed()
        fresh = not self._seen or 'reset' in flags or 'gap' in flags
        if 'reset' in flags:
            self.detector.reset()
        declared = 'taring' in flags or 'calibrating' in flags
        if declared:   # declared free (the start-up tare, ~/tare)
            self.detector.reset()
            contact = False
        else:
            w = estimate.wrench
            force = math.hypot(w[0], w[1], w[2]) if estimate.valid else 0.0
            contact = self.detector.update(stamp, force, estimate.joint_torque.tolist(),
                                           qd.tolist())
        if fresh:
            self._settle = SETTLE
        usable = self._settle <= 0
        self._settle -= 1
        self._rows.append((stamp, q.copy(), qd.copy(), raw.copy(), contact, fresh, usable,
                           self._model, declared))
        self._seen = True
        rows = self._rows
        if len(rows) > CHUNK and rows[-1][0] >= rows[CHUNK - 1][0] + self.guard:
            self._dispatch()
        if self._next_refit is None:
            self._next_refit = stamp + self.period
        elif stamp >= self._next_refit and self._pending is None:
            self._next_refit = stamp + self.period
            self._pending = (stamp + APPLY_AFTER * self.period,
                             self._send('refit', self._model, time.monotonic()))
        if self._pending is not None and stamp >= self._pending[0] and (
                self.wait_for_refits or self._ready(self._pending[1])):
            job = self._pending[1]
            self._pending = None
            self._apply(job)

    def _dispatch(self) -> None:
        """Hand the first CHUNK rows to the worker, contact dilated by the guard both ways."""
        rows = self._rows
        stamps = np.array([r[0] for r in rows])
        contact = np.array([r[4] for r in rows])
        chunk = rows[:CHUNK]
        del rows[:CHUNK]
        t = stamps[:CHUNK]
        near = np.zeros(CHUNK, dtype=bool)
        touched = stamps[contact]
        if touched.size:
            lo = np.searchsorted(touched, t - self.guard, side='left')
            hi = np.searchsorted(touched, t + self.guard, side='right')
            near = hi > lo
        near |= t - self._last_contact <= self.guard
        near &= ~np.array([r[8] for r in chunk])   # declared free: whole equations
        self.handed += CHUNK
        self.handed_contact += int(near.sum())
        if contact[:CHUNK].any():
            self._last_contact = float(t[contact[:CHUNK]][-1])
        self._send('rows', _pack(chunk), near)

    def _apply(self, job: int) -> None:
        """Take a refit's result (waiting for it): switch the model only to an accepted fit."""
        est = self.estimator
        answer = self._answer(job)
        if answer[0] == 'dead':   # the last good model stays; say why
            result = OnlineResult(None, None, None, f'online calibration failed: {answer[1]}')
        else:
            result = answer[2]
        self.refits += 1
        self.last = result
        if result.theta is None:
            if result.message:
                est.calibration_message = result.message
            return
        theta = np.array(result.theta, dtype=float)
        if not np.all(np.isfinite(theta)):   # never a non-finite model (solve checks too)
            est.calibration_message = 'online calibration refused: the fit is not finite'
            return
        reg = est.regressor
        if result.pair is not None and result.pair != (reg.coulomb_velocity,
                                                       reg.stribeck_velocity):
            reg.set_friction_velocities(*result.pair)
        est.theta = theta
        est.calibrated = True
        est.calibration_message = ''
        if result.tare is not None and np.all(np.isfinite(result.tare)):
            est.r_tare = result.tare
        pipeline = est.pipeline
        pipeline.kernel_primed[3:5] = False   # L[Y theta] restarts from the new model's value
        pipeline._steady_cache = None
        if pipeline.state is not None:
            pipeline.state.pop('lyt', None)
            pipeline.state.pop('c2', None)
        if hasattr(est, 'stiction_variance'):   # kalman's stiction band: the new friction
            est.stiction_variance = est._stiction(theta)
        if RESTART_AT_SWITCH:
            est._method_restart()
        self.accepted += 1
        self._model_changed()

    def _model_changed(self) -> None:
        """The estimator's model changed: the rows from now on carry it.

        The detector takes its stiction band and Stribeck velocity (same contact state).
        """
        est = self.estimator
        self._model = self._current_model()
        self._theta = est.theta
        self._settle = SETTLE
        detector = ContactDetector.for_estimator(self._detector_config, est)
        detector.in_contact = self.detector.in_contact
        self.detector = detector

    def equations(self, *args: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The worker's `_Worker.equations` (here, on this process's copy of its state)."""
        return self.worker.equations(*args)

    def contact_share(self) -> float:
        """The share of the samples handed on that were used in the null space only."""
        return self.handed_contact / max(self.handed, 1)

    def wait(self) -> None:
        """Block until the worker has processed everything handed to it (tests, tools)."""
        if self._process is not None:
            self._answer(self._send('sync'))

    @property
    def running(self) -> bool:
        """Whether the worker process is alive."""
        return self._process is not None and self._process.is_alive()

    def close(self) -> None:
        """Stop the worker process (after the jobs handed to it; terminated if it hangs).

        Idempotent. Learning stops; the estimator keeps its current model.
        """
        if self._process is not None:
            self._process = None
            self._finalizer()


def _merged(blocks: list[_Block]) -> _Block:
    """The sum of blocks' normal equations (one block)."""
    total = blocks[0]
    for block in blocks[1:]:
        total = total.merge(block)
    return total


def _pack(rows: list[tuple]) -> tuple:
    """A chunk of sample rows as arrays (one pickle of a few arrays, not of 50 tuples)."""
    numbers: dict[int, int] = {}
    models: list[tuple] = []
    index = np.empty(len(rows), dtype=np.int64)
    for k, row in enumerate(rows):
        model = row[7]
        if id(model) not in numbers:
            numbers[id(model)] = len(models)
            models.append(model)
        index[k] = numbers[id(model)]
    return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
            np.array([r[5] for r in rows]), np.array([r[6] for r in rows]), models, index)


class _Worker:
    """The worker's state and work: equations, window and refits (run in the process)."""

    def __init__(self, estimator: Any) -> None:
        config = estimator.config
        self.n = estimator.n
        self.model = estimator.model
        self.window = float(config.online_calibration_window)
        self.cutoff = float(config.cutoff)
        self.order = int(config.filter_order)
        # Its own regressor (the configured friction pair; its columns of every candidate pair
        # ride along) and a pipeline using it for the M(q) check.
        self.regressor = copy.copy(estimator.regressor)
        self.regressor._terms_cache = None
        self.p = self.regressor.size
        self._pipeline = copy.copy(estimator.pipeline)
        self._pipeline.regressor = self.regressor
        self._check_frames = estimator.model.joint_frames(check_configurations(estimator.model))
        self.indices = list(estimator.indices)
        self.ridge = float(config.calibration_ridge)
        self.fit = CalibrationFit(self.regressor, self.n, self.ridge)
        self.extra = self.fit.extra
        self.errors: list[str] = []
        self._blocks: list[_WindowBlock] = []
        self._current: _WindowBlock | None = None
        self._ly: tuple[np.ndarray, ...] | None = None   # L[Y, shapes] filter states
        self._qd_prev: np.ndarray | None = None
        self._last_stamp: float | None = None
        self._free_history: deque[_WindowBlock] = deque(maxlen=FREE_HISTORY)

    def warm_up(self) -> None:
        """Load the compiled kernels the work uses (before the first sample, not at it)."""
        n = self.n
        q = np.zeros((1, n))
        self.regressor(q, q, q)
        self.regressor.shapes(q)
        self.model.jacobian(q)
        with contextlib.suppress(Exception):
            self._mass_matrices(np.zeros(self.p))

    def _guarded(self, chunk: tuple, near: np.ndarray) -> None:
        try:
            self._process(chunk, near)
        except Exception as exc:   # kept for the report; the model is untouched
            self.errors.append(f'{type(exc).__name__}: {exc}')
            self._ly = None

    def equations(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, target: np.ndarray,
                  ly: np.ndarray, near: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the equations (Y (N, n, p + S), target (N, n)) of samples.

        Whole where free; projected onto the null space of J^T (estimated rows) where `near`
        a contact, so that the contact force drops out.
        """
        if not near.any():
            return ly, target
        ly = ly.copy()
        target = target.copy()
        jac = self.model.jacobian(q[near])[:, self.indices, :]
        proj = null_space_projector(jac)
        ly[near] = proj @ ly[near]
        target[near] = np.einsum('kij,kj->ki', proj, target[near])
        return ly, target

    def _process(self, chunk: tuple, near: np.ndarray) -> None:
        """Regressor, filters, projection and normal equations of a chunk (`_pack`)."""
        stamps, q, qd, raw, fresh, usable, model_list, model_index = chunk
        count = stamps.shape[0]
        # Backward-difference acceleration and the low-pass, restarted where the estimator's
        # filters restarted (at rest: qdd = 0, the filter primed by its first input).
        prev = np.empty_like(qd)
        prev[1:] = qd[:-1]
        prev[0] = qd[0] if self._qd_prev is None else self._qd_prev
        dt = np.empty(count)
        dt[1:] = np.diff(stamps)
        last = self._last_stamp
        dt[0] = stamps[0] - last if last is not None and not fresh[0] else 1.0
        prev[fresh] = qd[fresh]
        dt[fresh] = 1.0
        qdd = (qd - prev) / dt[:, None]
        self._qd_prev = qd[-1].copy()
        self._last_stamp = float(stamps[-1])
        ext = np.concatenate([self.regressor(q, qd, qdd), self.regressor.shapes(qd)], axis=-1)
        alpha = lowpass_alpha(dt, self.cutoff)
        alpha[fresh] = 0.0   # a restarted filter takes its first input
        states = list(self._ly) if self._ly is not None else [None] * self.order
        out = ext
        for section in range(self.order):
            start = states[section] if states[section] is not None else out[0]
            out = lowpass(out, alpha, start)
            states[section] = out[-1].copy()
        self._ly = tuple(states)
        # The nominal residual r = raw - L[Y theta_used] (the model in effect at each row).
        target = -raw
        for number, model in enumerate(model_list):
            theta, pair = model
            if pair < 0 or not theta.any():
                continue
            rows_m = model_index == number
            target[rows_m] += np.einsum('kip,p->ki',
                                        self.regressor.select(out[rows_m], pair), theta)
        keep = usable
        if not keep.any():
            return
        ly, tgt = self.equations(q[keep], qd[keep], qdd[keep], target[keep], out[keep],
                                 near[keep])
        free = ~near[keep]
        self._accumulate(stamps[keep], ly, tgt, free, out[keep], target[keep])

    def _accumulate(self, stamps: np.ndarray, ly: np.ndarray, target: np.ndarray,
                    free: np.ndarray, ly_free: np.ndarray, target_free: np.ndarray) -> None:
        """Add equations to the window's blocks (a new block every BLOCK_SECONDS)."""
        p = self.p
        k = 0
        count = stamps.shape[0]
        while k < count:
            cur = self._current
            if cur is None or stamps[k] >= cur.start + BLOCK_SECONDS:
                if cur is not None:
                    self._blocks.append(cur)
                cur = self._current = _WindowBlock(
                    float(stamps[k]), float(stamps[k]), self._empty(), np.zeros(self.n),
                    np.zeros((self.n, p + self.extra)), self._empty())
            stop = k + int(np.searchsorted(stamps[k:], cur.start + BLOCK_SECONDS, side='left'))
            stop = max(stop, k + 1)
            part = slice(k, stop)
            self._add(cur.block, ly[part], target[part])
            f = free[part]
            if f.any():
                self._add(cur.free_block, ly[part][f], target[part][f])
                cur.sum_r -= target_free[part][f].sum(axis=0)
                cur.sum_y += ly_free[part][f].sum(axis=0)
                cur.free += int(f.sum())
            cur.end = float(stamps[stop - 1])
            k = stop
        latest = self._current.end
        kept = [b for b in self._blocks if b.end >= latest - self.window]
        # The free samples of blocks leaving the window stay available to the tare.
        self._free_history.extend(b for b in self._blocks[:len(self._blocks) - len(kept)]
                                  if b.free)
        self._blocks = kept

    def _empty(self) -> _Block:
        width = self.p + self.extra
        return _Block(np.zeros((self.n, width, width)), np.zeros((self.n, width)),
                      np.zeros(self.n))

    def _add(self, block: _Block, ly: np.ndarray, target: np.ndarray) -> None:
        """Add equations to one block through CalibrationFit.add (the fit's own sums)."""
        acc = CalibrationFit(self.regressor, self.n)
        acc.blocks = [block]
        acc.block_samples = 1 << 62
        p = self.p
        acc.add(ly[:, :, :p], target, ly[:, :, p:] if self.extra else None)

    def _held_error(self, held: list[_WindowBlock], theta: np.ndarray,
                    pair: tuple[float, float] | int | None) -> np.ndarray:
        """Joint-weighted squared error of a model on each held-out free block (normal eqs.).

        pair: the friction pair theta is meant for (or its index; -1 / None: the regressor's
        own columns). Joints are weighted by the inverse of their nominal mean square over
        all the held-out blocks.
        """
        pairs = self.regressor.friction_pairs
        index = pairs.index(pair) if isinstance(pair, tuple) and pair in pairs else pair
        total = None
        values = []
        for b in held:
            block = b.free_block
            if self.extra and isinstance(index, int) and index >= 0:
                block = self.fit._project(block, index)
            else:
                p = self.p
                block = _Block(block.normal[:, :p, :p], block.rhs[:, :p], block.square,
                               block.count)
            total = block if total is None else total.merge(block)
            values.append(block.square - 2.0 * block.rhs @ theta
                          + np.einsum('p,ipq,q->i', theta, block.normal, theta))
        weights = 1.0 / np.maximum(total.square, 1e-12)
        return np.array(values) @ weights

    def _mass_matrices(self, theta: np.ndarray) -> np.ndarray:
        """The calibrated M(q) at the check configurations (the estimator's, own regressor)."""
        return self._pipeline._mass(self._check_frames, 0, theta)

    def _refit(self, current: tuple[np.ndarray, int]) -> OnlineResult:
        """Fit the window through the free-motion fit (CalibrationFit.solve) and its checks.

        The newest free samples (HOLDOUT at least, when there are) are held out: the new fit
        is taken only if it predicts them no worse than the current model `current`.
        """
        blocks = list(self._blocks) + ([self._current] if self._current is not None else [])
        blocks = [b for b in blocks if b.block.count > 0]
        samples = sum(b.block.count for b in blocks)
        free = sum(b.free for b in blocks)
        held: list[_WindowBlock] = []
        wanted = max(HOLDOUT, free // 4)
        for b in reversed(blocks):
            if sum(h.free for h in held) >= wanted:
                break
            if b.free:
                held.append(b)
        if sum(h.free for h in held) < wanted or len(blocks) - len(held) < 3:
            held = []
        if not held and current[0].any():   # nothing to validate against: keep the model
            return OnlineResult(None, None, None, '', samples, free)
        blocks = [b for b in blocks if not any(b is h for h in held)]
        if len(blocks) < 3:
            return OnlineResult(None, None, None, '', samples, free)
        fit = CalibrationFit(self.regressor, self.n, self.ridge, self._mass_matrices)
        # Consecutive window blocks merged into at most FIT_BLOCKS cross-validation blocks: the
        # fit's cost grows with their number (80 blocks of a 20 s window: 1.2 s of CPU per
        # refit, more than the period; 20: 0.48 s; 10: see docs/calibration.md).
        group = -(-len(blocks) // FIT_BLOCKS)
        fit.blocks = [_merged([b.block for b in blocks[k:k + group]])
                      for k in range(0, len(blocks), group)]
        fit.count = samples
        score = [_merged(part) for part in (
            [b.free_block for b in blocks[k:k + group] if b.free_block.count]
            for k in range(0, len(blocks), group)) if part]
        if len(score) >= 3:   # the prior weight and the friction shape: by the free samples
            fit.score_blocks = score
        theta = fit.solve()
        report = fit.report
        if theta is None:
            reason = report.refused if report is not None else 'no fit'
            return OnlineResult(None, None, None, f'online calibration refused: {reason}',
                                samples, free, report)
        pair = tuple(fit.selected) if fit.selected is not None else None
        if held:
            # No worse than the current model within the sampling error of the difference
            # (HELD_TOLERANCE standard errors, from its spread over the held-out blocks).
            errors_new = self._held_error(held, theta, pair)
            errors_old = self._held_error(held, *current)
            diff = errors_new - errors_old
            new, old = errors_new.sum(), errors_old.sum()
            noise = (HELD_TOLERANCE * math.sqrt(diff.size * float(np.var(diff, ddof=1)))
                     if diff.size > 1 else 0.0)
            if not diff.sum() <= noise:
                return OnlineResult(None, None, None, (
                    f'online calibration: the new fit predicts the newest free samples worse '
                    f'than the current model ({new:.3g} > {old:.3g} + {noise:.2g}): kept'),
                    samples, free, report)
        tare = None
        # The tare of the new model: on the window's free samples, or, with too few, on the
        # most recent free samples seen before it (at least the start-up tare's).
        with_free = [b for b in blocks if b.free]
        for old in reversed(self._free_history):
            if sum(b.free for b in with_free) >= MIN_FREE:
                break
            with_free.append(old)
        count_free = sum(b.free for b in with_free)
        if count_free:
            pairs = self.regressor.friction_pairs
            sum_r = sum(b.sum_r for b in with_free)
            sum_y = sum(b.sum_y for b in with_free)
            if pairs and pair in pairs:
                y = self.regressor.select(sum_y, pairs.index(pair))
            else:
                y = sum_y[:, :self.p]
            tare = (sum_r + y @ theta) / count_free
        return OnlineResult(theta, pair, tare, '', samples, free, report)


def _serve(worker: _Worker, jobs: Any, results: Any) -> None:
    """The worker process: take jobs in order until None (or the parent is gone)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a Ctrl-C stops the parent, which stops us
    if WORKER_NICE:   # yield the CPU to the sample path
        with contextlib.suppress(OSError):
            os.nice(WORKER_NICE)
    worker.warm_up()
    results.send(('ready', 0, None, ()))
    parent = multiprocessing.parent_process()
    busy = 0.0
    while True:
        try:
            if not jobs.poll(1.0):
                if parent is not None and not parent.is_alive():
                    return
                continue
            job = jobs.recv()
        except (EOFError, OSError):   # the parent closed its end, or is gone
            return
        if job is None:
            return
        number, kind, *args = job
        began = time.monotonic()
        if kind == 'rows':
            worker._guarded(*args)
            busy += time.monotonic() - began
        elif kind == 'set':
            setattr(worker, *args)
        elif kind == 'refit':
            model, queued = args
            try:
                result = worker._refit(model)
            except Exception as exc:   # the last good model stays; say why
                result = OnlineResult(None, None, None,
                                      f'online calibration failed: {type(exc).__name__}: {exc}')
            result.stats.update(refit_seconds=time.monotonic() - began, rows_seconds=busy,
                                started_late=began - queued)
            busy = 0.0
            try:
                results.send(('refit', number, result, tuple(worker.errors)))
            except Exception:   # pragma: no cover - an unpicklable report: drop it
                result.report = None
                results.send(('refit', number, result, tuple(worker.errors)))
        else:   # 'sync'
            results.send((kind, number, None, tuple(worker.errors)))


def _stop(process: Any, jobs: Any, results: Any) -> None:
    """Stop a worker process: orderly (after its jobs), else terminate it; free the queues."""
    with contextlib.suppress(OSError, ValueError):   # already gone
        if process.is_alive():
            jobs.send(None)
    with contextlib.suppress(OSError, ValueError, AssertionError):
        process.join(STOP_TIMEOUT)
        if process.is_alive():
            process.terminate()
            process.join(STOP_TIMEOUT)
    for end in (jobs, results):
        end.close()
