"""ssarm_evaluate: run the force estimator over a bag's JointStates and score it against truth."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from ssarm_force_estimator.cdr import MessageError, decode_joint_states, decode_wrenches
from ssarm_force_estimator.tools.bag_io import BagError, one_line, open_reader

JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
WRENCH_TYPE = 'geometry_msgs/msg/WrenchStamped'
DEFAULT_TRUTH_TOPIC = '/ft_sensor/wrench'
DEFAULT_EVENTS_TOPIC = '/ssarm_estimator/events'
EVENT_TYPE = 'std_msgs/msg/Header'
# The live estimator's tare / calibrating / start events (estimator node, ~/events).
EVENTS = ('tare', 'calibrating_on', 'calibrating_off', 'start')
RECORDED_PARAMS = 'ssarm_estimator.params.yaml'   # written into the bag by ssarm_bringup
DEFAULT_SKIP = 0.3  # s: the benchmark's settling window
AXES = ('x', 'y', 'z')
CHUNK = 50_000  # samples per update_batch call (bounded memory, progress updates)


class UsageError(Exception):
    """A bad option, URDF or parameter file (exit code 2)."""


class Progress:
    """A throttled one-line progress bar on stderr (silent when `enabled` is False)."""

    def __init__(self, enabled: bool, name: str = 'ssarm_evaluate') -> None:
        self.enabled = enabled
        self.name = name
        self._last = 0.0
        self._shown = False

    def show(self, phase: str, done: int, total: int, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < 0.25):
            return
        self._last = now
        fraction = done / total if total else 1.0
        bar = '#' * int(30 * fraction)
        print(f'\r{self.name}: {phase:<10} [{bar:<30}] {100 * fraction:5.1f} %',
              end='', file=sys.stderr, flush=True)
        self._shown = True

    def done(self) -> None:
        if self._shown:
            print(file=sys.stderr, flush=True)
            self._shown = False


@dataclass
class Evaluation:
    """What an evaluation produced: aligned series and metrics (the --json object)."""

    metrics: dict[str, Any]
    stamps: np.ndarray              # (N,) s, JointState header stamps, relative to the first
    estimate: np.ndarray            # (N, 6) estimated wrench in the base frame
    truth: np.ndarray               # (N, 6) truth interpolated at the stamps (NaN: none)
    scored: np.ndarray              # (N,) bool, samples in the metrics
    bag_times_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    stamps_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    frame_id: str = 'base_link'
    output_topic: str = '/estimated_wrench'


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ssarm_evaluate."""
    from ssarm_force_estimator.estimation import METHODS

    parser = argparse.ArgumentParser(
        prog='ssarm_evaluate', description=__doc__,
        epilog='Exit codes: 0 ok, 1 bad or unsuitable bag, 2 bad option, URDF or params file.')
    parser.add_argument('bag', type=Path, help='rosbag2 folder (mcap or sqlite3)')
    parser.add_argument('--urdf', type=Path, help='robot URDF (default: config/ssarm3.urdf)')
    parser.add_argument('--base-link', help='chain base link (default: params or base_link)')
    parser.add_argument('--tip-link', help='chain tip link (default: params or tool0)')
    parser.add_argument('--params-file', type=Path,
                        help='estimator ROS params file (ssarm_estimator: ros__parameters: ...)')
    parser.add_argument('--method', choices=METHODS,
                        help='estimation method (default: the params file\'s, else kalman)')
    parser.add_argument('--calibration-bag', type=Path, metavar='BAG',
                        help='free-motion bag (no force) to calibrate the model on first')
    parser.add_argument('--joint-states-topic', help='JointState topic (default /joint_states)')
    parser.add_argument('--truth-topic', default=DEFAULT_TRUTH_TOPIC,
                        help=f'ground-truth WrenchStamped topic (default {DEFAULT_TRUTH_TOPIC})')
    parser.add_argument('--estimate-topic', metavar='TOPIC',
                        help='also score the estimate recorded live on TOPIC (e.g. '
                             '/estimated_wrench) and compare it with the offline re-run')
    parser.add_argument('--live-only', action='store_true',
                        help='with --estimate-topic: score the recorded estimate only, no '
                             'offline re-run')
    parser.add_argument('--events-topic', default=DEFAULT_EVENTS_TOPIC, metavar='TOPIC',
                        help='the live estimator\'s tare/calibrating events, applied to the '
                             f're-run at their stamps (default {DEFAULT_EVENTS_TOPIC}; '
                             '"" to ignore them)')
    parser.add_argument('--skip', type=float, default=DEFAULT_SKIP,
                        help=f'seconds at the start left out of the metrics (default '
                             f'{DEFAULT_SKIP})')
    parser.add_argument('--plots', type=Path, metavar='DIR', help='write PNG figures to DIR')
    parser.add_argument('--output', type=Path, metavar='BAG',
                        help='write a copy of the bag with the estimates added')
    parser.add_argument('--json', action='store_true',
                        help='print the metrics as one JSON object on the last line')
    parser.add_argument('--quiet', action='store_true', help='no progress on stderr')
    return parser


