"""Scenarios: a frozen, typed dataclass tree, loadable from and savable to TOML.

A scenario is everything an episode needs except the seed: vehicles, start, formation, the
leader's reference, obstacles, disturbances, channel, reward weights, observation sizes, timing.
Named presets are TOML files in ``auv_marl/scenario_files/`` and are listed by
:func:`list_scenarios`; :func:`load_scenario` takes a preset name or a path.

Loading is strict: an unknown key, a value of the wrong type or an impossible value is a
``ScenarioError`` naming the key (``scenario.current.speed_std: ...``).
"""

from __future__ import annotations

import dataclasses
import numbers
import sys
import tomllib
import types
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import numpy as np
import tomli_w

from .channel import ChannelConfig
from .disturbances import CompositeForce, OceanCurrent, SensorNoise, SensorSuite
from .layout import ACTION_MODES, MAX_PLAN_MOVES, POSITION_BOUND, SPEED_BOUND, TIME_BOUND, ObsLayout
from .obstacles import Cylinder, ObstacleSet, Sphere, random_field
from .packets import SENDER_SUPPLIED, frame_bytes
from .reference import REFERENCE_KINDS, Helix, Line, Sinusoid, Waypoints
from .validation import MAX_INT, check_allocation, integer, number, path_component, show, vector
from .vehicles import Vehicle

__all__ = [
    "Scenario",
    "Initial",
    "Formation",
    "Mismatch",
    "RewardWeights",
    "ObservationConfig",
    "ObstacleField",
    "ScenarioError",
    "load_scenario",
    "list_scenarios",
    "scenario_from_dict",
    "scenario_to_dict",
    "save_scenario",
    "SCENARIO_DIR",
]

SCENARIO_DIR = Path(__file__).with_name("scenario_files")
#: The registered presets, in the order ``auv-marl list`` shows them. A test checks that this
#: list and the TOML files in SCENARIO_DIR are the same set.
PRESETS = ("paper_wc1", "paper_wc2", "obstacles", "cluttered", "tuning")


MIN_DT = 1e-4
"""s: the shortest control period a scenario may have. 100x finer than the presets' 0.02 s (and
than any rate the vehicles' 10 rad/s stabiliser and autopilot need); with the episode at most
:data:`~auv_marl.layout.TIME_BOUND` long it also bounds the step count (36 million), so that
``duration / dt`` never overflows."""
MAX_SUBSTEPS = 64
"""The most RK4 substeps per control period. The substep-halving test shows 2 already hold a
50 s replay within 0.2 mm; each substep costs a full pass of the physics kernel, so 64 is 32x the
presets' cost per step (a few ms for five vehicles), while 10**5 would be a second per step."""
MAX_OBS_SLOTS = 1000
"""The most slots each of ``observation.preview_points``, ``neighbours`` and ``obstacles`` may
have (the presets: 20, 4 and 4; 1,000 preview points at 0.2 s are 200 s of preview): a bound on the
observation's size, which every agent's buffers and spaces repeat."""
MAX_FIELD_COUNT = 1000
"""The most obstacles an ``obstacle_field`` may ask for: the field is placed when the scenario is
loaded, one candidate at a time against those already placed (quadratic: 1,000 take about 0.1 s,
10,000 seconds), and within :func:`~auv_marl.obstacles.random_field`'s 10,000 candidates."""
MAX_MISMATCH = 10.0
"""The largest relative model error (``mismatch.*``): the true plant at 11 x the nominal one."""
MAX_WEIGHT = 1e6
"""The largest reward weight (the presets' are 0.01 to 10): with the errors bounded by the arena
and the speeds by :data:`~auv_marl.layout.SPEED_BOUND`, every reward stays finite."""
MIN_SAFE_DISTANCE = 1e-3
"""m: the smallest ``reward.safe_distance`` (the barrier divides the clearance by it)."""
MAX_FILE_BYTES = 1 << 20
"""The largest scenario file :func:`load_scenario` reads: 1 MiB, about half a second for Python's
TOML parser (the presets are 2-3 KB; a thousand inline obstacles are about 60 KB)."""


class ScenarioError(ValueError):
    """A scenario that cannot be built; the message names the offending key."""


def _scenario_check(check, *args, **kwargs):
    """A :mod:`~auv_marl.validation` check whose ValueError becomes a ScenarioError."""
    try:
        return check(*args, **kwargs)
    except ValueError as e:
        raise ScenarioError(str(e)) from None


