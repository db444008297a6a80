"""ROS-free external-force estimation: paper TDE+SISE, well-posed SISE, momentum observer."""

from ssarm_force_estimator.estimation.config import METHODS, EstimatorConfig
from ssarm_force_estimator.estimation.estimate import Estimate
from ssarm_force_estimator.estimation.estimator import Estimator
from ssarm_force_estimator.estimation.factory import make_estimator

__all__ = ['METHODS', 'Estimate', 'Estimator', 'EstimatorConfig', 'make_estimator']
