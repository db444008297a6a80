"""Write simulator runs straight into rosbag2 bags (the topics ssarm_sim would publish)."""

from __future__ import annotations

from pathlib import Path
import sys
from typing import Any

import numpy as np

from ssarm_force_estimator.cdr import encode_wrenches
from ssarm_force_estimator.tools.bag_io import STORAGES, prepare_output, typestore


def encode_joint_states(stamps_ns: np.ndarray, names: tuple[str, ...], q: np.ndarray,
                        qd: np.ndarray, effort: np.ndarray) -> list[bytes]:
    """Serialise JointState messages (CDR) with rosbags, one per row."""
    store = typestore()
    types = store.types
    state = types['sensor_msgs/msg/JointState']
    header = types['std_msgs/msg/Header']
    stamp = types['builtin_interfaces/msg/Time']
    out = []
    for k, t in enumerate(np.asarray(stamps_ns, dtype=np.int64)):
        sec, nsec = divmod(int(t), 1_000_000_000)
        msg = state(header=header(stamp=stamp(sec=sec, nanosec=nsec), frame_id=''),
                    name=list(names), position=np.ascontiguousarray(q[k], dtype=np.float64),
                    velocity=np.ascontiguousarray(qd[k], dtype=np.float64),
                    effort=np.ascontiguousarray(effort[k], dtype=np.float64))
        out.append(bytes(store.serialize_cdr(msg, 'sensor_msgs/msg/JointState')))
    return out


def write_bag(path: Path, stamps_ns: np.ndarray, names: tuple[str, ...], q: np.ndarray,
              qd: np.ndarray, effort: np.ndarray, wrench: np.ndarray, *,
              frame_id: str = 'base_link', storage: str = 'mcap', force: bool = False,
              joint_topic: str = '/joint_states', truth_topic: str = '/ft_sensor/wrench'
              ) -> int:
    """Write JointStates and ground-truth wrenches with equal header and bag stamps."""
    from rosbags.rosbag2 import Writer

    prepare_output(path, force)
    joints = encode_joint_states(stamps_ns, names, q, qd, effort)
    truth = encode_wrenches(stamps_ns, wrench, frame_id)
    store = typestore()
    with Writer(path, version=9, storage_plugin=STORAGES[storage]) as writer:
        js = writer.add_connection(joint_topic, 'sensor_msgs/msg/JointState', typestore=store)
        ft = writer.add_connection(truth_topic, 'geometry_msgs/msg/WrenchStamped',
                                   typestore=store)
        for t, a, b in zip(stamps_ns, joints, truth, strict=True):
            writer.write(js, int(t), a)
            writer.write(ft, int(t), b)
    return len(joints)


def simulate(config: Any, duration: float, progress: bool = False) -> dict[str, np.ndarray]:
    """Run the simulator core for `duration` s; return stamps (ns) and the sensor/truth arrays."""
    from ssarm_sim.simulator import Simulator

    steps = round(duration / config.dt)
    out: dict[str, list] = {k: [] for k in ('t', 'q', 'qd', 'effort', 'wrench', 'in_contact')}
    with Simulator(config) as sim:
        names = sim.joint_names
        for k in range(steps):
            s = sim.step()
            out['t'].append(s.t)
            out['q'].append(s.q)
            out['qd'].append(s.qd)
            out['effort'].append(s.effort)
            out['wrench'].append(s.wrench)
            out['in_contact'].append(s.in_contact)
            if progress and k % 2000 == 0:
                print(f'\rsimulating {100 * k / steps:5.1f} %', end='', file=sys.stderr,
                      flush=True)
    if progress:
        print(file=sys.stderr)
    arrays = {k: np.asarray(v) for k, v in out.items()}
    arrays['stamps_ns'] = np.round(arrays['t'] * 1e9).astype(np.int64)
    arrays['names'] = np.asarray(names)
    return arrays
