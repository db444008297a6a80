"""Scenarios: start pose, joint trajectory and scripted tool force, built in or read from YAML.

A scenario is plain data (the same mapping for the built-ins and for YAML files):

    name: my_push
    initial_position: [0.0, 0.0, -0.7, -0.9]   # rad, joint_1..joint_4
    table: false                               # the table box of the SimConfig is present
    trajectory:                                # optional; without it the servo holds its setpoint
      type: sines                              # q = q0 + w(t) * amplitude * sin(2 pi f t + phase)
      amplitude: [0.6, 0.3, 0.35, 0.4]         # rad
      frequency: [0.1, 0.13, 0.17, 0.21]       # Hz
      phase: [0, 0, 0, 0]                      # rad (optional)
      ramp_time: 2.0                           # s, w(t) rises smoothly from 0 to 1 (quintic)
    # or: {type: waypoints, times: [...], positions: [[...], ...]} (minimum-jerk between them)
    force:                                     # optional; the force the environment exerts
      period: 20.0                             # optional: the profile repeats with this period
      segments:                                # summed where they overlap; zero elsewhere
        - {start: 0.5, end: 3.0, frame: base, kind: constant, value: [0, 0, -6]}
        - {start: 3.0, end: 5.0, frame: tool, kind: ramp, from: [0, 0, 0], to: [5, 0, 0]}
        - {start: 5.0, end: 8.0, frame: base, kind: sine, amplitude: [5, 0, 5],
           frequency: 0.5, phase: [0, 0, 1.5708], offset: [0, 0, 0]}

Forces are in newtons, `frame: base` is base_link, `frame: tool` is tool0 (rotating with it);
the force acts at the tool0 origin, so it exerts no torque about it.

A segment may act on another link instead, a contact anywhere on the arm (the F/T sensor at
the tool does not see it: /ft_sensor/wrench stays the tool's wrench):

        - {start: 4.0, end: 4.5, link: link_3, point: [0, 0, 0.15], kind: constant,
           value: [0, 5, 0]}                   # 5 N push on the forearm, 15 cm along it

`point` is in the link's frame (default its origin) and `frame: tool` then means that link's
frame (rotating with it); `link: tool0` (the default) is the tool.
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

FRAMES = ('base', 'tool')
TOOL_LINK = 'tool0'
KINDS = ('constant', 'ramp', 'sine')


class ScenarioError(ValueError):
    """A scenario that cannot be read or makes no sense."""


def _vector(data: Mapping[str, Any], key: str, size: int, where: str,
            default: Any = None) -> np.ndarray:
    value = data.get(key, default)
    if value is None:
        raise ScenarioError(f'{where}: missing {key!r}')
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f'{where}: {key!r} must be a list of {size} numbers') from None
    if array.ndim == 0:
        array = np.full(size, float(array))
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ScenarioError(f'{where}: {key!r} must be {size} finite numbers, got {value!r}')
    return array


def _number(data: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = data.get(key, default)
    if value is None:
        raise ScenarioError(f'{where}: missing {key!r}')
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ScenarioError(f'{where}: {key!r} must be a finite number, got {value!r}')
    return float(value)


# --- trajectories ---------------------------------------------------------------------------


def _smoothstep(s: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 on s in [0, 1] with zero slope and curvature at both ends; and derivs."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (s**3 * (10.0 - 15.0 * s + 6.0 * s * s), 30.0 * s * s * (1.0 - s) ** 2,
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s))


class Trajectory:
    """A joint trajectory: `sample(t)` -> (position, velocity, acceleration), each (n,)."""

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the desired joint position, velocity and acceleration at time t."""
        raise NotImplementedError

    def position_velocity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Return the desired joint position and velocity at time t (what the servo needs)."""
        q, qd, _ = self.sample(t)
        return q, qd


class SineTrajectory(Trajectory):
    """q = q0 + w(t) a sin(2 pi f t + phase), with w a quintic ramp from 0 to 1 over ramp_time."""

    def __init__(self, center: np.ndarray, amplitude: np.ndarray, frequency: np.ndarray,
                 phase: np.ndarray, ramp_time: float) -> None:
        self.center = center
        self.amplitude = amplitude
        self.omega = 2.0 * math.pi * frequency
        self.phase = phase
        self.ramp_time = ramp_time

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the desired joint position, velocity and acceleration at time t."""
        if self.ramp_time > 0.0:
            w, dw, ddw = _smoothstep(t / self.ramp_time)
            dw /= self.ramp_time
            ddw /= self.ramp_time**2
        else:
            w, dw, ddw = 1.0, 0.0, 0.0
        arg = self.omega * t + self.phase
        s, c = np.sin(arg), np.cos(arg)
        a, om = self.amplitude, self.omega
        q = self.center + w * a * s
        qd = dw * a * s + w * a * om * c
        qdd = ddw * a * s + 2.0 * dw * a * om * c - w * a * om * om * s
        return q, qd, qdd

    def position_velocity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Return the desired joint position and velocity at time t (what the servo needs)."""
        if t >= self.ramp_time:
            arg = self.omega * t + self.phase
            return (self.center + self.amplitude * np.sin(arg),
                    self.amplitude * self.omega * np.cos(arg))
        q, qd, _ = self.sample(t)
        return q, qd

    def extremes(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the lowest and highest position reached."""
        a = np.abs(self.amplitude)
        return self.center - a, self.center + a