def load_setup(urdf: Path | None, base_link: str | None, tip_link: str | None,
               params_file: Path | None, method: str | None) -> tuple[Any, Any]:
    """Return (RobotModel, EstimatorConfig) from the options, as the node would build them."""
    from ssarm_force_estimator.estimation import EstimatorConfig
    from ssarm_force_estimator.model import RobotModel, UrdfError
    from ssarm_force_estimator.resources import default_urdf_path

    try:
        config = (EstimatorConfig.from_yaml(params_file) if params_file is not None
                  else EstimatorConfig())
        changes: dict[str, Any] = {'frame': 'base'}
        if method is not None:
            changes['method'] = method
        if base_link is not None:
            changes['base_link'] = base_link
        if tip_link is not None:
            changes['tip_link'] = tip_link
        config = config.replace(**changes)
    except ValueError as exc:
        raise UsageError(one_line(exc)) from None
    path = urdf if urdf is not None else (Path(config.urdf) if config.urdf
                                          else default_urdf_path())
    if not path.is_file():
        raise UsageError(f'URDF {path} does not exist')
    try:
        model = RobotModel.from_urdf(path, config.base_link, config.tip_link)
    except (UrdfError, ValueError, OSError) as exc:
        raise UsageError(f'URDF {path}: {one_line(exc)}') from None
    return model, config


def _connections(reader: Any, topic: str, msgtype: str) -> list[Any]:
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        topics = ', '.join(sorted({c.topic for c in reader.connections})) or 'none'
        raise BagError(f'topic {topic} is not in the bag (topics: {topics})')
    wrong = sorted({c.msgtype for c in connections if c.msgtype != msgtype})
    if wrong:
        raise BagError(f'topic {topic} has type {", ".join(wrong)}, expected {msgtype}')
    return connections


def read_bag(path: Path, joint_topic: str, truth_topic: str | None, progress: Progress,
             extra: dict[str, tuple[str, bool, list[bytes]]] | None = None
             ) -> tuple[list[bytes], list[int], list[bytes]]:
    """Return the raw JointState messages, their bag times (ns) and the raw truth messages.

    `extra` maps more topics to (type, required, list): their raw messages are appended to the
    list in the same pass; a topic not required may be absent from the bag.
    """
    reader = open_reader(path)
    try:
        joints = _connections(reader, joint_topic, JOINT_STATE_TYPE)
        truth = _connections(reader, truth_topic, WRENCH_TYPE) if truth_topic else []
        wanted = joints + truth
        joint_ids = {c.id for c in joints}
        sinks: dict[int, list[bytes]] = {}
        for topic, (msgtype, required, sink) in (extra or {}).items():
            if not required and all(c.topic != topic for c in reader.connections):
                continue
            for connection in _connections(reader, topic, msgtype):
                sinks[connection.id] = sink
                wanted.append(connection)
        total = sum(c.msgcount for c in wanted)
        raws: list[bytes] = []
        times: list[int] = []
        truth_raws: list[bytes] = []
        done = 0
        try:
            for connection, stamp, data in reader.messages(connections=wanted):
                if connection.id in joint_ids:
                    raws.append(data if isinstance(data, bytes) else bytes(data))
                    times.append(stamp)
                elif connection.id in sinks:
                    sinks[connection.id].append(bytes(data))
                else:
                    truth_raws.append(data if isinstance(data, bytes) else bytes(data))
                done += 1
                if done % 20000 == 0:
                    progress.show('reading', done, total)
        except Exception as exc:
            raise BagError(f'cannot read bag {path}: {one_line(exc)}') from None
        progress.show('reading', total, total, force=True)
    finally:
        reader.close()
    if not raws:
        raise BagError(f'topic {joint_topic} has no messages')
    if truth_topic and not truth_raws:
        raise BagError(f'topic {truth_topic} has no messages')
    return raws, times, truth_raws


