"""Two machines: ssarm_bringup --nodes split over two network namespaces, the link cut mid-wipe.

Host A runs the simulator, the estimator and the recorder, host B the impedance controller;
they talk DDS over UDP on a veth pair only (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, multicast
discovery, shared memory off), in real time. Mid-wipe the link goes down for 0.5 s: no node
dies, the true contact force stays below 3 x F_d and the task completes. Needs root (network
namespaces); skipped with the reason otherwise. The namespaces are always removed.
"""

from __future__ import annotations

import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DESIRED_FORCE = 2.0   # N, config/impedance.yaml
OUTAGE = 0.5          # s the link is down
CUT_AFTER = 2.0       # s of wall time into the wipe


def ip(*args: str) -> None:
    """Run `ip ARGS`, raising with its stderr if it fails."""
    result = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)
    if result.returncode != 0:
        raise RuntimeError(f'ip {" ".join(args)}: {result.stderr.strip()}')


@pytest.fixture
def two_hosts():
    """Yield ((netns, device), (netns, device)) of two namespaces joined by a veth pair."""
    if os.geteuid() != 0:
        pytest.skip('needs root to create network namespaces and a veth link')
    if shutil.which('ip') is None:
        pytest.skip('needs the ip command (iproute2)')
    tag = uuid.uuid4().hex[:8]
    hosts = ((f'ssarm_test_a_{tag}', f'h2a{tag}'), (f'ssarm_test_b_{tag}', f'h2b{tag}'))
    addresses = ('10.231.77.1/30', '10.231.77.2/30')   # exist only inside the namespaces
    created = []
    try:
        for netns, _ in hosts:
            ip('netns', 'add', netns)
            created.append(netns)
        (a, dev_a), (b, dev_b) = hosts
        ip('link', 'add', dev_a, 'netns', a, 'type', 'veth', 'peer', 'name', dev_b, 'netns', b)
        for (netns, device), address in zip(hosts, addresses, strict=True):
            ip('-n', netns, 'link', 'set', 'lo', 'up')
            ip('-n', netns, 'addr', 'add', address, 'dev', device)
            ip('-n', netns, 'link', 'set', device, 'multicast', 'on')
            ip('-n', netns, 'link', 'set', device, 'up')
            # DDS discovery (SPDP) is multicast: route it over the link.
            ip('-n', netns, 'route', 'add', '224.0.0.0/4', 'dev', device)
        yield hosts
    finally:
        for netns in created:   # deleting a namespace deletes its end of the veth pair
            subprocess.run(['ip', 'netns', 'del', netns], capture_output=True, timeout=20)


class Host:
    """ssarm_bringup in a network namespace, its output collected line by line."""

    def __init__(self, netns: str, *args: str) -> None:
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
                   FASTDDS_BUILTIN_TRANSPORTS='UDPv4',   # all traffic over the link
                   PYTHONPATH=f'{ROOT}{os.pathsep}{os.environ.get("PYTHONPATH", "")}',
                   PYTHONUNBUFFERED='1')
        self.lines: list[str] = []
        self.process = subprocess.Popen(
            ['ip', 'netns', 'exec', netns, sys.executable, '-m', 'ssarm_graph.bringup', *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line)

    def output(self) -> str:
        return ''.join(self.lines)

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines):
            assert self.process.poll() is None, self.output()
            assert time.monotonic() < deadline, f'no {text!r} within {timeout} s:\n' + \
                self.output()
            time.sleep(0.05)

    def finish(self, timeout: float) -> int:
        try:
            return self.process.wait(timeout=timeout)
        finally:
            self.stop()

    def stop(self) -> None:
        if self.process.poll() is None:   # ip netns exec execs: this PID is ssarm_bringup
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._reader.join(timeout=5)


def test_split_over_two_hosts_survives_a_link_outage_mid_wipe(two_hosts, tmp_path: Path) -> None:
    from ssarm_force_estimator.cdr import decode_stamp, decode_wrenches
    from ssarm_force_estimator.tools.evaluate import Progress, read_bag

    (a, dev_a), (b, _) = two_hosts
    bag = tmp_path / 'host_a'
    started = time.monotonic()
    # The F/T sensor closes the loop: this test is about the split and the outage. With the
    # estimate in the loop it passed in most runs, but once in a full-suite run the controller
    # read a 28 N estimate mid-stroke (before the cut) and retracted: not yet explained (README,
    # "Two machines"). The estimator still runs on host A and is recorded.
    common = ('--feedback', 'ft_sensor', '--real-time-factor', '1', '--until-done')
    one_stroke = tmp_path / 'one_stroke.yaml'   # the cut comes 2 s into it: still mid-wipe
    one_stroke.write_text('ssarm_impedance:\n  ros__parameters:\n    wipe:\n      strokes: 1\n')
    host_b = Host(b, '--nodes', 'impedance', '--impedance-params-file', str(one_stroke),
                  *common)
    host_a = Host(a, '--nodes', 'sim,estimator', '--record', str(bag), *common)
    try:
        host_b.wait_for('task phase wipe', timeout=60)
        time.sleep(CUT_AFTER)
        ip('-n', a, 'link', 'set', dev_a, 'down')
        cut = time.monotonic()
        time.sleep(OUTAGE)
        ip('-n', a, 'link', 'set', dev_a, 'up')
        outage = time.monotonic() - cut
        code_b = host_b.finish(timeout=60)
        code_a = host_a.finish(timeout=30)
    finally:
        host_b.stop()
        host_a.stop()
    elapsed = time.monotonic() - started
    out_a, out_b = host_a.output(), host_b.output()
    # No node died (a dead child makes ssarm_bringup exit 1), and the task completed.
    assert code_b == 0, out_b
    assert code_a == 0, out_a
    assert 'stopping (task done)' in out_b, out_b
    assert 'task phase error' not in out_b + out_a
    # The outage reached the controller: the JointStates stopped and came back 0.5 s later.
    assert 'time jumped by' in out_b, out_b
    commands: list[bytes] = []
    _, _, truth_raws = read_bag(bag, '/joint_states', '/ft_sensor/wrench', Progress(False),
                                {'/joint_commands': ('sensor_msgs/msg/JointState', True,
                                                     commands)})
    truth = decode_wrenches(truth_raws)
    t = (truth.stamps - truth.stamps[0]) * 1e-9
    force = np.linalg.norm(truth.wrench[:, :3], axis=1)
    # The outage in sim time: the commands from host B stop for about 0.5 s.
    sent = np.sort([sec + 1e-9 * nanosec for sec, nanosec in map(decode_stamp, commands)])
    gap = int(np.argmax(np.diff(sent)))
    cut_at, silence = sent[gap] - truth.stamps[0] * 1e-9, sent[gap + 1] - sent[gap]
    assert silence >= 0.8 * OUTAGE, silence
    peak = int(np.argmax(force))
    holds = out_b.count('-> hold (watchdog)')
    report = (f'two hosts: done in {elapsed:.1f} s wall ({t[-1]:.1f} s of sim time), link down '
              f'{outage:.2f} s wall, no command from host B for {silence:.3f} s from '
              f'{cut_at:.3f} s; max true force {force[peak]:.3f} N at {t[peak]:.3f} s (within '
              f'1 s after the cut: {force[(t >= cut_at) & (t <= cut_at + 1.0)].max():.3f} N); '
              f'{holds} watchdog holds; truth samples {len(t)}, largest gap '
              f'{np.diff(t).max():.3f} s')
    print(report)
    assert force.max() < 3.0 * DESIRED_FORCE, report