class WaypointTrajectory(Trajectory):
    """Minimum-jerk (quintic) motion through waypoints, at rest at each; holds the last one."""

    def __init__(self, times: np.ndarray, positions: np.ndarray) -> None:
        self.times = times
        self.positions = positions

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the desired joint position, velocity and acceleration at time t."""
        times, positions = self.times, self.positions
        zero = np.zeros(positions.shape[1])
        if t <= times[0]:
            return positions[0].copy(), zero, zero.copy()
        if t >= times[-1]:
            return positions[-1].copy(), zero, zero.copy()
        i = int(np.searchsorted(times, t, side='right')) - 1
        span = times[i + 1] - times[i]
        w, dw, ddw = _smoothstep((t - times[i]) / span)
        delta = positions[i + 1] - positions[i]
        return positions[i] + w * delta, dw / span * delta, ddw / span**2 * delta

    def extremes(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the lowest and highest position reached."""
        return self.positions.min(axis=0), self.positions.max(axis=0)


def parse_trajectory(data: Mapping[str, Any], initial: np.ndarray, where: str) -> Trajectory:
    """Build a trajectory from its mapping (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f'{where}: trajectory must be a mapping')
    n = initial.size
    kind = data.get('type')
    if kind == 'sines':
        frequency = _vector(data, 'frequency', n, where)
        if np.any(frequency < 0.0):
            raise ScenarioError(f'{where}: frequency must be >= 0')
        ramp = _number(data, 'ramp_time', where, 1.0)
        if ramp < 0.0:
            raise ScenarioError(f'{where}: ramp_time must be >= 0')
        return SineTrajectory(initial, _vector(data, 'amplitude', n, where), frequency,
                              _vector(data, 'phase', n, where, 0.0), ramp)
    if kind == 'waypoints':
        times = np.asarray(data.get('times', ()), dtype=float)
        positions = np.asarray(data.get('positions', ()), dtype=float)
        if times.ndim != 1 or times.size < 1 or positions.shape != (times.size, n):
            raise ScenarioError(f'{where}: waypoints need times (k,) and positions (k, {n})')
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(positions))):
            raise ScenarioError(f'{where}: waypoints must be finite')
        if np.any(np.diff(times) <= 0.0) or times[0] < 0.0:
            raise ScenarioError(f'{where}: waypoint times must start >= 0 and increase')
        if times[0] > 0.0:  # start from the initial pose at t = 0
            times = np.concatenate([[0.0], times])
            positions = np.vstack([initial, positions])
        return WaypointTrajectory(times, positions)
    raise ScenarioError(f'{where}: trajectory type must be sines or waypoints, got {kind!r}')


# --- scripted force -------------------------------------------------------------------------


@dataclass(frozen=True)
class ForceSegment:
    """One piece of the scripted force, active on [start, end)."""

    start: float
    end: float
    tool_frame: bool
    kind: str
    a: np.ndarray  # constant: value; ramp: from; sine: offset
    b: np.ndarray  # ramp: to; sine: amplitude
    frequency: float = 0.0
    phase: np.ndarray | None = None
    link: str = TOOL_LINK          # the link it acts on
    point: np.ndarray | None = None   # where, in the link's frame (None: its origin)

    def value(self, t: float) -> np.ndarray:
        """Return the segment's force at time t (inside [start, end))."""
        if self.kind == 'constant':
            return self.a
        if self.kind == 'ramp':
            s = (t - self.start) / (self.end - self.start)
            return self.a + s * (self.b - self.a)
        return self.a + self.b * np.sin(2.0 * math.pi * self.frequency * (t - self.start)
                                        + self.phase)


