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
While the force is known to be zero, theta is the ridge-regularised least-squares fit of the
residual; unexcited directions stay at zero, i.e. at the nominal model.
"""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.estimation import kernels
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.model.spatial import cross


class Regressor:
    """Build Y(q, qd) (..., n, p) for a chain and a selection of terms."""

    def __init__(self, model: RobotModel, terms: tuple[str, ...], coulomb_velocity: float,
                 stribeck_velocity: float = 0.05) -> None:
        self.model = model
        self.terms = tuple(terms)
        self.coulomb_velocity = coulomb_velocity
        self.stribeck_velocity = stribeck_velocity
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


class LeastSquares:
    """Accumulated normal equations of a ridge-regularised linear fit r ~ Y theta."""

    def __init__(self, size: int, ridge: float) -> None:
        self.size = size
        self.ridge = ridge
        self.clear()

    def clear(self) -> None:
        """Forget every sample."""
        self.normal = np.zeros((self.size, self.size))
        self.rhs = np.zeros(self.size)
        self.count = 0

    def add(self, regressor: np.ndarray, target: np.ndarray) -> None:
        """Add samples: regressor (N, n, p), target (N, n)."""
        if self.size == 0 or regressor.shape[0] == 0:
            self.count += regressor.shape[0]
            return
        self.normal += np.einsum('kip,kiq->pq', regressor, regressor)
        self.rhs += np.einsum('kip,ki->p', regressor, target)
        self.count += regressor.shape[0]

    def solve(self) -> np.ndarray:
        """Return theta; the ridge is relative to the mean diagonal, so it is unit-free."""
        if self.size == 0 or self.count == 0:
            return np.zeros(self.size)
        scale = max(float(np.trace(self.normal)) / self.size, 1e-12)
        matrix = self.normal + self.ridge * scale * np.eye(self.size)
        return np.linalg.solve(matrix, self.rhs)
