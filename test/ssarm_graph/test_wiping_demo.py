"""The wiping demo: disturbance cases from the command line, its table, judge and plots."""

from __future__ import annotations

import numpy as np
import pytest

from ssarm_graph import wiping_demo
from ssarm_graph.wiping_demo import Result, Trace, build_parser, case_file, evaluate, table


def test_the_case_options_parse() -> None:
    ns = build_parser().parse_args(['--cases'])
    assert ns.cases == [] and ns.feedback is None  # all cases, ft_sensor and estimated
    ns = build_parser().parse_args(['--cases', 'b', 'd', '--estimator-params-file', 'x.yaml',
                                    '--estimator-params-file', 'y.yaml'])
    assert ns.cases == ['b', 'd'] and [p.name for p in ns.estimator_params_file] == ['x.yaml',
                                                                                     'y.yaml']
    assert build_parser().parse_args([]).cases is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(['--cases', 'e'])
    for case in wiping_demo.CASES:
        assert case_file(case).is_file()


def test_a_missing_params_file_is_refused_before_running(tmp_path, capfd) -> None:
    status = wiping_demo.main(['--cases', 'b', '--sim-params-file', str(tmp_path / 'no.yaml')])
    assert status == 2
    assert 'not found' in capfd.readouterr().err


def test_the_table_gets_a_case_column_only_with_cases() -> None:
    plain = Result('estimated', 'admittance', 'done', (4.0, 11.0), mean_force=2.0)
    assert not table([plain]).startswith('case')
    cased = Result('ft_sensor', 'admittance', 'done', (4.0, 11.0), case='b', mean_force=2.0)
    text = table([cased])
    assert text.startswith('case') and text.splitlines()[2].startswith('B ')


def test_the_judge_uses_the_ground_truth_inside_the_window() -> None:
    trace = Trace()
    for k in range(12000):
        t = round(k * 0.001, 6)
        trace.truth[t] = np.array([0.0, 0.0, 0.0 if t < 2.0 else (2.1 if k % 2 else 1.9)])
        trace.last_stamp = t
    trace.phases = [(0.0, 'approach'), (2.0, 'contact'), (10.0, 'lift'), (11.0, 'done')]
    result = evaluate(trace, 'ft_sensor', 'admittance')
    assert result.window == pytest.approx((3.0, 9.0))
    assert result.rms_error == pytest.approx(0.1) and result.rms_percent == pytest.approx(5.0)
    assert result.lost_contact_samples == 0 and result.min_force == pytest.approx(1.9)


def test_case_b_with_the_ft_sensor_runs_from_the_command_line(tmp_path, capfd) -> None:
    # One stroke of case B (LuGre friction in the joints) with the F/T sensor in the loop: the
    # run finishes on the table and gets its PNG; the force is held through the sticky servo.
    status = wiping_demo.main(['--cases', 'b', '--feedback', 'ft_sensor', '--strokes', '1',
                               '--output', str(tmp_path)])
    out = capfd.readouterr().out
    assert status == 0
    assert (tmp_path / 'contact_force_case_b_ft_sensor.png').stat().st_size > 10000
    row = next(line for line in out.splitlines() if line.startswith('B '))
    fields = row.split()
    assert fields[1:4] == ['ft_sensor', 'admittance', 'done']
    rms_percent, min_force, lost = float(fields[6]), float(fields[7]), int(fields[8])
    assert lost == 0 and min_force > 1.5
    assert rms_percent < 3.0  # 8.96 % with the type-2 gains before 2026-12-15


def test_the_free_motion_calibration_writes_a_file_the_estimator_loads(tmp_path) -> None:
    from ssarm_force_estimator.estimation.calibration_file import read_calibration_file

    path = wiping_demo.calibrate_estimator([wiping_demo.case_file('a')], [],
                                           tmp_path / 'calibration_a.yaml', duration=4.0)
    params = read_calibration_file(path)
    assert len(params['calibration_theta']) > 0
    assert params['calibration_joints'] == ['joint_1', 'joint_2', 'joint_3', 'joint_4']
    assert build_parser().parse_args(['--cases', '--calibrate']).calibrate