def align_truth(stamps_ns: np.ndarray, truth_ns: np.ndarray, truth: np.ndarray
                ) -> np.ndarray:
    """Interpolate truth at the estimate stamps; NaN where no truth sample brackets closely.

    Equal stamps (the simulator stamps both topics alike) give the truth sample itself; else
    linear interpolation between the neighbours, if they are at most two truth periods apart.
    """
    order = np.argsort(truth_ns, kind='stable')
    t_ns, values = truth_ns[order], truth[order]
    keep = np.concatenate(([True], np.diff(t_ns) > 0))
    t_ns, values = t_ns[keep], values[keep]
    out = np.full((len(stamps_ns), 6), np.nan)
    if len(t_ns) == 0:
        return out
    if len(t_ns) == 1:
        out[stamps_ns == t_ns[0]] = values[0]
        return out
    period = float(np.median(np.diff(t_ns)))
    tolerance = max(2.0 * period, 1e6)  # ns
    right = np.searchsorted(t_ns, stamps_ns, side='left')
    exact = (right < len(t_ns)) & (t_ns[np.minimum(right, len(t_ns) - 1)] == stamps_ns)
    out[exact] = values[right[exact]]
    inner = ~exact & (right > 0) & (right < len(t_ns))
    lo, hi = right[inner] - 1, right[inner]
    gap = (t_ns[hi] - t_ns[lo]).astype(float)
    close = gap <= tolerance
    weight = ((stamps_ns[inner] - t_ns[lo]) / gap)[:, None]
    interpolated = values[lo] + weight * (values[hi] - values[lo])
    rows = np.flatnonzero(inner)
    out[rows[close]] = interpolated[close]
    return out


def stamp_seconds(stamps_ns: np.ndarray) -> np.ndarray:
    """Header stamps (ns) in seconds exactly as the node converts them: sec + nanosec * 1e-9.

    (Not ns * 1e-9, which can differ in the last bit: a tare window's end then takes one
    sample more or less than live.)
    """
    sec, nanosec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    return sec.astype(float) + nanosec * 1e-9


def decode_events(raws: list[bytes]) -> list[tuple[int, str]]:
    """Return the (stamp ns, kind) of recorded estimator events, by stamp (stable)."""
    from ssarm_force_estimator.tools.bag_io import typestore

    store = typestore()
    events = []
    for raw in raws:
        try:
            msg = store.deserialize_cdr(raw, EVENT_TYPE)
        except Exception as exc:
            raise MessageError(f'estimator event not decoded: {one_line(exc)}') from None
        events.append((msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec, msg.frame_id))
    return sorted(events, key=lambda event: event[0])


def event_positions(stamps_ns: np.ndarray, events: list[tuple[int, str]]
                    ) -> list[tuple[int, str]]:
    """Return (k, kind): each event applies after the first k samples (those stamped <= it).

    Stamps that go back (a reset in the bag) are matched exactly; an event whose stamp is not
    among them is ignored with a warning.
    """
    if len(stamps_ns) < 2 or np.all(np.diff(stamps_ns) > 0):
        return [(int(np.searchsorted(stamps_ns, ns, side='right')), kind) for ns, kind in events]
    last = {int(ns): i for i, ns in enumerate(stamps_ns)}
    out = []
    for ns, kind in events:
        if ns in last:
            out.append((last[ns] + 1, kind))
        else:
            print(f'ssarm_evaluate: event {kind} at {ns} ns matches no JointState stamp: '
                  'ignored', file=sys.stderr)
    return sorted(out, key=lambda event: event[0])