class ForceProfile:
    """Scripted force on the tool: `at(t)` -> (force in base_link, force in tool0), each (3,)."""

    def __init__(self, segments: list[ForceSegment], period: float | None = None) -> None:
        self.segments = [s for s in segments if s.link == TOOL_LINK]
        self.link_segments = [s for s in segments if s.link != TOOL_LINK]
        self.period = period

    @property
    def links(self) -> tuple[str, ...]:
        """Return the links other than the tool that segments act on."""
        return tuple(dict.fromkeys(s.link for s in self.link_segments))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Return the summed base-frame and tool-frame forces on the tool active at time t."""
        if self.period:
            t = math.fmod(t, self.period)
        base = np.zeros(3)
        tool = np.zeros(3)
        for segment in self.segments:
            if segment.start <= t < segment.end:
                if segment.tool_frame:
                    tool += segment.value(t)
                else:
                    base += segment.value(t)
        return base, tool

    def on_links(self, t: float) -> list[tuple[str, np.ndarray, bool, np.ndarray]]:
        """Return the forces on other links active at t: (link, point, link frame?, force)."""
        if not self.link_segments:
            return []
        if self.period:
            t = math.fmod(t, self.period)
        return [(s.link, s.point if s.point is not None else np.zeros(3), s.tool_frame,
                 s.value(t)) for s in self.link_segments if s.start <= t < s.end]

    @property
    def empty(self) -> bool:
        """True when the profile never applies any force to the tool."""
        return not self.segments


def parse_force(data: Mapping[str, Any] | None, where: str) -> ForceProfile:
    """Build a force profile from its mapping (see the module docstring)."""
    if data is None:
        return ForceProfile([])
    if not isinstance(data, Mapping):
        raise ScenarioError(f'{where}: force must be a mapping with segments')
    period = data.get('period')
    if period is not None:
        period = _number(data, 'period', where)
        if period <= 0.0:
            raise ScenarioError(f'{where}: force period must be > 0')
    segments = []
    for i, item in enumerate(data.get('segments') or ()):
        here = f'{where}: force segment {i}'
        if not isinstance(item, Mapping):
            raise ScenarioError(f'{here} must be a mapping')
        start, end = _number(item, 'start', here), _number(item, 'end', here)
        if not end > start >= 0.0:
            raise ScenarioError(f'{here}: needs 0 <= start < end')
        frame = item.get('frame', 'base')
        if frame not in FRAMES:
            raise ScenarioError(f'{here}: frame must be one of {FRAMES}, got {frame!r}')
        link = item.get('link', TOOL_LINK)
        if not isinstance(link, str) or not link:
            raise ScenarioError(f'{here}: link must be a link name, got {link!r}')
        point = _vector(item, 'point', 3, here, 0.0) if 'point' in item else None
        if point is not None and link == TOOL_LINK:
            raise ScenarioError(f'{here}: point is for a force on another link than the tool '
                                f'(the tool force acts at the {TOOL_LINK} origin)')
        kind = item.get('kind')
        if kind == 'constant':
            segment = ForceSegment(start, end, frame == 'tool', kind,
                                   _vector(item, 'value', 3, here), np.zeros(3))
        elif kind == 'ramp':
            segment = ForceSegment(start, end, frame == 'tool', kind,
                                   _vector(item, 'from', 3, here), _vector(item, 'to', 3, here))
        elif kind == 'sine':
            frequency = _number(item, 'frequency', here)
            if frequency <= 0.0:
                raise ScenarioError(f'{here}: frequency must be > 0')
            segment = ForceSegment(start, end, frame == 'tool', kind,
                                   _vector(item, 'offset', 3, here, 0.0),
                                   _vector(item, 'amplitude', 3, here), frequency,
                                   _vector(item, 'phase', 3, here, 0.0))
        else:
            raise ScenarioError(f'{here}: kind must be one of {KINDS}, got {kind!r}')
        if link != TOOL_LINK:
            segment = dataclasses.replace(segment, link=link, point=point)
        segments.append(segment)
    return ForceProfile(segments, period)


# --- scenarios ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """What the simulated world does: start pose, trajectory (or None), force, table or not."""

    name: str
    initial_position: np.ndarray
    trajectory: Trajectory | None
    force: ForceProfile
    table: bool = False

    def check_limits(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Raise ScenarioError if the start pose or the trajectory leaves the joint limits."""
        lo = hi = self.initial_position
        if self.trajectory is not None:
            lo, hi = self.trajectory.extremes()  # type: ignore[attr-defined]
        if np.any(lo < lower) or np.any(hi > upper):
            raise ScenarioError(f'scenario {self.name!r}: positions {lo}..{hi} leave the joint '
                                f'limits {lower}..{upper}')


