"""The closed-loop wiping demo (make demo): hold 2 N on the table with each feedback source.

Runs the node graph (ssarm_sim in lockstep, ssarm_estimator, ssarm_impedance) in this process on
one executor, once per feedback source (none, ft_sensor, estimated), records the ground-truth
wrench, the estimate and the force reference, and judges each run by the ground truth while
wiping (from 1 s after the first contact to 1 s before lift-off): mean contact force, RMS error
against the desired force, whether the tool ever left the table, and the estimator's RMSE.
Prints the summary table and writes one PNG per run (contact force: truth, estimate, desired)
into the results folder it names.

`--cases a b c d` (`make demo-cases`) runs the paper's disturbance cases instead: the simulator
gets config/case_<x>.yaml after config/sim.yaml, once per feedback source (ft_sensor and
estimated by default), and the table gets a case column. `--sim-params-file`,
`--estimator-params-file` and `--impedance-params-file` add params files after a node's
config/*.yaml (as ssarm_bringup does), e.g. `--estimator-params-file
config/estimator_wiping.yaml`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from ssarm_force_estimator.node_runtime import make_executor
from ssarm_force_estimator.resources import config_dir
from ssarm_graph.bringup import graph, make_nodes

DEFAULT_OUTPUT = Path('results') / 'wiping_demo'
PAPER_ERROR_PERCENT = 4.15
STRETCH_ERROR_PERCENT = 2.0
CASES = ('a', 'b', 'c', 'd')  # config/case_<x>.yaml: the paper's disturbance cases (Table 2)
MARGIN = 1.0  # s cut after the first contact and before lift-off
CALIBRATION_DURATION = 20.0  # s of free motion the estimator is calibrated on (--calibrate)
CALIBRATION_SEED_OFFSET = 100  # the free run's seed: the task's plus this (another noise draw)


@dataclass
class Trace:
    """Time series gathered from the topics of one run, keyed by sim-time stamps."""

    truth: dict[float, np.ndarray] = field(default_factory=dict)
    estimate: dict[float, np.ndarray] = field(default_factory=dict)
    desired: dict[float, float] = field(default_factory=dict)
    phases: list[tuple[float, str]] = field(default_factory=list)
    last_stamp: float = 0.0

    @property
    def phase(self) -> str:
        """The latest phase reported by the controller."""
        return self.phases[-1][1] if self.phases else ''


@dataclass
class Result:
    """What the demo reports for one feedback source."""

    feedback: str
    mode: str
    final_phase: str
    window: tuple[float, float] | None
    case: str = ''   # disturbance case (a..d) or '' for the simulator's defaults
    mean_force: float = float('nan')
    rms_error: float = float('nan')
    min_force: float = float('nan')
    lost_contact_samples: int = 0
    estimator_rmse_z: float = float('nan')
    estimator_rmse_norm: float = float('nan')
    sim_time: float = 0.0
    wall_time: float = 0.0
    plot: Path | None = None

    @property
    def rms_percent(self) -> float:
        """RMS contact-force error in percent of the desired force."""
        return 100.0 * self.rms_error / 2.0


def _stamp(header: Any) -> float:
    return round(header.stamp.sec + 1e-9 * header.stamp.nanosec, 6)


def collector(context: Any, trace: Trace) -> Any:
    """Return a node that fills `trace` from the ground truth, estimate, reference and phase."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    node = Node('wiping_demo', context=context)
    deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def force(msg: Any) -> np.ndarray:
        f = msg.wrench.force
        return np.array([f.x, f.y, f.z])

    def on_truth(msg: Any) -> None:
        stamp = _stamp(msg.header)
        trace.truth[stamp] = force(msg)
        trace.last_stamp = max(trace.last_stamp, stamp)

    def on_estimate(msg: Any) -> None:
        trace.estimate[_stamp(msg.header)] = force(msg)

    def on_desired(msg: Any) -> None:
        trace.desired[_stamp(msg.header)] = msg.wrench.force.z

    def on_state(msg: Any) -> None:
        # Published just before the command of the JointState that follows the last truth.
        trace.phases.append((trace.last_stamp, msg.data))

    node.create_subscription(WrenchStamped, '/ft_sensor/wrench', on_truth, deep)
    node.create_subscription(WrenchStamped, '/estimated_wrench', on_estimate, deep)
    node.create_subscription(WrenchStamped, '/ssarm_impedance/desired_wrench', on_desired, deep)
    node.create_subscription(String, '/ssarm_impedance/state', on_state, latched)
    return node


