"""Environmental disturbances: ocean current, unknown external force, sensor noise.

Each disturbance is a frozen configuration with ``reset(rng, ...) -> state`` and a pure
``sample(state, ..., rng) -> (state, value)``: the state is a small tuple of arrays, returned anew,
and all randomness comes from the generator the environment made in ``reset(seed=...)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .layout import POSITION_BOUND, SPEED_BOUND
from .validation import integer, number, vector

__all__ = ["OceanCurrent", "CompositeForce", "SensorNoise", "SensorSuite", "USBL_CLASS", "MAX_FORCE_FRACTION"]


@dataclass(frozen=True)
class OceanCurrent:
    """An irrotational ocean current in NED: a constant mean plus slowly varying speed and
    direction, each a first-order Gauss-Markov process (Fossen 2021, Sec. 10.3.1, the model used in
    the Python Vehicle Simulator's REMUS 100 example: V_dot = -mu V + w). We use its exact
    discretisation over the control period, so the stationary standard deviation is the one given,
    whatever dt."""

    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean current velocity (north, east, down), m/s."""
    speed_std: float = 0.0
    """Stationary standard deviation of the horizontal speed variation, m/s."""
    direction_std: float = 0.0
    """Stationary standard deviation of the horizontal direction variation, rad."""
    time_constant: float = 30.0
    """Correlation time 1/mu of both processes, s."""

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "velocity", vector("current.velocity", self.velocity, 3))
        if max(map(abs, self.velocity)) > SPEED_BOUND:  # as fast as no vehicle may be
            raise ValueError(f"current.velocity must be within +-{SPEED_BOUND:g} m/s, got {self.velocity}")
        speed_std = number("current.speed_std", self.speed_std, 0.0, strict=False, high=SPEED_BOUND)
        set_(self, "speed_std", speed_std)
        set_(self, "direction_std", number("current.direction_std", self.direction_std, 0.0, strict=False))
        set_(self, "time_constant", number("current.time_constant", self.time_constant, 0.0))

    @property
    def varying(self) -> bool:
        return self.speed_std > 0 or self.direction_std > 0

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Initial (speed deviation, direction deviation), drawn from the stationary law."""
        return (
            rng.normal(size=2) * np.array([self.speed_std, self.direction_std])
            if self.varying
            else np.zeros(2)
        )

    def velocity_of(self, state: np.ndarray) -> np.ndarray:
        """NED current velocity for a state, (3,)."""
        vn, ve, vd = self.velocity
        speed = max(math.hypot(vn, ve) + float(state[0]), 0.0)
        beta = math.atan2(ve, vn) + float(state[1])
        return np.array([speed * math.cos(beta), speed * math.sin(beta), vd])

    def sample(self, state: np.ndarray, dt: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt; returns (new state, NED current velocity (3,))."""
        if self.varying:
            a = math.exp(-dt / self.time_constant)
            state = a * state + math.sqrt(1 - a * a) * rng.normal(size=2) * np.array(
                [self.speed_std, self.direction_std]
            )
        return state, self.velocity_of(state)


MAX_FORCE_FRACTION = 100.0
"""The largest disturbance (sinusoid peak or noise standard deviation) as a fraction of the force
limits: 100 x tau_max, far beyond what any vehicle rejects (the presets' largest is 0.08)."""


