"""Calibration files: what a free-motion calibration learned, as a ROS 2 params file.

A calibration file is an ordinary params file of the estimator node
(`ssarm_estimator: ros__parameters: ...`), so it loads with `--ros-args --params-file FILE`,
`ssarm_evaluate --params-file FILE` or the node's `calibration_file` parameter. It holds
- the fitted parameters: `calibration_theta` (of `calibration_terms`, with the
  `coulomb_velocity` / `stribeck_velocity` they were fitted with), the tare `calibration_tare`,
  the learned noise levels (`velocity_variance`, `disturbance_variance`), and the
  calibration's stiction band as `stiction_torque` where it fitted one apart from theta
  (SLIDING in calibration.py; a band set by the user is kept as it is);
- the settings the fit depends on (compensation, cutoff, filter_order);
- its identity: `calibration_joints` (the chain's joint names) and `calibration_model`, a
  fingerprint of the nominal chain (kinematics and inertials of the URDF between base and tip),
  so that a file of another arm or another URDF is refused.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ssarm_force_estimator.estimation.calibration import model_fingerprint
from ssarm_force_estimator.estimation.config import NODE_NAME, EstimatorConfig
from ssarm_force_estimator.estimation.factory import make_estimator
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.params_file import read_node_params

# Keys a calibration file sets; everything else stays as the user configured it.
FIT_KEYS = ('calibration_theta', 'calibration_tare', 'calibration_joints', 'calibration_model',
            'calibration_terms', 'coulomb_velocity', 'stribeck_velocity', 'compensation',
            'cutoff', 'filter_order', 'base_link', 'tip_link')
NOISE_KEYS = ('velocity_variance', 'disturbance_variance')
BAND_KEYS = ('stiction_torque',)   # the fitted stiction band (kalman.py `fitted_stiction`)


class CalibrationFileError(ValueError):
    """A calibration file cannot be read, is incomplete, or belongs to another arm."""


def calibration_parameters(estimator: Any) -> dict[str, Any]:
    """Return the parameters of what `estimator` learned (raise ValueError if nothing yet)."""
    if not estimator.calibrated or estimator.regressor is None or estimator.r_tare is None:
        raise ValueError('nothing calibrated yet (run a free-motion calibration first)')
    config = estimator.config
    model = estimator.model
    out: dict[str, Any] = {
        'calibration_theta': [float(v) for v in estimator.theta],
        'calibration_tare': [float(v) for v in estimator.r_tare],
        'calibration_joints': list(model.joint_names),
        'calibration_model': model_fingerprint(model),
        'calibration_terms': list(estimator.regressor.terms),
        'coulomb_velocity': float(estimator.regressor.coulomb_velocity),
        'stribeck_velocity': float(estimator.regressor.stribeck_velocity),
        'compensation': config.compensation,
        'cutoff': float(config.cutoff),
        'filter_order': int(config.filter_order),
        'base_link': model.base_link,
        'tip_link': model.tip_link,
    }
    for key, attribute in (('velocity_variance', 'velocity_variance'),
                           ('disturbance_variance', 'disturbance_variance')):
        value = getattr(estimator, attribute, None)
        if value is not None:
            out[key] = [float(v) for v in np.atleast_1d(value)]
    band = getattr(estimator, 'fitted_stiction', None)
    if band is not None and not config.stiction_torque:   # the kalman takes it (as fitted)
        out['stiction_torque'] = [float(v) for v in band]
    return out


def write_calibration_file(path: str | Path, params: dict[str, Any], comment: str = '',
                           force: bool = True) -> Path:
    """Write a calibration params file (atomically); refuse an existing one unless `force`."""
    path = Path(path)
    if path.exists() and not force:
        raise CalibrationFileError(f'{path} exists; pass --force to overwrite it')
    stamp = datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M:%S UTC')
    lines = [f'# Calibration of the ssarm_estimator node, written {stamp}.',
             '# Load: ssarm_estimator --ros-args --params-file THIS_FILE, or -p '
             'calibration_file:=THIS_FILE;',
             '# ssarm_evaluate BAG --params-file THIS_FILE. Refused on another chain or URDF.']
    lines += [f'# {line}' for line in comment.splitlines()]
    body = yaml.safe_dump({NODE_NAME: {'ros__parameters': params}}, default_flow_style=None,
                          sort_keys=False, width=99)
    tmp = path.with_name(path.name + '.tmp')
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text('\n'.join(lines) + '\n' + body, encoding='utf-8')
        tmp.replace(path)
    except OSError as exc:
        raise CalibrationFileError(f'cannot write {path}: {exc.strerror or exc}') from None
    return path


def read_calibration_file(path: str | Path) -> dict[str, Any]:
    """Return a calibration file's parameters (CalibrationFileError naming the file if bad)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f'calibration file {path} does not exist')
    try:
        params = read_node_params(path, NODE_NAME)
    except ValueError as exc:
        raise CalibrationFileError(f'calibration file {path}: {" ".join(str(exc).split())}'
                                   ) from None
    missing = [k for k in ('calibration_theta', 'calibration_tare', 'calibration_joints',
                           'calibration_model') if k not in params]
    if missing:
        raise CalibrationFileError(f'calibration file {path}: not a calibration (no '
                                   f'{", ".join(missing)})')
    return params


def apply_calibration_file(path: str | Path, config: EstimatorConfig, model: RobotModel
                           ) -> EstimatorConfig:
    """Return `config` with the file's calibration, checked against `model` (or refused)."""
    params = read_calibration_file(path)
    try:
        calibrated = config.replace(**{k: v for k, v in params.items()
                                       if k in FIT_KEYS or k in NOISE_KEYS or k in BAND_KEYS})
        if (calibrated.base_link, calibrated.tip_link) != (model.base_link, model.tip_link):
            raise ValueError(f'the calibration is for the chain {calibrated.base_link} -> '
                             f'{calibrated.tip_link}, not {model.base_link} -> '
                             f'{model.tip_link}')
        make_estimator(model, calibrated)   # checks identity, sizes and physical consistency
    except ValueError as exc:
        raise CalibrationFileError(f'calibration file {path}: {" ".join(str(exc).split())}'
                                   ) from None
    return calibrated
