"""The learned methods: what a learned policy sees and how its action becomes the env's.

Two methods, one policy shared by every agent (the vector env's sub-envs are (episode, agent)
pairs, :mod:`auv_marl.vector`):

- ``rl_ppo``: end-to-end. The policy's action is the env's own ``[X, Y, Z, N, trigger]`` (a
  Gaussian action whose fifth component the env thresholds at 0: SB3 has no hybrid action
  spaces). It sees its formation-error estimate (position and velocity against the desired motion
  every scripted controller computes from the same observation) and, since a memoryless MLP cannot
  cancel a constant current without an integrator, a leaky integral of the position error
  (:data:`INTEGRAL_TIME`).
- ``rl_trigger``: learned event triggering (Baumann, Zhu, Martius & Trimpe 2018, "Deep
  reinforcement learning for event-triggered control", CDC): the policy chooses only *whether to
  trigger* (one action component, thresholded at 0); the command on a trigger comes from one fixed
  scripted controller, :data:`BASE_METHOD` with its tuned gains, which runs every step for every
  agent. The policy sees what the hand-designed rules use: the observation, the change of the error
  state since the agent's last trigger x~(t) - x~(t_k), and the difference between the command the
  controller would send now and the one held.

:class:`AgentFeatures` is that per-agent computation, shared by training (:class:`LearnedVecEnv`,
an SB3 ``VecEnvWrapper``) and evaluation (the registry's policies), so the two cannot differ.
"""

from __future__ import annotations

import math

import numpy as np

from auv_marl.layout import ObsLayout

from .common import desired_motion

__all__ = [
    "RL_METHODS",
    "BASE_METHOD",
    "INTEGRAL_TIME",
    "AgentFeatures",
    "LearnedPolicy",
    "TRIGGER_INDEX",
    "load_team",
    "signature",
    "check_signature",
    "extra_size",
    "make_base_controller",
]

RL_METHODS = ("rl_ppo", "rl_trigger")
BASE_METHOD = "backstepping"
"""The base controller of ``rl_trigger``: the dynamic-surface backstepping law with its tuned
gains. Chosen because it is the cheapest of our controllers per step (no QP: it runs every step for
every agent of every episode in training) and because two hand-designed rules already sit on it
(its own fixed-threshold ETM, and periodic sampling: ``backstepping_periodic``), so the learned
rule is compared with hand-designed rules on the same controller's front."""
INTEGRAL_TIME = 10.0
"""Time constant of ``rl_ppo``'s leaky integral of its formation-error estimate, s."""


def extra_size(kind: str) -> int:
    """How many numbers :class:`AgentFeatures` appends to the observation."""
    return {"rl_ppo": 6 + 3, "rl_trigger": 6 + 4}[kind]


def make_base_controller(scenario, layout: ObsLayout):
    """A fresh instance of :data:`BASE_METHOD`'s controller with its tuned parameters."""
    from .registry import make_team

    team = make_team(BASE_METHOD, scenario, layout)
    return next(iter(team.policies.values())).controller


