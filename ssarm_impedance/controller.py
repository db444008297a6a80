"""Wiping-task impedance controller: phases, references, safety, force law and IK in one step().

Position-based impedance control (the paper's Fig. 12): the outer loop here turns the normal
force error into the desired tool position; the inner loop is the arm's joint servo, fed with
the joint command this controller returns once per JointState. ROS-free: the node and the
offline tools call :meth:`ImpedanceController.step` the same way.

Phases: waiting -> move_to_start (joint-space, to a point above the wiping line) -> approach
(descend until contact; it pauses once, `tare`, a few millimetres above the
nominal surface so that the force estimate can be re-zeroed near the contact pose) -> contact
(settle on the desired force) -> wipe (strokes) -> lift -> done. Faults: hold (watchdog: the
wrench is stale; the command is frozen until it is fresh again), retract -> error (over-force,
or no contact found).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
import math

import numpy as np

from ssarm_force_estimator.model import RobotModel
from ssarm_impedance.admittance import Admittance, TrackingFilter, paper_offset
from ssarm_impedance.config import ImpedanceConfig, validate
from ssarm_impedance.contact_model import ContactModel
from ssarm_impedance.dither import Dither, scrub_direction, slowest_force_joint
from ssarm_impedance.ik import PositionIK

NORMAL = np.array([0.0, 0.0, 1.0])  # outward normal of the (horizontal) table in base_link


class Phase(StrEnum):
    """Phases of the wiping task, as published on ~/state."""

    WAITING = 'waiting'
    MOVE_TO_START = 'move_to_start'
    APPROACH = 'approach'
    TARE = 'tare'
    CONTACT = 'contact'
    WIPE = 'wipe'
    LIFT = 'lift'
    DONE = 'done'
    HOLD = 'hold'
    RETRACT = 'retract'
    ERROR = 'error'


ACTIVE_PHASES = (Phase.MOVE_TO_START, Phase.APPROACH, Phase.TARE, Phase.CONTACT, Phase.WIPE,
                 Phase.LIFT)
SCRUB_PHASES = (Phase.APPROACH, Phase.TARE, Phase.CONTACT, Phase.WIPE)  # dither.* on (faded)


@dataclass
class ControlOutput:
    """Result of one control step."""

    q: np.ndarray                      # joint position command
    phase: Phase
    force_reference: float             # current F_d reference [N] (0 outside contact)
    target: np.ndarray                 # commanded tool position [m]
    events: list[tuple[str, str]] = field(default_factory=list)  # (level, message)
    tare_requested: bool = False       # re-zero the force estimate now (free space, still)


def min_jerk(tau: float) -> float:
    """Minimum-jerk blend 10 t^3 - 15 t^4 + 6 t^5 of tau clipped to [0, 1]."""
    tau = min(max(tau, 0.0), 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


@dataclass(frozen=True)
class Line:
    """Straight motion from start to end with a trapezoidal speed profile."""

    start: np.ndarray
    end: np.ndarray
    speed: float
    acceleration: float

    @cached_property
    def length(self) -> float:
        """Distance from start to end [m]."""
        return float(np.linalg.norm(self.end - self.start))

    @cached_property
    def _ramp(self) -> tuple[float, float]:
        """Ramp time and peak speed (a triangular profile on short lines)."""
        t_ramp = self.speed / self.acceleration
        if self.acceleration * t_ramp * t_ramp > self.length:
            t_ramp = math.sqrt(self.length / self.acceleration)
        return t_ramp, self.acceleration * t_ramp

    @cached_property
    def duration(self) -> float:
        """Time from start to end [s]."""
        if self.length == 0.0:
            return 0.0
        t_ramp, peak = self._ramp
        return 2.0 * t_ramp + (self.length - peak * t_ramp) / peak

    def distance(self, t: float) -> float:
        """Distance travelled at time t [m]."""
        if self.length == 0.0:
            return 0.0
        t_ramp, peak = self._ramp
        total = self.duration
        t = min(max(t, 0.0), total)
        if t < t_ramp:
            return 0.5 * self.acceleration * t * t
        if t > total - t_ramp:
            rest = total - t
            return self.length - 0.5 * self.acceleration * rest * rest
        return 0.5 * peak * t_ramp + peak * (t - t_ramp)

    def position(self, t: float) -> np.ndarray:
        """Point of the line at time t."""
        if self.length == 0.0:
            return self.start.copy()
        return self.start + (self.end - self.start) * (self.distance(t) / self.length)


class ImpedanceController:
    """The whole outer loop of the wiping task; call :meth:`step` once per JointState."""

    def __init__(self, model: RobotModel, config: ImpedanceConfig) -> None:
        reasons = validate(config, model.n, model.lower, model.upper)
        if reasons:
            raise ValueError('; '.join(reasons))
        self.model = model
        self.config = config
        self.ik = PositionIK(model, config.ik())
        self.admittance = Admittance(config.gains())
        self.tracking = TrackingFilter(config.tracking())
        self.contact_model = ContactModel(config.contact_model())
        self.dither = Dither(config.dither(), NORMAL)
        self._scrub = np.zeros(3)   # the dither's offset in the tool target now [m]
        self._dt = 0.0
        self._force_std: float | None = None
        self.fed_back_force: float | None = None   # the force the law used last cycle [N]
        self._q_measured: np.ndarray | None = None
        self._z_reference: float | None = None   # force-law height sent last cycle [m]
        self._step_limit = self._joint_step_limit()
        self._workspace = (np.array(config.workspace_min), np.array(config.workspace_max))
        self.phase = Phase.WAITING
        self.error_message = ''
        self._held_phase: Phase | None = None
        self._events: list[tuple[str, str]] = []
        self._clock = 0.0          # task time: runs only while not holding
        self._phase_start = 0.0
        self._last_t: float | None = None
        self.q_cmd: np.ndarray | None = None
        self.p_cmd = np.zeros(3)
        self.force_reference = 0.0
        self._z_contact = 0.0
        self._approach_from = np.zeros(3)
        self._sag = 0.0   # tool below its command at the start of the approach [m]
        self._descent_start = 0.0  # task clock at the start of the approach (moving tare)
        self._debounce = 0
        self._above_since = 0.0   # force stamp of the first sample of the debounce [s]
        self._force_time: float | None = None   # stamp of this step's force [s]
        self._search_held = 0.0   # time the descent waited for the tool (approach.max_lead) [s]
        self._search_share = 1.0  # share of the last step's dt the descent advanced by
        self._follow_offset = 0.0  # tool minus command height at the start of the descent [m]
        self._tared = False
        self._tare_moving = config.tare_moving   # this approach's choice (tare.sticking_ratio)
        self._moving_std = math.inf   # lowest force std during the move to the start [N]
        self._descent_std = math.inf  # lowest force std on the way down, before the tare [N]
        self._warned_early = False
        self._tare_request = False
        self._tare_pending = False   # in the tare pause, the re-zeroing not yet requested
        self._joint_move: tuple[np.ndarray, np.ndarray, float] | None = None
        self._line: Line | None = None
        self._stroke = 0
        self._started = config.autostart
        self.first_contact_time: float | None = None
        self.lift_time: float | None = None

    # --- configuration ----------------------------------------------------------------------

    @property
    def uses_force(self) -> bool:
        """True unless the feedback source is `none`."""
        return self.config.feedback != 'none'

    def reconfigure(self, config: ImpedanceConfig) -> None:
        """Apply new parameters while running (bumpless for the admittance gains)."""
        reasons = validate(config, self.model.n, self.model.lower, self.model.upper)
        if reasons:
            raise ValueError('; '.join(reasons))
        for key in ('feedback', 'mode', 'urdf_path', 'base_link', 'tip_link'):
            if getattr(config, key) != getattr(self.config, key):
                raise ValueError(f'{key} cannot change while running')
        self.ik.configure(config.ik())
        self.admittance.set_gains(config.gains())
        self.tracking.correction = config.tracking()
        self.contact_model.config = config.contact_model()
        self.dither.config = config.dither()
        self.config = config
        self._step_limit = self._joint_step_limit()
        self._workspace = (np.array(config.workspace_min), np.array(config.workspace_max))

    def start(self) -> bool:
        """(Re)start the task from the current command; False if it is running already."""
        if self.phase in ACTIVE_PHASES or self.phase in (Phase.HOLD, Phase.RETRACT):
            return False
        self._started = True
        if self.q_cmd is not None:
            self._enter_move_to_start()
        return True

    # --- helpers ----------------------------------------------------------------------------

    def _event(self, level: str, message: str) -> None:
        self._events.append((level, message))

    def _set_phase(self, phase: Phase, why: str = '') -> None:
        if phase != self.phase:
            text = f'phase {self.phase.value} -> {phase.value}' + (f' ({why})' if why else '')
            self._event('error' if phase == Phase.ERROR else 'info', text)
            self.phase = phase
        self._phase_start = self._clock

    def _fail(self, message: str) -> None:
        self.error_message = message
        self._set_phase(Phase.ERROR, message)

    def _tool_position(self, q: np.ndarray) -> np.ndarray:
        return self.model.fk(q)[:3, 3].copy()

    def _joint_step_limit(self) -> np.ndarray:
        c = self.config
        return self.model.velocity_limits * c.control_period * c.max_joint_velocity_scale

    def _command_joints(self, q_target: np.ndarray) -> None:
        """Rate-limit a joint target into q_cmd."""
        limit = self._step_limit
        step = np.minimum(np.maximum(q_target - self.q_cmd, -limit), limit)
        self.q_cmd = self.ik.clamp(self.q_cmd + step)

    def command_position(self, target: np.ndarray) -> None:
        """Workspace-clip, step-limit, solve the IK and rate-limit a tool position target."""
        c = self.config
        low, high = self._workspace
        clipped = np.minimum(np.maximum(target, low), high)
        if np.any(clipped != target):
            self._event('warn', f'tool target {np.round(target, 4).tolist()} outside the '
                        'workspace box: clipped')
        if self.dither.enabled or self.dither.active:
            # The tangential scrub (dither.*): in the table plane, so the force law's height
            # and the phases' references stay free of it (they subtract self._scrub).
            on = self.phase in SCRUB_PHASES
            self._scrub = self.dither.offset(on, self._dt, self.model.jacobian(self.q_cmd))
            clipped = np.minimum(np.maximum(clipped + self._scrub, low), high)
        delta = clipped - self.p_cmd
        size = math.sqrt(float(delta @ delta))
        if size > c.max_cartesian_step:
            clipped = self.p_cmd + delta * (c.max_cartesian_step / size)
        result = self.ik.solve(self.q_cmd, clipped)
        self._command_joints(result.q)
        self.p_cmd = clipped

    def _enter_move_to_start(self) -> None:
        c = self.config
        above = np.array([*c.wipe_start, c.table_height + c.approach_height])
        q_goal = self.q_cmd.copy()
        # Converge the IK from the current pose (small steps: robust far from the goal), until
        # the position is reached and the null-space task has settled.
        for _ in range(400):
            result = self.ik.solve(q_goal, above, iterations=1)
            moved = float(np.max(np.abs(result.q - q_goal)))
            q_goal = result.q
            if result.error < 1e-7 and moved < 1e-5:
                break
        result = self.ik.solve(q_goal, above, iterations=5)
        if result.error > 1e-3:
            self._fail(f'start point {above.round(3).tolist()} unreachable '
                       f'(IK residual {result.error * 1000:.1f} mm)')
            return
        q_goal = result.q
        self._check_stroke_sliding(q_goal)
        speeds = self.model.velocity_limits * c.move_velocity_scale
        duration = max(1.0, 1.875 * float(np.max(np.abs(q_goal - self.q_cmd) / speeds)))
        self._joint_move = (self.q_cmd.copy(), q_goal, duration)
        self._set_phase(Phase.MOVE_TO_START)

    def _check_stroke_sliding(self, q: np.ndarray) -> None:
        """Warn if the wiping line leaves the normal-force joints too slow to slide.

        A joint that carries the normal force and sticks hides the force from the joint torques
        (its friction is anything within the stiction band; docs/impedance.md, "Keeping the
        joints sliding"). Along the line (11 points, the IK from q) the slowest such joint's
        rate at wipe.speed is compared with wipe.slide_velocity; below it on more than a quarter
        of the line, one warning names the joint and the in-plane direction that moves the
        normal-force joints the most at the line's middle. Feedback estimated only.
        """
        c = self.config
        if c.feedback != 'estimated' or c.wipe_slide_velocity <= 0.0:
            return
        a, b = np.array(c.wipe_start), np.array(c.wipe_end)
        stroke = np.array([*(b - a), 0.0]) / float(np.linalg.norm(b - a))
        slow, rates, middle = [], [], None
        for k, s in enumerate(np.linspace(0.0, 1.0, 11)):
            point = np.array([*(a + (b - a) * s), c.table_height])
            q = self.ik.solve(q, point, iterations=100 if k == 0 else 30).q
            jacobian = self.model.jacobian(q)
            rate, joint = slowest_force_joint(jacobian, NORMAL, stroke, c.dither_force_share)
            rates.append(rate * c.wipe_speed)
            slow.append(joint)
            if k == 5:
                middle = jacobian
        below = [r < c.wipe_slide_velocity for r in rates]
        if sum(below) <= len(rates) // 4 or middle is None:
            return
        joint = max(set(slow), key=slow.count) + 1
        d, rate = scrub_direction(middle, NORMAL, c.dither_force_share)
        self._event('warn', f'along the wiping line joint {joint} carries the normal force but '
                    f'moves at {min(rates):.4f}-{max(rates):.4f} rad/s at wipe.speed, below '
                    f'wipe.slide_velocity ({c.wipe_slide_velocity:g}) on {sum(below)}/11 points: '
                    'with joint friction it sticks and the estimated normal force is not '
                    'observable there; at the middle a stroke along '
                    f'{np.round(d[:2], 2).tolist()} moves it {rate:.2f} rad/s per m/s')

    def _ramp_force_reference(self, dt: float) -> None:
        c = self.config
        step = c.desired_force_rate * dt
        self.force_reference += float(np.clip(c.desired_force - self.force_reference,
                                              -step, step))

    def _normal_height(self, force: float | None, dt: float) -> float:
        """Commanded tool height from the force law while in contact."""
        c = self.config
        if not self.uses_force:
            return self._z_contact
        self._ramp_force_reference(dt)
        if c.mode == 'paper':
            return c.table_height + paper_offset(force, self.force_reference, c.table_stiffness)
        if c.uses_contact_model and self._q_measured is not None:
            height = float(NORMAL @ self._tool_position(self._q_measured))
            model = self.contact_model.update(height, force, self._force_std, dt)
            if model is not None:
                force = model
        self.fed_back_force = force
        z = self._z_contact + self._admittance_offset(force - self.force_reference, dt) \
            + self.admittance.lead(force, dt)   # admittance.rate_gain
        return z + self._tracking_correction(z, dt)

    def _admittance_offset(self, force_error: float, dt: float) -> float:
        """Advance the admittance by dt in steps of at most control_period (docs/impedance.md).

        Its explicit integration of the damper is stable only for steps below 2 M / B (1.3 ms
        with estimated_damping 1500): a JointState lost or skipped (dt of 2 ms and more) would
        otherwise multiply the offset's rate by 1 - B dt / M (-2 at 2 ms, -14 at 10 ms).
        The force error is held over the sub-steps, as over the missing samples.
        """
        steps = max(1, math.ceil(dt / self.config.control_period - 1e-6))
        for _ in range(steps):
            offset = self.admittance.update(force_error, dt / steps)
        return offset

    def _tracking_correction(self, z_reference: float, dt: float) -> float:
        """Correction of the height command for the servo's tracking error along the normal.

        The error is last cycle's force-law height (the reference, without its correction)
        minus the tool height of the measured joints; see admittance.TrackingCorrection.
        """
        previous, self._z_reference = self._z_reference, z_reference
        if self.config.tracking_gain == 0.0 and self.tracking.correction.integral_time == 0.0:
            self.tracking.reset()   # switched on later: it starts from zero correction again
            return 0.0
        if previous is None or self._q_measured is None:
            return 0.0
        measured = float(NORMAL @ self._tool_position(self._q_measured))
        return self.tracking.update(previous - measured, dt)

    # --- the step ---------------------------------------------------------------------------

    def step(self, t: float, q_measured: np.ndarray, force: float | None = None,
             force_time: float | None = None, force_std: float | None = None
             ) -> ControlOutput:
        """Advance to time t [s] with the measured joints and the normal force F_n [N].

        force is the component along the table normal of the wrench the environment exerts on
        the tool (pressing on the table: positive), measured at force_time (its stamp); None
        when no wrench has arrived. force_std is its standard deviation [N] if the source
        reports one (the estimator's covariance; None: unknown), for the contact model.
        Returns the joint command for this cycle.
        """
        self._events = []
        self._force_std = force_std
        self._force_time = force_time
        c = self.config
        q_measured = np.asarray(q_measured, dtype=float)
        dt = 0.0 if self._last_t is None else t - self._last_t
        if dt < 0.0 or dt > 50.0 * c.control_period:
            if self._last_t is not None:
                self._event('warn', f'time jumped by {dt:.4f} s: step skipped in the laws')
            dt = 0.0
        self._last_t = t
        self._dt = dt
        if q_measured.shape == (self.model.n,) and np.all(np.isfinite(q_measured)):
            self._q_measured = q_measured
        if self.q_cmd is None:
            if q_measured.shape != (self.model.n,) or not np.all(np.isfinite(q_measured)):
                raise ValueError(f'need {self.model.n} finite joint positions')
            self.q_cmd = self.ik.clamp(q_measured.copy())
            self.p_cmd = self._tool_position(self.q_cmd)
            if self._started:
                self._enter_move_to_start()
        fresh = (force is not None and force_time is not None and math.isfinite(force)
                 and t - force_time <= c.watchdog_timeout + 1e-9)
        if self.uses_force and self.phase in (*ACTIVE_PHASES, Phase.HOLD):
            if not fresh:
                if self.phase != Phase.HOLD:
                    age = 'none received' if force_time is None else f'{t - force_time:.3f} s old'
                    self._event('warn', f'wrench stale ({age}): holding position')
                    self._held_phase = self.phase
                    held_clock = self._clock - self._phase_start
                    self._set_phase(Phase.HOLD, 'watchdog')
                    self._phase_start = self._clock - held_clock
                return self._output()
            if self.phase == Phase.HOLD:
                held = self._held_phase or Phase.MOVE_TO_START
                self._event('info', 'wrench fresh again: resuming')
                self.admittance.restart_lead()   # the force's change over the gap: no rate
                phase_start = self._phase_start
                self._set_phase(held, 'wrench fresh')
                self._phase_start = phase_start
        if self.uses_force and fresh and force > c.max_force and \
                self.phase not in (Phase.RETRACT, Phase.ERROR, Phase.WAITING):
            self.error_message = (f'contact force {force:.2f} N above max_force '
                                  f'{c.max_force:.2f} N')
            self._event('error', self.error_message + ': retracting')
            start = self.p_cmd.copy()
            self._line = Line(start, start + NORMAL * c.retract_distance, c.retract_speed,
                              c.wipe_acceleration)
            self._set_phase(Phase.RETRACT, 'over-force')
        self._clock += dt
        elapsed = self._clock - self._phase_start
        if c.uses_contact_model and self.phase == Phase.APPROACH and \
                (self._tared or c.tare_height <= 0.0) and self._q_measured is not None:
            # The descent after the tare (the estimate re-zeroed, the joints sliding): the
            # history of the contact model's first fit and its lowest force std.
            self.contact_model.observe(float(NORMAL @ self._tool_position(self._q_measured)),
                                       force if fresh else None, force_std, dt)
        if self.phase == Phase.MOVE_TO_START:
            q_from, q_to, duration = self._joint_move
            if force_std is not None and fresh and math.isfinite(force_std) and \
                    0.25 <= elapsed / duration <= 0.75:   # in full motion (not at start-up)
                self._moving_std = min(self._moving_std, force_std)
            s = min_jerk(elapsed / duration)
            self._command_joints(q_from + (q_to - q_from) * s)
            self.p_cmd = self._tool_position(self.q_cmd)
            if elapsed >= duration and np.allclose(self.q_cmd, q_to, atol=1e-6):
                self._approach_from = self.p_cmd.copy()
                self._sag = self._measured_sag()
                self._debounce = 0
                self._tared = False
                self._descent_start = self._clock
                self._start_following()
                self._tare_moving = self._choose_moving_tare(force_std if fresh else None)
                self._descent_std = math.inf
                self._set_phase(Phase.APPROACH)
        elif self.phase == Phase.APPROACH:
            self._approach(force if fresh else None, elapsed)
        elif self.phase == Phase.TARE and self._tare_moving and self.uses_force:
            # The tare taken on the way down: keep descending, and take no force for contact
            # while the estimator re-zeroes (its output jumps when the tare completes).
            self._descend()
            if elapsed >= c.tare_duration:
                self.contact_model.clear()
                self._set_phase(Phase.APPROACH, 'force estimate re-zeroed on the way down')
        elif self.phase == Phase.TARE:
            if self.dither.enabled:
                self.command_position(self.p_cmd - self._scrub)   # still, but scrubbing
            if self.uses_force and self._contact_detected(force if fresh else None):
                self._enter_contact(force, 0.0)
            elif self._tare_pending and elapsed >= c.tare_settle_time:
                # Still for tare.settle_time: the arm has settled (backlash, friction) before
                # the estimate is re-zeroed.
                self._tare_pending = False
                self._tare_request = True
            elif not self._tare_pending and elapsed >= c.tare_settle_time + c.pause_duration:
                self._approach_from = self.p_cmd - self._scrub
                self._start_following()   # the search's time restarts with the phase
                self.contact_model.clear()
                self._set_phase(Phase.APPROACH, 'force estimate re-zeroed')
        elif self.phase == Phase.CONTACT:
            xy = np.array(c.wipe_start)
            self.command_position(np.array([*xy, self._normal_height(force, dt)]))
            if elapsed >= c.wipe_settle_time:
                self._start_stroke(0)
        elif self.phase == Phase.WIPE:
            xy = self._line.position(elapsed)
            self.command_position(np.array([*xy, self._normal_height(force, dt)]))
            if elapsed >= self._line.duration:
                if self._stroke + 1 < c.wipe_strokes:
                    self._start_stroke(self._stroke + 1)
                else:
                    self.lift_time = t
                    start = self.p_cmd - self._scrub
                    top = np.array([*start[:2], c.table_height + c.lift_height])
                    self._line = Line(start, top, c.lift_speed, c.wipe_acceleration)
                    self.force_reference = 0.0
                    self._set_phase(Phase.LIFT)
        elif self.phase in (Phase.LIFT, Phase.RETRACT):
            self.command_position(self._line.position(elapsed))
            if elapsed >= self._line.duration:
                if self.phase == Phase.LIFT:
                    self._set_phase(Phase.DONE)
                else:
                    self._fail(self.error_message or 'retracted')
        return self._output()

    def _choose_moving_tare(self, force_std: float | None) -> bool:
        """Tare on the way down if the estimate is less certain at rest than in motion.

        At the end of the move to the start the arm comes to rest. If the estimate's std then
        exceeds `tare.sticking_ratio` times its lowest during the move, joints are held by
        friction the estimator cannot determine (docs/estimator.md 2c): a still tare would keep
        that friction as an offset, so the tare is taken moving (as `tare.moving`).
        """
        c = self.config
        self._moving_std, lowest = math.inf, self._moving_std
        if c.tare_moving or c.tare_sticking_ratio <= 0.0 or not self.uses_force:
            return c.tare_moving
        if force_std is None or not math.isfinite(force_std) or not math.isfinite(lowest):
            return False
        if force_std > c.tare_sticking_ratio * lowest:
            self._event('info', f'force estimate std {force_std:.3f} N at rest, '
                        f'{force_std / lowest:.2f} x its lowest in motion: joints stick, the '
                        'tare is taken moving')
            return True
        return False

    def _descend(self) -> bool:
        """Moving tare: descend at approach.search_speed from the approach start, no stop.

        Requests the tare once, when the tool (by the encoders, as for the still pause) passes
        tare.height above the nominal surface; False if the search went too deep.
        """
        c = self.config
        self._follow(c.approach_search_speed)
        z = self._approach_from[2] - self._descent_depth(self._clock - self._descent_start
                                                         - self._search_held)
        if z < c.table_height - c.approach_max_depth:
            self._fail(f'no contact found down to {z:.3f} m')
            return False
        self.command_position(np.array([*self._approach_from[:2], z]))
        std = self._force_std
        if std is not None and math.isfinite(std) and std > 0.0 and not self._tared:
            self._descent_std = min(self._descent_std, std)
        if not self._tared and z <= c.table_height + c.tare_height + self._sag and \
                self._moving_tare_now(z, std):
            self._tared = True
            self._tare_request = True
            self._set_phase(Phase.TARE, f'{c.tare_height * 1000:.1f} mm above the table, '
                            'moving')
        return True

    def _moving_tare_now(self, z: float, std: float | None) -> bool:
        """Below tare.height: take the moving tare now, or wait for a well-determined estimate.

        A joint that still sticks on the way down (a backlash flank, say) and breaks free later
        would change the friction the tare keeps; with the estimate's std reported the tare
        waits (contact_model.std_ratio of its lowest on the way down) but is taken at the latest
        where it still ends 1.5 tare durations of descent above the table.
        """
        c = self.config
        latest = c.table_height + self._sag + 1.5 * c.approach_search_speed * c.tare_duration
        if std is None or not c.uses_contact_model or z <= latest:
            return True
        return std <= c.contact_model_std_ratio * self._descent_std

    def _descent_depth(self, elapsed: float) -> float:
        """Depth of a descent at the search speed after `elapsed` (ramp at the acceleration)."""
        c = self.config
        speed = c.approach_search_speed
        ramp = speed / c.wipe_acceleration
        if elapsed < ramp:
            return 0.5 * c.wipe_acceleration * elapsed * elapsed
        return 0.5 * speed * ramp + speed * (elapsed - ramp)

    def _approach(self, force: float | None, elapsed: float) -> None:
        c = self.config
        if self._tare_moving and c.tare_height > 0.0 and self.uses_force:
            if self.uses_force and self._contact_detected(force):
                self._enter_contact(force, self._search_share * min(
                    c.approach_search_speed,
                    c.wipe_acceleration * (self._clock - self._descent_start - self._search_held)))
            elif self.phase == Phase.APPROACH:
                self._descend()
            return
        if self.uses_force and self._contact_detected(force):
            self._enter_contact(force, self._search_share
                                * self._approach_speed(elapsed - self._search_held))
            return
        if self.uses_force:   # the descent's time: what the tool has followed of it
            self._follow(c.approach_search_speed if self._tared else c.approach_speed)
            elapsed -= self._search_held
        if c.tare_height > 0.0 and not self._tared:
            # Stop smoothly a few millimetres above the nominal surface to re-zero the estimate.
            line = self._tare_line()
            self.command_position(line.position(elapsed))
            if elapsed >= line.duration:
                self._tared = True
                self._tare_pending = c.tare_settle_time > 0.0
                self._tare_request = not self._tare_pending
                self._set_phase(Phase.TARE, f'{c.tare_height * 1000:.1f} mm above the table')
            return
        speed = c.approach_search_speed if self._tared else c.approach_speed
        if not self.uses_force:
            # Position control only: go to the depth that eq. 40 says gives F_d.
            z_goal = c.table_height - c.desired_force / c.table_stiffness
            line = Line(self._approach_from, np.array([*self._approach_from[:2], z_goal]),
                        speed, c.wipe_acceleration)
            self.command_position(line.position(elapsed))
            if elapsed >= line.duration:
                self._z_contact = z_goal
                self.force_reference = c.desired_force  # the target, though nothing measures it
                self.first_contact_time = self._last_t
                self._set_phase(Phase.CONTACT, 'reached the nominal contact depth')
            return
        ramp = speed / c.wipe_acceleration
        if elapsed < ramp:
            depth = 0.5 * c.wipe_acceleration * elapsed * elapsed
        else:
            depth = 0.5 * speed * ramp + speed * (elapsed - ramp)
        z = self._approach_from[2] - depth
        if z < c.table_height - c.approach_max_depth:
            self._fail(f'no contact found down to {z:.3f} m')
            return
        self.command_position(np.array([*self._approach_from[:2], z]))

    def _start_following(self) -> None:
        """A descent starts from rest here: its time from zero, the tool's offset from now."""
        self._search_held, self._search_share = 0.0, 1.0
        self._follow_offset = 0.0
        if self._q_measured is not None:
            self._follow_offset = float(NORMAL @ (self._tool_position(self._q_measured)
                                                  - self.p_cmd))

    def _follow(self, speed: float) -> None:
        """Hold the descent's time back while its command leads the tool (approach.max_lead).

        The lead is how far the last command is below the tool by the encoders, less their
        offset at the start of the descent (a sagging arm). A servo following a ramp lags by
        about speed x 2 zeta / w_n; more means the arm has not followed the commands yet: a
        controller starved or behind the simulator (real time: its commands arrive late, the
        arm meanwhile holds the last one), or a slow servo. Of this step's dt the descent then
        advances only by what keeps the lead within speed x max_lead, so the command never runs
        ahead of the tool, and of what the force measured, by more than that. While the force is
        above the contact threshold, not yet debounced, it advances by at most one control
        period per sample, as at the nominal rate (a starved controller's 3 samples can be
        0.1 s apart: 1 mm of search). It always advances by one control period a sample at
        least (the nominal rate is never held back).
        """
        c = self.config
        dt = self._dt
        self._search_share = 1.0
        if c.approach_max_lead <= 0.0 or dt <= c.control_period or self._q_measured is None:
            return   # at the nominal rate it advances by dt whatever the lead (below)
        lead = float(NORMAL @ (self._tool_position(self._q_measured) - self.p_cmd)) \
            - self._follow_offset
        room = c.approach_max_lead - lead / speed   # [s] of descent still allowed
        if self._debounce > 0:
            room = min(room, c.control_period)
        # At least one control period a sample: a servo held by joint friction follows only
        # once its command leads by the break-away error, so a hold at the nominal rate would
        # never end (case D's moving tare stalled); a starved controller still advances only
        # a period per sample it answers.
        advance = min(max(room, c.control_period), dt)
        self._search_held += dt - advance
        self._search_share = advance / dt

    def _measured_sag(self) -> float:
        """How far the tool (by the encoders) is below its command along the normal [m].

        A servo with play or a compliant arm hangs below its command (13 mm with the backlash of
        the simulator's case C); the tare pause is meant to be tare.height above the table for
        the tool, not for the command. Limited so that the pause stays between the table and
        the start of the approach.
        """
        c = self.config
        if self._q_measured is None:
            return 0.0
        sag = float(NORMAL @ (self.p_cmd - self._tool_position(self._q_measured)))
        room = float(NORMAL @ self._approach_from) - c.table_height - c.tare_height
        return min(max(sag, -c.tare_height), max(room, 0.0))

    def _tare_line(self) -> Line:
        c = self.config
        end = np.array([*self._approach_from[:2], c.table_height + c.tare_height + self._sag])
        return Line(self._approach_from, end, c.approach_speed, c.wipe_acceleration)

    def _approach_speed(self, elapsed: float) -> float:
        """Descent speed of the approach reference at `elapsed` (for a bumpless switch)."""
        c = self.config
        if c.tare_height > 0.0 and not self._tared:
            line = self._tare_line()
            step = 1e-3
            return (line.distance(elapsed) - line.distance(elapsed - step)) / step
        speed = c.approach_search_speed if self._tared else c.approach_speed
        return min(speed, c.wipe_acceleration * elapsed)

    def _contact_detected(self, force: float | None) -> bool:
        c = self.config
        if c.approach_contact_after_tare and c.feedback == 'estimated' and \
                c.tare_height > 0.0 and (not self._tared or self.phase == Phase.TARE):
            # The estimate is not re-zeroed near the surface yet: a reading now (the joints'
            # friction while they move or stop, say) is not taken for contact.
            if force is not None and force > c.contact_threshold and not self._warned_early:
                self._warned_early = True
                self._event('warn', f'not contact: {force:.2f} N read before the tare '
                            '(approach.contact_after_tare)')
            self._debounce = 0
            return False
        model = self.contact_model
        if force is not None and force > c.contact_threshold and c.uses_contact_model and \
                self._force_std is not None and \
                not self._force_std <= self._sticking_ratio * model.lowest_std:
            # The estimate is undetermined now (a joint held by friction): a reading of it is
            # not taken for contact; the descent goes on until a well-determined one says so.
            self._debounce = 0
            return False
        if force is not None and force > c.contact_threshold:
            # The tool's height by the encoders (a servo with play or a sagging arm leaves the
            # tool below its command).
            q = self.q_cmd if self._q_measured is None else self._q_measured
            height = float(NORMAL @ self._tool_position(q)) - c.table_height
            if height > c.approach_contact_margin:
                # Too far above the nominal surface to be the table: a force reading there
                # (an estimate off while the joints stick, say) is not taken for contact. A
                # real obstacle still trips max_force.
                self._event('warn', f'not contact: {force:.2f} N read with the tool '
                            f'{height * 1000:.1f} mm above the nominal table (more than '
                            f'approach.contact_margin, {c.approach_contact_margin * 1000:g} mm)')
                self._debounce = 0
                return False
            self._debounce += 1
            if self._debounce == 1:
                self._above_since = self._force_time
        else:
            self._debounce = 0
            return False
        # The debounce is a time, debounce control periods of the force's stamps (the samples
        # in a row at the nominal rate), and at least 3 samples if fewer come: a controller
        # that sees every 7th sample (real time, starved) would take 7 times as long to count
        # them while the search goes on (docs/impedance.md, "First contact under starvation").
        span = self._force_time - self._above_since
        need = c.debounce
        return self._debounce >= min(need, 3) and \
            span >= (need - 1) * c.control_period * (1.0 - 1e-6)

    @property
    def _sticking_ratio(self) -> float:
        """Std ratio above which friction holds joints, for the contact detection.

        `tare.sticking_ratio` (a joint held by friction: 2-2.5 x the sliding level), not the
        surface fit's tighter `contact_model.std_ratio`: the std of sliding joints rises by
        5-10 % as the tool presses (case B), and at 1.03 x the sliding level the detection
        waited for ten quiet samples in a row, or for ever (contact at 8 N, or max_force).
        """
        c = self.config
        return max(c.contact_model_std_ratio, c.tare_sticking_ratio)

    def _enter_contact(self, force: float, speed: float) -> None:
        """Switch to the force law, bumplessly: offset 0 at the current command, its speed."""
        c = self.config
        self._z_contact = float(self.p_cmd[2])
        self.admittance.set_gains(c.gains())
        self.admittance.reset(x=0.0, v=-speed)
        self.tracking.reset()
        # The offset of a stale tare is looked for after a moving one (the same state of the
        # joints as the descent); a still tare's zero is that of the still samples in contact.
        self.contact_model.contact(fit_offset=self._tare_moving)
        self._z_reference = None
        self.force_reference = float(force)
        self.first_contact_time = self._last_t
        self._set_phase(Phase.CONTACT, f'contact at {force:.2f} N')

    def _start_stroke(self, index: int) -> None:
        c = self.config
        a, b = np.array(c.wipe_start), np.array(c.wipe_end)
        start, end = (a, b) if index % 2 == 0 else (b, a)
        here = (self.p_cmd - self._scrub)[:2]
        self._line = Line(here if index == 0 else start, end, c.wipe_speed,
                          c.wipe_acceleration)
        self._stroke = index
        if index == 0:
            # The contact has settled (wipe.settle_time): from here on the tracking integral
            # (tracking.integral_time) holds the servo's tracking error where it is now.
            self.tracking.start_integral()
        if self.phase != Phase.WIPE:
            self._set_phase(Phase.WIPE)
        else:
            self._phase_start = self._clock
        self._event('info', f'stroke {index + 1}/{c.wipe_strokes}')

    def _output(self) -> ControlOutput:
        tare, self._tare_request = self._tare_request, False
        return ControlOutput(q=self.q_cmd.copy(), phase=self.phase,
                             force_reference=self.force_reference, target=self.p_cmd.copy(),
                             events=self._events, tare_requested=tare)
