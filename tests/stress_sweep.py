"""Randomised kill-and-rerun stress of the sweep (``make stress``; not part of the suite).

Each trial draws ``-j`` (1 or 2) and either an injected fault (a random point, signal, target and
occurrence 1-4) or a signal sent from outside at a random moment (0.2-6 s after the start, to the
parent or its process group), then reruns and checks (:func:`tests.sweep_trials.trial`). Prints
the counts; exits 1 if any trial lost a result, ran an episode twice, left a process behind or a
temporary file.

    python -m tests.stress_sweep --trials 40 --seed 0
"""

from __future__ import annotations

import argparse
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

from auv_marl.experiments import faults

from .sweep_trials import reference_metrics, trial


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    totals = dict(trials=0, failed=0, lost=0, twice=0, recomputed_complete=0, left_behind=0, tmp_left=0)
    interrupted = finished_anyway = 0
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="auv-marl-stress-") as tmp:
        tmp = Path(tmp)
        reference = reference_metrics(tmp / "clean")
        for i in range(args.trials):
            workers = rng.choice((1, 2))
            d = tmp / f"t{i}"
            d.mkdir()
            if rng.random() < 0.5:
                spec = (
                    f"{rng.choice(faults.POINTS)}:{rng.choice(faults.SIGNALS)}:"
                    f"{rng.choice(faults.TARGETS)}@{rng.randint(1, 4)}"
                )
                o = trial(d, workers, reference, fault=spec)
            else:
                sig = rng.choice((signal.SIGINT, signal.SIGTERM, signal.SIGKILL))
                o = trial(
                    d, workers, reference, kill_after=(rng.uniform(0.2, 6.0), sig, rng.choice(faults.TARGETS))
                )
            totals["trials"] += 1
            totals["failed"] += not o.ok
            for k in ("lost", "twice", "recomputed_complete", "tmp_left"):
                totals[k] += getattr(o, k)
            totals["left_behind"] += len(o.left_behind)
            if o.first_rc == 0:
                finished_anyway += 1  # the sweep ended before the signal (or the fault's occurrence)
            else:
                interrupted += 1
            status = "ok" if o.ok else "FAILED"
            print(
                f"{i:3d} -j {workers} {o.fault:<45} rc={o.first_rc:<4} complete before rerun "
                f"{o.complete_before}/4  {status}",
                flush=True,
            )
            if not o.ok:
                print(
                    f"    first stderr: {o.first_stderr[-400:]!r}\n"
                    f"    rerun stderr: {o.rerun_stderr[-400:]!r}"
                )
    print(
        f"\n{totals['trials']} trials in {time.monotonic() - t0:.0f} s: {interrupted} interrupted, "
        f"{finished_anyway} finished before the signal; failed {totals['failed']}; results lost "
        f"{totals['lost']}, episodes run twice {totals['twice']}, complete results recomputed "
        f"{totals['recomputed_complete']}, processes left behind {totals['left_behind']}, "
        f"temporary files left {totals['tmp_left']}"
    )
    return 1 if totals["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
