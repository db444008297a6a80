"""Tests of the shared node runtime: signals end every executor's spin, arguments are checked."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import pytest

from ssarm_force_estimator.node_runtime import make_executor, run_node


@pytest.mark.parametrize('executor', ['single', 'events'])
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_the_node_cleanly(executor: str, sig: signal.Signals) -> None:
    # rclpy 7.1's EventsExecutor.spin() ignores both signals; spin_until_shutdown must not.
    proc = subprocess.Popen([sys.executable, '-m', 'ssarm_force_estimator.estimator_node',
                             '--executor', executor, '--ros-args', '-p',
                             'robot_description_timeout:=0.0'], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 20.0
        line = b''
        while b'estimator on' not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
        assert b'estimator on' in line
        proc.send_signal(sig)
        code = proc.wait(timeout=10.0)
        assert code == 0, proc.stdout.read().decode()[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_unknown_arguments_and_executors_are_refused(capsys) -> None:
    assert run_node(object, 'x', ['x', '--bogus']) == 2
    assert 'unknown arguments' in capsys.readouterr().err
    with pytest.raises(ValueError, match='unknown executor'):
        make_executor('threads')


class _Process:
    """One console script as a subprocess, its output (stdout and stderr) collected by a thread."""

    def __init__(self, module: str, args: list[str], env: dict[str, str]) -> None:
        self.name = module
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, '-m', module, *args], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return ''.join(self.lines)

    def wait_for(self, marker: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while marker not in self.output and self.proc.poll() is None \
                and time.monotonic() < end:
            time.sleep(0.05)
        assert marker in self.output, f'{self.name}: no {marker!r} in\n{self.output[-3000:]}'

    def terminate(self) -> None:
        """Send SIGTERM (the process must still be running)."""
        assert self.proc.poll() is None, f'{self.name} died early:\n{self.output[-3000:]}'
        self.proc.send_signal(signal.SIGTERM)

    def terminate_cleanly(self, timeout: float = 15.0, send: bool = True) -> None:
        """SIGTERM: status 0, and neither a FATAL log nor a traceback in the output."""
        if send:
            self.terminate()
        try:
            code = self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5.0)
        out = self.output
        assert code == 0, f'{self.name} exited with {code}:\n{out[-3000:]}'
        for bad in ('FATAL', 'Traceback', 'context is invalid'):
            assert bad not in out, f'{self.name} printed {bad!r} on SIGTERM:\n{out[-3000:]}'

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _env(domain_offset: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ('LD_LIBRARY_PATH', '_ROS_WHEELS_BOOTSTRAP_COMPLETE')}
    env['ROS_DOMAIN_ID'] = str((int(os.environ['ROS_DOMAIN_ID']) + domain_offset) % 230)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def test_sigterm_under_traffic_every_node_and_tool_exits_cleanly(tmp_path: Path) -> None:
    # The graph at real time (the simulator publishing at 1 kHz, the estimator and the
    # impedance controller answering, the recorder writing), then a replay of that bag: each
    # is sent SIGTERM while its callbacks run. Before the fix, rclpy's asynchronous context
    # shutdown made a callback's publish fail: FATAL and a traceback from the EventsExecutor.
    env = _env(1)
    bag = tmp_path / 'bag'
    procs: list[_Process] = []
    try:
        sim = _Process('ssarm_sim.node', [], env)
        procs.append(sim)
        estimator = _Process('ssarm_force_estimator.estimator_node', [], env)
        impedance = _Process('ssarm_impedance.node', [], env)
        record = _Process('ssarm_force_estimator.tools.record', ['-o', str(bag)], env)
        procs += [estimator, impedance, record]
        sim.wait_for('simulating scenario')
        estimator.wait_for('estimator on')
        impedance.wait_for('feedback=')
        record.wait_for('recording to')
        time.sleep(1.5)                     # under traffic: every callback busy
        record.terminate()                  # it takes what still arrives, until a pause
        for proc in (estimator, impedance):
            proc.terminate_cleanly()
        sim.terminate_cleanly()             # its timer publishing at real time
        record.terminate_cleanly(timeout=40.0, send=False)
        assert 'wrote 0 messages' not in record.output
        replay = _Process('ssarm_force_estimator.tools.replay', ['--loop', str(bag)], env)
        procs.append(replay)
        time.sleep(3.0)                     # import, open, publish for a while
        replay.terminate_cleanly()
    finally:
        for proc in procs:
            proc.kill()


def test_sigterm_ends_bringup_and_its_nodes_cleanly() -> None:
    # ssarm_bringup stops its children (SIGINT first) and must itself exit 0 on SIGTERM; their
    # output goes through its stdout, so no FATAL/traceback of theirs may show either.
    proc = _Process('ssarm_graph.bringup', ['--real-time-factor', '1'], _env(2))
    try:
        proc.wait_for('estimator on', timeout=60.0)
        time.sleep(1.5)
        proc.terminate_cleanly()
    finally:
        proc.kill()
