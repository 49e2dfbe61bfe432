"""Sweeps: many (scenario, method, seed) episodes, resumable, in a local process pool.

Each job is a plain function call that returns plain data (:func:`run_job`), so the same jobs run
unchanged as Ray tasks when one machine is not enough. A job's result is complete when its JSON
(written last, atomically) proves its ``.npz`` whole (:func:`is_complete`); rerunning a sweep skips
complete jobs and recomputes missing, truncated or corrupt ones. An interrupted sweep loses at most
the jobs in flight.

Current, not only whole: a job's record carries digests of what produced it (:func:`provenance`:
the scenario's full config, the method's parameters, the env semantics version), and a result
produced under other ones is not complete. A job's stem names its parameter overrides
(``Job.params``, by digest), so threshold variants and retuned methods never share a file.

The run log (:data:`RUN_LOG`) is exact: one line per episode whose result landed, written by the
process that stored it (the worker that ran it; on Ray, the driver, the worker named in the
record's ``ray_worker``); a sweep first adds the lines a killed process could not write
(``"recovered": true``), so every complete result has exactly one line.

Stopping and overlapping: with ``workers > 1`` the jobs run on a pool of ``fork``-ed worker
processes (the start method pinned: Python 3.14 changes the default), each handed one job at a
time over its own pipe. Ctrl-C or SIGTERM stops the sweep at once: no pending job starts, the jobs
in flight are ended (their half-written temporary files are removed by the next sweep), no process
is left behind, and the exception goes on to the caller (SIGTERM as ``SystemExit(143)``). Workers
ignore SIGINT (the parent decides) and die with their parent (``PR_SET_PDEATHSIG``, checked
against ``getppid`` after it is set, since the signal is tied to the thread that forked them). A
sweep holds an ``flock`` on ``.sweep.lock`` in its directory, which its workers inherit and the
kernel releases only when every holder has exited: a second sweep on the same directory is
refused (:class:`SweepLocked`, naming the pid), even while orphans of a killed sweep still run, so
nothing runs twice. Faults can be injected at named points of all this
(:mod:`~auv_marl.experiments.faults`) to test it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from auv_marl.threads import pin_threads

from .errors import ReportedError, SweepLocked
from .faults import fault_point, set_sweep_parent

__all__ = [
    "Job",
    "run_job",
    "run_batch",
    "batches",
    "batch_key",
    "MAX_BATCH",
    "provenance",
    "is_complete",
    "sweep",
    "load_records",
    "load_record",
    "RUN_LOG",
    "LOCK_FILE",
    "ENV_OVERRIDES",
    "job_scenario",
    "SweepLocked",
    "BACKENDS",
    "pool_map",
    "sigterm_raises",
    "RayBackendError",
    "RayListensOnNetwork",
    "RayUnreachable",
    "RAY_CONNECT_TIMEOUT_S",
    "start_local_ray",
    "connect_ray",
    "ray_target",
]

#: One line per episode actually run (appended by the worker that ran it), for auditing resumption.
RUN_LOG = "runs.log.jsonl"
#: The lock a running sweep holds on its directory.
LOCK_FILE = ".sweep.lock"


class RayBackendError(ReportedError, RuntimeError):
    """The Ray backend cannot run as asked; the message says why and what to check."""


class RayListensOnNetwork(RayBackendError):
    """The local Ray opened sockets that accept connections from other machines (not only on
    127.0.0.1/::1); it has been shut down before any job ran. ``listeners`` holds them, as
    ``(service, pid, protocol, address)``."""

    def __init__(self, message: str, listeners: list[tuple[str, int, str, str]]):
        super().__init__(message)
        self.listeners = listeners


class RayUnreachable(RayBackendError, ConnectionError):
    """No Ray cluster answered at the address given (within :data:`RAY_CONNECT_TIMEOUT_S` for the
    TCP connection)."""


def _digest(obj) -> str:
    """SHA-256 of an object's canonical JSON (sorted keys, strict floats)."""
    from .runner import strict

    text = json.dumps(strict(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


_PARAM_TYPES = (bool, int, float, str)


@dataclass(frozen=True)
class Job:
    scenario: str
    method: str
    seed: int
    duration: float | None = None
    """Override of the scenario's duration, s (``--quick``)."""
    params: tuple[tuple[str, bool | int | float | str], ...] = ()
    """Overrides of the method's tuned parameters, as sorted ``(key, value)`` pairs (a dict is
    accepted and sorted), e.g. ``{"etm.delta": 0.02}`` for one point of a threshold sweep."""
    env: tuple[tuple[str, bool | int | float | str], ...] = ()
    """Changes to the scenario (:data:`ENV_OVERRIDES`), as sorted pairs (a dict is accepted), e.g.
    ``{"action_mode": "moment", "loss": 0.1, "delay": 0.5}``."""

    def __post_init__(self):
        object.__setattr__(self, "params", _pairs("params", self.params))
        env = _pairs("env", self.env)
        for k, v in env:
            if k not in ENV_OVERRIDES:
                raise ValueError(f"Job.env[{k!r}]: unknown key; valid keys: {', '.join(ENV_OVERRIDES)}")
            _check_env(k, v)
        object.__setattr__(self, "env", env)

    @property
    def stem(self) -> str:
        d = "" if self.duration is None else f"__{self.duration:g}s"
        s = self.scenario
        if s.endswith(".toml"):  # a scenario file: its stem (made a safe name) plus a digest of its path
            name = re.sub(r"[^A-Za-z0-9._+@-]", "_", Path(s).stem).lstrip(".-")[:60] or "scenario"
            s = f"{name}-{hashlib.sha1(str(Path(s).resolve()).encode()).hexdigest()[:8]}"
        p = f"__p{_digest(dict(self.params))[:10]}" if self.params else ""
        e = f"__e{_digest(dict(self.env))[:10]}" if self.env else ""
        return f"{s}{e}__{self.method}{p}__seed{self.seed}{d}"

    def to_dict(self) -> dict:
        """The job as its JSON record holds it."""
        return {**asdict(self), "params": dict(self.params), "env": dict(self.env)}


ENV_OVERRIDES = {
    "action_mode": "the action mode, 'moment' or 'heading' (the heading set-point mode)",
    "loss": "the channel's packet-loss probability, in [0, 1]",
    "delay": "the channel's delivery delay, s (rounded to whole control steps)",
    "randomise": "true: the start layout and the reference's phase drawn per seed "
    "(auv_marl.distributions.randomised_layout)",
    "noise_free": "true: no sensor noise (the rules' noise-sensitivity check)",
    "packet": "the packets' feed-forward acceleration, one of auv_marl.packets.PACKET_ACCELERATIONS",
    "plan": "moves per plan of a plan-playing actuator (an integer >= 1; 1: the zero-order hold), "
    "the frame grown to carry it (auv_marl.packets.frame_bytes)",
    "packet_rate": "broadcasts per second of each vehicle's modem, a finite number > 0",
}
"""The scenario changes a job may carry (:attr:`Job.env`), with what each means."""


def _pairs(name: str, value) -> tuple:
    items = value.items() if isinstance(value, dict) else value
    try:
        pairs = tuple(sorted((str(k), v) for k, v in items))
    except (TypeError, ValueError) as e:
        raise TypeError(f"Job.{name}: expected a dict or (key, value) pairs, got {value!r}") from e
    for k, v in pairs:
        if not isinstance(v, _PARAM_TYPES) or (isinstance(v, float) and not math.isfinite(v)):
            raise TypeError(f"Job.{name}[{k!r}]: expected a finite number, bool or str, got {v!r}")
    if len({k for k, _ in pairs}) != len(pairs):
        raise ValueError(f"Job.{name}: a key given twice in {pairs!r}")
    return pairs


def _check_env(key: str, v) -> None:
    if key == "action_mode":
        from auv_marl.layout import ACTION_MODES

        ok = v in ACTION_MODES
    elif key in ("randomise", "noise_free"):
        ok = isinstance(v, bool)
    elif key == "packet":
        from auv_marl.packets import PACKET_ACCELERATIONS

        ok = v in PACKET_ACCELERATIONS
    elif key == "plan":
        from auv_marl.layout import MAX_PLAN_MOVES

        ok = isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_PLAN_MOVES
    else:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 and (key != "loss" or v <= 1)
        ok = ok and (key != "packet_rate" or v > 0)
    if not ok:
        raise ValueError(f"Job.env[{key!r}]: expected {ENV_OVERRIDES[key]}; got {v!r}")


def job_scenario(job: Job):
    """The scenario a job runs: its preset or file, with the duration and :attr:`Job.env` changes."""
    import dataclasses as dc

    from auv_marl.distributions import randomised_layout
    from auv_marl.scenarios import load_scenario

    sc = load_scenario(job.scenario)
    if job.duration is not None:
        sc = sc.replace(duration=job.duration)
    env = dict(job.env)
    if "action_mode" in env:
        sc = sc.replace(action_mode=env["action_mode"])
    if any(k in env for k in ("loss", "delay", "packet", "packet_rate", "plan")):
        ch = sc.channel
        if "packet" in env:
            ch = dc.replace(ch, packet_acceleration=env["packet"])
        if "packet_rate" in env:
            ch = dc.replace(ch, packet_rate=float(env["packet_rate"]))
        if "plan" in env:
            from auv_marl.packets import frame_bytes

            ch = dc.replace(ch, packet_bytes=max(ch.packet_bytes, frame_bytes(env["plan"])))
        if "loss" in env:
            ch = dc.replace(ch, loss_prob=float(env["loss"]))
        if "delay" in env:
            ch = dc.replace(ch, delay_steps=round(float(env["delay"]) / sc.dt))
        sc = sc.replace(channel=ch, plan_moves=env.get("plan", sc.plan_moves))
    if env.get("noise_free"):
        from auv_marl.disturbances import SensorNoise

        sc = sc.replace(noise=SensorNoise())
    if env.get("randomise"):
        sc = randomised_layout(sc, job.seed)
    return sc


def provenance(job: Job) -> dict:
    """Digests of what produces the job's result: the scenario's full config (after the duration
    override), the method's parameters (tuned, then the job's overrides), the env semantics version
    (:data:`auv_marl.ENV_SEMANTICS`) and the scripted methods' version
    (:data:`~auv_marl.policies.registry.POLICIES_VERSION`); a learned method's also its stored
    policy's digest and how it acts (:data:`~auv_marl.policies.rl.ACTING_VERSION`). A stored result
    with other ones is not current."""
    from auv_marl import ENV_SEMANTICS
    from auv_marl.policies.registry import POLICIES_VERSION, method_params, trained_digest, trained_semantics
    from auv_marl.policies.rl import ACTING_VERSION
    from auv_marl.scenarios import scenario_to_dict

    sc = job_scenario(job)
    return {
        "scenario_sha256": _digest(scenario_to_dict(sc)),
        "method_params_sha256": _digest(method_params(job.method, dict(job.params), sc.action_mode)),
        "env_semantics": ENV_SEMANTICS,
        "policies_version": POLICIES_VERSION,
        **(
            {
                "trained_sha256": d,
                "acting_version": ACTING_VERSION,
                # the contract it was trained under: a policy of an older one is labelled as such
                "trained_env_semantics": trained_semantics(job.method, dict(job.params)),
            }
            if (d := trained_digest(job.method, dict(job.params)))
            else {}
        ),
    }


def _episode(job: Job) -> tuple:
    """Run one job's episode: (trajectory, record naming the job and its provenance)."""
    pin_threads()
    from auv_marl.experiments.runner import run_episode

    traj, record = run_episode(job_scenario(job), job.method, job.seed, params=dict(job.params))
    record["job"] = job.to_dict()
    record["provenance"] = provenance(job)
    return traj, record


def run_job(job: Job, out_dir: str) -> dict:
    """Run one episode, store it, return its record without the config (picklable, small)."""
    return run_batch([job], out_dir)[0]


MAX_BATCH = 32
"""Episodes one batched rollout holds at most (:func:`batches`)."""


def batch_key(job: Job) -> tuple | None:
    """Jobs with one key run as one batch on the batched core and control stack: one method with
    the same parameter names (values may differ: a threshold sweep; a learned method's one trained
    policy: the same values), one duration, and scenarios of one structure
    (:meth:`~auv_marl.core.FormationCore.structure`) and one vehicle (what the policies' nominal
    model is built from; each row's rule reads its own episode's declared sensors), so the
    episodes of both paper working conditions, their channel, packet and noise variants, can share
    a batch; None for a job that runs alone (a method not on the batched stack)."""
    from auv_marl.core import FormationCore
    from auv_marl.experiments.runner import is_batched
    from auv_marl.policies.registry import SPECS

    if not is_batched(job.method):
        return None
    sc = job_scenario(job)
    shape = repr((FormationCore.structure(sc), sc.vehicle))
    params = job.params if SPECS[job.method].learned else tuple(k for k, _ in job.params)
    return (hashlib.sha256(shape.encode()).hexdigest(), job.duration, job.method, params)


def batches(jobs: list[Job], workers: int = 1) -> list[list[Job]]:
    """``jobs`` grouped into batches (:func:`batch_key`), in order of their first job, each at most
    :data:`MAX_BATCH`; groups are split only as far as ``workers`` need work each (fewer groups
    than workers), since a larger batch costs less per episode."""
    groups: dict = {}
    for i, j in enumerate(jobs):
        k = batch_key(j)
        groups.setdefault(("alone", i) if k is None else k, []).append(j)
    parts = max(1, math.ceil(max(1, workers) / max(1, len(groups))))  # pieces per group
    out = []
    for group in groups.values():
        size = max(1, min(MAX_BATCH, math.ceil(len(group) / parts)))
        out += [group[i : i + size] for i in range(0, len(group), size)]
    return out


def _episodes(jobs: list[Job]) -> list[tuple]:
    """Run a batch of jobs (:func:`batches`): (trajectory, record) per job, each the same as the job
    run alone (the batched core's episodes and the batched stack's rows are independent)."""
    if len(jobs) == 1:
        return [_episode(jobs[0])]
    pin_threads()
    import time as _time

    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build_batch, method_params

    from .runner import make_record, rollout_batch

    scs = [job_scenario(j) for j in jobs]
    sc = scs[0]
    n = sc.n_agents
    layout = FormationEnv(sc).layout
    params = [method_params(j.method, dict(j.params), sc.action_mode) for j in jobs]
    policy = build_batch(
        jobs[0].method,
        sc,
        layout,
        len(jobs) * n,
        [p for p in params for _ in range(n)],
        sensors=[s.sensors for s in scs for _ in range(n)],  # each episode's declared suite
    )
    t0 = _time.perf_counter()
    trajs = rollout_batch(scs, policy, [j.seed for j in jobs])
    wall = (_time.perf_counter() - t0) / len(jobs)  # each episode's share of the batch's time
    out = []
    for j, jsc, traj in zip(jobs, scs, trajs):
        record = make_record(traj, jsc, j.method, j.seed, wall)
        record["job"] = j.to_dict()
        record["provenance"] = provenance(j)
        out.append((traj, record))
    return out


def run_batch(jobs: list[Job], out_dir: str) -> list[dict]:
    """Run a batch (:func:`batches`), store each episode as its own result, log each once; the
    records without their configs."""
    from auv_marl.experiments.runner import save_run

    out = []
    for job, (traj, record) in zip(jobs, _episodes(jobs)):
        save_run(out_dir, job.stem, traj, record)
        fault_point("done_unlogged")
        log_finished(out_dir, job, record)
        out.append({k: v for k, v in record.items() if k != "config"})
    return out


def log_finished(out_dir: str | Path, job: Job, record: dict, recovered: bool = False) -> None:
    """Append the episode to ``RUN_LOG`` from the process that finished it, right after its JSON
    landed: one short line in one O_APPEND write (atomic between processes), so the log is an
    exact record of the episodes that finished even when the sweep's parent dies first
    (``recovered``: added by a later sweep for a process killed before it wrote its line)."""
    entry = {
        "stem": job.stem,
        "wall_time_s": record.get("wall_time_s"),
        "time": time.time(),
        "pid": os.getpid(),
    }
    if recovered:
        entry["recovered"] = True
    line = json.dumps(entry)
    fd = os.open(Path(out_dir) / RUN_LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (line + "\n").encode())
    finally:
        os.close(fd)


NEEDED = frozenset({"t", "eta", "nu", "z1", "z2", "trig", "tau", "tau_d", "lumped"})
"""Arrays every stored run has."""


def is_complete(out_dir: str | Path, job: Job, current: dict | None = None, scenario=None) -> bool:
    """The job's JSON parses (strictly: no NaN or Infinity tokens) and names it, was produced under
    the current :func:`provenance` (``current``, computed when not given), and is proven by its
    npz: the npz's SHA-256 is the one the JSON recorded (a file copied from another job, cut short
    or with a flipped byte is not), every member decompresses to the recorded shape, and the JSON's
    metrics, step count and failure flag are those the npz's trajectory gives
    (:func:`~auv_marl.experiments.runner.episode_metrics` on ``scenario``, the job's scenario when
    not given), so an edited number in the JSON is recomputed, never reported. Anything else -- a
    missing file, a directory in its place, an old record without the digests, any decoding error
    -- means "not complete, recompute"."""
    from auv_marl.validation import json_loads

    from .runner import Trajectory, derived_fields, dumps, file_digest

    d = Path(out_dir)
    js, npz = d / f"{job.stem}.json", d / f"{job.stem}.npz"
    if not (js.is_file() and npz.is_file()):
        return False
    try:
        rec = json_loads(js.read_bytes(), str(js))
        if not isinstance(rec, dict) or rec.get("job") != job.to_dict() or "metrics" not in rec:
            return False
        if rec.get("provenance") != (provenance(job) if current is None else current):
            return False
        meta = rec.get("npz")
        if not isinstance(meta, dict) or meta.get("sha256") != file_digest(npz):
            return False
        shapes = meta.get("shapes")
        with np.load(npz, allow_pickle=False) as z:
            if not NEEDED <= set(z.files) or set(z.files) != set(shapes):
                return False
            if not all(list(z[k].shape) == shapes[k] for k in z.files):  # decompresses every member
                return False
            traj = Trajectory.from_arrays({k: z[k] for k in z.files})
        derived = json.loads(dumps(derived_fields(traj, job_scenario(job) if scenario is None else scenario)))
        return all(rec.get(k) == v for k, v in derived.items())
    except Exception:  # any decoding or reading error: recompute (zlib.error, BadZipFile, ...)
        return False


BACKENDS = ("local", "ray")
"""Where a sweep's episodes run: the local process pool, or Ray tasks (:func:`_ray_run`)."""


def sweep(
    jobs: Iterable[Job],
    out_dir: str | Path,
    workers: int = 1,
    progress: Callable[[Job, dict | None], None] | None = None,
    backend: str = "local",
    address: str | None = None,
    allow_network: bool = False,
) -> tuple[list[dict], int]:
    """Run every job whose result is not complete; returns (records of all jobs, episodes run).
    ``backend="ray"`` runs them as Ray tasks on the cluster at ``address`` (none: a local Ray of
    ``workers`` CPUs, listening on 127.0.0.1 only or refused, see :func:`start_local_ray`;
    ``allow_network=True`` runs it even where Ray listens on the network), the results written here
    by this process. An ``address`` that does not answer is :class:`RayUnreachable`."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("address: only for backend='ray'")
    if allow_network and (backend != "ray" or address is not None):
        raise ValueError("allow_network: only for the local Ray (backend='ray' without an address)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = list(dict.fromkeys(jobs))
    lock = _lock(out)
    try:
        with sigterm_raises():
            set_sweep_parent(os.getpid())
            for stale in out.glob(".*.tmp"):  # left by a process killed mid-write
                stale.unlink(missing_ok=True)
            current: dict = {}

            def key(j):  # one provenance per (scenario, changes, duration, method, params)
                return (j.scenario, j.env, j.duration, j.method, j.params, j.seed if j.env else None)

            scenarios: dict = {}
            for j in jobs:
                if key(j) not in current:
                    current[key(j)] = provenance(j)
                    scenarios[key(j)] = job_scenario(j)
            complete = {j for j in jobs if is_complete(out, j, current[key(j)], scenarios[key(j)])}
            _recover_log(out, [j for j in jobs if j in complete])
            todo = [j for j in jobs if j not in complete]
            for j in jobs:
                if j in complete and progress:
                    progress(j, None)
            ran = 0

            def finished(job, rec):  # the worker has logged it already
                nonlocal ran
                ran += 1
                if progress:
                    progress(job, rec)

            if backend == "ray":
                if todo:
                    _ray_run(
                        todo,
                        out,
                        workers,
                        finished,
                        address,
                        {j: current[key(j)] for j in todo},
                        allow_network,
                    )
            elif workers <= 1 or len(todo) <= 1:
                for b in batches(todo):
                    for _ in b:  # (the point counts jobs, as the pool's counts what it hands out)
                        fault_point("submitted")
                    for j, rec in zip(b, run_batch(b, str(out))):
                        finished(j, rec)
            else:
                _pool_run(todo, out, workers, finished)
    finally:
        os.close(lock)
    return load_records(out, jobs), ran


def _ray_episode(job: Job) -> tuple:
    """One episode on a Ray worker: (trajectory, record), nothing written (a cluster node cannot
    write the driver's directory; the driver stores it)."""
    traj, record = _episode(job)
    record["ray_worker"] = {"pid": os.getpid(), "node": os.uname().nodename}
    fault_point("ray_task")
    return traj, record


def _ray_run(
    todo: list[Job],
    out: Path,
    workers: int,
    finished,
    address: str | None,
    current: dict[Job, dict],
    allow_network: bool = False,
) -> None:
    """Run ``todo`` as Ray tasks; store each result here as the local pool's workers do (atomic,
    digested, one run-log line, written by this process: a cluster node cannot write here).

    Once each: a job is submitted once (the sweep's lock keeps out a second sweep), Ray reruns a
    task whose worker died (up to :data:`RAY_RETRIES` times) and delivers one result per task, and
    the driver stores that one. A result whose provenance is not the driver's ``current`` one (a
    node with other code or another shipped policy) is refused with an error, never stored as if
    it were current. Without ``address`` a local Ray is started (:func:`start_local_ray`: ``workers``
    CPUs, listening on loopback only or refused unless ``allow_network``, no dashboard) and shut
    down at the end; with one, it is connected to (:func:`connect_ray`: an address that does not
    answer fails within a bounded time); an already initialised Ray (a test session's, a user's) is
    used as it is and left running. ``ray.init`` installs its own SIGTERM handler: the sweep's is
    put back (main thread), so SIGTERM still stops the sweep (pending tasks cancelled, nothing
    half-stored)."""
    import signal
    import threading

    try:
        import ray
    except ImportError as e:
        raise ImportError("backend='ray' needs Ray: pip install 'auv-marl[ray]'") from e
    from .runner import save_run

    started = not ray.is_initialized()
    if not started and address:
        raise RayUnreachable(
            f"Ray is already initialised in this process, so the sweep would run on that cluster, "
            f"not at {address!r}: call ray.shutdown() first, or pass no address to run on it"
        )
    main = threading.current_thread() is threading.main_thread()
    handler = signal.getsignal(signal.SIGTERM) if main else None
    if started:
        try:
            if address:
                connect_ray(address)
            else:
                start_local_ray(workers, allow_network=allow_network)
        finally:
            if handler is not None:
                signal.signal(signal.SIGTERM, handler)
    refs: dict = {}
    try:
        # the fault-injection settings travel with the tasks (workers of a running cluster do not
        # have this process's environment)
        env_vars = {k: v for k, v in os.environ.items() if k.startswith("AUV_MARL_FAULT")}
        remote = ray.remote(num_cpus=1, max_retries=RAY_RETRIES, retry_exceptions=False)(_ray_episode)
        if env_vars:
            remote = remote.options(runtime_env={"env_vars": env_vars})
        cpus = int(ray.cluster_resources().get("CPU", workers))
        pending = list(reversed(todo))
        while pending or refs:
            while pending and len(refs) < 2 * max(cpus, 1):  # bounded: results are held until stored
                job = pending.pop()
                refs[remote.remote(job)] = job
                fault_point("submitted")
            (ready,), _ = ray.wait(list(refs), num_returns=1)
            job = refs.pop(ready)
            traj, record = ray.get(ready)
            if record.get("provenance") != current[job]:
                raise RuntimeError(
                    f"{job.stem}: the Ray worker ran other code or another shipped policy than this "
                    f"driver (provenance {record.get('provenance')} against {current[job]}); install "
                    "the same auv-marl on every node"
                )
            save_run(out, job.stem, traj, record)
            log_finished(out, job, record)
            finished(job, {k: v for k, v in record.items() if k != "config"})
    except BaseException:
        for ref in refs:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # the cluster may be going down with us (a signal to the group)
                pass
        raise
    finally:
        if started:
            ray.shutdown()


RAY_RETRIES = 3
"""How often Ray reruns a task whose worker died."""


RAY_CONNECT_TIMEOUT_S = 20.0
"""How long a sweep waits for the TCP connection to a Ray cluster's address before giving up."""

RAY_START_TIMEOUT_S = 120.0
"""How long the local Ray may take to run its first (trivial) task before the sweep gives up."""


def start_local_ray(num_cpus: int, allow_network: bool = False) -> None:
    """Start a new local Ray of ``num_cpus`` CPUs, listening on 127.0.0.1 only, with no dashboard
    (never another process's cluster found on this machine): the sweep's backend without an
    address, and the tests' shared cluster.

    Loopback: Ray turns ``_node_ip_address="127.0.0.1"`` into the machine's routable address
    (``resolve_ip_for_localhost``), and its servers listen on the node address, or on every
    interface when that is not loopback (Ray 2.61: the GCS, the raylet, every worker and this
    driver on ``*:port``, the runtime-env agent on the external address). It keeps 127.0.0.1 when
    ``ray_constants.ENABLE_RAY_CLUSTER`` is false (what ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``
    sets: a Ray of one machine), so that is set while Ray starts; every service then binds to
    127.0.0.1 (Ray has no bind-address setting; see :class:`_loopback_node_ip`).

    Checked, not assumed: once Ray runs, a trivial task of this module is run (so a worker exists;
    workers start lazily) and every listening TCP socket and bound UDP socket of the session's
    processes (the GCS, the raylet and the processes it started: agents and workers, Ray's other
    services, and the sockets this driver opened in ``ray.init``) is listed. Any of them not on
    127.0.0.1/::1 makes this raise :class:`RayListensOnNetwork` naming them, after shutting Ray
    down: nothing of the caller's has run. The workers Ray starts later are started by the same
    raylet with the same node address, so they listen as the checked one does. ``allow_network``
    skips the check (Ray then runs however it listens)."""
    import ray

    before = _listening(_psutil().Process()) if not allow_network else set()
    with _loopback_node_ip():
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            log_to_driver=False,
        )
    if allow_network:
        return
    try:
        ray.get(ray.remote(num_cpus=1)(_ray_ready).remote(), timeout=RAY_START_TIMEOUT_S)
        exposed = [x for x in _ray_listeners(before) if not _loopback(x[3])]
    except ray.exceptions.GetTimeoutError:
        ray.shutdown()
        raise RayBackendError(
            f"the local Ray ran no task within {RAY_START_TIMEOUT_S:g} s of starting; see its logs "
            "under /tmp/ray/session_latest/logs"
        ) from None
    except BaseException:
        ray.shutdown()
        raise
    if exposed:
        ray.shutdown()
        where = "; ".join(
            f"{s} (pid {pid}) on {addr} ({proto}{', every interface' if _anywhere(addr) else ''})"
            for s, pid, proto, addr in exposed
        )
        raise RayListensOnNetwork(
            f"the local Ray (ray {ray.__version__}) listens beyond this machine, not only on "
            f"127.0.0.1/::1: {where}. It has been shut down before any job ran. Run with "
            "--ray-allow-network (sweep(..., allow_network=True)) to accept that on a network you "
            "trust, or run on a cluster you secured (--address)",
            exposed,
        )


def _ray_ready() -> int:
    """The trivial task :func:`start_local_ray` runs first, so that a worker exists."""
    return os.getpid()


class _loopback_node_ip:
    """While Ray starts here: ``ray._private.ray_constants.ENABLE_RAY_CLUSTER`` false, so that
    Ray keeps the node address 127.0.0.1 it is given (``services.get_node_ip_address`` answers
    loopback, the value ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` gives it at import); the GCS, the
    raylet, the agents and the workers are started with that address and bind to it. Put back
    afterwards. A Ray without that constant is left alone (the listener check then tells)."""

    _MISSING = object()

    def __enter__(self):
        try:
            from ray._private import ray_constants
        except ImportError:  # pragma: no cover - a Ray without the module
            self._mod = None
            return self
        self._mod = ray_constants
        self._old = getattr(ray_constants, "ENABLE_RAY_CLUSTER", self._MISSING)
        ray_constants.ENABLE_RAY_CLUSTER = False
        return self

    def __exit__(self, *exc):
        if self._mod is not None:
            if self._old is self._MISSING:
                del self._mod.ENABLE_RAY_CLUSTER
            else:
                self._mod.ENABLE_RAY_CLUSTER = self._old
        return False


def _psutil():
    """psutil: Ray ships it (``ray/thirdparty_files``, on the path once ``ray`` is imported)."""
    import importlib

    import ray  # noqa: F401  (puts Ray's thirdparty_files on sys.path)

    return importlib.import_module("psutil")


def _listening(proc) -> set[tuple[str, str]]:
    """A process's listening TCP and bound, unconnected UDP sockets, as ``(protocol, address)``."""
    import socket

    psutil = _psutil()
    conns = getattr(proc, "net_connections", None) or proc.connections  # psutil < 6: connections
    found = set()
    for c in conns(kind="inet"):
        if c.type == socket.SOCK_STREAM and c.status == psutil.CONN_LISTEN:
            proto = "TCP"
        elif c.type == socket.SOCK_DGRAM and not c.raddr:
            proto = "UDP"
        else:
            continue
        ip, port = c.laddr[0], c.laddr[1]
        found.add((proto, f"[{ip}]:{port}" if ":" in ip else f"{ip}:{port}"))
    return found


def _ray_listeners(driver_before: set = frozenset()) -> list[tuple[str, int, str, str]]:
    """``(service, pid, protocol, address)`` of every listening socket of this driver's local Ray:
    the processes Ray's node records (GCS, raylet, monitor, log monitor, dashboard) and their
    descendants (the raylet's agents and workers), and this driver's sockets not among
    ``driver_before`` (those Ray opened in it). Without Ray's record: the driver's descendants."""
    import ray

    psutil = _psutil()
    me = psutil.Process()
    try:
        recorded = ray._private.worker._global_node.all_processes  # {service: [ProcessInfo]}
        roots = [info.process.pid for infos in recorded.values() for info in infos]
    except AttributeError:  # pragma: no cover - another Ray's internals
        roots = []
    procs: dict[int, object] = {}
    for pid in roots or [me.pid]:
        try:
            p = psutil.Process(pid)
            procs.setdefault(pid, p)
            for c in p.children(recursive=True):
                procs.setdefault(c.pid, c)
        except psutil.NoSuchProcess:
            continue
    procs[me.pid] = me
    out = []
    for pid, p in sorted(procs.items()):
        try:
            name = _service_name(p)
            socks = _listening(p)
        except psutil.NoSuchProcess:
            continue
        except psutil.AccessDenied:
            out.append((f"pid {pid}", pid, "?", "unknown (its sockets cannot be read)"))
            continue
        if pid == me.pid:
            socks -= set(driver_before)
        out += [(name, pid, proto, addr) for proto, addr in sorted(socks)]
    return out


def _service_name(p) -> str:
    """A Ray process's name: its own (``gcs_server``, ``raylet``, ``ray::IDLE``,
    ``ray::RuntimeEnvAgent``), a Python service's script (``dashboard``, ``monitor``), or
    ``driver`` for this process."""
    if p.pid == os.getpid():
        return "driver"
    name = p.name()
    if name.startswith("python"):
        script = next((a for a in p.cmdline()[1:] if a.endswith(".py")), None)
        if script:
            return Path(script).stem
    return name


def _loopback(address: str) -> bool:
    """An ``ip:port`` (``[ip]:port`` for IPv6) on 127.0.0.0/8 or ::1 (or ::ffff:127.x.y.z)."""
    import ipaddress

    host = address.rpartition(":")[0].strip("[]").split("%")[0]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def _anywhere(address: str) -> bool:
    """An ``ip:port`` on the unspecified address (0.0.0.0 or ::): every interface."""
    return address.rpartition(":")[0].strip("[]") in ("0.0.0.0", "::")


def connect_ray(address: str) -> None:
    """``ray.init`` on the cluster at ``address`` (``host:port``, ``ray://host[:port]`` or
    ``auto``), bounded: the address Ray would connect to (``auto`` resolved as Ray resolves it) is
    first reached by a plain TCP connection within :data:`RAY_CONNECT_TIMEOUT_S` (Ray 2.61 retries
    an unreachable GCS address for many minutes, and SIGTERM does not stop it), and Ray's own
    retries are cut to one attempt (``RAY_gcs_server_port_wait_time_s``, unless set) for an
    address that accepts the connection but is no Ray. :class:`RayUnreachable` names the address
    and what to check."""
    import socket

    import ray

    target = ray_target(address)
    if target is not None:
        try:
            with socket.create_connection(target, timeout=RAY_CONNECT_TIMEOUT_S):
                pass
        except OSError as e:
            hp = _hostport(*target)
            seen = "" if hp in address else f" (Ray connects to it as {hp})"
            why = (
                f"timed out after {RAY_CONNECT_TIMEOUT_S:g} s"
                if isinstance(e, TimeoutError)
                else f"failed: {e.strerror or e}"
            )
            raise RayUnreachable(
                f"no Ray cluster answers at {address!r}{seen}: a TCP connection to it {why}. "
                f"{_CHECK_CLUSTER}, and that no firewall blocks the port"
            ) from None
    env = os.environ
    set_wait = "RAY_gcs_server_port_wait_time_s" not in env
    if set_wait:
        env["RAY_gcs_server_port_wait_time_s"] = "1"
    try:
        ray.init(address=address, log_to_driver=False)
    except ConnectionError as e:
        raise RayUnreachable(f"no Ray cluster answers at {address!r}: {e}. {_CHECK_CLUSTER}") from e
    finally:
        if set_wait:
            env.pop("RAY_gcs_server_port_wait_time_s", None)


_CHECK_CLUSTER = (
    "Check that the cluster is up (ray status on its head) and that the address is its GCS "
    "(HEAD:6379) or Ray Client (ray://HEAD:10001) address"
)


def _hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def ray_target(address: str) -> tuple[str, int] | None:
    """``(host, port)`` that ``ray.init(address)`` connects to, or None when it is not known here
    (``auto`` with no cluster found, an address Ray will refuse itself)."""
    if address.startswith("ray://"):
        host, sep, port = address[len("ray://") :].partition("/")[0].rpartition(":")
        if not sep:
            host, port = port, "10001"  # Ray Client's default port
        return (host.strip("[]"), int(port)) if port.isdigit() and host else None
    try:
        from ray._private import services

        if address == "auto":
            found = services.get_ray_address_from_environment("auto", None)
            if not found or found == "auto":
                return None
            if found.startswith("ray://"):
                return ray_target(found)
            address = found
        address = services.canonicalize_bootstrap_address(address) or ""
    except Exception:  # Ray's own resolution fails: ray.init reports it
        return None if address == "auto" else _split(address)
    return _split(address)


def _split(address: str) -> tuple[str, int] | None:
    host, sep, port = address.rpartition(":")
    return (host.strip("[]"), int(port)) if sep and host and port.isdigit() else None


def _pool_run(todo: list[Job], out: Path, workers: int, finished) -> None:
    """Run ``todo`` in batches (:func:`batches`) on ``workers`` forked worker processes
    (:func:`pool_map` of :func:`run_batch`)."""
    import functools

    def done(batch, records):
        for j, rec in zip(batch, records):
            finished(j, rec)

    todo_batches = batches(todo, workers)
    pool_map(
        functools.partial(run_batch, out_dir=str(out)), todo_batches, min(workers, len(todo_batches)), done
    )


def pool_map(fn: Callable, items: list, workers: int, finished: Callable) -> None:
    """Call ``fn(item)`` for every item on ``workers`` forked worker processes, ``finished(item,
    result)`` in this process as each returns. One item is handed to an idle worker at a time over
    its own pipe (so an interrupted run has nothing queued to cancel, and no lock is shared that a
    killed worker could leave held: ``multiprocessing.Pool.terminate`` deadlocks on the task
    queue's lock when a worker died holding it, as a SIGTERM to the process group does). Workers
    ignore SIGINT and die with this process. Any exception (Ctrl-C, SIGTERM, an item's error, a
    worker that died) kills every worker at once and goes on to the caller. The sweep's episodes
    and the tuning's trials run on it."""
    import multiprocessing
    from multiprocessing.connection import wait

    ctx = multiprocessing.get_context("fork")
    pool: list[_Worker] = []
    try:
        for _ in range(min(workers, len(items))):
            pool.append(_Worker(ctx, fn))
        pending, idle, busy = list(reversed(items)), list(pool), {}
        while pending or busy:
            while pending and idle:
                w = idle.pop()
                w.give(pending.pop())
                busy[w.conn] = w
                fault_point("submitted")
            for conn in wait(list(busy)):
                w = busy.pop(conn)
                finished(w.item, w.result())
                idle.append(w)
        for w in pool:
            w.stop()
    except BaseException:
        for w in pool:
            w.kill()
        raise
    finally:
        for w in pool:
            w.join()


class _Worker:
    """A forked worker calling ``fn`` on the items it is sent over its pipe (:func:`pool_map`)."""

    def __init__(self, ctx, fn: Callable):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_loop, args=(child, fn, os.getpid()), daemon=True)
        self.proc.start()
        child.close()  # the worker's death then reads as EOF here
        self.item = None

    def give(self, item) -> None:
        self.item = item
        self.conn.send(item)

    def result(self):
        try:
            kind, value = self.conn.recv()
        except EOFError:
            self.proc.join(5)
            raise RuntimeError(
                f"the worker running {_label(self.item)} (pid {self.proc.pid}) died "
                f"(exit code {self.proc.exitcode}) before reporting"
            ) from None
        if kind == "error":
            raise value
        return value

    def stop(self) -> None:
        self.conn.send(None)

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()

    def join(self) -> None:
        self.proc.join(10)
        if self.proc.is_alive():  # pragma: no cover - a worker that ignores its stop
            self.proc.kill()
            self.proc.join()
        self.conn.close()


def _label(item) -> str:
    if isinstance(item, list) and item and hasattr(item[0], "stem"):  # a batch of jobs
        return ", ".join(j.stem for j in item[:3]) + (f" and {len(item) - 3} more" if len(item) > 3 else "")
    return getattr(item, "stem", None) or repr(item)[:200]


def _worker_loop(conn, fn: Callable, parent: int) -> None:
    _worker_init(parent)
    while True:
        try:
            item = conn.recv()
        except EOFError:  # the parent is gone
            return
        if item is None:
            return
        try:
            reply = ("ok", fn(item))
        except BaseException as e:
            import traceback

            reply = ("error", e)
            try:
                import pickle

                pickle.dumps(e)
            except Exception:
                reply = ("error", RuntimeError(f"{_label(item)}: {traceback.format_exc()}"))
        conn.send(reply)


class sigterm_raises:
    """Within the block (main thread only), SIGTERM raises ``SystemExit(143)`` so that the sweep
    stops as on Ctrl-C: the pool ended, the lock released; the previous handler is restored."""

    def __enter__(self):
        import signal
        import threading

        self._old = None
        if threading.current_thread() is threading.main_thread():

            def handler(signum, frame):
                raise SystemExit(128 + signum)

            self._old = signal.signal(signal.SIGTERM, handler)
        return self

    def __exit__(self, *exc):
        import signal

        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
        return False


def _recover_log(out: Path, complete: list[Job]) -> None:
    """Add a line to the run log for every complete result it lacks (its process was killed
    between the JSON and the log line), so that the log holds each complete result once."""
    logged = set()
    path = out / RUN_LOG
    if path.is_file():
        text = path.read_text(errors="replace")
        if text and not text.endswith("\n"):  # a line cut by a kill: end it, so the next stands alone
            with open(path, "a") as fh:
                fh.write("\n")
        for line in text.splitlines():
            try:
                logged.add(json.loads(line)["stem"])
            except (ValueError, KeyError, TypeError):  # a line cut by a kill mid-write: not a record
                continue
    for j in complete:
        if j.stem not in logged:
            log_finished(out, j, load_record(out, j), recovered=True)


def _lock(out: Path) -> int:
    """Take the directory's sweep lock (an fd, inherited by forked workers) or raise SweepLocked."""
    import fcntl

    path = out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = path.read_text().strip() or "?"
        os.close(fd)
        raise SweepLocked(
            f"{out}: another sweep (pid {holder}) or its workers still run on this directory; "
            "wait for them to end (or end them) and run again"
        ) from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    return fd


def _worker_init(parent: int) -> None:
    """In each forked worker: leave SIGINT to the parent, and die with it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1 (Linux)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


def load_record(out_dir: str | Path, job: Job) -> dict | None:
    """The job's stored record (strict JSON), or None when there is none."""
    from auv_marl.validation import json_load

    p = Path(out_dir) / f"{job.stem}.json"
    return json_load(p) if p.is_file() else None


def load_records(out_dir: str | Path, jobs: Iterable[Job]) -> list[dict]:
    """The stored records of ``jobs`` that have one, in order (after a :func:`sweep`, every one is
    proven by its npz: :func:`is_complete`)."""
    return [r for j in jobs if (r := load_record(out_dir, j)) is not None]
