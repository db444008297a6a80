"""Two machines: ssarm_bringup --nodes split over two network namespaces, the link cut mid-wipe.

Host A runs the simulator, the estimator and the recorder, host B the impedance controller;
they talk DDS over UDP on a veth pair only (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, multicast
discovery, shared memory off), in real time, the estimate (then the F/T sensor) closing the
loop. Mid-wipe the link goes down for 0.5 s: no node dies, the true contact force stays below
3 x F_d and the task completes. Needs root (network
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
CUT_AFTER = 1.0       # s of wall time into the wipe (one stroke: 4.2 s of sim time)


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

    def wait_for(self, text: str, timeout: float, other: Host | None = None) -> None:
        """Wait for a line containing text (AssertionError with both hosts' output if not)."""
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines):
            both = self.output() + ('' if other is None else
                                    '\n--- the other host:\n' + other.output())
            assert self.process.poll() is None, both
            assert time.monotonic() < deadline, f'no {text!r} within {timeout} s:\n' + both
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


@pytest.mark.parametrize('feedback', ['estimated', 'ft_sensor'])
def test_split_over_two_hosts_survives_a_link_outage_mid_wipe(two_hosts, tmp_path: Path,
                                                               feedback: str) -> None:
    from ssarm_force_estimator.cdr import decode_stamp, decode_wrenches
    from ssarm_force_estimator.tools.evaluate import Progress, read_bag

    (a, dev_a), (b, _) = two_hosts
    bag = tmp_path / 'host_a'
    started = time.monotonic()
    # The estimate closes the loop (the product's point), then the F/T sensor. In real time
    # over a link the controller misses JointStates (best effort; a starved controller drops
    # stale ones), so its step is 2 ms, 10 ms, ...: the admittance sub-steps (README, "Two
    # machines"). The estimator runs on host A with either feedback, and is recorded.
    common = ('--feedback', feedback, '--real-time-factor', '1', '--until-done')
    one_stroke = tmp_path / 'one_stroke.yaml'   # the cut comes 1 s into it: still mid-wipe
    one_stroke.write_text('ssarm_impedance:\n  ros__parameters:\n    wipe:\n      strokes: 1\n')
    host_b = Host(b, '--nodes', 'impedance', '--impedance-params-file', str(one_stroke),
                  *common)
    host_a = Host(a, '--nodes', 'sim,estimator', '--record', str(bag), *common)
    try:
        # The controller's own line: ssarm_bringup's 'task phase wipe' (from ~/state) came up
        # to 20 s late on a loaded machine, and the cut then missed the wipe.
        host_b.wait_for('phase contact -> wipe', timeout=90, other=host_a)
        time.sleep(CUT_AFTER)
        ip('-n', a, 'link', 'set', dev_a, 'down')
        cut, cut_wall = time.monotonic(), time.time_ns()   # the bag's times: system clock
        time.sleep(OUTAGE)
        ip('-n', a, 'link', 'set', dev_a, 'up')
        outage, up_wall = time.monotonic() - cut, time.time_ns()
        try:   # host A's recorder may take its 30 s grace to write what it is owed
            code_b = host_b.finish(timeout=90)
            code_a = host_a.finish(timeout=60)
        except subprocess.TimeoutExpired as timeout:
            pytest.fail(f'{timeout}\n--- host A:\n{host_a.output()}\n--- host B:\n'
                        f'{host_b.output()}')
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
    estimates: list[bytes] = []
    extra = {'/joint_commands': ('sensor_msgs/msg/JointState', True, commands),
             '/estimated_wrench': ('geometry_msgs/msg/WrenchStamped', True, estimates)}
    states, received, truth_raws = read_bag(bag, '/joint_states', '/ft_sensor/wrench',
                                            Progress(False), extra)
    truth = decode_wrenches(truth_raws)
    estimate = decode_wrenches(estimates)
    assert np.all(np.isfinite(estimate.wrench))
    row = {int(stamp): i for i, stamp in enumerate(truth.stamps)}
    matched = [(i, row[int(stamp)]) for i, stamp in enumerate(estimate.stamps)
               if int(stamp) in row]
    error = np.linalg.norm(estimate.wrench[[i for i, _ in matched], :3]
                           - truth.wrench[[k for _, k in matched], :3], axis=1)
    t = (truth.stamps - truth.stamps[0]) * 1e-9
    force = np.linalg.norm(truth.wrench[:, :3], axis=1)
    # The cut in sim time: the last JointState host A recorded before it (the recorder is on
    # host A: the link does not stop it). Around it the commands from host B stop for about
    # 0.5 s (on a loaded machine other gaps can be longer: only this one is looked at).
    start = truth.stamps[0] * 1e-9

    def sim_time(wall_ns: int) -> float:
        """Sim time of the last JointState host A recorded before this system time."""
        sec, nanosec = decode_stamp(states[max(int(np.searchsorted(received, wall_ns)) - 1, 0)])
        return sec + 1e-9 * nanosec - start

    # On a loaded machine the simulator runs slower than the wall clock (or catches up): the
    # outage in sim time is what it stepped while the link was down.
    cut_at = sim_time(cut_wall)
    down = sim_time(up_wall) - cut_at
    assert down > 0.2 * OUTAGE, down
    sent = np.sort([sec + 1e-9 * nanosec for sec, nanosec in map(decode_stamp, commands)])
    sent -= start
    near = sent[(sent >= cut_at - 0.2) & (sent <= cut_at + 3.0)]
    assert near.size >= 2, f'no commands around the cut at {cut_at:.3f} s'
    gap = int(np.argmax(np.diff(near)))
    silence = near[gap + 1] - near[gap]
    # (The recorder's receive times lag the simulator by a varying amount under load, and a
    # simulator that was behind catches up while the link is down: `down` is approximate.)
    assert silence >= 0.5 * min(OUTAGE, down), (silence, down)
    before_cut = force[(t >= cut_at - 0.1) & (t <= cut_at)]
    peak = int(np.argmax(force))
    holds = out_b.count('-> hold (watchdog)')
    report = (f'two hosts: done in {elapsed:.1f} s wall ({t[-1]:.1f} s of sim time), link down '
              f'{outage:.2f} s wall ({down:.3f} s of sim time) at {cut_at:.3f} s, no command '
              f'from host B for '
              f'{silence:.3f} s from {near[gap]:.3f} s; max true force {force[peak]:.3f} N at '
              f'{t[peak]:.3f} s (within '
              f'1 s after the cut: {force[(t >= cut_at) & (t <= cut_at + 1.0)].max():.3f} N); '
              f'{holds} watchdog holds; truth samples {len(t)}, largest gap '
              f'{np.diff(t).max():.3f} s; {feedback} feedback, estimate error max '
              f'{error.max():.3f} N over {len(error)} samples (p99 '
              f'{np.percentile(error, 99):.3f} N)')
    print(report)
    for line in (out_a + out_b).splitlines():   # what the nodes warned about, for a failure
        if 'WARN' in line or 'ERROR' in line:
            print(line)
    assert force.max() < 3.0 * DESIRED_FORCE, report
    # The cut came mid-wipe, with the tool on the table (else the test proved nothing).
    assert before_cut.size and before_cut.min() > 0.25 * DESIRED_FORCE, report
