"""Seeded scenario distributions for training and tuning: learned policies and tuned controllers
are prepared on draws of a distribution and evaluated on the paper scenarios, which they have not
seen exactly.

A :class:`ScenarioDistribution` keeps a base preset's structure (agent count, control period,
leader reference, observation sizes, reward weights, listening graph, action mode) and draws, per
episode, what a batch may hold per episode (:mod:`auv_marl.core`): the start layout and the
formation offsets (jittered within limits), the size, mix and phases of the external force, the
current (speed, direction, variation), the model mismatch, the sensor noise, obstacles placed
near the followers' lanes, and the channel's loss and delay. Draws come from the episode's own
``scenario`` stream (:class:`~auv_marl.streams.EpisodeStreams`), so an episode seed fixes its draw.

:func:`randomised_layout` is the evaluation's lighter counterpart: a fixed scenario with only its
start layout and its reference's phase drawn per seed (the evaluation's second set of results, so
that confidence intervals describe a method rather than one configuration).

Registered distributions (:data:`DISTRIBUTIONS`): ``train`` -- around ``paper_wc1``, spanning and
exceeding the paper scenarios' conditions (the evaluation scenarios lie inside its support, not on
a draw of it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .disturbances import USBL_CLASS, OceanCurrent, SensorNoise, SensorSuite
from .obstacles import Cylinder, Sphere
from .price import TriggerPrice
from .scenarios import Formation, Initial, Mismatch, Scenario, ScenarioError, load_scenario
from .streams import EpisodeStreams

__all__ = [
    "ScenarioDistribution",
    "DISTRIBUTIONS",
    "load_distribution",
    "list_distributions",
    "randomised_layout",
    "LAYOUT_JITTER",
]


def _range(name: str, value) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ScenarioError(f"distribution.{name}: need finite 0 <= low <= high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class ScenarioDistribution:
    """Per-episode draws around a base preset (see the module docstring). Ranges are (low, high)."""

    name: str
    description: str
    base: str = "paper_wc1"
    """The preset whose structure every draw keeps."""
    position_jitter: float = 1.5
    """Start positions move by up to this much per horizontal axis, m (uniform)."""
    offset_jitter: float = 1.5
    """Formation offsets move by up to this much per horizontal axis, m (uniform)."""
    heading_range: float = 0.5
    """Start headings within +-this, rad."""
    force_scale: tuple[float, float] = (0.0, 2.5)
    """The base force's amplitude and noise multiplied by a uniform draw from this range."""
    current_speed: tuple[float, float] = (0.0, 0.15)
    """Mean current speed, m/s, in a uniform random horizontal direction."""
    current_std: tuple[float, float] = (0.0, 0.05)
    """Speed variation (Gauss-Markov standard deviation), m/s."""
    mismatch: tuple[float, float] = (0.0, 0.25)
    """Relative model errors (mass, added mass, damping), each with a random sign."""
    noise_scale: tuple[float, float] = (0.0, 1.5)
    """Multiplier of ``noise`` (the sensor noise below)."""
    noise: SensorNoise = SensorNoise(
        position=0.02, attitude=0.005, linear_velocity=0.01, angular_velocity=0.005
    )
    """Sensor noise at scale 1 (paper_wc2's order of magnitude)."""
    sensors: SensorSuite = USBL_CLASS
    """The sensor suite every draw declares (``Scenario.sensors``: what the rules' gates read),
    whatever noise it simulates."""
    obstacles: tuple[int, int] = (0, 4)
    """How many obstacles (uniform integer, inclusive), each 4-10 m ahead of a random follower's
    start, across its lane; spheres or vertical cylinders of radius 0.5-1.5 m, kept 1.5 m clear of
    every start position."""
    loss_prob: tuple[float, float] = (0.0, 0.3)
    """Packet loss probability."""
    delay_steps: tuple[int, int] = (0, 10)
    """Extra delivery delay, control steps (uniform integer, inclusive)."""
    trigger_price: float | None = None
    """The reward's price per trigger in every draw (a :class:`~auv_marl.price.TriggerPrice`, held
    as a float; None: the base preset's ``reward.trigger_price``); what a learned trigger rule
    trained at another price changes."""

    def __post_init__(self):
        for f in ("force_scale", "current_speed", "current_std", "mismatch", "noise_scale", "loss_prob"):
            object.__setattr__(self, f, _range(f, getattr(self, f)))
        if not self.loss_prob[1] < 1.0:
            raise ScenarioError(f"distribution.loss_prob: must stay below 1, got {self.loss_prob}")
        for f in ("obstacles", "delay_steps"):
            lo, hi = getattr(self, f)
            if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
                raise ScenarioError(
                    f"distribution.{f}: need integers 0 <= low <= high, got {getattr(self, f)!r}"
                )
        if self.trigger_price is not None:
            try:
                object.__setattr__(self, "trigger_price", float(TriggerPrice(self.trigger_price)))
            except ValueError as e:
                raise ScenarioError(f"distribution.{e}") from None
        for f in ("position_jitter", "offset_jitter", "heading_range"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0):
                raise ScenarioError(f"distribution.{f}: must be a finite number >= 0, got {v!r}")

    # ------------------------------------------------------------------ structure
    def _base(self) -> Scenario:
        base = load_scenario(self.base)
        if self.trigger_price is None:
            return base
        return base.replace(reward=dataclasses.replace(base.reward, trigger_price=self.trigger_price))

    def template(self) -> Scenario:
        """The base scenario with the channel at its largest delay: what a batch is built for."""
        base = self._base()
        return base.replace(
            name=self.name,
            description=self.description,
            sensors=self.sensors,
            channel=dataclasses.replace(base.channel, delay_steps=self.delay_steps[1]),
        )

    @property
    def max_obstacles(self) -> int:
        return self.obstacles[1] + len(load_scenario(self.base).obstacle_set())

    # ------------------------------------------------------------------ draws
    def sample(self, rng: np.random.Generator) -> Scenario:
        """One scenario drawn with ``rng`` (deterministic for a generator state)."""
        base = self._base()
        u = rng.uniform
        n = base.n_agents
        starts = np.asarray(base.initial.positions, float)
        starts[:, :2] += u(-self.position_jitter, self.position_jitter, (n, 2))
        heads = np.asarray(base.initial.headings or (0.0,) * n, float) + u(
            -self.heading_range, self.heading_range, n
        )
        offsets = np.asarray(base.formation.offsets, float).reshape(-1, 3)
        offsets[:, :2] += u(-self.offset_jitter, self.offset_jitter, (n - 1, 2))
        k = u(*self.force_scale)
        force = dataclasses.replace(
            base.force,
            amplitude=tuple(k * np.asarray(base.force.amplitude)),
            noise=tuple(k * np.asarray(base.force.noise)),
        )
        speed, beta = u(*self.current_speed), u(-np.pi, np.pi)
        current = OceanCurrent(
            velocity=(speed * math.cos(beta), speed * math.sin(beta), 0.0),
            speed_std=u(*self.current_std),
            direction_std=0.2 * rng.random(),
            time_constant=base.current.time_constant,
        )
        signs = rng.choice([-1.0, 1.0], 3)
        mism = Mismatch(*(s * u(*self.mismatch) for s in signs))
        ns = u(*self.noise_scale)
        noise = SensorNoise(*(ns * getattr(self.noise, f.name) for f in dataclasses.fields(SensorNoise)))
        count = int(rng.integers(self.obstacles[0], self.obstacles[1] + 1))
        obstacles = list(base.obstacles) + self._obstacles(rng, count, starts)
        channel = dataclasses.replace(
            base.channel,
            loss_prob=u(*self.loss_prob),
            delay_steps=int(rng.integers(self.delay_steps[0], self.delay_steps[1] + 1)),
        )
        return base.replace(
            name=self.name,
            description=self.description,
            initial=Initial(positions=tuple(map(tuple, starts)), headings=tuple(heads)),
            formation=Formation(
                offsets=tuple(map(tuple, offsets)), rotate_with_leader=base.formation.rotate_with_leader
            ),
            force=force,
            current=current,
            mismatch=mism,
            noise=noise,
            sensors=self.sensors,
            obstacles=tuple(obstacles),
            channel=channel,
        )

    @staticmethod
    def _obstacles(rng, count: int, starts: np.ndarray) -> list:
        out: list = []
        tries = 0
        while len(out) < count and tries < 50 * max(count, 1):
            tries += 1
            i = int(rng.integers(1, len(starts))) if len(starts) > 1 else 0
            ahead, across, r = rng.uniform(4.0, 10.0), rng.uniform(-1.5, 1.5), rng.uniform(0.5, 1.5)
            c = starts[i] + np.array([ahead, across, rng.uniform(-0.5, 0.5)])
            horizontal = rng.random() < 0.3
            d = np.linalg.norm((starts - c)[:, :2] if horizontal else starts - c, axis=1)
            if d.min() - r < 1.5:
                continue
            out.append(
                Cylinder(center=(c[0], c[1]), radius=r) if horizontal else Sphere(center=tuple(c), radius=r)
            )
        return out


