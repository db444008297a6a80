"""Reproduce the paper's Table 2 and Figs. 5-11 (and the wiping comparison): docs/results.md.

Usage: .venv/bin/python benchmarks/reproduce_paper.py [--duration 20] [--seed 1]
       [--cases a b c d] [--no-wiping] [--bags results/paper_bags] [--docs docs]

For each disturbance case A-D (config/case_*.yaml over config/sim.yaml, scenario `paper`) the
simulator core is run for `--duration` s and written straight into a rosbag2 (mcap) with the
topics ssarm_sim publishes (/joint_states with the JTS efforts, /ft_sensor/wrench the ground
truth): the same messages as recording the ssarm_sim node, without pacing a ROS graph in real
time. Each bag is then scored for every estimation method with evaluate_bag, the code path of
`ssarm_evaluate BAG --method M` (default settings, 0.3 s settling window). The wiping comparison
runs the ROS node graph of ssarm_graph/wiping_demo.py (sim in lockstep,
estimator, impedance controller) once per feedback source. Writes docs/results.md and the PNGs
in docs/figures/.
"""

from __future__ import annotations

import argparse
import datetime
import os
from pathlib import Path
import platform
import sys
import time
from typing import Any
import warnings

# The wiping comparison runs ROS nodes: keep their traffic on this machine.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
CASES = {
    'a': 'Gaussian disturbance torques',
    'b': 'Gaussian + LuGre friction',
    'c': 'Gaussian + backlash (dead zone)',
    'd': 'Gaussian + friction + backlash',
}
# Table 2 of the paper: percentage error (%) and RMSE per case.
PAPER_TABLE2 = {'a': (1.72, 0.1541), 'b': (2.48, 0.2538), 'c': (2.63, 0.2913),
                'd': (3.27, 0.3712)}
METHOD_NOTES = {
    'sise': 'well-posed SISE: force increment through J^T, m = 3 < n',
    'kalman': ('Kalman filter of joint velocity and wrench on the arm dynamics and the '
               'unfiltered compensated residual'),
    'momentum_observer': 'generalised-momentum observer, the usual baseline',
    'paper': 'Algorithm 1 as printed, made computable with the pseudo-inverse; singular, '
             'see the README',
}
PAPER_WIPING_ERROR = 4.15  # %, impedance control on the estimated force, 2 N desired
FIGURE_DPI = 100


def run_cases(cases: list[str], duration: float, seed: int, bags: Path,
              methods: tuple[str, ...], params_file: Path | None
              ) -> dict[str, dict[str, Any]]:
    """Simulate, write and evaluate every case; return {case: {method: Evaluation}}."""
    from ssarm_force_estimator.tools.evaluate import evaluate_bag
    from ssarm_graph.sim_bag import simulate, write_bag
    from ssarm_sim.simulator import SimConfig

    results: dict[str, dict[str, Any]] = {}
    for case in cases:
        config = SimConfig.from_yaml(CONFIG / 'sim.yaml', CONFIG / f'case_{case}.yaml',
                                     overrides={'scenario': 'paper', 'seed': seed})
        started = time.perf_counter()
        data = simulate(config, duration)
        bag = bags / f'case_{case}'
        write_bag(bag, data['stamps_ns'], tuple(data['names']), data['q'], data['qd'],
                  data['effort'], data['wrench'], force=True)
        # Free motion of the same case (no force, another seed) for the free-motion
        # calibration a user runs before contact.
        free_config = SimConfig.from_yaml(CONFIG / 'sim.yaml', CONFIG / f'case_{case}.yaml',
                                          overrides={'scenario': 'free', 'seed': seed + 100})
        free = simulate(free_config, duration)
        free_bag = bags / f'case_{case}_free'
        write_bag(free_bag, free['stamps_ns'], tuple(free['names']), free['q'], free['qd'],
                  free['effort'], free['wrench'], force=True)
        print(f'case {case.upper()}: simulated and wrote {bag} in '
              f'{time.perf_counter() - started:.1f} s', file=sys.stderr, flush=True)
        results[case] = {}
        for method in methods:
            with warnings.catch_warnings():
                warnings.simplefilter('ignore', UserWarning)  # the paper method's rank warning
                evaluation = evaluate_bag(bag, method=method, params_file=params_file,
                                          calibration_bag=free_bag)
            results[case][method] = evaluation
            m = evaluation.metrics
            print(f'  {method:<18} RMSE {m["rmse_n"]:8.4f} N   {m["percentage_error"]:8.2f} %',
                  file=sys.stderr, flush=True)
    return results