Reference = Union[Line, Sinusoid, Helix, Waypoints]
Obstacle = Union[Sphere, Cylinder]
#: Tagged unions: the TOML table carries ``kind = "..."``.
_KINDS: dict[Any, dict[str, type]] = {
    Reference: REFERENCE_KINDS,
    Obstacle: {"sphere": Sphere, "cylinder": Cylinder},
}

Vec3 = tuple[float, float, float]


def _finite_positive(name: str, value: float, allow_zero: bool = False) -> None:
    try:
        number(f"scenario.{name}", value, 0.0, strict=not allow_zero)
    except ValueError as e:
        raise ScenarioError(str(e)) from None


@dataclass(frozen=True)
class Initial:
    """Start state of every agent (agent 0 is the leader)."""

    positions: tuple[Vec3, ...] = ()
    """NED start positions, m, one per agent."""
    headings: tuple[float, ...] = ()
    """Start headings psi, rad, one per agent (empty: all 0, i.e. north)."""


@dataclass(frozen=True)
class Formation:
    """Desired formation: follower i should sit at p_0 + o_i (the paper's o_i = -d_fi)."""

    offsets: tuple[Vec3, ...] = ()
    """Offsets o_i of followers 1..N-1 relative to the leader, m."""
    rotate_with_leader: bool = False
    """False: offsets fixed in NED (the paper). True: offsets are in the leader's heading frame and
    rotate with its yaw, o_i^n = Rz(psi_0) o_i."""


@dataclass(frozen=True)
class Mismatch:
    """Relative error of the true plant against the nominal model the controllers are given."""

    mass: float = 0.0
    """On mass and rotational inertia (the displaced volume follows, trim is kept)."""
    added_mass: float = 0.0
    """On every added-mass coefficient."""
    damping: float = 0.0
    """On every linear and quadratic damping coefficient."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the per-agent reward ``r = -(w_z1 ‖z1‖^2 + w_z2 ‖z2‖^2 + w_heading e_psi^2
    + w_effort ‖tau/tau_max‖^2 / 4 + w_trigger_price [triggered] + w_collision [collided]
    + w_barrier b(clearance))``: every quantity the evaluation scores is priced."""

    z1: float = 1.0
    """Per m^2 of squared position (formation) error."""
    z2: float = 0.5
    """Per (m/s)^2 of squared body-axis velocity error."""
    heading: float = 1.0
    """Per rad^2 of squared heading error against the reference path's heading (the evaluation's
    heading measure; 5 deg of error costs as much as 8.7 cm of formation error)."""
    effort: float = 0.01
    """Per unit mean squared normalised command (X, Y, Z, N)."""
    trigger_price: float = 0.01
    """Per trigger, that is per actuator update (a solve for the scripted methods; its broadcast may
    wait for the modem, ``channel.packet_rate``): the trigger price (:class:`~auv_marl.price.TriggerPrice`;
    the TOML key ``trigger_price``, or its older spelling ``trigger``)."""
    collision: float = 10.0
    """Per step spent in collision."""
    barrier: float = 1.0
    """Scale of the obstacle-proximity barrier b = ((d_safe - c)_+ / d_safe)^2."""
    safe_distance: float = 1.0
    """d_safe, m: clearance below which the barrier acts."""


@dataclass(frozen=True)
class ObservationConfig:
    """Sizes of the fixed slots of the observation."""

    preview_points: int = 20
    """Future reference points in the leader's preview."""
    preview_dt: float = 0.2
    """Spacing of the preview points, s (20 x 0.2 s = a 4 s MPC horizon)."""
    neighbours: int = 4
    """Neighbour packet slots (the K nearest received)."""
    obstacles: int = 4
    """Obstacle slots (the K nearest within sensor range)."""
    sensor_range: float = 15.0
    """Obstacle sensing range (signed distance), m."""


@dataclass(frozen=True)
class ObstacleField:
    """A seeded random field of obstacles, generated from its own seed when the scenario is
    loaded: part of the scenario's data (every method and every episode sees the same field),
    kept clear of the leader's reference path and of the start positions."""

    count: int = 0
    """Number of obstacles (0: no field)."""
    seed: int = 0
    """Seed of the field's own generator."""
    low: Vec3 = (0.0, 0.0, 0.0)
    """Lower corner of the region, NED m."""
    high: Vec3 = (10.0, 10.0, 10.0)
    """Upper corner of the region, NED m."""
    radius_range: tuple[float, float] = (0.5, 1.5)
    """Obstacle radii, m."""
    cylinder_fraction: float = 0.3
    """Share of vertical cylinders (the rest are spheres)."""
    path_margin: float = 2.0
    """Minimum clearance of the leader's reference path and the start positions, m."""


