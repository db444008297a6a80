"""Tests of ssarm_evaluate: metrics on bags with known ground truth, outputs, every error case."""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import default_urdf_path
from ssarm_force_estimator.tools import evaluate
from ssarm_force_estimator.tools.bag_io import open_reader, typestore
from ssarm_graph.sim_bag import simulate, write_bag

REPO = Path(__file__).resolve().parents[3]
NAMES = ('joint_1', 'joint_2', 'joint_3', 'joint_4')


def model_data(duration: float = 2.0, dt: float = 0.001) -> dict[str, np.ndarray]:
    """Samples of the nominal model itself: effort = RNEA(q, qd, qdd) - J^T F, F known."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    t = np.arange(round(duration / dt)) * dt
    w = np.array([1.1, 0.7, 1.3, 0.9])
    amp = np.array([0.4, 0.3, 0.4, 0.5])
    center = np.array([0.0, 0.3, -1.0, -0.8])
    q = center + amp * np.sin(w * t[:, None])
    qd = amp * w * np.cos(w * t[:, None])
    qdd = -amp * w**2 * np.sin(w * t[:, None])
    force = np.zeros((len(t), 6))
    on = np.clip((t - 0.5) / 0.2, 0.0, 1.0)  # zero during the start-up tare, then a ramp
    force[:, 0] = 3.0 * on * np.sin(2.0 * t)
    force[:, 2] = -5.0 * on
    jac = model.jacobian(q)
    effort = model.rnea(q, qd, qdd) - np.einsum('kij,ki->kj', jac, force)
    stamps_ns = 1_700_000_000_000_000_000 + np.arange(len(t), dtype=np.int64) * 1_000_000
    return {'stamps_ns': stamps_ns, 'q': q, 'qd': qd, 'effort': effort, 'wrench': force,
            'names': np.asarray(NAMES)}


def seconds(stamps_ns: np.ndarray) -> np.ndarray:
    """Header stamps in seconds as the estimator node computes them: sec + nanosec * 1e-9."""
    sec, nanosec = np.divmod(stamps_ns, 1_000_000_000)
    return sec + nanosec * 1e-9


def write(path: Path, data: dict[str, np.ndarray], **kwargs) -> Path:
    write_bag(path, data['stamps_ns'], tuple(data['names']), data['q'], data['qd'],
              data['effort'], data['wrench'], **kwargs)
    return path


def expected_metrics(data: dict[str, np.ndarray], method: str | None = None,
                     skip: float = 0.3):
    """The metrics recomputed here from the estimator API, without the bag or the tool."""
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    config = EstimatorConfig() if method is None else EstimatorConfig(method=method)
    estimator = make_estimator(model, config)
    stamps = seconds(data['stamps_ns'])
    estimate = estimator.update_batch(stamps, data['q'], data['qd'], data['effort'])
    keep = (data['stamps_ns'] - data['stamps_ns'][0]) * 1e-9 >= skip
    error = estimate[keep, :3] - data['wrench'][keep, :3]
    rmse = np.sqrt(np.mean(np.sum(error**2, axis=1)))
    peak = np.max(np.linalg.norm(data['wrench'][keep, :3], axis=1))
    return estimate, {'samples': int(keep.sum()), 'rmse_n': rmse,
                      'percentage_error': 100 * rmse / peak,
                      'per_axis_rmse_n': np.sqrt(np.mean(error**2, axis=0)),
                      'max_error_n': np.max(np.linalg.norm(error, axis=1))}


def run_json(capsys, *args: str) -> dict:
    assert evaluate.main([*args, '--json', '--quiet']) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def check(result: dict, expected: dict) -> None:
    assert result['samples'] == expected['samples']
    for key in ('rmse_n', 'percentage_error', 'max_error_n'):
        assert result[key] == pytest.approx(expected[key], rel=1e-9, abs=1e-12)
    axes = [result['per_axis_rmse_n'][a] for a in 'xyz']
    np.testing.assert_allclose(axes, expected['per_axis_rmse_n'], rtol=1e-9, atol=1e-12)


def test_metrics_on_a_model_bag(tmp_path, capsys):
    """On noise-free data of the nominal model the estimate is accurate and the metrics exact."""
    data = model_data()
    bag = write(tmp_path / 'model_bag', data)
    result = run_json(capsys, str(bag))
    _, expected = expected_metrics(data)
    check(result, expected)
    assert result['method'] == EstimatorConfig().method  # the node's default
    assert result['joint_state_samples'] == len(data['stamps_ns'])
    # The physics: no disturbance, exact model -> a few percent at most.
    assert result['percentage_error'] < 5.0
    assert result['rmse_n'] ** 2 == pytest.approx(
        sum(v**2 for v in result['per_axis_rmse_n'].values()), rel=1e-9)


def test_known_error_is_measured_exactly(tmp_path, capsys):
    """Truth = estimate + a known offset gives that offset as RMSE, per axis and as max."""
    data = model_data(duration=1.0)
    estimate, _ = expected_metrics(data)
    shifted = dict(data)
    shifted['wrench'] = estimate.copy()
    shifted['wrench'][:, 1] += 0.25  # estimate - truth = -0.25 N on y, nothing elsewhere
    shifted['wrench'][:, 2] += 3.0 * np.sign(np.sin(np.arange(len(estimate))))  # |F| varies
    bag = write(tmp_path / 'shifted', shifted)
    result = run_json(capsys, str(bag), '--skip', '0.5')
    keep = np.arange(len(estimate)) >= 500
    assert result['samples'] == int(keep.sum())
    assert result['per_axis_rmse_n']['x'] == pytest.approx(0.0, abs=1e-12)
    assert result['per_axis_rmse_n']['y'] == pytest.approx(0.25, rel=1e-9)
    assert result['per_axis_rmse_n']['z'] == pytest.approx(3.0, rel=1e-9)
    assert result['rmse_n'] == pytest.approx(np.hypot(0.25, 3.0), rel=1e-9)
    assert result['max_error_n'] == pytest.approx(np.hypot(0.25, 3.0), rel=1e-9)
    peak = np.max(np.linalg.norm(shifted['wrench'][keep, :3], axis=1))
    assert result['percentage_error'] == pytest.approx(100 * np.hypot(0.25, 3.0) / peak)


def test_simulator_bag_metrics_plots_and_output(tmp_path, capsys):
    """A case-A simulator bag: metrics as recomputed, plots written, estimates in the copy."""
    from ssarm_sim.simulator import SimConfig

    config = SimConfig.from_yaml(REPO / 'config' / 'sim.yaml', REPO / 'config' / 'case_a.yaml',
                                 overrides={'scenario': 'paper', 'seed': 3})
    data = simulate(config, 1.5)
    bag = write(tmp_path / 'sim_bag', data, storage='sqlite3')
    out_bag = tmp_path / 'with_estimates'
    plots = tmp_path / 'plots'
    result = run_json(capsys, str(bag), '--method', 'momentum_observer', '--plots', str(plots),
                      '--output', str(out_bag))
    estimate, expected = expected_metrics(data, 'momentum_observer')
    check(result, expected)
    assert result['method'] == 'momentum_observer'
    assert result['percentage_error'] < 60.0  # a sanity bound, not the benchmark
    assert sorted(p.name for p in plots.iterdir()) == ['error.png', 'error_histogram.png',
                                                       'force.png']
    reader = open_reader(out_bag)
    try:
        topics = {c.topic: c.msgcount for c in reader.connections}
        assert topics == {'/joint_states': 1500, '/ft_sensor/wrench': 1500,
                          '/estimated_wrench': 1500}
        got = [(t, reader.deserialize(d, c.msgtype)) for c, t, d in reader.messages()
               if c.topic == '/estimated_wrench']
    finally:
        reader.close()
    assert [t for t, _ in got] == list(data['stamps_ns'])
    for (_, msg), stamp, row in zip(got, data['stamps_ns'], estimate, strict=True):
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
        assert msg.header.frame_id == 'base_link'
        assert [msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z] == list(row[:3])


def test_joint_order_and_extra_joints_from_messages(tmp_path, capsys):
    """Message joints in another order plus an extra one map onto the URDF chain by name."""
    data = model_data(duration=1.0)
    order = [2, 0, 3, 1]
    shuffled = dict(data)
    shuffled['names'] = np.asarray([NAMES[i] for i in order] + ['gripper'])
    for key in ('q', 'qd', 'effort'):
        shuffled[key] = np.column_stack([data[key][:, order], np.full(len(data[key]), 7.0)])
    plain = run_json(capsys, str(write(tmp_path / 'plain', data)))
    mixed = run_json(capsys, str(write(tmp_path / 'mixed', shuffled)))
    for key in ('samples', 'rmse_n', 'max_error_n'):
        assert mixed[key] == plain[key]


def foreign_bag(path: Path) -> Path:
    """A bag of a 7-joint arm plus a String topic on the truth topic's name."""
    data = model_data(duration=0.1)
    data['names'] = np.asarray([f'panda_joint{k}' for k in range(1, 5)])
    write(path, data)
    return path


