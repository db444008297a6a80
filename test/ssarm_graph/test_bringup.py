"""ssarm_bringup: in-process run, children stopped by PID, a dead child, params files."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from ssarm_graph import bringup

ROOT = Path(__file__).resolve().parents[2]


def children_of(pid: int) -> list[int]:
    """Return the PIDs whose parent is pid (from /proc)."""
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / 'stat').read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f'/proc/{pid}/stat')
    return stat.exists() and stat.read_text().rsplit(')', 1)[1].split()[0] != 'Z'


def launch(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=f'{ROOT}{os.pathsep}{os.environ.get("PYTHONPATH", "")}')
    return subprocess.Popen([sys.executable, '-m', 'ssarm_graph.bringup', *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def wait_for_children(process: subprocess.Popen, count: int, timeout: float = 40.0) -> list[int]:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        pids = children_of(process.pid)
        if len(pids) >= count:
            return pids
        assert process.poll() is None, process.stdout.read()
        time.sleep(0.2)
    pytest.fail('the children did not start')


def test_the_command_lines_carry_the_config_files_and_overrides() -> None:
    specs = bringup.graph('none', gui=True)
    assert [s.name for s in specs] == ['ssarm_estimator', 'ssarm_impedance', 'ssarm_sim']
    sim = specs[-1].ros_args()
    assert sim[:2] == ['--ros-args', '--params-file'] and sim[2].endswith('config/sim.yaml')
    for override in ('lockstep:=true', 'scenario:=wiping', 'gui:=true'):
        assert override in sim
    assert 'feedback:=none' in specs[1].ros_args()


def test_in_process_overrides_keep_string_lists_and_make_numbers_doubles() -> None:
    assert bringup.parameter_value(['fz']) == ['fz']
    assert bringup.parameter_value([1, 2.5]) == [1.0, 2.5]
    assert all(isinstance(x, float) for x in bringup.parameter_value([1, 2]))
    assert bringup.parameter_value(3) == 3


def test_an_in_process_estimator_takes_a_string_list_override(ros_context) -> None:
    config = bringup.config_dir() / 'estimator.yaml'
    specs = [bringup.NodeSpec('ssarm_estimator', [config], {'components': ['fz']})]
    nodes = bringup.make_nodes(specs, ros_context)
    try:
        assert list(nodes[0].get_parameter('components').value) == ['fz']
    finally:
        for node in nodes:
            node.destroy_node()


def test_params_files_come_after_the_config_files_in_their_order() -> None:
    case_b, mine = ROOT / 'config' / 'case_b.yaml', Path('/tmp/mine.yaml')
    specs = {s.name: s for s in bringup.graph(extra_params_files={
        'ssarm_sim': [case_b, mine], 'ssarm_estimator': [mine]})}
    files = [a for a in specs['ssarm_sim'].ros_args() if a.endswith('.yaml')]
    assert files == [str(ROOT / 'config' / 'sim.yaml'), str(case_b), str(mine)]
    files = [a for a in specs['ssarm_estimator'].ros_args() if a.endswith('.yaml')]
    assert files == [str(ROOT / 'config' / 'estimator.yaml'), str(mine)]
    assert [a for a in specs['ssarm_impedance'].ros_args() if a.endswith('.yaml')] == [
        str(ROOT / 'config' / 'impedance.yaml')]


@pytest.mark.parametrize('flag', ['--sim-params-file', '--estimator-params-file',
                                  '--impedance-params-file'])
def test_a_missing_or_unreadable_params_file_is_one_line_and_exit_2(
        flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = tmp_path / 'broken.yaml'
    broken.write_text('a: [\n')
    wrong = tmp_path / 'other_node.yaml'
    wrong.write_text('some_node:\n  ros__parameters:\n    x: 1\n')
    for path in (tmp_path / 'missing.yaml', broken, wrong, tmp_path):
        assert bringup.main([flag, str(path)]) == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and err.startswith('ssarm_bringup: ') and str(path) in err
        assert 'Traceback' not in err


def test_a_params_file_reaches_its_node(tmp_path: Path,
                                        capfd: pytest.CaptureFixture[str]) -> None:
    """An out-of-range dt in a --sim-params-file is what the simulator node rejects."""
    bad = tmp_path / 'bad_dt.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    dt: 0.5\n')
    assert bringup.main(['--in-process', '--nodes', 'sim', '--duration', '0.05',
                         '--sim-params-file', str(bad)]) == 2
    assert 'dt out of range' in capfd.readouterr().err


def test_nodes_selects_a_subset_of_the_graph(capsys: pytest.CaptureFixture[str]) -> None:
    assert bringup.parse_nodes(None, record=False) == ['sim', 'estimator', 'impedance']
    assert bringup.parse_nodes(None, record=True) == ['sim', 'estimator', 'impedance', 'record']
    assert bringup.parse_nodes('impedance', record=False) == ['impedance']
    assert bringup.parse_nodes(' estimator,sim ', record=True) == ['sim', 'estimator', 'record']
    for bad in ('', 'sim,planner', ','):
        with pytest.raises(ValueError, match='subset of sim, estimator, impedance, record'):
            bringup.parse_nodes(bad, record=False)
    with pytest.raises(ValueError, match='needs --record'):
        bringup.parse_nodes('sim,record', record=False)
    assert bringup.main(['--nodes', 'sim,planner']) == 2
    assert capsys.readouterr().err.count('\n') == 1


def test_in_process_stops_after_the_sim_duration() -> None:
    started = time.monotonic()
    assert bringup.main(['--in-process', '--feedback', 'ft_sensor', '--duration', '0.3']) == 0
    assert time.monotonic() - started < 60.0


def test_separate_processes_are_stopped_by_pid_on_sigint() -> None:
    process = launch('--feedback', 'none')
    pids = wait_for_children(process, 3)
    time.sleep(2.0)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 0, output
    assert 'SIGINT received' in output
    assert not [pid for pid in pids if alive(pid)]


def test_a_dead_child_stops_the_others_and_fails() -> None:
    process = launch('--feedback', 'none')
    pids = wait_for_children(process, 2)  # estimator and controller; the sim comes after them
    os.kill(pids[0], signal.SIGKILL)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 1, output
    assert 'exited with -9' in output
    assert not [pid for pid in children_of(process.pid) if alive(pid)]
    assert not [pid for pid in pids if alive(pid)]


def bag_stamps(bag: Path) -> dict[str, list[int]]:
    """Return the header stamps (ns) of every stamped topic in a bag, in bag order."""
    from ssarm_force_estimator.cdr import decode_stamp
    from ssarm_force_estimator.tools.bag_io import open_reader

    reader = open_reader(bag)
    stamps: dict[str, list[int]] = {}
    try:
        for connection, _, data in reader.messages():
            if connection.msgtype != 'std_msgs/msg/String':
                sec, nanosec = decode_stamp(bytes(data))
                stamps.setdefault(connection.topic, []).append(sec * 10**9 + nanosec)
    finally:
        reader.close()
    return stamps


def test_a_recording_is_complete_and_its_rerun_is_the_live_estimate(tmp_path: Path) -> None:
    """Nothing is missing from the bag, and its offline re-run is what ran live.

    The simulator starts once the recorder is subscribed; the estimator's tare (5 mm above the
    table, ~2.3 s) is recorded, so ssarm_evaluate with the recorded parameters reproduces it.
    """
    from ssarm_force_estimator.tools.evaluate import evaluate_bag

    bag = tmp_path / 'run'
    process = launch('--feedback', 'estimated', '--duration', '3.0', '--record', str(bag))
    output, _ = process.communicate(timeout=180)
    assert process.returncode == 0, output
    stamps = bag_stamps(bag)
    dt_ns = 1_000_000   # config/sim.yaml
    for topic in ('/joint_states', '/ft_sensor/wrench', '/clock', '/estimated_wrench',
                  '/joint_commands'):
        series = stamps[topic]
        assert series[0] in (0, dt_ns), (topic, series[:3])
        if topic == '/joint_commands':   # the controller stops first; it keeps only 10 samples
            assert series[-1] >= 2900 * dt_ns
            continue
        assert series[-1] >= 3000 * dt_ns, topic
        assert set(map(int, np.diff(series))) == {dt_ns}, topic   # every step, in order
    assert stamps['/ft_sensor/wrench'] == stamps['/joint_states']
    # The estimator's parameters of the run are kept with the bag, for ssarm_evaluate.
    params = yaml.safe_load((bag / bringup.ESTIMATOR_PARAMS).read_text())
    assert params['ssarm_estimator']['ros__parameters']['method'] == yaml.safe_load(
        (ROOT / 'config' / 'estimator.yaml').read_text())['ssarm_estimator'][
        'ros__parameters']['method']
    result = evaluate_bag(bag, estimate_topic='/estimated_wrench').metrics
    assert 'tare' in result['events']
    assert result['params_file'] == str(bag / bringup.ESTIMATOR_PARAMS)
    compared = result['live_vs_offline']
    assert compared['samples'] == len(stamps['/estimated_wrench'])
    assert compared['max_difference_n'] < 1e-9
