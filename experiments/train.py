"""Training the learned methods (``auv-marl train``): stable-baselines3 PPO over the vector env,
on draws of the ``train`` distribution, on the env's own reward (trigger cost included).

- The env: :class:`~auv_marl.vector.FormationVecEnv` (``n_episodes`` episodes x N agents, one shared
  policy), wrapped by :class:`LearnedVecEnv` (each sub-env's
  :class:`~auv_marl.policies.rl.AgentFeatures`: the method's extra inputs and action mapping) and
  by SB3's ``VecNormalize`` (observation and reward normalisation, saved with the model).
- Seeded: the same seed and command give the same weights (torch on one thread).
- Checkpoints (:func:`save_checkpoint`) at rollout boundaries, every ``checkpoint_s`` seconds and
  at the end: the model (policy and optimiser), the normaliser, the whole wrapped vector env (its
  episodes, random streams and every agent's features and base controller), PPO's own counters and
  last observation, and the torch, numpy and Python random states. ``resume=True`` continues from
  the last one, bit for bit as the uninterrupted run would have gone on.
- Logs: CSV (and TensorBoard when installed) in ``DIR/logs``.
"""

from __future__ import annotations

import json
import os
import pickle
import random
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

__all__ = [
    "LearnedVecEnv",
    "make_env",
    "make_model",
    "train",
    "evaluate",
    "ship",
    "SHIPPED",
    "save_checkpoint",
    "load_checkpoint",
    "HYPER",
    "KIND_HYPER",
    "EVALUATION",
]

#: PPO's settings (SB3's defaults but for the rollout size, sized to the vector env)
HYPER = {
    "n_episodes": 8,
    "n_steps": 256,
    "batch_size": 1024,
    "n_epochs": 5,
    "gamma": 0.99,
    "learning_rate": 3e-4,
    "net_arch": [128, 128],
}
KIND_HYPER = {"rl_trigger": {"log_std_init": -1.5}, "rl_ppo": {"log_std_init": -1.0}}
"""Each method's initial action spread (log of the Gaussian's std; SB3's default is 0, std 1).
Measured: at std ~1 the trigger policy learned to trigger at random (58 % of steps, 9.6 cm on
paper_wc1 when sampled) with a mean just below the threshold, so the deterministic policy that is
evaluated almost never triggered (3.1 %, 9.4 m). A small spread keeps what is trained close to
what is evaluated."""
CHECKPOINT = "checkpoint.pkl"


def _one_thread():
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch

    torch.set_num_threads(1)


class LearnedVecEnv(VecEnvWrapper):
    """The vector env as the learned method sees it: every sub-env's observation with the method's
    extra inputs, its action mapped to the env's (see :mod:`auv_marl.policies.rl`)."""

    def __init__(self, venv, kind: str):
        import gymnasium

        from auv_marl.policies.rl import AgentFeatures, extra_size, make_base_controller

        sc = venv.core.scenarios[0]
        layout = venv.layout
        self.kind = kind
        self.feats = [
            AgentFeatures(
                kind, layout, sc.dt, make_base_controller(sc, layout) if kind == "rl_trigger" else None
            )
            for _ in range(venv.num_envs)
        ]
        size = venv.observation_space.shape[0] + extra_size(kind)
        obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        act_space = (
            venv.action_space if kind == "rl_ppo" else gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        )
        super().__init__(venv, observation_space=obs_space, action_space=act_space)
        self.seconds = {"env": 0.0, "features": 0.0}
        """Wall time spent in the vector env's steps and in the method's features (its base
        controller included): the env's share of PPO's throughput."""

    def _clock(self, key: str, t0: float) -> None:
        if not hasattr(self, "seconds"):  # a checkpoint from before the clock
            self.seconds = {"env": 0.0, "features": 0.0}
        self.seconds[key] += time.perf_counter() - t0

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("class_attributes", None)  # VecEnvWrapper's member table: not picklable, rebuilt
        return state

    def __setstate__(self, state):
        import inspect

        self.__dict__.update(state)
        self.class_attributes = dict(inspect.getmembers(self.__class__))

    def reset(self):
        obs = self.venv.reset()
        for f in self.feats:
            f.reset(None)
        return np.stack([f.features(o) for f, o in zip(self.feats, obs)])

    def step_async(self, actions):
        t0 = time.perf_counter()
        acts = np.asarray(actions)
        env_actions = np.stack([f.action(a) for f, a in zip(self.feats, acts)])
        self._clock("features", t0)
        self.venv.step_async(env_actions)

    def step_wait(self):
        t0 = time.perf_counter()
        obs, rews, dones, infos = self.venv.step_wait()
        self._clock("env", t0)
        t0 = time.perf_counter()
        out = []
        for j, (f, o) in enumerate(zip(self.feats, obs)):
            if dones[j]:
                infos[j]["terminal_observation"] = f.peek(infos[j]["terminal_observation"])
                f.reset(None)
            out.append(f.features(o))
        self._clock("features", t0)
        return np.stack(out), rews, dones, infos


