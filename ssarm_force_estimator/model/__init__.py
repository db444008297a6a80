"""Robot model and math: URDF parsing, spatial helpers, chain kinematics and dynamics."""

from ssarm_force_estimator.model.robot_model import RobotModel
from ssarm_force_estimator.model.urdf import UrdfError, parse_urdf

__all__ = ['RobotModel', 'UrdfError', 'parse_urdf']
