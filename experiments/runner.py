"""Episodes: roll a team through the env, record the trajectory, store it.

A run is stored as one compressed ``.npz`` (arrays) and one ``.json`` (config, metrics, versions,
seed), each written to a temporary file and renamed, so a killed process never leaves a
half-written result under the final name. :func:`run_episode` returns plain data (arrays and a
dict), which is what a process pool or a Ray task can ship back.
"""

from __future__ import annotations

import io
import json
import math
import os
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import auv_marl
from auv_marl import metrics
from auv_marl.dynamics import wrap_angle
from auv_marl.formation import FormationEnv
from auv_marl.scenarios import Scenario, load_scenario, scenario_to_dict

from .faults import fault_point

__all__ = [
    "Trajectory",
    "rollout",
    "rollout_batch",
    "run_episode",
    "save_run",
    "load_run",
    "derived_fields",
    "make_record",
]


@dataclass
class Trajectory:
    """Arrays of one episode (time on axis 0, agent on axis 1). States and errors have T+1 rows
    (t_0 .. t_T); per-step quantities (commands, triggers, disturbances) have T rows."""

    t: np.ndarray
    eta: np.ndarray
    nu: np.ndarray
    z1: np.ndarray
    z2: np.ndarray
    clearance: np.ndarray
    collided: np.ndarray
    tau: np.ndarray
    trig: np.ndarray
    tau_d: np.ndarray
    lumped: np.ndarray
    reward: np.ndarray
    estimate: np.ndarray
    """The controller's estimate of the lumped term (T, N, 3), nan where it has none."""
    ref_pos: np.ndarray
    extra: dict = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)}
        out.update({f"extra_{k}": np.asarray(v) for k, v in self.extra.items()})
        return out

    @classmethod
    def from_arrays(cls, arrays) -> Trajectory:
        names = [f for f in cls.__dataclass_fields__ if f != "extra"]
        extra = {k[6:]: arrays[k] for k in arrays if k.startswith("extra_")}
        return cls(**{k: np.asarray(arrays[k]) for k in names}, extra=extra)


def _square_norm(v: np.ndarray) -> np.ndarray:
    """|v|^2 over the last axis of 3, summed in one order whatever the leading axes (a batched
    episode records what the same episode alone does, bit for bit)."""
    v = np.asarray(v)
    return v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2]