class AgentFeatures:
    """One agent's learned-policy inputs and the env action its decision makes.

    ``features(obs)`` (every step, before the decision) returns the observation with the method's
    extra inputs appended; ``action(a)`` turns the policy's action into the env's ``[X, Y, Z, N,
    trigger]``. ``peek(obs)`` featurises an observation without advancing anything (a terminal
    observation, which SB3 bootstraps from)."""

    def __init__(self, kind: str, layout: ObsLayout, dt: float, base=None):
        if kind not in RL_METHODS:
            raise ValueError(f"kind: one of {RL_METHODS}, got {kind!r}")
        if kind == "rl_trigger" and base is None:
            raise ValueError("rl_trigger needs its base controller")
        self.kind, self.layout, self.dt, self.base = kind, layout, float(dt), base
        self.reset(None)

    def reset(self, rng) -> None:
        self._integral = np.zeros(3)
        self._held = np.zeros(4)
        self._now = np.zeros(4)
        self._err = np.zeros(6)
        self._err_k = np.zeros(6)
        self._f = None
        self._fresh = True
        if self.base is not None:
            self.base.reset(rng)

    def _error(self, f) -> np.ndarray:
        d = desired_motion(f)
        return np.concatenate([np.asarray(f["pos"], float) - d.p, np.asarray(f["vel_ned"], float) - d.v])

    def _extra(self) -> np.ndarray:
        if self.kind == "rl_ppo":
            return np.concatenate([self._err, self._integral / INTEGRAL_TIME])
        return np.concatenate([self._err - self._err_k, self._now - self._held])

    def features(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        f = self.layout.unpack(obs)
        self._f = f
        err = self._error(f)
        if self.kind == "rl_ppo":
            decay = math.exp(-self.dt / INTEGRAL_TIME)
            self._integral = decay * self._integral + self.dt * err[:3]
            self._err = err
        else:
            self.base.observe(f, self.dt)
            cmd, _ = self.base.compute(f)
            self._now = np.clip(np.asarray(cmd, dtype=float), -1.0, 1.0)
            self._err = err
            if self._fresh:  # the first step: nothing held yet, the error measured from now
                self._err_k = err.copy()
        return np.concatenate([obs, self._extra()]).astype(np.float32)

    def peek(self, obs) -> np.ndarray:
        return np.concatenate([np.asarray(obs, dtype=np.float64), self._extra()]).astype(np.float32)

    def action(self, a) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if self.kind == "rl_ppo":
            return a.astype(np.float32)
        trig = bool(a[0] > 0.0) or self._fresh  # the first step always triggers, as every rule's
        self._fresh = False
        if trig:
            self._held = self._now.copy()
            self._err_k = self._err.copy()
        if self._f is not None:
            self.base.commit(self._f, self._held, trig)
        return np.concatenate([self._held, [1.0 if trig else -1.0]]).astype(np.float32)


TRIGGER_INDEX = {"rl_ppo": 4, "rl_trigger": 0}
"""Which component of each method's action is its trigger (thresholded at 0)."""


class LearnedPolicy:
    """One agent's learned policy in the scripted methods' interface (``reset``, ``act``,
    ``info``): its :class:`AgentFeatures`, the observation normaliser saved with the model, and the
    model's action.

    The command components are the policy's mean (SB3's deterministic action). The trigger is
    drawn as it was trained: PPO's Gaussian thresholded at 0 triggers with probability
    p(s) = Phi(mu(s) / sigma), and the trained policies keep mu near the threshold, so the mean
    alone is another policy (measured on ``paper_wc1``: the trigger policy, its mean thresholded,
    triggered on 3 % of steps and drifted 9 m away; sampled, 54 % and 9.6 cm). The draw uses the
    agent's episode generator (``reset(rng)``), so a seed fixes every decision."""

    def __init__(self, kind: str, model, obs_rms, clip_obs: float, layout: ObsLayout, dt: float, base=None):
        self.features = AgentFeatures(kind, layout, dt, base)
        self.kind = kind
        self.model, self.obs_rms, self.clip_obs = model, obs_rms, float(clip_obs)
        self.controller = base
        self.info: dict = {}
        self.rng = np.random.default_rng(0)
        self.p_trigger = math.nan
        self.computations = 0
        """Command computations this episode: every step (the network, and ``rl_trigger``'s base
        controller, run whether or not the step triggers); Table 3 counts them."""

    def reset(self, rng) -> None:
        self.features.reset(rng)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.computations = 0

    def act(self, obs) -> np.ndarray:
        import torch

        x = self.features.features(obs).astype(np.float64)
        if self.obs_rms is not None:
            x = np.clip(
                (x - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8), -self.clip_obs, self.clip_obs
            )
        with torch.no_grad():
            t, _ = self.model.policy.obs_to_tensor(x.astype(np.float32)[None])
            dist = self.model.policy.get_distribution(t).distribution
            mu = dist.mean.numpy()[0].astype(np.float64)
            sigma = dist.stddev.numpy()[0].astype(np.float64)
        self.computations += 1
        k = TRIGGER_INDEX[self.kind]
        self.p_trigger = 0.5 * math.erfc(-mu[k] / (sigma[k] * math.sqrt(2.0)))  # Phi(mu / sigma)
        a = np.clip(mu, -1.0, 1.0)
        a[k] = 1.0 if self.rng.random() < self.p_trigger else -1.0
        env_action = self.features.action(a)
        trig = bool(env_action[4] > 0)
        self.info = {"triggered": trig, "cause": "learned" if trig else None, "p_trigger": self.p_trigger}
        return env_action


def signature(layout: ObsLayout, kind: str) -> dict:
    """What a trained policy is matched against: the observation layout's signature (its version,
    with the action mode, the agent count and the slot sizes), the method, and the spaces' sizes."""
    return {
        "method": kind,
        "layout": dict(layout.signature),
        "observation_size": int(layout.size) + extra_size(kind),
        "action_size": 5 if kind == "rl_ppo" else 1,
    }


def check_signature(stored: dict, wanted: dict) -> None:
    """A clear error naming every difference; nothing is silently reshaped."""
    import json

    stored, wanted = json.loads(json.dumps(stored)), json.loads(json.dumps(wanted))  # as stored
    diffs = []
    for key in sorted(set(stored) | set(wanted)):
        a, b = stored.get(key), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += [
                f"{key}.{k}: trained {a.get(k)!r}, env {b.get(k)!r}"
                for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)
            ]
        elif a != b:
            diffs.append(f"{key}: trained {a!r}, env {b!r}")
    if diffs:
        raise ValueError("the trained policy does not fit this env: " + "; ".join(diffs))


def load_team(directory, scenario, layout: ObsLayout):
    """A team of the learned policy stored in ``directory`` (``model.zip``, ``normaliser.pkl``,
    ``run.json`` as ``auv-marl train`` writes them), checked against the env's signature. Imports
    torch (through stable-baselines3) only here."""
    import json
    import pickle
    from pathlib import Path

    from stable_baselines3 import PPO

    from .base import Team

    d = Path(directory)
    run = json.loads((d / "run.json").read_text())
    kind = run["kind"]
    check_signature(run["signature"], signature(layout, kind))
    model = PPO.load(d / "model.zip", device="cpu")
    with open(d / "normaliser.pkl", "rb") as fh:
        norm = pickle.load(fh)
    names = [f"auv_{i}" for i in range(scenario.n_agents)]
    policies = {
        a: LearnedPolicy(
            kind,
            model,
            norm.obs_rms if norm.norm_obs else None,
            norm.clip_obs,
            layout,
            scenario.dt,
            make_base_controller(scenario, layout) if kind == "rl_trigger" else None,
        )
        for a in names
    }
    return Team(policies)