def string_bag(path: Path) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    string = store.types['std_msgs/msg/String']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/joint_states', 'std_msgs/msg/String', typestore=store)
        writer.write(conn, 1, store.serialize_cdr(string(data='x'), 'std_msgs/msg/String'))
    return path


def test_error_cases(tmp_path, capsys):
    """Each problem: one line naming it on stderr, no traceback, the documented exit code."""
    good = write(tmp_path / 'good', model_data(duration=0.5))
    corrupt = tmp_path / 'corrupt'
    corrupt.mkdir()
    (corrupt / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9}')
    truncated = tmp_path / 'truncated'
    truncated.mkdir()
    for f in good.iterdir():
        content = f.read_bytes()
        (truncated / f.name).write_bytes(content if f.suffix == '.yaml'
                                         else content[: len(content) // 2])
    params = tmp_path / 'bad.yaml'
    params.write_text('ssarm_estimator:\n  ros__parameters:\n    r_v: [-1.0]\n')
    in_tool = model_data(duration=0.5)
    tool_bag = write(tmp_path / 'tool_frame', in_tool, frame_id='tool0')
    cases = [
        ([str(tmp_path / 'missing')], 1, 'does not exist'),
        ([str(corrupt)], 1, 'cannot read bag'),
        ([str(truncated)], 1, 'cannot read bag'),
        ([str(good), '--joint-states-topic', '/nope'], 1, 'topic /nope is not in the bag'),
        ([str(good), '--truth-topic', '/nope'], 1, 'topic /nope is not in the bag'),
        ([str(string_bag(tmp_path / 'strings'))], 1,
         'has type std_msgs/msg/String, expected sensor_msgs/msg/JointState'),
        ([str(foreign_bag(tmp_path / 'panda'))], 1, 'lack joint(s) joint_1, joint_2'),
        ([str(tool_bag)], 1, 'in frame tool0, expected the base frame base_link'),
        ([str(good), '--skip', '100'], 1, 'no sample left to score'),
        ([str(good), '--params-file', str(params)], 2, 'r_v must be positive'),
        ([str(good), '--params-file', str(tmp_path / 'none.yaml')], 2, 'cannot read'),
        ([str(good), '--urdf', str(tmp_path / 'none.urdf')], 2, 'does not exist'),
        ([str(good), '--tip-link', 'hand'], 2, "unknown tip link 'hand'"),
        ([str(good), '--skip', '-1'], 2, '--skip must be'),
        ([str(good), '--output', str(good)], 1, 'exists; not overwriting it'),
    ]
    for args, code, text in cases:
        assert evaluate.main([*args, '--quiet']) == code, args
        captured = capsys.readouterr()
        assert text in captured.err, (args, captured.err)
        assert captured.err.count('\n') == 1, (args, captured.err)
        assert 'Traceback' not in captured.err
        assert captured.out == ''


def test_console_error_has_no_traceback(tmp_path):
    """Through the executable too: one line and exit code 1 for a missing bag."""
    result = subprocess.run(
        [sys.executable, '-m', 'ssarm_force_estimator.tools.evaluate', str(tmp_path / 'x')],
        cwd=REPO, capture_output=True, text=True, env=dict(os.environ), timeout=60)
    assert result.returncode == 1
    assert result.stderr.strip() == f'ssarm_evaluate: bag {tmp_path / "x"} does not exist'


def test_decoding_mixed_layouts_matches_rosbags():
    """Messages of several byte layouts decode like rosbags' deserialiser, fast path or not."""
    from ssarm_force_estimator.cdr import decode_joint_states, decode_wrenches
    from ssarm_graph.sim_bag import encode_joint_states

    store = typestore()
    rng = np.random.default_rng(5)
    raws, expected = [], []
    for k in range(60):
        names = NAMES if k % 3 else ('joint_4', 'extra_joint', 'joint_2', 'joint_1', 'joint_3')
        values = rng.normal(size=(3, len(names)))
        raw = encode_joint_states(np.array([k * 1_000_000 + 7]), names, values[:1],
                                  values[1:2], values[2:])[0]
        if k % 7 == 0:  # another frame id: another layout
            msg = store.deserialize_cdr(raw, 'sensor_msgs/msg/JointState')
            msg.header.frame_id = 'some_frame'
            raw = bytes(store.serialize_cdr(msg, 'sensor_msgs/msg/JointState'))
        raws.append(raw)
        msg = store.deserialize_cdr(raw, 'sensor_msgs/msg/JointState')
        order = [list(msg.name).index(n) for n in NAMES]
        expected.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                         msg.position[order], msg.velocity[order], msg.effort[order]))
    states = decode_joint_states(raws, NAMES)
    np.testing.assert_array_equal(states.stamps, [e[0] for e in expected])
    np.testing.assert_array_equal(states.position, [e[1] for e in expected])
    np.testing.assert_array_equal(states.velocity, [e[2] for e in expected])
    np.testing.assert_array_equal(states.effort, [e[3] for e in expected])

    wrench_t = store.types['geometry_msgs/msg/WrenchStamped']
    raws = []
    for k, frame in enumerate(['base_link', 'base_link', '', 'base_link', 'x']):
        raw = _wrench_bytes(k, frame)  # the vectorised encoder, checked by rosbags here
        msg = store.deserialize_cdr(raw, wrench_t.__msgtype__)
        assert (msg.header.frame_id, msg.wrench.force.x, msg.wrench.torque.z) == (frame, k, -k)
        raws.append(raw)
    wrenches = decode_wrenches(raws)
    assert wrenches.frames == {'base_link', '', 'x'}
    np.testing.assert_array_equal(wrenches.wrench[:, 0], np.arange(5.0))
    np.testing.assert_array_equal(wrenches.wrench[:, 5], -np.arange(5.0))
    np.testing.assert_array_equal(wrenches.stamps, np.arange(5) * 10**9)