def run_estimator(estimator: Any, make: Any, stamps_s: np.ndarray, q: np.ndarray,
                  qd: np.ndarray, effort: np.ndarray, events: list[tuple[int, str]],
                  progress: Progress) -> tuple[np.ndarray, int]:
    """Run `estimator` over the samples, applying each event after its sample, as live.

    Returns the estimates (N, 6; NaN rows before a first `start` event: the live estimator had
    not started yet) and the number of those rows. A later `start` (the live node built a new
    estimator) continues with a fresh one from `make()`.
    """
    count = len(stamps_s)
    estimate = np.full((count, 6), np.nan)
    starts = [k for k, kind in events if kind == 'start']
    begin = starts[0] if starts else 0
    position = begin
    for k, kind in [*[(max(k, begin), kind) for k, kind in events], (count, '')]:
        while position < k:
            stop = min(position + CHUNK, k)
            estimate[position:stop] = estimator.update_batch(
                stamps_s[position:stop], q[position:stop], qd[position:stop],
                effort[position:stop])
            position = stop
            progress.show('estimating', stop, count)
        if kind == 'tare':
            estimator.tare()
        elif kind in ('calibrating_on', 'calibrating_off'):
            estimator.set_calibrating(kind == 'calibrating_on')
        elif kind == 'start' and k > begin:
            estimator = make()
        elif kind and kind != 'start':
            print(f'ssarm_evaluate: unknown estimator event {kind!r} ignored', file=sys.stderr)
    progress.show('estimating', count, count, force=True)
    return estimate, begin


def compute_metrics(estimate: np.ndarray, truth: np.ndarray, scored: np.ndarray
                    ) -> dict[str, Any]:
    """Force metrics over the scored samples (N and %).

    rmse_n = sqrt(mean |F_est - F_true|^2) over the 3 force components (the error vector's
    norm), percentage_error = 100 rmse_n / max |F_true|, per-axis RMSE, max |F_est - F_true|.
    """
    error = estimate[scored, :3] - truth[scored, :3]
    count = int(scored.sum())
    if count == 0:
        raise BagError('no sample left to score: no ground truth at the JointState stamps '
                       'after --skip')
    norm = np.linalg.norm(error, axis=1)
    rmse = float(np.sqrt(np.mean(norm**2)))
    peak = float(np.max(np.linalg.norm(truth[scored, :3], axis=1)))
    per_axis = np.sqrt(np.mean(error**2, axis=0))
    metrics: dict[str, Any] = {
        'samples': count,
        'rmse_n': rmse,
        'percentage_error': 100.0 * rmse / peak if peak > 0.0 else math.inf,
        'per_axis_rmse_n': {a: float(v) for a, v in zip(AXES, per_axis, strict=True)},
        'max_error_n': float(np.max(norm)),
        'max_true_force_n': peak,
        'mean_error_n': {a: float(v) for a, v in zip(AXES, error.mean(axis=0), strict=True)},
    }
    return metrics