@dataclass(frozen=True)
class Scenario:
    """One episode's world. See the README's scenario table for the presets."""

    name: str = "custom"
    """Label, and the stem of the files a run of it is stored in: 1-100 letters, digits and
    ``. _ - + @``, not starting with ``.`` or ``-`` (:func:`~auv_marl.validation.path_component`),
    so that no name can place a file outside the output directory."""
    description: str = ""
    """One line for ``auv-marl list``."""
    dt: float = 0.02
    """Control period, s, at least :data:`MIN_DT` (1e-4 s). The paper states none; its Table 3 (up
    to 2,075 triggers in 50 s) bounds it at <= 0.024 s, so the paper scenarios use 0.02 s (2,500
    steps)."""
    duration: float = 50.0
    """Episode length, s (truncation), a whole number of dt, at most
    :data:`~auv_marl.layout.TIME_BOUND`."""
    substeps: int = 1
    """RK4 substeps per control period, 1 to :data:`MAX_SUBSTEPS` (64: each costs a full physics
    pass; the substep-halving test shows 2 already hold a 50 s replay within 0.2 mm)."""
    vehicle: Vehicle = field(default_factory=Vehicle)
    """The nominal vehicle (every agent; controllers are built from it)."""
    mismatch: Mismatch = field(default_factory=Mismatch)
    """True plant = nominal vehicle with these relative errors."""
    initial: Initial = field(default_factory=Initial)
    formation: Formation = field(default_factory=Formation)
    reference: Reference = field(
        default_factory=lambda: Line(start=(0.0, 0.0, 5.0), velocity=(0.25, 0.0, 0.0))
    )
    """The leader's pre-set trajectory."""
    obstacles: tuple[Obstacle, ...] = ()
    """Fixed obstacles."""
    obstacle_field: ObstacleField = field(default_factory=ObstacleField)
    """A seeded random field added to ``obstacles``."""
    current: OceanCurrent = field(default_factory=OceanCurrent)
    force: CompositeForce = field(default_factory=CompositeForce)
    """Unknown external force tau_d."""
    noise: SensorNoise = field(default_factory=SensorNoise)
    """The sensor noise simulated: the truth, which no policy reads."""
    sensors: SensorSuite = field(default_factory=SensorSuite)
    """The sensor suite the vehicles are declared to carry (standard deviations per channel): the
    specification a designer works from, and the only one the rules' noise gates read (the truth,
    ``noise``, may differ: a scenario can declare a USBL-class suite and simulate worse). Default:
    ideal sensors, so a rule's own threshold is its floor; the noisy presets declare
    :data:`~auv_marl.disturbances.USBL_CLASS`."""
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    reward: RewardWeights = field(default_factory=RewardWeights)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    arena: float = 500.0
    """Sane bound, m: a vehicle farther than this from the origin (or any non-finite state)
    truncates the episode with ``info['diverged']``."""
    terminate_on_collision: bool = False
    """End an agent's episode when it collides (otherwise collisions are counted and penalised)."""
    action_mode: str = "moment"
    """What the action's fourth component commands (:data:`~auv_marl.layout.ACTION_MODES`):
    "moment" -- the yaw moment N, normalised by its limit; "heading" -- a heading set-point,
    [-1, 1] <-> [-pi, pi), that the vehicle's autopilot holds at the physics rate (as its
    stabiliser holds roll and pitch; gains ``Vehicle.heading_wn``, ``heading_zeta``), latched on a
    trigger with a heading-rate feed-forward from what the agent knows then: its observation's
    ``ref_r`` (the leader: the path's heading rate; a follower: the yaw rate in the leader's last
    packet). The set-point advances by that rate until the next trigger. The effort term then
    counts X, Y, Z only."""
    plan_moves: int = 1
    """Moves per plan the vehicle's actuator plays, 1 to :data:`~auv_marl.layout.MAX_PLAN_MOVES`.
    1 (the default): the zero-order hold, the action is [X, Y, Z, N, trigger]. P > 1: on a trigger
    the agent sends a plan of P moves, [move 0, trigger, move 1, ..., move P - 1] (4 components
    each, as the first), and the actuator plays move j at the j-th step after the trigger, then
    holds the last, until the next trigger (a control-input generator at the actuator, as in Lunze
    & Lehmann 2010, "A state-feedback approach to event-based control", Automatica 46(1)); the plan
    is one actuator update, and its bytes ride in the broadcast frame
    (:func:`~auv_marl.packets.frame_bytes`), which must fit ``channel.packet_bytes``."""

    def __post_init__(self):
        _check_fields(self, "scenario")
        try:
            path_component("scenario.name", self.name)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        _finite_positive("dt", self.dt)
        _finite_positive("duration", self.duration)
        _finite_positive("arena", self.arena)
        _scenario_check(number, "scenario.dt", self.dt, MIN_DT, strict=False)
        if self.action_mode not in ACTION_MODES:
            raise ScenarioError(
                f"scenario.action_mode: must be one of {ACTION_MODES}, got {show(self.action_mode)}"
            )
        if self.arena > POSITION_BOUND:
            raise ScenarioError(
                f"scenario.arena: at most {POSITION_BOUND:g} m (the observation's position bound), "
                f"got {self.arena!r}"
            )
        if self.duration > TIME_BOUND:
            raise ScenarioError(
                f"scenario.duration: at most {TIME_BOUND:g} s (the observation's time bound), "
                f"got {self.duration!r}"
            )
        substeps = _scenario_check(integer, "scenario.substeps", self.substeps, 1, MAX_SUBSTEPS)
        object.__setattr__(self, "substeps", substeps)
        moves = _scenario_check(integer, "scenario.plan_moves", self.plan_moves, 1, MAX_PLAN_MOVES)
        object.__setattr__(self, "plan_moves", moves)
        if frame_bytes(moves) > self.channel.packet_bytes:
            raise ScenarioError(
                f"scenario.plan_moves: a plan of {moves} moves makes a frame of {frame_bytes(moves)} bytes; "
                f"channel.packet_bytes is {self.channel.packet_bytes}: raise it (a PSK modem frame carries "
                "64-256 bytes) or plan fewer moves"
            )
        steps = self.duration / self.dt  # finite: dt >= MIN_DT, duration <= TIME_BOUND
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
            raise ScenarioError(
                f"scenario.duration: must be a whole number (at least 1) of dt ({self.dt}), "
                f"got {self.duration}"
            )
        n = len(self.initial.positions)
        if n < 1:
            raise ScenarioError("scenario.initial.positions: at least one agent (the leader) is needed")
        if len(self.formation.offsets) != n - 1:
            raise ScenarioError(
                f"scenario.formation.offsets: {n} agents in initial.positions need {n - 1} follower offsets, "
                f"got {len(self.formation.offsets)}"
            )
        if self.initial.headings and not np.all(np.isfinite(np.asarray(self.initial.headings, dtype=float))):
            raise ScenarioError(
                f"scenario.initial.headings: values must be finite, got {show(self.initial.headings)}"
            )
        if self.initial.headings and len(self.initial.headings) != n:
            raise ScenarioError(
                f"scenario.initial.headings: need {n} headings, got {len(self.initial.headings)}"
            )
        for key, arr in (
            ("initial.positions", self.initial.positions),
            ("formation.offsets", self.formation.offsets),
        ):
            a = np.asarray(arr, dtype=float).reshape(-1, 3) if len(arr) else np.zeros((0, 3))
            if not np.all(np.isfinite(a)):
                raise ScenarioError(f"scenario.{key}: values must be finite")
        o = self.observation
        for key in ("preview_points", "neighbours", "obstacles"):
            _scenario_check(integer, f"scenario.observation.{key}", getattr(o, key), 0, MAX_OBS_SLOTS)
        # the preview's times and the sensed distances within the observation's bounds
        _scenario_check(number, "scenario.observation.preview_dt", o.preview_dt, 0.0, high=TIME_BOUND)
        _scenario_check(number, "scenario.observation.sensor_range", o.sensor_range, 0.0, high=POSITION_BOUND)
        for f in fields(RewardWeights):
            name, value = f"scenario.reward.{f.name}", getattr(self.reward, f.name)
            if f.name == "safe_distance":
                _scenario_check(number, name, value, MIN_SAFE_DISTANCE, strict=False, high=POSITION_BOUND)
            else:
                _scenario_check(number, name, value, 0.0, strict=False, high=MAX_WEIGHT)
        for f in fields(Mismatch):
            v = getattr(self.mismatch, f.name)
            _scenario_check(
                number, f"scenario.mismatch.{f.name} (a relative error)", v, -1.0, high=MAX_MISMATCH
            )
        try:
            self.plant  # noqa: B018 - the true vehicle must be a valid one too
        except ValueError as e:
            raise ScenarioError(f"scenario.mismatch: the true plant is not a valid vehicle: {e}") from None
        of = self.obstacle_field
        try:
            integer("scenario.obstacle_field.seed", of.seed, 0)
            integer("scenario.obstacle_field.count", of.count, 0, MAX_INT)
            for key in ("low", "high", "radius_range"):
                v = vector(
                    f"scenario.obstacle_field.{key}", getattr(of, key), 2 if key == "radius_range" else 3
                )
                if max(map(abs, v)) > POSITION_BOUND:  # the field's obstacles within the bound
                    raise ValueError(
                        f"scenario.obstacle_field.{key} must be within +-{POSITION_BOUND:g} m (the "
                        f"observation's position bound), got {v}"
                    )
            number("scenario.obstacle_field.cylinder_fraction", of.cylinder_fraction, 0.0, strict=False)
            number("scenario.obstacle_field.path_margin", of.path_margin, 0.0, strict=False)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        if of.count and not (0 < of.radius_range[0] <= of.radius_range[1]):
            raise ScenarioError(
                f"scenario.obstacle_field.radius_range: need 0 < low <= high, got {of.radius_range}"
            )
        if of.count and np.any(np.asarray(of.low) > np.asarray(of.high)):
            raise ScenarioError(
                f"scenario.obstacle_field.high: must be >= low componentwise, got low={of.low}, "
                f"high={of.high}"
            )
        if not 0 <= of.cylinder_fraction <= 1:
            raise ScenarioError(
                f"scenario.obstacle_field.cylinder_fraction: must be in [0, 1], got {of.cylinder_fraction}"
            )

        starts = np.asarray(self.initial.positions, dtype=float).reshape(-1, 3)
        outside = np.flatnonzero(np.abs(starts).max(axis=1) >= self.arena)
        if outside.size:
            i = int(outside[0])
            raise ScenarioError(
                f"scenario.initial.positions[{i}]: {starts[i].tolist()} lies outside the arena "
                f"(|x|, |y|, |z| < arena = {self.arena:g} m)"
            )
        offsets = np.asarray(self.formation.offsets, dtype=float).reshape(-1, 3)
        far = np.flatnonzero(np.abs(offsets).max(axis=1) > 2 * POSITION_BOUND)
        if far.size:
            i = int(far[0])
            raise ScenarioError(
                f"scenario.formation.offsets[{i}]: {offsets[i].tolist()} puts the slot beyond every arena "
                f"(each component within +-{2 * POSITION_BOUND:g} m, twice the position bound)"
            )
        self._check_reference()
        try:
            check_allocation(self.allocation_estimate())
        except ValueError as e:
            raise ScenarioError(f"scenario.{e}") from None
        if of.count > MAX_FIELD_COUNT:
            raise ScenarioError(
                f"scenario.obstacle_field.count: at most {MAX_FIELD_COUNT} obstacles "
                f"(auv_marl.scenarios.MAX_FIELD_COUNT), got {show(of.count)}"
            )
        if of.count:  # placed now, so that a field that cannot be placed is refused at load
            try:
                field_set = self._random_field()
            except ValueError as e:
                raise ScenarioError(f"scenario.obstacle_field: {e}") from None
            object.__setattr__(self, "_field_set", field_set)

    def _check_reference(self) -> None:
        """The leader's reference over the episode (sampled as the obstacle field's clearance
        test samples it) is finite, within the observation's position bound (no arena is larger)
        and no faster than :data:`~auv_marl.layout.SPEED_BOUND` (what no vehicle may exceed)."""
        t = np.linspace(0.0, self.duration, max(200, int(self.duration * 4)))
        try:
            with np.errstate(all="ignore"):
                p, v, a = (np.asarray(x, dtype=float) for x in self.reference.evaluate(t))
        except ArithmeticError as e:  # e.g. (2 pi / period)**2 beyond the float range
            raise ScenarioError(f"scenario.reference: cannot be evaluated over the episode ({e})") from None
        for what, arr in (("position", p), ("velocity", v), ("acceleration", a)):
            bad = np.flatnonzero(~np.isfinite(arr).all(axis=-1))
            if bad.size:
                raise ScenarioError(f"scenario.reference: its {what} is not finite at t = {t[bad[0]]:g} s")
        far = np.flatnonzero(np.abs(p).max(axis=-1) > POSITION_BOUND)
        if far.size:
            i = int(far[0])
            raise ScenarioError(
                f"scenario.reference: the path reaches {p[i].tolist()} at t = {t[i]:g} s, beyond the "
                f"observation's position bound (+-{POSITION_BOUND:g} m; no arena is larger)"
            )
        speed = np.linalg.norm(v, axis=-1)
        fast = np.flatnonzero(speed > SPEED_BOUND)
        if fast.size:
            i = int(fast[0])
            raise ScenarioError(
                f"scenario.reference: its speed reaches {speed[i]:.3g} m/s at t = {t[i]:g} s, beyond "
                f"{SPEED_BOUND:g} m/s (auv_marl.layout.SPEED_BOUND: a vehicle that fast has diverged)"
            )

    def allocation_estimate(self) -> dict[str, float]:
        """Bytes one episode of this scenario allocates beyond a fixed overhead, by the key that
        drives each part (checked against :data:`~auv_marl.validation.MAX_ALLOCATION`): the
        channel's delivery buffer (slots x listening pairs x packet), the obstacle arrays and their
        per-step distance table, the random field's clearance test against the path, and the
        episode's stored trajectory."""
        n = len(self.initial.positions)
        slots = self.channel.delay_steps + self.channel.delay_jitter_steps + 2
        shapes = len(self.obstacles) + max(self.obstacle_field.count, 0)
        path_points = max(200, int(self.duration * 4))
        steps = self.duration / self.dt
        o = self.observation
        size = ObsLayout(
            o.preview_points,
            o.neighbours,
            o.obstacles,
            n,
            action_mode=self.action_mode,
            plan_moves=self.plan_moves,
            intent=self.channel.packet_acceleration in SENDER_SUPPLIED,
        ).size
        return {
            "channel.delay_steps": 8.0 * slots * n * n * 16,
            "obstacle_field.count": 8.0 * shapes * (16 + 4 * n)
            + 8.0 * max(self.obstacle_field.count, 0) * (path_points + n) * 2,
            "duration": 8.0 * steps * n * 64,
            # float32 entries: the buffer, every agent's space bounds, the returned copies and the
            # builder's float64 temporaries
            "observation": 4.0 * n * size * 8,
        }

    # ------------------------------------------------------------------ derived
    @property
    def n_agents(self) -> int:
        return len(self.initial.positions)

    @property
    def steps(self) -> int:
        """Control steps per episode."""
        return int(round(self.duration / self.dt))

    @property
    def plant(self) -> Vehicle:
        """The true vehicle (nominal + mismatch)."""
        m = self.mismatch
        return self.vehicle.with_mismatch(m.mass, m.added_mass, m.damping)

    def obstacle_set(self) -> ObstacleSet:
        """Fixed obstacles plus the seeded field (deterministic)."""
        shapes = list(self.obstacles)
        if self.obstacle_field.count:
            field_set = self.__dict__.get("_field_set")
            field_set = self._random_field() if field_set is None else field_set
            shapes += list(field_set.shapes())
        return ObstacleSet.from_shapes(shapes)

    def _random_field(self) -> ObstacleSet:
        """The seeded field (placed at load: :meth:`obstacle_set` reuses it)."""
        of = self.obstacle_field
        t = np.linspace(0.0, self.duration, max(200, int(self.duration * 4)))
        path = np.asarray(self.reference.evaluate(t)[0])
        starts = np.asarray(self.initial.positions, dtype=float)
        return random_field(
            np.random.default_rng(of.seed),
            of.count,
            of.low,
            of.high,
            of.radius_range,
            of.cylinder_fraction,
            keep_clear=[(path, of.path_margin), (starts, of.path_margin)],
        )

    def replace(self, **changes) -> Scenario:
        """A copy with some top-level fields changed (validated again, with the TOML path's type
        rules: a wrong type or an unknown key is a :class:`ScenarioError` naming it)."""
        known = {f.name for f in fields(self) if f.init}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ScenarioError(f"scenario.{unknown[0]}: unknown key; valid keys: {', '.join(sorted(known))}")
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------- strict (de)serialisation
def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _as_float(value, path: str) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer such as 10**400
        raise ScenarioError(f"{path}: {show(value)} is beyond the float range (|x| < 1.8e308)") from None