def trace_of_p(bag: Path, methods: tuple[str, ...], samples: int, params_file: Path | None
               ) -> dict[str, np.ndarray]:
    """trace(P_k^x) over the first `samples` JointStates, per method whose filter exposes P."""
    from ssarm_force_estimator.cdr import decode_joint_states
    from ssarm_force_estimator.estimation import make_estimator
    from ssarm_force_estimator.tools.evaluate import Progress, load_setup, read_bag

    model, base_config = load_setup(None, None, None, params_file, None)
    raws, _, _ = read_bag(bag, '/joint_states', None, Progress(False))
    states = decode_joint_states(raws[:samples], model.joint_names)
    out: dict[str, np.ndarray] = {}
    for method in methods:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', UserWarning)
            estimator = make_estimator(model, base_config.replace(method=method))
        holder = getattr(estimator, 'filter', None) or getattr(estimator, 'algorithm', None)
        if holder is None or not hasattr(holder, 'p'):
            continue
        traces = np.full(len(states.stamps), np.nan)
        for k in range(len(states.stamps)):
            estimator.update(states.stamps[k] * 1e-9, states.position[k], states.velocity[k],
                             states.effort[k])
            p = getattr(holder, 'p', None)
            if p is not None:
                traces[k] = float(np.trace(p))
        out[method] = traces
    return out


def plot_case(case: str, evaluations: dict[str, Any], path: Path) -> None:
    """Figs. 5-8: actual and estimated force per axis for one case."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    first = next(iter(evaluations.values()))
    t = first.stamps
    colors = {'sise': 'tab:red', 'kalman': 'tab:purple', 'momentum_observer': 'tab:blue',
              'paper': 'tab:green'}
    for k, (ax, axis) in enumerate(zip(axes, 'xyz', strict=True)):
        ax.plot(t, first.truth[:, k], color='k', lw=1.4, label='actual (F/T sensor)')
        for method, evaluation in evaluations.items():
            ax.plot(t, evaluation.estimate[:, k], lw=0.7, alpha=0.8,
                    color=colors.get(method), label=f'estimated ({method})')
        ax.set_ylabel(f'F{axis} [N]')
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc='upper right', fontsize=8, ncol=3)
    axes[0].set_title(f'Case {case.upper()} ({CASES[case]}): actual vs estimated force, '
                      f'base frame')
    axes[-1].set_xlabel('time [s]')
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def plot_errors(results: dict[str, dict[str, Any]], method: str, over_time: Path,
                distribution: Path) -> None:
    """Fig. 9 (error over time) and Fig. 10 (error distributions) for one method."""
    import matplotlib.pyplot as plt

    cases = list(results)
    fig, axes = plt.subplots(len(cases), 1, sharex=True, figsize=(10, 2.2 * len(cases) + 0.8),
                             squeeze=False)
    for ax, case in zip(axes[:, 0], cases, strict=True):
        ev = results[case][method]
        error = ev.estimate[:, :3] - ev.truth[:, :3]
        for k, axis in enumerate('xyz'):
            ax.plot(ev.stamps, error[:, k], lw=0.6, label=f'e{axis}')
        ax.set_ylabel(f'case {case.upper()} [N]')
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc='upper right', ncol=3, fontsize=8)
    axes[0, 0].set_title(f'Force error (estimated - actual), method {method}')
    axes[-1, 0].set_xlabel('time [s]')
    fig.tight_layout()
    fig.savefig(over_time, dpi=FIGURE_DPI)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.4), squeeze=False)
    for ax, case in zip(axes[0], cases, strict=True):
        ev = results[case][method]
        error = ev.estimate[ev.scored, :3] - ev.truth[ev.scored, :3]
        span = max(0.5, float(np.percentile(np.abs(error), 99.5)))
        for k, axis in enumerate('xyz'):
            ax.hist(error[:, k], bins=100, range=(-span, span), histtype='step', lw=1.1,
                    density=True, label=f'e{axis}')
        ax.set_title(f'case {case.upper()}')
        ax.set_xlabel('error [N]')
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel('density')
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f'Error distributions after the 0.3 s settling window (central 99.5 %), '
                 f'method {method}')
    fig.tight_layout()
    fig.savefig(distribution, dpi=FIGURE_DPI)
    plt.close(fig)


def plot_trace(traces: dict[str, np.ndarray], path: Path) -> None:
    """Fig. 11: trace of P_k^x versus k."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for method, values in traces.items():
        ax.plot(np.arange(len(values)), values, lw=1.2, label=method)
    ax.set_xlabel('k (samples, 1 kHz)')
    ax.set_ylabel('trace(P_k^x)')
    ax.set_yscale('log')
    ax.set_title('Trace of the state error covariance P_k^x, case A')
    ax.grid(True, alpha=0.3, which='both')
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)


