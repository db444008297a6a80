"""The method registry: the estimator class behind each `method` name."""

from __future__ import annotations

from ssarm_force_estimator.estimation.config import EstimatorConfig
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.kalman import KalmanEstimator
from ssarm_force_estimator.estimation.momentum_observer import MomentumObserverEstimator
from ssarm_force_estimator.estimation.paper_sise import PaperEstimator
from ssarm_force_estimator.estimation.sise import SiseEstimator
from ssarm_force_estimator.model import RobotModel

ESTIMATORS: dict[str, type[Estimator]] = {
    'sise': SiseEstimator,
    'kalman': KalmanEstimator,
    'momentum_observer': MomentumObserverEstimator,
    'paper': PaperEstimator,
}


def make_estimator(model: RobotModel, config: EstimatorConfig | None = None) -> Estimator:
    """Return the estimator of `config.method` for the chain of `model`."""
    config = config or EstimatorConfig()
    return ESTIMATORS[config.method](model, config)


def warm_up(model: RobotModel, config: EstimatorConfig | None = None, samples: int = 200
            ) -> None:
    """Run a throwaway estimator of `config` at rest so that its compiled kernels are loaded.

    (Compiled on the first run on a machine, loaded from the cache later: either way before a
    node's first real sample rather than inside its callback.) Samples past the start-up
    window take the steady (fused) path too.
    """
    import warnings

    import numpy as np

    config = (config or EstimatorConfig()).replace(tare_duration=0.01, calibration_duration=0.01)
    q = np.zeros((samples, model.n))
    effort = model.gravity_torques(q)
    stamps = np.arange(samples) * 1e-3
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)
        estimator = make_estimator(model, config)
        estimator.update_batch(stamps[:samples // 2], q[:samples // 2], q[:samples // 2],
                               effort[:samples // 2])
        for k in range(samples // 2, samples):
            estimator.update(stamps[k], q[k], q[k], effort[k])