@dataclass(frozen=True)
class CompositeForce:
    """The unknown external force tau_d(t) in body axes: per agent and per DOF, a sum of sinusoids
    with seeded amplitudes, frequencies and phases, plus optional white noise, both sized as
    fractions of the vehicle's generalised force limits (so the K, M parts stay within what the
    onboard stabiliser rejects)."""

    amplitude: tuple[float, float, float, float, float, float] = (0.0,) * 6
    """Peak of the sinusoidal part per DOF (X, Y, Z, K, M, N), as a fraction of tau_max."""
    components: int = 3
    """Sinusoids per DOF."""
    frequency_range: tuple[float, float] = (0.02, 0.2)
    """Frequencies are drawn uniformly from this range, Hz."""
    noise: tuple[float, float, float, float, float, float] = (0.0,) * 6
    """Standard deviation of white noise per DOF (new draw every control step), fraction of tau_max."""

    def __post_init__(self):
        set_ = object.__setattr__
        for f in ("amplitude", "noise"):
            v = vector(f"force.{f}", getattr(self, f), 6, 0.0)
            if max(v) > MAX_FORCE_FRACTION:
                raise ValueError(
                    f"force.{f} must be at most {MAX_FORCE_FRACTION:g} (x tau_max) in every entry, got {v}"
                )
            set_(self, f, v)
        set_(
            self,
            "frequency_range",
            vector("force.frequency_range", self.frequency_range, 2, 0.0, strict=True),
        )
        lo, hi = self.frequency_range
        if not lo <= hi:
            raise ValueError(f"force.frequency_range: need low <= high, got {self.frequency_range}")
        set_(self, "components", integer("force.components", self.components, 1, 64))

    def reset(self, rng: np.random.Generator, tau_max: np.ndarray) -> tuple[np.ndarray, ...]:
        """Draw per-agent sinusoids. tau_max (N, 6). Returns (amp (N,6,K), omega (N,6,K),
        phase (N,6,K), noise_std (N,6))."""
        tau_max = np.asarray(tau_max, dtype=float)
        n, K = tau_max.shape[0], self.components
        weights = rng.uniform(0.5, 1.0, size=(n, 6, K))
        weights /= weights.sum(-1, keepdims=True)
        amp = weights * (np.asarray(self.amplitude) * tau_max)[..., None]
        omega = 2 * np.pi * rng.uniform(*self.frequency_range, size=(n, 6, K))
        phase = rng.uniform(0, 2 * np.pi, size=(n, 6, K))
        return amp, omega, phase, np.asarray(self.noise) * tau_max

    @staticmethod
    def sample(state: tuple[np.ndarray, ...], t: float, rng: np.random.Generator) -> np.ndarray:
        """tau_d at time t, (N, 6)."""
        amp, omega, phase, noise_std = state
        tau = np.einsum("ijk,ijk->ij", amp, np.sin(omega * t + phase))
        if noise_std.any():
            tau = tau + rng.normal(size=noise_std.shape) * noise_std
        return tau


@dataclass(frozen=True)
class SensorNoise:
    """Zero-mean Gaussian noise on each agent's measurement of its own state (standard deviations)."""

    _prefix: ClassVar[str] = "noise"  # what its errors name (the scenario's table)

    position: float = 0.0
    """m."""
    attitude: float = 0.0
    """rad."""
    linear_velocity: float = 0.0
    """m/s."""
    angular_velocity: float = 0.0
    """rad/s."""

    def __post_init__(self):
        # bounded as what they perturb: positions, angles (beyond pi the noise is uniform anyway)
        # and speeds no vehicle may exceed
        highs = {
            "position": POSITION_BOUND,
            "attitude": math.pi,
            "linear_velocity": SPEED_BOUND,
            "angular_velocity": SPEED_BOUND,
        }
        for f, high in highs.items():
            v = number(f"{self._prefix}.{f}", getattr(self, f), 0.0, strict=False, high=high)
            object.__setattr__(self, f, v)

    @property
    def std(self) -> np.ndarray:
        """Per-component standard deviation of the 12-vector (eta, nu)."""
        return np.repeat([self.position, self.attitude, self.linear_velocity, self.angular_velocity], 3)

    @property
    def active(self) -> bool:
        return bool(self.std.any())

    def sample(self, rng: np.random.Generator, n_agents: int) -> np.ndarray:
        """Noise to add to the true states, (N, 12); zeros (and no draw) when inactive."""
        if not self.active:
            return np.zeros((n_agents, 12))
        return rng.normal(size=(n_agents, 12)) * self.std


@dataclass(frozen=True)
class SensorSuite(SensorNoise):
    """A sensor suite as declared (``Scenario.sensors``): the standard deviations per channel a
    designer works from, which may differ from the noise simulated (:class:`SensorNoise`)."""

    _prefix: ClassVar[str] = "sensors"


USBL_CLASS = SensorSuite(position=0.025, attitude=0.003, linear_velocity=0.01, angular_velocity=0.003)
"""A USBL/DVL/AHRS-class suite for a BlueROV2-size vehicle (standard deviations: m, rad, m/s,
rad/s), chosen by us: what the noisy presets declare (``Scenario.sensors``) and what their rules'
noise gates therefore read. It is the specification every rule was given before contract v3
(``NOMINAL_SENSOR``); ``paper_wc2`` simulates 0.02 m, 0.002 rad, 0.01 m/s and 0.002 rad/s."""
