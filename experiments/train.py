"""Training the learned methods (``auv-marl train``): stable-baselines3 PPO over the vector env,
on draws of the ``train`` distribution, on the env's own reward (trigger cost included).

- The env: :class:`~auv_marl.vector.FormationVecEnv` (``n_episodes`` episodes x N agents, one shared
  policy), wrapped by :class:`LearnedVecEnv` (each sub-env's
  :class:`~auv_marl.policies.rl.Features`, all sub-envs at once: the method's extra inputs and
  action mapping) and
  by SB3's ``VecNormalize`` (observation and reward normalisation, saved with the model).
- Seeded: the same seed and command give the same weights (torch on one thread).
- Checkpoints (:func:`save_checkpoint`, one zip file written atomically) at rollout boundaries,
  every ``checkpoint_s`` seconds and at the end, none of it unpickled when read: the policy's and
  optimiser's weights (a torch state dict, read back with ``weights_only=True``), PPO's counters,
  last observation and the logger's pending values (JSON and npz), the torch, numpy and Python
  random states (arrays and JSON), and the wrapped vector env's state with its normaliser's (its
  episodes and their drawn scenarios, random streams, every agent's features and base controller:
  :func:`auv_marl.state.capture`, arrays by path in the npz, the rest JSON). ``resume=True``
  rebuilds the env from the run's settings as a new run builds it, restores that state into it
  (:func:`auv_marl.state.restore`: a checkpoint of another configuration or version is refused,
  naming where it differs) and continues from the last checkpoint, bit for bit as the
  uninterrupted run would have gone on, its CSV log kept up to the checkpoint. An earlier
  version's checkpoint (format 1, its env pickled in ``env.pkl``; or ``checkpoint.pkl``) is
  refused unread: that run starts again.
- Output (:data:`~auv_marl.policies.rl.POLICY_FILES`): the policy's weights, its architecture as
  JSON and the normaliser's statistics as arrays, none unpickled when loaded; ``model.zip`` too,
  SB3's own format for a user's ``PPO.load`` (which unpickles: auv-marl never reads it).
- Logs: CSV (and TensorBoard when installed) in ``DIR/logs``.
- Shipping (:func:`ship`) into ``policies/trained/`` is a developer's step in a source checkout;
  it refuses an installed copy of the package. :func:`evaluate` scores any trained folder.
"""

from __future__ import annotations

import io
import json
import os
import random
import time
import zipfile
from pathlib import Path

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from auv_marl.policies.specs import SPECS, learned_methods
from auv_marl.price import TriggerPrice
from auv_marl.threads import pin_threads
from auv_marl.validation import integer

from .errors import CheckpointError
from .runner import dumps

