"""The training face of the batched core: a stable-baselines3 ``VecEnv`` in which every
(episode, agent) pair is one sub-env, so that one shared policy acts for every agent.

Sub-env ``j = b * N + i`` is agent ``i`` of episode ``b`` of a :class:`~auv_marl.core.FormationCore`
of ``B`` episodes; ``num_envs = B * N``. Observations are the agents' own observations (the same
layout as the PettingZoo env), rewards their own rewards, actions their own ``[X, Y, Z, N,
trigger]``.

========================  =========================================================================
Episode ends              An episode ends for all its N sub-envs at once: at its time limit (every
                          sub-env ``done`` with ``info["TimeLimit.truncated"] = True``, so SB3
                          bootstraps the value rather than treating the end as a failure), or when
                          one of its agents terminates (a collision where the scenario ends on
                          one): the collided sub-envs terminated (``TimeLimit.truncated`` False), the
                          others truncated. Every ended sub-env's info has its
                          ``terminal_observation``; the episode is then reset at once (auto-reset)
                          and the returned observation is the new episode's first. No sub-env ever
                          steps a dead agent.
Infos                     ``{}`` for sub-envs that did not end (nothing is built per step); at an end
                          ``terminal_observation``, ``TimeLimit.truncated``, and ``episode`` (``r``
                          the sub-env's return, ``l`` its length, ``t`` the episode's time, s).
Seeding                   ``seed(s)``: episode b is seeded ``s + b`` at the next ``reset()``, so it
                          is bit for bit ``FormationEnv.reset(seed=s + b)``; later auto-resets
                          continue each episode's own random streams (as ``reset(seed=None)``).
                          The returned list has one seed per sub-env (the episode's).
Attributes                ``get_attr``, ``set_attr``, ``env_method``: the sub-envs are views of one
                          vector env, so these read, set or call the attribute of the vector env
                          itself, one result per requested index.
========================  =========================================================================

Needs stable-baselines3 (``pip install auv-marl[sb3]``); nothing else of ``auv_marl`` imports this
module.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium
import numpy as np

try:
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as e:  # the one line a user needs, not a traceback into our import
    raise ImportError("auv_marl.vector needs stable-baselines3: pip install 'auv-marl[sb3]'") from e

from .core import FormationCore
from .scenarios import Scenario, load_scenario
from .validation import integer, show

__all__ = ["FormationVecEnv"]


class FormationVecEnv(VecEnv):
    """SB3 ``VecEnv`` over ``n_episodes`` episodes of ``scenario``, or over the given list of
    ``scenarios`` (one per episode), or over ``n_episodes`` episodes of a scenario
    ``distribution`` (a :class:`~auv_marl.distributions.ScenarioDistribution` or a registered name
    such as ``"train"``: every episode, auto-resets included, draws its scenario anew). See the
    module docstring for the conventions."""

    def __init__(
        self,
        scenario: Scenario | str = "paper_wc1",
        n_episodes: int = 16,
        max_cycles: int | None = None,
        seed: int | None = None,
        scenarios: Sequence[Scenario | str] | None = None,
        distribution=None,
    ):
        if distribution is not None:
            n_episodes = integer("n_episodes", n_episodes, 1)
            self.core = FormationCore.from_distribution(distribution, n_episodes, max_cycles=max_cycles)
        elif scenarios is None:
            sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
            if not isinstance(sc, Scenario):
                raise TypeError(f"scenario: expected a Scenario or a preset name, got {type(sc).__name__}")
            batch = FormationCore.check_batch(sc, n_episodes, "n_episodes")
            self.core = FormationCore([sc] * batch, max_cycles=max_cycles)
        else:
            self.core = FormationCore(scenarios, max_cycles=max_cycles)
        self.n_episodes, self.n_agents = self.core.batch, self.core.n
        layout = self.core.layout
        self.layout = layout
        self.scenario = self.core.scenarios[0]
        """Episode 0's scenario (every episode shares its structure: the layout, dt, reward)."""
        self.render_mode = None
        super().__init__(
            self.n_episodes * self.n_agents,
            gymnasium.spaces.Box(layout.low, layout.high, dtype=np.float32),
            gymnasium.spaces.Box(-1.0, 1.0, (layout.action_size,), dtype=np.float32),
        )
        self._episode_seeds: list[int] | None = None
        self._actions: np.ndarray | None = None
        self._returns = np.zeros((self.n_episodes, self.n_agents))
        self._started = False
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | None = None) -> list[int]:
        """Episode b gets ``seed + b`` at the next :meth:`reset`; one seed per sub-env returned."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        seed = integer("seed", seed, 0)
        self._episode_seeds = [seed + b for b in range(self.n_episodes)]
        return [s for s in self._episode_seeds for _ in range(self.n_agents)]

    def reset(self) -> np.ndarray:
        out = self.core.reset(seeds=self._episode_seeds)
        self._episode_seeds = None
        self._returns[:] = 0.0
        self._started = True
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return out.obs.reshape(self.num_envs, -1).copy()

    # ------------------------------------------------------------------ step
    def step_async(self, actions: np.ndarray) -> None:
        """Validated as the PettingZoo face validates one agent's action: real numbers (no
        complex, boolean, string or object values), shape (num_envs, action width), finite; else
        ValueError."""
        width = self.layout.action_size
        try:
            raw = np.asarray(actions)
        except (TypeError, ValueError):  # ragged nesting
            raise ValueError(
                f"actions: expected a ({self.num_envs}, {width}) array of real numbers, got {show(actions)}"
            ) from None
        if raw.dtype.kind not in "fiu":  # no strings, booleans, complex numbers or objects
            raise ValueError(
                f"actions: expected real numbers, got {raw.dtype} values (shape {raw.shape}): {show(actions)}"
            )
        if raw.shape != (self.num_envs, width):
            raise ValueError(f"actions: expected shape ({self.num_envs}, {width}), got {raw.shape}")
        a = np.asarray(raw, dtype=float)
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"actions[{j}] (episode {j // self.n_agents}, agent {j % self.n_agents}): non-finite {a[j]}"
            )
        self._actions = a.reshape(self.n_episodes, self.n_agents, width)

    def step_wait(self):
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        core, N = self.core, self.n_agents
        out = core.step(self._actions)
        self._actions = None
        rewards = out.reward.reshape(-1).astype(np.float32)
        self._returns += out.reward
        ended = out.truncated | out.terminated.any(axis=1)
        dones = np.repeat(ended, N)
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        obs = out.obs
        if ended.any():
            idx = np.flatnonzero(ended)
            terminal = obs[idx].copy()
            lengths, times = out.steps[idx].copy(), out.t[idx].copy()
            for n_b, b in enumerate(idx.tolist()):
                for i in range(N):
                    infos[b * N + i] = {
                        "terminal_observation": terminal[n_b, i],
                        "TimeLimit.truncated": not bool(out.terminated[b, i]),
                        "episode": {
                            "r": float(self._returns[b, i]),
                            "l": int(lengths[n_b]),
                            "t": float(times[n_b]),
                        },
                    }
            self._returns[idx] = 0.0
            obs = core.reset(episodes=idx).obs
        return obs.reshape(self.num_envs, -1).copy(), rewards, dones, infos

    # ------------------------------------------------------------------ the VecEnv plumbing
    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        self._get_indices(indices)
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> list:
        return [None for _ in range(self.num_envs)]
