"""Routes into third-party training libraries, with what they get wrong fixed.

:func:`sb3_vec_env` is SuperSuit's route from a PettingZoo parallel env to a stable-baselines3
vector env (``pettingzoo_env_to_vec_env_v1`` then ``concat_vec_envs_v1(...,
base_class="stable_baselines3")``: every agent of every formation a sub-env, one shared policy),
with three faults of SuperSuit 3.11 fixed:

- **Seeding.** ``PPO(..., seed=S)`` calls ``env.seed(S)``, which SuperSuit's ``ConcatVecEnv`` does
  not have (AttributeError; SuperSuit's seeding moved to ``reset(seed=)``, Farama-Foundation/SuperSuit
  issues 160 and 168). Here ``seed(S)`` is kept for the next reset, which seeds formation ``i`` with
  ``S + i``; without a seed the first reset draws a random base (SuperSuit's copies of one env
  would otherwise share its random streams and run identical episodes).
- **Time-limit ends.** The SB3 wrapper folds termination and truncation into one ``done`` and drops
  the difference, so SB3 treats the end of every episode (ours end by their time limit) as terminal
  and never bootstraps from the final observation (PettingZoo issue 1126 tracks it for this route).
  Here each ended sub-env's info carries ``TimeLimit.truncated`` (truncated and not terminated), SB3's
  convention, beside the ``terminal_observation`` SuperSuit already puts there.
- **Final-step infos.** On an episode's end the vector env resets the formation at once and merges
  the reset's infos into the final step's (``{**final, **reset}``); ours share keys (``t``,
  ``triggers``, ...), so the last step's values were overwritten by the reset's (``t = 0``). Here the
  reset's infos arrive under their own key, ``reset_info``, and the final step's stay as they were.

Infos stay SB3's list of per-sub-env dicts: use SB3's ``VecMonitor`` for episode statistics
(Gymnasium's ``RecordEpisodeStatistics`` expects a Gymnasium vector env's dict of arrays).

For training at scale prefer :class:`~auv_marl.vector.FormationVecEnv` (the batched core, no
per-agent Python); this route is for code that already speaks PettingZoo and SuperSuit.

:func:`rllib_env` is RLlib's ``ParallelPettingZooEnv`` over the parallel env, an env creator for
``ray.tune.registry.register_env``. RLlib 2.61's wrapper takes its agent list from a ``set``, so the
order of ``env.agents`` and of its space dicts changed with the interpreter's string hashing from
one process to the next (its env runners are other processes); here it is the env's own index
order, ``auv_0`` (the leader), ``auv_1``, ... (sorted by index, also beyond ten agents). An AUV
that collides (with ``terminate_on_collision``) is terminated in the step's dicts and acts no more;
the others go on to the time limit.

:func:`torchrl_env` is TorchRL's ``PettingZooWrapper`` over the parallel env with the settings its
semantics need (all agents in one group ``"auv"``, so one shared network maps over the agent axis):

- ``use_mask=True``: an AUV that collides or diverges (with ``terminate_on_collision``) leaves
  ``env.agents`` while the others go on. Without a mask TorchRL raises at that step; with it the
  group carries a ``"mask"`` entry that is False for the agents no longer live.
- ``done_on_any=False``: the formation's episode lasts while any AUV is live (the env's own
  semantics, and the time limit ends all of them together). TorchRL's default for parallel envs,
  ``any``, would reset the whole formation when its first AUV ended.
- ``dead_actions="ignore"``: TorchRL sends an action for every agent of the group at every step,
  live or not; the env drops the ones for agents no longer live instead of refusing them.

An AUV's ending step has its own ``terminated`` (or ``truncated``) flag; on the steps after it
TorchRL fills both flags True for it (its convention for agents absent from the step's dicts), so
use the ``mask`` and the ending step's ``terminated`` for value targets. Seeding is TorchRL's: the
``seed`` (or ``env.set_seed(s)``) resets once with it and the episodes rolled out after are the ones
that follow a native ``reset(seed=s)``, deterministic for the seed; to run exactly the native
``reset(seed=s)`` episode, ``td = env.reset(seed=s)`` then ``env.rollout(n, policy,
auto_reset=False, tensordict=td)``.
"""

from __future__ import annotations

from functools import cache

from pettingzoo.utils.wrappers import BaseParallelWrapper

from .validation import integer

__all__ = ["sb3_vec_env", "rllib_env", "torchrl_env", "ResetInfoKey", "RESET_INFO"]

RESET_INFO = "reset_info"
"""The info key under which a reset's infos travel in :func:`sb3_vec_env`."""


class ResetInfoKey(BaseParallelWrapper):
    """A PettingZoo parallel env whose ``reset`` infos come as ``{agent: {RESET_INFO: info}}``, so
    that a vector env which merges them into the final step's infos cannot overwrite anything.
    Everything else is the wrapped env's."""

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, {a: {RESET_INFO: info} for a, info in infos.items()}


