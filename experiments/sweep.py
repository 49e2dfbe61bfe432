"""Sweeps: many (scenario, method, seed) episodes, resumable, in a local process pool.

Each job is a plain function call that returns plain data (:func:`run_job`), so the same jobs run
unchanged as Ray tasks when one machine is not enough. A job's result is complete when its JSON
(written last, atomically) proves its ``.npz`` whole (:func:`is_complete`); rerunning a sweep skips
complete jobs and recomputes missing, truncated or corrupt ones. An interrupted sweep loses at most
the jobs in flight.

Stopping and overlapping: with ``workers > 1`` the jobs run in a ``multiprocessing`` pool of
``fork``-ed workers (the start method pinned: Python 3.14 changes the default). Ctrl-C or SIGTERM
stops the sweep at once: no pending job starts, the jobs in flight are ended (their half-written
temporary files are removed by the next sweep), no process is left behind, and the exception goes
on to the caller. Workers ignore SIGINT (the parent decides) and die with their parent
(``PR_SET_PDEATHSIG``, checked against ``getppid`` after it is set, since the signal is tied to
the thread that forked them). A sweep holds an ``flock`` on ``.sweep.lock`` in its directory, which
its workers inherit and the kernel releases only when every holder has exited: a second sweep on the
same directory is refused (:class:`SweepLocked`, naming the pid), even while orphans of a killed
sweep still run, so nothing runs twice.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["Job", "run_job", "is_complete", "sweep", "load_records", "RUN_LOG", "LOCK_FILE", "SweepLocked"]

#: One line per episode actually run (appended by the worker that ran it), for auditing resumption.
RUN_LOG = "runs.log.jsonl"
#: The lock a running sweep holds on its directory.
LOCK_FILE = ".sweep.lock"


class SweepLocked(RuntimeError):
    """Another sweep (or the workers of a killed one) still runs on the directory."""


@dataclass(frozen=True)
class Job:
    scenario: str
    method: str
    seed: int
    duration: float | None = None
    """Override of the scenario's duration, s (``--quick``)."""

    @property
    def stem(self) -> str:
        d = "" if self.duration is None else f"__{self.duration:g}s"
        s = self.scenario
        if s.endswith(".toml"):  # a scenario file: its stem plus a digest of its path
            import hashlib

            s = f"{Path(s).stem}-{hashlib.sha1(str(Path(s).resolve()).encode()).hexdigest()[:8]}"
        return f"{s}__{self.method}__seed{self.seed}{d}"


def _scenario(job: Job):
    from auv_marl.scenarios import load_scenario

    sc = load_scenario(job.scenario)
    return sc if job.duration is None else sc.replace(duration=job.duration)


def run_job(job: Job, out_dir: str) -> dict:
    """Run one episode, store it, return its record without the config (picklable, small)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from auv_marl.experiments.runner import run_episode, save_run

    traj, record = run_episode(_scenario(job), job.method, job.seed)
    record["job"] = asdict(job)
    save_run(out_dir, job.stem, traj, record)
    log_finished(out_dir, job, record)
    return {k: v for k, v in record.items() if k != "config"}


def log_finished(out_dir: str | Path, job: Job, record: dict) -> None:
    """Append the episode to ``RUN_LOG`` from the process that finished it, right after its JSON
    landed: one short line in one O_APPEND write (atomic between processes), so the log is an
    exact record of the episodes that finished even when the sweep's parent dies first."""
    line = json.dumps(
        {"stem": job.stem, "wall_time_s": record.get("wall_time_s"), "time": time.time(), "pid": os.getpid()}
    )
    fd = os.open(Path(out_dir) / RUN_LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (line + "\n").encode())
    finally:
        os.close(fd)


NEEDED = frozenset({"t", "eta", "nu", "z1", "z2", "trig", "tau", "tau_d", "lumped"})
"""Arrays every stored run has."""


def is_complete(out_dir: str | Path, job: Job) -> bool:
    """The job's JSON parses and names it, and proves its npz whole: the npz's SHA-256 is the one
    the JSON recorded (a file copied from another job, cut short or with a flipped byte is not),
    and every member decompresses to the recorded shape. Anything else -- a missing file, an old
    record without the digest, any decoding error -- means "not complete, recompute"."""
    from .runner import file_digest

    d = Path(out_dir)
    js, npz = d / f"{job.stem}.json", d / f"{job.stem}.npz"
    if not (js.is_file() and npz.is_file()):
        return False
    try:
        rec = json.loads(js.read_text())
        if not isinstance(rec, dict) or rec.get("job") != asdict(job) or "metrics" not in rec:
            return False
        meta = rec.get("npz")
        if not isinstance(meta, dict) or meta.get("sha256") != file_digest(npz):
            return False
        shapes = meta.get("shapes")
        with np.load(npz) as z:
            if not NEEDED <= set(z.files) or set(z.files) != set(shapes):
                return False
            return all(list(z[k].shape) == shapes[k] for k in z.files)  # decompresses every member
    except Exception:  # any decoding or reading error: recompute (zlib.error, BadZipFile, ...)
        return False


def sweep(
    jobs: Iterable[Job],
    out_dir: str | Path,
    workers: int = 1,
    progress: Callable[[Job, dict | None], None] | None = None,
) -> tuple[list[dict], int]:
    """Run every job whose result is not complete; returns (records of all jobs, episodes run)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.tmp"):  # left by a process killed mid-write
        stale.unlink(missing_ok=True)
    jobs = list(dict.fromkeys(jobs))
    todo = [j for j in jobs if not is_complete(out, j)]
    done_before = [j for j in jobs if j not in set(todo)]
    for j in done_before:
        if progress:
            progress(j, None)
    ran = 0

    def finished(job, rec):  # the worker has logged it already
        nonlocal ran
        ran += 1
        if progress:
            progress(job, rec)

    lock = _lock(out)
    try:
        if workers <= 1 or len(todo) <= 1:
            for j in todo:
                finished(j, run_job(j, str(out)))
        else:
            import multiprocessing

            ctx = multiprocessing.get_context("fork")
            pool = ctx.Pool(min(workers, len(todo)), initializer=_worker_init, initargs=(os.getpid(),))
            try:
                for job, rec in pool.imap_unordered(_run_job_pair, [(j, str(out)) for j in todo]):
                    finished(job, rec)
                pool.close()
            except BaseException:
                pool.terminate()  # pending jobs never start, the ones in flight are ended
                raise
            finally:
                pool.join()
    finally:
        os.close(lock)
    return load_records(out, jobs), ran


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


def _run_job_pair(args):
    job, out = args
    return job, run_job(job, out)


def load_records(out_dir: str | Path, jobs: Iterable[Job]) -> list[dict]:
    out = Path(out_dir)
    recs = []
    for j in jobs:
        p = out / f"{j.stem}.json"
        if p.is_file():
            recs.append(json.loads(p.read_text()))
    return recs
