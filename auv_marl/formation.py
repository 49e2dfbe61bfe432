"""The formation environment: a PettingZoo ``ParallelEnv`` in which every AUV is an agent.

The env orchestrates; the modules compute: :mod:`~auv_marl.dynamics` (one compiled call for all
vehicles), :mod:`~auv_marl.disturbances`, :mod:`~auv_marl.obstacles`, :mod:`~auv_marl.channel`,
:mod:`~auv_marl.reward`, :mod:`~auv_marl.render`.

==================  ==============================================================================
Agents              ``auv_0`` (the leader) ... ``auv_{N-1}``
Action              ``Box(-1, 1, (5,), float32)`` (:data:`~auv_marl.layout.ACTION_SIZE`): X, Y,
                    Z, N normalised by the force limits, and a trigger value. Trigger > 0: the
                    actuator takes the new command (clipped to the limits) and the agent
                    broadcasts its state; otherwise the actuator holds its last command
                    (zero-order hold) and nothing is sent. Roll and pitch are held by the
                    vehicle's own stabiliser.
Observation         flat float32 ``Box`` with finite bounds; named fields in
                    :class:`~auv_marl.layout.ObsLayout` (``env.layout.unpack(obs)``)
Reward              ``-(w_z1|z1|^2 + w_z2|z2|^2 + w_heading e_psi^2 + w_effort|tau|^2/4
                    + w_trigger[trig] + w_collision[coll] + w_barrier b(clearance))``, the sum
                    of :data:`~auv_marl.reward.REWARD_TERMS` (e_psi: heading against the
                    reference path's, wrapped; :mod:`~auv_marl.reward`)
Termination         an agent that collides, when the scenario says so
Truncation          the scenario's duration (or ``max_cycles``); a non-finite or out-of-arena
                    state truncates everyone with ``info["diverged"] = True``
Info (every agent,  ``z1`` (3,) ``z2`` (3,) ``triggered`` ``collided`` ``clearance`` (m) ``tau_d``
reset and step)     (6,) body-frame external force over the step just taken, ``lumped`` (3,) true
                    minus nominal-model NED acceleration over that step, ``accel`` (3,) the true
                    NED acceleration at its start, ``packet_accel`` (3,) the acceleration field of
                    the packet sent then (zeros if none; :mod:`~auv_marl.packets`), the reward terms
                    ``r_z1`` ... ``r_barrier``, ``packets_sent``, ``packets_received``,
                    ``triggers`` (count so far), ``tau`` (6,) the held generalised command, ``t``,
                    ``diverged``
==================  ==============================================================================

Timing within one ``step`` (control period dt, time t_k = k dt): the triggered agents' commands
are latched; tau_d(t_k) and the current are held over the period; the triggered agents' packets
(their measured state at t_k) enter the channel; the plant integrates with RK4 substeps; the
channel delivers what arrives at k+1; errors, reward and observations are formed at t_{k+1}.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseWrapper

from .core import FormationCore, StepResult
from .layout import ACTION_SIZE, POSITION_BOUND, TIME_BOUND, agent_names
from .reward import REWARD_TERMS
from .scenarios import Scenario, load_scenario
from .validation import integer, show

__all__ = ["FormationEnv", "INFO_KEYS", "DEAD_ACTIONS", "ValidatedAEC"]

#: What ``step`` does with an action for an agent that is no longer live: "raise" (the default, a
#: clear error) or "ignore" (drop it: TorchRL's PettingZoo wrapper sends an action for every agent
#: of a group, PettingZoo's converters drop them). Documented in the README.
DEAD_ACTIONS = ("raise", "ignore")

#: The keys of every agent's info dict, at reset and at every step.
INFO_KEYS = (
    "z1",
    "z2",
    "triggered",
    "collided",
    "clearance",
    "tau_d",
    "lumped",
    "accel",
    "packet_accel",
    *REWARD_TERMS,
    "packets_sent",
    "packets_received",
    "triggers",
    "tau",
    "t",
    "diverged",
)


class FormationEnv(ParallelEnv):
    """Leader-follower AUV formation with trigger costs. See the module docstring for the tables.

    The PettingZoo face of :class:`~auv_marl.core.FormationCore` with one episode: this class
    validates actions, builds the per-agent dicts and renders; the core simulates."""

    metadata = {
        "name": "auv_formation_v1",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 25,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: Scenario | str = "paper_wc1",
        render_mode: str | None = None,
        max_cycles: int | None = None,
        dead_actions: str = "raise",
    ):
        if dead_actions not in DEAD_ACTIONS:
            raise ValueError(f"dead_actions: {dead_actions!r} is not one of {DEAD_ACTIONS}")
        self.dead_actions = dead_actions
        if isinstance(scenario, str):
            scenario = load_scenario(scenario)
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario: expected a Scenario or a preset name, got {type(scenario).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']}")
        if max_cycles is not None:
            max_cycles = integer("max_cycles", max_cycles, 1)
        self.scenario = scenario
        self.render_mode = render_mode
        self.core = FormationCore(scenario, max_cycles=max_cycles)
        self.max_cycles = int(self.core.max_cycles[0])
        n = scenario.n_agents
        self.n = n
        self.possible_agents = agent_names(n)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}

        self.nominal = scenario.vehicle
        self.plant = scenario.plant
        self.obstacles = self.core.obstacle_sets[0]
        self.channel = self.core.channel
        self.layout = self.core.layout
        self._obs_space = gymnasium.spaces.Box(self.layout.low, self.layout.high, dtype=np.float32)
        self._act_space = gymnasium.spaces.Box(-1.0, 1.0, (self.layout.action_size,), dtype=np.float32)
        a, V = POSITION_BOUND, 10.0
        s_lo = np.concatenate(
            [np.tile(np.r_[[-a] * 3, [-np.pi] * 3, [-V] * 6, [-1] * 4], n), [0.0], [-a] * 3, [-V] * 3]
        )
        self._state_space = gymnasium.spaces.Box(
            s_lo.astype(np.float32), -s_lo.astype(np.float32), dtype=np.float32
        )
        self._state_space.low[12 * n + 4 * n] = 0.0
        self._state_space.high[12 * n + 4 * n] = TIME_BOUND
        self._obs_spaces = {a: copy.deepcopy(self._obs_space) for a in self.possible_agents}
        self._act_spaces = {a: copy.deepcopy(self._act_space) for a in self.possible_agents}
        self._renderer = None
        self._episode_over = True
        self._started = False
        self._result: StepResult | None = None  # the core's last result: what the env reads

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent):
        """The agent's own space object (equal for every agent; seeding one seeds only it)."""
        self._check_agent_name(agent)
        return self._obs_spaces[agent]

    def action_space(self, agent):
        """The agent's own space object (equal for every agent; seeding one seeds only it)."""
        self._check_agent_name(agent)
        return self._act_spaces[agent]

    @property
    def state_space(self):
        return self._state_space

    def _check_agent_name(self, agent):
        if agent not in self._index:
            raise KeyError(f"unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}")

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            seed = integer("seed", seed, 0)
        if options is not None and not isinstance(
            options, dict
        ):  # its keys are unused (PettingZoo's tests pass some)
            raise TypeError(f"options: must be None or a dict, got {type(options).__name__}")
        out = self.core.reset(seeds=None if seed is None else [int(seed)])
        self._result = out
        self.agents = list(self.possible_agents)
        self._episode_over = False
        self._started = True
        if self._renderer is not None:
            self._renderer.reset()
        obs, _, infos = self._dicts(out, self.agents)
        return obs, infos

    # ------------------------------------------------------------------ step
    def _parse_actions(self, actions) -> np.ndarray:
        if self._episode_over:
            raise RuntimeError(
                "step() called after the episode ended (or before reset()); call reset() first"
            )
        if not isinstance(actions, dict):
            raise TypeError(f"actions: expected a dict agent -> action, got {type(actions).__name__}")
        A = np.zeros((self.n, self.layout.action_size))
        for agent, act in actions.items():
            arr = self.check_action(agent, act)
            if arr is not None:
                A[self._index[agent]] = arr
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: missing live agent(s) {', '.join(missing)}")
        return A

    def check_action(self, agent, action) -> np.ndarray | None:
        """One agent's action, validated: the agent exists and is live, the action is 5 finite
        numbers (more under a plan-playing actuator: ``layout.action_size``). Returns it as a float
        array, or None for an agent no longer live when the env
        was made with ``dead_actions="ignore"``; raises ``ValueError`` naming the agent otherwise."""
        i = self._index.get(agent)
        if i is None:
            raise ValueError(f"actions: unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}")
        if self._result is None or not self._result.alive[0, i]:
            if self.dead_actions == "ignore":
                return None
            raise ValueError(
                f"actions: agent {agent!r} is no longer live (terminated or truncated); act only for "
                "env.agents, or make the env with dead_actions='ignore'"
            )
        try:
            raw = np.asarray(action)
        except (TypeError, ValueError) as e:
            raise ValueError(f"actions[{agent!r}]: not a numeric array: {show(action)}") from e
        if raw.dtype.kind not in "fiu":  # no strings, booleans, complex numbers or objects
            raise ValueError(
                f"actions[{agent!r}]: expected real numbers, got {raw.dtype} values {show(action)}"
            )
        arr = raw.astype(float)
        width = self.layout.action_size
        if arr.shape != (width,):
            what = "[X, Y, Z, N, trigger]" if width == ACTION_SIZE else "[move 0, trigger, moves 1 ...]"
            raise ValueError(f"actions[{agent!r}]: expected shape ({width},) {what}, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"actions[{agent!r}]: non-finite values {arr.tolist()}")
        return arr

    def step(self, actions: dict[str, Any]):
        A = self._parse_actions(actions)  # validates everything before any state changes
        out = self.core.step(A[None])
        self._result = out
        live = list(self.agents)
        obs, rewards, infos = self._dicts(out, live)
        terminations = {a: bool(out.terminated[0, self._index[a]]) for a in live}
        truncations = {a: bool(out.truncated[0]) for a in live}
        alive = out.alive[0]
        self.agents = [a for a in live if alive[self._index[a]]]
        if not self.agents:
            self._episode_over = True
        if self._renderer is not None:
            self._renderer.record(self)
            if self.render_mode == "human":
                self.render()
        return obs, rewards, terminations, truncations, infos

    def _dicts(self, out: StepResult, agents):
        """Per-agent observation, reward and info dicts of episode 0 of the core's result."""
        t, diverged = float(out.t[0]), bool(out.diverged[0])
        obs, rewards, infos = {}, {}, {}
        for a in agents:
            i = self._index[a]
            obs[a] = out.obs[0, i].copy()
            rewards[a] = float(out.reward[0, i])
            info = {
                "z1": out.z1[0, i],
                "z2": out.z2[0, i],
                "triggered": bool(out.triggered[0, i]),
                "collided": bool(out.collided[0, i]),
                "clearance": float(out.clearance[0, i]),
                "tau_d": out.tau_d[0, i],
                "lumped": out.lumped[0, i],
                "accel": out.accel[0, i].copy(),
                "packet_accel": out.packet_accel[0, i].copy(),
                "packets_sent": int(out.sent[0, i]),
                "packets_received": int(out.received[0, i]),
                "triggers": int(out.triggers[0, i]),
                "tau": out.tau[0, i].copy(),
                "t": t,
                "diverged": diverged,
            }
            for name in REWARD_TERMS:
                info[name] = float(out.terms[name][0, i])
            infos[a] = info
        return obs, rewards, infos

    # ------------------------------------------------------------------ state, render, pickling
    def state(self) -> np.ndarray:
        """Global state for centralised critics: every agent's true (eta, nu) and held normalised
        command, the time, and the leader's reference position and velocity (float32)."""
        if not self._started:
            raise RuntimeError("state() called before reset()")
        s = self.core.state()[0].astype(np.float32)
        return np.clip(s, self._state_space.low, self._state_space.high)

    @property
    def true_states(self) -> np.ndarray:
        """(N, 12) true (eta, nu) of every vehicle -- for recording and plotting, never for policies."""
        return self.core.true_states[0].copy()

    @property
    def current_velocity(self) -> np.ndarray:
        """NED ocean current that will act over the next step, (3,) -- for recording, not for policies."""
        return np.array(self.core.v_current[0], dtype=float)

    @property
    def np_random(self) -> np.random.Generator:
        """The episode's own generator for wrappers and users (SuperSuit's and PettingZoo's
        frame-skip wrappers read it); the simulation never draws from it, so using it changes no
        disturbance, noise or channel draw. Re-seeded by ``reset(seed=...)``."""
        return self.core.streams[0].np_random

    def formation_offsets(self, leader_heading: float) -> np.ndarray:
        """(N, 3) the formation offsets in NED for a leader heading (row 0, the leader, is 0)."""
        return self.core.offsets_ned(np.array([float(leader_heading)]))[0].copy()

    @property
    def time(self) -> float:
        return 0.0 if self._result is None else float(self._result.t[0])

    @property
    def trigger_counts(self) -> np.ndarray:
        n = len(self.possible_agents)
        return np.zeros(n, np.int64) if self._result is None else self._result.triggers[0].copy()

    def render(self, mode: str | None = None):
        """A frame in the env's ``render_mode``. ``mode``, when given, must be that mode (RLlib's
        ``ParallelPettingZooEnv.render`` passes the env's own mode); another is an error."""
        if mode is not None and mode != self.render_mode:
            raise ValueError(
                f"render({mode!r}): this env renders in its render_mode {self.render_mode!r}; "
                f"make it with render_mode={mode!r}"
            )
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        if self._renderer is None:
            from .render import TopViewRenderer

            self._renderer = TopViewRenderer(self)
            if self._started:
                self._renderer.record(self)
        frame = self._renderer.draw(self)
        if self.render_mode == "rgb_array":
            return frame
        self._renderer.show(frame)
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state


class ValidatedAEC(BaseWrapper):
    """The AEC form's action check: each action is validated when it is given
    (:meth:`FormationEnv.check_action`), so a bad one is refused at its own ``step`` with the
    agent's name and leaves nothing behind (PettingZoo's ``parallel_to_aec`` collects the actions
    of a cycle and only the parallel step at its end would see them: the error would name the
    wrong moment and every later step would fail until ``reset``).

    An agent that has ended is stepped with ``None`` (PettingZoo's AEC convention); another action
    for it is, by ``dead_actions`` (:data:`DEAD_ACTIONS`), a ValueError naming the agent and the fix
    ("raise", the default) or dropped ("ignore"), as the parallel form's option does."""

    def __init__(self, env, dead_actions: str = "raise"):
        if dead_actions not in DEAD_ACTIONS:
            raise ValueError(f"dead_actions: {dead_actions!r} is not one of {DEAD_ACTIONS}")
        super().__init__(env)
        self.dead_actions = dead_actions

    def step(self, action):
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            if action is not None:
                if self.dead_actions == "raise":
                    raise ValueError(
                        f"action for {agent!r}: the agent is no longer live (terminated or truncated); "
                        "in the AEC form an ended agent is stepped with None (env.step(None)), or make "
                        "the env with dead_actions='ignore'"
                    )
                action = None
        else:
            self.unwrapped.check_action(agent, action)
        super().step(action)
