"""First contact when the controller is starved: late, sparse and bunched samples, no DDS.

In real time on a loaded machine (the two-host test, docs/ros.md) the controller answers only
some JointStates (every 5th-8th), its commands reach the arm 10-20 ms late, and it stalls for
0.1 s at a time, then answers a burst of queued samples; the arm holds the last command
meanwhile. Two things made the first contact overshoot there (6.0 N and 9.9 N against 3 x F_d =
6 N): the debounce counted answered samples (10 at every 8th sample: 80 ms of search at
10 mm/s, 0.8 mm into a 5000 N/m table), and a controller far behind the arm ran its search
ahead of what it had seen of the force by as much (0.1 s late: 1 mm, 5 N): the search now
waits for the tool (approach.max_lead; docs/impedance.md, "First contact under starvation").
Before either change the first three cases below pressed 6.5, 8.2 and 6.4 N.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ssarm_impedance.config import PARAMS, ImpedanceConfig, validate
from ssarm_impedance.controller import ImpedanceController, Phase

from .conftest import SpringTableArm

DT = 0.001
ESTIMATED = ImpedanceConfig(feedback='estimated', wipe_start=(0.45, -0.03),
                            wipe_end=(0.45, 0.03), approach_height=0.01, wipe_settle_time=0.2,
                            lift_height=0.02)
ESTIMATE_LAG = 8        # samples the force estimate lags the truth (its filter)
QUEUE = 10              # samples a starved controller still finds queued (INPUT_DEPTH)


def run_starved(model, config: ImpedanceConfig = ESTIMATED, every: int = 1, latency: int = 1,
                stall: int = 0, stall_height: float = 0.0005, seconds: float = 6.0,
                noise: float = 0.05):
    """The arm steps every DT with the last command that reached it; the controller is starved.

    It answers every `every`-th JointState, its command reaching the arm `latency` samples
    later. Once the tool comes within `stall_height` of the table it stalls for `stall`
    samples, then answers the QUEUE newest samples at once (their commands arrive together).
    It reads the true force ESTIMATE_LAG samples old plus white noise, stamped like the
    JointState. Runs until `seconds` or 0.5 s into the wipe; returns the controller and the
    true force of every sample.
    """
    arm = SpringTableArm(model, tau=0.03)   # the sim's servo lags a ramp by 2 zeta / w_n: 31 ms
    controller = ImpedanceController(model, config)
    rng = np.random.default_rng(5)
    command, arriving = arm.q.copy(), []
    positions, truth = [], []
    stall_until = None
    for k in range(int(seconds / DT)):
        while arriving and arriving[0][0] <= k:
            command = arriving.pop(0)[1]
        positions.append(arm.q.copy())
        truth.append(arm.force())
        if stall and stall_until is None and arm.position()[2] < arm.height + stall_height:
            stall_until = k + stall
        if stall_until is not None and k < stall_until:
            answered = []
        elif stall_until is not None and k == stall_until:
            answered = range(k - QUEUE + 1, k + 1)   # the burst after the stall
        else:
            answered = [k] if k % every == 0 else []
        for i in answered:
            force = truth[max(i - ESTIMATE_LAG, 0)] + noise * rng.standard_normal()
            out = controller.step(i * DT, positions[i], force, i * DT)
            arriving.append((k + latency, out.q))
        arm.step(command, DT)
        if controller.phase == Phase.WIPE and \
                controller._clock - controller._phase_start > 0.5:
            break
    return controller, np.array(truth)


STARVED = [
    pytest.param(dict(every=8, latency=15), id='every 8th sample, 15 ms late'),
    pytest.param(dict(every=3, latency=100), id='every 3rd sample, 0.1 s late'),
    pytest.param(dict(every=5, latency=50, stall=300), id='50 ms late, stalled 0.3 s at contact'),
    pytest.param(dict(every=1, latency=10, stall=200), id='stalled 0.2 s at contact'),
]


@pytest.mark.parametrize('starved', STARVED)
def test_a_starved_controller_touches_the_table_below_three_times_the_desired_force(
        model, starved) -> None:
    controller, force = run_starved(model, **starved)
    assert controller.phase == Phase.WIPE, controller.phase   # found the table, wiping
    assert force.max() < 3.0 * ESTIMATED.desired_force, force.max()


def test_without_max_lead_a_late_controller_presses_on(model) -> None:
    """Why approach.max_lead: 0.1 s late, the search runs 1 mm ahead of what it has seen."""
    late = dict(every=3, latency=100)
    _, limited = run_starved(model, **late)
    _, unlimited = run_starved(model, replace(ESTIMATED, approach_max_lead=0.0), **late)
    assert unlimited.max() > 3.0 * ESTIMATED.desired_force > limited.max()


def test_a_controller_that_sees_every_sample_is_not_slowed(model) -> None:
    """In lockstep the servo's own lag (31 ms at the search speed) stays within max_lead."""
    controller, force = run_starved(model, every=1, latency=1)
    assert controller.phase == Phase.WIPE
    assert controller._search_held < 1e-9   # (rounding of the stamps)
    assert force.max() < 3.0 * ESTIMATED.desired_force