__all__ = [
    "LearnedVecEnv",
    "make_env",
    "make_model",
    "train",
    "evaluate",
    "record_evaluation",
    "ship",
    "SHIPPED",
    "save_checkpoint",
    "load_checkpoint",
    "build_env",
    "env_state",
    "restore_env_state",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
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
KIND_HYPER = {name: dict(SPECS[name].policy.hyper) for name in learned_methods()}
"""Each learned method's own settings over :data:`HYPER`: its spec's ``policy.hyper``
(:mod:`auv_marl.policies.specs`, where the initial action spreads are explained)."""
CHECKPOINT = "checkpoint.zip"
OLD_CHECKPOINT = "checkpoint.pkl"
"""The pickled checkpoint of earlier versions: refused (unpickling it could run code)."""


def _one_thread():
    pin_threads(torch=True)


class LearnedVecEnv(VecEnvWrapper):
    """The vector env as the learned method sees it: every sub-env's observation with the method's
    extra inputs, its action mapped to the env's (see :mod:`auv_marl.policies.rl`)."""

    def __init__(self, venv, kind: str):
        import gymnasium

        from auv_marl.policies.registry import make_base_controller
        from auv_marl.policies.rl import Features, extra_size

        sc = venv.scenario
        layout = venv.layout
        self.kind = kind
        rows = venv.num_envs  # sub-env j = episode b, agent i: row b N + i, as the batched stack's
        base_method = SPECS[kind].policy.base
        base = None if base_method is None else make_base_controller(sc, layout, rows, base_method)
        self.feats = Features(kind, layout, sc.dt, rows, base)
        size = venv.observation_space.shape[0] + extra_size(kind)
        obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        act_space = (
            venv.action_space
            if base_method is None
            else gymnasium.spaces.Box(-1.0, 1.0, (SPECS[kind].policy.action_size,), np.float32)
        )
        super().__init__(venv, observation_space=obs_space, action_space=act_space)
        self.seconds = {"env": 0.0, "features": 0.0}
        """Wall time spent in the vector env's steps and in the method's features (its base
        controller included): the env's share of PPO's throughput."""

    def _clock(self, key: str, t0: float) -> None:
        self.seconds[key] += time.perf_counter() - t0

    def reset(self):
        obs = self.venv.reset()
        self.feats.reset(np.ones(self.num_envs, bool))
        return self.feats.features(obs)

    def step_async(self, actions):
        t0 = time.perf_counter()
        env_actions = self.feats.action(np.asarray(actions))
        self._clock("features", t0)
        self.venv.step_async(env_actions)

    def step_wait(self):
        t0 = time.perf_counter()
        obs, rews, dones, infos = self.venv.step_wait()
        self._clock("env", t0)
        t0 = time.perf_counter()
        done = np.asarray(dones, bool)
        if done.any():
            rows = np.flatnonzero(done)
            terminal = np.stack([infos[j]["terminal_observation"] for j in rows])
            for j, o in zip(rows, self.feats.peek(rows, terminal)):
                infos[j]["terminal_observation"] = o
            self.feats.reset(done)
        out = self.feats.features(obs)
        self._clock("features", t0)
        return out, rews, dones, infos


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


def make_model(
    env, seed: int, log_dir: Path | None = None, hyper: dict | None = None, csv_rows: int | None = None
):
    """PPO on ``env`` with :data:`HYPER` (over ``hyper``), logging to ``log_dir``: a new CSV log, or
    with ``csv_rows`` (a resumed run) the existing one kept up to that many data rows."""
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
        from stable_baselines3.common.logger import Logger, make_output_format

        Path(log_dir).mkdir(parents=True, exist_ok=True)
        formats = [_csv_log(Path(log_dir) / "progress.csv", csv_rows)]
        try:
            import tensorboard  # noqa: F401

            formats.append(make_output_format("tensorboard", str(log_dir)))
        except ImportError:
            pass
        model.set_logger(Logger(str(log_dir), formats))
    return model


def _csv_log(path: Path, keep_rows: int | None):
    """SB3's CSV writer on ``path``: a new file, or (resuming) the existing one cut to its header
    and first ``keep_rows`` data rows (those written up to the checkpoint; later ones the resumed
    run writes again) and continued with the same columns."""
    from stable_baselines3.common.logger import CSVOutputFormat

    if keep_rows is None or not path.is_file():
        return CSVOutputFormat(str(path))
    lines = path.read_text().splitlines(keepends=True)
    fmt = CSVOutputFormat.__new__(CSVOutputFormat)
    fmt.separator, fmt.quotechar = ",", '"'
    fmt.keys = lines[0].rstrip("\n").split(",") if lines else []
    fmt.file = open(path, "w+")
    fmt.file.writelines(lines[: 1 + keep_rows])
    fmt.file.flush()
    return fmt


_PPO_STATE = ("num_timesteps", "_n_updates", "_episode_num")
_PPO_ARRAYS = ("_last_obs", "_last_episode_starts")
CHECKPOINT_FORMAT = 2
"""The checkpoint's format: 2, the env's state as arrays and JSON (:mod:`auv_marl.state`). Format 1
(an earlier version's, with the env pickled in ``env.pkl``) is refused: its run starts again."""
_ENV_SKIP = ("class_attributes",)
"""Attributes of the env's objects not in a checkpoint: SB3's wrappers' table of their class's
members (code, rebuilt by the wrapper)."""
_ENV_BUFFERS = ("env.old_reward",)
"""The env's arrays whose shape is state: SB3's normaliser holds its last rewards in an empty array
until its first step (a checkpoint at 0 steps has it so, the rebuilt env has stepped)."""


def build_env(meta: dict, running: bool = False):
    """The training env of a run (``meta``: its ``kind``, ``seed``, ``hyper["n_episodes"]`` and
    ``trigger_price``), as a new run builds it; ``running``: then reset and stepped once (no
    trigger, zero commands), so that every buffer exists as in a running env (SB3's normaliser
    allocates its last rewards at its first step), as a resumed run rebuilds it before restoring
    its state into it (:func:`restore_env_state`)."""
    env = make_env(
        meta["kind"], meta["seed"], meta["hyper"]["n_episodes"], trigger_price=meta.get("trigger_price")
    )
    if running:
        env.reset()
        env.step(np.zeros((env.num_envs, *env.action_space.shape), env.action_space.dtype))
    return env


def env_state(env) -> tuple[dict, dict]:
    """The training env's state, ``(arrays, tree)``: the normaliser, the method's features and base
    controller, the vector env's episodes, drawn scenarios and random streams
    (:func:`auv_marl.state.capture`, arrays named by their path from ``env``)."""
    from auv_marl.state import capture

    return capture(env, skip=_ENV_SKIP, root="env")


def restore_env_state(env, arrays: dict, tree: dict) -> None:
    """Restore :func:`env_state`'s ``(arrays, tree)`` into ``env``, built by :func:`build_env`
    (``running``) from the same run's settings; an :class:`~auv_marl.state.StateError` names the
    first path where they do not fit (:func:`auv_marl.state.restore`)."""
    from auv_marl.state import restore

    restore(env, arrays, tree, skip=_ENV_SKIP, buffers=_ENV_BUFFERS)


def _typed(value):
    """A logger value as JSON: its type kept, so the CSV row it becomes is written the same."""
    if isinstance(value, np.generic):
        return [type(value).__name__, value.item()]
    if isinstance(value, (bool, int, float, str)) or value is None:
        return [type(value).__name__, value]
    raise TypeError(f"a logger value of type {type(value).__name__}")


_TYPES = {"bool": bool, "int": int, "float": float, "str": str, "NoneType": lambda v: None}


def _untyped(pair):
    kind, value = pair
    if kind in _TYPES:
        return _TYPES[kind](value)
    if kind in ("float64", "float32", "int64", "int32", "bool_"):
        return getattr(np, kind)(value)
    raise CheckpointError(f"a logger value of unknown type {kind!r}")


def _log_rows(model) -> int:
    """Data rows of the CSV log written so far (the checkpoint keeps the log up to them)."""
    from stable_baselines3.common.logger import CSVOutputFormat

    for fmt in model.logger.output_formats:
        if isinstance(fmt, CSVOutputFormat):
            fmt.file.flush()
            with open(fmt.file.name) as fh:
                return max(0, sum(1 for _ in fh) - 1)
    return 0


def save_checkpoint(model, path: Path, meta: dict) -> None:
    """Everything a resumed run needs, in one zip written atomically (temporary file, then
    rename): see the module docstring."""
    import torch

    env = model.get_env()
    logger = model.logger
    legacy = np.random.get_state()
    env_arrays, env_tree = env_state(env)
    state = {
        "format": CHECKPOINT_FORMAT,
        "meta": meta,
        "ppo": {k: int(getattr(model, k)) for k in _PPO_STATE},
        "ep_info_buffer": [{k: _typed(v) for k, v in e.items()} for e in (model.ep_info_buffer or [])],
        "ep_success_buffer": [_typed(v) for v in (model.ep_success_buffer or [])],
        "logger": {
            "values": {k: _typed(v) for k, v in logger.name_to_value.items()},
            "counts": dict(logger.name_to_count),
            "excluded": {k: list(v) for k, v in logger.name_to_excluded.items()},
            "csv_rows": _log_rows(model),
        },
        "rng": {
            "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
            "numpy": {
                "pos": int(legacy[2]),
                "has_gauss": int(legacy[3]),
                "cached_gaussian": float(legacy[4]),
            },
        },
        "env": env_tree,
    }
    arrays = {
        **{k: np.asarray(getattr(model, k)) for k in _PPO_ARRAYS},
        "numpy_key": np.asarray(legacy[1]),
        "torch_rng": torch.get_rng_state().numpy(),
    }
    clash = set(arrays) & set(env_arrays)
    assert not clash, clash  # the env's are named by their path, from "env."
    params = io.BytesIO()
    torch.save(model.get_parameters(), params)
    npz = io.BytesIO()
    np.savez_compressed(npz, **arrays, **env_arrays)  # mostly zeros and repeats: a third of the size
    from .faults import fault_point

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
        z.writestr("state.json", json.dumps(state, allow_nan=False), zipfile.ZIP_DEFLATED)
        z.writestr("parameters.pt", params.getvalue())
        fault_point("train_ckpt")
        z.writestr("arrays.npz", npz.getvalue())
    os.replace(tmp, path)


def _earlier(path: Path) -> CheckpointError:
    return CheckpointError(
        f"{path}: a checkpoint of an earlier auv-marl (format 1, its env pickled), which this version "
        "never loads; delete it and start the run again (without --resume)"
    )


def _read_checkpoint(path: Path) -> tuple[dict, dict, dict]:
    """(state, arrays, parameters) from a checkpoint, or a :class:`CheckpointError` saying what is
    wrong with it; nothing in it is unpickled (the weights are read ``weights_only``, the arrays
    without ``allow_pickle``)."""
    import torch

    from auv_marl.validation import json_loads

    try:
        with zipfile.ZipFile(path) as z:
            if "env.pkl" in z.namelist():
                raise _earlier(path)
            state = json_loads(z.read("state.json"), f"{path}: state.json")
            if isinstance(state, dict) and state.get("format") == 1:
                raise _earlier(path)
            if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
                raise CheckpointError(f"{path}: not a training checkpoint of format {CHECKPOINT_FORMAT}")
            with np.load(io.BytesIO(z.read("arrays.npz")), allow_pickle=False) as a:
                arrays = {k: a[k] for k in a.files}
            params = torch.load(io.BytesIO(z.read("parameters.pt")), map_location="cpu", weights_only=True)
    except CheckpointError:
        raise
    except Exception as e:  # truncated, not a zip, a member missing or damaged, a weights file refused
        raise CheckpointError(
            f"{path}: damaged or not a training checkpoint ({type(e).__name__}: {_line(e)}); delete it "
            "to start the run again"
        ) from None
    return state, arrays, params


def _line(e: Exception, limit: int = 300) -> str:
    """An exception's message on one line (torch's run over several), cut to ``limit``."""
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_checkpoint(path: Path, log_dir: Path | None = None):
    """(model, meta) from a checkpoint: the run continues where it was saved (its CSV log kept up
    to the checkpoint's rows). The env is built afresh from the run's settings (as a new run
    builds it) and its state restored into it (:func:`auv_marl.state.restore`): a checkpoint of
    another configuration or version is a :class:`CheckpointError` naming where it differs."""
    from collections import deque

    import torch

    from auv_marl.state import StateError

    path = Path(path)
    state, arrays, params = _read_checkpoint(path)
    try:
        meta = state["meta"]
        lg = state["logger"]
        env = build_env(meta, running=True)
        model = make_model(env, meta["seed"], log_dir, meta.get("hyper"), csv_rows=lg["csv_rows"])
        # after the model (which seeds the env and its spaces): every bit as it was saved
        restore_env_state(env, {k: v for k, v in arrays.items() if k.startswith("env.")}, state["env"])
        model.set_parameters(params, exact_match=True)
        for k, v in state["ppo"].items():
            if k not in _PPO_STATE:
                raise CheckpointError(f"{path}: an unknown PPO counter {k!r}")
            setattr(model, k, int(v))
        for k in _PPO_ARRAYS:
            setattr(model, k, arrays[k])
        model.ep_info_buffer = deque(
            ({k: _untyped(v) for k, v in e.items()} for e in state["ep_info_buffer"]), maxlen=100
        )
        model.ep_success_buffer = deque((_untyped(v) for v in state["ep_success_buffer"]), maxlen=100)
        model.logger.name_to_value.update({k: _untyped(v) for k, v in lg["values"].items()})
        model.logger.name_to_count.update(lg["counts"])
        model.logger.name_to_excluded.update({k: tuple(v) for k, v in lg["excluded"].items()})
        torch.set_rng_state(torch.from_numpy(np.array(arrays["torch_rng"], dtype=np.uint8)))
        r = state["rng"]["numpy"]
        np.random.set_state(("MT19937", arrays["numpy_key"], r["pos"], r["has_gauss"], r["cached_gaussian"]))
        version, internal, gauss = state["rng"]["python"]
        random.setstate((version, tuple(internal), gauss))
    except CheckpointError:
        raise
    except StateError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except (KeyError, TypeError, ValueError, IndexError) as e:  # a member not as this version writes it
        raise CheckpointError(
            f"{path}: not a checkpoint this version can resume ({type(e).__name__}: {_line(e)}); delete "
            "it to start the run again"
        ) from None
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
            from .faults import fault_point

            if time.monotonic() - self.last >= every_s:
                save_checkpoint(self.model, path, meta_of(self.model))
                self.last = time.monotonic()
            fault_point("train_rollout")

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
    trigger_price: float | str | None = None,
) -> dict:
    """Train (or resume) ``kind`` for ``timesteps`` agent-steps in all, at the ``train``
    distribution's trigger price or at ``trigger_price`` (a :class:`~auv_marl.price.TriggerPrice`
    or its text); returns the run's summary (also written
    to ``DIR/run.json``); the policy goes to ``DIR`` (:data:`~auv_marl.policies.rl.POLICY_FILES`,
    and SB3's ``model.zip``)."""
    from auv_marl.policies.rl import RL_METHODS

    if kind not in RL_METHODS:
        raise ValueError(f"unknown learned method {kind!r}; valid: {', '.join(RL_METHODS)}")
    timesteps = integer("timesteps", timesteps, 1)
    price = TriggerPrice.optional(trigger_price)
    trigger_price = None if price is None else float(price)  # as the checkpoint and run.json hold it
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
    if resume and not ckpt.exists() and (out / OLD_CHECKPOINT).exists():
        raise CheckpointError(
            f"{out / OLD_CHECKPOINT}: a pickled checkpoint of an earlier auv-marl, which this version "
            "never loads (unpickling a file can run code); start the run again without --resume "
            "in a new directory"
        )
    resumed = resume and ckpt.exists()
    if resumed:
        model, meta = load_checkpoint(ckpt, out / "logs")
        got = (meta["kind"], meta["seed"], meta["timesteps"], meta.get("trigger_price"))
        if got != (kind, seed, int(timesteps), trigger_price):
            raise ValueError(
                f"--resume: the checkpoint in {out} is of {meta['kind']}, seed {meta['seed']}, "
                f"{meta['timesteps']} timesteps, trigger price {meta.get('trigger_price')}; this command "
                f"asks for {kind}, seed {seed}, {timesteps}, trigger price {trigger_price}"
            )
    else:
        meta = {
            "kind": kind,
            "seed": seed,
            "timesteps": int(timesteps),
            "trigger_price": trigger_price,
            "hyper": h,
            "wall_s": 0.0,
        }
        model = make_model(build_env(meta), seed, out / "logs", h)
    done_before = int(model.num_timesteps)
    wall_before = float(meta.get("wall_s", 0.0))

    def meta_of(m):
        return {**meta, "wall_s": wall_before + time.perf_counter() - t0, "done": int(m.num_timesteps)}

    cb = _callback(ckpt, meta_of, checkpoint_s, progress)
    remaining = int(timesteps) - done_before
    model.get_env().venv.seconds = {"env": 0.0, "features": 0.0}  # this session's clock
    if remaining > 0:
        # a resumed run continues its episodes and counters, even from a checkpoint at 0 steps
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=not resumed)
    save_checkpoint(model, ckpt, meta_of(model))
    from auv_marl import ENV_SEMANTICS
    from auv_marl.policies.rl import save_policy, signature

    save_policy(out, model.policy, model.get_env())
    model.save(out / "model.zip")  # SB3's format, for a user's PPO.load; auv-marl never reads it

    venv = model.get_env().venv.venv  # the FormationVecEnv under the features and the normaliser
    flag = "" if price is None else f" --trigger-price {price}"
    wall = max(time.perf_counter() - t0, 1e-9)
    clock = getattr(model.get_env().venv, "seconds", {"env": 0.0, "features": 0.0})
    summary = {
        **meta_of(model),
        "agent_steps_per_s": (model.num_timesteps - done_before) / wall,
        # shares of this session's wall time (a resumed run's clock restarts with it)
        "env_share": clock["env"] / wall,
        "features_share": clock["features"] / wall,
        "signature": signature(venv.layout, kind),
        "env_semantics": ENV_SEMANTICS,  # the contract it was trained under
        # the price it trained at (trigger_price above is the override, None: the distribution's own)
        "reward": {"trigger_price": float(venv.scenario.reward.trigger_price)},
        "command": f"auv-marl train -m {kind}{flag} --timesteps {int(timesteps)} --seed {seed} -o {out}",
    }
    (out / "run.json").write_text(dumps(summary, indent=1, default=str))
    summary["evaluation"] = evaluate(out)
    summary["evaluation_env_semantics"] = ENV_SEMANTICS
    (out / "run.json").write_text(dumps(summary, indent=1, default=str))
    return summary


