"""Joint disturbance models: Gaussian torques, LuGre friction (exact bristle step), dead zone."""

from __future__ import annotations

import math

import numba
import numpy as np


class GaussianTorque:
    """Zero-mean Gaussian disturbance torque per joint, white or first-order correlated.

    With correlation time tc > 0 it is the exact discretisation of an Ornstein-Uhlenbeck process
    (stationary std `std`); with tc = 0 every sample is independent.
    """

    def __init__(self, std: np.ndarray, correlation_time: float, dt: float,
                 rng: np.random.Generator) -> None:
        self.std = np.asarray(std, dtype=float)
        self.phi = float(np.exp(-dt / correlation_time)) if correlation_time > 0.0 else 0.0
        self.gain = float(np.sqrt(1.0 - self.phi**2))
        self.rng = rng
        self.enabled = bool(np.any(self.std > 0.0))
        self.value = self.std * rng.standard_normal(self.std.size) if self.enabled \
            else np.zeros(self.std.size)

    def sample(self) -> np.ndarray:
        """Advance one step and return the disturbance torque (n,)."""
        if self.enabled:
            noise = self.rng.standard_normal(self.std.size)
            self.value = self.phi * self.value + self.gain * self.std * noise
        return self.value


class LuGre:
    """LuGre friction per joint (eqs. 35-36), with the bristle state advanced exactly.

    dz/dt = v - sigma0 |v| z / g(v),   F = sigma0 z + sigma1(v) dz/dt + sigma2 v,
    g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2),   sigma1(v) = sigma1 exp(-(v/vs)^2).
    For v held over a step the z equation is linear, so z+ = z_ss + (z - z_ss) exp(-sigma0 |v|
    dt / g(v)) with z_ss = g(v) sign(v) / sigma0: stable for any sigma0 and step. The
    velocity-dependent sigma1(v) (the paper's notation) keeps the model passive when sliding.
    """

    def __init__(self, sigma0: np.ndarray, sigma1: np.ndarray, sigma2: np.ndarray,
                 coulomb: np.ndarray, stiction: np.ndarray, stribeck_velocity: np.ndarray) -> None:
        self.sigma0 = np.asarray(sigma0, dtype=float)
        self.sigma1 = np.asarray(sigma1, dtype=float)
        self.sigma2 = np.asarray(sigma2, dtype=float)
        self.coulomb = np.asarray(coulomb, dtype=float)
        self.stiction = np.asarray(stiction, dtype=float)
        self.vs = np.asarray(stribeck_velocity, dtype=float)
        self.z = np.zeros(self.sigma0.size)
        # Per joint: sigma0, sigma1, sigma2, Coulomb, stiction - Coulomb, 1 / Stribeck velocity.
        self.params = np.ascontiguousarray(np.stack(
            [self.sigma0, self.sigma1, self.sigma2, self.coulomb, self.stiction - self.coulomb,
             1.0 / self.vs], axis=1))

    def stribeck(self, v: np.ndarray) -> np.ndarray:
        """Return g(v), the Stribeck curve of the sliding friction magnitude."""
        return self.coulomb + (self.stiction - self.coulomb) * np.exp(-(v / self.vs) ** 2)

    def steady_state(self, v: np.ndarray) -> np.ndarray:
        """Return the friction torque when sliding steadily at velocity v."""
        v = np.asarray(v, dtype=float)
        return self.stribeck(v) * np.sign(v) + self.sigma2 * v

    def predict(self, v: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (friction torque, z at the step's end, dF/dv) for velocity v over a step."""
        return lugre_predict(self.params, np.asarray(v, dtype=float), self.z, dt)

    def step(self, v: np.ndarray, dt: float) -> np.ndarray:
        """Advance the bristle state with velocity v over dt and return the friction torque."""
        force, self.z, _ = self.predict(v, dt)
        return force


@numba.njit(cache=True)
def lugre_predict(params: np.ndarray, v: np.ndarray, z: np.ndarray, dt: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LuGre over one step at velocity v held: (friction, bristle state at the end, dF/dv).

    params (n, 6) as LuGre.params; z (n,) the bristle state at the step's start.
    """
    n = v.shape[0]
    forces, states, slopes = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        s0, s1, s2, fc, excess, inv_vs = params[i]
        vi, zi = v[i], z[i]
        ratio = vi * inv_vs
        bump = math.exp(-ratio * ratio)
        e = excess * bump
        g = fc + e                       # Stribeck curve g(v)
        dg = -2.0 * inv_vs * ratio * e
        sign = 1.0 if vi >= 0.0 else -1.0  # at v = 0 the step leaves z unchanged anyway
        speed = sign * vi
        inv_g = 1.0 / g
        s0dt = s0 * dt
        decay = math.exp(-s0dt * speed * inv_g)
        da = s0dt * (sign * g - speed * dg) * inv_g * inv_g
        z_ss = sign * g / s0
        offset = zi - z_ss
        z_new = z_ss + offset * decay    # exact step of dz/dt = v - s0 |v| z / g(v)
        dz_new = sign * dg / s0 * (1.0 - decay) - offset * decay * da
        damping = s1 * bump              # sigma1(v)
        rate = (z_new - zi) / dt
        forces[i] = s0 * z_new + damping * rate + s2 * vi
        states[i] = z_new
        slopes[i] = (s0 + damping / dt) * dz_new - 2.0 * inv_vs * ratio * damping * rate + s2
    return forces, states, slopes


def dead_zone(x: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Return D_alpha(x) of eq. 38: x - alpha above alpha, x + alpha below -alpha, else 0."""
    return x - np.minimum(np.maximum(x, -alpha), alpha)