def evaluate_bag(bag: Path, *, urdf: Path | None = None, base_link: str | None = None,
                 tip_link: str | None = None, params_file: Path | None = None,
                 method: str | None = None, joint_states_topic: str | None = None,
                 truth_topic: str = DEFAULT_TRUTH_TOPIC, skip: float = DEFAULT_SKIP,
                 progress: Progress | None = None, setup: tuple[Any, Any] | None = None,
                 calibration_bag: Path | None = None, estimate_topic: str | None = None,
                 events_topic: str | None = DEFAULT_EVENTS_TOPIC, rerun: bool = True
                 ) -> Evaluation:
    """Run the estimator over a bag as the node would and score it against the truth topic.

    The live estimator's events (`events_topic`: tare, calibrating on/off, start) are applied
    after the samples they are stamped with, and without `params_file` the estimator
    parameters ssarm_bringup recorded with the bag are used, so the re-run reproduces the live
    estimate. `estimate_topic`: the recorded live estimate is scored too (`metrics['live']`)
    and compared with the re-run; `rerun=False` scores it alone.

    `setup` = (RobotModel, EstimatorConfig) replaces the URDF/params options (used by the
    paper reproduction, which tunes configurations in code). `calibration_bag`: a bag of free
    motion (no contact, no force) run first with the estimator's `calibrating` flag on, as a
    user would before contact with the node's `calibrating` parameter; what it learns is kept.
    """
    from ssarm_force_estimator.estimation import make_estimator

    progress = progress or Progress(False)
    if not math.isfinite(skip) or skip < 0.0:
        raise UsageError(f'--skip must be a non-negative number of seconds, got {skip}')
    recorded = bag / RECORDED_PARAMS
    if params_file is None and setup is None and recorded.is_file():
        params_file = recorded   # the estimator parameters of the live run
    model, config = setup or load_setup(urdf, base_link, tip_link, params_file, method)
    topic = joint_states_topic or config.input_topic
    if not rerun and not estimate_topic:
        raise UsageError('--live-only needs --estimate-topic')
    live_raws: list[bytes] = []
    event_raws: list[bytes] = []
    extra = {}
    if estimate_topic:
        extra[estimate_topic] = (WRENCH_TYPE, True, live_raws)
    if events_topic and rerun:
        extra[events_topic] = (EVENT_TYPE, False, event_raws)
    raws, times, truth_raws = read_bag(bag, topic, truth_topic, progress, extra)
    started = time.perf_counter()
    states = decode_joint_states(raws, model.joint_names)
    if states.effort.shape[1] == 0:
        raise BagError(f'the JointState messages on {topic} carry no effort (joint torques)')
    if states.position.shape[1] == 0:
        raise BagError(f'the JointState messages on {topic} carry no positions')
    del raws
    stamps_ns = states.stamps
    if not np.any(stamps_ns != stamps_ns[0]):
        raise BagError(f'the JointState messages on {topic} have no usable header stamps')
    stamps_s = stamp_seconds(stamps_ns)
    qd = states.velocity
    if qd.shape[1] == 0:
        # Some drivers publish no velocities: differentiate positions (the node would need
        # them in the message).
        print('ssarm_evaluate: no velocities in the JointStates; differentiating positions',
              file=sys.stderr)
        qd = np.gradient(states.position, stamps_s, axis=0)
    try:
        estimator = make_estimator(model, config)
    except ValueError as exc:   # name the params file: it may be a foreign calibration file
        where = f' ({params_file})' if params_file is not None else ''
        raise UsageError(f'estimator{where}: {one_line(exc)}') from None
    if calibration_bag is not None:
        calibrate(estimator, calibration_bag, topic, model.joint_names, progress)
    count = len(stamps_s)
    events = event_positions(stamps_ns, decode_events(event_raws))
    not_started = 0
    if rerun:
        estimate, not_started = run_estimator(
            estimator, lambda: make_estimator(model, config), stamps_s, states.position, qd,
            states.effort, events, progress)
    else:
        estimate = np.full((count, 6), np.nan)
    elapsed = time.perf_counter() - started
    progress.done()

    relative = (stamps_ns - stamps_ns[0]) * 1e-9
    metrics: dict[str, Any] = {}
    truth = np.full((count, 6), np.nan)
    scored = np.zeros(count, dtype=bool)
    if truth_topic:
        wrenches = decode_wrenches(truth_raws)
        frames = wrenches.frames - {''}
        if frames - {model.base_link}:
            raise BagError(f'ground truth on {truth_topic} is in frame {", ".join(sorted(frames))}'
                           f', expected the base frame {model.base_link}')
        truth = align_truth(stamps_ns, wrenches.stamps, wrenches.wrench)
    started_rows = np.arange(count) >= not_started
    non_finite = int((~np.isfinite(estimate[:, :3]).all(axis=1) & started_rows).sum())
    live = None
    if estimate_topic:
        live = live_estimate(live_raws, estimate_topic, stamps_ns, model.base_link)
    if truth_topic:
        window = (relative >= skip) & np.isfinite(truth[:, :3]).all(axis=1) & started_rows
        if rerun:
            scored = window & np.isfinite(estimate[:, :3]).all(axis=1)
            metrics = checked_metrics(estimate, truth, window, scored, 'estimates')
        if live is not None:
            live_scored = window & np.isfinite(live[:, :3]).all(axis=1)
            live_metrics = checked_metrics(live, truth, window, live_scored,
                                           f'live estimates on {estimate_topic}')
            if rerun:
                metrics['live'] = live_metrics
            else:
                metrics, estimate, scored = live_metrics, live, live_scored
    if live is not None:
        if rerun:
            both = np.isfinite(live[:, :3]).all(axis=1) & np.isfinite(estimate[:, :3]).all(axis=1)
            difference = np.abs(live[both, :3] - estimate[both, :3])
            metrics['live_vs_offline'] = {
                'samples': int(both.sum()),
                'max_difference_n': float(difference.max()) if both.any() else math.nan}
        metrics['live_samples'] = int(np.isfinite(live[:, :3]).all(axis=1).sum())
        metrics['estimate_topic'] = estimate_topic
    metrics.update({
        'method': config.method,
        'rerun': rerun,
        'joint_state_samples': count,
        'non_finite_estimates': non_finite,
        'not_started_live': not_started,
        'events': [kind for _, kind in events],
        'params_file': None if params_file is None else str(params_file),
        'skip_s': skip,
        'duration_s': float(relative[-1]),
        'bag': str(bag),
        'joint_states_topic': topic,
        'truth_topic': truth_topic,
        'chain': f'{model.base_link} -> {model.tip_link}',
        'samples_per_second': count / elapsed if elapsed > 0 else math.inf,
    })
    return Evaluation(metrics=metrics, stamps=relative, estimate=estimate, truth=truth,
                      scored=scored, bag_times_ns=np.asarray(times, dtype=np.int64),
                      stamps_ns=stamps_ns, frame_id=model.base_link,
                      output_topic=config.output_topic)


