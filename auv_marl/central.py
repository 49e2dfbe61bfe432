"""A centralised single-agent Gymnasium form of the formation env, for single-agent RL or a
central controller: the joint observation (every agent's own observation, stacked) and the joint
action (every agent's ``[X, Y, Z, N, trigger]``, stacked), the sum of the agents' rewards.

Registered as ``gymnasium.make("auv_marl/Formation-v1", scenario="paper_wc1")``. The episode
ends for the whole team: terminated when any agent terminates (a collision where the scenario ends
on one), truncated at the time limit or when the state diverges. The info holds each agent's info
under its name.

Its vector form, :class:`CentralFormationVectorEnv`, is the id's ``vector_entry_point``:
``gymnasium.make_vec("auv_marl/Formation-v1", num_envs=B)`` steps B formations as one
:class:`~auv_marl.core.FormationCore` batch instead of B envs in a loop; sub-env b is, step for step,
the single env under Gymnasium's ``SyncVectorEnv`` with ``autoreset_mode=SAME_STEP`` (an episode
that ends is reset in the step that ended it, its last observation in ``infos["final_obs"]``).
"""

from __future__ import annotations

import gymnasium
import numpy as np

from .core import FormationCore
from .formation import FormationEnv
from .scenarios import Scenario, load_scenario
from .validation import integer, show

__all__ = ["CentralFormationEnv", "CentralFormationVectorEnv", "ENV_ID"]

ENV_ID = "auv_marl/Formation-v1"
"""The Gymnasium id; its version follows the env contract (v1: contract v3,
:data:`auv_marl.core.SEMANTICS_VERSION`), so Gymnasium refuses ``Formation-v0`` as deprecated."""