def _detection_samples(model, stamps: list[float], force: float = 1.5,
                       config: ImpedanceConfig = ESTIMATED) -> int | None:
    """Feed a controller in the search (after the tare) `force` at these force stamps."""
    controller = ImpedanceController(model, config)
    near = np.array([0.45, -0.03, 0.001])   # 1 mm above the table
    q = controller.ik.solve(SpringTableArm(model).q, near, iterations=200).q
    controller.step(0.0, q, 0.0, 0.0)
    controller.phase, controller._tared = Phase.APPROACH, True   # searching, near the table
    controller._approach_from = near
    controller._start_following()
    for n, stamp in enumerate(stamps, start=1):
        controller.step(stamp, q, force, stamp)
        if controller.phase == Phase.CONTACT:
            return n
    return None


def test_a_servo_held_by_friction_and_backlash_still_finds_the_table() -> None:
    # Case D's simulator (LuGre friction, backlash) with a moving tare at the nominal rate: the
    # tool follows the descent only once its command leads by the break-away error, more than
    # approach.max_lead x the search speed; the search held back by max_lead waited for it
    # forever (it ended in `approach`). At least one control period a sample now.
    from ssarm_force_estimator.model import RobotModel
    from ssarm_force_estimator.resources import config_dir
    from ssarm_sim.simulator import SimConfig, Simulator

    root = config_dir()
    sim = Simulator(SimConfig.from_yaml(root / 'sim.yaml', root / 'case_d.yaml',
                                        overrides={'scenario': 'wiping'}))
    model = RobotModel.from_urdf(str(root / 'ssarm3.urdf'), 'base_link', 'tool0')
    config = ImpedanceConfig.from_yaml(root / 'impedance.yaml',
                                       overrides={'feedback': 'ft_sensor', 'tare.moving': True})
    controller = ImpedanceController(model, config)
    command = None
    try:
        while True:
            sample = sim.step(command)
            out = controller.step(sample.t, sample.q, float(sample.wrench[2]), sample.t)
            command = out.q
            if out.phase in (Phase.CONTACT, Phase.ERROR) or sample.t > 8.0:
                break
    finally:
        sim.close()
    assert out.phase == Phase.CONTACT, out.phase


def test_the_contact_debounce_is_a_time_of_the_force_stamps(model) -> None:
    """debounce control periods of stamps, and at least 3 samples when they come sparsely."""
    need = ESTIMATED.debounce
    assert need == 10
    every_ms = [1.0 + 0.001 * k for k in range(40)]
    assert _detection_samples(model, every_ms) == need   # at the nominal rate: as before
    sparse = [1.0 + 0.008 * k for k in range(40)]        # every 8th sample: 3, not 10
    assert _detection_samples(model, sparse) == 3
    # The same wrench answered again (no new one came) is no more evidence of contact.
    repeated = [1.0 + 0.001 * (k // 2) for k in range(40)]
    assert _detection_samples(model, repeated) == 2 * need - 1
    ft = replace(ESTIMATED, feedback='ft_sensor')
    assert ft.debounce == 3
    assert _detection_samples(model, sparse, config=ft) == 3
    assert _detection_samples(model, every_ms, config=ft) == 3


def test_max_lead_is_a_parameter_with_a_range_and_rejected_below_zero() -> None:
    assert PARAMS['approach.max_lead'].bounds == (0.0, 10.0)
    reasons = validate(ImpedanceConfig.from_params({'approach.max_lead': -0.01}))
    assert any('approach.max_lead must be >= 0' in r for r in reasons), reasons
    reasons = validate(ImpedanceConfig.from_params({'approach.max_lead': float('nan')}))
    assert any('approach.max_lead must be finite' in r for r in reasons), reasons
    assert validate(ImpedanceConfig.from_params({'approach.max_lead': 0.0})) == []