def checked_metrics(estimate: np.ndarray, truth: np.ndarray, window: np.ndarray,
                    scored: np.ndarray, what: str) -> dict[str, Any]:
    """compute_metrics, with the reason when nothing is left: non-finite estimates or no truth."""
    if not scored.any() and window.any():
        bad, total = int((window & ~scored).sum()), int(window.sum())
        raise BagError(f'no sample left to score: {bad} non-finite {what} (of the {total} '
                       f'samples with ground truth after --skip)')
    return compute_metrics(estimate, truth, scored)


def live_estimate(raws: list[bytes], topic: str, stamps_ns: np.ndarray, base_link: str
                  ) -> np.ndarray:
    """Return the recorded estimates at the JointState stamps (N, 6; NaN where none)."""
    if not raws:
        raise BagError(f'topic {topic} has no messages')
    wrenches = decode_wrenches(raws)
    frames = wrenches.frames - {''}
    if frames - {base_link}:
        raise BagError(f'the estimate on {topic} is in frame {", ".join(sorted(frames))}; only '
                       f'the base frame {base_link} is scored')
    out = np.full((len(stamps_ns), 6), np.nan)
    order = np.argsort(stamps_ns, kind='stable')
    sorted_ns = stamps_ns[order]
    where = np.searchsorted(sorted_ns, wrenches.stamps)
    where = np.minimum(where, len(sorted_ns) - 1)
    hit = sorted_ns[where] == wrenches.stamps
    out[order[where[hit]]] = wrenches.wrench[hit]
    return out


def calibrate(estimator: Any, bag: Path, topic: str, joint_names: tuple[str, ...],
              progress: Progress) -> None:
    """Run `estimator` over the JointStates of a free-motion bag with calibration on."""
    raws, _, _ = read_bag(bag, topic, None, progress)
    states = decode_joint_states(raws, joint_names)
    if states.effort.shape[1] == 0 or states.velocity.shape[1] == 0:
        raise BagError(f'calibration bag {bag}: the JointStates on {topic} need velocities and '
                       'efforts')
    estimator.set_calibrating(True)
    stamps_s = stamp_seconds(states.stamps)
    for start in range(0, len(stamps_s), CHUNK):
        stop = min(start + CHUNK, len(stamps_s))
        estimator.update_batch(stamps_s[start:stop], states.position[start:stop],
                               states.velocity[start:stop], states.effort[start:stop])
        progress.show('calibrating', stop, len(stamps_s))
    estimator.set_calibrating(False)