def _real_array(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` as a float32 array of ``shape``, else a ValueError naming ``name``: ragged
    nesting, non-real values (complex, boolean, string: as the PettingZoo face) or another shape."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError):  # ragged nesting
        raise ValueError(f"{name}: expected {shape} real numbers, got {show(value)}") from None
    if raw.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected real numbers, got {raw.dtype} values: {show(value)}")
    a = np.asarray(raw, dtype=np.float32)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


class CentralFormationEnv(gymnasium.Env):
    """See the module docstring; ``scenario`` as for :func:`auv_marl.parallel_env`."""

    metadata = {**FormationEnv.metadata, "name": "auv_formation_central_v0"}

    def __init__(self, scenario="paper_wc1", render_mode=None, max_cycles=None):
        self.par = FormationEnv(scenario, render_mode=render_mode, max_cycles=max_cycles)
        self.render_mode = render_mode
        self.agents = list(self.par.possible_agents)
        n = len(self.agents)
        o = self.par.observation_space(self.agents[0])
        self.observation_space = gymnasium.spaces.Box(np.tile(o.low, n), np.tile(o.high, n), dtype=np.float32)
        width = self.par.layout.action_size
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (width * n,), dtype=np.float32)
        self._obs = None

    @property
    def scenario(self):
        return self.par.scenario

    def _joint(self, obs: dict) -> np.ndarray:
        if self._obs is None:
            self._obs = {
                a: np.zeros(self.observation_space.shape[0] // len(self.agents), np.float32)
                for a in self.agents
            }
        self._obs.update(obs)
        return np.concatenate([self._obs[a] for a in self.agents]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs = None
        obs, infos = self.par.reset(seed=seed, options=options)
        return self._joint(obs), {"agents": infos}

    def step(self, action):
        a = _real_array("action", action, self.action_space.shape)
        per = a.reshape(len(self.agents), -1)
        live = set(self.par.agents)
        obs, rewards, terms, truncs, infos = self.par.step(
            {name: per[i] for i, name in enumerate(self.agents) if name in live}
        )
        reward = float(sum(rewards.values()))
        terminated = any(terms.values())
        truncated = (not terminated) and (any(truncs.values()) or not self.par.agents)
        return self._joint(obs), reward, terminated, truncated, {"agents": infos}

    def render(self):
        return self.par.render()

    def close(self):
        self.par.close()


class CentralFormationVectorEnv(gymnasium.vector.VectorEnv):
    """B centralised formations on one batched core (the module docstring): observations
    (B, N D), actions (B, 5 N), rewards (B,) (each the sum over its agents), ``terminated`` /
    ``truncated`` (B,) as :class:`CentralFormationEnv`'s. ``reset(seed=s)`` seeds sub-env b with
    s + b (Gymnasium's convention); a sub-env whose episode ends is reset at once, from its own
    stream (as the single env's ``reset()``), and the step returns its first observation, with the
    last one in ``infos["final_obs"]`` (where ``infos["_final_obs"]``). The infos hold, per sub-env,
    the agents' ``triggered`` and ``collided`` (B, N) and the time ``t`` (B,)."""

    metadata = {
        **CentralFormationEnv.metadata,
        "autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP,
    }

    def __init__(self, num_envs: int = 1, scenario="paper_wc1", max_cycles=None, render_mode=None):
        self.num_envs = integer("num_envs", num_envs, 1)
        if render_mode is not None:
            raise ValueError("render_mode: the vector env does not render; render one CentralFormationEnv")
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        if not isinstance(sc, Scenario):
            raise TypeError(f"scenario: expected a Scenario or a preset name, got {type(sc).__name__}")
        single = CentralFormationEnv(sc, max_cycles=max_cycles)
        FormationCore.check_batch(sc, self.num_envs, "num_envs")
        self.core = FormationCore([sc] * self.num_envs, max_cycles=max_cycles)
        self.n = self.core.n
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = gymnasium.vector.utils.batch_space(single.observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(single.action_space, self.num_envs)
        self.render_mode = None
        self._started = False

    @property
    def scenario(self) -> Scenario:
        return self.core.scenario

    def _seeds(self, seed) -> list | None:
        if seed is None:
            return None
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed: {len(seed)} seeds for {self.num_envs} sub-envs")
            return [None if s is None else integer(f"seed[{i}]", s, 0) for i, s in enumerate(seed)]
        s = integer("seed", seed, 0)
        return [s + b for b in range(self.num_envs)]

    def _obs(self, out) -> np.ndarray:
        return np.asarray(out.obs, dtype=np.float32).reshape(self.num_envs, -1).copy()

    def reset(self, *, seed=None, options: dict | None = None):
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"options: must be None or a dict, got {type(options).__name__}")
        seeds = self._seeds(seed)
        if seed is not None:
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(seeds[0])
        out = self.core.reset(seeds=seeds)
        self._alive = out.alive
        self._started = True
        return self._obs(out), {}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step() called before reset()")
        a = _real_array("actions", actions, self.action_space.shape)
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            raise ValueError(f"actions: non-finite values in sub-env(s) {bad.tolist()}")
        B, n = self.num_envs, self.n
        live = self._alive
        out = self.core.step(a.reshape(B, n, -1))
        reward = np.where(live, np.asarray(out.reward, dtype=float), 0.0).sum(axis=1)
        terminated = (np.asarray(out.terminated) & live).any(axis=1)
        truncated = ~terminated & (np.asarray(out.truncated) | ~out.alive.any(axis=1))
        obs = self._obs(out)
        infos: dict = {
            "triggered": np.asarray(out.triggered).copy(),
            "collided": np.asarray(out.collided).copy(),
            "t": out.t.copy(),
        }
        ended = terminated | truncated
        if ended.any():
            final = np.full(B, None, dtype=object)
            for b in np.flatnonzero(ended):
                final[b] = obs[b].copy()
            again = self.core.reset(episodes=np.flatnonzero(ended))
            obs[ended] = self._obs(again)[ended]
            out = again
            infos["final_obs"], infos["_final_obs"] = final, ended.copy()
        self._alive = out.alive
        return obs, reward.astype(np.float64), terminated, truncated, infos

    def close_extras(self, **kwargs) -> None:
        pass
