"""Ramp and hold: find the tool height of F_d on a sliding contact ramp, then hold that height.

The experiment behind docs/impedance.md, "Ramp and hold: the best a JTS-only loop can do on the
default line (session 7)". On the default wiping line joint 3 carries F_z and does not move in
the plane, so with joint friction (cases B, D) it sticks through the wipe and F_z is not
observable from the joint torques there. What a JTS-only controller can still do: measure the
force while the joints slide (a descent into the table at a search speed), find from those
well-determined estimates the measured tool height z_d (forward kinematics of the link-side
encoders) at which F = F_d (a local linear fit of F against z; the table's stiffness is not
given), and hold the measured tool height at z_d through the wipe (an integral position loop on
the measured height: no stiffness needed). On a static flat table the force is then whatever
z_d gives: the question is how well one ramp finds it.

Task logic (its own, minimal; the same simulator, case files, calibration files, estimator and
judge as benchmarks/wiping_core.py, whose calibration files it shares in --calibration-dir):
ImpedanceController's move to the start, then a descent at the search speed from the approach
height with a moving tare of the estimate (requested 1.5 tare windows of descent above the
table's nominal height, as the controller's), through the contact down to `--top` x F_d
(`--probe down`), or down to it and back up to `--low` x F_d (`--probe updown`: the two legs
share the slope, their mean intercept cancels what flips with the direction of motion: the
table's damping d v, the estimate's lag, an odd friction-model error), the fit on the cruise
samples of the legs whose estimate is well determined (std <= `--std-ratio` x its median over
the free descent after the tare) and within [--low, --top] x F_d, then to z_d, held by
z_cmd = z_d + u, u' = `--hold-gain` (z_d - z_measured), wipe.settle_time still, the strokes of
config/impedance.yaml's wipe section, the lift. `--identify ft_sensor` fits the simulator's true
contact force instead (delay 0, every sample determined): the upper bound of the strategy.

    python benchmarks/ramp_hold.py --cases b d --seeds 0 1 2 3 4 5 --search-speeds 0.006 0.01
    python benchmarks/ramp_hold.py --cases b --identify ft_sensor --probe down --stiffness 2500

Columns: RMS % (the judge's, `wiping_demo.evaluate`), mean F, z_d error (the identified height
minus the true one of F_d, -F_d / k_true below the table top, in mm and in N: k_true x error),
hold (the window's mean of k_true (z_d - z_measured): the position loop's error, N), the
fitted slope (N/mm), samples per leg in the fit.
"""

from __future__ import annotations

import argparse
from collections import deque
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from ssarm_graph import wiping_demo
from ssarm_impedance.config import ImpedanceConfig
from ssarm_impedance.controller import ImpedanceController, Line, Phase

sys.path.insert(0, str(Path(__file__).resolve().parent))
from wiping_core import rig  # the same simulator, calibration, estimator, config


@dataclass
class Options:
    """The strategy's settings (command line)."""

    identify: str = 'estimated'     # estimated | ft_sensor: the force the ramp is fitted on
    search_speed: float = 0.006     # m/s of the descent (and the probe's legs)
    probe: str = 'updown'           # down | updown
    top: float = 1.5                # x F_d: the down leg's end
    low: float = 0.25               # x F_d: the up leg's end, the fit band's lower end
    std_ratio: float = 1.25         # well determined: std <= this x its free-descent median
    acceleration: float = 1.0       # m/s^2 of the search and probe reversals
    hold_gain: float = 30.0         # 1/s, integral position loop on the measured height
    damping_given: bool = False     # probe down: take table.damping x speed off the intercept
    cycles: int = 1                 # probe updown: down-up pairs before the fit
    local_zero: float = 0.0         # > 0: the estimate's zero from the free descent this far
    #                                 [m] above the contact (its slow wander since the tare)
    velocity_term: bool = False     # probe updown: F = a + s z + c dz/dt (one intercept, the
    #                                 tool's measured rate: legs of unequal speed) instead of
    #                                 an intercept per direction


@dataclass
class Identification:
    """What the ramp gave."""

    z_d: float = math.nan           # identified tool height of F_d [m]
    slope: float = math.nan         # dF/dz fitted [N/m] (negative: pressing down)
    samples: tuple[int, ...] = ()   # samples per leg in the fit
    message: str = ''