def rollout(
    env: FormationEnv,
    team,
    seed: int,
    max_steps: int | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Trajectory:
    """One episode of ``team`` in ``env`` from ``reset(seed=seed)``."""
    obs, infos = env.reset(seed=seed)
    team.reset(seed)
    n, names = env.n, env.possible_agents
    steps = env.max_cycles if max_steps is None else min(max_steps, env.max_cycles)
    T1 = steps + 1
    rec = {
        "t": np.zeros(T1),
        "eta": np.zeros((T1, n, 6)),
        "nu": np.zeros((T1, n, 6)),
        "z1": np.zeros((T1, n, 3)),
        "z2": np.zeros((T1, n, 3)),
        "clearance": np.zeros((T1, n)),
        "collided": np.zeros((T1, n), bool),
        "tau": np.zeros((steps, n, 6)),
        "trig": np.zeros((steps, n), bool),
        "tau_d": np.zeros((steps, n, 6)),
        "lumped": np.zeros((steps, n, 3)),
        "reward": np.zeros((steps, n)),
        "estimate": np.full((steps, n, 3), np.nan),
        "ref_pos": np.zeros((T1, 3)),
    }

    def record_state(k, infos):
        x = env.true_states
        rec["t"][k] = env.time
        rec["eta"][k], rec["nu"][k] = x[:, :6], x[:, 6:]
        rec["ref_pos"][k] = env.scenario.reference.evaluate(env.time)[0]
        for i, a in enumerate(names):
            if a in infos:
                rec["z1"][k, i] = infos[a]["z1"]
                rec["z2"][k, i] = infos[a]["z2"]
                rec["clearance"][k, i] = infos[a]["clearance"]
                rec["collided"][k, i] = infos[a]["collided"]

    from auv_marl.policies.triggers import CAUSES

    cause_code = {c: i for i, c in enumerate(CAUSES)}
    causes = np.full((steps, n), -1, np.int8)  # -1: no trigger
    # sums over each agent's sends before (row 0) and after (row 1) metrics.TRANSIENT_END
    pkt_sq, acc_sq, pkt_count = np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n), np.int64)
    sent = np.zeros((steps, n), bool)  # the broadcasts (a trigger's may wait for the modem)
    record_state(0, infos)
    k = 0
    while env.agents and k < steps:
        actions = team.act(obs, env.agents)
        for i, a in enumerate(names):
            ainfo = team.infos.get(a, {})
            est = ainfo.get("estimate")
            if est is not None:
                rec["estimate"][k, i] = est
            c = ainfo.get("cause")
            if c is not None:
                causes[k, i] = cause_code.get(c, cause_code["unspecified"])
        phase = int(env.time >= metrics.TRANSIENT_END - 1e-9)  # of the sends at the step's start
        obs, rewards, _, _, infos = env.step(actions)
        for i, a in enumerate(names):
            if a in infos:
                inf = infos[a]
                rec["tau"][k, i] = inf["tau"]
                rec["trig"][k, i] = inf["triggered"]
                rec["tau_d"][k, i] = inf["tau_d"]
                rec["lumped"][k, i] = inf["lumped"]
                rec["reward"][k, i] = rewards[a]
                sent[k, i] = bool(inf["packets_sent"])
                if inf["packets_sent"]:
                    err = inf["packet_accel"] - inf["accel"]
                    pkt_sq[phase, i] += _square_norm(err)
                    acc_sq[phase, i] += _square_norm(inf["accel"])
                    pkt_count[phase, i] += 1
        k += 1
        record_state(k, infos)
        if on_step is not None:
            on_step(k)
    if k < steps:  # ended early (divergence or every agent terminated): trim
        for key in rec:
            rec[key] = rec[key][: k + 1] if rec[key].shape[0] == T1 else rec[key][:k]
    diverged = any(bool(inf.get("diverged", False)) for inf in infos.values())
    counts = team.counts()
    extra = {
        "diverged": np.array(diverged),
        "cause": causes[: rec["trig"].shape[0]],
        "qp_solves": np.array(counts["qp_solves"]),
        "packet_sq_error": pkt_sq,
        "packet_sq_accel": acc_sq,
        "packets": pkt_count,
        "sent": sent[: rec["trig"].shape[0]],
    }
    # a policy that computes a command on steps that do not trigger counts them itself (a learned
    # trigger's base controller and the policy network run every step)
    comp = counts["computations"]
    if comp is not None:
        extra["computations"] = np.array([-1 if c is None else int(c) for c in comp])
    return Trajectory(**rec, extra=extra)


