"""The learned methods: what a learned policy sees and how its action becomes the env's.

Two methods, one policy shared by every agent (the vector env's sub-envs are (episode, agent)
pairs, :mod:`auv_marl.vector`), each declared in :data:`~auv_marl.policies.specs.SPECS` with its
:class:`~auv_marl.policies.specs.LearnedPolicy` (extra inputs, action, base controller, training
hyperparameters); this module implements the two kinds of policy it describes:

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

:class:`Features` is that computation over agent rows, shared by training (:class:`LearnedVecEnv`,
an SB3 ``VecEnvWrapper``, all sub-envs at once) and evaluation (:class:`LearnedBatch`), so the two
cannot differ; ``rl_trigger``'s base controller is the batched one, given to them by the registry,
which assembles a stored policy's team (:func:`~auv_marl.policies.registry.load_team`,
:func:`~auv_marl.policies.registry.make_base_controller`): this module never imports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from auv_marl.jit import kernel
from auv_marl.layout import ObsLayout

from .batch import CAUSE_CODES, BatchController, BatchPolicy, BatchRule
from .specs import SPECS, LearnedPolicy, learned_methods

__all__ = [
    "RL_METHODS",
    "BASE_METHOD",
    "INTEGRAL_TIME",
    "Features",
    "LearnedBatch",
    "TRIGGER_INDEX",
    "load_policy",
    "save_policy",
    "StoredPolicy",
    "ACTING_VERSION",
    "POLICY_FILES",
    "signature",
    "check_signature",
    "extra_size",
    "learned_policy",
]

RL_METHODS = learned_methods()
"""The learned methods (:func:`~auv_marl.policies.specs.learned_methods`: the specs with a
:class:`~auv_marl.policies.specs.LearnedPolicy`)."""
BASE_METHOD = SPECS["rl_trigger"].policy.base
"""The base controller of ``rl_trigger`` (its spec's ``policy.base``): the dynamic-surface
backstepping law with its tuned gains. Chosen because it is the cheapest of our controllers per
step (no QP: it runs every step for every agent of every episode in training) and because two
hand-designed rules already sit on it (its own fixed-threshold ETM, and periodic sampling:
``backstepping_periodic``), so the learned rule is compared with hand-designed rules on the same
controller's front."""
INTEGRAL_TIME = 10.0
"""Time constant of ``rl_ppo``'s leaky integral of its formation-error estimate, s."""


def learned_policy(kind: str) -> LearnedPolicy:
    """Learned method ``kind``'s policy interface (its spec's ``policy``); a ValueError naming the
    learned methods for any other name."""
    spec = SPECS.get(kind)
    if spec is None or spec.policy is None:
        raise ValueError(f"kind: one of {RL_METHODS}, got {kind!r}")
    return spec.policy


def extra_size(kind: str) -> int:
    """How many numbers :class:`Features` appends to the observation (the spec's
    ``policy.extra_inputs``)."""
    return learned_policy(kind).extra_inputs


class Features:
    """The learned-policy inputs of M agent rows and the env actions their decisions make, every
    state an array with one row per agent (the training's vector env rows, or one episode's N
    agents in evaluation).

    ``features(obs)`` (every step, before the decision) returns each row's observation with the
    method's extra inputs appended; ``action(a)`` turns the policy's actions (M, k) into the env's
    ``[X, Y, Z, N, trigger]`` (M, 5); ``peek(rows, obs)`` featurises observations of some rows
    without advancing anything (terminal observations, which SB3 bootstraps from)."""

    def __init__(self, kind: str, layout: ObsLayout, dt: float, rows: int, base=None):
        policy = learned_policy(kind)
        if policy.base is not None and base is None:
            raise ValueError(f"{kind} needs its base controller ({policy.base}'s)")
        self.kind, self.layout, self.dt, self.rows, self.base = kind, layout, float(dt), rows, base
        self.integral = np.zeros((rows, 3))
        self.held = np.zeros((rows, 4))
        self.now = np.zeros((rows, 4))
        self.err = np.zeros((rows, 6))
        self.err_k = np.zeros((rows, 6))
        self.fresh = np.ones(rows, bool)
        self._F = None
        self.reset(np.ones(rows, bool))

    @property
    def policy(self) -> LearnedPolicy:
        """The method's policy interface (read from its spec, not held: a training checkpoint
        pickles this object)."""
        return learned_policy(self.kind)

    @property
    def end_to_end(self) -> bool:
        """The policy's action is the env's own (no base controller)."""
        return self.policy.base is None

    def reset(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, bool)
        for a in (self.integral, self.held, self.now, self.err, self.err_k):
            a[rows] = 0.0
        self.fresh[rows] = True
        if self.base is not None:
            self.base.reset(rows)

    def _extra(self, rows=slice(None)) -> np.ndarray:
        if self.end_to_end:
            return np.concatenate([self.err[rows], self.integral[rows] / INTEGRAL_TIME], axis=1)
        return np.concatenate([self.err[rows] - self.err_k[rows], self.now[rows] - self.held[rows]], axis=1)

    def features(self, obs) -> np.ndarray:
        from .batch import Fields

        F = obs if isinstance(obs, Fields) else Fields(self.layout, np.asarray(obs, dtype=np.float64))
        self._F = F
        d = F.desired()
        err = np.concatenate([F["pos"] - d.p, F["vel_ned"] - d.v], axis=1)
        if self.end_to_end:
            self.integral = math.exp(-self.dt / INTEGRAL_TIME) * self.integral + self.dt * err[:, :3]
            self.err = err
        else:
            self.base.observe(F, self.dt)
            cmd, _ = self.base.compute(F, np.ones(self.rows, bool))
            self.now = np.clip(np.asarray(cmd, dtype=float), -1.0, 1.0)
            self.err = err
            self.err_k = np.where(self.fresh[:, None], err, self.err_k)  # the first step: from now
        return np.concatenate([F.x, self._extra()], axis=1).astype(np.float32)

    def peek(self, rows, obs) -> np.ndarray:
        """Rows ``rows``' observations ``obs`` (k, D) with their current extra inputs."""
        return np.concatenate([np.asarray(obs, dtype=np.float64), self._extra(rows)], axis=1).astype(
            np.float32
        )

    def action(self, a) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64).reshape(self.rows, -1)
        if self.end_to_end:
            return a.astype(np.float32)
        trig = (a[:, 0] > 0.0) | self.fresh  # the first step always triggers, as every rule's
        self.fresh[:] = False
        self.held = np.where(trig[:, None], self.now, self.held)
        self.err_k = np.where(trig[:, None], self.err, self.err_k)
        if self._F is not None:
            self.base.commit(self._F, self.held, trig)
        return np.concatenate([self.held, np.where(trig, 1.0, -1.0)[:, None]], axis=1).astype(np.float32)


