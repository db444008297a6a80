"""Free-motion calibration: a linear regressor of the nominal model's residual and its fit.

The measured joint torque is modelled as  tau = tau_nominal(q, qd, qdd) + Y(q, qd) theta - J^T F.
Y holds, per joint chain, whatever the nominal URDF is likely to get wrong:
- `offset`:  one constant per joint (sensor bias),
- `gravity`: the first moments (m, m c_x, m c_y, m c_z) of every link, in the link's frame: the
  gravity torque is linear in them, so theta corrects masses and centres of mass,
- `inertia`: one scale per link of its nominal inertial torque M_k(q) qdd (mass and inertia
  tensor off by a common factor; M_k is link k's share of M(q)),
- `viscous`: b_i qd_i, `coulomb`: c_i tanh(qd_i / v_c) (a smooth sign), and `stribeck`:
  s_i tanh(qd_i / v_c) exp(-(qd_i / v_s)^2) (the extra static friction near zero speed).
While the force is known to be zero, theta is fitted to the residual by `CalibrationFit`:
- excitation-aware: a Gaussian prior centred on the nominal URDF (theta = 0) with physical
  scales per parameter (a relative error of masses and first moments, an inertia scale of
  order one, friction and offsets of the size of the residual); its weight is chosen by
  h-block cross-validation over the window's time blocks, and "no correction" competes too,
  so what the data did not excite stays at the nominal value and a short or poor window
  cannot make the model worse on the data it did not fit;
- physically consistent: every link keeps a positive share of its nominal inertia
  (1 + s_k >= MIN_INERTIA_SCALE) and a non-negative mass; a bound that binds is held there and
  the rest refitted (active set); the calibrated M(q) is then checked positive definite at
  sampled configurations within the joint limits, and a fit that fails is refused with the
  reason (the estimator keeps its last good model).
Joints are weighted by the inverse variance of what the model leaves unexplained on each.
See docs/calibration.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
import hashlib
from typing import Any

import numpy as np

from ssarm_force_estimator.estimation import kernels
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.model.spatial import cross

TERM_SIZES = {'offset': 1, 'gravity': 4, 'inertia': 1, 'viscous': 1, 'coulomb': 1,
              'stribeck': 1}
PRIOR_RELATIVE = 0.3        # prior std of a link's mass / first moment, relative to nominal
INERTIA_PRIOR = 1.0         # prior std of a link's inertia scale s_k
MIN_INERTIA_SCALE = 0.05    # 1 + s_k >= this: a link keeps 5 % of its nominal inertia at least
MAX_INERTIA_SCALE = 20.0    # 1 + s_k <= this
BLOCK_SAMPLES = 250         # samples per cross-validation block (0.25 s at 1 kHz)
MAX_BLOCKS = 32             # more blocks are merged pairwise (bounded memory)
PRIOR_WEIGHTS = 10.0 ** np.arange(0.0, 9.0)   # candidate prior weights (1 = white-noise Bayes)
CHECK_CONFIGURATIONS = 64   # configurations at which the calibrated M(q) is checked
MIN_PRIOR_SPEED = 0.1       # rad/s: speed scale of the viscous prior at least
EXCITED = 0.5               # a parameter is "excited" when the data set over half its value
# The fit's equations are triangular-window averages of FIT_WINDOW s of (low-passed) samples:
# the residual and the inertia columns carry the velocity noise differentiated (M (n_k -
# n_{k-1}) / dt), and fitting on it biases the inertia scales (errors in variables: a smaller
# M makes the noise smaller). The window (a ~10 Hz low-pass, above any free motion's band) takes
# most of that noise out of both sides; the average of valid equations is a valid equation.
FIT_WINDOW = 0.04
# The prior weight: the largest whose held-out error is within ONE_SE standard errors (over the
# blocks) of the least (the one-standard-error rule: the simplest model the data cannot tell
# from the best; a short window's few correlated blocks otherwise over-fit it). The estimator's
# free-motion fit uses it (CalibrationFit's one_se).
ONE_SE = 1.0
HEAD_SAMPLES = 16   # the window's length in samples: from the median step of the first ones
# Candidate friction shape velocities (rad/s) of the coulomb / stribeck columns; the fit keeps
# the pair (v_c, v_s >= v_c) whose cross-validated residual is least (calibration_friction_
# velocities; the configured pair always competes).
FRICTION_VELOCITIES = (0.0025, 0.005, 0.01, 0.02, 0.05)
# Velocity reversals (SLIDING > 0): joint i's equations where it does not slide, |L[tanh(qd_i /
# v)]| < SLIDING (v the smallest Coulomb velocity, candidate or configured; L the residual's
# low-pass: it moved faster than ~1.5 v over the filter's memory), if it slid within the last
# REVERSAL s (a start counts as a reversal), are kept apart from its sliding ones (rows n + i
# of the normal equations). Near a reversal the friction is not the static curve (pre-sliding,
# a joint held by stiction, friction lagging the velocity): fitted there the Stribeck term
# came out narrow and 1.6-2.3x too high (LuGre; docs/calibration.md). The friction shape and
# the first pass are fitted on the sliding equations; the near-reversal ones then count as
# much as a sliding one times how well that fit predicts them, held out, against how well it
# predicts held-out sliding ones (`_reversal_ratio`, at most 1; with fewer than
# REVERSAL_BLOCKS blocks, a short window, 1: too little to judge, nothing down-weighted). A
# joint at rest for longer (one that hardly moves) keeps its equations as sliding ones: they
# carry the gravity and offsets; dropped, a nearly still wrist joint cost the xArm6 2.0 ->
# 7.1 %. REVERSAL_WEIGHTING False drops them (weight 0).
# ON (0.9) since 2026-12-15 13:10 with SPLIT_BAND: cases B / D get the simulator's stiction
# band (contact B 40/40 within 20 ms), while theta stays the every-equation fit (Table 2 B / D
# 5.00 / 5.47 -> 5.18 / 5.78 %; with theta the sliding fit's 5.34 / 6.16: the estimator
# compensates friction with the static curve, and near reversals the curve fitted on every
# equation predicts LuGre's torque better; docs/calibration.md, "Friction near velocity
# reversals"). 0.0: no reversal test, one fit.
SLIDING = 0.9
REVERSAL = 0.5
REVERSAL_WEIGHTING = True
REVERSAL_BLOCKS = 6
# With the reversal test (SLIDING > 0) the fit is two: the sliding one above gives the stiction
# band (its Coulomb + Stribeck per joint, `FitReport.stiction_band`: what a stuck joint's
# friction may be, which the kalman and the contact detector take), and theta, the
# compensation, is fitted once more on every equation at full weight (near reversals the
# static curve fitted there predicts LuGre's lagging torque better: Table 2's B / D).
# SPLIT_BAND False: theta is the sliding fit's (the band then is its Coulomb + Stribeck too).
# A window of fewer than REVERSAL_BLOCKS blocks, too short to judge the reversals, is fitted
# once on every equation and keeps theta's band (a 1 s start-up fit: xArm6 5.0 -> 9.2 % with
# the sliding fit's band).
SPLIT_BAND = True


class Regressor:
    """Build Y(q, qd) (..., n, p) for a chain and a selection of terms."""

    def __init__(self, model: RobotModel, terms: tuple[str, ...], coulomb_velocity: float,
                 stribeck_velocity: float = 0.05,
                 friction_velocities: tuple[float, ...] = ()) -> None:
        self.model = model
        self.terms = tuple(terms)
        self.coulomb_velocity = coulomb_velocity
        self.stribeck_velocity = stribeck_velocity
        # Candidate (v_c, v_s) pairs a fit chooses from: only with both friction shapes fitted.
        self.friction_pairs: list[tuple[float, float]] = []
        if friction_velocities and 'coulomb' in self.terms and 'stribeck' in self.terms:
            grid = sorted(set(float(v) for v in friction_velocities))
            pairs = {(c, s) for c in grid for s in grid if s >= c}
            pairs.add((float(coulomb_velocity), float(stribeck_velocity)))
            self.friction_pairs = sorted(pairs)
        self._coulombs = sorted({c for c, _ in self.friction_pairs})
        n = model.n
        sizes = {'offset': n, 'gravity': 4 * n, 'inertia': n, 'viscous': n, 'coulomb': n,
                 'stribeck': n}
        self.size = sum(sizes[t] for t in self.terms)
        self._terms_cache: tuple[bytes | None, tuple] | None = None
        # Nominal first moments, so that the nominal gravity torque is Y_gravity @ phi_nominal.
        self.nominal_moments = np.concatenate(
            [np.concatenate([[m], m * c]) for m, c in zip(model.masses, model.coms, strict=True)])

    def gravity_regressor(self, q: np.ndarray) -> np.ndarray:
        """Return Y_g (..., n, 4n) with G(q) = Y_g(q) @ [m_k, m_k c_k] stacked over the links."""
        model = self.model
        rotations, origins = model.joint_frames(q)
        axes = np.einsum('...kij,kj->...ki', rotations, model.axes)
        g = model.gravity
        n = model.n
        batch = origins.shape[:-2]
        out = np.zeros((*batch, n, n, 4))
        # Column "mass of link k" at joint i: -z_i . ((o_k - o_i) x g) for revolute i <= k.
        lever = origins[..., None, :, :] - origins[..., :, None, :]      # [i, k] = o_k - o_i
        lever_g = cross(lever, g)
        out[..., 0] = -np.einsum('...ia,...ika->...ik', axes, lever_g)
        # Columns "m c_j of link k": -z_i . ((R_k e_j) x g).
        rg = cross(np.swapaxes(rotations, -1, -2), g)                 # [k, j] = R_k e_j x g
        out[..., 1:] = -np.einsum('...ia,...kja->...ikj', axes, rg)
        prismatic = model.prismatic
        if prismatic.any():
            lin = -np.einsum('...ia,a->...i', axes, g)
            out[..., prismatic, :, 0] = lin[..., prismatic, None]
            out[..., prismatic, :, 1:] = 0.0
        mask = np.triu(np.ones((n, n), dtype=bool))                      # only i <= k
        out = np.where(mask[:, :, None], out, 0.0)
        return out.reshape(*batch, n, 4 * n)

    def inertia_regressor(self, q: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Return (..., n, n_links): column k = M_k(q) qdd, link k's share of M(q) qdd."""
        model = self.model
        lin, ang, rotations = model.com_jacobians(q)
        inertia_world = rotations @ model.inertias @ np.swapaxes(rotations, -1, -2)
        vel = np.einsum('...kaj,...j->...ka', lin, qdd)
        rot = np.einsum('...kaj,...j->...ka', ang, qdd)
        out = np.einsum('k,...kai,...ka->...ik', model.masses, lin, vel)
        out += np.einsum('...kai,...kab,...kb->...ik', ang, inertia_world, rot)
        return out

    def parameter_names(self) -> list[str]:
        """Return a readable name per parameter: term, then the joint (link of that joint)."""
        names = []
        for term in self.terms:
            for joint in self.model.joint_names:
                if term == 'gravity':
                    names += [f'mass[{joint}]'] + [f'm*com_{a}[{joint}]' for a in 'xyz']
                else:
                    names.append(f'{term}[{joint}]')
        return names

    def slices(self) -> dict[str, slice]:
        """Return where each term's parameters sit in theta."""
        out, start = {}, 0
        for term in self.terms:
            size = TERM_SIZES[term] * self.model.n
            out[term] = slice(start, start + size)
            start += size
        return out

    def prior_scales(self, torque_rms: np.ndarray, velocity_rms: np.ndarray) -> np.ndarray:
        """Return the prior std of every parameter (its plausible size), in its own unit.

        Masses and first moments: PRIOR_RELATIVE of the nominal value, plus a floor (a share of
        the chain's mass, times the mean link length for moments) so that zero-mass links can
        be corrected; inertia scales: INERTIA_PRIOR; offset, Coulomb and Stribeck: the size of
        the joint's residual torque (3x for the offset); viscous: that over the joint's RMS
        speed (at least MIN_PRIOR_SPEED).
        """
        model = self.model
        n = model.n
        torque = np.maximum(np.asarray(torque_rms, dtype=float),
                            1e-3 * float(np.max(torque_rms, initial=0.0)) + 1e-9)
        # A joint that hardly moved keeps a plausible viscous prior (not torque / noise).
        speed = np.maximum(np.asarray(velocity_rms, dtype=float), MIN_PRIOR_SPEED)
        masses = np.asarray(model.masses, dtype=float)
        reach = (np.linalg.norm(model.offsets[:, :3, 3], axis=1).sum()
                 + np.linalg.norm(model.tip_offset[:3, 3]))
        length = max(reach / n, 0.05)
        mass_std = PRIOR_RELATIVE * masses + 0.05 * max(masses.sum(), 1e-3) / n
        moment_std = (PRIOR_RELATIVE * np.abs(masses[:, None] * model.coms)
                      + mass_std[:, None] * length)
        parts = {'offset': 3.0 * torque, 'inertia': np.full(n, INERTIA_PRIOR),
                 'viscous': torque / speed, 'coulomb': torque, 'stribeck': torque,
                 'gravity': np.concatenate([mass_std[:, None], moment_std], axis=1).ravel()}
        return np.concatenate([parts[t] for t in self.terms]) if self.terms else np.zeros(0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (lower, upper) bounds of theta: what keeps the model physical.

        A link's mass stays >= 0 (its first-moment correction >= -m_k) and its inertia scale
        within [MIN_INERTIA_SCALE - 1, MAX_INERTIA_SCALE - 1], so M(q) = sum_k (1 + s_k) M_k(q)
        stays positive definite wherever the nominal one is.
        """
        lower = np.full(self.size, -np.inf)
        upper = np.full(self.size, np.inf)
        where = self.slices()
        if 'gravity' in where:
            rows = np.arange(where['gravity'].start, where['gravity'].stop, 4)
            lower[rows] = -np.asarray(self.model.masses, dtype=float)
        if 'inertia' in where:
            lower[where['inertia']] = MIN_INERTIA_SCALE - 1.0
            upper[where['inertia']] = MAX_INERTIA_SCALE - 1.0
        return lower, upper

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None = None
                 ) -> np.ndarray:
        """Return Y(q, qd, qdd) (..., n, p); without qdd the inertia columns are zero."""
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        n = self.model.n
        batch = q.shape[:-1]
        eye = np.eye(n)
        blocks = []
        for term in self.terms:
            if term == 'offset':
                blocks.append(np.broadcast_to(eye, (*batch, n, n)))
            elif term == 'gravity':
                blocks.append(self.gravity_regressor(q))
            elif term == 'inertia':
                acc = np.zeros_like(qd) if qdd is None else qdd
                blocks.append(self.inertia_regressor(q, acc))
            elif term == 'viscous':
                blocks.append(eye * qd[..., None, :])
            elif term == 'coulomb':
                blocks.append(eye * np.tanh(qd / self.coulomb_velocity)[..., None, :])
            elif term == 'stribeck':
                shape = (np.tanh(qd / self.coulomb_velocity)
                         * np.exp(-(qd / self.stribeck_velocity) ** 2))
                blocks.append(eye * shape[..., None, :])
        if not blocks:
            return np.zeros((*batch, n, 0))
        return np.concatenate(blocks, axis=-1)


    def shapes(self, qd: np.ndarray) -> np.ndarray:
        """Return the candidate friction shapes (..., n, S) of each joint's own speed.

        Columns: tanh(qd / v_c) per candidate v_c, then tanh(qd / v_c) exp(-(qd / v_s)^2) per
        candidate pair (`friction_pairs`); S = 0 without candidates.
        """
        qd = np.asarray(qd, dtype=float)
        if not self.friction_pairs:
            return np.zeros((*qd.shape, 0))
        signs = {c: np.tanh(qd / c) for c in self._coulombs}
        columns = [signs[c] for c in self._coulombs]
        columns += [signs[c] * np.exp(-(qd / v) ** 2) for c, v in self.friction_pairs]
        return np.stack(columns, axis=-1)

    def candidate_index(self, k: int) -> np.ndarray:
        """Return (n, p) indices into [Y_i, shapes_i] giving joint i's regressor row for pair k.

        Joint i's own coulomb and stribeck columns are taken from the shapes of pair k; every
        other column (and the other joints' friction columns, zero in row i) from Y.
        """
        n, p = self.model.n, self.size
        index = np.tile(np.arange(p), (n, 1))
        where = self.slices()
        c, _ = self.friction_pairs[k]
        joints = np.arange(n)
        index[joints, where['coulomb'].start + joints] = p + self._coulombs.index(c)
        index[joints, where['stribeck'].start + joints] = p + len(self._coulombs) + k
        return index

    def select(self, ext: np.ndarray, k: int) -> np.ndarray:
        """Return Y (..., n, p) for pair k from ext = [Y, shapes] (..., n, p + S)."""
        index = self.candidate_index(k)
        return np.take_along_axis(ext, np.broadcast_to(index, (*ext.shape[:-1], self.size)),
                                  axis=-1)

    def set_friction_velocities(self, coulomb_velocity: float, stribeck_velocity: float) -> None:
        """Use another friction shape (a fit chose it); theta's meaning changes with it."""
        self.coulomb_velocity = float(coulomb_velocity)
        self.stribeck_velocity = float(stribeck_velocity)
        self._terms_cache = None

    def correction_terms(self, theta: np.ndarray | None) -> tuple:
        """Return theta split per term for kernels.model_correction (zeros where absent)."""
        key = None if theta is None else np.asarray(theta, dtype=float).tobytes()
        if self._terms_cache is not None and self._terms_cache[0] == key:
            return self._terms_cache[1]
        n = self.model.n
        parts = {'offset': np.zeros(n), 'gravity': np.zeros(4 * n), 'inertia': np.zeros(n),
                 'viscous': np.zeros(n), 'coulomb': np.zeros(n), 'stribeck': np.zeros(n)}
        if theta is not None:
            start = 0
            for term in self.terms:
                size = parts[term].size
                parts[term] = np.array(theta[start:start + size], dtype=float)
                start += size
        gravity = parts['gravity'].reshape(n, 4)
        terms = (parts['offset'], np.ascontiguousarray(gravity[:, 0]),
                 np.ascontiguousarray(gravity[:, 1:]), parts['inertia'], parts['viscous'],
                 parts['coulomb'], parts['stribeck'], float(self.coulomb_velocity),
                 float(self.stribeck_velocity))
        self._terms_cache = (key, terms)
        return terms

    def correction(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, theta: np.ndarray,
                   frames: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Return Y(q, qd, qdd) theta (N, n) without forming Y: `self(q, qd, qdd) @ theta`."""
        model = self.model
        rotations, origins = frames if frames is not None else model.joint_frames(q)
        qd = np.ascontiguousarray(qd, dtype=float)
        qdd = np.zeros_like(qd) if qdd is None else np.ascontiguousarray(qdd, dtype=float)
        return kernels.model_correction(
            np.ascontiguousarray(rotations), np.ascontiguousarray(origins), qd, qdd,
            model.axes, model.prismatic, model.kernel_bodies(), self.correction_terms(theta))




@dataclass
class _Block:
    """Per-joint normal equations of one time block of samples."""

    normal: np.ndarray      # (R, p, p) sum Y_i^T Y_i per row i (a joint, or a joint's group)
    rhs: np.ndarray         # (R, p) sum Y_i^T r_i
    square: np.ndarray      # (R,) sum r_i^2
    count: int = 0
    samples: np.ndarray | None = None   # (R,) samples per row (None: `count` each)

    def row_counts(self) -> np.ndarray:
        """Samples behind each row's equations (R,)."""
        if self.samples is not None:
            return self.samples
        return np.full(self.square.shape[0], float(self.count))

    def merge(self, other: _Block) -> _Block:
        samples = (None if self.samples is None and other.samples is None
                   else self.row_counts() + other.row_counts())
        return _Block(self.normal + other.normal, self.rhs + other.rhs,
                      self.square + other.square, self.count + other.count, samples)


@dataclass
class FitReport:
    """What a calibration fit did: residuals, excitation, conditioning, bounds, refusal."""

    names: list[str]
    theta: np.ndarray
    rms_before: np.ndarray           # (n,) RMS of the (low-passed) residual, nominal model
    rms_after: np.ndarray            # (n,) RMS after the fit
    excited: np.ndarray              # (p,) bool: the data set most of this parameter
    resolution: np.ndarray           # (p,) 0 (prior only) ... 1 (data only)
    prior_weight: float              # chosen weight of the prior (inf: no correction)
    condition: float                 # condition number of the prior-scaled normal matrix
    effective_parameters: float      # sum of the resolutions
    at_bound: list[str] = field(default_factory=list)
    samples: int = 0
    blocks: int = 0
    refused: str = ''                # why the fit was refused ('' if accepted)
    min_mass_eigenvalue: float = float('nan')
    coulomb_velocity: float = float('nan')    # the friction shape velocities fitted with
    stribeck_velocity: float = float('nan')
    friction_errors: dict = field(default_factory=dict)   # (v_c, v_s): held-out error share
    # (n,) what a joint's near-reversal equation counted against a sliding one (1: as much;
    # SLIDING, `CalibrationFit._reversal_ratio`); None: no reversal test.
    reversal_weight: np.ndarray | None = None
    # (n,) N m: the stiction band of the sliding fit (SLIDING with SPLIT_BAND: its Coulomb +
    # Stribeck, theta's being the every-equation compensation's); None: theta's own.
    stiction_band: np.ndarray | None = None


class CalibrationFit:
    """The free-motion fit of theta (see the module docstring): accumulate, then `solve`.

    `mass_matrices(theta)` returns the estimator's calibrated M(q) (K, n, n) at the check
    configurations (None: no check).
    """

    def __init__(self, regressor: Regressor | None, n: int, ridge: float = 0.0,
                 mass_matrices: Callable[[np.ndarray], np.ndarray] | None = None,
                 one_se: float = 0.0) -> None:
        self.regressor = regressor
        self.one_se = one_se   # the prior weight's rule (ONE_SE; 0: the least held-out error)
        self.size = regressor.size if regressor is not None else 0
        pairs = regressor.friction_pairs if regressor is not None else []
        # The candidate friction shapes' columns ride along in the normal equations.
        self.extra = (len(regressor._coulombs) + len(pairs)) if pairs else 0
        self.n = n
        # Rows of the normal equations: one per joint; with the reversal test (SLIDING) two,
        # joint i's sliding equations (row i) and those near a reversal (row n + i), weighted
        # each by what the model leaves unexplained on it (`_row_weights`).
        self.grouped = bool(regressor is not None and 'coulomb' in regressor.terms
                            and SLIDING > 0.0)
        self.rows = 2 * n if self.grouped else n
        self.ridge = ridge
        self.mass_matrices = mass_matrices
        self.report: FitReport | None = None
        self.clear()

    def clear(self) -> None:
        """Forget every sample."""
        self.blocks: list[_Block] = []
        self.block_samples = BLOCK_SAMPLES
        self.count = 0
        self._window: np.ndarray | None = None      # the averaging weights (add with dt)
        self._pending: list[np.ndarray] | None = None   # the partial window: [y, r, weight]
        self._position = 0                            # samples of the partial window
        self._head: list[tuple] = []                  # the first samples, before the length
        self._clock = 0.0                             # s of samples added (the steps summed)
        self._last_slide: np.ndarray | None = None    # per joint: when it last slid (s)
        # Hook (online calibration): the blocks whose h-block cross-validated error chooses
        # the prior weight and the friction shape (None: `blocks`); the solve uses `blocks`.
        self.score_blocks: list[_Block] | None = None

    def _new_block(self, size: int | None = None, rows: int | None = None) -> _Block:
        r = self.rows if rows is None else rows
        p = self.size + self.extra if size is None else size
        return _Block(np.zeros((r, p, p)), np.zeros((r, p)), np.zeros(r), 0, np.zeros(r))

    def add(self, regressor: np.ndarray, target: np.ndarray,
            shapes: np.ndarray | None = None, dt: np.ndarray | None = None) -> None:
        """Add N consecutive samples: regressor (N, n, p), target (N, n).

        With candidate friction shapes (`extra` > 0), `shapes` (N, n, extra) are their
        (low-passed) columns, `Regressor.shapes`. With the steps `dt` (N,) the samples are
        averaged over windows of FIT_WINDOW s first (a window may span calls); without, every
        sample is an equation.
        """
        count = regressor.shape[0]
        self.count += count
        if self.size == 0 or count == 0:
            return
        keep = None if dt is None else self._sliding(regressor, shapes, dt)
        if self.extra:
            regressor = np.concatenate([regressor, shapes], axis=-1)
        member = None   # (N, rows): the samples behind each row's equations
        if self.grouped and dt is not None:
            # Joint i's equation goes to row i where it slides, to row n + i near a reversal;
            # the other row gets 0 = 0 (a zero row: averages stay valid equations).
            sliding = (np.ones((count, self.n)) if keep is None
                       else np.asarray(keep, dtype=float))
            member = np.concatenate([sliding, 1.0 - sliding], axis=1)
            regressor = np.concatenate([regressor * sliding[..., None],
                                        regressor * (1.0 - sliding)[..., None]], axis=1)
            target = np.concatenate([target * sliding, target * (1.0 - sliding)], axis=1)
        if dt is None:
            self._add_equations(regressor, target, np.ones(count, dtype=np.int64))
            return
        if member is None:
            member = np.ones((count, regressor.shape[1]))
        if self._window is None:   # its length: from the median step of the first samples
            self._head.append((regressor, target, np.asarray(dt, dtype=float), member))
            if sum(part[0].shape[0] for part in self._head) < HEAD_SAMPLES:
                self._head[-1] = tuple(np.array(x) for x in self._head[-1])   # kept: a copy
                return
            self._start_windows()
            return
        self._add_windowed(regressor, target, member)

    def _sliding(self, regressor: np.ndarray, shapes: np.ndarray | None, dt: np.ndarray
                 ) -> np.ndarray | None:
        """Return the sliding equations (N, n): not within a velocity reversal (None: all).

        Joint i slides where |L[tanh(qd_i / v)]| >= SLIDING, from the low-passed Coulomb column
        of the smallest Coulomb velocity v (a candidate's, else the configured one); a sample
        where it does not is near a reversal if it slid within the last REVERSAL s (stamp time
        summed from dt, carried between calls). Without a Coulomb term every equation slides.
        """
        reg = self.regressor
        if reg is None or 'coulomb' not in reg.terms or SLIDING <= 0.0:
            return None
        if self.extra and reg._coulombs[0] <= reg.coulomb_velocity:
            sign = shapes[..., 0]   # the candidates' Coulomb columns: the smallest v_c first
        else:
            start = reg.slices()['coulomb'].start
            joints = np.arange(self.n)
            sign = regressor[:, joints, start + joints]
        sliding = np.abs(sign) >= SLIDING
        times = self._clock + np.cumsum(np.asarray(dt, dtype=float))
        self._clock = float(times[-1]) if times.size else self._clock
        if self._last_slide is None and times.size:   # a start from rest is a break-away
            self._last_slide = np.full(self.n, times[0])
        if self._last_slide is None:
            return None
        last = np.maximum.accumulate(np.where(sliding, times[:, None], -np.inf), axis=0)
        last = np.maximum(last, self._last_slide)
        if times.size:
            self._last_slide = last[-1].copy()
        keep = sliding | (times[:, None] - last > REVERSAL)
        return None if keep.all() else keep

    def _start_windows(self) -> None:
        """Set the window's length from the buffered first samples; add them."""
        head, self._head = self._head, []
        steps = np.concatenate([part[2] for part in head])[1:HEAD_SAMPLES]   # [0]: no step
        steps = steps[steps > 0.0]
        step = float(np.median(steps)) if steps.size else FIT_WINDOW
        length = max(round(FIT_WINDOW / step), 1)
        # Triangular weights, summing to one: a smooth low-pass (sinc^2).
        w = 1.0 - np.abs(np.arange(length) + 0.5 - 0.5 * length) / (0.5 * length)
        self._window = w / w.sum()
        for regressor, target, _, member in head:
            self._add_windowed(regressor, target, member)

    def _add_windowed(self, regressor: np.ndarray, target: np.ndarray, member: np.ndarray
                      ) -> None:
        """Add samples as window averages (a window may span calls); member (N, rows)."""
        count = regressor.shape[0]
        window = self._window
        length = window.size
        for k in range(0, count, 4096):   # bounded memory
            y = regressor[k:k + 4096]
            r = target[k:k + 4096]
            m = member[k:k + 4096]
            position = (self._position + np.arange(y.shape[0])) % length
            group = (self._position + np.arange(y.shape[0])) // length
            w = window[position]
            starts = np.flatnonzero(np.r_[True, np.diff(group) > 0])
            sums_y = np.add.reduceat(y * w[:, None, None], starts, axis=0)
            sums_r = np.add.reduceat(r * w[:, None], starts, axis=0)
            sums_w = np.add.reduceat(w, starts)
            sums_m = np.add.reduceat(m, starts, axis=0)
            sizes = np.diff(np.r_[starts, y.shape[0]])
            if self._pending is not None:
                sums_y[0] += self._pending[0]
                sums_r[0] += self._pending[1]
                sums_w[0] += self._pending[2]
                sizes[0] += self._pending[3]
                sums_m[0] += self._pending[4]
            end = (self._position + y.shape[0]) % length
            complete = len(starts) if end == 0 else len(starts) - 1
            self._pending = (None if end == 0 else
                             [sums_y[-1], sums_r[-1], sums_w[-1], int(sizes[-1]), sums_m[-1]])
            self._position = end
            if complete:
                self._add_windows(sums_y[:complete], sums_r[:complete], sums_w[:complete],
                                  sizes[:complete], sums_m[:complete])

    def _add_windows(self, sums_y: np.ndarray, sums_r: np.ndarray, sums_w: np.ndarray,
                     sizes: np.ndarray, members: np.ndarray) -> None:
        """Add window averages as equations, each weighted as the `sizes` samples it averages."""
        scale = np.sqrt(sizes) / sums_w
        self._add_equations(sums_y * scale[:, None, None], sums_r * scale[:, None], sizes,
                            members)

    def _flush(self) -> None:
        """Add the partial window (before a solve)."""
        if self._head:
            self._start_windows()
        if self._pending is not None and self._pending[2] > 0.0:
            y, r, w, size, m = self._pending
            self._add_windows(y[None], r[None], np.array([w]), np.array([size]), m[None])
        self._pending = None
        self._position = 0

    def _add_equations(self, regressor: np.ndarray, target: np.ndarray, sizes: np.ndarray,
                       members: np.ndarray | None = None) -> None:
        """Add equations (E, R, p + extra), (E, R) standing for `sizes` (E,) samples each.

        members (E, R): the samples behind each row's equation (None: `sizes` in every row).
        """
        count = regressor.shape[0]
        k = 0
        while k < count:
            if not self.blocks or self.blocks[-1].count >= self.block_samples:
                if len(self.blocks) >= MAX_BLOCKS:
                    self.blocks = [a.merge(b) for a, b in zip(self.blocks[::2],
                                                              self.blocks[1::2], strict=True)]
                    self.block_samples *= 2
                if not self.blocks or self.blocks[-1].count >= self.block_samples:
                    self.blocks.append(self._new_block())
            block = self.blocks[-1]
            # The equations that fill the block up to block_samples (at least one).
            room = self.block_samples - block.count
            filled = np.cumsum(sizes[k:])
            take = max(int(np.searchsorted(filled, room, side='left')) + 1, 1)
            take = min(take, count - k)
            y = regressor[k:k + take]
            r = target[k:k + take]
            for i in range(y.shape[1]):
                yi = np.ascontiguousarray(y[:, i, :])
                block.normal[i] += yi.T @ yi
                block.rhs[i] += yi.T @ r[:, i]
            block.square[:y.shape[1]] += np.einsum('ki,ki->i', r, r)
            block.count += int(filled[take - 1])
            if block.samples is not None:
                block.samples[:y.shape[1]] += (float(filled[take - 1]) if members is None
                                               else members[k:k + take].sum(axis=0))
            k += take

    # --- solving ----------------------------------------------------------------------------

    def _totals(self, blocks: list[_Block]) -> _Block:
        total = self._new_block(self.size, blocks[0].square.shape[0] if blocks else None)
        for block in blocks:
            total = total.merge(block)
        return total

    def _project(self, block: _Block, k: int) -> _Block:
        """Return the block's normal equations for friction pair k (size p)."""
        count = block.square.shape[0]   # rows: joint i's are i, n + i, ... (grouped)
        index = np.tile(self.regressor.candidate_index(k), (count // self.n, 1))
        rows = np.arange(count)[:, None, None]
        normal = block.normal[rows, index[:, :, None], index[:, None, :]]
        rhs = np.take_along_axis(block.rhs, index, axis=1)
        samples = None if block.samples is None else block.samples.copy()
        return _Block(normal, rhs, block.square.copy(), block.count, samples)

    def _fold(self, values: np.ndarray) -> np.ndarray:
        """Sum per-row values (R, ...) into per-joint ones (n, ...)."""
        return values.reshape(-1, self.n, *values.shape[1:]).sum(axis=0)

    def _row_weights(self, variance: np.ndarray, first: bool = False,
                     ratio: np.ndarray | None = None) -> np.ndarray:
        """Weights of the rows (R,) from what is unexplained on each (mean square, R).

        A joint's equations near a velocity reversal (rows n + i, grouped) are left out of the
        first pass (`first`: the model is fitted on the sliding equations); then they get the
        joint's sliding weight times `ratio` (n,) (`_reversal_ratio`; None: 1).
        """
        weights = 1.0 / np.maximum(variance, 1e-12)
        if weights.shape[0] > self.n:
            n = self.n
            share = np.ones(n) if ratio is None else ratio
            if first or not REVERSAL_WEIGHTING:
                share = np.zeros(n)
            weights[n:] = np.tile(weights[:n] * share, weights.shape[0] // n - 1)
        return weights

    def _reversal_ratio(self, blocks: list[_Block], weights: np.ndarray, scales: np.ndarray,
                        lam: float) -> np.ndarray:
        """Per joint: how well the sliding equations' model predicts the near-reversal ones.

        The h-block held-out fits of the first pass (sliding equations, prior weight lam)
        predict each block's sliding rows and its near-reversal rows; the ratio of the
        joint's held-out mean squares, sliding / reversal, capped at 1. Held out, the
        sliding rows carry the fit's extrapolation error as the reversal rows do (a short
        window: a different part of the motion), so what lowers the ratio is what only the
        reversals have: friction off the static curve (LuGre's lag and pre-sliding). Too few
        blocks to hold out, or no prior weight: 1 (no evidence, nothing down-weighted).
        """
        n = self.n
        count = len(blocks)
        if count < REVERSAL_BLOCKS or not np.isfinite(lam):
            return np.ones(n)
        gap = 1
        parts = [self._scaled(b, weights, scales) for b in blocks]
        a = sum(p[0] for p in parts)
        g = sum(p[1] for p in parts)
        eye = np.eye(a.shape[0])
        square = np.zeros(blocks[0].square.shape[0])
        samples = np.zeros_like(square)
        for b, block in enumerate(blocks):
            out = range(max(b - gap, 0), min(b + gap + 1, count))
            a_t = a - sum(parts[j][0] for j in out)
            g_t = g - sum(parts[j][1] for j in out)
            theta = np.linalg.solve(0.5 * (a_t + a_t.T) + lam * eye, g_t) * scales
            square += self._residual_square(block, theta)
            samples += block.row_counts()
        held = square / np.maximum(samples, 1.0)
        rows = held.shape[0] // n
        sliding, reversal = held[:n], held.reshape(rows, n)[1:].mean(axis=0)
        return np.where(reversal > 0.0, np.minimum(sliding / np.maximum(reversal, 1e-300),
                                                    1.0), 1.0)

    def _prior(self, total: _Block) -> tuple[np.ndarray, np.ndarray]:
        """Return (prior scales, first-pass joint weights) from the totals."""
        reg = self.regressor
        samples = max(total.count, 1)
        torque_rms = np.sqrt(self._fold(total.square) / samples)
        velocity_rms = np.ones(self.n)
        where = reg.slices()
        if 'viscous' in where:
            rows = np.arange(where['viscous'].start, where['viscous'].stop)
            normal = self._fold(total.normal)
            velocity_rms = np.sqrt(normal[np.arange(self.n), rows, rows] / samples)
        counts = np.maximum(total.row_counts(), 1.0)
        return (reg.prior_scales(torque_rms, velocity_rms),
                self._row_weights(total.square / counts, first=True))

    def _select_friction(self) -> tuple[int, dict]:
        """Return the friction pair with the least cross-validated residual, and the errors.

        Every pair is fitted with the same (first-pass) joint weights and prior scales, and
        scored by the h-block held-out error of its best prior weight, as a share of the
        nominal residual: the shape that predicts the blocks it was not fitted on wins.
        """
        pairs = self.regressor.friction_pairs
        errors = {}
        for k in range(len(pairs)):
            blocks = [self._project(b, k) for b in self.score_blocks or self.blocks]
            scales, weights = self._prior(self._totals(blocks))
            _, error = self._cross_validated(blocks, weights, scales)
            errors[pairs[k]] = error
        best = min(range(len(pairs)), key=lambda k: errors[pairs[k]])
        return best, errors

    def solve(self) -> np.ndarray | None:
        """Return theta, or None if the fit is refused (`report.refused` says why).

        With candidate friction shapes the pair is chosen first (`_select_friction`) and the
        regressor switched to it (`Regressor.set_friction_velocities`). With the reversal test
        and SPLIT_BAND the sliding fit gives `report.stiction_band` (and `reversal_weight`),
        and theta is the fit on every equation at full weight (a window too short to judge
        the reversals: that fit alone, no band).
        """
        if not (self.grouped and SPLIT_BAND):
            return self._solve()
        self._flush()
        band = weight = None
        if len(self.blocks) >= REVERSAL_BLOCKS:
            sliding = self._solve()
            report = self.report
            if report is not None:
                weight = report.reversal_weight
                if sliding is not None:
                    terms = self.regressor.correction_terms(sliding)
                    band = np.abs(terms[5]) + np.abs(terms[6])
        else:   # too short to judge the reversals (`_reversal_ratio`): one fit, theta's band
            weight = np.ones(self.n)
        # The compensation: every equation, each joint's rows summed (the fit without the test).
        kept = self.blocks, self.score_blocks
        self.blocks = [self._fold_block(b) for b in kept[0]]
        self.score_blocks = None if kept[1] is None else [self._fold_block(b) for b in kept[1]]
        self.grouped = False
        try:
            theta = self._solve()
        finally:
            self.blocks, self.score_blocks = kept
            self.grouped = True
        if self.report is not None:
            self.report.stiction_band = band
            self.report.reversal_weight = weight
        return theta

    def _fold_block(self, block: _Block) -> _Block:
        """The block with each joint's rows (sliding, near-reversal) summed into one."""
        return _Block(self._fold(block.normal), self._fold(block.rhs), self._fold(block.square),
                      block.count, None if block.samples is None else self._fold(block.samples))

    def _solve(self) -> np.ndarray | None:
        """One fit (`solve`): the friction shape, two weighted passes, the check, the report."""
        reg = self.regressor
        self.selected = ((reg.coulomb_velocity, reg.stribeck_velocity) if reg is not None
                         else None)
        self._flush()
        if self.size == 0 or self.count == 0 or not self.blocks:
            self.report = None
            return np.zeros(self.size)
        blocks, errors = self.blocks, {}
        if self.extra:
            k, errors = self._select_friction()
            blocks = [self._project(b, k) for b in self.blocks]
            self.selected = reg.friction_pairs[k]
        score = self.score_blocks
        if score and self.extra:
            score = [self._project(b, k) for b in score]
        total = self._totals(blocks)
        scales, weights = self._prior(total)
        counts = np.maximum(total.row_counts(), 1.0)
        nominal_var = total.square / counts
        lower, upper = reg.bounds()
        theta, lam = self._fit(weights, scales, lower, upper, blocks, score)
        after = self._residual_var(total, theta)
        # Second pass: weight each joint by what the fitted model leaves unexplained on it.
        ratio = (self._reversal_ratio(blocks, weights, scales, lam)
                 if self.grouped and total.square.shape[0] > self.n else None)
        weights = self._row_weights(np.maximum(after, 1e-4 * nominal_var + 1e-12), ratio=ratio)
        theta, lam = self._fit(weights, scales, lower, upper, blocks, score)
        theta, refused, min_eig = self._check(theta, weights, scales, lower, upper, lam, blocks)
        self.report = self._report(total, theta, weights, scales, lam, lower, upper, refused,
                                   min_eig)
        self.report.coulomb_velocity, self.report.stribeck_velocity = self.selected
        self.report.friction_errors = errors
        if self.grouped and total.square.shape[0] > self.n:
            self.report.reversal_weight = (np.zeros(self.n) if not REVERSAL_WEIGHTING
                                           else np.ones(self.n) if ratio is None else ratio)
        return None if refused else theta

    def _residual_square(self, total: _Block, theta: np.ndarray) -> np.ndarray:
        """Per-row sum of (r - Y theta)^2, from the normal equations."""
        value = (total.square - 2.0 * total.rhs @ theta
                 + np.einsum('p,ipq,q->i', theta, total.normal, theta))
        return np.maximum(value, 0.0)

    def _residual_var(self, total: _Block, theta: np.ndarray) -> np.ndarray:
        """Per-row mean square of r - Y theta over that row's samples."""
        return self._residual_square(total, theta) / np.maximum(total.row_counts(), 1.0)

    def _scaled(self, block: _Block, weights: np.ndarray, scales: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, float]:
        """The joint-weighted, prior-scaled normal equations (A, g, c) of a block."""
        a = np.einsum('i,ipq->pq', weights, block.normal) * scales[:, None] * scales[None, :]
        g = (weights @ block.rhs) * scales
        return a, g, float(weights @ block.square)

    def _cross_validated(self, blocks: list[_Block], weights: np.ndarray, scales: np.ndarray
                         ) -> tuple[float, float]:
        """Return (prior weight, its held-out error share) for these blocks and weights."""
        parts = [self._scaled(b, weights, scales) for b in blocks]
        a = sum(p[0] for p in parts)
        g = sum(p[1] for p in parts)
        floor = self.ridge * max(float(np.trace(a)) / self.size, 1e-300)
        candidates = np.maximum(PRIOR_WEIGHTS, floor)
        lam, error = self._cross_validate(parts, a, g, candidates)
        return lam, error

    def _fit(self, weights: np.ndarray, scales: np.ndarray, lower: np.ndarray,
             upper: np.ndarray, blocks: list[_Block], score: list[_Block] | None = None
             ) -> tuple[np.ndarray, float]:
        """Return (theta, prior weight): cross-validated weight, then the bounded solve.

        The weight is chosen on `score` if given (else `blocks`), the solve is on `blocks`.
        """
        lam, _ = self._cross_validated(score or blocks, weights, scales)
        if not np.isfinite(lam):
            return np.zeros(self.size), lam
        a, g, _ = self._scaled(self._totals(blocks), weights, scales)
        phi = _bounded_solve(a, g, lam, lower / scales, upper / scales)
        return phi * scales, lam

    def _cross_validate(self, parts: list, a: np.ndarray, g: np.ndarray,
                        candidates: np.ndarray) -> tuple[float, float]:
        """Return the prior weight of the held-out error (inf: no correction wins).

        With `one_se`, the largest weight whose error is within that many standard errors of
        the least (the free-motion fit: ONE_SE).

        h-block: each block is predicted by a fit on the blocks that are not its neighbours
        (a neighbour shares the held-out block's motion). Too few blocks: the largest weight.
        Also return that error as a share of the nominal (uncorrected) one.
        """
        count = len(parts)
        if count < 3:
            return float(candidates[-1]), 1.0
        gap = 1 if count >= 6 else 0
        errors = np.zeros(len(candidates))
        per_block = []
        nominal = 0.0
        eye = np.eye(a.shape[0])
        for b, (a_b, g_b, c_b) in enumerate(parts):
            out = [j for j in range(max(b - gap, 0), min(b + gap + 1, count))]
            a_t = a - sum(parts[j][0] for j in out)
            g_t = g - sum(parts[j][1] for j in out)
            # One batched solve per held-out block for every weight (A_t + lam I, lam >= 1 in
            # the prior-scaled units: well conditioned).
            matrices = 0.5 * (a_t + a_t.T)[None] + candidates[:, None, None] * eye[None]
            phis = np.linalg.solve(matrices, np.broadcast_to(
                g_t[:, None], (len(candidates), g_t.shape[0], 1)))[..., 0]
            held = c_b - 2.0 * phis @ g_b + np.einsum('cp,pq,cq->c', phis, a_b, phis)
            errors += held
            per_block.append(held)
            nominal += c_b
        best = int(np.argmin(errors))
        if self.one_se:   # the one-standard-error rule
            spread = np.std(np.array(per_block)[:, best]) * np.sqrt(count)
            best = int(np.flatnonzero(errors <= errors[best] + self.one_se * spread).max())
        share = float(min(errors[best], nominal) / max(nominal, 1e-300))
        return (float(candidates[best]) if errors[best] < nominal else float('inf')), share

    def _check(self, theta: np.ndarray, weights: np.ndarray, scales: np.ndarray,
               lower: np.ndarray, upper: np.ndarray, lam: float, blocks: list[_Block]
               ) -> tuple[np.ndarray, str, float]:
        """Check theta finite and M(q) positive definite; else refit without the inertia term.

        Return (theta, reason of a refusal or '', smallest eigenvalue of M found).
        """
        if not np.all(np.isfinite(theta)):
            return theta, 'the fit is not finite', float('nan')
        if self.mass_matrices is None:
            return theta, '', float('nan')
        smallest = _smallest_eigenvalue(self.mass_matrices(theta))
        if smallest > 0.0:
            return theta, '', smallest
        where = self.regressor.slices().get('inertia')
        if where is not None and np.isfinite(lam):   # keep the nominal inertia, refit the rest
            lo, hi = lower.copy(), upper.copy()
            lo[where] = hi[where] = 0.0
            a, g, _ = self._scaled(self._totals(blocks), weights, scales)
            theta = _bounded_solve(a, g, lam, lo / scales, hi / scales) * scales
            smallest = _smallest_eigenvalue(self.mass_matrices(theta))
            if smallest > 0.0:
                return theta, '', smallest
        return theta, (f'M(q) of the model is not positive definite at every checked '
                       f'configuration within the joint limits (smallest eigenvalue '
                       f'{smallest:.3g}): check the URDF inertials'), smallest

    def _report(self, total: _Block, theta: np.ndarray, weights: np.ndarray,
                scales: np.ndarray, lam: float, lower: np.ndarray, upper: np.ndarray,
                refused: str, min_eig: float) -> FitReport:
        a, _, _ = self._scaled(total, weights, scales)
        # Conditioning of what was fitted: the largest eigenvalue of the prior-scaled normal
        # matrix over the smallest one the fit resolved (the prior weight bounds it below).
        values = np.maximum(np.linalg.eigvalsh(0.5 * (a + a.T)), 0.0)
        kept = values[values > lam] if np.isfinite(lam) else values[:0]
        condition = float(values[-1] / kept[0]) if kept.size else float('inf')
        if np.isfinite(lam):
            resolution = np.diag(np.linalg.solve(a + lam * np.eye(self.size), a)).copy()
        else:
            resolution = np.zeros(self.size)
        names = self.regressor.parameter_names()
        bound = np.zeros(self.size, dtype=bool)
        for limit in (lower, upper):
            finite = np.isfinite(limit)
            bound[finite] |= np.abs(theta[finite] - limit[finite]) <= 1e-9 * np.maximum(
                np.abs(limit[finite]), 1.0)
        return FitReport(
            names=names, theta=theta.copy(),
            rms_before=np.sqrt(self._fold(total.square) / max(total.count, 1)),
            rms_after=np.sqrt(self._fold(self._residual_square(total, theta))
                              / max(total.count, 1)),
            excited=resolution > EXCITED, resolution=resolution, prior_weight=lam,
            condition=condition, effective_parameters=float(resolution.sum()),
            at_bound=[names[i] for i in np.flatnonzero(bound)], samples=total.count,
            blocks=len(self.blocks), refused=refused, min_mass_eigenvalue=min_eig)


def _bounded_solve(a: np.ndarray, g: np.ndarray, lam: float, lower: np.ndarray,
                   upper: np.ndarray) -> np.ndarray:
    """Minimise phi^T (A + lam I) phi - 2 g^T phi within bounds (active set: bound ones held)."""
    size = g.shape[0]
    matrix = a + lam * np.eye(size)
    phi = np.zeros(size)
    fixed = np.zeros(size, dtype=bool)
    for _ in range(size + 1):
        free = ~fixed
        rhs = g[free] - matrix[np.ix_(free, fixed)] @ phi[fixed]
        phi[free] = np.linalg.solve(matrix[np.ix_(free, free)], rhs) if free.any() else 0.0
        below = free & (phi < lower)
        above = free & (phi > upper)
        if not (below.any() or above.any()):
            # Release a held parameter whose gradient pulls it back inside (one at a time).
            gradient = matrix @ phi - g
            release = fixed & (((phi <= lower) & (gradient < 0.0))
                               | ((phi >= upper) & (gradient > 0.0)))
            if not release.any():
                break
            fixed[np.flatnonzero(release)[0]] = False
            continue
        phi[below] = lower[below]
        phi[above] = upper[above]
        fixed |= below | above
    return phi


def _smallest_eigenvalue(matrices: np.ndarray) -> float:
    """Smallest eigenvalue of a stack of symmetric matrices (-inf if any is not finite)."""
    if not np.all(np.isfinite(matrices)):
        return float('-inf')
    return float(np.min(np.linalg.eigvalsh(0.5 * (matrices + np.swapaxes(matrices, -1, -2)))))


def check_configurations(model: RobotModel, count: int = CHECK_CONFIGURATIONS,
                         seed: int = 0) -> np.ndarray:
    """Return `count` joint configurations spread within the joint limits ([-pi, pi] if none)."""
    lower = np.where(np.isfinite(model.lower) & (model.upper > model.lower), model.lower, -np.pi)
    upper = np.where(np.isfinite(model.upper) & (model.upper > model.lower), model.upper, np.pi)
    rng = np.random.default_rng(seed)
    q = rng.uniform(lower, upper, (count, model.n))
    q[0] = np.clip(0.0, lower, upper)
    return q


def model_fingerprint(model: RobotModel) -> str:
    """Return a short hash of the chain: joint names, geometry and nominal inertials."""
    digest = hashlib.sha256()
    digest.update('\n'.join(model.joint_names).encode())
    for values in (model.offsets, model.tip_offset, model.axes, model.prismatic, model.masses,
                   model.coms, model.inertias):
        rounded = np.round(np.asarray(values, dtype=float), 9) + 0.0   # no -0.0
        digest.update(rounded.tobytes())
    return 'chain-sha256:' + digest.hexdigest()[:16]


def check_saved(model: RobotModel, config: Any, size: int) -> None:
    """Raise ValueError unless the config's saved calibration belongs to this chain."""
    joints = tuple(config.calibration_joints)
    if joints != model.joint_names:
        raise ValueError(f'the calibration is for joints {list(joints)}, the chain has '
                         f'{list(model.joint_names)}')
    fingerprint = model_fingerprint(model)
    if config.calibration_model != fingerprint:
        raise ValueError(f'the calibration is for model {config.calibration_model}, this URDF '
                         f'chain is {fingerprint} (another URDF or other inertials)')
    if len(config.calibration_theta) != size:
        raise ValueError(f'calibration_theta has {len(config.calibration_theta)} values, '
                         f'calibration_terms {list(config.calibration_terms)} need {size}')
    if len(config.calibration_tare) != model.n:
        raise ValueError(f'calibration_tare has {len(config.calibration_tare)} values, the chain '
                         f'has {model.n} joints')


INERTIA_FLOOR = 1e-4   # a body's rotational inertia is at least this share of the largest one's


def dynamics_model(model: RobotModel) -> RobotModel:
    """Return the model the estimator's dynamics use: `model`, or a copy with inertia floors.

    A body with no mass or no rotational inertia about some axis (inertia-less URDF links,
    a massless last link) can make M(q) singular: the filter would divide by zero. Such bodies
    get an isotropic rotational inertia of INERTIA_FLOOR times the largest principal inertia of
    the chain (1e-4: the model torque changes by that share of a link's inertial torque, far
    below sensor noise); a model without such bodies is returned unchanged.
    """
    inertias = np.asarray(model.inertias, dtype=float)
    principal = np.linalg.eigvalsh(0.5 * (inertias + np.swapaxes(inertias, -1, -2)))
    floor = INERTIA_FLOOR * max(float(principal.max(initial=0.0)), 1e-6)
    short = principal.min(axis=-1) < floor
    if not short.any():
        return model
    import copy

    padded = copy.copy(model)
    padded.inertias = inertias + np.where(short, floor, 0.0)[:, None, None] * np.eye(3)
    return padded
