"""Compare the URDF model's M(q) with the paper's printed eqs. 29-31 and print a table."""

from __future__ import annotations

import numpy as np

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

# Eq. 31: the paper's claimed lower bounds of M(q)'s eigenvalues, used as M_bar.
PAPER_EIGEN_LOWER_BOUNDS = np.array([5.11, 4.06, 3.17, 1.25])


def paper_mass_matrix(q: np.ndarray) -> np.ndarray:
    """Eqs. 29-30 as printed (zeta printed as xi in M33)."""
    _, q2, q3, q4 = q
    alpha = 1.0803 * np.sin(q2) ** 2
    beta = -(0.0195 * np.cos(q4) + 0.8046) * np.sin(q4)
    gamma = 0.3205 * np.sin(q2)
    delta = (0.4886 * np.sin(q3) + 0.9023 * np.cos(q3)) ** 2
    zeta = 0.0211 * (np.sin(q2) + np.cos(q2))
    sigma = 0.0105 * (np.sin(q2) + np.cos(q2))
    return np.array([
        [alpha + 0.0086, 0.0, beta, gamma],
        [0.0, delta + 0.4845, 0.0, 0.0],
        [beta, 0.0, zeta + 1.0249, sigma + 0.4005],
        [gamma, 0.0, sigma, 0.4005],
    ])


def main() -> None:
    """Print M(q) of both at a few poses, the q-dependence of each entry, and eigenvalue bounds."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    np.set_printoptions(precision=4, suppress=True)
    for q in ([0, 0, 0, 0], [0, 0.7, -1.0, 0.5], [0, 1.2, 0.4, -1.6]):
        q = np.asarray(q, dtype=float)
        print(f'q = {q}\n  URDF M(q):\n{model.mass_matrix(q)}\n  paper eq. 29:\n'
              f'{paper_mass_matrix(q)}')
    rng = np.random.default_rng(0)
    samples = rng.uniform(model.lower, model.upper, size=(20000, 4))
    m = model.mass_matrix(samples)
    paper = np.array([paper_mass_matrix(q) for q in samples[:2000]])
    print('\nentry  depends on (URDF)      depends on (paper eq. 29)')
    for i in range(4):
        for j in range(i, 4):
            deps, pdeps = [], []
            for k in range(4):
                moved = samples[:2000].copy()
                moved[:, k] += 0.3
                if np.abs(model.mass_matrix(moved)[:, i, j] - m[:2000, i, j]).max() > 1e-9:
                    deps.append(f'q{k + 1}')
                pm = np.array([paper_mass_matrix(q) for q in moved[:200]])
                if np.abs(pm[:, i, j] - paper[:200, i, j]).max() > 1e-9:
                    pdeps.append(f'q{k + 1}')
            mine, theirs = ','.join(deps) or 'const', ','.join(pdeps) or 'const'
            print(f'M{i + 1}{j + 1}   {mine:22s} {theirs}')
    eig = np.linalg.eigvalsh(m)
    print(f'\nURDF eigenvalues over 20000 random poses: min {eig.min(axis=0)}, '
          f'max {eig.max(axis=0)}')
    print(f'URDF diagonal minima: {np.diagonal(m, axis1=1, axis2=2).min(axis=0)}')
    print(f'paper eq. 31 eigenvalue lower bounds: {PAPER_EIGEN_LOWER_BOUNDS}; printed '
          'M44 = 0.4005 < 1.25, but the smallest eigenvalue never exceeds the smallest diagonal.')


if __name__ == '__main__':
    main()