TRIGGER_INDEX = {name: SPECS[name].policy.trigger_index for name in RL_METHODS}
"""Which component of each method's action is its trigger (thresholded at 0)."""


class LearnedBatch(BatchPolicy):
    """A learned method over M = B x N agent rows (row b N + i: episode b's ``auv_i``), in the
    scripted methods' batched interface (:class:`~auv_marl.policies.batch.BatchPolicy`:
    ``reset(rows, seeds)``, ``act(obs, live)``, ``info``): the :class:`Features` of every row, the
    observation normaliser saved with the policy, and the policy network evaluated on every live
    row in one call. Its one-episode face is a :class:`~auv_marl.policies.batch.BatchTeam`
    (:func:`~auv_marl.policies.registry.load_team`).

    The command components are the policy's mean (SB3's deterministic action). The trigger is
    drawn as it was trained: PPO's Gaussian thresholded at 0 triggers with probability
    p(s) = Phi(mu(s) / sigma), and the trained policies keep mu near the threshold, so the mean
    alone is another policy (measured on ``paper_wc1``: the trigger policy, its mean thresholded,
    triggered on 3 % of steps and drifted 9 m away; sampled, 54 % and 9.6 cm). Each row draws from
    its own generator, spawned from its episode's seed as the scripted teams' are
    (``default_rng(seed).spawn(N)``), one uniform per live step, so a seed fixes every decision and
    an episode draws the same in any batch. ``info["margin"]`` is ``abs(u - p)``, how far the draw was
    from flipping the decision."""

    _DRAWS = 256  # uniforms drawn per generator at a time (the same stream as one at a time)

    def __init__(
        self,
        kind: str,
        stored: StoredPolicy,
        layout: ObsLayout,
        dt: float,
        rows: int,
        *,
        n_agents: int,
        base=None,
    ):
        super().__init__(
            BatchController() if base is None else base,
            BatchRule(),
            layout,
            dt,
            rows,
            name=kind,
            n_agents=n_agents,
        )
        self.kind, self.stored = kind, stored
        self.features = Features(kind, layout, dt, rows, base)
        self.trigger_index = TRIGGER_INDEX[kind]
        self.computations = np.zeros(rows, np.int64)
        """Command computations this episode per row: every live step (the network, and
        ``rl_trigger``'s base controller, run whether or not the step triggers); Table 3 counts them."""
        self._rngs = [np.random.default_rng(0) for _ in range(rows)]
        self._u = np.zeros((rows, self._DRAWS))
        self._next = np.full(rows, self._DRAWS)  # the next unused draw of each row (full: refill)

    def reset(self, rows: np.ndarray | None = None, seeds: Sequence[int | None] | None = None) -> None:
        rows = np.ones(self.rows, bool) if rows is None else np.asarray(rows, bool)
        n = self.n_agents
        if seeds is not None:
            episodes = np.flatnonzero(rows.reshape(-1, n).any(axis=1))
            if len(seeds) not in (len(episodes), self.rows // n):
                raise ValueError(f"{self.name}: {len(seeds)} seeds for {len(episodes)} episode(s) to reset")
            by_episode = seeds if len(seeds) == len(episodes) else [seeds[b] for b in episodes]
            for b, seed in zip(episodes, by_episode):
                self._rngs[b * n : (b + 1) * n] = np.random.default_rng(seed).spawn(n)
                self._next[b * n : (b + 1) * n] = self._DRAWS
        self.features.reset(rows)
        self.computations[rows] = 0
        self.command[rows] = 0.0

    def _draws(self, rows: np.ndarray) -> np.ndarray:
        """One uniform per row of ``rows`` (indices) from its own generator's stream."""
        for i in rows[self._next[rows] >= self._DRAWS]:
            self._u[i] = self._rngs[i].random(self._DRAWS)
            self._next[i] = 0
        u = self._u[rows, self._next[rows]]
        self._next[rows] += 1
        return u

    def act(self, obs, live: np.ndarray | None = None) -> np.ndarray:
        """(M, 5) actions for (M, D) observations (a batch of another shape, or a live row's
        non-finite observation, is a ValueError before any state changes)."""
        F, live = self._checked(obs, live)
        x = self.features.features(F)
        k = self.trigger_index
        a_all = np.zeros((self.rows, self.features.policy.action_size))
        p = np.full(self.rows, math.nan)
        u = np.full(self.rows, math.nan)
        idx = np.flatnonzero(live)
        if idx.size:
            mu, sigma = self.stored.distribution(x[idx])
            z = -mu[:, k] / (sigma[:, k] * math.sqrt(2.0))
            p[idx] = [0.5 * math.erfc(v) for v in z]  # Phi(mu / sigma)
            a_all[idx] = np.clip(mu, -1.0, 1.0)
            u[idx] = self._draws(idx)
            a_all[idx, k] = np.where(u[idx] < p[idx], 1.0, -1.0)
            self.computations[idx] += 1
        env = self.features.action(a_all)
        trig = live & (env[:, 4] > 0)
        self.command[live] = env[live, :4]
        cause = np.where(trig, CAUSE_CODES["learned"], -1).astype(np.int8)
        self.info = {"p_trigger": p, "triggered": trig, "cause": cause, "margin": np.abs(u - p)}
        return env


# --------------------------------------------------------------- the stored policy, pickle-free
POLICY_FILES = ("policy.pt", "policy.json", "normaliser.npz")
"""What a trained policy is on disk (``auv-marl train`` writes them; :func:`load_policy` reads
them): the policy network's weights (a torch state dict, read with ``weights_only=True``), its
architecture as JSON (the network is rebuilt from it, never unpickled), and the observation
normaliser's statistics as arrays. Nothing in them is unpickled, so a file planted in a results
directory cannot run code (SB3's ``model.zip`` and a pickled ``VecNormalize`` can: auv-marl
never reads either)."""
POLICY_FORMAT = 1
_ACTIVATIONS = ("Tanh", "ReLU")
_NORMALISER_KEYS = ("obs_mean", "obs_var", "obs_count", "clip_obs", "epsilon", "norm_obs")


ACTING_VERSION = 2
"""How a stored policy acts, part of a learned method's stored results' provenance: 2, its
network evaluated in float64 with one summation order for every row (:func:`_dense`), so an
episode acts the same alone and in any batch (1: torch's float32 network agent by agent)."""


class StoredPolicy:
    """A trained policy network with its observation normaliser, as :func:`load_policy` rebuilds
    it: ``distribution(x)`` is the Gaussian's (mean, std) at the raw (unnormalised) input ``x``,
    the actor's layers evaluated by :func:`_dense` (the torch network, rebuilt from the stored
    weights, is kept as ``network``)."""

    def __init__(self, network, obs_mean, obs_var, clip_obs: float, epsilon: float, norm_obs: bool):
        import torch

        self.network = network
        self.obs_mean, self.obs_var = np.asarray(obs_mean, float), np.asarray(obs_var, float)
        self.clip_obs, self.epsilon, self.norm_obs = float(clip_obs), float(epsilon), bool(norm_obs)
        layers, act = [], None
        for m in [*network.mlp_extractor.policy_net, network.action_net]:
            if isinstance(m, torch.nn.Linear):
                w = m.weight.detach().numpy().astype(np.float64)
                layers.append([np.ascontiguousarray(w.T), m.bias.detach().numpy().astype(np.float64), 0])
            else:  # the activation after the layer before
                act = _ACTIVATIONS.index(type(m).__name__) + 1
                layers[-1][2] = act
        self._layers = [tuple(layer) for layer in layers]
        self._std = np.exp(network.log_std.detach().numpy().astype(np.float64))

    def normalise(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if not self.norm_obs:
            return x
        return np.clip(
            (x - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon), -self.clip_obs, self.clip_obs
        )

    def distribution(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The Gaussian's (mean, std) at ``x``: (k, D) rows, or one (D,) row; each row's numbers
        are the same whatever rows it is evaluated with."""
        x = np.asarray(x, dtype=np.float64)
        one = x.ndim == 1
        h = np.ascontiguousarray(self.normalise(np.atleast_2d(x)))
        for wt, b, act in self._layers:
            h = _dense(h, wt, b, act)
        std = np.broadcast_to(self._std, h.shape).copy()
        return (h[0], std[0]) if one else (h, std)


@kernel
def _dense(x, wt, b, act):
    """act(x W^T + b) for rows x (M, D), ``wt`` = W^T (D, H); act 0: none, 1: tanh, 2: ReLU
    (:data:`_ACTIVATIONS`). Each output sums over D in one order, whatever M is (a BLAS product's
    order depends on the number of rows)."""
    M, D = x.shape
    H = wt.shape[1]
    out = np.empty((M, H))
    for i in range(M):
        for k in range(H):
            out[i, k] = 0.0
        for j in range(D):
            xij = x[i, j]
            for k in range(H):
                out[i, k] += xij * wt[j, k]
        for k in range(H):
            v = out[i, k] + b[k]
            if act == 1:
                v = np.tanh(v)
            elif act == 2:
                v = max(v, 0.0)
            out[i, k] = v
    return out


def _network(observation_size: int, action_size: int, net_arch, log_std_init: float, activation: str):
    import gymnasium
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    return ActorCriticPolicy(
        gymnasium.spaces.Box(-np.inf, np.inf, (observation_size,), np.float32),
        gymnasium.spaces.Box(-1.0, 1.0, (action_size,), np.float32),
        lambda _: 0.0,
        net_arch=net_arch,
        activation_fn=getattr(torch.nn, activation),
        log_std_init=log_std_init,
    )


def save_policy(directory, network, normaliser) -> None:
    """Write :data:`POLICY_FILES` for an SB3 ``ActorCriticPolicy`` (``network``) trained behind a
    ``VecNormalize`` (``normaliser``) into ``directory``, each file atomically."""
    import json
    import os
    from pathlib import Path

    import torch

    d = Path(directory)
    activation = network.activation_fn.__name__
    if activation not in _ACTIVATIONS:
        raise ValueError(f"save_policy: activation {activation}: one of {_ACTIVATIONS} is supported")
    config = {
        "format": POLICY_FORMAT,
        "class": "stable_baselines3 ActorCriticPolicy",
        "observation_size": int(network.observation_space.shape[0]),
        "action_size": int(network.action_space.shape[0]),
        "net_arch": network.net_arch,
        "activation": activation,
        "log_std_init": float(network.log_std_init),
    }
    rms = normaliser.obs_rms
    arrays = {
        "obs_mean": np.asarray(rms.mean, np.float64),
        "obs_var": np.asarray(rms.var, np.float64),
        "obs_count": np.asarray(rms.count, np.float64),
        "clip_obs": np.asarray(normaliser.clip_obs, np.float64),
        "epsilon": np.asarray(normaliser.epsilon, np.float64),
        "norm_obs": np.asarray(bool(normaliser.norm_obs)),
    }

    def atomic(name, write):
        tmp = d / f".{name}.tmp"
        write(tmp)
        os.replace(tmp, d / name)

    atomic("policy.pt", lambda p: torch.save(network.state_dict(), p))
    atomic("policy.json", lambda p: p.write_text(json.dumps(config, indent=1) + "\n"))

    def npz(p):
        with open(p, "wb") as fh:
            np.savez(fh, **arrays)

    atomic("normaliser.npz", npz)


def load_policy(directory) -> StoredPolicy:
    """The policy stored in ``directory`` (:data:`POLICY_FILES`), rebuilt from its JSON config and
    weights without unpickling anything; a missing, damaged or inconsistent file is a ValueError
    naming it."""
    from pathlib import Path

    import torch

    from auv_marl.validation import integer, json_load, number

    d = Path(directory)
    for name in POLICY_FILES:
        if not (d / name).is_file():
            raise ValueError(f"{d}: no {name} (a trained policy is {', '.join(POLICY_FILES)})")
    where = d / "policy.json"
    cfg = json_load(where)
    if not isinstance(cfg, dict) or cfg.get("format") != POLICY_FORMAT:
        raise ValueError(f"{where}: not a policy config of format {POLICY_FORMAT}")
    try:
        n_obs = integer("observation_size", cfg.get("observation_size"), 1, 1 << 20)
        n_act = integer("action_size", cfg.get("action_size"), 1, 64)
        log_std = number("log_std_init", cfg.get("log_std_init"), -20.0, high=20.0)
        arch = cfg.get("net_arch")
        nets = [arch] if isinstance(arch, list) else list(arch.values()) if isinstance(arch, dict) else None
        if nets is None or (isinstance(arch, dict) and set(arch) != {"pi", "vf"}):
            raise ValueError(
                f"net_arch must be a list of layer sizes or {{pi: [...], vf: [...]}}, got {arch!r}"
            )
        for net in nets:
            if not isinstance(net, list):
                raise ValueError(f"net_arch must hold lists of layer sizes, got {arch!r}")
            for w in net:
                integer("net_arch's layer size", w, 1, 1 << 16)
        if cfg.get("activation") not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {cfg.get('activation')!r}")
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    network = _network(n_obs, n_act, arch, log_std, cfg["activation"])
    try:  # weights only: a planted pickle is refused here without running
        state = torch.load(d / "policy.pt", map_location="cpu", weights_only=True)
        if not isinstance(state, dict):
            raise TypeError(f"a {type(state).__name__}, not a state dict")
        network.load_state_dict(state, strict=True)
    except Exception as e:
        raise ValueError(f"{d / 'policy.pt'}: not the weights of {where}'s network ({e})") from None
    network.set_training_mode(False)
    try:
        with np.load(d / "normaliser.npz", allow_pickle=False) as z:
            got = {k: np.asarray(z[k]) for k in _NORMALISER_KEYS}
        if got["obs_mean"].shape != (n_obs,) or got["obs_var"].shape != (n_obs,):
            raise ValueError(f"statistics of size {n_obs} expected")
        if not all(np.all(np.isfinite(got[k])) for k in ("obs_mean", "obs_var", "clip_obs", "epsilon")):
            raise ValueError("non-finite statistics")
    except Exception as e:
        raise ValueError(f"{d / 'normaliser.npz'}: not the normaliser's arrays ({e})") from None
    clip, eps, on = float(got["clip_obs"]), float(got["epsilon"]), bool(got["norm_obs"])
    return StoredPolicy(network, got["obs_mean"], got["obs_var"], clip, eps, on)


def signature(layout: ObsLayout, kind: str) -> dict:
    """What a trained policy is matched against: the observation layout's signature (its version,
    with the action mode, the agent count and the slot sizes), the method, and the spaces' sizes."""
    return {
        "method": kind,
        "layout": dict(layout.signature),
        "observation_size": int(layout.size) + extra_size(kind),
        "action_size": learned_policy(kind).action_size,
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