def _wrench_bytes(k: int, frame: str) -> bytes:
    from ssarm_force_estimator.cdr import encode_wrenches

    wrench = np.zeros((1, 6))
    wrench[0, 0], wrench[0, 5] = k, -k
    return encode_wrenches(np.array([k * 10**9]), wrench, frame)[0]


def test_calibration_bag_learns_the_model_error_first(tmp_path, capsys):
    # The "real" robot has a joint bias and viscous friction the nominal URDF does not know.
    error = np.array([0.0, 0.4, -0.3, 0.1])
    viscous = np.array([0.5, 0.8, 0.6, 0.3])
    loaded, free = model_data(duration=3.0), model_data(duration=6.0)
    free['effort'] = free['effort'] + np.einsum('kij,ki->kj', RobotModel.from_urdf(
        default_urdf_path(), 'base_link', 'tool0').jacobian(free['q']), free['wrench'])
    free['wrench'] = np.zeros_like(free['wrench'])
    for data in (loaded, free):
        data['effort'] = data['effort'] + error + viscous * data['qd']
    bag = write(tmp_path / 'loaded', loaded, force=True)
    free_bag = write(tmp_path / 'free', free, force=True)
    plain = run_json(capsys, str(bag))
    calibrated = run_json(capsys, str(bag), '--calibration-bag', str(free_bag))
    assert calibrated['rmse_n'] < 0.5 * plain['rmse_n']
    # Same numbers as the API: calibrate on the free samples, then estimate.
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    estimator = make_estimator(model, EstimatorConfig())
    estimator.set_calibrating(True)
    estimator.update_batch(seconds(free['stamps_ns']), free['q'], free['qd'], free['effort'])
    estimator.set_calibrating(False)
    estimate = estimator.update_batch(seconds(loaded['stamps_ns']), loaded['q'], loaded['qd'],
                                      loaded['effort'])
    keep = (loaded['stamps_ns'] - loaded['stamps_ns'][0]) * 1e-9 >= 0.3
    rmse = np.sqrt(np.mean(np.sum((estimate[keep, :3] - loaded['wrench'][keep, :3])**2, axis=1)))
    assert calibrated['rmse_n'] == pytest.approx(rmse, rel=1e-9)