def run_case(feedback: str, mode: str = 'admittance', max_sim_time: float = 40.0,
             impedance_overrides: dict[str, Any] | None = None,
             sim_overrides: dict[str, Any] | None = None,
             estimator_overrides: dict[str, Any] | None = None,
             params_files: dict[str, list[Path]] | None = None) -> tuple[Trace, float]:
    """Run the graph until the task is done (or fails, or max_sim_time); return the trace.

    `params_files` maps a node name (ssarm_sim, ssarm_estimator, ssarm_impedance) to params
    files read after its config/*.yaml, e.g. {'ssarm_sim': [config_dir() / 'case_b.yaml']}.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    trace = Trace()
    nodes: list[Any] = []
    start = time.perf_counter()
    try:
        specs = graph(feedback, sim_overrides=sim_overrides,
                      estimator_overrides=estimator_overrides,
                      impedance_overrides={'mode': mode, **(impedance_overrides or {})},
                      extra_params_files=params_files)
        watcher = collector(context, trace)
        nodes = [watcher, *make_nodes(specs, context)]
        executor = make_executor('events', context)
        for node in nodes:
            executor.add_node(node)
        end_at = None
        while trace.last_stamp < max_sim_time:
            executor.spin_once(timeout_sec=0.05)
            if end_at is None and trace.phase in ('done', 'error'):
                end_at = trace.last_stamp + 0.2
            if end_at is not None and trace.last_stamp >= end_at:
                break
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return trace, time.perf_counter() - start


def calibrate_estimator(sim_files: list[Path], estimator_files: list[Path], path: Path,
                        duration: float = CALIBRATION_DURATION,
                        seed_offset: int = CALIBRATION_SEED_OFFSET) -> Path:
    """Fit the estimator on a free-motion run of the simulated arm; write its calibration file.

    What a user does once per arm with `ssarm_calibrate` (docs/calibration.md): the simulator
    core runs the `free` scenario (the paper trajectory, nothing touched) with the same params
    files as the task (so the same arm, friction and backlash) and another seed; the estimator,
    configured as the task's, learns with `calibrating` on over those samples; what it learned
    goes to `path`, a params file to load after the estimator's others.
    """
    from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
    from ssarm_force_estimator.estimation.calibration_file import (
        calibration_parameters,
        write_calibration_file,
    )
    from ssarm_force_estimator.model import RobotModel
    from ssarm_force_estimator.params_file import read_node_params
    from ssarm_sim.simulator import SimConfig, Simulator

    root = config_dir()
    base = SimConfig.from_yaml(root / 'sim.yaml', *sim_files)
    sim_config = SimConfig.from_yaml(root / 'sim.yaml', *sim_files,
                                     overrides={'scenario': 'free',
                                                'seed': base.seed + seed_offset})
    sim = Simulator(sim_config)
    try:
        steps = [sim.step() for _ in range(round(duration / sim_config.dt))]
    finally:
        sim.close()
    params: dict[str, Any] = {}
    for file in (root / 'estimator.yaml', *estimator_files):
        params.update(read_node_params(file, 'ssarm_estimator'))
    config = EstimatorConfig.from_dict(params)
    model = RobotModel.from_urdf(config.urdf or str(root / 'ssarm3.urdf'), config.base_link,
                                 config.tip_link)
    estimator = make_estimator(model, config.replace(calibration='manual', calibrating=False,
                                                     calibration_file=''))
    estimator.set_calibrating(True)
    estimator.update_batch(np.array([s.t for s in steps]), np.array([s.q for s in steps]),
                           np.array([s.qd for s in steps]), np.array([s.effort for s in steps]))
    estimator.set_calibrating(False)
    if estimator.calibration_message or not estimator.calibrated:
        raise RuntimeError(f'free-motion calibration failed: '
                           f'{estimator.calibration_message or "nothing calibrated"}')
    comment = (f'Fitted by ssarm_graph.wiping_demo on {duration:g} s of the simulator\'s free '
               f'scenario (seed {sim_config.seed}; sim params: '
               f'{", ".join(str(f) for f in sim_files) or "config/sim.yaml"})')
    return write_calibration_file(path, calibration_parameters(estimator), comment)


def evaluate(trace: Trace, feedback: str, mode: str, desired_force: float = 2.0) -> Result:
    """Judge a run by the ground truth inside the wiping window."""
    final = trace.phase
    result = Result(feedback=feedback, mode=mode, final_phase=final, window=None,
                    sim_time=trace.last_stamp)
    stamps = np.array(sorted(trace.truth))
    if stamps.size == 0:
        return result
    truth = np.array([trace.truth[s] for s in stamps])
    touching = np.nonzero(truth[:, 2] > 0.0)[0]
    lift = [t for t, phase in trace.phases if phase == 'lift']
    if touching.size == 0 or not lift:
        return result
    window = (float(stamps[touching[0]]) + MARGIN, lift[0] - MARGIN)
    result.window = window
    inside = (stamps >= window[0]) & (stamps <= window[1])
    if not np.any(inside):
        return result
    fz = truth[inside, 2]
    result.mean_force = float(np.mean(fz))
    result.rms_error = float(np.sqrt(np.mean((fz - desired_force) ** 2)))
    result.min_force = float(np.min(fz))
    result.lost_contact_samples = int(np.sum(fz <= 0.0))
    common = [s for s in stamps[inside] if s in trace.estimate]
    if common:
        est = np.array([trace.estimate[s] for s in common])
        ref = np.array([trace.truth[s] for s in common])
        result.estimator_rmse_z = float(np.sqrt(np.mean((est[:, 2] - ref[:, 2]) ** 2)))
        result.estimator_rmse_norm = float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
    return result


def plot(trace: Trace, result: Result, path: Path, desired_force: float = 2.0) -> Path:
    """Write the contact force over time (truth, estimate, desired) as a PNG."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True,
                                      gridspec_kw={'height_ratios': [3, 1.3]})
    stamps = np.array(sorted(trace.truth))
    truth = np.array([trace.truth[s][2] for s in stamps])
    est_t = np.array(sorted(trace.estimate))
    est = np.array([trace.estimate[s][2] for s in est_t])
    des_t = np.array(sorted(trace.desired))
    des = np.array([trace.desired[s] for s in des_t])
    top.plot(stamps, truth, color='black', lw=1.0, label='ground truth (F/T sensor)')
    if est_t.size:
        top.plot(est_t, est, color='tab:orange', lw=0.8, alpha=0.85, label='estimated (JTS)')
    if des_t.size:
        top.plot(des_t, des, color='tab:green', lw=1.2, ls='--', label='desired')
    if result.window:
        for ax in (top, bottom):
            ax.axvspan(*result.window, color='tab:blue', alpha=0.08)
    top.set_ylabel('normal contact force F_z [N]')
    top.set_ylim(-0.5, max(4.0, float(np.max(truth, initial=0.0)) * 1.1))
    law = 'position only' if result.feedback == 'none' else result.mode
    case = f'case {result.case.upper()}, ' if result.case else ''
    title = (f'{case}feedback = {result.feedback} ({law}): mean {result.mean_force:.3f} N, '
             f'RMS error {result.rms_error:.4f} N ({result.rms_percent:.2f} %)')
    top.set_title(title)
    top.legend(loc='lower center', fontsize=8, ncol=3)
    if result.window:
        inside = (stamps >= result.window[0]) & (stamps <= result.window[1])
        bottom.plot(stamps[inside], truth[inside] - desired_force, color='black', lw=0.8)
        bottom.axhline(0.0, color='tab:green', lw=0.8, ls='--')
    bottom.set_ylabel('F_z - F_d [N]')
    bottom.set_xlabel('sim time [s]  (shaded: evaluation window)')
    for t, phase in trace.phases:
        top.axvline(t, color='grey', lw=0.5, alpha=0.5)
        top.text(t, top.get_ylim()[1] * 0.97, phase, rotation=90, fontsize=6, va='top',
                 color='grey')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(results: list[Result]) -> str:
    """Return the summary table (with a case column when a run has a disturbance case)."""
    cases = any(r.case for r in results)
    head = (('case  ' if cases else '') +
            f'{"feedback":<12}{"mode":<12}{"end":<7}{"mean F [N]":>11}{"RMS err [N]":>13}'
            f'{"RMS err [%]":>13}{"min F [N]":>11}{"lost":>6}{"est RMSE Fz":>13}'
            f'{"est RMSE |F|":>14}{"window [s]":>15}{"wall [s]":>10}')
    lines = [head, '-' * len(head)]
    for r in results:
        window = f'{r.window[0]:.1f}-{r.window[1]:.1f}' if r.window else '-'
        mode = '-' if r.feedback == 'none' else r.mode
        lines.append(
            (f'{r.case.upper() or "-":<6}' if cases else '') +
            f'{r.feedback:<12}{mode:<12}{r.final_phase:<7}{r.mean_force:>11.3f}'
            f'{r.rms_error:>13.4f}{r.rms_percent:>13.2f}{r.min_force:>11.3f}'
            f'{r.lost_contact_samples:>6d}{r.estimator_rmse_z:>13.4f}'
            f'{r.estimator_rmse_norm:>14.4f}{window:>15}{r.wall_time:>10.1f}')
    return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the demo."""
    parser = argparse.ArgumentParser(prog='wiping_demo', description=__doc__.split('\n')[0])
    parser.add_argument('--output', type=Path, default=DEFAULT_OUTPUT,
                        help=f'results folder for the plots (default {DEFAULT_OUTPUT})')
    parser.add_argument('--feedback', nargs='+', default=None,
                        choices=['none', 'ft_sensor', 'estimated'],
                        help='feedback sources to run (default: none ft_sensor estimated; '
                             'with --cases: ft_sensor estimated)')
    parser.add_argument('--cases', nargs='*', choices=CASES, default=None, metavar='CASE',
                        help='run the disturbance cases (config/case_<x>.yaml after '
                             'config/sim.yaml; no CASE: all of a b c d) instead of the '
                             'simulator defaults')
    for node in ('sim', 'estimator', 'impedance'):
        parser.add_argument(f'--{node}-params-file', action='append', type=Path, default=[],
                            metavar='FILE',
                            help=f'params file for ssarm_{node} read after '
                                 f'config/{node}.yaml (repeatable)')
    parser.add_argument('--calibrate', action='store_true',
                        help='calibrate the estimator first on a free-motion run of the same '
                             f'simulated arm ({CALIBRATION_DURATION:g} s of the free scenario, '
                             'as ssarm_calibrate would; one per case) and load that file')
    parser.add_argument('--paper', action='store_true',
                        help='also run eq. 41 as printed (mode paper) with estimated feedback')
    parser.add_argument('--strokes', type=int, default=None,
                        help='number of wiping strokes (default: config/impedance.yaml)')
    parser.add_argument('--table-offset', type=float, default=0.0, metavar='METRES',
                        help='raise the simulated table by this much; the controller keeps its '
                             'nominal table.height (robustness to a badly known surface)')
    return parser


def case_file(case: str) -> Path:
    """Return config/case_<case>.yaml (the simulator's parameters of a disturbance case)."""
    return config_dir() / f'case_{case}.yaml'


def main(args: list[str] | None = None) -> int:
    """Run the demo; exit status 1 if a run did not finish its task (or had no contact)."""
    ns = build_parser().parse_args(sys.argv[1:] if args is None else args)
    overrides = {} if ns.strokes is None else {'wipe.strokes': ns.strokes}
    sim_overrides = None
    if ns.table_offset:
        from ssarm_sim.config import SimConfig
        x, y, z = SimConfig.from_yaml(config_dir() / 'sim.yaml').table_position
        sim_overrides = {'table_position': [x, y, z + ns.table_offset]}
    cases = [''] if ns.cases is None else list(ns.cases or CASES)
    feedbacks = ns.feedback or (['none', 'ft_sensor', 'estimated'] if ns.cases is None
                                else ['ft_sensor', 'estimated'])
    for path in (*ns.sim_params_file, *ns.estimator_params_file, *ns.impedance_params_file):
        if not path.is_file():
            print(f'wiping_demo: params file {path} not found', file=sys.stderr)
            return 2
    runs = [(case, feedback, 'admittance') for case in cases for feedback in feedbacks]
    if ns.paper:
        runs += [(case, 'estimated', 'paper') for case in cases]
    results = []
    calibrated: set[str] = set()
    started = time.perf_counter()
    for case, feedback, mode in runs:
        label = f'case {case.upper()} ' if case else ''
        print(f'wiping_demo: running {label}feedback={feedback} mode={mode} ...', flush=True)
        files = {'ssarm_sim': [*([case_file(case)] if case else []), *ns.sim_params_file],
                 'ssarm_estimator': list(ns.estimator_params_file),
                 'ssarm_impedance': list(ns.impedance_params_file)}
        if ns.calibrate and feedback == 'estimated':
            calibration = ns.output / f'calibration_{case or "default"}.yaml'
            if case not in calibrated:
                print(f'wiping_demo: calibrating the estimator on a free-motion run '
                      f'({label.strip() or "default arm"}) ...', flush=True)
                calibrate_estimator(files['ssarm_sim'], files['ssarm_estimator'], calibration)
                calibrated.add(case)
            files['ssarm_estimator'].append(calibration)
        trace, wall = run_case(feedback, mode, impedance_overrides=overrides,
                               sim_overrides=sim_overrides, params_files=files)
        result = evaluate(trace, feedback, mode)
        result.case = case
        result.wall_time = wall
        name = feedback if mode == 'admittance' else f'{feedback}_{mode}'
        if case:
            name = f'case_{case}_{name}'
        result.plot = plot(trace, result, ns.output / f'contact_force_{name}.png')
        results.append(result)
        print(f'wiping_demo: {label}{feedback}/{mode}: phase {result.final_phase}, '
              f'{trace.last_stamp:.1f} s of sim time in {wall:.1f} s', flush=True)
    print()
    offset = f' (table raised by {ns.table_offset * 1000:g} mm)' if ns.table_offset else ''
    extra = [str(p) for p in (*ns.sim_params_file, *ns.estimator_params_file,
                              *ns.impedance_params_file)]
    also = f' (with {", ".join(extra)})' if extra else ''
    print(f'Wiping task{offset}{also}, desired normal force 2 N, judged by the ground truth '
          'from 1 s after the first contact to 1 s before lift-off:')
    print(table(results))
    print(f'goal with estimated feedback: RMS error <= {PAPER_ERROR_PERCENT} % of 2 N (paper), '
          f'stretch {STRETCH_ERROR_PERCENT} %; the tool never loses contact (lost = 0).')
    if ns.cases is not None:
        print(f'goal with ft_sensor feedback in every case: RMS error <= '
              f'{STRETCH_ERROR_PERCENT} % of 2 N.')
    print(f'plots: {", ".join(str(r.plot) for r in results)}')
    print(f'wiping_demo: {len(results)} runs in {time.perf_counter() - started:.0f} s')
    failed = [r for r in results if r.final_phase != 'done' or r.window is None]
    for r in failed:
        label = f'case {r.case.upper()} ' if r.case else ''
        why = ''
        if r.window is None and r.final_phase == 'done':
            why = ' with nothing to judge (no contact with the table before lift-off)'
        print(f'wiping_demo: the {label}{r.feedback}/{r.mode} run ended in phase '
              f'{r.final_phase!r}{why}', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