def make_env(
    kind: str,
    seed: int,
    n_episodes: int = HYPER["n_episodes"],
    distribution: str = "train",
    trigger_price: float | None = None,
):
    """The normalised, wrapped vector env of ``kind`` on draws of ``distribution`` (its reward's
    trigger price replaced by ``trigger_price`` when given)."""
    import dataclasses

    from stable_baselines3.common.vec_env import VecNormalize

    from auv_marl.distributions import load_distribution
    from auv_marl.vector import FormationVecEnv

    dist = load_distribution(distribution)
    if trigger_price is not None:
        dist = dataclasses.replace(dist, trigger_price=float(trigger_price))
    base = FormationVecEnv(distribution=dist, n_episodes=n_episodes, seed=seed)
    return VecNormalize(LearnedVecEnv(base, kind), norm_obs=True, norm_reward=True, gamma=HYPER["gamma"])


def make_model(env, seed: int, log_dir: Path | None = None, hyper: dict | None = None):
    from stable_baselines3 import PPO

    h = {**HYPER, **(hyper or {})}
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=h["n_steps"],
        batch_size=h["batch_size"],
        n_epochs=h["n_epochs"],
        gamma=h["gamma"],
        learning_rate=h["learning_rate"],
        policy_kwargs={"net_arch": list(h["net_arch"]), "log_std_init": float(h.get("log_std_init", 0.0))},
        seed=seed,
        verbose=0,
        device="cpu",
    )
    if log_dir is not None:
        from stable_baselines3.common.logger import configure

        formats = ["csv"]
        try:
            import tensorboard  # noqa: F401

            formats.append("tensorboard")
        except ImportError:
            pass
        model.set_logger(configure(str(log_dir), formats))
    return model


_PPO_STATE = ("num_timesteps", "_n_updates", "_last_obs", "_last_episode_starts", "_episode_num")


def save_checkpoint(model, path: Path, meta: dict) -> None:
    """Everything a resumed run needs, written atomically (temporary file, then rename)."""
    import torch

    env = model.get_env()
    state = {
        "meta": meta,
        "parameters": model.get_parameters(),
        "ppo": {k: getattr(model, k) for k in _PPO_STATE},
        "ep_info_buffer": list(model.ep_info_buffer or []),
        "ep_success_buffer": list(model.ep_success_buffer or []),
        "normaliser": pickle.dumps(env),  # VecNormalize pickles without its venv and returns
        "returns": np.array(env.returns, copy=True),  # the discounted returns its reward scaling tracks
        "venv": pickle.dumps(env.venv),
        "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
    }
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(state, fh)
    os.replace(tmp, path)


def load_checkpoint(path: Path, log_dir: Path | None = None):
    """(model, meta) from a checkpoint: the run continues where it was saved."""
    from collections import deque

    import torch

    with open(path, "rb") as fh:
        state = pickle.load(fh)
    venv = pickle.loads(state["venv"])
    env = pickle.loads(state["normaliser"])
    env.set_venv(venv)
    env.returns = state["returns"]
    meta = state["meta"]
    model = make_model(env, meta["seed"], log_dir, meta.get("hyper"))
    model.set_parameters(state["parameters"], exact_match=True)
    for k, v in state["ppo"].items():
        setattr(model, k, v)
    model.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=100)
    model.ep_success_buffer = deque(state["ep_success_buffer"], maxlen=100)
    torch.set_rng_state(state["rng"]["torch"])
    np.random.set_state(state["rng"]["numpy"])
    random.setstate(state["rng"]["python"])
    return model, meta


