"""Contact model along the normal: the surface's height identified online, force from encoders.

The wiping task presses on a surface that behaves like a spring along its normal, F_n = k (z_s
- z) + d (-z') while the tool moves into it, with k = `table.stiffness` (given; optionally
fitted at contact, `stiffness_prior`), d = `table.damping` and z the tool height by the forward
kinematics of the measured (link-side) joints. The encoders see z exactly, at once and without
noise; the force estimate is noisy, lags by the estimator's filter, and is undetermined while
the joints that carry F_n stick (their friction may be anything within the stiction band,
docs/estimator.md section 2c). So the controller feeds back the model's force k (z_s - z) and
uses the estimate only to identify the surface height z_s: the average of z + F/k (the height
at which the estimate says the force would vanish) over the samples in contact, with the tool
height taken `delay` samples back to line up with the estimate's lag, forgetting with
`time_constant`, and only while the estimate is well determined: its standard deviation at most
`std_ratio` times the smallest one seen since the approach began (the level of sliding joints;
the ratio makes the gate independent of the arm's noise level). While it is not, z_s holds, so
the loop holds the tool where the last well-determined force put it instead of integrating a
force error nothing can determine.

At contact the samples of the force's rise before the detection (kept in a short history) are
fitted too: the surface height minimising the squared error of F = b + k max(0, z_s - z)
over that window (contact and free samples alike), found by re-partitioning a few times. With
`stiffness_prior` > 0 the same fit also finds k (least squares with a prior of that relative
std around `stiffness`, kept within [stiffness / stiffness_range, stiffness]) and k is used from
then on; off by default: on the 25-60 samples of a contact ramp the fit is not determined well
enough (docs/impedance.md, "Contact model").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math
import statistics


@dataclass(frozen=True)
class ContactModelConfig:
    """Settings of :class:`ContactModel` (SI units)."""

    stiffness: float = 5000.0       # prior and upper bound of k [N/m] (the gain check's bound)
    stiffness_prior: float = 0.0    # std of the prior on k, relative to `stiffness` (0: k fixed)
    stiffness_range: float = 20.0   # k is kept within [stiffness / stiffness_range, stiffness]
    damping: float = 0.0            # d [N s/m] of the surface while the tool moves into it
    time_constant: float = 2.0      # [s] forgetting of the height average (0: never forget)
    std_ratio: float = 1.03         # a force std above this x the lowest seen is not used
    delay: int = 10                 # [samples] lag of the force estimate behind the encoders
    history: int = 200               # [samples] kept before contact for the first fit
    rate_window: int = 5            # [samples] finite difference of the tool height for z'
    break_samples: int = 20         # [samples] unusable in a row that end the first fit's window
    std_window: int = 21            # [samples] running median of the std for its lowest level
    fallback_ratio: float = 0.0     # the first fit's gate if none is within std_ratio (0: none)


class ContactModel:
    """Online surface height along the normal and the force it implies (see the module text)."""

    def __init__(self, config: ContactModelConfig) -> None:
        self.config = config
        self.surface: float | None = None   # identified surface height z_s [m]
        self.samples = 0                     # well-determined samples averaged so far
        self.offset = 0.0                    # the estimate's offset the first fit found [N]
        self.stiffness = config.stiffness    # identified surface stiffness k [N/m]
        self.lowest_std = math.inf           # lowest running median of the std since clear() [N]
        self._stds: deque[float] = deque(maxlen=max(config.std_window, 1))
        self._length = config.delay + config.rate_window + 1
        self._heights: deque[float] = deque(maxlen=config.history + self._length)
        # (delayed height, force, surface damper force) of the usable samples before contact
        self._before: deque[tuple[float, float, float]] = deque(maxlen=config.history)
        self._loose: deque[tuple[float, float, float]] = deque(maxlen=config.history)
        self._loose_unusable = 0
        self.in_contact = False
        self._unusable = 0

    def clear(self) -> None:
        """Forget everything (a new approach)."""
        self.reset()
        self.lowest_std = math.inf
        self._stds.clear()
        self._heights.clear()
        self._before.clear()
        self._loose.clear()
        self._unusable = 0
        self._loose_unusable = 0
        self.in_contact = False

    def reset(self) -> None:
        """Forget the surface; the next :meth:`contact` starts a new identification."""
        self.surface = None
        self.samples = 0
        self.stiffness = self.config.stiffness

    def _at(self, back: int) -> float:
        """Tool height `back` samples ago (the oldest kept if there are fewer)."""
        index = max(len(self._heights) - 1 - back, 0)
        return self._heights[index]

    def _sample(self, force: float | None, force_std: float | None, dt: float,
                ratio: float | None = None, level: bool = True
                ) -> tuple[float, float, float] | None:
        """(delayed height, force, d (-z') then) of this cycle; None if not usable.

        ratio: the std gate (x the lowest level), `std_ratio` if None; level: this sample
        updates the lowest level (once per cycle).
        """
        c = self.config
        ratio = c.std_ratio if ratio is None else ratio
        if force is None or not math.isfinite(force):
            return None
        if force_std is not None and math.isfinite(force_std):
            # The level of sliding joints: the lowest running median, so that a single
            # sample's dip (the estimator's covariance at the end of a tare: 0.06 N against a
            # level of 0.31 N in case B) does not set a gate nothing passes afterwards.
            if level:
                self._stds.append(float(force_std))
            if level and len(self._stds) == self._stds.maxlen:
                self.lowest_std = min(self.lowest_std, statistics.median(self._stds))
            if force_std > ratio * self.lowest_std:
                return None
        then = self._at(c.delay)
        damper = 0.0
        window = min(c.rate_window, len(self._heights) - 1 - c.delay)
        if c.damping > 0.0 and window > 0 and dt > 0.0:
            damper = -c.damping * (then - self._at(c.delay + window)) / (window * dt)
        return then, force, damper

    def observe(self, height: float, force: float | None, force_std: float | None,
                dt: float) -> None:
        """Before contact: keep the tool height [m] and the force sample for the first fit."""
        self._heights.append(float(height))
        sample = self._sample(force, force_std, dt)
        if self.config.fallback_ratio > self.config.std_ratio:
            loose = self._sample(force, force_std, dt, self.config.fallback_ratio, False)
            self._loose_unusable = 0 if loose is not None else self._loose_unusable + 1
            if loose is not None:
                self._loose.append(loose)
            elif self._loose_unusable >= self.config.break_samples:
                self._loose.clear()
        if sample is None:
            # The fit window is the last run of usable samples, broken by `break_samples`
            # unusable ones in a row (a joint held by friction for that long: another regime).
            self._unusable += 1
            if self._unusable >= self.config.break_samples:
                self._before.clear()
        else:
            self._unusable = 0
            self._before.append(sample)

    def contact(self, fit_offset: bool = True) -> None:
        """Contact detected: fit the surface (and the estimate's offset) to the force's rise.

        fit_offset False: the estimate's zero is taken as it is (after a still tare the descent
        is another state of the joints than the tare, so an offset there says nothing about
        the samples in contact, which are still like the tare).
        """
        self.in_contact = True
        self.reset()
        self.offset = 0.0
        # No sample within std_ratio (the std of sliding joints rising as the tool presses):
        # the run within fallback_ratio (the contact detection's gate) rather than nothing.
        points = list(self._before) or list(self._loose)
        if not points:
            return
        c = self.config
        k = c.stiffness
        # F = b + k max(0, z_s - h): the free samples of the same unbroken run give the offset b
        # the estimate has in this state of the joints (used if beyond one sample's std: the
        # tare's zero went stale, a joint breaking free after it), the contact ones the
        # surface and the stiffness; later samples are corrected by the same offset. Start from
        # the samples with the most force and the prior k, then re-partition contact/free
        # until it settles.
        surface = max(h + (f - d) / k for h, f, d in points[-3:])
        offset = 0.0
        for _ in range(20):
            inside = [(h, f - d) for h, f, d in points if h < surface]   # the damper in contact
            free = [f for h, f, _ in points if h >= surface]
            if not inside:
                break
            offset = sum(free) / len(free) if free else 0.0
            if not fit_offset or not abs(offset) > self.lowest_std:
                offset = 0.0   # within one sample's noise: the tare's zero holds
            k = self._fit_stiffness(inside, offset, k)
            new = sum(h + (f - offset) / k for h, f in inside) / len(inside)
            if abs(new - surface) < 1e-9:
                surface = new
                break
            surface = new
        inside = [p for p in points if p[0] < surface]
        if inside:
            self.surface = surface
            self.offset = offset
            self.stiffness = k
            self.samples = len(inside)

    def _fit_stiffness(self, inside: list[tuple[float, float]], offset: float,
                       current: float) -> float:
        """Least-squares k of F - b = a - k h over the contact samples, with the prior on k.

        The prior's weight is (sample std / (stiffness_prior x stiffness))^2 samples' worth of
        information, so k follows the data where the ramp spans enough depth and the prior
        where it does not; the result is kept within the configured range.
        """
        c = self.config
        if c.stiffness_prior <= 0.0 or len(inside) < 3:
            return current
        sigma = self.lowest_std if math.isfinite(self.lowest_std) else 0.0
        weight = (sigma / (c.stiffness_prior * c.stiffness)) ** 2 if sigma > 0.0 else 0.0
        n = len(inside)
        mean_u = sum(-h for h, _ in inside) / n
        mean_y = sum(f - offset for _, f in inside) / n
        suu = sum((-h - mean_u) ** 2 for h, _ in inside)
        suy = sum((-h - mean_u) * (f - offset - mean_y) for h, f in inside)
        if suu + weight <= 0.0:
            return current
        k = (suy + weight * c.stiffness) / (suu + weight)
        return min(max(k, c.stiffness / c.stiffness_range), c.stiffness)

    def update(self, height: float, force: float | None, force_std: float | None,
               dt: float) -> float | None:
        """In contact: add one sample; return the model's normal force at `height` [N].

        height: tool height along the normal by the encoders [m]; force: the measured (estimated)
        normal force of this cycle [N], None if there is none; force_std: its standard deviation
        [N] (any scalar proportional to it will do), None if unknown (taken as well determined).
        None is returned while no surface has been identified yet.
        """
        c = self.config
        self._heights.append(float(height))
        sample = self._sample(force, force_std, dt)
        if sample is not None:
            then, force, damper = sample
            value = then + (force - self.offset - damper) / self.stiffness
            self.samples += 1
            gain = 1.0 / self.samples
            if c.time_constant > 0.0 and dt > 0.0:
                gain = max(gain, min(dt / c.time_constant, 1.0))
            self.surface = value if self.surface is None else \
                self.surface + gain * (value - self.surface)
        if self.surface is None:
            return None
        return self.stiffness * (self.surface - height)