SHIPPED = ("policy.pt", "policy.json", "normaliser.npz", "run.json", "logs/progress.csv")
"""What a shipped policy consists of (a few hundred kB, nothing unpickled when loaded; the
checkpoint with the whole env stays in the training directory)."""


def ship(out_dir) -> Path:
    """Copy a finished training run's policy into ``policies/trained/<method>/`` (or, trained at
    another trigger price P, ``<method>@triggerP/``), where the registry finds it; returns that
    folder. A developer's step in a source checkout: an installed copy of the package is refused
    (:func:`~auv_marl.experiments.paths.refuse_installed`), naming where it would write."""
    import shutil

    from auv_marl.policies.registry import trained_dir
    from auv_marl.validation import json_load

    from .paths import refuse_installed

    src = Path(out_dir)
    run = json_load(src / "run.json")
    if not isinstance(run, dict) or "kind" not in run or "timesteps" not in run:
        raise ValueError(f"{src / 'run.json'}: not a training run's record")
    if int(run.get("done", 0)) < int(run["timesteps"]) or "evaluation" not in run:
        raise ValueError(
            f"{src}: the run is not finished ({run.get('done')} of {run['timesteps']} agent-steps)"
        )
    dst = trained_dir(run["kind"], run.get("trigger_price"))
    refuse_installed(dst, f"the {run['kind']} policy")
    # the record a shipped policy reproduces is scored by the code that ships it (the policy's
    # acting may have changed since its training run recorded one); scored before anything is
    # copied, so a policy that does not load leaves the shipped folder as it was
    fresh = evaluate(src)
    dst.mkdir(parents=True, exist_ok=True)
    for name in SHIPPED:
        shutil.copyfile(src / name, dst / Path(name).name)
    if fresh != run["evaluation"]:
        run = {**run, "evaluation_when_trained": run["evaluation"], "evaluation": fresh}
        (dst / "run.json").write_text(dumps(run, indent=1, default=str))
    return dst