#: the registered distributions, by name (one concept, one place)
DISTRIBUTIONS: dict[str, ScenarioDistribution] = {
    "train": ScenarioDistribution(
        name="train",
        description="Training draws around paper_wc1: jittered layout and formation, 0-2.5x force, "
        "random current, +-25% mismatch, sensor noise, 0-4 obstacles, lossy delayed channel",
    ),
}


def load_distribution(name: str) -> ScenarioDistribution:
    if name not in DISTRIBUTIONS:
        raise ScenarioError(f"unknown distribution {name!r}; valid distributions: {', '.join(DISTRIBUTIONS)}")
    return DISTRIBUTIONS[name]


def list_distributions() -> dict[str, str]:
    return {name: d.description for name, d in DISTRIBUTIONS.items()}


LAYOUT_JITTER = {"position": 1.5, "heading": 0.5}
"""Limits of :func:`randomised_layout`: start positions move by up to 1.5 m per horizontal axis,
start headings by up to 0.5 rad (the ``train`` distribution's own layout jitter)."""


def randomised_layout(scenario: Scenario, seed: int) -> Scenario:
    """``scenario`` with its start layout and its reference's phase drawn for episode ``seed``:
    every start position moved uniformly within +-:data:`LAYOUT_JITTER` ``["position"]`` per
    horizontal axis, every start heading within +-``["heading"]``, and the phase of a sinusoid or
    helix reference uniform in [0, 2 pi) (the reference still starts where it did: its start point
    is the path's value at t = 0). Formation, disturbance, noise, channel and obstacles stay; the
    draw comes from the episode's ``scenario`` stream, which a fixed scenario never draws from."""
    rng = EpisodeStreams.spawn(seed).scenario
    n = scenario.n_agents
    starts = np.asarray(scenario.initial.positions, float)
    starts[:, :2] += rng.uniform(-LAYOUT_JITTER["position"], LAYOUT_JITTER["position"], (n, 2))
    heads = np.asarray(scenario.initial.headings or (0.0,) * n, float) + rng.uniform(
        -LAYOUT_JITTER["heading"], LAYOUT_JITTER["heading"], n
    )
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    ref = scenario.reference
    if any(f.name == "phase" for f in dataclasses.fields(ref)):
        ref = dataclasses.replace(ref, phase=phase)
    return scenario.replace(
        initial=Initial(
            positions=tuple(tuple(float(x) for x in p) for p in starts), headings=tuple(map(float, heads))
        ),
        reference=ref,
    )