def live_bag(path: Path, data: dict[str, np.ndarray], live: np.ndarray,
             events: list[tuple[int, str]]) -> Path:
    """A bag as ssarm_bringup records it: JointStates, truth, the live estimate and events."""
    from rosbags.rosbag2 import Writer

    from ssarm_force_estimator.cdr import encode_wrenches
    from ssarm_graph.sim_bag import encode_joint_states

    store = typestore()
    header = store.types['std_msgs/msg/Header']
    time_type = store.types['builtin_interfaces/msg/Time']
    stamps = data['stamps_ns']
    finite = np.isfinite(live).all(axis=1) | np.isnan(live).all(axis=1)
    with Writer(path, version=9) as writer:
        js = writer.add_connection('/joint_states', 'sensor_msgs/msg/JointState',
                                   typestore=store)
        ft = writer.add_connection('/ft_sensor/wrench', 'geometry_msgs/msg/WrenchStamped',
                                   typestore=store)
        est = writer.add_connection('/estimated_wrench', 'geometry_msgs/msg/WrenchStamped',
                                    typestore=store)
        ev = writer.add_connection('/ssarm_estimator/events', 'std_msgs/msg/Header',
                                   typestore=store)
        joints = encode_joint_states(stamps, tuple(data['names']), data['q'], data['qd'],
                                     data['effort'])
        truth = encode_wrenches(stamps, data['wrench'], 'base_link')
        estimates = encode_wrenches(stamps, live, 'base_link')
        pending = sorted(events)
        for k, t in enumerate(stamps):
            writer.write(js, int(t), joints[k])
            writer.write(ft, int(t), truth[k])
            if finite[k]:
                writer.write(est, int(t) + 1, estimates[k])
            while pending and pending[0][0] == k:
                sec, nanosec = divmod(int(t), 10**9)
                message = header(stamp=time_type(sec=sec, nanosec=nanosec),
                                 frame_id=pending.pop(0)[1])
                writer.write(ev, int(t) + 2, store.serialize_cdr(message, 'std_msgs/msg/Header'))
    return path