@dataclass
class RampHold:
    """The minimal wiping task: descent, contact ramp (probe), identification, hold, wipe, lift."""

    controller: ImpedanceController
    config: ImpedanceConfig
    options: Options
    delay: int                       # samples the identifying force lags the encoders
    tare_window: float               # s the estimator averages a requested tare over
    phase: str = 'move_to_start'
    z_ref: float = 0.0
    v_ref: float = 0.0
    u: float = 0.0                   # the position loop's correction [m]
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    clock: float = 0.0
    phase_start: float = 0.0
    tare_at: float | None = None
    free_std: list[float] = field(default_factory=list)
    heights: deque = field(default_factory=deque)
    legs: dict[tuple[str, int], list[tuple[float, float]]] = field(default_factory=dict)
    cycle: int = 0
    rise_to: float = 0.0             # command height the descent starts from [m]
    run: int = 0                     # well-determined samples in a row past a leg's end level
    ident: Identification = field(default_factory=Identification)
    line: Line | None = None
    stroke: int = 0
    hold_heights: list[float] = field(default_factory=list)
    log: list[tuple] = field(default_factory=list)   # the legs' samples, for a closer look
    trace: wiping_demo.Trace | None = None

    def _set(self, phase: str) -> None:
        self.phase, self.phase_start = phase, self.clock

    def _track(self, dt: float, v_target: float) -> None:
        """Move the height reference towards the velocity v_target at the probe acceleration."""
        step = self.options.acceleration * dt
        self.v_ref += min(max(v_target - self.v_ref, -step), step)
        self.z_ref += self.v_ref * dt

    def _goto(self, dt: float, z_goal: float) -> bool:
        """Move the reference to z_goal (at most the search speed, stopping smoothly)."""
        gap = z_goal - self.z_ref
        speed = min(self.options.search_speed,
                    math.sqrt(2.0 * self.options.acceleration * abs(gap)))
        self._track(dt, math.copysign(speed, gap))
        if (z_goal - self.z_ref) * gap <= 0.0 or abs(gap) < 1e-7:   # there (or past it)
            self.z_ref, self.v_ref = z_goal, 0.0
            return True
        return False

    def _well_determined(self, std: float | None) -> bool:
        if std is None:
            return True
        if not self.free_std:
            return False
        return std <= self.options.std_ratio * float(np.median(self.free_std))

    def _fit(self) -> Identification:
        """F = a_leg + s z on each leg's band samples, a common slope; z_d from the mean a.

        With `velocity_term`: F = a + s z + c dz/dt, z_d where a + s z = F_d (at rest).
        """
        c, o = self.config, self.options
        names = ['down'] if o.probe == 'down' else ['down', 'up']
        rate = o.velocity_term and o.probe == 'updown'
        rows, rhs, counts, zero = [], [], [0] * len(names), []
        for (name, _), leg in sorted(self.legs.items()):
            j = names.index(name)
            contact = _in_contact(leg, name == 'down', o.low * c.desired_force)
            if name == 'down' and contact and o.local_zero > 0.0:
                enter = max(z for z, _, _ in contact)
                zero += [f for z, f, _ in leg if enter + 2e-4 < z < enter + o.local_zero]
            band = [(z, f, v) for z, f, v in contact
                    if o.low * c.desired_force <= f <= o.top * c.desired_force]
            counts[j] += len(band)
            for z, f, v in band:
                if rate:
                    row = [1.0, v, z]
                else:
                    row = [0.0] * len(names) + [z]
                    row[j] = 1.0
                rows.append(row)
                rhs.append(f)
        ident = Identification(samples=tuple(counts))
        if min(counts) < 5:
            ident.message = f'too few samples in the band: {counts}'
            return ident
        solution, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
        slope = float(solution[-1])
        intercept = float(solution[0] if rate else np.mean(solution[:-1]))
        if zero:
            intercept -= float(np.mean(zero))
        if o.probe == 'down' and o.damping_given:
            intercept -= c.table_damping * o.search_speed
        ident.slope = slope
        if slope >= 0.0:
            ident.message = f'slope {slope:.0f} N/m not negative'
            return ident
        ident.z_d = (c.desired_force - intercept) / slope
        return ident

    def step(self, t: float, q: np.ndarray, force: float, force_std: float | None,
             estimate: float) -> tuple[np.ndarray, bool]:
        """One control cycle: the command and whether to tare the estimate now.

        force (its std; None: exact) is what the ramp identifies on; estimate is the
        controller's feedback for its move to the start.
        """
        ctl, c, o = self.controller, self.config, self.options
        if self.phase == 'move_to_start':
            out = ctl.step(t, q, estimate, t)
            if out.phase == Phase.APPROACH:
                self.z_ref, self.v_ref = float(ctl.p_cmd[2]), 0.0
                self.xy = ctl.p_cmd[:2].copy()
                self.clock = 0.0
                # a sagging servo (case D's backlash: 13 mm) leaves the tool below its command
                z = float(ctl.model.fk(q)[2, 3])
                request_at = c.table_height + c.tare_height \
                    + 1.5 * o.search_speed * self.tare_window
                self.rise_to = self.z_ref + max(request_at + 0.002 - z, 0.0)
                self._set('rise')
            elif out.phase not in (Phase.MOVE_TO_START, Phase.WAITING):
                self._set('error')
            return out.q, False
        dt = c.control_period
        self.clock += dt
        z = float(ctl.model.fk(q)[2, 3])
        self.heights.append(z)
        while len(self.heights) > self.delay + 6:
            self.heights.popleft()
        i = max(len(self.heights) - 1 - self.delay, 0)   # the sample paired with the force
        z_paired = self.heights[i]
        j, k = min(i + 2, len(self.heights) - 1), max(min(i + 2, len(self.heights) - 1) - 5, 0)
        v_paired = (self.heights[j] - self.heights[k]) / (max(j - k, 1) * dt)
        tare = False
        leg_speed = o.search_speed
        cruise = abs(abs(self.v_ref) - leg_speed) < 1e-9   # the reference at the leg's speed
        moving = abs(abs(v_paired) - leg_speed) <= 0.3 * leg_speed   # and the tool with it
        determined = self._well_determined(force_std)
        if self.phase in ('down', 'up'):
            self.log.append((self.phase, z_paired, force, force_std or 0.0, v_paired,
                             cruise and moving and determined, t))
        request_at = c.table_height + c.tare_height + 1.5 * leg_speed * self.tare_window
        if self.phase == 'rise':   # the tool (encoders) starts the descent above request_at
            if self._goto(dt, self.rise_to):
                self._set('approach')
        elif self.phase == 'approach':
            self._track(dt, -leg_speed)
            if self.tare_at is None and cruise and z <= request_at:
                self.tare_at = self.clock
                tare = True
            elif self.tare_at is not None and force_std is not None:
                self.free_std.append(force_std)   # the free descent, sliding
            if self.tare_at is not None and self.clock > self.tare_at + self.tare_window + 0.05:
                self._set('down')
        elif self.phase == 'down':
            self._track(dt, -leg_speed)
            if cruise and moving and v_paired < 0.0 and determined:
                self.legs.setdefault(('down', self.cycle), []).append((z_paired, force, v_paired))
                self.run = self.run + 1 if force > o.top * c.desired_force else 0
            if self.run >= 5:
                self.run = 0
                if o.probe == 'updown':
                    self._set('up')
                else:
                    self.ident = self._fit()
                    self._set('to_z_d')
        elif self.phase == 'up':
            self._track(dt, leg_speed)
            if cruise and moving and v_paired > 0.0 and determined:
                self.legs.setdefault(('up', self.cycle), []).append((z_paired, force, v_paired))
                self.run = self.run + 1 if force < o.low * c.desired_force else 0
            if self.run >= 5 or z > c.table_height + c.approach_contact_margin:
                self.run = 0
                self.cycle += 1
                if self.cycle < o.cycles:
                    self._set('down')
                else:
                    self.ident = self._fit()
                    self._set('to_z_d')
        if self.phase == 'to_z_d' and self.phase_start == self.clock:
            if not math.isfinite(self.ident.z_d):
                self._set('lift_start')
            else:   # bumpless: the loop's correction starts at the servo's current offset
                self.u = self.z_ref - z
                self.z_ref = z
        if self.phase in ('to_z_d', 'contact', 'wipe'):
            if self.phase == 'to_z_d':
                if self._goto(dt, self.ident.z_d):
                    self._set('contact')
            else:
                self.z_ref = self.ident.z_d
            self.u += o.hold_gain * dt * (self.z_ref - z)
            if self.phase == 'contact' and self.clock - self.phase_start >= c.wipe_settle_time:
                self._start_stroke(0)
            elif self.phase == 'wipe':
                elapsed = self.clock - self.phase_start
                self.xy = self.line.position(elapsed)
                self.hold_heights.append(z - self.ident.z_d)
                if elapsed >= self.line.duration:
                    if self.stroke + 1 < c.wipe_strokes:
                        self._start_stroke(self.stroke + 1)
                    else:
                        self._set('lift_start')
        if self.phase not in ('lift', 'done') and (
                self.z_ref < c.table_height - c.approach_max_depth or force > c.max_force):
            self.ident.message = self.ident.message or 'too deep or over-force'
            self._set('lift_start')
        if self.phase == 'lift_start':
            start = np.array([*self.xy, self.z_ref + self.u])
            top = np.array([*self.xy, c.table_height + c.lift_height])
            self.line = Line(start, top, c.lift_speed, c.wipe_acceleration)
            self._set('lift')
        if self.phase == 'lift':
            target = self.line.position(self.clock - self.phase_start)
            if self.clock - self.phase_start >= self.line.duration:
                self._set('done')
        elif self.phase == 'done':
            target = ctl.p_cmd.copy()
        else:
            target = np.array([*self.xy, self.z_ref + self.u])
        ctl.command_position(target)    # workspace clip, step limits, IK, joint rate limits
        return ctl.q_cmd.copy(), tare

    def _start_stroke(self, index: int) -> None:
        c = self.config
        a, b = np.array(c.wipe_start), np.array(c.wipe_end)
        start, end = (a, b) if index % 2 == 0 else (b, a)
        self.line = Line(self.xy.copy() if index == 0 else start, end, c.wipe_speed,
                         c.wipe_acceleration)
        self.stroke = index
        self._set('wipe')


