"""The node's calibration file: ~/save_calibration writes it, a restart with it estimates alike."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
import yaml

from ssarm_force_estimator.estimator_node import EstimatorNode
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path

URDF = Parameter('urdf', value=str(default_urdf_path()))


def samples(duration: float, start: float, force: bool, seed: int) -> tuple[np.ndarray, ...]:
    """Stamps, q, qd, effort of the SS-arm with a bias and viscous friction (and a force)."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    rng = np.random.default_rng(seed)
    t = np.arange(round(duration / 1e-3)) * 1e-3
    w = rng.uniform(0.6, 1.4, 4)
    amp = np.array([0.4, 0.3, 0.4, 0.5])
    q = np.array([0.0, 0.3, -1.0, -0.8]) + amp * np.sin(w * t[:, None])
    qd = amp * w * np.cos(w * t[:, None])
    qdd = -amp * w ** 2 * np.sin(w * t[:, None])
    wrench = np.zeros((len(t), 6))
    if force:
        wrench[:, 2] = -5.0 * np.clip((t - 0.5) / 0.2, 0.0, 1.0)
    effort = (1.05 * model.rnea(q, qd, qdd) - np.einsum('kij,ki->kj', model.jacobian(q), wrench)
              + np.array([0.1, 0.3, -0.2, 0.05]) + 0.5 * qd + rng.normal(0, 0.01, q.shape))
    return start + t, q, qd + rng.normal(0, 1e-3, qd.shape), effort


def save(node: EstimatorNode) -> Trigger.Response:
    return node._on_save_calibration(Trigger.Request(), Trigger.Response())


def save_a_calibration(ros_context, path) -> None:
    """Calibrate a node on 4 s of free motion and save it to `path` by ~/save_calibration."""
    node = EstimatorNode(context=ros_context, parameter_overrides=[
        URDF, Parameter('calibration_file', value=str(path))])
    try:
        node.estimator.set_calibrating(True)
        node.estimator.update_batch(*samples(4.0, 10.0, False, 3))
        node.estimator.set_calibrating(False)
        assert save(node).success
    finally:
        node.destroy_node()


def test_save_calibration_then_restart_with_the_file(ros_context, tmp_path):
    path = tmp_path / 'calibration.yaml'
    overrides = [URDF, Parameter('calibration_file', value=str(path))]
    free = samples(6.0, 10.0, False, 1)
    test = samples(3.0, 30.0, True, 2)
    node = EstimatorNode(context=ros_context, parameter_overrides=overrides)
    try:
        response = save(node)
        assert not response.success and 'nothing calibrated' in response.message
        assert not path.exists()
        node.estimator.set_calibrating(True)
        node.estimator.update_batch(*free)
        node.estimator.set_calibrating(False)
        response = save(node)
        assert response.success, response.message
        before = node.estimator.update_batch(*test)
    finally:
        node.destroy_node()
    # A restart with the file: the same estimates as before the restart.
    node = EstimatorNode(context=ros_context, parameter_overrides=overrides)
    try:
        assert node.estimator.calibrated
        after = node.estimator.update_batch(*test)
    finally:
        node.destroy_node()
    assert np.all(np.isfinite(after))
    np.testing.assert_allclose(after, before, rtol=0.0, atol=1e-9)
    # The file as a params file (--ros-args --params-file): the same again.
    params = yaml.safe_load(path.read_text())['ssarm_estimator']['ros__parameters']
    node = EstimatorNode(context=ros_context, parameter_overrides=[
        URDF, *(Parameter(k, value=v) for k, v in params.items())])
    try:
        np.testing.assert_allclose(node.estimator.update_batch(*test), before, rtol=0.0,
                                   atol=1e-9)
    finally:
        node.destroy_node()


def test_a_foreign_calibration_file_is_refused_at_start(ros_context, tmp_path):
    path = tmp_path / 'foreign.yaml'
    save_a_calibration(ros_context, path)
    text = path.read_text().replace('joint_4', 'joint_9')
    path.write_text(text)
    with pytest.raises(ValueError, match=f'calibration file {path}: .*joint_9'):
        EstimatorNode(context=ros_context, parameter_overrides=[
            URDF, Parameter('calibration_file', value=str(path))])


def test_a_foreign_calibration_params_file_is_refused_naming_the_file(ros_context, tmp_path):
    path = tmp_path / 'calibration.yaml'
    save_a_calibration(ros_context, path)
    # The file as it is loads by --params-file.
    node = EstimatorNode(context=ros_context, parameter_overrides=[URDF],
                         cli_args=['--ros-args', '--params-file', str(path)])
    try:
        assert node.estimator.calibrated
    finally:
        node.destroy_node()
    # Another URDF's fingerprint (a foreign file): refused in one line that names the file.
    foreign = tmp_path / 'foreign.yaml'
    params = yaml.safe_load(path.read_text())
    params['ssarm_estimator']['ros__parameters']['calibration_model'] = '0' * 64
    foreign.write_text(yaml.safe_dump(params))
    with pytest.raises(ValueError, match=f'calibration file {foreign}: .*another URDF') as info:
        EstimatorNode(context=ros_context, parameter_overrides=[URDF],
                      cli_args=['--ros-args', '--params-file', str(foreign)])
    assert '\n' not in str(info.value)
    # The same from the command line of the node's main (argv).
    with pytest.raises(ValueError, match=f'calibration file {foreign}: '):
        EstimatorNode(argv=['ssarm_estimator', '--ros-args', '--params-file', str(foreign)],
                      context=ros_context, parameter_overrides=[
                          URDF, *(Parameter(k, value=v) for k, v in
                                  params['ssarm_estimator']['ros__parameters'].items())])


def test_params_files_of_the_command_line():
    from ssarm_force_estimator.params_file import params_files

    assert params_files(['x', '--params-file', 'no.yaml', '--ros-args', '-p', 'a:=1',
                         '--params-file', 'a.yaml', '--', 'y', '--ros-args',
                         '--params-file', 'b.yaml']) == ['a.yaml', 'b.yaml']


def test_a_corrupt_params_file_is_refused_in_one_line(tmp_path, capsys):
    from ssarm_force_estimator.estimator_node import main

    corrupt = tmp_path / 'corrupt.yaml'
    corrupt.write_text('ssarm_estimator:\n  ros__parameters:\n    calibration_theta: [1.0,\n')
    for path in (corrupt, tmp_path / 'missing.yaml'):
        assert main(['ssarm_estimator', '--ros-args', '--params-file', str(path)]) == 2
        err = capsys.readouterr().err
        assert f'cannot read params file {path}' in err and len(err.strip().splitlines()) == 1
