"""Model compensation: the delay-matched, low-passed joint residual tau_model - tau_measured.

Two forms compute the same quantity r = L[J^T F - Y theta] (L: first-order low-pass, fc = cutoff):
- `acceleration` (TDE+SISE, paper): r = L[tau_model(q, qd, qdd) - tau] with qdd the backward
  difference of qd; as rnea is linear in qdd, L[M qdd] is M times the filtered acceleration.
  tau_model per `compensation`: none = M_bar qdd (pure TDE: everything else is taken as constant
  and removed by the tare), gravity = M_bar qdd + G_nominal(q), full = nominal rigid-body RNEA.
- `momentum` (momentum observer): r = L[p'] - L[tau + C^T qd - G] with p = M(q) qd, so that no
  acceleration is formed (De Luca and Mattone 2005); C^T qd = M' qd - C qd with M' the backward
  difference of M (as orocos KDL's ChainExternalWrenchEstimator does).
Everything is computed for a whole chunk of samples at once and carries its state to the next.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ssarm_force_estimator.estimation import kernels
from ssarm_force_estimator.estimation.calibration import Regressor
from ssarm_force_estimator.estimation.filters import derivative, lowpass, lowpass_alpha
from ssarm_force_estimator.model import RobotModel


@dataclass
class Signals:
    """Per-sample outputs of the pipeline for one chunk (N samples)."""

    jacobian: np.ndarray     # (N, 6, n) tip Jacobian, base frame
    residual: np.ndarray     # (N, n) low-passed residual r (nominal model)
    correction: np.ndarray   # (N, n) low-passed calibrated term L[Y theta]
    regressor: np.ndarray | None  # (N, n, p) L[Y], only while a fit collects samples
    qdd: np.ndarray          # (N, n) filtered acceleration (raw unless keep_acceleration)
    tau: np.ndarray          # (N, n) measured torque
    dt: np.ndarray           # (N,) step to each sample
    # The acceleration form also returns:
    unfiltered: np.ndarray | None = None  # (N, n) unfiltered residual + Y theta
    frames: tuple | None = None           # the joint frames (rotations, origins)
    mass: np.ndarray | None = None        # (N, n, n) the residual's M(q), only with keep_mass
    # and, while a fit collects samples, the unfiltered residual without Y theta and Y itself.
    unfiltered_model: np.ndarray | None = None      # (N, n)
    unfiltered_regressor: np.ndarray | None = None  # (N, n, p)
    # While a fit collects samples: L[the candidate friction shapes] (N, n, S), Regressor.shapes
    shapes: np.ndarray | None = None


class ResidualPipeline:
    """Stateful computation of `Signals` from (dt, q, qd, tau) chunks."""

    def __init__(self, model: RobotModel, form: str, compensation: str, m_bar: np.ndarray,
                 cutoff: float, regressor: Regressor | None, order: int = 2) -> None:
        if form not in ('acceleration', 'momentum'):
            raise ValueError(f'unknown residual form {form!r}')
        self.model = model
        self.form = form
        self.compensation = 'full' if form == 'momentum' else compensation
        self.m_bar = np.asarray(m_bar, dtype=float)
        self.cutoff = cutoff
        if order not in (1, 2):
            raise ValueError(f'filter order must be 1 or 2, got {order}')
        self.order = order
        # No calibration: an empty regressor (size 0) keeps one code path.
        self.regressor = regressor if regressor is not None else Regressor(model, (), 1.0)
        self.size = self.regressor.size
        self.state: dict[str, np.ndarray] | None = None
        self._chain = model.kernel_chain()
        self.reset()
        self.keep_acceleration = False   # filter qdd too (only the paper's eq. 10 needs it)
        self.keep_mass = False           # also return the residual's M(q) (kalman needs it)

    def reset(self) -> None:
        """Forget the filter states: the next sample primes them (taken at rest, qdd = 0)."""
        self.state = None
        # The compiled acceleration-form pipeline's filter states (kernels.acceleration_residual)
        self.kernel_state = np.zeros((6, self.model.n))
        self.kernel_primed = np.zeros(6, dtype=bool)
        self._steady_cache: tuple | None = None   # (dt, theta, arguments) of steady_arguments

    def set_correction_state(self, ly: np.ndarray, ly2: np.ndarray | None,
                             theta: np.ndarray) -> None:
        """Set the filter states of L[Y theta] from those of L[Y] (after theta changed)."""
        if self.state is not None:
            self.state['lyt'] = ly @ theta
            self.kernel_state[3] = self.state['lyt']
            self.kernel_primed[3] = True
            if ly2 is not None:
                self.state['c2'] = ly2 @ theta
                self.kernel_state[4] = self.state['c2']
                self.kernel_primed[4] = True

    def reshape(self, k: int, sig: Signals | None = None, start: int = 0,
                qd: np.ndarray | None = None) -> None:
        """The regressor switched to friction pair k: L[Y] takes that pair's shape columns.

        So do L[Y]'s filter states and, from sample `start` on, sig's L[Y] and Y (qd: the
        chunk's velocities). L[shape] was filtered alongside L[Y] (`_shapes`), so nothing restarts.
        """
        reg = self.regressor
        if self.state is not None:
            for ly, ls in (('ly', 'ls'), ('ly2', 'ls2')):
                if ly in self.state and ls in self.state:
                    self.state[ly] = reg.select(
                        np.concatenate([self.state[ly], self.state[ls]], axis=-1), k)
        if sig is None or sig.regressor is None or sig.shapes is None:
            return
        sig.regressor[start:] = reg.select(
            np.concatenate([sig.regressor[start:], sig.shapes[start:]], axis=-1), k)
        if sig.unfiltered_regressor is not None:
            sig.unfiltered_regressor[start:] = reg.select(np.concatenate(
                [sig.unfiltered_regressor[start:], reg.shapes(qd[start:])], axis=-1), k)

    def regressor_states(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Return the filter states of L[Y] (first and second section), if tracked."""
        if self.state is None:
            return None, None
        return self.state.get('ly'), self.state.get('ly2')

    def run(self, dt: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
            theta: np.ndarray, keep_regressor: bool) -> Signals:
        """Process N samples; dt[k] is the step to sample k (dt[0] unused after a reset).

        L[Y] (N, n, p) is filtered only when `keep_regressor` (a fit is collecting samples);
        otherwise only the n-vector L[Y theta] is, which is far cheaper.
        """
        fresh = self.state is None
        dt = np.array(dt, dtype=float, copy=True)
        alpha = lowpass_alpha(dt, self.cutoff)
        if fresh:
            dt[0] = 1.0
            alpha[0] = 1.0
        st = self.state if not fresh else {}
        use_regressor = self.size > 0 and (keep_regressor or bool(theta.any()))
        run = self._run_acceleration if self.form == 'acceleration' else self._run_momentum
        return run(dt, alpha, q, qd, tau, theta, keep_regressor, use_regressor, fresh, st)

    def _shapes(self, qd: np.ndarray, alpha: np.ndarray, fresh: bool,
                st: dict[str, np.ndarray], new_state: dict[str, np.ndarray]
                ) -> np.ndarray | None:
        """Return L[candidate friction shapes] (N, n, S), filtered as L[Y] is; None if none."""
        if not self.regressor.friction_pairs:
            return None
        out = self.regressor.shapes(qd)
        for name in ('ls', 'ls2')[:self.order]:
            out = lowpass(out, alpha, st[name] if not fresh and name in st else out[0])
            new_state[name] = out[-1].copy()
        return out

    def _kernel_arguments(self, alpha: np.ndarray, theta: np.ndarray, correct: bool) -> tuple:
        """kernels.acceleration_residual's arguments after (q, qd, tau, dt)."""
        terms = self.regressor.correction_terms(theta if correct else None)
        return (np.ascontiguousarray(alpha), self._chain, self.model.kernel_bodies(),
                kernels.COMPENSATIONS[self.compensation], self.m_bar, correct, terms,
                self.order, self.kernel_state, self.kernel_primed)

    def steady_arguments(self, dt: np.ndarray, theta: np.ndarray) -> tuple | None:
        """Return kernels.acceleration_residual's arguments after (q, qd, tau, dt), or None.

        For a fused kernel that runs the pipeline itself; None when the general path must run
        (a fresh filter, the momentum form, the filtered acceleration of paper mode).
        """
        if self.state is None or self.form != 'acceleration' or self.keep_acceleration:
            return None
        single = dt.shape[0] == 1
        cached = self._steady_cache
        if single and cached is not None and cached[0] == dt[0] and cached[1] is theta:
            return cached[2]   # one sample at the same step and theta: the same arguments
        arguments = self._kernel_arguments(lowpass_alpha(dt, self.cutoff), theta,
                                           self.size > 0 and bool(theta.any()))
        if single:
            self._steady_cache = (float(dt[0]), theta, arguments)
        return arguments

    def _run_acceleration(self, dt: np.ndarray, alpha: np.ndarray, q: np.ndarray,
                          qd: np.ndarray, tau: np.ndarray, theta: np.ndarray,
                          keep_regressor: bool, use_regressor: bool, fresh: bool,
                          st: dict[str, np.ndarray]) -> Signals:
        """The acceleration form: one compiled pass (kernels.acceleration_residual).

        While a fit collects samples, L[Y] (N, n, p) is filtered here as well and the
        correction is L[Y] theta, which equals the compiled L[Y theta] (the filter is linear).
        """
        n = self.model.n
        q = np.ascontiguousarray(q, dtype=float)
        jac, residual, correction, qdd_raw, unfiltered, frames = kernels.acceleration_residual(
            q, *(np.ascontiguousarray(v, dtype=float) for v in (qd, tau)), dt,
            *self._kernel_arguments(alpha, theta, use_regressor and not keep_regressor))
        new_state: dict[str, np.ndarray] = {}
        ly = unfiltered_model = unfiltered_regressor = shapes = None
        if use_regressor and keep_regressor:
            shapes = self._shapes(qd, alpha, fresh, st, new_state)
            y = self.regressor(q, qd, qdd_raw)
            unfiltered_model, unfiltered_regressor = unfiltered, y
            unfiltered = unfiltered + y @ theta
            ly = lowpass(y, alpha, st['ly'] if not fresh and 'ly' in st else y[0])
            new_state['ly'] = ly[-1].copy()
            correction = ly @ theta
            self.kernel_state[3] = correction[-1]
            if self.order == 2:
                ly = lowpass(ly, alpha, st['ly2'] if not fresh and 'ly2' in st else ly[0])
                new_state['ly2'] = ly[-1].copy()
                correction = ly @ theta
                self.kernel_state[4] = correction[-1]
            self.kernel_primed[3:5] = True
        qdd_f = qdd_raw
        if self.keep_acceleration:
            qdd_f = lowpass(qdd_raw, alpha, np.zeros(n) if fresh else st['qdd'])
            new_state['qdd'] = qdd_f[-1].copy()
            if self.order == 2:
                qdd_f = lowpass(qdd_f, alpha, qdd_f[0] if fresh else st['qdd2'])
                new_state['qdd2'] = qdd_f[-1].copy()
        self.state = new_state
        return Signals(jacobian=jac, residual=residual, correction=correction, regressor=ly,
                       qdd=qdd_f, tau=tau, dt=dt, unfiltered=unfiltered, frames=frames,
                       mass=self._mass(frames, 0, theta) if self.keep_mass else None,
                       unfiltered_model=unfiltered_model,
                       unfiltered_regressor=unfiltered_regressor, shapes=shapes)

    def _mass(self, frames: tuple, start: int, theta: np.ndarray) -> np.ndarray:
        """Return the residual's inertia matrices from sample `start` on, for theta."""
        rotations, origins = frames
        return kernels.filter_mass(
            np.ascontiguousarray(rotations[start:]), np.ascontiguousarray(origins[start:]),
            self.model.axes, self.model.prismatic, self.model.kernel_bodies(),
            kernels.COMPENSATIONS[self.compensation], self.m_bar,
            self.regressor.correction_terms(theta)[3])

    def refit(self, sig: Signals, start: int, theta: np.ndarray) -> None:
        """A fit changed theta at sample `start` of the chunk: redo its unfiltered terms."""
        if sig.unfiltered_regressor is not None:
            sig.unfiltered[start:] = (sig.unfiltered_model[start:]
                                      + sig.unfiltered_regressor[start:] @ theta)
        if sig.mass is not None:
            sig.mass[start:] = self._mass(sig.frames, start, theta)

    def _run_momentum(self, dt: np.ndarray, alpha: np.ndarray, q: np.ndarray,
                      qd: np.ndarray, tau: np.ndarray, theta: np.ndarray,
                      keep_regressor: bool, use_regressor: bool, fresh: bool,
                      st: dict[str, np.ndarray]) -> Signals:
        """The momentum form (numpy, vectorised over the chunk)."""
        model = self.model
        n_samples, n = q.shape
        frames = model.joint_frames(q)   # one walk of the chain for every model term below
        jac = model.jacobian(q, frames)
        qd_prev = qd[0] if fresh else st['qd']
        qdd_raw = (qd - np.concatenate([qd_prev[None], qd[:-1]])) / dt[:, None]
        ly = shapes = None
        new_state: dict[str, np.ndarray] = {}
        if use_regressor:
            if keep_regressor:   # a fit collects samples: the whole regressor is needed
                shapes = self._shapes(qd, alpha, fresh, st, new_state)
                y = self.regressor(q, qd, qdd_raw)
                ly_prev = st['ly'] if not fresh and 'ly' in st else y[0]
                ly = lowpass(y, alpha, ly_prev)
                correction = ly @ theta
                new_state['ly'] = ly[-1].copy()
            else:
                yt = self.regressor.correction(q, qd, qdd_raw, theta, frames)
                correction = lowpass(yt, alpha, st['lyt'] if 'lyt' in st else yt[0])
            new_state['lyt'] = correction[-1].copy()
        else:
            correction = np.zeros((n_samples, n))
        new_state['qd'] = qd[-1].copy()
        mass = model.mass_matrix(q, frames)
        momentum = np.einsum('kij,kj->ki', mass, qd)
        bias = model.rnea(q, qd, np.zeros_like(qd), frames=frames)   # C qd + G
        grav = model.gravity_torques(q, frames)
        mass_prev = mass[0] if fresh else st['mass']
        mass_dot = (mass - np.concatenate([mass_prev[None], mass[:-1]])) / dt[:, None, None]
        ct_qd = np.einsum('kij,kj->ki', mass_dot, qd) - (bias - grav)
        known = tau + ct_qd - grav
        p_prev = momentum[0] if fresh else st['p']
        dp = derivative(momentum, dt, alpha, p_prev, np.zeros(n) if fresh else st['dp'])
        lk = lowpass(known, alpha, known[0] if fresh else st['known'])
        residual = dp - lk
        new_state.update(mass=mass[-1].copy(), p=momentum[-1].copy(), dp=dp[-1].copy(),
                         known=lk[-1].copy())
        if self.order == 2:
            # Second section of the critically damped low-pass, applied to every output alike.
            def stage(name: str, x: np.ndarray) -> np.ndarray:
                y = lowpass(x, alpha, x[0] if fresh or name not in st else st[name])
                new_state[name] = y[-1].copy()
                return y
            residual = stage('r2', residual)
            if use_regressor:
                correction = stage('c2', correction)
            if ly is not None:
                ly = stage('ly2', ly)
        self.state = new_state
        return Signals(jacobian=jac, residual=residual, correction=correction, regressor=ly,
                       qdd=qdd_raw, tau=tau, dt=dt, shapes=shapes)