def rollout_batch(
    scenarios: Sequence[Scenario],
    policy,
    seeds: Sequence[int],
    max_steps: int | None = None,
    on_step: Callable[[int], None] | None = None,
) -> list[Trajectory]:
    """Episodes of one batched method (a :class:`~auv_marl.policies.batch.BatchPolicy` over B x N
    rows) on the batched core, one per (scenario, seed), stepped together; each
    :class:`Trajectory` is the one :func:`rollout` records for that episode alone (the core's
    episode b is bit for bit its seed run alone, and the policy's rows are independent). The
    scenarios share their structure (:meth:`~auv_marl.core.FormationCore.check_batch`)."""
    from auv_marl.core import FormationCore
    from auv_marl.policies.triggers import CAUSES

    B = len(seeds)
    core = FormationCore(list(scenarios), max_cycles=max_steps)
    sc = core.scenario
    out = core.reset(seeds=[int(s) for s in seeds])
    n = core.n
    if policy.rows != B * n:
        raise ValueError(f"rollout_batch: a policy of {policy.rows} rows for {B} episodes of {n} agents")
    policy.reset(seeds=[int(s) for s in seeds])
    longest = int(core.max_cycles.max())  # episodes of one duration end together (others: see ends)
    steps = longest if max_steps is None else min(max_steps, longest)
    T1 = steps + 1
    rec = {
        "t": np.zeros((B, T1)),
        "eta": np.zeros((B, T1, n, 6)),
        "nu": np.zeros((B, T1, n, 6)),
        "z1": np.zeros((B, T1, n, 3)),
        "z2": np.zeros((B, T1, n, 3)),
        "clearance": np.zeros((B, T1, n)),
        "collided": np.zeros((B, T1, n), bool),
        "tau": np.zeros((B, steps, n, 6)),
        "trig": np.zeros((B, steps, n), bool),
        "tau_d": np.zeros((B, steps, n, 6)),
        "lumped": np.zeros((B, steps, n, 3)),
        "reward": np.zeros((B, steps, n)),
        "estimate": np.full((B, steps, n, 3), np.nan),
        "ref_pos": np.zeros((B, T1, 3)),
    }
    causes = np.full((B, steps, n), -1, np.int8)
    unspecified = CAUSES.index("unspecified")
    ends = np.full(B, steps)  # steps each episode ran
    done = np.zeros(B, bool)
    # the packets' feed-forward acceleration against the sender's true one at the send time
    pkt_sq, acc_sq, pkt_count = np.zeros((B, 2, n)), np.zeros((B, 2, n)), np.zeros((B, 2, n), np.int64)
    sent_rec = np.zeros((B, steps, n), bool)  # the broadcasts (a trigger's may wait for the modem)

    def put(key, k, idx, value, rows=None):
        """rec[key][idx, k] = value, only where ``rows`` (the live agents) when given."""
        if rows is not None:
            value = np.where(
                rows.reshape(rows.shape + (1,) * (value.ndim - rows.ndim)), value, rec[key][idx, k]
            )
        rec[key][idx, k] = value

    def record_state(k, out, rows):
        x, idx, t = core.true_states, np.flatnonzero(~done), out.t
        put("t", k, idx, t[idx])
        put("eta", k, idx, x[idx, :, :6])
        put("nu", k, idx, x[idx, :, 6:])
        for tu in np.unique(t[idx]):  # the episodes' clocks agree unless one restarted
            rec["ref_pos"][idx[t[idx] == tu], k] = sc.reference.evaluate(float(tu))[0]
        r = rows[idx]
        for key in ("z1", "z2", "clearance", "collided"):
            put(key, k, idx, np.asarray(getattr(out, key))[idx], r)

    record_state(0, out, np.ones((B, n), bool))
    diverged = np.zeros(B, bool)
    for k in range(steps):
        live = out.alive & ~done[:, None]
        acts = policy.act(np.asarray(out.obs).reshape(B * n, -1), live.reshape(-1)).reshape(B, n, -1)
        info = policy.info
        code = info["cause"].reshape(B, n)
        causes[:, k] = np.where(code >= 0, code, np.where(info["triggered"].reshape(B, n), unspecified, -1))
        est = info.get("estimate")
        if est is not None and np.shape(est)[-1:] == (3,):
            rec["estimate"][:, k] = np.where(live[..., None], np.asarray(est).reshape(B, n, 3), np.nan)
        late = out.t >= metrics.TRANSIENT_END - 1e-9  # the sends at the step's start: their phase
        out = core.step(acts)
        idx = np.flatnonzero(~done)
        for key, got in (("tau", out.tau), ("trig", out.triggered), ("tau_d", out.tau_d)):
            put(key, k, idx, np.asarray(got)[idx], live[idx])
        put("lumped", k, idx, np.asarray(out.lumped)[idx], live[idx])
        put("reward", k, idx, np.asarray(out.reward)[idx], live[idx])
        sent = (out.sent > 0) & live & ~done[:, None]
        sent_rec[:, k] = sent
        if sent.any():
            err = out.packet_accel - out.accel
            for phase, rows in ((0, sent & ~late[:, None]), (1, sent & late[:, None])):
                at = (rows.nonzero()[0], phase, rows.nonzero()[1])
                pkt_sq[at] += _square_norm(err[rows])
                acc_sq[at] += _square_norm(out.accel[rows])
                pkt_count[at] += 1
        record_state(k + 1, out, live)
        if on_step is not None:
            on_step(k + 1)
        over = ~done & ~out.alive.any(axis=1)
        if over.any():
            diverged |= over & out.diverged
            ends[over] = k + 1
            done |= over
            if done.all():
                break
            core.reset(episodes=np.flatnonzero(over), seeds=[int(seeds[b]) for b in np.flatnonzero(over)])
    counts = policy.controller
    qp = np.asarray(getattr(counts, "qp_solves", np.zeros(B * n)), dtype=int).reshape(B, n)
    # a policy that computes on steps that do not trigger counts its computations (a learned one)
    comp = getattr(policy, "computations", None)
    comp = None if comp is None else np.asarray(comp, dtype=np.int64).reshape(B, n).copy()
    trajs = []
    for b in range(B):
        K = int(ends[b])
        arr = {}
        for key, v in rec.items():
            v = v[b]
            arr[key] = v[: K + 1] if v.shape[0] == T1 else v[:K]
        extra = {
            "diverged": np.array(bool(diverged[b])),
            "cause": causes[b, :K],
            "qp_solves": qp[b],
            "packet_sq_error": pkt_sq[b],
            "packet_sq_accel": acc_sq[b],
            "packets": pkt_count[b],
            "sent": sent_rec[b, :K],
        }
        if comp is not None:
            extra["computations"] = comp[b]
        trajs.append(Trajectory(**arr, extra=extra))
    return trajs