def format_table(metrics: dict[str, Any]) -> str:
    """Return the human-readable metrics table."""
    per_axis = metrics['per_axis_rmse_n']
    rows = [
        ('method', metrics['method']),
        ('samples', f'{metrics["samples"]} of {metrics["joint_state_samples"]} '
                    f'(skip {metrics["skip_s"]:g} s)'),
        ('RMSE [N]', f'{metrics["rmse_n"]:.4f}'),
        ('percentage error [%]', f'{metrics["percentage_error"]:.2f}'
         if math.isfinite(metrics['percentage_error']) else 'undefined (no force in the truth)'),
        ('RMSE x / y / z [N]', ' / '.join(f'{per_axis[a]:.4f}' for a in AXES)),
        ('max error [N]', f'{metrics["max_error_n"]:.4f}'),
        ('max |F_true| [N]', f'{metrics["max_true_force_n"]:.4f}'),
    ]
    if metrics.get('non_finite_estimates'):
        rows.append(('non-finite estimates', f'{metrics["non_finite_estimates"]} (not scored)'))
    if metrics.get('not_started_live'):
        rows.append(('before the live start', f'{metrics["not_started_live"]} samples (the live '
                                               'estimator had not started: not scored)'))
    width = max(len(k) for k, _ in rows)
    return '\n'.join(f'{k:<{width}}  {v}' for k, v in rows)


def format_comparison(metrics: dict[str, Any]) -> str:
    """Return one row per scored estimate (offline re-run, live) and their largest difference."""
    rows = [('live' if not metrics['rerun'] else 'offline re-run', metrics)]
    if 'live' in metrics:
        rows.append(('live', metrics['live']))
    topic = metrics['estimate_topic']
    rows = [(f'{name} ({topic})' if name == 'live' else name, m) for name, m in rows
            if 'rmse_n' in m]
    width = max([len('estimate')] + [len(label) for label, _ in rows]) + 2
    lines = [f'{"estimate":<{width}}{"samples":>9}{"RMSE [N]":>10}{"error [%]":>11}'
             f'{"max error [N]":>15}']
    for label, m in rows:
        lines.append(f'{label:<{width}}{m["samples"]:>9}{m["rmse_n"]:>10.4f}'
                     f'{m["percentage_error"]:>11.2f}{m["max_error_n"]:>15.4f}')
    compared = metrics.get('live_vs_offline')
    if compared:
        lines.append(f'live vs offline re-run: max |difference| {compared["max_difference_n"]:.3g}'
                     f' N over {compared["samples"]} samples')
    return '\n'.join(lines)


