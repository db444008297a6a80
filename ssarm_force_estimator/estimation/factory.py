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
