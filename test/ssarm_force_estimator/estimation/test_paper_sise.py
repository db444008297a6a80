"""Paper mode: Algorithm 1 as printed, its rank problem, eq. 24, and the force of eq. 10."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.paper_sise import Algorithm1, rank_report

M_BAR = np.array([5.11, 4.06, 3.17, 1.25])
R = np.full(4, 0.15)


def test_rank_of_cb_is_n_not_2n():
    alg = Algorithm1(M_BAR, R, R)
    assert rank_report(alg.b, alg.c) == (4, 8)
    assert alg.rank_deficient
    o = np.eye(4) * 1.3
    gram = alg.b.T @ np.linalg.inv(o) @ alg.b
    assert np.linalg.matrix_rank(gram) == 4
    assert np.linalg.cond(gram) > 1e15


def test_pseudo_inverse_gives_eq_24_and_no_filtering():
    rng = np.random.default_rng(0)
    alg = Algorithm1(M_BAR, R, R)
    alg.start(np.zeros(4))
    ys = np.cumsum(rng.normal(0.0, 0.1, (3000, 4)), axis=0)
    for k, y in enumerate(ys):
        previous_x = alg.x.copy()
        u = alg.step(y)
        # x_hat_{k+1} = y_{k+1}: the measurement passes through; L = 0.
        assert np.allclose(alg.x, y, atol=1e-9)
        assert np.abs(alg.last_gain).max() < 1e-12
        # The pseudo-inverse's split: d = M (M^2 + I)^-1 dy, delta h = (M^2 + I)^-1 dy.
        dy = y - previous_x
        assert np.allclose(u[:4], M_BAR / (M_BAR**2 + 1.0) * dy, atol=1e-9)
        assert np.allclose(u[4:], dy / (M_BAR**2 + 1.0), atol=1e-9)
        if k >= 1:
            # Eq. 24: P^x = R_v + 2 R_w after one step, whatever the data.
            assert np.allclose(alg.p, np.diag(R + 2 * R), atol=1e-12)


def test_printed_recursion_without_symmetrisation_blows_up():
    alg = Algorithm1(M_BAR, R, R, symmetrize=False)
    alg.start(np.zeros(4))
    rng = np.random.default_rng(1)
    asymmetry = 0.0
    with np.errstate(all='ignore'):
        for _ in range(400):
            alg.step(rng.normal(size=4))
            asymmetry = np.abs(alg.p - alg.p.T).max()
            if not np.isfinite(asymmetry) or asymmetry > 1.0:
                break
    assert not np.isfinite(asymmetry) or asymmetry > 1.0


def test_paper_estimator_static_known_answer(nominal):
    """At rest a force step dF gives J^T F_hat = M^2 (M^2 + I)^-1 J^T dF (the B^+ split)."""
    with pytest.warns(UserWarning, match='rank'):
        est = make_estimator(nominal, EstimatorConfig(method='paper', m_bar=tuple(M_BAR),
                                                      r_w=(0.15,), r_v=(0.15,)))
    q = np.array([0.3, 0.2, -0.8, -0.8])
    zero = np.zeros(4)
    g = nominal.gravity_torques(q)
    force = np.array([4.0, -2.0, -6.0])
    jac = nominal.jacobian(q)[:3]
    for k in range(50):
        est.update(k * 1e-3, q, zero, g)
    assert np.allclose(est.update(0.05, q, zero, g).wrench, 0.0, atol=1e-9)
    tau = g - jac.T @ force
    for k in range(51, 100):
        e = est.update(k * 1e-3, q, zero, tau)
    assert 'rank_deficient' in e.flags
    frac = M_BAR**2 / (M_BAR**2 + 1.0)
    expected = np.linalg.lstsq(jac.T, frac * (jac.T @ force), rcond=None)[0]
    assert np.allclose(e.wrench[:3], expected, atol=1e-6)
    assert np.linalg.norm(e.wrench[:3] - force) > 0.1      # biased, as derived