def _callback(path: Path, meta_of, every_s: float, progress):
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpoints(BaseCallback):
        """Saves at rollout boundaries (the start of a rollout: the last update done, nothing of the
        next rollout collected), at most every ``every_s`` seconds."""

        def __init__(self):
            super().__init__()
            self.last = time.monotonic()

        def _on_rollout_start(self) -> None:
            if time.monotonic() - self.last >= every_s:
                save_checkpoint(self.model, path, meta_of(self.model))
                self.last = time.monotonic()

        def _on_step(self) -> bool:
            if progress is not None:
                progress(self.model.num_timesteps)
            return True

    return Checkpoints()


def train(
    kind: str,
    timesteps: int,
    seed: int,
    out_dir,
    resume: bool = False,
    checkpoint_s: float = 180.0,
    progress=None,
    hyper: dict | None = None,
    trigger_price: float | None = None,
) -> dict:
    """Train (or resume) ``kind`` for ``timesteps`` agent-steps in all, at the ``train``
    distribution's trigger price or at ``trigger_price``; returns the run's summary (also written
    to ``DIR/run.json``); the model and its normaliser go to ``DIR/model.zip`` and
    ``DIR/normaliser.pkl``."""
    from auv_marl.policies.rl import RL_METHODS

    if kind not in RL_METHODS:
        raise ValueError(f"unknown learned method {kind!r}; valid: {', '.join(RL_METHODS)}")
    if isinstance(timesteps, bool) or int(timesteps) != timesteps or timesteps < 1:
        raise ValueError(f"timesteps: a positive integer, got {timesteps!r}")
    if trigger_price is not None:
        trigger_price = float(trigger_price)
        if not (np.isfinite(trigger_price) and trigger_price >= 0):
            raise ValueError(f"trigger_price: a finite number >= 0, got {trigger_price!r}")
    out = Path(out_dir)
    try:  # an unwritable directory fails here, before any training
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"output directory {out}: cannot write there ({e.strerror or e})") from e
    _one_thread()
    h = {**HYPER, **KIND_HYPER[kind], **(hyper or {})}
    ckpt = out / CHECKPOINT
    t0 = time.perf_counter()
    if resume and ckpt.exists():
        model, meta = load_checkpoint(ckpt, out / "logs")
        got = (meta["kind"], meta["seed"], meta["timesteps"], meta.get("trigger_price"))
        if got != (kind, seed, int(timesteps), trigger_price):
            raise ValueError(
                f"--resume: the checkpoint in {out} is of {meta['kind']}, seed {meta['seed']}, "
                f"{meta['timesteps']} timesteps, trigger price {meta.get('trigger_price')}; this command "
                f"asks for {kind}, seed {seed}, {timesteps}, trigger price {trigger_price}"
            )
    else:
        env = make_env(kind, seed, h["n_episodes"], trigger_price=trigger_price)
        model = make_model(env, seed, out / "logs", h)
        meta = {
            "kind": kind,
            "seed": seed,
            "timesteps": int(timesteps),
            "trigger_price": trigger_price,
            "hyper": h,
            "wall_s": 0.0,
        }
    done_before = int(model.num_timesteps)
    wall_before = float(meta.get("wall_s", 0.0))

    def meta_of(m):
        return {**meta, "wall_s": wall_before + time.perf_counter() - t0, "done": int(m.num_timesteps)}

    cb = _callback(ckpt, meta_of, checkpoint_s, progress)
    remaining = int(timesteps) - done_before
    model.get_env().venv.seconds = {"env": 0.0, "features": 0.0}  # this session's clock
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=done_before == 0)
    save_checkpoint(model, ckpt, meta_of(model))
    model.save(out / "model.zip")
    with open(out / "normaliser.pkl", "wb") as fh:
        pickle.dump(model.get_env(), fh)
    from auv_marl.policies.rl import signature

    venv = model.get_env().venv.venv  # the FormationVecEnv under the features and the normaliser
    flag = "" if trigger_price is None else f" --trigger-price {trigger_price:g}"
    wall = max(time.perf_counter() - t0, 1e-9)
    clock = getattr(model.get_env().venv, "seconds", {"env": 0.0, "features": 0.0})
    summary = {
        **meta_of(model),
        "agent_steps_per_s": (model.num_timesteps - done_before) / wall,
        # shares of this session's wall time (a resumed run's clock restarts with it)
        "env_share": clock["env"] / wall,
        "features_share": clock["features"] / wall,
        "signature": signature(venv.layout, kind),
        "trained_price": float(venv.core.scenarios[0].reward.trigger),
        "command": f"auv-marl train -m {kind}{flag} --timesteps {int(timesteps)} --seed {seed} -o {out}",
    }
    (out / "run.json").write_text(json.dumps(summary, indent=1, default=str))
    summary["evaluation"] = evaluate(out)
    (out / "run.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


SHIPPED = ("model.zip", "normaliser.pkl", "run.json", "logs/progress.csv")
"""What a shipped policy consists of (a few hundred kB; the checkpoint with the whole env stays in
the training directory)."""


def ship(out_dir) -> Path:
    """Copy a finished training run's policy into ``policies/trained/<method>/`` (or, trained at
    another trigger price P, ``<method>@triggerP/``), where the registry finds it; returns that
    folder."""
    import shutil

    from auv_marl.policies.registry import trained_dir

    src = Path(out_dir)
    run = json.loads((src / "run.json").read_text())
    if int(run.get("done", 0)) < int(run["timesteps"]) or "evaluation" not in run:
        raise ValueError(
            f"{src}: the run is not finished ({run.get('done')} of {run['timesteps']} agent-steps)"
        )
    # the record a shipped policy reproduces is scored by the code that ships it (the policy's
    # acting may have changed since its training run recorded one); scored before anything is
    # copied, so a policy that does not load leaves the shipped folder as it was
    fresh = evaluate(src)
    dst = trained_dir(run["kind"], run.get("trigger_price"))
    dst.mkdir(parents=True, exist_ok=True)
    for name in SHIPPED:
        shutil.copyfile(src / name, dst / Path(name).name)
    if fresh != run["evaluation"]:
        run = {**run, "evaluation_when_trained": run["evaluation"], "evaluation": fresh}
        (dst / "run.json").write_text(json.dumps(run, indent=1, default=str))
    return dst


EVALUATION = {"scenario": "paper_wc1", "seed": 0, "duration": 20.0}
"""The short fixed evaluation every trained policy reports (and a shipped one reproduces)."""


def evaluate(
    directory,
    scenario: str = EVALUATION["scenario"],
    seed: int = EVALUATION["seed"],
    duration: float = EVALUATION["duration"],
) -> dict:
    """The stored policy on ``scenario`` (``duration`` s, ``seed``), with the scripted methods'
    metrics: steady-state and transient errors, trigger rate, collisions, env return."""
    from auv_marl.experiments.runner import episode_metrics, rollout
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.rl import load_team
    from auv_marl.scenarios import load_scenario

    sc = load_scenario(scenario).replace(duration=duration)
    env = FormationEnv(sc)
    traj = rollout(env, load_team(directory, sc, env.layout), seed)
    m = episode_metrics(traj, sc)
    return {
        "scenario": scenario,
        "seed": seed,
        "duration": duration,
        "steady_rms_z1_norm": float(np.mean(m["steady_rms_z1_norm"])),
        "steady_rms_heading": float(np.mean(m["steady_rms_heading"])),
        "trigger_fraction": float(np.mean(m["trigger_fraction"])),
        "collision_steps": int(np.sum(m["collision_steps"])),
        "return": float(np.mean(m["return"])),
    }
