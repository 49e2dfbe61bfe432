"""A centralised single-agent Gymnasium form of the formation env, for single-agent RL or a
central controller: the joint observation (every agent's own observation, stacked) and the joint
action (every agent's ``[X, Y, Z, N, trigger]``, stacked), the sum of the agents' rewards.

Registered as ``gymnasium.make("auv_marl/Formation-v0", scenario="paper_wc1")``. The episode
ends for the whole team: terminated when any agent terminates (a collision where the scenario ends
on one), truncated at the time limit or when the state diverges. The info holds each agent's info
under its name.
"""

from __future__ import annotations

import gymnasium
import numpy as np

from .formation import FormationEnv
from .layout import ACTION_SIZE
from .validation import show

__all__ = ["CentralFormationEnv", "ENV_ID"]

ENV_ID = "auv_marl/Formation-v0"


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
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (5 * n,), dtype=np.float32)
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
        try:
            raw = np.asarray(action)
        except (TypeError, ValueError):  # ragged nesting
            raise ValueError(
                f"action: expected {self.action_space.shape} real numbers, got {show(action)}"
            ) from None
        if raw.dtype.kind not in "fiu":  # as the PettingZoo face: no complex, boolean or string values
            raise ValueError(f"action: expected real numbers, got {raw.dtype} values: {show(action)}")
        a = np.asarray(raw, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape}, got {a.shape}")
        per = a.reshape(len(self.agents), ACTION_SIZE)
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
