"""The batched simulation core: ``B`` independent episodes of ``N`` AUVs advanced by one call.

Every per-step quantity is an array with leading axes (B, N): vehicle states, held commands,
disturbance and current states, channel buffers (:class:`~auv_marl.channel.BatchChannel`),
trigger counts, times. The per-episode *parameters* are arrays too, so a batch can hold
different draws of a scenario distribution, not only different seeds of one scenario: the
start layout, the formation offsets (B, N, 3), the true plant and the nominal model (B, N,
params), obstacles padded to the batch's largest count with a mask, the channel's loss, delay
and range, the disturbance sizes and the sensor noise. What the episodes of one batch share is
the structure: agent count, control period and substeps, the leader's reference, the
observation sizes and bounds, the reward weights, the listening graph.

:class:`~auv_marl.formation.FormationEnv` is the ``B = 1`` face of this core (the PettingZoo
API, validation, infos, render); the training vector env is its other face. Neither holds a copy
of the observation, reward, channel or divergence logic: those are here, and the pure functions
they call are in :mod:`~auv_marl.layout` (:func:`~auv_marl.layout.build_observation`),
:mod:`~auv_marl.reward`, :mod:`~auv_marl.obstacles` and :mod:`~auv_marl.dynamics`.

Timing within one :meth:`FormationCore.step` (control period dt, time t_k = k dt), per episode:
the triggered agents' commands are latched; tau_d(t_k) and the current are held over the
period; the triggered agents' packets (their *measured* state at t_k, stored by the previous
step) enter the channel; the plant integrates with RK4 substeps; the channel delivers what
arrives at k+1; errors, reward and observations are formed at t_{k+1}.

Randomness: each episode has its own streams, one per purpose
(:class:`~auv_marl.streams.EpisodeStreams`, also importable from here, spawned
from the seed given to ``reset(seeds=...)``), each drawing a fixed-shape block per step whatever
the agents did, so that methods on the same seed see the same disturbance, noise and channel,
and episode b of a batch is bit for bit the same seed run alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from . import dynamics, stages
from .channel import BatchChannel
from .distributions import load_distribution
from .jit import kernel
from .layout import OBS_VERSION, SPEED_BOUND, TIME_BOUND, ObsInputs, ObsLayout, fill_observation
from .obstacles import padded_obstacles
from .packets import (
    IMU,
    INTENT_BOUND,
    PACKET_SIZE,
    PKT_ACC,
    PKT_PSI,
    PKT_R,
    SENDER_SUPPLIED,
    imu_update,
    make_packets,
    modem_gap_steps,
    modem_send,
)
from .scenarios import Scenario, ScenarioError, load_scenario
from .streams import EpisodeStreams
from .validation import check_allocation, integer, show

__all__ = ["FormationCore", "StepResult", "EpisodeStreams", "V_BOUND", "SEMANTICS_VERSION", "ENV_SEMANTICS"]

SEMANTICS_VERSION = 3
"""Version of what the core computes: bumped by every change that alters a trajectory, a reward or
an observation for the same scenario and seed (the change that regenerates the goldens on purpose).
2: the reward prices the heading error (``r_heading``), which the evaluation scores. 3 (the env
contract of the referee's review; Gymnasium id ``Formation-v1``): a packet's feed-forward
acceleration is by default the sender's reference acceleration (:mod:`auv_marl.packets`; it was its
nominal model's, biased by the disturbance), and the rules read each scenario's declared sensor
suite (``Scenario.sensors``)."""

ENV_SEMANTICS = f"core-v{SEMANTICS_VERSION}/obs-v{OBS_VERSION}"
"""The env semantics a stored result was produced under (the core's and the observation layout's
versions): a result recorded under another is not current."""

V_BOUND = SPEED_BOUND
"""m/s or rad/s beyond which a state is not sane (the episode is truncated as diverged)."""

#: fields of a scenario that every episode of a batch must share (the structure)
_SHARED = (
    "dt",
    "substeps",
    "reference",
    "observation",
    "reward",
    "arena",
    "terminate_on_collision",
    "action_mode",
    "plan_moves",
)


class StepResult(NamedTuple):
    """What one :meth:`FormationCore.step` (or :meth:`~FormationCore.reset`) produced, every
    array with leading axes (B, N) unless noted; the faces build their returns from it."""

    obs: np.ndarray
    """(B, N, D) float32 observations (the core's own buffer: copy what you keep)."""
    reward: np.ndarray
    """(B, N) the sum of the reward terms."""
    terms: dict
    """Each reward term (:data:`~auv_marl.reward.REWARD_TERMS`), (B, N)."""
    z1: np.ndarray
    z2: np.ndarray
    clearance: np.ndarray
    collided: np.ndarray
    triggered: np.ndarray
    tau_d: np.ndarray
    lumped: np.ndarray
    sent: np.ndarray
    received: np.ndarray
    tau: np.ndarray
    """(B, N, 6) the held generalised command over the step just taken (before an ending agent's
    actuator is zeroed)."""
    terminated: np.ndarray
    """(B, N) agents that terminated at this step (collision, where the scenario ends on it)."""
    truncated: np.ndarray
    """(B,) episodes truncated at this step (time limit or divergence), every live agent with them."""
    t: np.ndarray
    """(B,) each episode's time after the step, s."""
    steps: np.ndarray
    """(B,) control steps each episode has taken."""
    alive: np.ndarray
    """(B, N) the agents still live after the step (what the next step acts for)."""
    triggers: np.ndarray
    """(B, N) each agent's triggers this episode so far."""
    diverged: np.ndarray
    """(B,) episodes whose state diverged (and were truncated)."""
    accel: np.ndarray
    """(B, N, 3) each vehicle's true NED acceleration at the step's start (a diagnostic, never
    observed; zeros at a reset)."""
    packet_accel: np.ndarray
    """(B, N, 3) the feed-forward acceleration of the packet each agent sent at the step's start
    (``channel.packet_acceleration``), zeros where it sent none (``sent``)."""


@kernel
def _currents_kernel(episodes, z, constants, state, v_current):  # pragma: no cover - compiled
    """For each episode in ``episodes`` with its draw z[j] (2,): the Gauss-Markov speed and
    direction deviations advanced by one step, and the NED current velocity they give, in place
    (``constants`` per episode: a, sqrt(1 - a^2), the two deviations, the mean's horizontal speed
    and direction, its vertical part)."""
    for j in range(episodes.size):
        b = episodes[j]
        a, g, sd_speed, sd_dir = constants[b, 0], constants[b, 1], constants[b, 2], constants[b, 3]
        h, beta0, vd = constants[b, 4], constants[b, 5], constants[b, 6]
        s0 = a * state[b, 0] + g * z[j, 0] * sd_speed
        s1 = a * state[b, 1] + g * z[j, 1] * sd_dir
        state[b, 0], state[b, 1] = s0, s1
        speed, beta = max(h + s0, 0.0), beta0 + s1
        v_current[b, 0] = speed * math.cos(beta)
        v_current[b, 1] = speed * math.sin(beta)
        v_current[b, 2] = vd


_NEVER = -(2**40)
"""The step of a broadcast never made (so the modem is free at the first step)."""

NOISE_BLOCK = 16
"""Control steps of sensor noise each episode's noise stream draws in one call."""


class FormationCore:
    """``B`` episodes of a scenario family, stepped together. See the module docstring."""

    _state_skip = ("_option_groups",)  # a cache of _packet_option's grouping (auv_marl.state)

    def __init__(
        self,
        scenarios: Scenario | str | Sequence[Scenario | str],
        max_cycles: int | None = None,
        distribution=None,
    ):
        if isinstance(scenarios, (Scenario, str)):
            scenarios = [scenarios]
        scenarios = [load_scenario(s) if isinstance(s, str) else s for s in scenarios]
        if not scenarios:
            raise ValueError("scenarios: need at least one episode")
        if isinstance(scenarios[0], Scenario):
            self.check_batch(scenarios[0], len(scenarios), "scenarios")
        for i, s in enumerate(scenarios):
            if not isinstance(s, Scenario):
                raise TypeError(
                    f"scenarios[{i}]: expected a Scenario or a preset name, got {type(s).__name__}"
                )
        first = scenarios[0]
        self.scenario = first
        for i, s in enumerate(scenarios[1:], 1):
            self._check_structure(s, f"scenarios[{i}]")
        B, n = len(scenarios), first.n_agents
        self.batch, self.n = B, n
        self._fixed_cycles = None if max_cycles is None else self._check_cycles(max_cycles, first.dt)
        self.distribution = distribution
        self.heading_mode = first.action_mode == "heading"
        # per-episode parameters, written by set_episode
        self.scenarios = list(scenarios)
        self.max_cycles = np.zeros(B, dtype=np.int64)
        self.p_true = np.zeros((B, n, dynamics.N_PARAMS))
        self.p_nom = np.zeros((B, n, dynamics.N_PARAMS))
        self.tau_max = np.zeros((B, n, 6))
        self.cmd_scale = np.zeros((B, n, 4))
        self.radius = np.zeros(B)
        self.offsets_body = np.zeros((B, n, 3))
        self.x0 = np.zeros((B, n, 12))
        self.noise_std = np.zeros((B, 12))
        self._noisy = [False] * B
        self._current_varies = np.zeros(B, dtype=bool)
        self._current_constants = np.zeros((B, 7))  # per episode, see _advance_currents
        self._noise_block = np.zeros((B, NOISE_BLOCK, n, 12))  # see _noise_draws
        self._noise_next = np.full(B, NOISE_BLOCK, np.int64)
        self._force_noisy = np.zeros(B, dtype=bool)
        self._packet_option = [""] * B  # channel.packet_acceleration, per episode (set_episode)
        self._option_groups: dict | None = None  # derived from it (_packet_groups)
        self.modem_gap = np.ones(B, dtype=np.int64)  # steps between broadcasts (channel.packet_rate)
        sets = [s.obstacle_set() for s in scenarios]
        capacity = max([len(o) for o in sets] + [0 if distribution is None else distribution.max_obstacles])
        self.obstacle_sets = list(sets)
        self.obstacles = padded_obstacles(sets, size=capacity)
        slots = None if distribution is None else distribution.delay_steps[1] + 1
        self.channel = BatchChannel([s.channel for s in scenarios], n, n_slots=slots)
        for b, s in enumerate(scenarios):
            self.set_episode(b, s, _obstacles=sets[b])

        o = first.observation
        longest = float(self.max_cycles.max()) * first.dt
        if longest > TIME_BOUND:
            raise ScenarioError(
                f"max_cycles: {longest:g} s of episode exceed the observation's time bound {TIME_BOUND:g} s"
            )
        self.plan_moves = first.plan_moves
        self.layout = ObsLayout(
            o.preview_points,
            o.neighbours,
            o.obstacles,
            n,
            action_mode=first.action_mode,
            plan_moves=self.plan_moves,
            intent=self._intent(first),
        )
        self.ref_times = o.preview_dt * np.arange(0, o.preview_points + 1)  # now + the preview
        self.agent_ids = np.arange(n)
        self._episode_index, self._agent_index = np.arange(B), np.arange(n)
        self.streams = [EpisodeStreams.spawn(None) for _ in range(B)]
        self.tick = 0  # global step counter (the channel's clock)
        self.obs = np.zeros((B, n, self.layout.size), dtype=np.float32)
        self._allocate()

    @staticmethod
    def _check_cycles(max_cycles, dt: float) -> int:
        """``max_cycles`` as a positive int (an integral float is accepted) whose episode fits the
        observation's time bound, else ValueError (ScenarioError past the bound) naming it."""
        if isinstance(max_cycles, (float, np.floating)) and float(max_cycles).is_integer():
            max_cycles = int(max_cycles)
        cycles = integer("max_cycles", max_cycles, 1)
        if cycles > 2**53 or float(cycles) * dt > TIME_BOUND:
            raise ScenarioError(
                f"max_cycles: {show(cycles)} steps of {dt:g} s exceed the observation's time bound "
                f"{TIME_BOUND:g} s"
            )
        return cycles

    @staticmethod
    def structure(s: Scenario) -> dict:
        """What every episode of one batch shares (the module docstring), by field: scenarios with
        equal structures can run as episodes of one batch."""
        return {
            **{name: getattr(s, name) for name in _SHARED},
            "n_agents": s.n_agents,
            "formation.rotate_with_leader": s.formation.rotate_with_leader,
            "force.components": s.force.components,
            "channel.packet_acceleration (sender-supplied or not)": FormationCore._intent(s),
        }

    @staticmethod
    def _intent(s: Scenario) -> bool:
        """Whether the actions end with the sender-supplied acceleration its packets carry."""
        return s.channel.packet_acceleration in SENDER_SUPPLIED

    def _check_structure(self, s: Scenario, where: str) -> None:
        first = self.structure(self.scenario)
        for name, value in self.structure(s).items():
            if value != first[name]:
                if name == "n_agents":
                    raise ScenarioError(f"{where}: {value} agents, the batch has {first[name]}")
                raise ScenarioError(f"{where}.{name}: every episode of a batch shares it")

    def set_episode(self, b: int, scenario: Scenario, _obstacles=None) -> None:
        """Make ``scenario`` episode b's from its next reset on: its plant and nominal model,
        start layout, formation, obstacles, channel, disturbances and noise (the structure the
        batch shares must match; obstacles must fit the batch's capacity, delays its channel's
        slots). The scenario distribution's draws come in through here."""
        self._check_structure(scenario, f"episode {b}")
        s = scenario
        self.scenarios[b] = s
        self.max_cycles[b] = self._fixed_cycles if self._fixed_cycles is not None else s.steps
        self.p_true[b] = s.plant.params()
        self.p_nom[b] = s.vehicle.params()
        if self.heading_mode:  # the autopilot is part of the vehicle: the plant's and the model's
            self.p_true[b, :, dynamics.O_HEAD + 2] = 1.0
            self.p_nom[b, :, dynamics.O_HEAD + 2] = 1.0
        self.tau_max[b] = np.asarray(s.plant.tau_max)
        self.cmd_scale[b] = self.tau_max[b][:, [0, 1, 2, 5]]
        self.radius[b] = s.plant.radius
        self.offsets_body[b, 1:] = np.asarray(s.formation.offsets, float).reshape(-1, 3)
        self.x0[b] = 0.0
        self.x0[b, :, :3] = np.asarray(s.initial.positions, dtype=float)
        if s.initial.headings:
            self.x0[b, :, 5] = s.initial.headings
        self.noise_std[b] = s.noise.std
        self._noisy[b] = s.noise.active
        self._current_varies[b] = s.current.varying
        c = s.current
        a = math.exp(-s.dt / c.time_constant)
        vn, ve, vd = c.velocity
        self._current_constants[b] = (
            a,
            math.sqrt(1 - a * a),
            c.speed_std,
            c.direction_std,
            math.hypot(vn, ve),
            math.atan2(ve, vn),
            vd,
        )
        obstacles = s.obstacle_set() if _obstacles is None else _obstacles
        self.obstacle_sets[b] = obstacles
        self.obstacles.write(b, obstacles)
        self.channel.configure(b, s.channel)
        self._packet_option[b] = s.channel.packet_acceleration
        self._option_groups = None
        self.modem_gap[b] = modem_gap_steps(s.channel.packet_rate, s.dt)

    def _allocate(self) -> None:
        B, n, K = self.batch, self.n, self.scenario.force.components
        self.x = self.x0.copy()
        self.meas = self.x0.copy()
        self.meas_vel_ned = np.zeros((B, n, 3))
        self.held = np.zeros((B, n, 6))
        self.held_norm = np.zeros((B, n, 4))
        self.last_trigger_t = np.zeros((B, n))
        self.triggers = np.zeros((B, n), dtype=np.int64)
        self.alive = np.zeros((B, n), dtype=bool)
        self.k = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B)
        self.diverged = np.zeros(B, dtype=bool)
        self.current_state = np.zeros((B, 2))
        self.v_current = np.zeros((B, 3))
        self.force_amp = np.zeros((B, n, 6, K))
        self.force_omega = np.zeros((B, n, 6, K))
        self.force_phase = np.zeros((B, n, 6, K))
        self.force_noise = np.zeros((B, n, 6))
        self.heading_sp = np.zeros((B, n))
        self.heading_rff = np.zeros((B, n))
        self.heading_t = np.zeros((B, n))
        self.known_r = np.zeros((B, n))
        self._no_heading = np.zeros((B, n, 2))
        self._no_accel = np.zeros((B, n, 3))  # replaced by step() and reset()
        self._no_packets = np.zeros((B, n, PACKET_SIZE))
        self.known_acc = np.zeros((B, n, 3))  # the reference acceleration each agent knows (_known)
        self.intent_acc = np.zeros((B, n, 3))  # the commanded option's, from the last actions
        self.imu_bias = np.zeros((B, n, 3))  # the imu packet option's state (packets.IMUModel)
        self.imu_filtered = np.zeros((B, n, 3))
        self.imu_primed = np.zeros(B, dtype=bool)
        self.pending = np.zeros((B, n), dtype=bool)  # broadcasts waiting for the modem (modem_send)
        self.plan = np.zeros((B, n, self.scenario.plan_moves, 4))  # the plans the actuators play
        self.plan_k = np.zeros((B, n), dtype=np.int64)  # the move each plays now
        self.last_send_k = np.full((B, n), _NEVER, dtype=np.int64)

    @classmethod
    def from_distribution(cls, distribution, batch: int, max_cycles: int | None = None) -> FormationCore:
        """``batch`` episodes of a :class:`~auv_marl.distributions.ScenarioDistribution` (or its
        registered name): every reset draws the episode's scenario anew from its ``scenario``
        stream, so the seed of a reset fixes its draw."""
        dist = load_distribution(distribution) if isinstance(distribution, str) else distribution
        template = dist.template()
        batch = cls.check_batch(template, batch)
        return cls([template] * batch, max_cycles=max_cycles, distribution=dist)

    @staticmethod
    def check_batch(scenario: Scenario, batch, name: str = "batch") -> int:
        """``batch`` as a positive int whose episodes of ``scenario`` fit the allocation limit
        (:data:`~auv_marl.validation.MAX_ALLOCATION`: per episode, the scenario's channel,
        obstacle and observation buffers and the per-agent state), else ValueError naming
        ``name``; checked before anything is allocated (a list of 10**9 episodes would be)."""
        batch = integer(name, batch, 1)
        est = scenario.allocation_estimate()
        n, K = scenario.n_agents, scenario.force.components
        per_episode = sum(v for k, v in est.items() if k != "duration") + 8.0 * n * (256 + 18 * K)
        check_allocation({name: float(batch) * per_episode})
        return batch

    # ------------------------------------------------------------------ reset
    def _episode_indices(self, episodes) -> np.ndarray:
        """``episodes`` as distinct indices in [0, B - 1] (an int64 array), else ValueError naming
        ``episodes`` and the range: no negative index counting from the end, no booleans, no
        floats, no index twice."""
        B = self.batch
        if episodes is None:
            return np.arange(B)
        rng = f"[0, {B - 1}] (this batch has {B} episode{'s' * (B != 1)}), each at most once"
        if isinstance(episodes, np.ndarray) and episodes.ndim <= 1 and episodes.dtype.kind in "iu":
            idx = np.atleast_1d(episodes).astype(np.int64)  # the vector env's path: checked at once
            bad = np.flatnonzero((idx < 0) | (idx >= B))
            if bad.size:
                raise ValueError(f"episodes[{bad[0]}]: {idx[bad[0]]} is not an episode index; allowed: {rng}")
        else:
            if isinstance(episodes, (str, bytes, dict, set, frozenset)):
                raise ValueError(f"episodes: expected episode indices in {rng}, got {show(episodes)}")
            try:
                items = [episodes] if np.ndim(episodes) == 0 else list(episodes)
            except (TypeError, ValueError):
                raise ValueError(
                    f"episodes: expected episode indices in {rng}, got {show(episodes)}"
                ) from None
            try:
                idx = np.array(
                    [integer(f"episodes[{i}]", e, 0, B - 1) for i, e in enumerate(items)], dtype=np.int64
                )
            except ValueError as e:
                raise ValueError(f"{e}; allowed: {rng}") from None
        if np.unique(idx).size != idx.size:
            uniq, counts = np.unique(idx, return_counts=True)
            raise ValueError(f"episodes: {int(uniq[counts > 1][0])} is given twice; allowed: {rng}")
        return idx

    @staticmethod
    def _seeds(seeds, count: int) -> list | None:
        """``seeds`` as one entry per reset episode, each None or a non-negative integer, else
        ValueError naming ``seeds``."""
        if seeds is None:
            return None
        if isinstance(seeds, (str, bytes, dict, set, frozenset)):
            raise ValueError(f"seeds: expected {count} seed(s), None or integers >= 0, got {show(seeds)}")
        try:
            seeds = [seeds] if np.ndim(seeds) == 0 else list(seeds)
        except (TypeError, ValueError):
            raise ValueError(
                f"seeds: expected {count} seed(s), None or integers >= 0, got {show(seeds)}"
            ) from None
        if len(seeds) != count:
            raise ValueError(f"seeds: {len(seeds)} given for {count} episode(s); give one per reset episode")
        return [None if s is None else integer(f"seeds[{i}]", s, 0) for i, s in enumerate(seeds)]

    def reset(self, seeds=None, episodes=None) -> StepResult:
        """Start ``episodes`` (distinct indices in [0, B - 1]; default: all) anew. ``seeds`` (one
        per reset episode, or one for a single episode; each None or an integer >= 0) re-seeds
        their generators; ``None`` keeps each generator's stream going, as a PettingZoo
        ``reset(seed=None)`` does. Bad indices or seeds are a ValueError naming them, raised before
        anything changes. Returns the observations and diagnostics of every episode (the others
        unchanged since their last step)."""
        idx = self._episode_indices(episodes)  # both checked before anything changes
        seeds = self._seeds(seeds, idx.size)
        if seeds is not None:
            for b, s in zip(idx.tolist(), seeds):
                if s is not None:
                    self.streams[b] = EpisodeStreams.spawn(s)
                    self._noise_next[b] = NOISE_BLOCK  # the new stream's first block is drawn anew
        for b in idx.tolist():
            self._draw_episode(b)
        self.x[idx] = self.x0[idx]
        self.held[idx] = 0.0
        self.held_norm[idx] = 0.0
        if self.heading_mode:  # until its first trigger, each vehicle holds its start heading
            self.heading_sp[idx] = dynamics.wrap_angle(self.x0[idx, :, 5])
            self.heading_rff[idx] = 0.0
            self.heading_t[idx] = 0.0
            self.held_norm[idx, :, 3] = self.heading_sp[idx] / np.pi
        self.last_trigger_t[idx] = 0.0
        self.imu_primed[idx] = False
        self.intent_acc[idx] = 0.0
        self.plan[idx] = 0.0
        self.plan_k[idx] = self.plan_moves - 1  # nothing to play before the first trigger
        self.pending[idx] = False
        self.last_send_k[idx] = _NEVER
        self.triggers[idx] = 0
        self.alive[idx] = True
        self.k[idx] = 0
        self.t[idx] = 0.0
        self.diverged[idx] = False
        if idx.size == self.batch:
            self.channel.reset()
        else:
            self.channel.reset(idx)
        B, n = self.batch, self.n
        partial = idx.size < B
        if partial:  # the other episodes keep what their last step measured and observed
            keep = np.setdiff1d(np.arange(B), idx)
            saved = self.meas[keep].copy(), self.meas_vel_ned[keep].copy(), self.obs[keep].copy()
        zeros = np.zeros((B, n), np.int64)
        out = self._observe(
            triggered=np.zeros((B, n), bool),
            tau_d=np.zeros((B, n, 6)),
            lumped=np.zeros((B, n, 3)),
            sent=zeros,
            received=zeros,
            episodes=set(idx.tolist()),
        )
        if partial:
            self.meas = self.meas.copy()
            self.meas[keep], self.meas_vel_ned[keep], self.obs[keep] = saved
        return out

    def _draw_episode(self, b: int) -> None:
        """Episode b's draws at its reset: its scenario (a distribution's), then from its
        disturbance stream the current's initial state and the force's sinusoids."""
        if self.distribution is not None:
            self.set_episode(b, self.distribution.sample(self.streams[b].scenario))
        sc, rng = self.scenarios[b], self.streams[b].disturbance
        self.current_state[b] = sc.current.reset(rng)
        self.v_current[b] = sc.current.velocity_of(self.current_state[b])
        amp, omega, phase, noise = sc.force.reset(rng, self.tau_max[b])
        self.force_amp[b], self.force_omega[b], self.force_phase[b], self.force_noise[b] = (
            amp,
            omega,
            phase,
            noise,
        )
        self._force_noisy[b] = bool(noise.any())
        if self._packet_option[b] == "imu":  # the accelerometer's turn-on bias, from its own stream
            self.imu_bias[b] = IMU.bias_std * self.streams[b].imu.standard_normal((self.n, 3))

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every episode by one control period. ``actions`` (B, N, 5): [X, Y, Z, N
        normalised, trigger]; rows of agents no longer live are ignored. The caller validates
        (the faces do: finite values, shapes) and resets finished episodes before stepping them
        again (stepping an episode with no live agent is an error). The stages, in order: latch
        the triggered commands, the external force over the step, the diagnostics, broadcast,
        integrate, advance the clocks and the currents, deliver, observe, end."""
        A = np.asarray(actions, dtype=float)
        B, n, sc = self.batch, self.n, self.scenario
        width = self.layout.action_size
        if A.shape != (B, n, width):
            raise ValueError(f"actions: expected shape ({B}, {n}, {width}), got {A.shape}")
        if not self.alive.any(axis=1).all():
            raise RuntimeError("step(): an episode without live agents must be reset first")
        trig = self._latch(A)
        if self.layout.intent:  # what each sender's controller intends, for its packets
            self.intent_acc = np.clip(A[..., -3:], -INTENT_BOUND, INTENT_BOUND)
        hs = self._heading_input()
        force_z, current_z = self._disturbance_draws()
        tau_d = self._external_force(force_z)
        v_c = np.repeat(self.v_current[:, None], n, axis=1)
        acc_ned, lumped = np.empty((B, n, 3)), np.empty((B, n, 3))
        # the kernels run over the B * N vehicles as rows: the inputs held over the step, as views
        inputs = [a.reshape(B * n, -1) for a in (self.x, self.held, hs, tau_d, v_c, self.p_true)]
        dynamics.diagnostics_batch(
            *inputs, self.p_nom.reshape(B * n, -1), acc_ned.reshape(B * n, 3), lumped.reshape(B * n, 3)
        )
        self._imu_sample(acc_ned)
        sent, packet_acc = self._broadcast(trig, hs, acc_ned)
        x_new = np.empty_like(self.x)
        dynamics.rk4_batch(*inputs, sc.dt / sc.substeps, sc.substeps, x_new.reshape(B * n, 12))
        self.x = x_new
        self.k += 1
        self.t = self.k * sc.dt
        self.tick += 1
        self._advance_currents(current_z)
        received = self.channel.deliver(self.tick)
        out = self._observe(triggered=trig, tau_d=tau_d, lumped=lumped, sent=sent, received=received)
        return self._ends(out._replace(accel=acc_ned, packet_accel=packet_acc))

    def _latch(self, A: np.ndarray) -> np.ndarray:
        """The actuator stage. The live agents whose trigger is > 0 take their new commands
        (clipped; in heading mode the fourth is a set-point for the autopilot, with the rate
        feed-forward the agent knows); under a plan-playing actuator (``plan_moves`` P > 1) the
        command is the plan's first move and the others play at the next steps, then the last is
        held (one actuator update: a trigger). Returns who triggered (B, N)."""
        B, n, P = self.batch, self.n, self.plan_moves
        trig = (A[..., 4] > 0.0) & self.alive
        if P > 1:  # the playing plans advance a move, where they have one left
            step = self.alive & ~trig & (self.plan_k < P - 1)
            if step.any():
                self.plan_k[step] += 1
                self._apply(step, self.plan[step, self.plan_k[step]], new_rate=False)
        if trig.any():
            if P > 1:
                moves = np.concatenate([A[..., None, :4], A[..., 5:].reshape(B, n, P - 1, 4)], axis=2)
                self.plan[trig] = np.clip(moves[trig], -1.0, 1.0)
                self.plan_k[trig] = 0
            self._apply(trig, np.clip(A[..., :4][trig], -1.0, 1.0), new_rate=True)
            self.last_trigger_t[trig] = np.broadcast_to(self.t[:, None], (B, n))[trig]
            self.triggers[trig] += 1
        return trig

    def _apply(self, rows: np.ndarray, cmd: np.ndarray, new_rate: bool) -> None:
        """The actuator of the agents ``rows`` (B, N) takes ``cmd`` (k, 4) normalised; in heading
        mode the fourth is the set-point, advanced from now by the rate feed-forward (taken anew
        from what the agent knows on a trigger, ``new_rate``; a plan's later move keeps it)."""
        self.held_norm[rows] = cmd
        held = self.held[rows]
        held[:] = 0.0
        held[:, [0, 1, 2, 5]] = cmd * self.cmd_scale[rows]
        if self.heading_mode:  # N is a heading set-point for the autopilot, not a moment
            held[:, 5] = 0.0
            self.heading_sp[rows] = np.pi * cmd[:, 3]
            if new_rate:
                self.heading_rff[rows] = self.known_r[rows]
            self.heading_t[rows] = np.broadcast_to(self.t[:, None], rows.shape)[rows]
        self.held[rows] = held

    def _disturbance_draws(self) -> tuple[np.ndarray, np.ndarray]:
        """The step's draws from each episode's disturbance stream, in one call per episode: the
        force's white noise (N, 6) where it has one, then the current's two (where it varies), the
        same numbers in the same order as drawn apart (``standard_normal`` fills in sequence).
        Returns (force (B, N, 6), current (B, 2)), zeros where an episode draws none."""
        B, n = self.batch, self.n
        fn, cv = self._force_noisy, self._current_varies
        force, current = np.zeros((B, n, 6)), np.zeros((B, 2))
        for b in np.flatnonzero(fn | cv).tolist():
            z = self.streams[b].disturbance.standard_normal(6 * n * fn[b] + 2 * cv[b])
            if fn[b]:
                force[b] = z[: 6 * n].reshape(n, 6)
            if cv[b]:
                current[b] = z[-2:]
        return force, current

    def _external_force(self, z: np.ndarray) -> np.ndarray:
        """tau_d (B, N, 6) held over the coming step: the sinusoids at t_k, plus each noisy
        episode's white noise (its standard normals ``z`` (B, N, 6) scaled)."""
        tau_d = np.einsum(
            "...k,...k->...",
            self.force_amp,
            np.sin(self.force_omega * self.t[:, None, None, None] + self.force_phase),
        )
        noisy = np.flatnonzero(self._force_noisy)
        if noisy.size:
            tau_d[noisy] = tau_d[noisy] + z[noisy] * self.force_noise[noisy]
        return tau_d

    def _broadcast(self, trig: np.ndarray, hs: np.ndarray, acc_ned: np.ndarray):
        """The packet stage. Who broadcasts: the agents that trigger, or hold a broadcast, and
        whose modem is free (:func:`~auv_marl.packets.modem_send`, ``channel.packet_rate``). Their
        packets go into the channel: each one's measured position, NED velocity, heading and yaw
        rate at t_k, stamped t_k, with the feed-forward acceleration its episode's
        ``channel.packet_acceleration`` names (:meth:`_packet_acceleration`). A random channel
        draws its block every step whoever sends. Returns the broadcasts (B, N) int and their
        accelerations (B, N, 3), zeros where none was sent."""
        sent = np.zeros((self.batch, self.n), np.int64)
        packet_acc = np.zeros((self.batch, self.n, 3))
        if trig.any() or self.pending.any():
            since = self.k[:, None] - self.last_send_k
            send, self.pending = modem_send(trig, self.pending, since, self.modem_gap[:, None])
        else:
            send = trig
        if send.any() or self.channel.draws:
            if send.any():
                m = self.meas
                acc = self._packet_acceleration(hs, acc_ned)
                packet_acc[send] = acc[send]
                packets = make_packets(
                    self.agent_ids, m[..., :3], self.meas_vel_ned, acc, m[..., 5], self.t, r=m[..., 11]
                )
                self.last_send_k[send] = np.broadcast_to(self.k[:, None], send.shape)[send]
            else:  # nobody sends: the packets are never read
                packets = self._no_packets
            self.channel.transmit(
                self.tick, send, packets, self.x[..., :3], [s.channel for s in self.streams]
            )
            sent[send] = 1
        return sent, packet_acc

    def _packet_acceleration(self, hs: np.ndarray, acc_ned: np.ndarray) -> np.ndarray:
        """(B, N, 3) each episode's packet acceleration option (:mod:`auv_marl.packets`) at t_k:
        ``reference`` what the agent knows of its reference's acceleration (:meth:`_known`),
        ``zero``, ``commanded`` what its last action said its controller intends, ``imu`` its
        filtered inertial estimate (:meth:`_imu_sample`), ``nominal`` its nominal model under the
        held command at its measured state, ``true`` the plant's."""
        groups = self._packet_groups()

        def source(option: str) -> np.ndarray:
            if option == "reference":
                return self.known_acc
            if option == "true":
                return acc_ned
            if option == "imu":
                return self.imu_filtered
            if option == "commanded":
                return self.intent_acc
            if option == "nominal":
                return self._nominal_acceleration(self.meas, hs)
            return np.zeros((self.batch, self.n, 3))  # zero

        if len(groups) == 1:  # one option for the batch: its array, no copy
            return source(next(iter(groups)))
        acc = np.zeros((self.batch, self.n, 3))
        for option, rows in groups.items():
            acc[rows] = source(option)[rows]
        return acc

    def _packet_groups(self) -> dict[str, np.ndarray]:
        """{packet option: the episodes (sorted) that use it}, derived from the episodes' scenarios
        once after :meth:`set_episode` changed one (not on every step)."""
        if self._option_groups is None:
            options = np.array(self._packet_option)
            unique = dict.fromkeys(self._packet_option)
            self._option_groups = {o: np.flatnonzero(options == o) for o in unique}
        return self._option_groups

    def _imu_sample(self, acc_ned: np.ndarray) -> None:
        """The ``imu`` episodes' accelerometers sample the step's start
        (:func:`~auv_marl.packets.imu_update`: the true specific force, their bias and white noise
        drawn from each episode's ``imu`` stream, rotated by the measured attitude, filtered)."""
        eps = self._packet_groups().get("imu")
        if eps is None:
            return
        n, m = self.n, eps.size
        R_true, R_meas = np.empty((m * n, 3, 3)), np.empty((m * n, 3, 3))
        dynamics.rotation_batch(np.ascontiguousarray(self.x[eps].reshape(m * n, 12)), R_true)
        dynamics.rotation_batch(np.ascontiguousarray(self.meas[eps].reshape(m * n, 12)), R_meas)
        z = np.stack([self.streams[b].imu.standard_normal((n, 3)) for b in eps])
        self.imu_filtered[eps] = imu_update(
            self.imu_filtered[eps],
            self.imu_primed[eps][:, None],
            acc_ned[eps],
            R_true.reshape(m, n, 3, 3),
            R_meas.reshape(m, n, 3, 3),
            self.imu_bias[eps],
            z,
            IMU,
            self.scenario.dt,
        )
        self.imu_primed[eps] = True

    def _ends(self, out: StepResult) -> StepResult:
        """Who ends now (:func:`~auv_marl.stages.ends`); they stop being live, their actuators
        zeroed and their waiting broadcasts dropped."""
        terminated, truncated, done = stages.ends(
            out.collided,
            self.alive,
            self.k,
            self.max_cycles,
            self.diverged,
            self.scenario.terminate_on_collision,
        )
        self.alive &= ~done
        self.held[done] = 0.0
        self.pending &= self.alive  # an agent that ended sends nothing more
        return out._replace(terminated=terminated, truncated=truncated, alive=self.alive.copy())

    # ------------------------------------------------------------------ observation
    def _observe(self, triggered, tau_d, lumped, sent, received, episodes=None) -> StepResult:
        """At the episodes' current time, the stages: divergence, measurement (stored: the next
        step's packets carry it), the reference, the true errors, clearance and reward, what each
        agent knows (the leader's packet, its neighbours', the obstacles in view), the
        observation."""
        sc, B, n = self.scenario, self.batch, self.n
        self._sanitise()
        R, vel_ned = self._measure(episodes)
        ref = self._reference_now()
        offsets = self.offsets_ned(self.x[:, 0, 5])
        z1, z2, clear, collided, terms, total = self._judge(R, vel_ned, ref, offsets, triggered)
        lead_pkt, has_lead, own_offsets, nb = self._known(offsets, ref)
        ob = self._obstacle_slots()
        inputs = ObsInputs(
            meas=self.meas,
            vel_ned=self.meas_vel_ned,
            t=self.t,
            offset=own_offsets,
            ref_pos=ref["p"],
            ref_vel=ref["v"],
            ref_acc=ref["a"],
            ref_psi=ref["psi"],
            ref_r=ref["r"],
            preview_pos=ref["pos"][:, 1:],
            preview_vel=ref["vel"][:, 1:],
            lead_packet=lead_pkt,
            lead_valid=has_lead,
            nb_id=nb[0],
            nb_packet=nb[1],
            nb_valid=nb[2],
            nb_offset=nb[3],
            obs_kind=ob[0],
            obs_rel=ob[1],
            obs_radius=ob[2],
            obs_valid=ob[3],
            obs_distance=ob[4],
            sensor_range=sc.observation.sensor_range,
            held_tau=self.held_norm,
            since_trigger=self.t[:, None] - self.last_trigger_t,
        )
        fill_observation(self.layout, inputs, self.obs)
        zero = np.zeros((B, n), bool)
        return StepResult(
            obs=self.obs,
            reward=total,
            terms=terms,
            z1=z1,
            z2=z2,
            clearance=clear,
            collided=collided,
            triggered=triggered,
            tau_d=tau_d,
            lumped=lumped,
            sent=sent,
            received=received,
            tau=self.held.copy(),
            terminated=zero,
            truncated=np.zeros(B, bool),
            t=self.t.copy(),
            steps=self.k.copy(),
            alive=self.alive.copy(),
            triggers=self.triggers.copy(),
            diverged=self.diverged.copy(),
            accel=self._no_accel,
            packet_accel=self._no_accel,
        )

    def _sanitise(self) -> None:
        """An episode whose state is not finite, leaves the arena or moves faster than
        :data:`V_BOUND` is marked diverged, its state clipped back into the bounds
        (:func:`~auv_marl.stages.sanitise`)."""
        self.x, insane = stages.sanitise(self.x, self.scenario.arena, V_BOUND)
        self.diverged |= insane

    def _measure(self, episodes=None) -> tuple[np.ndarray, np.ndarray]:
        """Each agent's measurement of its own state (the true one plus its sensor noise, drawn
        for ``episodes``: others are restored by reset()) and its NED velocity, stored; returns the
        true rotations and NED velocities (B, N, 3, 3), (B, N, 3)."""
        B, n, x = self.batch, self.n, self.x
        meas = x.copy() if any(self._noisy) else x
        drawn = [b for b in range(B) if self._noisy[b] and (episodes is None or b in episodes)]
        if drawn:  # SensorNoise.sample's draws and arithmetic, over the episodes at once
            meas[drawn] = x[drawn] + self._noise_draws(drawn) * self.noise_std[drawn][:, None, :]
        self.meas = meas
        R_meas = np.empty((B, n, 3, 3))
        dynamics.rotation_batch(meas.reshape(B * n, 12), R_meas.reshape(B * n, 3, 3))
        self.meas_vel_ned = np.einsum("...ij,...j->...i", R_meas, meas[..., 6:9])
        if not any(self._noisy):
            return R_meas, self.meas_vel_ned
        R = np.empty((B, n, 3, 3))
        dynamics.rotation_batch(x.reshape(B * n, 12), R.reshape(B * n, 3, 3))
        return R, np.einsum("...ij,...j->...i", R, x[..., 6:9])

    def _noise_draws(self, episodes: list[int]) -> np.ndarray:
        """The next (N, 12) standard normals of each episode's noise stream, (len, N, 12): taken
        from a block of :data:`NOISE_BLOCK` steps drawn in one call (the same numbers, in order, as
        one call per step: nothing else draws from that stream; a re-seeded stream starts a new
        block)."""
        idx = np.asarray(episodes, dtype=np.int64)
        for b in idx[self._noise_next[idx] >= NOISE_BLOCK].tolist():
            self.streams[b].noise.standard_normal(out=self._noise_block[b])
            self._noise_next[b] = 0
        z = self._noise_block[idx, self._noise_next[idx]]
        self._noise_next[idx] += 1
        return z

    def _reference_now(self) -> dict[str, np.ndarray]:
        """The leader's reference now and over the preview (:func:`~auv_marl.stages.reference_now`)."""
        return stages.reference_now(self.scenario.reference, self.t, self.ref_times)

    def _judge(self, R, vel_ned, ref, offsets, triggered):
        """The true errors, clearance, collisions and reward (:func:`~auv_marl.stages.judge`) of
        the true states, against the obstacles and the other vehicles; a heading set-point costs no
        effort."""
        x = self.x
        separation = self._min_separation(x[..., :3]) if self.n > 1 else None
        effort = self.held_norm[..., :3] if self.heading_mode else self.held_norm
        return stages.judge(
            x,
            R,
            vel_ned,
            ref,
            offsets,
            self.obstacles.signed_distance(x[..., :3]),
            self.radius,
            separation,
            effort,
            triggered,
            self.scenario.reward,
        )

    def _known(self, offsets, ref):
        """What each agent knows of the others: the leader's last packet and whether it has one,
        its own formation offset (rotated by the leader heading it knows, where the formation
        rotates), the yaw rate it feeds forward (stored, ``known_r``), and its neighbour slots
        (sender ids, packets, validity, their offsets)."""
        sc, B, n, meas = self.scenario, self.batch, self.n, self.meas
        lead_pkt, has_lead = self.channel.latest_from(0)
        psi_known = np.where(has_lead, lead_pkt[..., PKT_PSI], 0.0)
        psi_known[:, 0] = meas[:, 0, 5]
        rotate = sc.formation.rotate_with_leader
        own_offsets = self.offsets_ned(psi_known) if rotate else offsets
        self.known_r = np.where(has_lead, lead_pkt[..., PKT_R], 0.0)
        self.known_r[:, 0] = ref["r"]
        self.known_acc = np.where(has_lead[..., None], lead_pkt[..., PKT_ACC], 0.0)
        self.known_acc[:, 0] = ref["a"]
        K = self.layout.neighbours
        if K:
            senders, nb_pkt, nb_valid = self.channel.neighbour_table(K, meas[..., :3])
            s = np.where(nb_valid, senders, 0)
            bi = self._episode_index[:, None, None]
            if rotate:  # each listener rotates the offsets by the heading it knows
                table = self.offsets_ned(psi_known[..., None])  # (B, N listener, N agent, 3)
                nb_off = table[bi, self._agent_index[None, :, None], s]
            else:
                nb_off = offsets[bi, s]
        else:
            s = np.zeros((B, n, 0), np.int64)
            nb_pkt, nb_valid, nb_off = (
                np.zeros((B, n, 0, 13)),
                np.zeros((B, n, 0), bool),
                np.zeros((B, n, 0, 3)),
            )
        return lead_pkt, has_lead, own_offsets, (s, nb_pkt, nb_valid, nb_off)

    def _obstacle_slots(self):
        """The nearest obstacles each agent senses from its measured position
        (:func:`~auv_marl.stages.obstacle_slots`)."""
        o = self.scenario.observation
        return stages.obstacle_slots(
            self.obstacles, self.meas[..., :3], self.layout.obstacles, o.sensor_range
        )

    def _advance_currents(self, z: np.ndarray) -> None:
        """Each varying current over one control period with its draws ``z`` (B, 2):
        :meth:`OceanCurrent.sample <auv_marl.disturbances.OceanCurrent.sample>`'s arithmetic
        (:func:`_currents_kernel`, libm's cos and sin as the scalar code's), with its constants set
        per episode (:meth:`set_episode`); a constant current stays as it was."""
        varies = np.flatnonzero(self._current_varies)
        if varies.size:
            _currents_kernel(varies, z[varies], self._current_constants, self.current_state, self.v_current)

    def _heading_input(self) -> np.ndarray:
        """(B, N, 2) the heading autopilot's input over the coming step: the latched set-point
        advanced by its rate feed-forward since the latch, wrapped, and that rate (zeros, and
        unread by the kernel, in moment mode)."""
        if not self.heading_mode:
            return self._no_heading
        sp = self.heading_sp + self.heading_rff * (self.t[:, None] - self.heading_t)
        return np.stack([dynamics.wrap_angle(sp), self.heading_rff], axis=-1)

    def _nominal_acceleration(self, meas: np.ndarray, hs: np.ndarray) -> np.ndarray:
        """(B, N, 3) NED acceleration of each vehicle's nominal model under the command it holds
        at its measured state, without disturbance or current: what a sender can know."""
        B, n = self.batch, self.n
        acc = np.empty((B, n, 3))
        dynamics.nominal_acceleration_rows(
            np.ascontiguousarray(meas.reshape(B * n, 12)),
            self.held.reshape(B * n, 6),
            hs.reshape(B * n, 2),
            self.p_nom.reshape(B * n, -1),
            acc.reshape(B * n, 3),
        )
        return acc

    def _min_separation(self, pos: np.ndarray) -> np.ndarray:
        """(B, N) gap from each vehicle to its nearest neighbour (the dense matrix per batch,
        :func:`~auv_marl.stages.min_separation`; a k-d tree per episode for large teams, as
        :func:`~auv_marl.obstacles.min_separation`)."""
        from .obstacles import min_separation

        if self.n >= 64:
            return np.stack([min_separation(pos[b], self.radius[b]) for b in range(self.batch)])
        return stages.min_separation(pos, self.radius)

    @property
    def true_states(self) -> np.ndarray:
        """(B, N, 12) every vehicle's true (eta, nu) now, read-only (the core's own array: copy
        what you keep) -- for recording and plotting, never for policies."""
        view = self.x.view()
        view.flags.writeable = False
        return view

    def offsets_ned(self, psi) -> np.ndarray:
        """Formation offsets in NED, row 0 (the leader) 0, for leader headings ``psi``:

        - (B,): the episode's leader heading, every agent's offset -> (B, N, 3);
        - (B, N): agent i's own offset rotated by the heading agent i knows -> (B, N, 3);
        - (B, L, 1): listener l rotates every agent's offset by the heading it knows -> (B, L, N, 3).

        Without ``rotate_with_leader`` the offsets are fixed in NED: the body offsets, (B, N, 3)."""
        o = self.offsets_body
        if not self.scenario.formation.rotate_with_leader:
            return o
        psi = np.asarray(psi, dtype=float)
        c, s = np.cos(psi), np.sin(psi)
        if psi.ndim == 1:
            c, s = c[:, None], s[:, None]
        elif psi.ndim == 3:
            o = o[:, None]  # (B, 1, N, 3) against (B, L, 1)
        z = np.broadcast_to(o[..., 2], np.broadcast_shapes(c.shape, o.shape[:-1]))
        return np.stack([c * o[..., 0] - s * o[..., 1], s * o[..., 0] + c * o[..., 1], z], -1)

    # ------------------------------------------------------------------ checkpoints (auv_marl.state)
    def _state_extra(self) -> dict:
        """The episodes' scenarios (a distribution's draws) as plain data, for a checkpoint."""
        from .scenarios import scenario_to_dict

        return {"scenarios": [scenario_to_dict(s) for s in self.scenarios]}

    def _state_prepare(self, extra) -> None:
        """Make the checkpoint's scenarios the episodes' again (:meth:`set_episode`: the
        parameters, obstacles and channel they imply rebuilt by the code that built them), before
        the arrays are restored."""
        from .scenarios import scenario_from_dict

        saved = extra.get("scenarios") if isinstance(extra, dict) else None
        if not isinstance(saved, list):
            raise ScenarioError("the checkpoint holds no list of the episodes' scenarios")
        if len(saved) != self.batch:
            raise ScenarioError(f"{len(saved)} episodes' scenarios for the batch's {self.batch} episodes")
        for b, data in enumerate(saved):
            self.set_episode(b, scenario_from_dict(data))

    # ------------------------------------------------------------------ state
    def state(self) -> np.ndarray:
        """(B, S) float64 global state for centralised critics: every agent's true (eta, nu),
        wrapped, and held normalised command, the time, and the leader's reference position and
        velocity."""
        ref_p, ref_v, _ = self.scenario.reference.evaluate(self.t)
        x = self.x.copy()
        x[..., 3:6] = dynamics.wrap_angle(x[..., 3:6])
        per_agent = np.concatenate([x, self.held_norm], axis=-1).reshape(self.batch, -1)
        ref = [np.asarray(r).reshape(self.batch, 3) for r in (ref_p, ref_v)]
        return np.concatenate([per_agent, self.t[:, None], *ref], axis=1)