def episode_metrics(traj: Trajectory, scenario: Scenario, tol: float = 0.2) -> dict:
    """The episode's measures (:func:`auv_marl.metrics.summary`); the heading error is each agent's
    heading against the reference path's (the formation keeps the leader's course)."""
    heading_error = wrap_angle(traj.eta[..., 5] - np.asarray(scenario.reference.heading(traj.t))[:, None])
    out = metrics.summary(
        traj.t,
        traj.z1,
        traj.z2,
        traj.trig,
        traj.tau,
        traj.clearance,
        traj.collided,
        scenario.dt,
        tau_max=scenario.vehicle.tau_max,
        tol=tol,
        heading_error=heading_error,
    )
    # Table 3's columns: one trigger = one actuator update (its broadcast may wait for the modem:
    # counted apart below); the controller computes once per trigger (unless the policy counted
    # otherwise); QP solves are the MPC's real ones (the exact unconstrained shortcut solves none)
    from auv_marl.policies.triggers import CAUSES

    codes = np.asarray(traj.extra.get("cause", np.full(traj.trig.shape, -1)))
    out["trigger_causes"] = {c: int(np.sum(codes == i)) for i, c in enumerate(CAUSES) if np.any(codes == i)}
    comp = traj.extra.get("computations")
    out["computations"] = (
        out["triggers"]
        if comp is None
        else [int(c) if c >= 0 else int(t) for c, t in zip(np.asarray(comp), out["triggers"])]
    )
    out["return"] = np.asarray(traj.reward).sum(axis=0).tolist()  # each agent's env return
    out["qp_solves"] = (
        np.asarray(traj.extra.get("qp_solves", np.zeros(traj.trig.shape[1]))).astype(int).tolist()
    )
    # the three events counted apart, per agent and per second: solves (the controller's
    # computations), actuator updates (the env's triggers: what the reward's trigger price
    # prices) and broadcasts (packets sent: a trigger's waits while the modem is busy)
    duration = max(float(traj.t[-1] - traj.t[0]), scenario.dt)
    out["updates_per_s"] = [c / duration for c in out["triggers"]]
    out["solves_per_s"] = [c / duration for c in out["computations"]]
    sent = traj.extra.get("sent")
    if sent is not None:
        sent = np.asarray(sent, bool)
        out["broadcasts"] = sent.sum(axis=0).astype(int).tolist()
        out["broadcasts_per_s"] = [c / duration for c in out["broadcasts"]]
        ibt = metrics.inter_event_times(traj.t[: sent.shape[0]], sent)
        out["inter_broadcast_min"] = ibt["min"].tolist()
        out["inter_broadcast_median"] = ibt["median"].tolist()
    # the packets' feed-forward acceleration against the true one at each send (auv_marl.packets),
    # RMS over each agent's packets, m/s^2, beside the RMS of the true acceleration at those times:
    # over the episode, and over the sends from metrics.TRANSIENT_END on (the steady state)
    count = traj.extra.get("packets")
    if count is not None:
        count = np.asarray(count)
        for name, key in (("packet_accel_error", "packet_sq_error"), ("packet_accel_rms", "packet_sq_accel")):
            total = np.asarray(traj.extra[key])
            windows = (("", total.sum(axis=0), count.sum(axis=0)), ("_steady", total[1], count[1]))
            for suffix, sq, c in windows:
                mean_sq = sq / np.maximum(c, 1)
                out[name + suffix] = [float(np.sqrt(m)) if k > 0 else None for m, k in zip(mean_sq, c)]
    return out


