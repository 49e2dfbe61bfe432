"""Deterministic fault injection for the sweep, tuning and training machinery (the reliability
tests, ``make test-faults`` and ``make stress``).

With ``AUV_MARL_FAULT=<point>:<SIGNAL>:<target>[@<k>]`` in the environment, the process that
reaches the named point of a sweep for the k-th time (default the first; counted across all the
sweep's processes) sends the signal to the sweep's parent alone (``parent``) or to its whole
process group (``group``, as Ctrl-C in a terminal does), then waits for the signal's effect.
Without the variable every point is a no-op costing one dictionary lookup.

``AUV_MARL_FAULT_DIR`` names a directory for the occurrence counter (one file created with
``O_EXCL`` per occurrence, so the count is exact between processes); without it the fault fires
at every occurrence.

=================  ==============================================================================
Point              Where
=================  ==============================================================================
``submitted``      In the sweep's parent, right after a job was handed to a worker (``-j 1``:
                   right before the parent runs it).
``done_unlogged``  In the process that ran the job: its npz and JSON landed, its line in the run
                   log not yet written.
``mid_npz``        Half of the npz's bytes written to its temporary file.
``npz_json``       The npz renamed to its final name, the JSON not yet written.
``ray_task``       In a Ray task, its episode run, its result not yet returned to the driver.
``tune_ask``       Inside a tuning trial's ``study.ask`` (the sampler drawing a parameter).
``tune_evaluate``  A tuning trial's evaluation starting (in a trial worker with ``-j 2``).
``tune_tell``      Inside a batch's tells: a trial told to the study, the batch's line unwritten.
``tune_journal``   Half of a batch's journal line written.
``tune_told``      A batch's journal line landed, the next batch not yet asked.
``train_rollout``  A training rollout started (a checkpoint of its start may have been written).
``train_ckpt``     Half of a training checkpoint's bytes written to its temporary file.
=================  ==============================================================================

Targets: ``parent`` (the sweep's parent), ``group`` (its process group), ``self`` (the process
that reached the point: a Ray worker dying mid-task, which Ray retries). At ``ray_task`` use
``self``: a Ray worker does not know the sweep's parent (``parent`` would be itself), and a local
Ray's workers share the driver's process group.
"""

from __future__ import annotations

import os
import signal
import sys
import time

__all__ = ["ENV_VAR", "DIR_VAR", "POINTS", "SIGNALS", "TARGETS", "fault_point", "set_sweep_parent"]

ENV_VAR = "AUV_MARL_FAULT"
DIR_VAR = "AUV_MARL_FAULT_DIR"
POINTS = (
    "submitted",
    "done_unlogged",
    "mid_npz",
    "npz_json",
    "ray_task",
    "tune_ask",
    "tune_evaluate",
    "tune_tell",
    "tune_journal",
    "tune_told",
    "train_rollout",
    "train_ckpt",
)
SIGNALS = ("SIGINT", "SIGTERM", "SIGKILL")
TARGETS = ("parent", "group", "self")
#: how long a process that signalled waits for the signal's effect before giving up loudly
_WAIT_S = 120.0

_sweep_parent: int | None = None


def set_sweep_parent(pid: int) -> None:
    """Record the sweep's parent (forked workers inherit it)."""
    global _sweep_parent
    _sweep_parent = pid


def parse(spec: str) -> tuple[str, int, str, int]:
    """``(point, signal number, target, occurrence)`` of a fault spec; ValueError naming the part."""
    head, _, k = spec.partition("@")
    parts = head.split(":")
    if len(parts) != 3:
        raise ValueError(f"{ENV_VAR}={spec!r}: expected <point>:<SIGNAL>:<target>[@<k>]")
    point, sig, target = parts
    if point not in POINTS:
        raise ValueError(f"{ENV_VAR}: unknown point {point!r}; points: {', '.join(POINTS)}")
    if sig not in SIGNALS:
        raise ValueError(f"{ENV_VAR}: unknown signal {sig!r}; signals: {', '.join(SIGNALS)}")
    if target not in TARGETS:
        raise ValueError(f"{ENV_VAR}: unknown target {target!r}; targets: {', '.join(TARGETS)}")
    if k and not (k.isdigit() and int(k) >= 1):
        raise ValueError(f"{ENV_VAR}: occurrence {k!r} must be a positive integer")
    return point, int(getattr(signal, sig)), target, int(k or 1)


def _occurrence(point: str) -> int | None:
    """This occurrence's number (1, 2, ...) among every process of the sweep, or None uncounted."""
    d = os.environ.get(DIR_VAR)
    if not d:
        return None
    i = 1
    while True:
        try:
            os.close(os.open(os.path.join(d, f"{point}.{i}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return i
        except FileExistsError:
            i += 1


def fault_point(name: str) -> None:
    """Fire the configured fault if this is its point and occurrence; see the module docstring."""
    spec = os.environ.get(ENV_VAR)
    if not spec:
        return
    point, signum, target, k = parse(spec)
    if point != name:
        return
    n = _occurrence(point)
    if n is not None and n != k:
        return
    parent = _sweep_parent if _sweep_parent is not None else os.getpid()
    print(f"fault injection: {spec} in pid {os.getpid()}", file=sys.stderr, flush=True)
    if target == "group":
        os.killpg(os.getpgrp(), signum)
    elif target == "self":
        os.kill(os.getpid(), signum)
    else:
        os.kill(parent, signum)
    # the signal ends this process (or its handler raises here); a worker that signalled its
    # parent is ended by it. Nothing else may happen meanwhile: wait, and say so if nothing came.
    deadline = time.monotonic() + _WAIT_S
    while time.monotonic() < deadline:
        time.sleep(0.05)
    print(f"fault injection: {spec} had no effect on pid {os.getpid()}", file=sys.stderr, flush=True)
    os._exit(99)
