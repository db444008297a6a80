"""Tests of the shared node runtime: signals end every executor's spin, arguments are checked."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from ssarm_force_estimator.node_runtime import make_executor, run_node


@pytest.mark.parametrize('executor', ['single', 'events'])
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_the_node_cleanly(executor: str, sig: signal.Signals) -> None:
    # rclpy 7.1's EventsExecutor.spin() ignores both signals; spin_until_shutdown must not.
    proc = subprocess.Popen([sys.executable, '-m', 'ssarm_force_estimator.estimator_node',
                             '--executor', executor], stdout=subprocess.PIPE,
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
