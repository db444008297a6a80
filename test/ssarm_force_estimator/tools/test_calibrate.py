"""ssarm_calibrate: a free-motion bag becomes a calibration file the node and evaluate load."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_force_estimator.tools import calibrate, evaluate
from ssarm_graph.sim_bag import write_bag

NAMES = ('joint_1', 'joint_2', 'joint_3', 'joint_4')
BIAS = np.array([0.2, -0.3, 0.1, 0.05])
VISCOUS = np.array([0.6, 0.8, 0.5, 0.3])
COULOMB = np.array([0.4, 0.5, 0.3, 0.2])


def arm_data(duration: float, force: bool, seed: int, still: bool = False
             ) -> dict[str, np.ndarray]:
    """A 'real' SS-arm: 10 % heavier/lighter links, friction, sensor bias, noise; 1 kHz."""
    nominal = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    true = copy.copy(nominal)
    scale = np.array([1.1, 0.9, 1.1, 0.9])
    true.masses = nominal.masses * scale
    true.inertias = nominal.inertias * scale[:, None, None]
    true.coms = nominal.coms + 0.01
    rng = np.random.default_rng(seed)
    t = np.arange(round(duration / 1e-3)) * 1e-3
    w = 2.0 * np.pi * rng.uniform(0.1, 0.4, (3, 4))
    amp = np.array([0.5, 0.4, 0.5, 0.6]) / 2.0 * (0.0 if still else 1.0)
    phase = rng.uniform(0.0, 6.0, (3, 4))
    center = np.array([0.0, 0.3, -1.0, -0.8])
    arg = w[None] * t[:, None, None] + phase[None]
    q = center + (amp * np.sin(arg)).sum(1)
    qd = (amp * w * np.cos(arg)).sum(1)
    qdd = (-amp * w ** 2 * np.sin(arg)).sum(1)
    wrench = np.zeros((len(t), 6))
    if force:
        on = np.clip((t - 1.5) / 0.5, 0.0, 1.0)
        wrench[:, 0] = 4.0 * on * np.sin(1.3 * t)
        wrench[:, 2] = -6.0 * on + 2.0 * on * np.sin(0.7 * t)
    effort = (true.rnea(q, qd, qdd) - np.einsum('kij,ki->kj', nominal.jacobian(q), wrench)
              + VISCOUS * qd + COULOMB * np.tanh(qd / 0.01) + BIAS
              + rng.normal(0.0, 0.02, (len(t), 4)))
    qd_measured = qd + rng.normal(0.0, 1e-3, qd.shape)
    stamps = 1_700_000_000_000_000_000 + seed * 10**12 + np.arange(len(t)) * 1_000_000
    return {'stamps_ns': stamps, 'q': q, 'qd': qd_measured, 'effort': effort,
            'wrench': wrench}


def write(path: Path, data: dict[str, np.ndarray], names: tuple[str, ...] = NAMES) -> Path:
    write_bag(path, data['stamps_ns'], names, data['q'], data['qd'], data['effort'],
              data['wrench'], force=True)
    return path


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('calibrate')
    return {'free': write(root / 'free', arm_data(12.0, False, 1)),
            'free2': write(root / 'free2', arm_data(6.0, False, 2)),
            'test': write(root / 'test', arm_data(6.0, True, 3))}


def run(capsys, *args: str) -> tuple[int, str, str]:
    code = calibrate.main([*args, '--quiet'])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_calibration_file_gives_the_estimates_of_calibration_bag(bags, tmp_path, capsys):
    output = tmp_path / 'calibration.yaml'
    code, out, err = run(capsys, str(bags['free']), '-o', str(output), '--json',
                         '--plots', str(tmp_path / 'plots'))
    assert code == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    # The fit explains most of every joint's residual torque on the free run.
    before = np.array(report['residual_rms_before_nm'])
    after = np.array(report['residual_rms_after_nm'])
    assert np.all(after < 0.5 * before)
    assert report['excited'] and report['min_mass_matrix_eigenvalue'] > 0.0
    assert (tmp_path / 'plots' / 'residual.png').stat().st_size > 0
    # A ROS 2 params file of the node, with the chain's identity.
    params = yaml.safe_load(output.read_text())['ssarm_estimator']['ros__parameters']
    assert params['calibration_joints'] == list(NAMES)
    assert params['calibration_model'].startswith('chain-sha256:')
    # ssarm_evaluate with the file: exactly the estimates of --calibration-bag on that bag.
    by_file = evaluate.evaluate_bag(bags['test'], params_file=output)
    by_bag = evaluate.evaluate_bag(bags['test'], calibration_bag=bags['free'])
    none = evaluate.evaluate_bag(bags['test'])
    assert np.allclose(by_file.estimate, by_bag.estimate, rtol=0.0, atol=1e-9)
    assert by_file.metrics['percentage_error'] < 0.5 * none.metrics['percentage_error']


def test_several_bags_and_the_report(bags, tmp_path, capsys):
    output = tmp_path / 'two.yaml'
    code, out, err = run(capsys, str(bags['free']), str(bags['free2']), '-o', str(output))
    assert code == 0, err
    assert 'residual RMS before' in out and 'excited by the data' in out
    assert 'conditioning' in out and str(output) in out
    assert output.is_file()


def test_nothing_is_overwritten_without_force(bags, tmp_path, capsys):
    output = tmp_path / 'kept.yaml'
    output.write_text('mine\n')
    code, _, err = run(capsys, str(bags['free']), '-o', str(output))
    assert code == 2 and 'exists' in err and '--force' in err
    assert output.read_text() == 'mine\n'
    code, _, err = run(capsys, str(bags['free']), '-o', str(output), '--force')
    assert code == 0, err
    assert 'calibration_theta' in output.read_text()
    # Nor a plot.
    plots = tmp_path / 'plots'
    plots.mkdir()
    (plots / 'residual.png').write_text('mine\n')
    other = tmp_path / 'other.yaml'
    code, _, err = run(capsys, str(bags['free']), '-o', str(other), '--plots', str(plots))
    assert code == 2 and 'residual.png exists' in err and '--force' in err
    assert (plots / 'residual.png').read_text() == 'mine\n' and not other.exists()


def test_bad_bags_are_refused_in_one_line(bags, tmp_path, capsys):
    output = tmp_path / 'out.yaml'
    cases = {
        'force': (bags['test'], 'not free motion'),
        'other_arm': (write(tmp_path / 'other', arm_data(4.0, False, 4),
                            ('a1', 'a2', 'a3', 'a4')), 'lack joint'),
        'still': (write(tmp_path / 'still', arm_data(4.0, False, 5, still=True)),
                  'too little motion'),
        'short': (write(tmp_path / 'short', arm_data(1.0, False, 6)), 'at least'),
        'missing': (tmp_path / 'nothing', 'does not exist'),
    }
    for name, (bag, text) in cases.items():
        code, _, err = run(capsys, str(bag), '-o', str(output))
        assert code == 1, (name, err)
        assert text in err and str(bag) in err, (name, err)
        assert len(err.strip().splitlines()) == 1, (name, err)
        assert not output.exists(), name
    code, _, err = run(capsys, str(bags['free']), '-o', str(output), '--urdf',
                       str(tmp_path / 'none.urdf'))
    assert code == 2 and 'none.urdf' in err


def test_a_foreign_or_corrupt_calibration_file_is_refused(bags, tmp_path, capsys):
    output = tmp_path / 'calibration.yaml'
    assert run(capsys, str(bags['free']), '-o', str(output))[0] == 0
    text = output.read_text()
    foreign = tmp_path / 'foreign.yaml'
    foreign.write_text(text.replace('calibration_model: chain-sha256:',
                                    'calibration_model: chain-sha256:0'))
    half = tmp_path / 'half.yaml'
    params = yaml.safe_load(text)
    params['ssarm_estimator']['ros__parameters']['calibration_theta'] = [0.0, 1.0]
    half.write_text(yaml.safe_dump(params))
    corrupt = tmp_path / 'corrupt.yaml'
    corrupt.write_text(text[:len(text) // 2] + '\n  : [\n')
    for path, reason in ((foreign, 'another URDF'), (half, 'need'), (corrupt, str(corrupt))):
        code = evaluate.main([str(bags['test']), '--params-file', str(path), '--quiet'])
        err = capsys.readouterr().err
        assert code == 2, err
        assert reason in err and str(path) in err and len(err.strip().splitlines()) == 1, err