def write_plots(evaluation: Evaluation, directory: Path, title: str = '') -> list[Path]:
    """Write truth-vs-estimate, error-over-time and error-histogram PNGs into `directory`."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    t, est, truth, scored = (evaluation.stamps, evaluation.estimate, evaluation.truth,
                             evaluation.scored)
    name = title or evaluation.metrics.get('method', '')
    paths = []

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    for k, (ax, axis) in enumerate(zip(axes, AXES, strict=True)):
        ax.plot(t, truth[:, k], color='k', lw=1.2, label='actual (F/T sensor)')
        ax.plot(t, est[:, k], color='tab:red', lw=0.8, alpha=0.8, label='estimated')
        ax.set_ylabel(f'F{axis} [N]')
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc='upper right')
    axes[0].set_title(f'{name}: actual vs estimated force (base frame)')
    axes[-1].set_xlabel('time [s]')
    fig.tight_layout()
    paths.append(directory / 'force.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    error = est[:, :3] - truth[:, :3]
    fig, ax = plt.subplots(figsize=(9, 4))
    for k, axis in enumerate(AXES):
        ax.plot(t, error[:, k], lw=0.7, label=f'e{axis}')
    skip = evaluation.metrics.get('skip_s', 0.0)
    ax.axvspan(t[0], t[0] + skip, color='0.85', label='not scored (settling)')
    ax.set_xlabel('time [s]')
    ax.set_ylabel('estimated - actual [N]')
    ax.set_title(f'{name}: force error')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='upper right')
    fig.tight_layout()
    paths.append(directory / 'error.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for k, axis in enumerate(AXES):
        ax.hist(error[scored, k], bins=80, histtype='step', lw=1.2, label=f'e{axis}')
    ax.set_xlabel('estimated - actual [N]')
    ax.set_ylabel('samples')
    ax.set_title(f'{name}: error distribution ({int(scored.sum())} samples)')
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    paths.append(directory / 'error_histogram.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def write_output_bag(source: Path, target: Path, evaluation: Evaluation) -> int:
    """Copy `source` to `target` with the estimates added on the output topic; return count."""
    from rosbags.rosbag2 import Writer

    from ssarm_force_estimator.cdr import encode_wrenches
    from ssarm_force_estimator.tools.bag_io import STORAGES, typestore

    topic = evaluation.output_topic
    if target.exists():
        raise BagError(f'{target} exists; not overwriting it')
    valid = np.isfinite(evaluation.estimate).all(axis=1)
    data = encode_wrenches(evaluation.stamps_ns[valid], evaluation.estimate[valid],
                           evaluation.frame_id)
    times = evaluation.bag_times_ns[valid]
    reader = open_reader(source)
    try:
        storage = 'sqlite3' if any('.db3' in f.name for f in source.iterdir()) else 'mcap'
        writer = Writer(target, version=9, storage_plugin=STORAGES[storage])
        with writer:
            mapping = {}
            for c in reader.connections:
                if c.topic == topic:
                    print(f'ssarm_evaluate: replacing the recorded {topic} in {target}',
                          file=sys.stderr)
                    continue
                ext = c.ext
                definition = {'msgdef': c.msgdef.data, 'rihs01': c.digest} if c.digest else {}
                mapping[c.id] = writer.add_connection(
                    c.topic, c.msgtype, typestore=reader.typestore, **definition,
                    serialization_format=getattr(ext, 'serialization_format', 'cdr'),
                    offered_qos_profiles=getattr(ext, 'offered_qos_profiles', []))
            estimated = writer.add_connection(topic, WRENCH_TYPE, typestore=typestore())
            k = 0
            for connection, stamp, raw in reader.messages():
                while k < len(times) and times[k] <= stamp:
                    writer.write(estimated, int(times[k]), data[k])
                    k += 1
                if connection.id in mapping:
                    writer.write(mapping[connection.id], stamp, raw)
            for j in range(k, len(times)):
                writer.write(estimated, int(times[j]), data[j])
    finally:
        reader.close()
    return len(data)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def main(args: list[str] | None = None) -> int:
    """Evaluate a bag; print the table (or JSON) and write the requested plots and bag."""
    parser = build_parser()
    ns = parser.parse_args(args)

    def fail(text: str, code: int) -> int:
        print(f'ssarm_evaluate: {text}', file=sys.stderr)
        return code

    progress = Progress(not ns.quiet)
    if ns.output is not None and ns.output.exists():
        return fail(f'{ns.output} exists; not overwriting it', 1)
    try:
        evaluation = evaluate_bag(
            ns.bag, urdf=ns.urdf, base_link=ns.base_link, tip_link=ns.tip_link,
            params_file=ns.params_file, method=ns.method,
            joint_states_topic=ns.joint_states_topic, truth_topic=ns.truth_topic,
            skip=ns.skip, progress=progress, calibration_bag=ns.calibration_bag,
            estimate_topic=ns.estimate_topic, events_topic=ns.events_topic or None,
            rerun=not ns.live_only)
        if ns.output is not None:
            count = write_output_bag(ns.bag, ns.output, evaluation)
            print(f'ssarm_evaluate: wrote {ns.output} with {count} estimates on '
                  f'{evaluation.output_topic}', file=sys.stderr)
        if ns.plots is not None:
            paths = write_plots(evaluation, ns.plots)
            print(f'ssarm_evaluate: wrote {", ".join(str(p) for p in paths)}', file=sys.stderr)
    except UsageError as exc:
        progress.done()
        return fail(str(exc), 2)
    except (BagError, MessageError) as exc:
        progress.done()
        return fail(str(exc), 1)
    except KeyboardInterrupt:
        progress.done()
        return fail('interrupted', 130)
    except Exception as exc:
        progress.done()
        return fail(f'unexpected error: {type(exc).__name__}: {one_line(exc)}', 1)
    print(format_table(evaluation.metrics))
    if ns.estimate_topic:
        print(format_comparison(evaluation.metrics))
    if ns.json:
        print(json.dumps(_json_safe(evaluation.metrics), sort_keys=True))
    return 0


if __name__ == '__main__':
    sys.exit(main())