EVALUATION = {"scenario": "paper_wc1", "seed": 0, "duration": 20.0}
"""The short fixed evaluation every trained policy reports (and a shipped one reproduces)."""


def record_evaluation(directory) -> dict:
    """Run the fixed evaluation of the policy in ``directory`` and write it into its ``run.json``
    (``evaluation``, with ``evaluation_env_semantics``: the contract it ran under), keeping the
    rest of the training's record (its own ``env_semantics``, if any, is the contract it trained
    under). Returns the evaluation."""
    from auv_marl import ENV_SEMANTICS
    from auv_marl.validation import json_load

    path = Path(directory) / "run.json"
    run = json_load(path)
    if not isinstance(run, dict) or "kind" not in run:
        raise ValueError(f"{path}: not a training run's record")
    res = evaluate(directory)
    run["evaluation"] = res
    run["evaluation_env_semantics"] = ENV_SEMANTICS
    path.write_text(dumps(run, indent=1, default=str))
    return res


def evaluate(
    directory, scenario: str | None = None, seed: int | None = None, duration: float | None = None
) -> dict:
    """The stored policy on ``scenario`` (``duration`` s, ``seed``; each by default
    :data:`EVALUATION`'s), with the scripted methods' metrics: steady-state and transient errors,
    trigger rate, collisions, env return."""
    from auv_marl.experiments.runner import episode_metrics, rollout
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import load_team
    from auv_marl.scenarios import load_scenario

    scenario = EVALUATION["scenario"] if scenario is None else scenario
    seed = EVALUATION["seed"] if seed is None else seed
    duration = EVALUATION["duration"] if duration is None else duration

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