def parse_scenario(data: Mapping[str, Any], n: int, where: str = 'scenario') -> Scenario:
    """Build a scenario from its mapping (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f'{where}: a scenario must be a mapping')
    unknown = set(data) - {'name', 'initial_position', 'table', 'trajectory', 'force'}
    if unknown:
        raise ScenarioError(f'{where}: unknown keys {sorted(unknown)}')
    initial = _vector(data, 'initial_position', n, where)
    table = data.get('table', False)
    if not isinstance(table, bool):
        raise ScenarioError(f'{where}: table must be true or false')
    trajectory = data.get('trajectory')
    return Scenario(
        name=str(data.get('name', where)),
        initial_position=initial,
        trajectory=None if trajectory is None else parse_trajectory(trajectory, initial, where),
        force=parse_force(data.get('force'), where),
        table=table,
    )


# Centre pose of the paper-like motion: elbow bent forward, tool ahead of the base at about
# (0.71, 0, 0.49) m; the motion stays away from joint limits and from the stretched-elbow
# singularity (smallest singular value of the 3 x 4 linear Jacobian >= 0.13 m).
PAPER_START = [0.0, 0.0, -0.5, -1.3]

# Smooth joint motion like the paper's Fig. 3: one slow sinusoid per joint, incommensurate
# frequencies (no repeating pattern in 20 s), ramped in over 2 s so that the arm starts at rest.
PAPER_TRAJECTORY = {
    'type': 'sines',
    'amplitude': [0.6, 0.3, 0.35, 0.4],
    'frequency': [0.10, 0.13, 0.17, 0.21],
    'phase': [0.0, 0.0, 0.0, 0.0],
    'ramp_time': 2.0,
}

# Force like the paper's Fig. 4 (peaks near 10 N): zero for 0.5 s, then steps, ramps, sinusoids
# and direction changes, some in base_link, some in tool0; repeats every 20 s.
PAPER_FORCE = {
    'period': 20.0,
    'segments': [
        {'start': 0.5, 'end': 3.0, 'frame': 'base', 'kind': 'constant', 'value': [0.0, 0.0, -6.0]},
        {'start': 3.0, 'end': 5.0, 'frame': 'base', 'kind': 'ramp',
         'from': [0.0, 0.0, -6.0], 'to': [6.0, 4.0, -2.0]},
        {'start': 5.0, 'end': 8.0, 'frame': 'base', 'kind': 'sine', 'offset': [0.0, 0.0, 0.0],
         'amplitude': [6.0, 0.0, 6.0], 'frequency': 0.5, 'phase': [0.0, 0.0, 1.5707963]},
        {'start': 8.0, 'end': 10.0, 'frame': 'tool', 'kind': 'constant',
         'value': [0.0, 0.0, -8.0]},
        {'start': 10.0, 'end': 11.5, 'frame': 'tool', 'kind': 'constant',
         'value': [0.0, 7.0, 0.0]},
        {'start': 11.5, 'end': 13.0, 'frame': 'tool', 'kind': 'constant',
         'value': [0.0, -7.0, 0.0]},
        {'start': 13.0, 'end': 15.5, 'frame': 'tool', 'kind': 'ramp',
         'from': [-8.0, 0.0, 0.0], 'to': [8.0, 0.0, 0.0]},
        {'start': 15.5, 'end': 18.5, 'frame': 'base', 'kind': 'sine', 'offset': [0.0, 0.0, -3.0],
         'amplitude': [0.0, 7.0, 3.0], 'frequency': 1.0, 'phase': [0.0, 0.0, 0.0]},
    ],
}

BUILTIN: dict[str, dict[str, Any]] = {
    'paper': {'name': 'paper', 'initial_position': PAPER_START,
              'trajectory': PAPER_TRAJECTORY, 'force': PAPER_FORCE},
    'free': {'name': 'free', 'initial_position': PAPER_START, 'trajectory': PAPER_TRAJECTORY},
    'static': {
        'name': 'static', 'initial_position': [0.3, 0.2, -0.8, -0.8],
        'force': {'period': 10.0, 'segments': [
            {'start': 0.5, 'end': 2.0, 'frame': 'base', 'kind': 'constant',
             'value': [5.0, 0.0, 0.0]},
            {'start': 2.0, 'end': 3.5, 'frame': 'base', 'kind': 'constant',
             'value': [0.0, 5.0, 0.0]},
            {'start': 3.5, 'end': 5.0, 'frame': 'base', 'kind': 'constant',
             'value': [0.0, 0.0, -8.0]},
            {'start': 5.0, 'end': 7.0, 'frame': 'tool', 'kind': 'ramp',
             'from': [0.0, 0.0, 0.0], 'to': [0.0, 0.0, -10.0]},
            {'start': 7.0, 'end': 9.5, 'frame': 'base', 'kind': 'sine',
             'amplitude': [6.0, 6.0, 0.0], 'frequency': 0.8, 'phase': [0.0, 1.5707963, 0.0]},
        ]},
    },
    # Tool 7 cm above the table top (z = 0), pointing straight down; no trajectory: the arm holds
    # this pose until /joint_commands arrive (the impedance controller drives the wiping).
    'wiping': {'name': 'wiping', 'initial_position': [0.0, 0.0, -1.0471976, -2.0943951],
               'table': True},
}


def load_scenario(spec: str, n: int) -> Scenario:
    """Return a built-in scenario by name, or read one from a YAML file path."""
    if spec in BUILTIN:
        return parse_scenario(BUILTIN[spec], n, f'scenario {spec!r}')
    path = Path(spec).expanduser()
    if not path.is_file():
        raise ScenarioError(f'scenario {spec!r} is neither a built-in ({", ".join(BUILTIN)}) '
                            'nor a YAML file')
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ScenarioError(f'{path}: invalid YAML: {error}') from None
    return parse_scenario(data, n, str(path))


def builtin_yaml(name: str) -> str:
    """Return a built-in scenario as YAML text: a starting point for a scenario file."""
    if name not in BUILTIN:
        raise ScenarioError(f'no built-in scenario {name!r} (built-ins: {", ".join(BUILTIN)})')
    return yaml.safe_dump(BUILTIN[name], sort_keys=False, default_flow_style=None)


if __name__ == '__main__':  # python -m ssarm_sim.scenario paper > my_scenario.yaml
    import sys

    print(builtin_yaml(sys.argv[1] if len(sys.argv) > 1 else 'paper'), end='')
