"""ssarm_bringup: in-process run for a sim duration, children stopped by PID, a dead child."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from ssarm_graph import bringup

ROOT = Path(__file__).resolve().parents[3]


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
