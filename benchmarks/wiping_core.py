"""The wiping task without ROS: simulator, estimator and controller in lockstep, per case and seed.

The node graph (`make demo-cases`, `python -m ssarm_graph.wiping_demo`) passes the same
samples through DDS; this loop calls the same ROS-free cores directly (the simulator core, the
estimator, `ImpedanceController.step`), with the same params files and the same judge
(`wiping_demo.evaluate`), so a change to the estimator or the controller is measured over
cases and seeds in seconds per run. The node graph gives the same numbers for the same
calibration file (checked to 1e-6 N on case A, docs/impedance.md); it is what `make demo-cases`
reports.

    python benchmarks/wiping_core.py --cases a b c d --feedback ft_sensor estimated --seeds 0 1 2
    python benchmarks/wiping_core.py --cases b --feedback estimated \
        --impedance '{"admittance.estimated_damping": 600.0}' --estimator '{"stiction_weight": 0}'

With `--feedback estimated` each case's estimator is first calibrated on 20 s of the `free`
scenario of the same arm (as `make demo-cases` does; files in --calibration-dir, reused when
present: delete them after a calibration change, or pass a new directory).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from ssarm_force_estimator.estimation import EstimatorConfig, make_estimator
from ssarm_force_estimator.estimation.calibration_file import apply_calibration_file
from ssarm_force_estimator.model import RobotModel
from ssarm_force_estimator.resources import config_dir
from ssarm_graph import wiping_demo
from ssarm_graph.bringup import graph, merged_params
from ssarm_impedance.config import ImpedanceConfig
from ssarm_impedance.controller import ImpedanceController
from ssarm_sim.simulator import SimConfig, Simulator


def _flat(values: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested params (a params file's sections) as dotted ROS parameter names."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(_flat(value, f'{prefix}{key}.'))
        else:
            out[prefix + key] = value
    return out


@dataclass
class Rig:
    """The lockstep parts of one run: simulator, calibrated estimator, controller config."""

    sim: Simulator
    sim_config: SimConfig
    estimator: Any
    model: RobotModel
    config: ImpedanceConfig

    def step(self, command: Any, trace: wiping_demo.Trace) -> tuple[Any, Any]:
        """Step the simulator and the estimator once; record truth and estimate in trace."""
        sample = self.sim.step(command)
        estimate = self.estimator.update(sample.t, sample.q, sample.qd, sample.effort)
        trace.truth[sample.t] = sample.wrench[:3].copy()
        trace.estimate[sample.t] = estimate.wrench[:3].copy()
        trace.last_stamp = sample.t
        return sample, estimate

    def close(self) -> None:
        """Close the simulator and the estimator's worker, if it has one."""
        self.sim.close()
        close = getattr(self.estimator, 'close', None)
        if close is not None:
            close()


def calibration(case: str, seed: int | None, directory: Path, sim_files: list[Path]) -> Path:
    """The free-motion calibration file of this case and seed, fitted once per directory."""
    path = directory / f'calibration_{case or "default"}_{seed}.yaml'
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        seed_files = sim_files
        if seed is not None:   # the calibration run's seed follows the task's
            seed_file = path.with_suffix('.sim.yaml')
            seed_file.write_text(f'/**:\n  ros__parameters:\n    seed: {seed}\n')
            seed_files = [*sim_files, seed_file]
        wiping_demo.calibrate_estimator(seed_files, [], path)
    return path


def rig(case: str, feedback: str, seed: int | None = None,
        impedance: dict[str, Any] | None = None, estimator: dict[str, Any] | None = None,
        calibration_dir: Path | None = None, sim_overrides: dict[str, Any] | None = None,
        calibration_seed: int | None = None) -> Rig:
    """Build one case's run from the params files as the node graph merges them.

    case '' is the simulator's defaults; with feedback 'estimated' and a calibration_dir the
    estimator loads the free-motion calibration of this case and seed (or calibration_seed).
    """
    root = config_dir()
    sim_files = [root / f'case_{case}.yaml'] if case else []
    files: dict[str, list[Path]] = {'ssarm_sim': sim_files, 'ssarm_estimator': [],
                                    'ssarm_impedance': []}
    overrides = dict(sim_overrides or {})
    if seed is not None:
        overrides['seed'] = seed
    if feedback == 'estimated' and calibration_dir is not None:
        files['ssarm_estimator'].append(calibration(
            case, seed if calibration_seed is None else calibration_seed, calibration_dir,
            sim_files))
    specs = graph(feedback, sim_overrides=overrides, estimator_overrides=estimator,
                  impedance_overrides={'mode': 'admittance', **(impedance or {})},
                  extra_params_files=files)
    params = {spec.name: merged_params(spec) for spec in specs}
    sim_config = SimConfig.from_dict({k: v for k, v in params['ssarm_sim'].items()
                                      if k in SimConfig.parameter_names()})
    est_config = EstimatorConfig.from_dict({k: v for k, v in params['ssarm_estimator'].items()
                                            if k in EstimatorConfig.parameter_names()})
    model = RobotModel.from_urdf(est_config.urdf or str(root / 'ssarm3.urdf'),
                                 est_config.base_link, est_config.tip_link)
    if est_config.calibration_file:
        est_config = apply_calibration_file(est_config.calibration_file, est_config, model)
    return Rig(Simulator(sim_config), sim_config, make_estimator(model, est_config), model,
               ImpedanceConfig.from_params(_flat(params['ssarm_impedance'])))