@cache
def _route_class():
    import numpy as np
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    class SB3Route(SB3VecEnvWrapper):
        """SuperSuit's SB3 wrapper with SB3's seeding and truncation conventions."""

        def __init__(self, venv):
            super().__init__(venv)
            self.seed(None)

        def get_attr(self, attr_name, indices=None):
            if attr_name == "render_mode":  # SuperSuit's concatenated env does not answer it
                return [self.render_mode] * self.num_envs
            return super().get_attr(attr_name, indices)

        def seed(self, seed=None):
            """The next reset seeds formation ``i`` with ``seed + i`` (no seed: a random base, as
            SB3's own vector envs draw, since SuperSuit's copies of one env share its streams)."""
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1)[0])
            self._seed = int(seed)
            return [self._seed + i // self._agents for i in range(self.num_envs)]

        @property
        def _agents(self) -> int:
            return max(self.num_envs // max(len(self.venv.vec_envs), 1), 1)

        def reset(self, seed=None, options=None):
            if seed is not None:
                self._seed = int(seed)
            observations, infos = self.venv.reset(seed=self._seed, options=options)
            self.reset_infos = [i.get(RESET_INFO, i) for i in infos]  # SB3's: the reset's own infos
            self._seed = None
            return observations

        def step_wait(self):
            observations, rewards, terms, truncs, infos = self.venv.step_wait()
            terms, truncs = np.asarray(terms, bool), np.asarray(truncs, bool)
            dones = terms | truncs
            for i in np.flatnonzero(dones):
                infos[i]["TimeLimit.truncated"] = bool(truncs[i] and not terms[i])
            return observations, rewards, dones, infos

    return SB3Route


def sb3_vec_env(scenario="paper_wc1", n_envs: int = 1, max_cycles: int | None = None, **env_kwargs):
    """``n_envs`` formations of ``scenario`` as one SB3 vector env of ``n_envs x N`` sub-envs (one
    per agent), through SuperSuit, with the faults above fixed. Needs ``supersuit`` and
    ``stable-baselines3``."""
    n_envs = integer("n_envs", n_envs, 1)
    try:
        import supersuit as ss
    except ImportError as e:
        raise ImportError("sb3_vec_env needs SuperSuit: pip install supersuit stable-baselines3") from e
    from . import parallel_env

    par = ResetInfoKey(parallel_env(scenario, max_cycles=max_cycles, **env_kwargs))
    vec = ss.pettingzoo_env_to_vec_env_v1(par)
    concat = ss.concat_vec_envs_v1(vec, int(n_envs), num_cpus=0, base_class="gymnasium")
    return _route_class()(concat)


@cache
def _rllib_class():
    from gymnasium.spaces import Dict
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    class RLlibFormation(ParallelPettingZooEnv):
        """RLlib's wrapper with the env's agent order, not a set's."""

        def __init__(self, env):
            super().__init__(env)
            order = list(env.possible_agents)
            # every agent, as RLlib's wrapper keeps it: which agents act is told by the step's dicts
            # (an AUV that ended is in them once more, with its last observation, and RLlib's env
            # check refuses a key that is not in ``agents``)
            self.agents = list(order)
            self.possible_agents = list(order)
            self._agent_ids = set(order)
            self.observation_space = Dict([(a, env.observation_space(a)) for a in order])
            self.action_space = Dict([(a, env.action_space(a)) for a in order])

    return RLlibFormation


def rllib_env(config=None):
    """The formation as an RLlib ``MultiAgentEnv`` (``ParallelPettingZooEnv`` with a stable agent
    order); ``config`` is RLlib's ``env_config``: ``scenario`` (a preset name or a Scenario),
    ``max_cycles``, ``render_mode``. Register it with
    ``ray.tune.registry.register_env("auv_formation", rllib_env)``. Needs ``ray[rllib]``."""
    args = dict(config or {})
    known = ("scenario", "max_cycles", "render_mode")
    unknown = ", ".join(repr(k) for k in sorted(set(args) - set(known)))
    if unknown:
        raise ValueError(f"rllib_env: unknown key(s) {unknown}; known: {', '.join(known)}")
    try:
        cls = _rllib_class()
    except ImportError as e:
        raise ImportError("rllib_env needs RLlib: pip install 'auv-marl[rllib]'") from e
    from . import parallel_env

    return cls(parallel_env(**args))


def torchrl_env(
    scenario="paper_wc1", max_cycles: int | None = None, seed: int | None = None, **wrapper_kwargs
):
    """The formation as a TorchRL env: ``PettingZooWrapper`` with ``use_mask=True`` and
    ``done_on_any=False`` over the parallel env made with ``dead_actions="ignore"`` (why: the
    module docstring). ``wrapper_kwargs`` go to the wrapper (``return_state=True`` adds the global
    state for a centralised critic, ``device=...``). Needs ``torchrl``."""
    for k in ("use_mask", "done_on_any"):
        if k in wrapper_kwargs:
            raise ValueError(f"torchrl_env: {k} is fixed by the env's semantics (see auv_marl.wrappers)")
    try:
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    except ImportError as e:
        raise ImportError("torchrl_env needs TorchRL: pip install 'auv-marl[torchrl]'") from e
    from . import parallel_env

    par = parallel_env(scenario, max_cycles=max_cycles, dead_actions="ignore")
    return PettingZooWrapper(par, use_mask=True, done_on_any=False, seed=seed, **wrapper_kwargs)
