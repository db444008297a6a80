"""Outer force loop of the position-based impedance controller: admittance law and eq. 41.

Everything here is one-dimensional, along the contact normal n (pointing out of the surface, +z
for a table). F_n is the normal force the environment exerts on the tool (pressing on a table
gives F_n > 0); the output is an offset x of the desired tool position along n.

Default law (admittance with integral action)::

    M x'' + B x' + K x = (F_n - F_d) + u_i,    u_i' = K_i (F_n - F_d)

Pressing too hard (F_n > F_d) moves the desired position out of the surface. The integral force
u_i removes the steady-state force error that K (and any unmodelled servo compliance) would
otherwise leave. A phase lead can be added to the offset: x + K_r r, r the (optionally
low-passed) rate of the measured F_n (:attr:`AdmittanceGains.rate_gain`; of the measurement, not
of the error, so a change of F_d does not kick it): it adds phase where the servo and the
surface lag, so the loop damps what rings above its crossover (a backlashed shaft, say).
The law is discretised at the control period with semi-implicit Euler; the gains are accepted
only if that discrete update, closed around a contact of stiffness k_e (and damping d_e), a
model of the inner position loop and the feedback delay, is stable (:func:`validate_gains`).

Tracking correction (:class:`TrackingCorrection`): the servo's own error along the normal,
measured by the encoders (reference sent last cycle minus the tool position of the measured
joints), high-passed and added to the command with a gain. Joint friction holds a joint until
its setpoint has moved by about stiction/kp; the correction moves the setpoint across that band
as soon as the encoders show that the tool does not follow, without waiting for the force error
(slow and, with an estimated force, noisy). The high-pass leaves steady offsets (gravity, the
contact's push on the servo, backlash) alone. It is part of the loop that the check closes.
Its integral part (`integral_time`, off unless started: the controller starts it with the wipe)
adds (1 / integral_time) x the integral of the tracking error's change since the start, so the
tool keeps following its reference while the offset changes slowly along a stroke (the
pose-dependent sag of a servo or a backlashed joint): without it a type-1 law follows that
change only with a force error of B times its rate, which a slow loop (a large B for a noisy
estimate) makes large. It is part of the checked loop too.

Paper law (eq. 41): x_d = x_e + (F_d - F_ext) / k_e, a pure stiffness inversion without memory.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

#: Largest spectral radius of the discrete closed loop that :func:`validate_gains` accepts.
STABILITY_MARGIN = 0.9995


@dataclass(frozen=True)
class AdmittanceGains:
    """Gains of the normal-direction admittance (SI units)."""

    mass: float = 1.0              # M_d [kg]
    damping: float = 300.0         # B_d [N s/m]
    stiffness: float = 0.0         # K_d [N/m]; 0: the damper integrates the force error itself
    integral_gain: float = 0.0     # K_i [1/s]: u_i' = K_i (F_n - F_d); with K_d = 0 it would
    #                                make the loop type 2, which hunts against stiction
    max_offset: float = 0.03       # |x| limit [m]; the integral stops winding up at the limit
    rate_gain: float = 0.0         # K_r [m s/N]: the offset gets K_r r, r = dF_n/dt
    rate_time_constant: float = 0.0  # [s] first-order low-pass of r (0: the plain difference)


@dataclass(frozen=True)
class InnerLoop:
    """What the stability check assumes of the loop around the admittance.

    The joint servo, seen from the tool along the normal, as a second-order lag (natural
    frequency, damping ratio), and the delay of the force feedback in samples (one for the
    sample-and-hold, more for a filtering estimator). The defaults are the simulated arm's servo
    as measured from the tool's height command to its height in contact at the wiping pose (a
    second-order lag with one sample of delay fitted at 4-60 Hz: 87-88 rad/s, damping 1.36-1.38
    over three runs; docs/impedance.md, "F/T sensor in the loop under backlash").
    """

    natural_frequency: float = 88.0   # [rad/s]
    damping_ratio: float = 1.35
    delay: int = 1                    # [samples]


@dataclass(frozen=True)
class TrackingCorrection:
    """Feedback of the servo's measured tracking error along the normal (see the module text).

    command = reference + gain * highpass(previous reference - measured tool position), the
    high-pass a first-order one of `time_constant`. gain 0 turns it off. With `integral_time`
    > 0, once started (:meth:`TrackingFilter.start_integral`), plus the integral of that
    tracking error's change since the start divided by `integral_time`.
    """

    gain: float = 0.5              # [-]
    time_constant: float = 0.5     # [s]
    integral_time: float = 0.0     # [s]; 0: no integral part


class TrackingFilter:
    """The high-passed tracking error of :class:`TrackingCorrection`, one update per cycle."""

    def __init__(self, correction: TrackingCorrection) -> None:
        self.correction = correction
        self.low: float | None = None   # low-passed tracking error [m]; None: restart
        self.integrating = False        # the integral part runs (start_integral)
        self.zero: float | None = None  # the tracking error the integral holds [m]
        self.integral = 0.0             # the integral part of the correction [m]

    def reset(self) -> None:
        """Restart: the next update begins at zero correction (bumpless), no integral."""
        self.low = None
        self.integrating = False
        self.zero = None
        self.integral = 0.0

    def start_integral(self) -> None:
        """Hold the tracking error from the next update on (if integral_time > 0)."""
        self.integrating = True
        self.zero = None

    def update(self, tracking_error: float, dt: float) -> float:
        """Return the correction [m] to add to the command for this tracking error [m]."""
        c = self.correction
        if self.low is None:
            self.low = tracking_error
        elif c.time_constant > 0.0:
            self.low += min(dt / c.time_constant, 1.0) * (tracking_error - self.low)
        if self.integrating and c.integral_time > 0.0:   # else the integral is held
            if self.zero is None:
                self.zero = tracking_error
            self.integral += dt / c.integral_time * (tracking_error - self.zero)
        return c.gain * (tracking_error - self.low) + self.integral


def closed_loop_matrix(gains: AdmittanceGains, dt: float, environment_stiffness: float,
                       inner: InnerLoop | None = None,
                       tracking: TrackingCorrection | None = None,
                       environment_damping: float = 0.0) -> np.ndarray:
    """Return the discrete closed-loop transition matrix of the force loop at period dt.

    States: integral force u_i (only when K_i > 0), offset x and rate v of the admittance; tool
    position z and rate w of the servo tracking its command (semi-implicit Euler, like the
    admittance); the low-passed tracking error h of the tracking correction (only when its gain
    is > 0: the command is then r + g (r_prev - z - h), r the force law's reference); the
    integral s of the tracking error (only with `integral_time` T > 0: s += dt / T (r_prev -
    z), added to the command);
    `delay` samples of measured force; with a rate gain K_r > 0 the previous fed-back force and
    the low-passed rate q of the fed-back force (the reference is then x + K_r q, as
    :meth:`Admittance.lead` computes it). The contact is a spring of stiffness k_e with a damper
    d_e (`environment_damping`: a force sensor measures the damper's force too, and the rate
    term differentiates it), so the force error is -k_e z - d_e w plus constants, which do not
    affect stability.
    """
    inner = inner or InnerLoop()
    tracking = tracking or TrackingCorrection(gain=0.0)
    m, b, k, ki = gains.mass, gains.damping, gains.stiffness, gains.integral_gain
    ke, wn, zeta, delay = (environment_stiffness, inner.natural_frequency, inner.damping_ratio,
                           inner.delay)
    g = tracking.gain
    alpha = min(dt / tracking.time_constant, 1.0) if tracking.time_constant > 0.0 else 0.0
    kr, beta = gains.rate_gain, _rate_filter_weight(gains.rate_time_constant, dt)
    de = environment_damping
    ti = tracking.integral_time
    n = 9 + delay
    unit = np.eye(n)
    iu, ix, iv, iz, iw, ih = range(6)
    ip, iq = 6 + delay, 7 + delay   # previous fed-back force, its low-passed rate
    i_s = 8 + delay                 # the tracking error's integral
    measured = -ke * unit[iz] - de * unit[iw]
    error = measured if delay == 0 else unit[6 + delay - 1]
    a = np.zeros((n, n))
    a[iu] = unit[iu] + ki * dt * error
    accel = (error + a[iu] - b * unit[iv] - k * unit[ix]) / m
    a[iv] = unit[iv] + dt * accel
    a[ix] = unit[ix] + dt * a[iv]
    a[ip] = error
    a[iq] = unit[iq] + beta * ((error - unit[ip]) / dt - unit[iq])
    # last cycle's reference (the law's offset and its lead) minus the position now
    tracking_error = unit[ix] + kr * unit[iq] - unit[iz]
    a[ih] = unit[ih] + alpha * (tracking_error - unit[ih])
    a[i_s] = unit[i_s] + (dt / ti * tracking_error if ti > 0.0 else 0.0)
    command = a[ix] + kr * a[iq] + g * (tracking_error - a[ih]) + a[i_s]
    a[iw] = unit[iw] + dt * (wn * wn * (command - unit[iz]) - 2.0 * zeta * wn * unit[iw])
    a[iz] = unit[iz] + dt * a[iw]
    if delay > 0:
        a[6] = -ke * unit[iz] - de * unit[iw]
        for d in range(1, delay):
            a[6 + d] = unit[6 + d - 1]
    # A state that nothing feeds back (u_i without K_i, h without the correction, the rate
    # without K_r) is a constant, not a mode of the loop.
    keep = [i for i in range(n) if not (i == iu and ki == 0.0) and not (i == ih and g == 0.0)
            and not (i in (ip, iq) and kr == 0.0) and not (i == i_s and ti <= 0.0)]
    return a[np.ix_(keep, keep)]


def _rate_filter_weight(time_constant: float, dt: float) -> float:
    """Weight of the new sample in the rate's low-pass (backward Euler; 1: no filter)."""
    return dt / (time_constant + dt) if time_constant > 0.0 else 1.0


def spectral_radius(gains: AdmittanceGains, dt: float, environment_stiffness: float,
                    inner: InnerLoop | None = None,
                    tracking: TrackingCorrection | None = None,
                    environment_damping: float = 0.0) -> float:
    """Return the largest eigenvalue magnitude of :func:`closed_loop_matrix`."""
    matrix = closed_loop_matrix(gains, dt, environment_stiffness, inner, tracking,
                                environment_damping)
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def validate_gains(gains: AdmittanceGains, dt: float, environment_stiffness: float,
                   inner: InnerLoop | None = None,
                   tracking: TrackingCorrection | None = None,
                   environment_damping: float = 0.0) -> list[str]:
    """Return the reasons why the gains are unusable at period dt (empty list: accepted)."""
    inner = inner or InnerLoop()
    tracking = tracking or TrackingCorrection(gain=0.0)
    reasons = []
    values = {'mass': gains.mass, 'damping': gains.damping, 'stiffness': gains.stiffness,
              'integral_gain': gains.integral_gain, 'max_offset': gains.max_offset,
              'control_period': dt, 'environment_stiffness': environment_stiffness,
              'inner_loop.natural_frequency': inner.natural_frequency,
              'inner_loop.damping_ratio': inner.damping_ratio,
              'tracking.gain': tracking.gain, 'tracking.time_constant': tracking.time_constant,
              'tracking.integral_time': tracking.integral_time,
              'rate_gain': gains.rate_gain, 'rate_time_constant': gains.rate_time_constant,
              'environment_damping': environment_damping}
    for name, value in values.items():
        if not math.isfinite(value):
            reasons.append(f'{name} must be finite, got {value}')
    if reasons:
        return reasons
    for name in ('mass', 'damping', 'max_offset', 'control_period', 'environment_stiffness',
                 'inner_loop.natural_frequency', 'inner_loop.damping_ratio'):
        if values[name] <= 0.0:
            reasons.append(f'{name} must be > 0, got {values[name]}')
    for name in ('stiffness', 'integral_gain', 'tracking.gain', 'tracking.time_constant',
                 'tracking.integral_time', 'rate_gain', 'rate_time_constant',
                 'environment_damping'):
        if values[name] < 0.0:
            reasons.append(f'{name} must be >= 0, got {values[name]}')
    if not 0 <= inner.delay <= 200:
        reasons.append(f'inner_loop.delay must be within [0, 200] samples, got {inner.delay}')
    if reasons:
        return reasons
    # The surface's damping is known as a bound: it steadies the slow modes and raises the force
    # rate that the lead feeds back, so the loop must be stable without it and with all of it.
    # The tracking integral runs in part of the contact only: stable without it and with it.
    rho = max(spectral_radius(gains, dt, environment_stiffness, inner, loop, damping)
              for damping in {0.0, environment_damping}
              for loop in {tracking, replace(tracking, integral_time=0.0)})
    if not rho < STABILITY_MARGIN:
        reasons.append(
            f'unstable at dt={dt:g} s against a contact of {environment_stiffness:g} N/m '
            f'and {environment_damping:g} N s/m behind a {inner.natural_frequency:g} rad/s '
            f'servo and {inner.delay} samples of delay (tracking gain {tracking.gain:g}, '
            f'integral time {tracking.integral_time:g} s, rate gain {gains.rate_gain:g}): '
            f'spectral radius {rho:.4f} >= {STABILITY_MARGIN}; increase damping or '
            'tracking.integral_time, or lower integral_gain, tracking.gain or rate_gain')
    return reasons


def damping_ratio(gains: AdmittanceGains, environment_stiffness: float) -> float:
    """Damping ratio of the mass-spring-damper formed with the contact (integral ignored)."""
    return gains.damping / (2.0 * math.sqrt(gains.mass * (gains.stiffness
                                                          + environment_stiffness)))


class Admittance:
    """Discrete admittance along the contact normal with integral action and bumpless retuning."""

    def __init__(self, gains: AdmittanceGains) -> None:
        self.gains = gains
        self.x = 0.0      # offset along the normal [m]
        self.v = 0.0      # its rate [m/s]
        self.u_i = 0.0    # integral force [N]
        self.rate = 0.0   # low-passed rate of the fed-back force [N/s] (the lead)
        self._last_force: float | None = None

    def reset(self, x: float = 0.0, v: float = 0.0, integral_force: float = 0.0) -> None:
        """Restart from offset x, rate v and integral force (bumpless start: pass the motion)."""
        self.x, self.v, self.u_i = float(x), float(v), float(integral_force)
        self.restart_lead()

    def lead(self, force: float, dt: float) -> float:
        """Advance the rate of the fed-back force F_n [N] by dt; return the lead K_r r [m].

        Once per control cycle, with its whole dt (added to the offset of :meth:`update`). It
        starts at zero after a reset (bumpless); a gain change moves it by the change times the
        rate (at steady state the rate is the noise of the force: micrometres).
        """
        g = self.gains
        if self._last_force is not None and dt > 0.0:
            beta = _rate_filter_weight(g.rate_time_constant, dt)
            self.rate += beta * ((force - self._last_force) / dt - self.rate)
        self._last_force = float(force)
        return g.rate_gain * self.rate

    def restart_lead(self) -> None:
        """Forget the last force: after a gap (a watchdog hold) its change is not a rate."""
        self.rate, self._last_force = 0.0, None

    def set_gains(self, gains: AdmittanceGains) -> None:
        """Switch gains without a jump in the commanded offset or its equilibrium.

        x and v are states, so they are continuous anyway. What jumps when K changes is the
        spring force K x, which moves the equilibrium (the sudden motions users of
        ros2_controllers' admittance_controller report). The integral force absorbs the change:
        u_i + (K_new - K_old) x keeps u_i - K x, hence the net static force, unchanged.
        """
        self.u_i += (gains.stiffness - self.gains.stiffness) * self.x
        self.gains = gains
        self.x = float(np.clip(self.x, -gains.max_offset, gains.max_offset))

    def update(self, force_error: float, dt: float) -> float:
        """Advance one period with force_error = F_n - F_d [N]; return the new offset x [m]."""
        g = self.gains
        at_limit = (self.x >= g.max_offset and force_error > 0.0) or \
                   (self.x <= -g.max_offset and force_error < 0.0)
        if not at_limit:  # conditional integration: no wind-up against the offset limit
            self.u_i += g.integral_gain * force_error * dt
        accel = (force_error + self.u_i - g.damping * self.v - g.stiffness * self.x) / g.mass
        self.v += accel * dt
        self.x += self.v * dt
        if abs(self.x) > g.max_offset:
            self.x = math.copysign(g.max_offset, self.x)
            self.v = 0.0
        return self.x


def paper_offset(force: float, desired_force: float, environment_stiffness: float) -> float:
    """Eq. 41 as printed, along the outward normal: x_d - x_e = -(F_d - F_ext) / k_e.

    Eq. 41 measures x into the environment (F_ext = k_e (x - x_e), eq. 40); along the outward
    normal the sign flips. Note that x_d = x_e at F_ext = F_d: with an ideal inner loop the fixed
    point is F_ext = F_d / 2 and the discrete loop gain is -1 (see docs/impedance.md).
    """
    return -(desired_force - force) / environment_stiffness