def live_run(data: dict[str, np.ndarray], events: list[tuple[int, str]],
             start: int = 0) -> np.ndarray:
    """Return what the estimator node publishes: one `update` a sample.

    Stamps as the node converts them (sec + nanosec 1e-9), each event after the sample it is
    stamped with, nothing before sample `start`.
    """
    model = RobotModel.from_urdf(default_urdf_path(), 'base_link', 'tool0')
    estimator = make_estimator(model, EstimatorConfig())
    live = np.full((len(data['stamps_ns']), 6), np.nan)
    for k, ns in enumerate(data['stamps_ns']):
        if k < start:
            continue
        sec, nanosec = divmod(int(ns), 10**9)
        live[k] = estimator.update(sec + nanosec * 1e-9, data['q'][k], data['qd'][k],
                                   data['effort'][k]).wrench
        for _ in [kind for at, kind in events if at == k and kind == 'tare']:
            estimator.tare()
    return live


def test_the_rerun_applies_the_live_tare_events_and_matches_the_live_estimate(tmp_path, capsys):
    data = model_data(duration=2.0)
    events = [(800, 'tare'), (1500, 'tare')]   # while a force acts: the estimate drops to 0
    live = live_run(data, events)
    bag = live_bag(tmp_path / 'live', data, live, events)
    result = run_json(capsys, str(bag), '--estimate-topic', '/estimated_wrench')
    assert result['events'] == ['tare', 'tare']
    assert result['live_vs_offline']['samples'] == len(data['stamps_ns'])
    assert result['live_vs_offline']['max_difference_n'] < 1e-9
    for key in ('samples', 'rmse_n', 'percentage_error', 'max_error_n'):
        assert result['live'][key] == pytest.approx(result[key], rel=1e-9, abs=1e-12)
    # The tares matter: ignoring them, the re-run is far from what ran live.
    ignored = run_json(capsys, str(bag), '--estimate-topic', '/estimated_wrench',
                       '--events-topic', '')
    assert ignored['events'] == []
    assert ignored['live_vs_offline']['max_difference_n'] > 1.0
    # Both rows in the table.
    assert evaluate.main([str(bag), '--estimate-topic', '/estimated_wrench', '--quiet']) == 0
    out = capsys.readouterr().out
    assert 'offline re-run' in out and 'live (/estimated_wrench)' in out
    assert 'max |difference|' in out