def _walk(value, tp, path: str, build: bool):
    """The scenario's type rules, one walk for both entry points: with ``build``, TOML data
    (tables, arrays, scalars) converted to the config classes (tables become dataclasses, a
    tagged union's table its ``kind``'s class, arrays tuples, numbers floats); without, an
    already built value (the Python API: a ``Scenario(...)``, ``replace`` or override) checked
    by the same rules and returned as it is. Either way a string is not a bool, a bool not an
    integer, a nested config the right class; a ScenarioError names the path."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if tp in _KINDS:
        kinds = _KINDS[tp]
        if build:
            if not isinstance(value, dict):
                raise ScenarioError(f"{path}: expected a table with a 'kind' key, got {show(value)}")
            kind = value.get("kind")
            if not isinstance(kind, str) or kind not in kinds:
                raise ScenarioError(
                    f"{path}.kind: unknown kind {show(kind)}; valid kinds: {', '.join(kinds)}"
                )
            return _build(kinds[kind], {k: v for k, v in value.items() if k != "kind"}, path)
        classes = tuple(kinds.values())
        if not isinstance(value, classes):
            names = ", ".join(c.__name__ for c in classes)
            raise ScenarioError(f"{path}: expected one of {names}, got {type(value).__name__} {show(value)}")
        _check_fields(value, path)
        return value
    if dataclasses.is_dataclass(tp):
        if build:
            if not isinstance(value, dict):
                raise ScenarioError(f"{path}: expected a table, got {type(value).__name__} {show(value)}")
            return _build(tp, value, path)
        if not isinstance(value, tp):
            raise ScenarioError(f"{path}: expected a {tp.__name__}, got {type(value).__name__} {show(value)}")
        _check_fields(value, path)
        return value
    if origin in (Union, types.UnionType):
        errors = []
        for arg in get_args(tp):
            try:
                return _walk(value, arg, path, build)
            except ScenarioError as e:
                errors.append(str(e))
        raise ScenarioError(errors[0] if errors else f"{path}: no matching type")
    if origin is Literal:
        if value not in get_args(tp):
            raise ScenarioError(f"{path}: must be one of {list(get_args(tp))}, got {show(value)}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"{path}: expected an array, got {type(value).__name__} {show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ScenarioError(f"{path}: expected {len(args)} values, got {len(value)}: {show(value)}")
        out = tuple(_walk(v, a, f"{path}[{i}]", build) for i, (v, a) in enumerate(zip(value, args)))
        return out if build else value
    if tp is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise ScenarioError(f"{path}: expected a number, got {type(value).__name__} {show(value)}")
        f = _as_float(value, path)
        return f if build else value
    if tp is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            raise ScenarioError(f"{path}: expected an integer, got {type(value).__name__} {show(value)}")
        return value
    if tp is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ScenarioError(f"{path}: expected true or false, got {type(value).__name__} {show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path}: expected a string, got {type(value).__name__} {show(value)}")
        return value
    raise ScenarioError(f"{path}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _convert(value, tp, path: str):
    """TOML data at ``path`` as type ``tp`` (:func:`_walk` building)."""
    return _walk(value, tp, path, True)


def _hints(cls) -> dict:
    return get_type_hints(cls, globalns=vars(sys.modules[cls.__module__]) | globals())


def _check(value, tp, path: str) -> None:
    """A built value at ``path`` checked as type ``tp`` (:func:`_walk` checking)."""
    _walk(value, tp, path, False)


def _check_fields(obj, path: str) -> None:
    hints = _hints(type(obj))
    for f in fields(obj):
        if f.init:
            _check(getattr(obj, f.name), hints[f.name], f"{path}.{f.name}")


#: class -> {older key: its key now}: keys a scenario file may still spell the older way (read, never
#: written; giving both spellings is an error)
OLD_KEYS: dict[type, dict[str, str]] = {RewardWeights: {"trigger": "trigger_price"}}


def _build(cls, data: dict, path: str):
    hints = _hints(cls)
    known = {f.name for f in fields(cls) if f.init}
    for old, new in OLD_KEYS.get(cls, {}).items():
        if old in data:
            if new in data:
                raise ScenarioError(f"{path}.{old}: the older spelling of {path}.{new}; give one of them")
            data = {(new if k == old else k): v for k, v in data.items()}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ScenarioError(f"{path}.{unknown[0]}: unknown key; valid keys: {', '.join(sorted(known))}")
    kwargs = {k: _convert(v, hints[k], f"{path}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ScenarioError:
        raise
    except (ValueError, TypeError) as e:
        raise ScenarioError(f"{path}: {e}") from e


#: How deep a scenario's plain data may nest (arrays and tables): the deepest a valid one goes is 3
#: (``reference.points``, ``obstacles[i].center``); deeper data is refused naming the key before
#: the converter walks it (a 5,000-deep array would exhaust Python's recursion limit).
MAX_DEPTH = 32


def _too_deep(data, path: str) -> str | None:
    """The dotted path of the first array or table nested more than :data:`MAX_DEPTH` deep in
    ``data``, or None (an iterative walk: no recursion of its own; the path is built only for the
    one it reports)."""
    containers = (dict, list, tuple)
    stack = [(data, 0, None)]  # (value, depth, (parent trail, key))
    while stack:
        value, depth, trail = stack.pop()
        if depth > MAX_DEPTH:
            keys = []
            while trail is not None:
                trail, key = trail
                keys.append(key)
            return path + "".join(f".{k}" if isinstance(k, str) else f"[{k}]" for k in reversed(keys))
        items = value.items() if isinstance(value, dict) else enumerate(value)
        for k, v in items:
            if isinstance(v, containers):
                stack.append((v, depth + 1, (trail, k)))
    return None


def scenario_from_dict(data: dict) -> Scenario:
    """Build a scenario from plain data (e.g. parsed TOML), strictly."""
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario: expected a table, got {type(data).__name__} {show(data)}")
    deep = _too_deep(data, "scenario")
    if deep is not None:
        raise ScenarioError(
            f"{deep.split('[')[0]}: arrays or tables nested more than {MAX_DEPTH} deep (at {deep}); "
            "a scenario's values nest at most 3 deep"
        )
    try:
        return _build(Scenario, data, "scenario")
    except RecursionError:  # pragma: no cover - the depth check above comes first
        raise ScenarioError("scenario: nested too deeply to check") from None


def _plain(value):
    if dataclasses.is_dataclass(value):
        out = {}
        for kinds in _KINDS.values():
            for kind, cls in kinds.items():
                if type(value) is cls:
                    out["kind"] = kind
        for f in fields(value):
            if f.init:
                out[f.name] = _plain(getattr(value, f.name))
        return out
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float):
        return float(value)  # a float subclass (a TriggerPrice) as the float it is
    return value


def scenario_to_dict(scenario: Scenario) -> dict:
    """Plain data that :func:`scenario_from_dict` turns back into an equal scenario."""
    return _plain(scenario)


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(tomli_w.dumps(scenario_to_dict(scenario)))
    return path


def list_scenarios() -> dict[str, str]:
    """Preset name -> one-line description."""
    return {name: load_scenario(name).description for name in PRESETS}


def _deep_line(text: str) -> str:
    """Where the nesting of a TOML text first exceeds :data:`MAX_DEPTH`: ``line N (key K)``, for
    the message of a file too deep for the TOML parser (a rough scan: quoted brackets count)."""
    depth, key = 0, "?"
    for number_, line in enumerate(text.splitlines(), 1):
        if depth == 0 and "=" in line:
            key = line.split("=", 1)[0].strip() or key
        for ch in line:
            depth += ch in "[{"
            depth -= ch in "]}"
            if depth > MAX_DEPTH:
                return f"line {number_} (key {show(key)})"
    return "somewhere"


def load_scenario(name_or_path: str | Path, **overrides) -> Scenario:
    """A preset by name, or a TOML file by path (UTF-8, at most :data:`MAX_FILE_BYTES`);
    ``overrides`` replace top-level fields."""
    s = str(name_or_path)
    try:
        if s in PRESETS:
            path = SCENARIO_DIR / f"{s}.toml"
        elif s.endswith(".toml") or Path(s).exists():
            path = Path(s)
            if not path.is_file():
                raise ScenarioError(f"scenario file not found: {show(str(path))}")
        else:
            raise ScenarioError(
                f"unknown scenario {show(s)}; valid scenarios: {', '.join(PRESETS)} "
                "(or a path to a .toml file)"
            )
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(
                f"{path}: {size} bytes, larger than a scenario file may be "
                f"({MAX_FILE_BYTES >> 20} MiB, auv_marl.scenarios.MAX_FILE_BYTES)"
            )
        raw = path.read_bytes()
    except OSError as e:  # a name too long, a device that cannot be read, permissions
        raise ScenarioError(f"scenario file {show(s)}: cannot be read: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError(
            f"{path}: not UTF-8 text (TOML files are UTF-8): "
            f"byte {e.start} is {e.object[e.start : e.start + 1]!r}"
        ) from None
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise ScenarioError(
            f"{path}: not valid here: arrays or tables nested too deeply for the TOML parser at "
            f"{_deep_line(text)}; a scenario's values nest at most 3 deep"
        ) from None
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's 4,300-digit limit
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    scenario = scenario_from_dict(data)
    if overrides:
        unknown = sorted(set(overrides) - {f.name for f in fields(Scenario)})
        if unknown:
            raise ScenarioError(f"scenario.{unknown[0]}: unknown key")
        scenario = scenario.replace(**overrides)
    return scenario