def run(case: str, feedback: str, seed: int | None = None,
        impedance: dict[str, Any] | None = None, estimator: dict[str, Any] | None = None,
        calibration_dir: Path | None = None, max_time: float = 40.0
        ) -> wiping_demo.Result:
    """Run one case ('' = the simulator's defaults) with one feedback source; judge it."""
    parts = rig(case, feedback, seed, impedance, estimator, calibration_dir)
    est, config = parts.estimator, parts.config
    controller = ImpedanceController(parts.model, config)
    trace = wiping_demo.Trace()
    command = None
    last_phase = None
    end_at = None
    start = time.perf_counter()
    try:
        while True:
            sample, estimate = parts.step(command, trace)
            force = std = None
            if feedback == 'estimated':
                force = float(estimate.wrench[2])
                if config.uses_contact_model:   # as the node: the std only for the model
                    std = float(np.sqrt(max(estimate.covariance[2, 2], 0.0)))
            elif feedback == 'ft_sensor':
                force = float(sample.wrench[2])
            out = controller.step(sample.t, sample.q, force,
                                  sample.t if force is not None else None, force_std=std)
            if out.phase != last_phase:
                trace.phases.append((sample.t, out.phase.value))
                last_phase = out.phase
            trace.desired[sample.t] = out.force_reference
            if out.tare_requested:
                est.tare()
            command = out.q
            if end_at is None and out.phase.value in ('done', 'error'):
                end_at = sample.t + 0.2
            if (end_at is not None and sample.t >= end_at) or sample.t > max_time:
                break
    finally:
        parts.close()
    result = wiping_demo.evaluate(trace, feedback, 'admittance')
    result.case = case
    result.wall_time = time.perf_counter() - start
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cases', nargs='+', default=['a', 'b', 'c', 'd'],
                        help="disturbance cases a-d; '-' for the simulator's defaults")
    parser.add_argument('--feedback', nargs='+', default=['ft_sensor', 'estimated'],
                        choices=['none', 'ft_sensor', 'estimated'])
    parser.add_argument('--seeds', nargs='+', type=int, default=[0])
    parser.add_argument('--impedance', default='{}', help='JSON: impedance parameter overrides')
    parser.add_argument('--estimator', default='{}', help='JSON: estimator parameter overrides')
    parser.add_argument('--calibration-dir', type=Path,
                        default=Path('results/wiping_core/calibrations'))
    parser.add_argument('--no-calibration', action='store_true',
                        help='estimated feedback without the free-motion calibration')
    args = parser.parse_args(argv)
    impedance = json.loads(args.impedance)
    estimator = json.loads(args.estimator)
    rows = []
    print(f'{"case":>7} {"feedback":>10} {"seed":>4} {"final":>6} {"RMS %":>7} {"mean N":>7} '
          f'{"min N":>6} {"lost":>5} {"est RMSE z":>10} {"wall s":>6}')
    for case in args.cases:
        name = '' if case == '-' else case
        for feedback in args.feedback:
            errors = []
            for seed in args.seeds:
                result = run(name, feedback, seed, impedance, estimator,
                             None if args.no_calibration else args.calibration_dir)
                errors.append(result.rms_percent)
                print(f'{case:>7} {feedback:>10} {seed:>4} {result.final_phase:>6} '
                      f'{result.rms_percent:7.2f} {result.mean_force:7.3f} '
                      f'{result.min_force:6.2f} {result.lost_contact_samples:5d} '
                      f'{result.estimator_rmse_z:10.3f} {result.wall_time:6.1f}', flush=True)
            rows.append((case, feedback, errors))
    if len(args.seeds) > 1:
        print('\ncase feedback: RMS % per seed, mean')
        for case, feedback, errors in rows:
            values = ' / '.join(f'{e:.2f}' for e in errors)
            print(f'{case} {feedback}: {values}, mean {np.nanmean(errors):.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
