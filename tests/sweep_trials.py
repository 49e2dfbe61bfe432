"""Kill-and-rerun trials of a small ``auv-marl compare`` sweep, shared by the fault-injection tests
(``tests/test_sweep_faults.py``, deterministic) and the randomised stress harness
(``python -m tests.stress_sweep``, ``make stress``).

A trial starts the sweep in a session of its own (so a signal to its process group reaches the
sweep and nothing else), ends it by an injected fault (:mod:`auv_marl.experiments.faults`) or by a
signal from outside at a chosen moment, waits for every process of the session to be gone, reruns
the sweep to completion, and checks what a user relies on: 0 results lost (every job complete,
each equal to a clean run's), 0 episodes run twice (every complete result has one line in the run
log, and no result complete before the rerun was recomputed), 0 processes left behind, every
damaged or half-written file recomputed or removed.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from auv_marl.experiments.faults import DIR_VAR, ENV_VAR
from auv_marl.experiments.sweep import RUN_LOG, Job, is_complete, sweep

REPO = Path(__file__).resolve().parents[1]
SCENARIO, METHOD, SEEDS, DURATION = "paper_wc1", "pd", 4, 0.5
JOBS = [Job(SCENARIO, METHOD, k, DURATION) for k in range(SEEDS)]
#: generous bound for a process to end after the signal that ends it (never reached when it works)
GONE_S = 60.0


def base_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (ENV_VAR, DIR_VAR)}
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    return env


def _default_signals() -> None:  # CI starts the suite with SIGINT ignored; the sweep must not inherit it
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def compare_cmd(out: Path, workers: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "auv_marl.experiments.cli",
        "compare",
        "-s",
        SCENARIO,
        "-m",
        METHOD,
        "--seeds",
        str(SEEDS),
        "--duration",
        str(DURATION),
        "-j",
        str(workers),
        "-o",
        str(out),
        "-q",
        "--json",
    ]


def session_processes(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[3]) == sid and fields[0] != "Z":  # fields: state, ppid, pgrp, session
            pids.append(int(d.name))
    return pids


def wait_gone(sid: int) -> list[int]:
    """Wait until session ``sid`` has no live process (up to GONE_S); the ones left."""
    deadline = time.monotonic() + GONE_S
    while (left := session_processes(sid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def reference_metrics(tmp: Path) -> dict[str, dict]:
    """Each job's metrics from a clean in-process sweep (what every trial must end with)."""
    records, _ = sweep(JOBS, tmp)
    return {Job(**{**r["job"], "params": r["job"]["params"]}).stem: r["metrics"] for r in records}


def log_counts(runs: Path) -> collections.Counter:
    path = runs / RUN_LOG
    lines = path.read_text().splitlines() if path.is_file() else []
    out = collections.Counter()
    for line in lines:
        try:
            out[json.loads(line)["stem"]] += 1
        except (ValueError, KeyError):
            out["<unreadable line>"] += 1
    return out


@dataclass
class Outcome:
    fault: str
    workers: int
    first_rc: int
    first_stderr: str
    complete_before: int
    lost: int = 0
    twice: int = 0
    recomputed_complete: int = 0
    left_behind: list = field(default_factory=list)
    tmp_left: int = 0
    rerun_rc: int = 0
    rerun_stderr: str = ""
    no_effect: bool = False

    @property
    def ok(self) -> bool:
        return (
            self.lost == 0
            and self.twice == 0
            and self.recomputed_complete == 0
            and not self.left_behind
            and self.tmp_left == 0
            and self.rerun_rc == 0
            and not self.no_effect
        )


def trial(
    tmp: Path, workers: int, reference: dict, fault: str | None = None, kill_after: tuple | None = None
) -> Outcome:
    """One kill-and-rerun trial: ``fault`` (an ``AUV_MARL_FAULT`` spec) or ``kill_after`` =
    (seconds, signal, "parent" | "group") from outside."""
    out = tmp / "cmp"
    runs = out / "runs"
    env = base_env()
    if fault:
        (tmp / "fault").mkdir()
        env.update({ENV_VAR: fault, DIR_VAR: str(tmp / "fault")})
    p = subprocess.Popen(
        compare_cmd(out, workers),
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_default_signals,
    )
    try:
        if kill_after is not None:
            delay, sig, target = kill_after
            try:
                p.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                (os.killpg if target == "group" else os.kill)(p.pid, sig)
        _, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:  # never expected: end the whole session so nothing lingers
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    left = wait_gone(p.pid)
    before = {j.stem: (runs / f"{j.stem}.json").read_bytes() for j in JOBS if is_complete(runs, j)}
    o = Outcome(fault or f"external {kill_after}", workers, p.returncode, err, len(before))
    o.no_effect = "had no effect" in err
    o.left_behind = left
    if left:  # do not rerun over live orphans: the lock would (rightly) refuse it
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return o
    r = subprocess.Popen(
        compare_cmd(out, workers),
        cwd=REPO,
        env=base_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_default_signals,
    )
    _, o.rerun_stderr = r.communicate(timeout=240)
    o.rerun_rc = r.returncode
    o.left_behind = wait_gone(r.pid)
    counts = log_counts(runs)
    for j in JOBS:
        if not is_complete(runs, j):
            o.lost += 1
            continue
        rec = json.loads((runs / f"{j.stem}.json").read_text())
        if rec["metrics"] != reference[j.stem]:
            o.lost += 1  # a result that is not the clean run's is as good as lost
        if counts[j.stem] != 1:
            o.twice += 1
        if j.stem in before and (runs / f"{j.stem}.json").read_bytes() != before[j.stem]:
            o.recomputed_complete += 1
    o.twice += sum(c for s, c in counts.items() if s not in {j.stem for j in JOBS})
    o.tmp_left = len(list(runs.glob(".*.tmp")))
    return o