def run_wiping(figures: Path) -> tuple[str, list[Any]] | None:
    """Run the wiping comparison of ssarm_graph/wiping_demo.py; return its table and results."""
    try:
        from ssarm_graph import wiping_demo
    except ImportError:
        return None
    results = []
    for feedback in ('none', 'ft_sensor', 'estimated'):
        print(f'wiping: feedback {feedback} ...', file=sys.stderr, flush=True)
        trace, wall = wiping_demo.run_case(feedback, 'admittance')
        result = wiping_demo.evaluate(trace, feedback, 'admittance')
        result.wall_time = wall
        result.plot = wiping_demo.plot(trace, result, figures / f'wiping_{feedback}.png')
        results.append(result)
    return wiping_demo.table(results), results


def _shown_path(path: Path) -> str:
    """A path relative to the repository when it is inside it."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def markdown(results: dict[str, dict[str, Any]], methods: tuple[str, ...], ns: Any,
             figures: dict[str, str], wiping: tuple[str, list[Any]] | None,
             elapsed: float, default_method: str) -> str:
    """Return docs/results.md."""
    lines = [
        '# Reproduction of the paper\'s results',
        '',
        'Generated by `benchmarks/reproduce_paper.py` '
        f'(`--duration {ns.duration:g} --seed {ns.seed}`) on '
        f'{datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")}, Python '
        f'{platform.python_version()}, {elapsed:.0f} s. Regenerate with',
        '',
        '```sh',
        '.venv/bin/python benchmarks/reproduce_paper.py            # writes docs/results.md, '
        'docs/figures/',
        '```',
        '',
        '## How the numbers are made',
        '',
        f'- Each disturbance case runs the PyBullet simulator core (`ssarm_sim.simulator`, '
        f'scenario `paper`, {ns.duration:g} s at 1 kHz, seed {ns.seed}) with '
        '`config/sim.yaml` + `config/case_<x>.yaml`. Every step becomes a '
        '`sensor_msgs/JointState` (encoder q, qd; JTS effort) and a `geometry_msgs/WrenchStamped` '
        '(ground truth, base_link) in a rosbag2 (mcap, version 9), written directly from the '
        'simulator core rather than recorded from the ROS graph (same messages, no real-time '
        f'pacing). The bags are in `{_shown_path(ns.bags)}` (not committed).',
        f'- Each case also gets a free-motion bag (scenario `free`: the same trajectory, no '
        f'force, seed {ns.seed + 100}). The estimator first runs over it with its `calibrating` '
        'flag on (what a user does with the node\'s `calibrating` parameter before contact; '
        'the `paper` method has no calibration and ignores it), then over the case\'s bag.',
        '- Each bag is scored for every method by `evaluate_bag`, the code path of '
        '`ssarm_evaluate BAG --method M --calibration-bag FREE_BAG` (`update_batch`, same '
        'numbers as the node), with '
        + (f'the parameters of `{_shown_path(ns.params_file)}`'
           if ns.params_file else 'the estimator defaults')
        + ', e.g. `ssarm_evaluate ' + f'{_shown_path(ns.bags)}/case_a --method kalman '
        + f'--calibration-bag {_shown_path(ns.bags)}/case_a_free'
        + (f' --params-file {_shown_path(ns.params_file)}' if ns.params_file else '')
        + ' --json`.',
        '- RMSE = sqrt(mean |F_est - F_true|^2) over the three force components (the norm of '
        'the error vector), after the 0.3 s settling window; percentage error = 100 RMSE / '
        'max |F_true|. The paper does not define its RMSE; its force peaks near 10 N as ours '
        '(Fig. 4).',
        '- Methods: ' + '; '.join(f'`{m}` ({METHOD_NOTES.get(m, "see docs/estimator.md")})'
                                  for m in methods)
        + f'. The node\'s default is `{default_method}`.',
        '',
        '## Table 2: estimation errors per case',
        '',
    ]
    lines += ['Cells: percentage error % / RMSE [N]. Paper: its Table 2.', '',
              '| case | disturbance | paper | ' + ' | '.join(f'`{m}`' for m in methods) + ' |',
              '|---|---|---:|' + '---:|' * len(methods)]
    for case, by_method in results.items():
        paper = PAPER_TABLE2[case]
        cells = [f'{by_method[m].metrics["percentage_error"]:.2f} % / '
                 f'{by_method[m].metrics["rmse_n"]:.4f}' for m in methods]
        lines.append(f'| {case.upper()} | {CASES[case]} | {paper[0]:.2f} % / {paper[1]:.4f} | '
                     + ' | '.join(cells) + ' |')
    lines += ['', 'Per-axis RMSE x / y / z and maximum error |F_est - F_true| [N]:', '',
              '| case | ' + ' | '.join(f'`{m}`' for m in methods) + ' |',
              '|---|' + '---|' * len(methods)]
    for case, by_method in results.items():
        cells = []
        for method in methods:
            m = by_method[method].metrics
            axes = m['per_axis_rmse_n']
            cells.append(' / '.join(f'{axes[a]:.3f}' for a in 'xyz')
                         + f'; max {m["max_error_n"]:.2f}')
        lines.append(f'| {case.upper()} | ' + ' | '.join(cells) + ' |')
    first = next(iter(results.values()))
    samples = next(iter(first.values())).metrics['samples']
    lines += ['', f'{samples} scored samples per case.', '']
    if default_method in methods:
        ours = [by_method[default_method].metrics['percentage_error']
                for by_method in results.values()]
        theirs = [PAPER_TABLE2[case][0] for case in results]
        lines += [f'Summary: with the configured method `{default_method}` the percentage error '
                  f'is {min(ours):.2f}-{max(ours):.2f} % over cases '
                  f'{", ".join(c.upper() for c in results)}; the paper reports '
                  f'{min(theirs):.2f}-{max(theirs):.2f} %. The paper\'s simulation runs '
                  '"inaccurate dynamic models" but states neither their error nor its sensor '
                  'noise; ours has ~10 % mass and inertia error, COM shifts, encoder '
                  'quantisation and JTS noise '
                  '(config/sim.yaml).', '']

    lines += ['## Figures', '']
    for case in results:
        key = f'case_{case}'
        lines += [f'### Case {case.upper()} ({CASES[case]}): estimated vs actual force '
                  f'(Fig. {5 + "abcd".index(case)})', '', f'![case {case}]({figures[key]})', '']
    lines += [f'### Error over time (Fig. 9), method `{default_method}`', '',
              f'![error]({figures["error_over_time"]})', '',
              f'### Error distributions (Fig. 10), method `{default_method}`', '',
              f'![distribution]({figures["error_distribution"]})', '']
    if 'trace_p' in figures:
        lines += ['### Trace of P_k^x (Fig. 11)', '',
                  'Per-sample `update` on the first samples of case A; P^x is the filter\'s '
                  'state error covariance. For `paper` it settles at R_v + 2 R_w as eq. 24 '
                  'says (no filtering).', '', f'![trace]({figures["trace_p"]})', '']
    else:
        lines += ['### Trace of P_k^x (Fig. 11)', '',
                  'Not produced: no method exposes P^x.', '']
    lines += ['## Wiping task (Fig. 14, section 4)', '']
    if wiping is None:
        lines += ['Not run (`--no-wiping`, or the wiping demo is not available).', '']
    else:
        table, runs = wiping
        lines += [f'Position-based impedance control holding 2 N on the table '
                  f'(`ssarm_graph/wiping_demo.py`: ssarm_sim in lockstep, '
                  f'ssarm_estimator and ssarm_impedance as ROS nodes in one process, topics '
                  f'collected in-process, no bag recorded); judged by the ground truth from '
                  f'1 s after the first contact to 1 s before '
                  f'lift-off. Paper: about {PAPER_WIPING_ERROR} % error with the estimated '
                  'force.', '', '```', table, '```', '']
        for r in runs:
            if r.plot is not None:
                rel = Path(r.plot).relative_to(Path(ns.docs))
                lines += [f'Contact force, feedback `{r.feedback}`:', '',
                          f'![{r.feedback}]({rel})', '']
    return '\n'.join(lines) + '\n'


def main() -> int:
    """Run everything and write the page."""
    from ssarm_force_estimator.estimation import METHODS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=20.0, help='seconds per case')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--cases', nargs='+', default=list(CASES), choices=list(CASES))
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    parser.add_argument('--no-wiping', action='store_true')
    parser.add_argument('--trace-samples', type=int, default=3000)
    parser.add_argument('--params-file', type=Path, default=None,
                        help='estimator params file (default: config/estimator.yaml if present)')
    parser.add_argument('--bags', type=Path, default=REPO / 'results' / 'paper_bags')
    parser.add_argument('--docs', type=Path, default=REPO / 'docs')
    ns = parser.parse_args()

    import matplotlib

    matplotlib.use('Agg')
    started = time.perf_counter()
    methods = tuple(ns.methods)
    figures_dir = ns.docs / 'figures'
    figures_dir.mkdir(parents=True, exist_ok=True)
    ns.bags.mkdir(parents=True, exist_ok=True)
    if ns.params_file is None and (CONFIG / 'estimator.yaml').is_file():
        ns.params_file = CONFIG / 'estimator.yaml'
    results = run_cases(ns.cases, ns.duration, ns.seed, ns.bags, methods, ns.params_file)

    figures: dict[str, str] = {}
    shown = tuple(m for m in methods if m != 'paper') or methods
    for case, by_method in results.items():
        name = f'case_{case}_force.png'
        plot_case(case, {m: by_method[m] for m in shown}, figures_dir / name)
        figures[f'case_{case}'] = f'figures/{name}'
    from ssarm_force_estimator.tools.evaluate import load_setup

    default = load_setup(None, None, None, ns.params_file, None)[1].method
    default = default if default in methods else methods[0]
    plot_errors(results, default, figures_dir / 'error_over_time.png',
                figures_dir / 'error_distribution.png')
    figures['error_over_time'] = 'figures/error_over_time.png'
    figures['error_distribution'] = 'figures/error_distribution.png'
    if 'paper' in methods:
        case = next(iter(results))
        plot_case(case, {'paper': results[case]['paper']},
                  figures_dir / f'case_{case}_paper_method.png')
    traces = trace_of_p(ns.bags / f'case_{ns.cases[0]}', methods, ns.trace_samples,
                        ns.params_file)
    if traces:
        plot_trace(traces, figures_dir / 'trace_p.png')
        figures['trace_p'] = 'figures/trace_p.png'
    wiping = None if ns.no_wiping else run_wiping(figures_dir)
    page = markdown(results, methods, ns, figures, wiping, time.perf_counter() - started,
                    default)
    (ns.docs / 'results.md').write_text(page)
    print(page)
    print(f'wrote {ns.docs / "results.md"} and {figures_dir}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