def run_episode(
    scenario: Scenario | str,
    method: str,
    seed: int,
    team_factory: Callable | None = None,
    max_steps: int | None = None,
    params: dict | None = None,
) -> tuple[Trajectory, dict]:
    """Build env and team, roll one episode, return (trajectory, record) -- plain, picklable data.
    ``params`` override the method's tuned parameters (registry methods only)."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    env = FormationEnv(sc)
    if team_factory is None and is_batched(method):
        from auv_marl.policies.registry import build_batch, method_params

        mp = method_params(method, params, sc.action_mode)
        policy = build_batch(method, sc, env.layout, sc.n_agents, mp)
        t0 = time.perf_counter()
        (traj,) = rollout_batch([sc], policy, [seed], max_steps=max_steps)
    else:
        if team_factory is None:
            from auv_marl.policies.registry import make_team

            team = make_team(method, sc, env.layout, params)
        else:
            team = team_factory(sc, env.layout)
        t0 = time.perf_counter()
        traj = rollout(env, team, seed, max_steps=max_steps)
    wall = time.perf_counter() - t0
    return traj, make_record(traj, sc, method, seed, wall)


def derived_fields(traj: Trajectory, sc: Scenario) -> dict:
    """What a stored run's JSON says that its trajectory determines (step count, failure, every
    metric): a sweep re-derives them from the npz and recomputes a run whose JSON disagrees."""
    return {
        "steps": int(traj.trig.shape[0]),
        "failed": bool(traj.extra.get("diverged", False)),
        "metrics": episode_metrics(traj, sc),
    }


def is_batched(method: str) -> bool:
    """Whether a method runs on the batched control stack (:func:`rollout_batch`): every registry
    method, scripted and learned (a user's ``team_factory`` runs per agent, :func:`rollout`)."""
    from auv_marl.policies.registry import SPECS

    return method in SPECS


def make_record(traj: Trajectory, sc: Scenario, method: str, seed: int, wall: float) -> dict:
    """The JSON side of a stored run: what ran, its metrics, its full config and versions."""
    return {
        "scenario": sc.name,
        "method": method,
        "seed": seed,
        "wall_time_s": wall,
        **derived_fields(traj, sc),
        "config": scenario_to_dict(sc),
        "versions": _versions(),
    }


def _versions() -> dict:
    import numpy
    import pettingzoo

    return {
        "auv_marl": auv_marl.__version__,
        "numpy": numpy.__version__,
        "pettingzoo": pettingzoo.__version__,
        "python": platform.python_version(),
    }


def _atomic_write(path: Path, write: Callable) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_run(directory: str | Path, stem: str, traj: Trajectory, record: dict) -> tuple[Path, Path]:
    """Write ``stem.npz`` then ``stem.json`` atomically; the JSON (written last) marks completion
    and proves the npz whole: it records the npz's SHA-256 and every array's shape (``"npz"``)."""
    from .paths import confined

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    npz, js = confined(directory, f"{stem}.npz", "run name"), confined(directory, f"{stem}.json", "run name")
    arrays = traj.arrays()

    def write_npz(tmp):
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        data = buf.getbuffer()
        with open(tmp, "wb") as fh:
            fh.write(data[: len(data) // 2])
            fh.flush()
            fault_point("mid_npz")
            fh.write(data[len(data) // 2 :])

    _atomic_write(npz, write_npz)
    fault_point("npz_json")
    record = {
        **record,
        "npz": {"sha256": file_digest(npz), "shapes": {k: list(np.shape(v)) for k, v in arrays.items()}},
    }
    _atomic_write(js, lambda tmp: Path(tmp).write_text(dumps(record, indent=1)))
    return npz, js


def load_run(directory: str | Path, stem: str) -> tuple[Trajectory, dict]:
    from auv_marl.validation import json_load

    directory = Path(directory)
    record = json_load(directory / f"{stem}.json")
    with np.load(directory / f"{stem}.npz", allow_pickle=False) as z:
        traj = Trajectory.from_arrays({k: z[k] for k in z.files})
    return traj, record


def strict(o):
    """Plain, strictly JSON-serialisable data: arrays to lists, numpy scalars to Python, and
    non-finite floats (a convergence time that never came, an unlimited range) to null."""
    if isinstance(o, dict):
        return {str(k): strict(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict(v) for v in o]
    if isinstance(o, np.ndarray):
        return strict(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def dumps(obj, **kw) -> str:
    """Strict JSON (no NaN/Infinity tokens, which jq and other parsers reject)."""
    return json.dumps(strict(obj), allow_nan=False, **kw)
