"""ssarm_calibrate: fit the arm's model corrections and noise levels on free-motion bags."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from ssarm_force_estimator.cdr import MessageError, decode_joint_states, decode_wrenches
from ssarm_force_estimator.tools.bag_io import BagError, one_line, open_reader
from ssarm_force_estimator.tools.evaluate import (
    CHUNK,
    DEFAULT_TRUTH_TOPIC,
    Progress,
    UsageError,
    load_setup,
    read_bag,
    stamp_seconds,
)

FORCE_LIMIT = 1.0        # N: a free-motion bag's F/T topic (if any) must stay below this
MIN_RANGE = 0.05         # rad (m): a joint that moved less did not move
POOR_RANGE = 0.3         # rad (m): a joint that moved less is poorly excited
POOR_SPEED = 0.1         # rad/s (m/s) RMS: likewise
MIN_DURATION = 2.0       # s of free motion at least
SEPARATION = 1.0         # s between bags on the calibration's time line (above max_gap)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ssarm_calibrate."""
    parser = argparse.ArgumentParser(
        prog='ssarm_calibrate', description=__doc__,
        epilog='Writes a ROS 2 params file for ssarm_estimator (--ros-args --params-file FILE, '
               'or -p calibration_file:=FILE; ssarm_evaluate --params-file FILE). Exit codes: '
               '0 ok, 1 bad or unsuitable bag (force in it, another arm, too little motion, a '
               'refused fit), 2 bad option, URDF or params file, or the output exists.')
    parser.add_argument('bags', type=Path, nargs='+', metavar='FREE_BAG',
                        help='rosbag2 folder(s) of free motion: no contact, no force')
    parser.add_argument('--urdf', type=Path, help='robot URDF (default: params or the SS-arm)')
    parser.add_argument('--base-link', help='chain base link (default: params or base_link)')
    parser.add_argument('--tip-link', help='chain tip link (default: params or tool0)')
    parser.add_argument('--params-file', type=Path,
                        help='estimator ROS params file the calibration is made for')
    parser.add_argument('--joint-states-topic', help='JointState topic (default /joint_states)')
    parser.add_argument('--truth-topic', default=DEFAULT_TRUTH_TOPIC,
                        help=f'F/T topic checked for force if the bag has it (default '
                             f'{DEFAULT_TRUTH_TOPIC}; "" to skip)')
    parser.add_argument('-o', '--output', type=Path, required=True, metavar='CALIBRATION.yaml',
                        help='calibration file to write')
    parser.add_argument('--force', action='store_true', help='overwrite the output file')
    parser.add_argument('--plots', type=Path, metavar='DIR',
                        help='write the residual before/after per joint (PNG) to DIR')
    parser.add_argument('--json', action='store_true',
                        help='print the report as one JSON object on the last line')
    parser.add_argument('--quiet', action='store_true', help='no progress on stderr')
    return parser


def _free_config(config: Any) -> Any:
    """The estimator settings of a calibration run: manual, nothing saved loaded."""
    return config.replace(calibration='manual', calibrating=False, calibration_theta=[],
                          calibration_tare=[], calibration_joints=[], calibration_model='',
                          calibration_file='')


def read_free_bag(bag: Path, topic: str, truth_topic: str, joint_names: tuple[str, ...],
                  progress: Progress) -> Any:
    """Return the decoded JointStates of a free-motion bag; BagError if it is not one."""
    reader = open_reader(bag)
    try:
        topics = {c.topic for c in reader.connections}
    finally:
        reader.close()
    check_truth = truth_topic if truth_topic and truth_topic in topics else None
    try:
        raws, _, truth_raws = read_bag(bag, topic, check_truth, progress)
        states = decode_joint_states(raws, joint_names)
    except (BagError, MessageError) as exc:
        text = str(exc)
        raise BagError(text if str(bag) in text else f'{bag}: {text}') from None
    if states.effort.shape[1] == 0 or states.velocity.shape[1] == 0 \
            or states.position.shape[1] == 0:
        raise BagError(f'{bag}: the JointStates on {topic} need positions, velocities and '
                       'efforts')
    if check_truth:
        wrench = decode_wrenches(truth_raws).wrench
        peak = float(np.nanmax(np.linalg.norm(wrench[:, :3], axis=1), initial=0.0))
        if peak > FORCE_LIMIT:
            raise BagError(f'{bag}: {truth_topic} reads up to {peak:.1f} N: not free motion '
                           f'(calibrate on motion without contact)')
    stamps = stamp_seconds(states.stamps)
    duration = float(stamps[-1] - stamps[0])
    if duration < MIN_DURATION:
        raise BagError(f'{bag}: only {duration:.2f} s of JointStates; record at least '
                       f'{MIN_DURATION:g} s (30 s or more of varied motion is better)')
    return states


