"""The wiping controller on a kinematic arm over a spring table: phases, force, safety."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ssarm_impedance.config import ImpedanceConfig, validate
from ssarm_impedance.controller import ImpedanceController, Phase

from .conftest import SpringTableArm

DT = 0.001
SHORT = ImpedanceConfig(feedback='ft_sensor', wipe_start=(0.45, -0.03), wipe_end=(0.45, 0.03),
                        approach_height=0.01, wipe_settle_time=0.2, lift_height=0.02)


def run(model, arm, config=SHORT, seconds=12.0, force_fn=None, stamp_fn=None):
    """Run controller and arm until done/error; return controller and a per-step log."""
    controller = ImpedanceController(model, config)
    log = []
    for k in range(int(seconds / DT)):
        t = k * DT
        force = arm.force() if force_fn is None else force_fn(t, arm.force())
        stamp = t if stamp_fn is None else stamp_fn(t)
        if config.feedback == 'none':
            force = stamp = None
        out = controller.step(t, arm.q, force, stamp)
        arm.step(out.q, DT)
        log.append((t, out.phase, arm.force(), *arm.position(), out.q.copy(),
                    out.force_reference, out.tare_requested))
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    return controller, log


def phases(log):
    order = []
    for entry in log:
        if not order or order[-1] != entry[1]:
            order.append(entry[1])
    return order


def test_the_task_runs_through_all_phases_and_holds_the_force(model, arm) -> None:
    controller, log = run(model, arm)
    assert phases(log) == [Phase.MOVE_TO_START, Phase.APPROACH, Phase.TARE, Phase.APPROACH,
                           Phase.CONTACT, Phase.WIPE, Phase.LIFT, Phase.DONE]
    assert sum(1 for e in log if e[8]) == 1  # one tare request, in free space
    tare = next(e for e in log if e[8])
    assert tare[2] == 0.0 and tare[5] == pytest.approx(SHORT.tare_height, abs=2e-4)
    t = np.array([e[0] for e in log])
    force = np.array([e[2] for e in log])
    y = np.array([e[4] for e in log])
    window = (t > controller.first_contact_time + 1.0) & (t < controller.lift_time - 0.2)
    assert window.sum() > 500
    assert np.max(np.abs(force[window] - 2.0)) < 0.1
    wiping = np.array([e[1] == Phase.WIPE for e in log])
    assert y[wiping].min() < -0.029 and y[wiping].max() > 0.029  # the strokes cover the line
    assert log[-1][5] > SHORT.table_height + SHORT.lift_height - 1e-3  # lifted off
    steps = np.abs(np.diff(np.array([e[6] for e in log]), axis=0))
    assert np.all(steps <= model.velocity_limits * DT * SHORT.max_joint_velocity_scale + 1e-12)


def test_position_control_only_goes_to_the_nominal_depth(model, arm) -> None:
    config = replace(SHORT, feedback='none')
    controller, log = run(model, arm, config)
    assert phases(log)[-1] == Phase.DONE
    assert controller._z_contact == pytest.approx(-config.desired_force / config.table_stiffness)


def test_paper_mode_settles_on_half_the_desired_force(model, arm) -> None:
    config = replace(SHORT, mode='paper')
    controller, log = run(model, arm, config)
    t = np.array([e[0] for e in log])
    force = np.array([e[2] for e in log])
    window = (t > controller.first_contact_time + 1.0) & (t < controller.lift_time - 0.2)
    assert np.mean(force[window]) == pytest.approx(1.0, abs=0.05)


def test_over_force_retracts_and_stops_with_an_error(model, arm) -> None:
    def push(t, force):
        return 20.0 if t > 4.0 else force

    controller, log = run(model, arm, force_fn=push)
    order = phases(log)
    assert order[-2:] == [Phase.RETRACT, Phase.ERROR]
    assert 'max_force' in controller.error_message
    z_start = next(e[5] for e in log if e[1] == Phase.RETRACT)
    assert log[-1][5] > z_start + 0.9 * SHORT.retract_distance


def test_the_watchdog_holds_while_the_wrench_is_stale_then_resumes(model, arm) -> None:
    def stamp(t):
        return 3.5 if 3.5 <= t < 3.8 else t  # the wrench stops updating for 0.3 s

    _, log = run(model, arm, stamp_fn=stamp)
    order = phases(log)
    assert Phase.HOLD in order and order[-1] == Phase.DONE
    held = [e for e in log if e[1] == Phase.HOLD]
    assert held[0][0] == pytest.approx(3.5 + SHORT.watchdog_timeout + DT, abs=1.5 * DT)
    assert held[-1][0] == pytest.approx(3.8 - DT, abs=1.5 * DT)
    commands = np.array([e[6] for e in held])
    assert np.max(np.abs(commands - commands[0])) == 0.0  # frozen command
    resumed = order[order.index(Phase.HOLD) + 1]
    assert resumed == order[order.index(Phase.HOLD) - 1]


def test_no_contact_within_the_search_depth_is_an_error(model, arm) -> None:
    arm.height = -1.0
    controller, log = run(model, arm)
    assert phases(log)[-1] == Phase.ERROR
    assert 'no contact' in controller.error_message


def test_reconfigure_rejects_bad_gains_and_read_only_changes(model) -> None:
    controller = ImpedanceController(model, SHORT)
    with pytest.raises(ValueError, match='admittance: unstable'):
        controller.reconfigure(replace(SHORT, admittance_integral_gain=80.0,
                                       admittance_damping=150.0))
    with pytest.raises(ValueError, match='feedback cannot change'):
        controller.reconfigure(replace(SHORT, feedback='estimated'))
    controller.reconfigure(replace(SHORT, admittance_damping=500.0))
    assert controller.admittance.gains.damping == 500.0


def test_invalid_configurations_are_rejected_at_construction(model) -> None:
    with pytest.raises(ValueError, match='contact_threshold < desired_force'):
        ImpedanceController(model, replace(SHORT, contact_threshold=3.0))
    with pytest.raises(ValueError, match='outside the workspace'):
        ImpedanceController(model, replace(SHORT, wipe_end=(1.5, 0.0)))
    with pytest.raises(ValueError, match='mass must be > 0'):
        ImpedanceController(model, replace(SHORT, admittance_mass=-1.0))


def test_a_force_far_above_the_table_is_not_taken_for_contact(model, arm) -> None:
    # A phantom reading while the arm stops above the table (an estimate off while the joints
    # stick): ignored above approach.contact_margin, the approach goes on to the real table.
    config = replace(SHORT, approach_height=0.03)
    controller = ImpedanceController(model, config)
    warnings, order = [], []
    for k in range(int(12.0 / DT)):
        t = k * DT
        height = arm.position()[2]
        phantom = 3.0 if controller.phase == Phase.APPROACH and height > 0.015 else 0.0
        out = controller.step(t, arm.q, arm.force() + phantom, t)
        arm.step(out.q, DT)
        warnings += [text for level, text in out.events if level == 'warn']
        if not order or order[-1] != out.phase:
            order.append(out.phase)
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    assert any(text.startswith('not contact') for text in warnings)
    assert order[:5] == [Phase.MOVE_TO_START, Phase.APPROACH, Phase.TARE, Phase.APPROACH,
                         Phase.CONTACT]
    assert order[-1] == Phase.DONE
    assert controller._z_contact < 0.0  # the contact was found on the table, not in the air
    with pytest.raises(ValueError, match=r'contact_margin must be above tare\.height'):
        ImpedanceController(model, replace(config, approach_contact_margin=0.004))


class SaggingArm:
    """The kinematic arm with a play in joint 3 held at one flank (by gravity, say).

    The tool hangs below its command, as with the simulator's backlash (case C).
    """

    def __init__(self, arm, play: float = 0.02) -> None:
        self.arm, self.play = arm, np.array([0.0, 0.0, play, 0.0])
        self.arm.q = self.arm.q - self.play
        self.servo = self.arm.q + self.play

    @property
    def q(self):
        return self.arm.q

    def force(self) -> float:
        return self.arm.force()

    def position(self):
        return self.arm.position()

    def step(self, command, dt: float = DT) -> None:
        self.servo = self.servo + (np.asarray(command) - self.servo) * (dt / self.arm.tau)
        self.arm.q = self.servo - self.play


def test_the_tare_pause_is_tare_height_above_the_table_for_the_tool_itself(model, arm) -> None:
    sagging = SaggingArm(arm)
    config = replace(SHORT, approach_height=0.03, tare_settle_time=0.1)
    controller = ImpedanceController(model, config)
    requested = None
    for k in range(int(12.0 / DT)):
        t = k * DT
        out = controller.step(t, sagging.q, sagging.force(), t)
        sagging.step(out.q, DT)
        if out.tare_requested:
            assert requested is None  # once
            requested = (t, sagging.position()[2], out.target[2], sagging.force())
            assert controller.phase == Phase.TARE
        if out.phase in (Phase.DONE, Phase.ERROR):
            break
    assert out.phase == Phase.DONE
    t, tool, command, force = requested
    assert command - tool > 0.005  # the tool hangs well below its command...
    assert tool == pytest.approx(config.tare_height, abs=5e-4)  # ...and pauses 5 mm up
    assert force == 0.0
    assert controller.first_contact_time > t  # the tare came first, then the contact


def test_the_still_pause_lasts_tare_estimated_duration_with_the_estimate(model) -> None:
    pauses = {}
    for feedback in ('ft_sensor', 'estimated'):
        config = replace(SHORT, feedback=feedback, tare_duration=0.2,
                         tare_estimated_duration=0.6, approach_contact_after_tare=False)
        _, log = run(model, SpringTableArm(model), config, seconds=4.0)
        times = [entry[0] for entry in log if entry[1] == Phase.TARE]
        pauses[feedback] = times[-1] - times[0]
    assert pauses['ft_sensor'] == pytest.approx(0.2, abs=0.01)
    assert pauses['estimated'] == pytest.approx(0.6, abs=0.01)
    assert validate(replace(SHORT, tare_estimated_duration=-1.0))


def test_the_moving_tare_is_taken_on_the_way_down_without_a_stop(model, arm) -> None:
    config = replace(SHORT, approach_height=0.03, tare_moving=True)
    controller, log = run(model, arm, config)
    assert phases(log) == [Phase.MOVE_TO_START, Phase.APPROACH, Phase.TARE, Phase.APPROACH,
                           Phase.CONTACT, Phase.WIPE, Phase.LIFT, Phase.DONE]
    requests = [e for e in log if e[8]]
    assert len(requests) == 1  # once, in free space, tare.height above the table
    assert requests[0][2] == 0.0
    assert requests[0][5] == pytest.approx(config.tare_height, abs=5e-4)
    # The command never stops between the request and the contact: the joints keep moving.
    t = np.array([e[0] for e in log])
    z_cmd = np.array([controller.model.fk(e[6])[2, 3] for e in log])
    down = (t > requests[0][0]) & (t < controller.first_contact_time)
    speed = -np.diff(z_cmd[down]) / DT
    assert speed.min() > 0.9 * config.approach_search_speed
    force = np.array([e[2] for e in log])
    window = (t > controller.first_contact_time + 1.0) & (t < controller.lift_time - 0.2)
    assert np.max(np.abs(force[window] - 2.0)) < 0.1


def test_no_contact_is_taken_while_the_moving_tare_re_zeroes(model, arm) -> None:
    config = replace(SHORT, approach_height=0.03, tare_moving=True, feedback='estimated')
    controller = ImpedanceController(model, config)
    tare_at = None
    for k in range(int(12.0 / DT)):
        t = k * DT
        # The estimate jumps by 3 N while the estimator re-zeroes, then reads the truth.
        glitch = 3.0 if tare_at is not None and t < tare_at + 0.1 else 0.0
        out = controller.step(t, arm.q, arm.force() + glitch, t)
        arm.step(out.q, DT)
        if out.tare_requested:
            tare_at = t
        if out.phase == Phase.CONTACT:
            break
    assert tare_at is not None and out.phase == Phase.CONTACT
    assert arm.force() > 0.0  # the contact is the table's, not the glitch