def _in_contact(leg: list[tuple[float, float, float]], down: bool, level: float,
                window: int = 15) -> list[tuple[float, float, float]]:
    """The leg's samples in contact, from the deepest on.

    Until its running mean drops below level: noise in free space crosses the fit's band for
    single samples.
    """
    samples = leg[::-1] if down else leg
    kept: list[tuple[float, float, float]] = []
    for n, pair in enumerate(samples):
        recent = [p[1] for p in samples[max(n - window + 1, 0):n + 1]]
        if n >= window and float(np.mean(recent)) < level:
            break
        kept.append(pair)
    return kept


def _ready_after_touch(trace: wiping_demo.Trace) -> float:
    """Seconds from the first touch (true force) to the hold at z_d (the judge skips 1 s)."""
    touch = next((t for t, f in sorted(trace.truth.items()) if f[2] > 0.0), None)
    hold = next((t for t, phase in trace.phases if phase == 'contact'), None)
    return math.nan if touch is None or hold is None else hold - touch


def run(case: str, seed: int, options: Options, table_stiffness: float | None = None,
        calibration_dir: Path | None = None, estimator: dict[str, Any] | None = None,
        max_time: float = 60.0, calibration_seed: int | None = None
        ) -> tuple[wiping_demo.Result, RampHold, float]:
    """One run; returns the judge's result, the task (its identification) and k_true."""
    parts = rig(case, 'estimated', seed, None, estimator, calibration_dir,
                sim_overrides=None if table_stiffness is None
                else {'table_stiffness': float(table_stiffness)},
                calibration_seed=calibration_seed)
    sim_config, est, model, config = parts.sim_config, parts.estimator, parts.model, parts.config
    task = RampHold(ImpedanceController(model, config), config, options,
                    delay=config.contact_model_delay if options.identify == 'estimated' else 0,
                    tare_window=est.tare_request_duration)
    trace = wiping_demo.Trace()
    command, last_phase, end_at = None, None, None
    start = time.perf_counter()
    try:
        while True:
            sample, estimate = parts.step(command, trace)
            f_est = float(estimate.wrench[2])
            if options.identify == 'estimated':
                force = f_est
                std = float(np.sqrt(max(estimate.covariance[2, 2], 0.0)))
            else:
                force, std = float(sample.wrench[2]), None
            command, tare = task.step(sample.t, sample.q, force, std, f_est)
            if tare:
                est.tare()
            if task.phase != last_phase:
                trace.phases.append((sample.t, task.phase))
                last_phase = task.phase
            trace.desired[sample.t] = config.desired_force if task.phase in (
                'contact', 'wipe') else 0.0
            if end_at is None and task.phase in ('done', 'error'):
                end_at = sample.t + 0.2
            if (end_at is not None and sample.t >= end_at) or sample.t > max_time:
                break
    finally:
        parts.close()
    result = wiping_demo.evaluate(trace, 'estimated', 'admittance')
    task.trace = trace
    result.case = case
    result.wall_time = time.perf_counter() - start
    return result, task, sim_config.table_stiffness


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cases', nargs='+', default=['b', 'd'],
                        help="disturbance cases a-d; '-' for the simulator's defaults")
    parser.add_argument('--seeds', nargs='+', type=int, default=[0])
    parser.add_argument('--search-speeds', nargs='+', type=float, default=[0.006])
    parser.add_argument('--stiffness', nargs='+', type=float, default=[5000.0],
                        help="the simulated table's table_stiffness (the controller not told)")
    parser.add_argument('--identify', nargs='+', default=['estimated'],
                        choices=['estimated', 'ft_sensor'])
    parser.add_argument('--probe', default='updown', choices=['down', 'updown'])
    parser.add_argument('--damping-given', action='store_true',
                        help='probe down: correct the intercept by table.damping x speed')
    parser.add_argument('--top', type=float, default=1.5)
    parser.add_argument('--low', type=float, default=0.25)
    parser.add_argument('--std-ratio', type=float, default=1.25)
    parser.add_argument('--acceleration', type=float, default=1.0)
    parser.add_argument('--hold-gain', type=float, default=30.0)
    parser.add_argument('--cycles', type=int, default=1, help='probe updown: down-up pairs')
    parser.add_argument('--local-zero', type=float, default=0.0,
                        help='m: the zero from the free descent this far above the contact')
    parser.add_argument('--velocity-term', action='store_true',
                        help='probe updown: fit F = a + s z + c dz/dt (the measured rate)')
    parser.add_argument('--estimator', default='{}', help='JSON: estimator parameter overrides')
    parser.add_argument('--calibration-dir', type=Path,
                        default=Path('results/wiping_core/calibrations'))
    parser.add_argument('--no-calibration', action='store_true')
    parser.add_argument('--calibration-seed', type=int, default=None,
                        help="every run with this seed's calibration (default: the run's)")
    args = parser.parse_args(argv)
    print(f'{"case":>4} {"ident":>9} {"k N/m":>6} {"v mm/s":>6} {"seed":>4} {"end":>5} '
          f'{"RMS %":>7} {"mean N":>7} {"z_d mm":>7} {"z_d N":>6} {"hold N":>7} '
          f'{"slope N/mm":>10} {"samples":>8} {"ready s":>7} {"wall s":>6}')
    rows: dict[tuple, list[float]] = {}
    for case in args.cases:
        name = '' if case == '-' else case
        for identify in args.identify:
            for k in args.stiffness:
                for speed in args.search_speeds:
                    options = Options(identify=identify, search_speed=speed, probe=args.probe,
                                      top=args.top, low=args.low, std_ratio=args.std_ratio,
                                      acceleration=args.acceleration,
                                      hold_gain=args.hold_gain,
                                      damping_given=args.damping_given,
                                      cycles=args.cycles,
                                      velocity_term=args.velocity_term,
                                      local_zero=args.local_zero)
                    for seed in args.seeds:
                        result, task, k_true = run(
                            name, seed, options, k,
                            None if args.no_calibration else args.calibration_dir,
                            json.loads(args.estimator), calibration_seed=args.calibration_seed)
                        ident = task.ident
                        z_true = -2.0 / k_true   # table top at z = 0 (config/sim.yaml)
                        error = (ident.z_d - z_true) * 1000.0
                        hold = k_true * float(np.mean(task.hold_heights)) \
                            if task.hold_heights else math.nan
                        rows.setdefault((case, identify, k, speed), []).append(
                            result.rms_percent)
                        samples = '/'.join(str(n) for n in ident.samples) or '-'
                        ready = _ready_after_touch(task.trace)
                        print(f'{case:>4} {identify:>9} {k:6.0f} {speed * 1000:6.1f} '
                              f'{seed:>4} {result.final_phase:>5} {result.rms_percent:7.2f} '
                              f'{result.mean_force:7.3f} {error:7.4f} '
                              f'{-error / 1000.0 * k_true:6.3f} {-hold:7.3f} '
                              f'{-ident.slope / 1000.0:10.2f} {samples:>8} {ready:7.2f} '
                              f'{result.wall_time:6.1f} {ident.message}', flush=True)
    if len(args.seeds) > 1:
        print('\ncase ident k v: RMS % per seed, mean, max')
        for (case, identify, k, speed), errors in rows.items():
            values = ' / '.join(f'{e:.2f}' for e in errors)
            print(f'{case} {identify} {k:.0f} {speed * 1000:.0f} mm/s: {values}, '
                  f'mean {np.nanmean(errors):.2f}, max {np.nanmax(errors):.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