def motion_summary(positions: list[np.ndarray], velocities: list[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Return per joint the range of motion (max over bags) and the RMS speed (all samples)."""
    ranges = np.max([np.ptp(q, axis=0) for q in positions], axis=0)
    qd = np.concatenate(velocities)
    speed = np.sqrt(np.nanmean(qd ** 2, axis=0))
    return ranges, speed


def calibrate_states(estimator: Any, states: list[Any], progress: Progress) -> None:
    """Run `estimator` with `calibrating` on over the bags' samples, one bag after the other.

    The same calls as `ssarm_evaluate --calibration-bag` for one bag; later bags are shifted in
    time to follow the previous one after a gap (a restart of the filters, no reset).
    """
    estimator.set_calibrating(True)
    offset = 0.0
    total = sum(len(s.stamps) for s in states)
    done = 0
    for k, s in enumerate(states):
        stamps = stamp_seconds(s.stamps)
        if k:
            offset = estimator.stamp + SEPARATION - stamps[0]
        stamps = stamps + offset
        for start in range(0, len(stamps), CHUNK):
            stop = min(start + CHUNK, len(stamps))
            estimator.update_batch(stamps[start:stop], s.position[start:stop],
                                   s.velocity[start:stop], s.effort[start:stop])
            progress.show('calibrating', done + stop, total)
        done += len(stamps)
    estimator.set_calibrating(False)


def build_report(estimator: Any, bags: list[Path], ranges: np.ndarray, speed: np.ndarray,
                 elapsed: float) -> dict[str, Any]:
    """Return the report (the --json object): residuals, excitation, conditioning, warnings."""
    fit = estimator.fit.report
    model = estimator.model
    names = list(model.joint_names)
    excited = [n for n, e in zip(fit.names, fit.excited, strict=True) if e]
    nominal = [n for n, e in zip(fit.names, fit.excited, strict=True) if not e]
    warnings = []
    poor = [i for i in range(model.n) if ranges[i] < POOR_RANGE or speed[i] < POOR_SPEED]
    if poor:
        warnings.append('poorly excited: move ' + ', '.join(
            f'{names[i]} (range {ranges[i]:.2f}, speed RMS {speed[i]:.2f})' for i in poor)
            + f' through more of their range (>= {POOR_RANGE} rad, >= {POOR_SPEED} rad/s RMS), '
            'in several poses of the other joints')
    if not math.isfinite(fit.prior_weight):
        warnings.append('the data did not support any correction: the nominal model is kept '
                        '(record longer, more varied free motion)')
    explained = 1.0 - fit.rms_after / np.maximum(fit.rms_before, 1e-12)
    weak = [names[i] for i in range(model.n) if explained[i] < 0.2 and fit.rms_before[i] > 0]
    if weak and math.isfinite(fit.prior_weight):
        warnings.append(f'the fit explains little of the torque of {", ".join(weak)}: check '
                        'that the arm moved freely (no contact) and that the URDF matches')
    velocity = getattr(estimator, 'velocity_variance', None)
    disturbance = getattr(estimator, 'disturbance_variance', None)
    return {
        'bags': [str(b) for b in bags],
        'chain': f'{model.base_link} -> {model.tip_link}',
        'joints': names,
        'samples': fit.samples,
        'residual_rms_before_nm': [float(v) for v in fit.rms_before],
        'residual_rms_after_nm': [float(v) for v in fit.rms_after],
        'motion_range': [float(v) for v in ranges],
        'speed_rms': [float(v) for v in speed],
        'parameters': len(fit.names),
        'excited': excited,
        'nominal': nominal,
        'at_bound': fit.at_bound,
        'effective_parameters': fit.effective_parameters,
        'condition_number': fit.condition,
        'prior_weight': fit.prior_weight,
        'min_mass_matrix_eigenvalue': fit.min_mass_eigenvalue,
        'coulomb_velocity': fit.coulomb_velocity,
        'stribeck_velocity': fit.stribeck_velocity,
        'friction_candidates': len(fit.friction_errors),
        'velocity_variance': None if velocity is None else [float(v) for v in velocity],
        'disturbance_variance': (None if disturbance is None
                                 else [float(v) for v in np.atleast_1d(disturbance)]),
        'warnings': warnings,
        'seconds': elapsed,
    }


def _group(names: list[str]) -> str:
    """Summarise parameter names per term: 'gravity 20, viscous 7 (all)'."""
    counts: dict[str, int] = {}
    for name in names:
        term = name.split('[')[0]
        term = 'gravity' if term in ('mass', 'm*com_x', 'm*com_y', 'm*com_z') else term
        counts[term] = counts.get(term, 0) + 1
    return ', '.join(f'{t} {c}' for t, c in counts.items()) or 'none'


def format_report(report: dict[str, Any]) -> str:
    """Return the human-readable report."""
    lines = [f'chain {report["chain"]}, {report["samples"]} samples from '
             f'{len(report["bags"])} bag(s)', '',
             f'{"joint":<20} {"range":>7} {"speed":>7} {"residual RMS before":>20} '
             f'{"after [N m]":>12} {"explained":>10}']
    for k, name in enumerate(report['joints']):
        before = report['residual_rms_before_nm'][k]
        after = report['residual_rms_after_nm'][k]
        share = 100.0 * (1.0 - after / before) if before > 0 else 0.0
        lines.append(f'{name:<20} {report["motion_range"][k]:7.2f} {report["speed_rms"][k]:7.2f} '
                     f'{before:20.4f} {after:12.4f} {share:9.1f} %')
    lines += ['',
              f'parameters: {report["parameters"]}; excited by the data: '
              f'{len(report["excited"])} ({_group(report["excited"])}); stayed nominal: '
              f'{len(report["nominal"])} ({_group(report["nominal"])})',
              f'conditioning: {report["effective_parameters"]:.1f} effective parameters, '
              f'condition number {report["condition_number"]:.3g} (prior-scaled, over the '
              f'directions the data resolved), prior weight {report["prior_weight"]:.3g}',
              f'at a physical bound: {", ".join(report["at_bound"]) or "none"}; smallest '
              f'eigenvalue of the calibrated M(q) within the limits '
              f'{report["min_mass_matrix_eigenvalue"]:.4g}']
    if report['friction_candidates']:
        lines.append(f'friction shape: coulomb_velocity {report["coulomb_velocity"]:g}, '
                     f'stribeck_velocity {report["stribeck_velocity"]:g} rad/s (least held-out '
                     f'residual of {report["friction_candidates"]} candidate pairs)')
    if report['velocity_variance'] is not None:
        lines.append('velocity noise std [rad/s]: ' + ' '.join(
            f'{math.sqrt(v):.2g}' for v in report['velocity_variance']))
    if report['disturbance_variance'] is not None:
        lines.append('disturbance std [N m]: ' + ' '.join(
            f'{math.sqrt(v):.2g}' for v in report['disturbance_variance']))
    lines += [f'warning: {w}' for w in report['warnings']]
    return '\n'.join(lines)


def plot_paths(directory: Path, count: int) -> list[Path]:
    """The plot files of `count` bags: residual.png, or residual_K.png per bag."""
    if count == 1:
        return [directory / 'residual.png']
    return [directory / f'residual_{k}.png' for k in range(count)]


def write_plots(estimator: Any, states: list[Any], directory: Path) -> list[Path]:
    """Write the low-passed residual per joint before and after the calibration (PNG)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from ssarm_force_estimator.estimation.compensation import ResidualPipeline

    model = estimator.model
    config = estimator.config
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, s in enumerate(states):
        pipeline = ResidualPipeline(model, 'acceleration', config.compensation,
                                    estimator.m_bar, config.cutoff, estimator.regressor,
                                    config.filter_order)
        stamps = stamp_seconds(s.stamps)
        dt = np.diff(stamps, prepend=stamps[0])
        sig = pipeline.run(dt, s.position, s.velocity, s.effort, estimator.theta, False)
        before = sig.residual - sig.residual.mean(axis=0)
        after = sig.residual + sig.correction - estimator.r_tare
        t = stamps - stamps[0]
        fig, axes = plt.subplots(model.n, 1, sharex=True, figsize=(9, 1.6 * model.n + 1))
        for i, ax in enumerate(np.atleast_1d(axes)):
            ax.plot(t, before[:, i], color='0.6', lw=0.8, label='nominal URDF (tared)')
            ax.plot(t, after[:, i], color='tab:red', lw=0.8, label='calibrated')
            ax.set_ylabel(f'{model.joint_names[i]}\n[N m]', fontsize=8)
            ax.grid(True, alpha=0.3)
        np.atleast_1d(axes)[0].legend(loc='upper right', fontsize=8)
        np.atleast_1d(axes)[0].set_title('joint residual (model - measured), free motion')
        np.atleast_1d(axes)[-1].set_xlabel('time [s]')
        fig.tight_layout()
        paths.append(plot_paths(directory, len(states))[k])
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def run(ns: argparse.Namespace, progress: Progress) -> dict[str, Any]:
    """Calibrate as the options say; return the report (UsageError / BagError on bad input)."""
    from ssarm_force_estimator.estimation import make_estimator
    from ssarm_force_estimator.estimation.calibration_file import (
        CalibrationFileError,
        calibration_parameters,
        write_calibration_file,
    )

    if ns.output.exists() and not ns.force:
        raise UsageError(f'{ns.output} exists; pass --force to overwrite it')
    if ns.output.is_dir():
        raise UsageError(f'{ns.output} is a directory, not a file')
    if ns.plots is not None and not ns.force:
        existing = [p for p in plot_paths(ns.plots, len(ns.bags)) if p.exists()]
        if existing:
            raise UsageError(f'{existing[0]} exists; pass --force to overwrite it')
    model, config = load_setup(ns.urdf, ns.base_link, ns.tip_link, ns.params_file, None)
    try:
        config = _free_config(config)
        estimator = make_estimator(model, config)
    except ValueError as exc:
        raise UsageError(f'estimator: {one_line(exc)}') from None
    if estimator.regressor is None:
        raise UsageError('calibration_terms is empty: nothing to calibrate')
    started = time.perf_counter()
    topic = ns.joint_states_topic or config.input_topic
    states = [read_free_bag(bag, topic, ns.truth_topic, model.joint_names, progress)
              for bag in ns.bags]
    ranges, speed = motion_summary([s.position for s in states], [s.velocity for s in states])
    if not np.any(ranges >= MIN_RANGE):
        bags = ', '.join(str(b) for b in ns.bags)
        raise BagError(f'{bags}: too little motion (no joint moved {MIN_RANGE} rad): move '
                       f'every joint through its range, free of contact')
    calibrate_states(estimator, states, progress)
    progress.done()
    if estimator.calibration_message or not estimator.calibrated:
        bags = ', '.join(str(b) for b in ns.bags)
        raise BagError(f'{bags}: {estimator.calibration_message or "nothing calibrated"}')
    report = build_report(estimator, ns.bags, ranges, speed, time.perf_counter() - started)
    comment = (f'Fitted by ssarm_calibrate on {", ".join(str(b) for b in ns.bags)} '
               f'({report["samples"]} samples); chain {report["chain"]}.\n'
               'Residual RMS before / after [N m]: ' + ' '.join(
                   f'{b:.3g}/{a:.3g}' for b, a in zip(report['residual_rms_before_nm'],
                                                      report['residual_rms_after_nm'],
                                                      strict=True)))
    try:
        write_calibration_file(ns.output, calibration_parameters(estimator), comment,
                               force=ns.force)
    except CalibrationFileError as exc:
        raise UsageError(str(exc)) from None
    report['output'] = str(ns.output)
    if ns.plots is not None:
        report['plots'] = [str(p) for p in write_plots(estimator, states, ns.plots)]
    return report


def main(args: list[str] | None = None) -> int:
    """Calibrate; print the report (or JSON) and write the calibration file."""
    ns = build_parser().parse_args(args)
    progress = Progress(not ns.quiet, 'ssarm_calibrate')

    def fail(text: str, code: int) -> int:
        progress.done()
        print(f'ssarm_calibrate: {text}', file=sys.stderr)
        return code

    try:
        report = run(ns, progress)
    except UsageError as exc:
        return fail(str(exc), 2)
    except (BagError, MessageError) as exc:
        return fail(str(exc), 1)
    except KeyboardInterrupt:
        return fail('interrupted', 130)
    except Exception as exc:
        return fail(f'unexpected error: {type(exc).__name__}: {one_line(exc)}', 1)
    print(format_report(report))
    print(f'wrote {report["output"]} (load: ssarm_estimator --ros-args --params-file '
          f'{report["output"]}; ssarm_evaluate BAG --params-file {report["output"]})')
    if ns.json:
        print(json.dumps(_json_safe(report), sort_keys=True))
    return 0


if __name__ == '__main__':
    sys.exit(main())
