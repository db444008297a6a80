"""The estimate over lost JointStates: a gap below max_gap is stepped over, not restarted.

In real time over a network (README, "Two machines") the estimator's best-effort input loses
samples: a starved estimator lost 0.3 s once, and the restart of its filters after the gap
gave a 5.3 N error in one sample (docs/ros.md, "Two hosts"). The filters step over such gaps
better than they restart.
"""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator


def errors_after_gap(nominal, synth, gap: float, config: EstimatorConfig) -> np.ndarray:
    """|F error| of the live path (`update`) in the 0.5 s after `gap` s of samples lost at 3 s."""
    t, q, qd, qdd = synth.sines(4, 5.0)
    wrench = np.zeros((t.shape[0], 6))
    wrench[:, 2] = -2.0   # pressing on a table
    data = synth.simulate(nominal, nominal, t, q, qd, qdd, wrench, jts_noise=0.01)
    estimator = make_estimator(nominal, config)
    errors = []
    for k in range(t.shape[0]):
        if 3.0 <= t[k] < 3.0 + gap:
            continue
        estimate = estimator.update(t[k], data.q[k], data.qd[k], data.effort[k])
        assert np.all(np.isfinite(estimate.wrench))
        if 3.0 <= t[k] < 3.5 + gap:
            errors.append(np.linalg.norm(estimate.wrench[:3] - wrench[k, :3]))
    return np.array(errors)


@pytest.mark.parametrize('gap', [0.15, 0.3, 0.7])
def test_a_gap_below_max_gap_is_stepped_over_without_a_spike(nominal, synth, gap) -> None:
    config = EstimatorConfig()
    assert gap < config.max_gap   # the default bridges it
    without = errors_after_gap(nominal, synth, 0.0, config).max()
    bridged = errors_after_gap(nominal, synth, gap, config)
    assert bridged.max() < 1.5 * without
    # A restart of the filters after the same gap (max_gap below it) does worse at once.
    restarted = errors_after_gap(nominal, synth, gap, config.replace(max_gap=0.1))
    assert restarted[0] > 2.0 * bridged[0]
