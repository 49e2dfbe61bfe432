"""Pre-set trajectories of the formation leader, with analytic derivatives.

Every trajectory is a frozen dataclass (loadable from TOML: plain floats and tuples)
with ``evaluate(t) -> (p, v, a)``: position (m), velocity (m/s) and acceleration (m/s^2)
in the NED frame (x north, y east, z down). ``t`` (s) is a float, giving arrays of
shape (3,), or an array of shape (T,), giving (T, 3).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from functools import cached_property
from typing import Union

import numpy as np

from .validation import number, show, vector

_STILL = 1e-6  # horizontal speed (m/s) / acceleration (m/s^2) treated as zero by `heading`


def _times(t) -> np.ndarray:
    """`t` as a float array of shape () or (T,)."""
    tt = np.asarray(t, dtype=float)
    if tt.ndim > 1:
        raise ValueError(f"t must be a scalar or of shape (T,), got shape {tt.shape}")
    if not np.isfinite(tt).all():
        raise ValueError("t must be finite")
    return tt


def _set(obj, **fields) -> None:
    for name, value in fields.items():
        object.__setattr__(obj, name, value)


class _Trajectory:
    """Shared `heading` of the trajectories; subclasses define `evaluate`."""

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def heading(self, t):
        """NED heading psi = atan2(v_y, v_x) in rad; a float for scalar t, else (T,).

        Where the horizontal speed is below 1e-6 m/s the heading is atan2(a_y, a_x) of the
        acceleration (the direction the leader is about to move), and where that is below
        1e-6 m/s^2 too, 0.0.
        """
        _, v, a = self.evaluate(t)
        psi = np.where(
            np.hypot(v[..., 0], v[..., 1]) >= _STILL,
            np.arctan2(v[..., 1], v[..., 0]),
            np.where(np.hypot(a[..., 0], a[..., 1]) >= _STILL, np.arctan2(a[..., 1], a[..., 0]), 0.0),
        )
        return float(psi) if psi.ndim == 0 else psi


@dataclass(frozen=True)
class Line(_Trajectory):
    """Constant velocity: p = start + velocity t."""

    start: tuple[float, float, float]
    """Position at t = 0 in m, NED."""
    velocity: tuple[float, float, float]
    """Constant velocity in m/s, NED."""

    def __post_init__(self) -> None:
        _set(
            self,
            start=vector("Line.start", self.start, 3),
            velocity=vector("Line.velocity", self.velocity, 3),
        )

    def evaluate(self, t):
        tt = _times(t)[..., None]
        v = np.asarray(self.velocity)
        p = np.asarray(self.start) + v * tt
        return p, np.broadcast_to(v, p.shape).copy(), np.zeros_like(p)


@dataclass(frozen=True)
class Sinusoid(_Trajectory):
    """Drift plus oscillation: p = start + velocity t + amplitude (sin(w t + phase) - sin(phase))."""

    start: tuple[float, float, float]
    """Position at t = 0 in m, NED."""
    velocity: tuple[float, float, float]
    """Mean velocity in m/s, NED."""
    amplitude: tuple[float, float, float]
    """Oscillation amplitude per axis in m."""
    period: float
    """Oscillation period in s, > 0 (w = 2 pi / period)."""
    phase: float = 0.0
    """Oscillation phase at t = 0 in rad."""

    def __post_init__(self) -> None:
        _set(
            self,
            start=vector("Sinusoid.start", self.start, 3),
            velocity=vector("Sinusoid.velocity", self.velocity, 3),
            amplitude=vector("Sinusoid.amplitude", self.amplitude, 3),
            period=number("Sinusoid.period", self.period, 0.0),
            phase=number("Sinusoid.phase", self.phase),
        )

    def evaluate(self, t):
        tt = _times(t)[..., None]
        w = 2.0 * math.pi / self.period
        amp, vel, arg = np.asarray(self.amplitude), np.asarray(self.velocity), w * tt + self.phase
        p = np.asarray(self.start) + vel * tt + amp * (np.sin(arg) - math.sin(self.phase))
        return p, vel + amp * w * np.cos(arg), -amp * w**2 * np.sin(arg)


@dataclass(frozen=True)
class Helix(_Trajectory):
    """p = center + (radius cos(w t + phase), radius sin(w t + phase), climb_rate t).

    Turns clockwise seen from above (north towards east).
    """

    center: tuple[float, float, float]
    """Point of the helix axis at t = 0, in m, NED."""
    radius: float
    """Horizontal radius in m, >= 0."""
    period: float
    """Time per turn in s, > 0 (w = 2 pi / period)."""
    climb_rate: float
    """Vertical speed in m/s along NED z: positive dives, negative climbs."""
    phase: float = 0.0
    """Angle from north at t = 0 in rad."""

    def __post_init__(self) -> None:
        _set(
            self,
            center=vector("Helix.center", self.center, 3),
            radius=number("Helix.radius", self.radius, 0.0, strict=False),
            period=number("Helix.period", self.period, 0.0),
            climb_rate=number("Helix.climb_rate", self.climb_rate),
            phase=number("Helix.phase", self.phase),
        )

    def evaluate(self, t):
        tt = _times(t)
        w, r = 2.0 * math.pi / self.period, self.radius
        cos, sin = np.cos(w * tt + self.phase), np.sin(w * tt + self.phase)
        p = np.asarray(self.center) + np.stack([r * cos, r * sin, self.climb_rate * tt], axis=-1)
        v = np.stack([-r * w * sin, r * w * cos, np.full_like(tt, self.climb_rate)], axis=-1)
        a = np.stack([-r * w**2 * cos, -r * w**2 * sin, np.zeros_like(tt)], axis=-1)
        return p, v, a


@dataclass(frozen=True)
class Waypoints(_Trajectory):
    """A C2 path through waypoints, starting and ending at rest.

    Knot times are the cumulative chord lengths divided by `speed`; each axis is a
    clamped cubic spline (zero end velocities), so the peak speed exceeds `speed` (1.5x
    for two waypoints). Before t = 0 the first point is held and after the last knot the
    last one, with zero velocity and acceleration (the acceleration jumps to zero there).
    """

    points: tuple[tuple[float, float, float], ...]
    """Waypoints in m, NED: at least 2, consecutive ones distinct."""
    speed: float
    """Nominal speed in m/s, > 0: chord length per unit of knot time."""

    def __post_init__(self) -> None:
        try:
            pts = np.asarray(self.points, dtype=float)
        except (TypeError, ValueError, OverflowError, RecursionError):
            raise ValueError(
                f"Waypoints.points must be a sequence of (x, y, z), got {show(self.points)}"
            ) from None
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 3:
            raise ValueError(f"Waypoints.points must be at least 2 points (x, y, z), got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"Waypoints.points must be finite, got {show(self.points)}")
        same = np.flatnonzero(np.linalg.norm(np.diff(pts, axis=0), axis=1) == 0.0)
        if same.size:
            raise ValueError(f"Waypoints.points[{same[0]}] and points[{same[0] + 1}] coincide")
        _set(
            self,
            points=tuple(tuple(float(x) for x in row) for row in pts),
            speed=number("Waypoints.speed", self.speed, 0.0),
        )

    @cached_property
    def _spline(self):
        # cached in the instance __dict__ (not a field: excluded from eq, hash, repr, pickle);
        # scipy.interpolate imported here: it is half a second of every process's start-up
        from scipy.interpolate import CubicSpline

        pts = np.asarray(self.points)
        chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        knots = np.concatenate([[0.0], np.cumsum(chord)]) / self.speed
        return CubicSpline(knots, pts, axis=0, bc_type="clamped")

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_spline"}

    @property
    def knots(self) -> np.ndarray:
        """(M,) time in s at which each waypoint is passed."""
        return self._spline.x.copy()

    @property
    def duration(self) -> float:
        """Time in s of arrival at the last waypoint."""
        return float(self._spline.x[-1])

    def evaluate(self, t):
        tt = _times(t)
        spline = self._spline
        tc = np.clip(tt, 0.0, spline.x[-1])
        moving = ((tt >= 0.0) & (tt <= spline.x[-1]))[..., None]
        return spline(tc), np.where(moving, spline(tc, 1), 0.0), np.where(moving, spline(tc, 2), 0.0)


Reference = Union[Line, Sinusoid, Helix, Waypoints]

REFERENCE_KINDS: dict[str, type] = {
    "line": Line,
    "sinusoid": Sinusoid,
    "helix": Helix,
    "waypoints": Waypoints,
}
"""Scenario-file ``kind`` name -> trajectory class."""


def max_speed(ref: Reference, duration: float, samples: int = 2001) -> float:
    """Largest ‖v‖ in m/s of `ref` over `samples` evenly spaced times on [0, `duration`] s."""
    duration = number("duration", duration, 0.0, strict=False)
    try:
        if isinstance(samples, bool):
            raise TypeError
        samples = operator.index(samples)
    except TypeError:
        raise ValueError(f"samples must be an integer, got {samples!r}") from None
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples!r}")
    _, v, _ = ref.evaluate(np.linspace(0.0, duration, samples))
    return float(np.linalg.norm(v, axis=-1).max())