def test_a_late_live_start_leaves_the_first_samples_unscored(tmp_path, capsys):
    """A 'start' event: the live estimator began after that sample (e.g. arm model late)."""
    data = model_data(duration=1.5)
    live = live_run(data, [], start=301)
    bag = live_bag(tmp_path / 'late', data, live, [(300, 'start')])
    result = run_json(capsys, str(bag), '--estimate-topic', '/estimated_wrench', '--skip', '0')
    assert result['not_started_live'] == 301
    assert result['non_finite_estimates'] == 0
    assert result['samples'] == len(data['stamps_ns']) - 301
    assert result['live_vs_offline']['max_difference_n'] < 1e-9


def test_live_only_and_non_finite_estimates_are_said(tmp_path, capsys):
    data = model_data(duration=1.0)
    live = live_run(data, [])
    bag = live_bag(tmp_path / 'live', data, live, [])
    result = run_json(capsys, str(bag), '--estimate-topic', '/estimated_wrench', '--live-only')
    assert result['rerun'] is False and 'live_vs_offline' not in result
    _, expected = expected_metrics(data)
    assert result['rmse_n'] == pytest.approx(expected['rmse_n'], rel=1e-6)
    assert evaluate.main([str(bag), '--live-only', '--quiet']) == 2
    assert '--live-only needs --estimate-topic' in capsys.readouterr().err
    # A live estimate that is NaN throughout: said as such, not as missing ground truth.
    nan_bag = live_bag(tmp_path / 'nan', data, np.full_like(live, np.nan), [])
    reader = open_reader(nan_bag)   # written even though non-finite
    try:
        assert any(c.topic == '/estimated_wrench' for c in reader.connections)
    finally:
        reader.close()
    assert evaluate.main([str(nan_bag), '--estimate-topic', '/estimated_wrench',
                          '--live-only', '--quiet']) == 1
    err = capsys.readouterr().err
    assert 'non-finite live estimates' in err and 'ground truth' in err
    assert f'{len(data["stamps_ns"]) - 300} non-finite' in err


def test_the_estimator_parameters_recorded_with_the_bag_are_used(tmp_path, capsys):
    data = model_data(duration=1.0)
    bag = write(tmp_path / 'run', data)
    (bag / evaluate.RECORDED_PARAMS).write_text(
        'ssarm_estimator:\n  ros__parameters:\n    method: momentum_observer\n')
    result = run_json(capsys, str(bag))
    assert result['method'] == 'momentum_observer'
    assert result['params_file'] == str(bag / evaluate.RECORDED_PARAMS)
    _, expected = expected_metrics(data, method='momentum_observer')
    check(result, expected)
    # An explicit --params-file wins.
    mine = tmp_path / 'mine.yaml'
    mine.write_text('ssarm_estimator:\n  ros__parameters:\n    method: sise\n')
    assert run_json(capsys, str(bag), '--params-file', str(mine))['method'] == 'sise'
