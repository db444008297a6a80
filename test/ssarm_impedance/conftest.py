"""Fixtures of the impedance tests: the robot model and a kinematic arm-on-a-spring-table."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

START_POSE = np.array([0.0, 0.0, -1.0471976, -2.0943951])  # the sim's `wiping` start pose


@pytest.fixture(scope='session')
def model() -> RobotModel:
    """The SS-arm III chain base_link -> tool0."""
    return RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')


class SpringTableArm:
    """Joint servo as a first-order lag (time constant tau) and a table spring under z = height."""

    def __init__(self, model: RobotModel, stiffness: float = 5000.0, height: float = 0.0,
                 tau: float = 0.01, q0: np.ndarray = START_POSE) -> None:
        self.model = model
        self.stiffness = stiffness
        self.height = height
        self.tau = tau
        self.q = np.array(q0, dtype=float)

    def position(self) -> np.ndarray:
        """Tool position of the arm now."""
        return self.model.fk(self.q)[:3, 3]

    def force(self) -> float:
        """Normal force of the table on the tool (pressing: positive)."""
        return max(0.0, self.stiffness * (self.height - self.position()[2]))

    def step(self, command: np.ndarray, dt: float = 0.001) -> None:
        """Move the joints towards the command for one period."""
        self.q = self.q + (np.asarray(command) - self.q) * (dt / self.tau)


@pytest.fixture
def arm(model: RobotModel) -> SpringTableArm:
    """A fresh kinematic arm at the sim's wiping start pose over a 5000 N/m table at z = 0."""
    return SpringTableArm(model)
