"""One tuning procedure for every method, with a real optimiser: a seeded multi-objective
Optuna study (NSGA-II; Deb et al. 2002) per method and action mode, on draws of the ``train``
distribution that the RL methods train on (never on an evaluation scenario).

Objectives, each in its own unit, all minimised (no weighted sum that the start-up transient
would dominate): the steady-state RMS of ‖z1‖ (t >= 10 s, m), the transient integral of ‖z1‖^2
(t < 10 s, m^2 s), the steady-state heading RMS (rad), and the trigger rate (share of steps).
Every trial runs the same :data:`TUNING_SEEDS` draws (20 s episodes) and scores their mean; a
trial whose episode diverges or collides is stopped there and fails (multi-objective studies have
no pruner).

Budget: :data:`TRIALS_PER_DIMENSION` trials per search-space dimension. Trials are asked in
batches of ``jobs``, evaluated in parallel (:func:`~auv_marl.experiments.sweep.pool_map`) and told
in trial order, with the sampler re-seeded from (seed, trial number) for each trial, so a seed
reproduces the study.

Resumable whatever the kill point: the study's record is its journal
(``OUT/<method>.<mode>.seed<seed>.jsonl``, :class:`Journal`), one line per *whole batch* (every
trial's parameters and values), appended in one write and synced after the batch is told. A
resumed study rebuilds the in-memory Optuna study by asking every journalled trial again in the
same order and with the same seeds (the asked parameters must equal the journalled ones, else the
journal is of other code and is refused) and telling it its journalled values, then goes on; a
batch killed anywhere before its line landed (inside ``ask``, during the evaluations, inside
``tell``, half-way through the line) is asked again from the same state, so the resumed study
equals the uninterrupted one, trial for trial. SIGTERM stops it as Ctrl-C does (the trial
workers killed, nothing half-written).

Output: the front and the chosen point go to ``OUT/<method>[.heading].toml``; ``--ship`` (a
developer's step in a source checkout, :func:`ship`) copies them to ``policies/tuned/``, where the
registry reads them, and refuses an installed copy of the package.

The registry's single tuned point is chosen from the Pareto front by one rule for every method
(:data:`CHOICE_RULE`): the lowest steady-state RMS among the front's points with a trigger rate
of at most :data:`TRIGGER_CAP` (time-triggered methods: among all), and re-checked on the held-out
draws :data:`HELDOUT_SEEDS`. The whole front is stored with it.
"""

from __future__ import annotations

import datetime
import json
import math
import os
from pathlib import Path

import numpy as np
import tomli_w

from auv_marl.threads import pin_threads

from .errors import JournalError

__all__ = [
    "SPACES",
    "OBJECTIVES",
    "TUNING_SEEDS",
    "HELDOUT_SEEDS",
    "CHOICE_RULE",
    "evaluate",
    "evaluate_batch",
    "tuning_scenarios",
    "choose",
    "per_period",
    "tune",
    "ship",
    "Journal",
    "JournalError",
]


def _spaces() -> dict[str, dict[str, tuple[str, float, float]]]:
    from auv_marl.policies.registry import SPECS

    return {name: dict(spec.space) for name, spec in SPECS.items() if spec.space}


#: name -> parameter -> (scale, low, high), read from the method registry (one place)
SPACES = _spaces()


#: draws of the ``train`` distribution every trial runs (episode seeds), and the held-out ones
TUNING_SEEDS = (1000, 1001, 1002)
HELDOUT_SEEDS = (2000, 2001, 2002)
TUNING_DURATION = 20.0
TRIALS_PER_DIMENSION = 8
OBJECTIVES = ("steady_rms_z1", "transient_ise_z1", "steady_rms_heading", "trigger_rate")
TRIGGER_CAP = 0.10
CHOICE_RULE = (
    f"lowest steady-state |z1| RMS among the Pareto front's points with a trigger rate <= {TRIGGER_CAP:.0%} "
    "on the tuning draws (every point, for a method triggered every step); re-checked on held-out draws"
)


def tuning_scenarios(seeds=TUNING_SEEDS, mode: str = "moment", duration: float = TUNING_DURATION):
    """The ``train`` draws for ``seeds`` (each from the episode's own scenario stream, as the core
    draws them), shortened to ``duration`` and in action ``mode``."""
    from auv_marl.core import EpisodeStreams
    from auv_marl.distributions import load_distribution

    dist = load_distribution("train")
    return [
        dist.sample(EpisodeStreams.spawn(s).scenario).replace(duration=duration, action_mode=mode)
        for s in seeds
    ]


def _values(traj, scenario) -> tuple[float, ...] | None:
    """One episode's objective values, or None when it diverged or collided."""
    from auv_marl import metrics
    from auv_marl.dynamics import wrap_angle

    if bool(traj.extra.get("diverged", False)) or bool(np.any(traj.collided[1:])):
        return None
    t, z1 = traj.t, traj.z1
    he = wrap_angle(traj.eta[..., 5] - np.asarray(scenario.reference.heading(t))[:, None])
    return (
        float(np.mean(metrics.steady_rms(t, np.linalg.norm(z1, axis=-1)))),
        float(np.mean(np.sum(metrics.transient_ise(t, z1, scenario.dt), axis=1))),
        float(np.mean(metrics.steady_rms(t, he))),
        float(np.mean(traj.trig)),
    )


def evaluate_batch(
    method: str, trials: list[dict], seeds=TUNING_SEEDS, mode: str = "moment", duration=TUNING_DURATION
) -> list[tuple[float, ...] | None]:
    """Each trial's (parameters') mean objective values over the draws, or None for a trial with a
    failed episode (diverged or collided): every trial's every draw in one batched rollout
    (:func:`~auv_marl.experiments.runner.rollout_batch`; a trial's values are the same run alone)."""
    from auv_marl.experiments.runner import rollout_batch
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build_batch

    pin_threads()
    draws = tuning_scenarios(seeds, mode, duration)
    if not trials:
        return []
    n = draws[0].n_agents
    scs = [sc for _ in trials for sc in draws]
    rows = [p for p in trials for _ in draws for _ in range(n)]
    policy = build_batch(method, draws[0], FormationEnv(draws[0]).layout, len(rows), rows)
    trajs = rollout_batch(scs, policy, [s for _ in trials for s in seeds])
    out = []
    for t in range(len(trials)):
        vals = [_values(tr, sc) for tr, sc in zip(trajs[t * len(draws) : (t + 1) * len(draws)], draws)]
        ok = all(v is not None and all(math.isfinite(x) for x in v) for v in vals)
        out.append(tuple(float(x) for x in np.mean(vals, axis=0)) if ok else None)
    return out


def evaluate(method: str, params: dict, seeds=TUNING_SEEDS, mode: str = "moment", duration=TUNING_DURATION):
    """Mean objective values over the draws, or None if any episode failed."""
    return evaluate_batch(method, [dict(params)], seeds, mode, duration)[0]


def distributions(space) -> dict:
    import optuna

    out = {}
    for name, (scale, lo, hi) in space.items():
        if scale == "pow2":  # a sampling period: one of the powers of two from lo to hi
            out[name] = optuna.distributions.CategoricalDistribution(
                [2**k for k in range(int(math.log2(lo)), int(math.log2(hi)) + 1)]
            )
        else:
            out[name] = optuna.distributions.FloatDistribution(lo, hi, log=(scale == "log"))
    return out


def per_period(trials: list[dict]) -> dict[str, dict]:
    """A periodic baseline's gains for each sampling period: among the complete trials at that
    period (``trig.every``), the one with the lowest steady-state RMS (the period's own front
    point under :data:`CHOICE_RULE`'s criterion)."""
    best: dict[int, dict] = {}
    for t in trials:
        P = int(t["params"]["trig.every"])
        if P not in best or t["values"]["steady_rms_z1"] < best[P]["values"]["steady_rms_z1"]:
            best[P] = t
    return {str(P): best[P] for P in sorted(best)}


def choose(front: list[dict], every_step: bool) -> dict:
    """The registry's point from the front by :data:`CHOICE_RULE`."""
    pool = front if every_step else [p for p in front if p["values"]["trigger_rate"] <= TRIGGER_CAP]
    if not pool:  # no point under the cap: the sparsest one
        return min(front, key=lambda p: p["values"]["trigger_rate"])
    return min(pool, key=lambda p: p["values"]["steady_rms_z1"])


class Journal:
    """A tuning study's record: a header line naming the study, then one JSON line per batch of
    trials (``{"first": n, "trials": [{"params": {...}, "values": [...] | null}, ...]}``, null for
    a failed trial), each appended in one ``write`` and synced. A last line cut short by a kill is
    dropped on opening (its batch was not finished); any other damage is a :class:`JournalError`."""

    def __init__(self, path: Path, header: dict):
        from auv_marl.validation import json_loads

        self.path = Path(path)
        self.batches: list[dict] = []
        if self.path.exists():
            data = self.path.read_bytes()
            if data and not data.endswith(b"\n"):  # a line cut by a kill: its batch never landed
                data = data[: data.rfind(b"\n") + 1]
                with open(self.path, "r+b") as fh:
                    fh.truncate(len(data))
            lines = data.decode("utf-8", errors="strict").splitlines() if data else []
            rows = [json_loads(line, f"{self.path}, line {i + 1}") for i, line in enumerate(lines)]
            if rows and rows[0] != {"study": header}:
                raise JournalError(
                    f"{self.path}: the journal of another study ({rows[0].get('study')!r}); this run is "
                    f"{header!r}: use another output directory, or delete the journal to start over"
                )
            self.batches = rows[1:]
            for i, b in enumerate(self.batches):
                if not (isinstance(b, dict) and isinstance(b.get("trials"), list) and "first" in b):
                    raise JournalError(f"{self.path}, line {i + 2}: not a batch of trials")
        if not self.batches and not (self.path.exists() and self.path.stat().st_size):
            self._append({"study": header})

    def _append(self, row: dict) -> None:
        from .faults import fault_point

        data = (json.dumps(row, allow_nan=False, sort_keys=True) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            half = len(data) // 2
            os.write(fd, data[:half])
            fault_point("tune_journal")
            os.write(fd, data[half:])
            os.fsync(fd)
        finally:
            os.close(fd)

    def append_batch(self, first: int, trials: list[dict]) -> None:
        row = {"first": first, "trials": trials}
        self._append(row)
        self.batches.append(row)


def _sampler(seed: int, k: int, population: int):
    """Trial ``k``'s sampler: NSGA-II seeded by (seed, k); a fault point inside its ask."""
    import optuna

    from .faults import fault_point

    class Sampler(optuna.samplers.NSGAIISampler):
        def sample_relative(self, study, trial, search_space):
            fault_point("tune_ask")
            return super().sample_relative(study, trial, search_space)

        def sample_independent(self, study, trial, name, dist):
            fault_point("tune_ask")
            return super().sample_independent(study, trial, name, dist)

    return Sampler(
        population_size=population, seed=int(np.random.SeedSequence([seed, k]).generate_state(1)[0])
    )


def _evaluate_trial(args):
    """A share of a batch's trials (``evaluate_batch``'s arguments), with its fault point."""
    from .faults import fault_point

    fault_point("tune_evaluate")
    return evaluate_batch(*args)


def _evaluate_numbered(item):
    return _evaluate_trial(item[1])


def tune(
    method: str,
    budget: int | None = None,
    seed: int = 0,
    jobs: int = 1,
    mode: str = "moment",
    out_dir: Path | str = "results/tuning",
    seeds=TUNING_SEEDS,
    heldout=HELDOUT_SEEDS,
    duration: float = TUNING_DURATION,
    progress=None,
) -> dict:
    """Run (or resume) the method's study in ``out_dir`` (its journal, and the front and chosen
    point as ``<method>[.heading].toml``); returns the result. Nothing is written elsewhere:
    :func:`ship` puts the result where the registry reads it."""
    import time

    import optuna
    from optuna.trial import TrialState

    from auv_marl.policies.registry import METHODS, SPECS, tuned_file
    from auv_marl.validation import integer

    from .faults import fault_point, set_sweep_parent
    from .sweep import pool_map, sigterm_raises

    if method not in SPACES:
        raise ValueError(f"unknown method {method!r}; tunable methods: {', '.join(SPACES)}")
    if mode not in ("moment", "heading"):
        raise ValueError(f"mode: 'moment' or 'heading', got {mode!r}")
    space = SPACES[method]
    budget = TRIALS_PER_DIMENSION * len(space) if budget is None else integer("budget", budget, 1)
    jobs = integer("jobs", jobs, 1)
    seed = integer("seed", seed, 0)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    dists = distributions(space)
    population = max(8, 2 * len(space))
    header = {
        "method": method,
        "mode": mode,
        "seed": seed,
        "space": {k: list(v) for k, v in space.items()},
        "tuning_seeds": list(seeds),
        "duration": duration,
        "population": population,
        "optuna": optuna.__version__,
    }
    t0 = time.perf_counter()
    with sigterm_raises():
        set_sweep_parent(os.getpid())
        journal = Journal(out / f"{method}.{mode}.seed{seed}.jsonl", header)
        study = optuna.create_study(directions=["minimize"] * len(OBJECTIVES))

        def ask(first: int, count: int):
            trials = []
            for k in range(first, first + count):
                study.sampler = _sampler(seed, k, population)
                trials.append(study.ask(dists))
            return trials

        def tell(trials, results) -> None:
            for tr, res in zip(trials, results):  # told in trial order
                if res is None:
                    study.tell(tr.number, state=TrialState.FAIL)
                else:
                    study.tell(tr.number, list(res))
                fault_point("tune_tell")

        for b in journal.batches:  # replay: the same asks, the journalled values
            trials = ask(int(b["first"]), len(b["trials"]))
            for tr, rec in zip(trials, b["trials"]):
                if dict(tr.params) != rec["params"]:
                    raise JournalError(
                        f"{journal.path}: trial {tr.number} was asked {tr.params}, journalled "
                        f"{rec['params']}: the journal is of other code; delete it to start over"
                    )
            tell(trials, [None if r["values"] is None else tuple(r["values"]) for r in b["trials"]])
            if progress:
                for _ in trials:
                    progress()
        while (n := len(study.trials)) < budget:
            trials = ask(n, min(jobs, budget - n))
            params = [dict(tr.params) for tr in trials]
            # the batch's trials x draws as batched rollouts: one per worker's share of the trials
            shares = [params[i::jobs] for i in range(min(jobs, len(params)))]
            args = [(method, share, tuple(seeds), mode, duration) for share in shares]
            if len(args) > 1:
                got: dict[int, list] = {}
                pool_map(
                    _evaluate_numbered,
                    list(enumerate(args)),
                    jobs,
                    lambda a, r, got=got: got.update({a[0]: r}),
                )
                per_share = [got[i] for i in range(len(args))]
            else:
                per_share = [_evaluate_trial(args[0])]
            results_list = [None] * len(params)
            for i, res in enumerate(per_share):
                results_list[i :: len(shares)] = res
            tell(trials, results_list)
            journal.append_batch(
                n,
                [
                    {"params": dict(tr.params), "values": None if r is None else list(r)}
                    for tr, r in zip(trials, results_list)
                ],
            )
            fault_point("tune_told")
            if progress:
                for _ in trials:
                    progress()
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    if not complete:
        raise RuntimeError(f"{method}: every trial failed (diverged or collided); widen the search space")

    def point(t):
        return {"trial": t.number, "params": dict(t.params), "values": dict(zip(OBJECTIVES, t.values))}

    front = [point(t) for t in sorted(study.best_trials, key=lambda t: t.values[3])]
    chosen = choose(front, SPECS[method].every_step)
    check = evaluate(method, chosen["params"], tuple(heldout), mode, duration)
    result = {
        "meta": {
            "method": method,
            "description": METHODS[method],
            "mode": mode,
            "optimiser": f"optuna {optuna.__version__} NSGA-II, seed {seed}",
            "distribution": "train",
            "tuning_seeds": list(seeds),
            "heldout_seeds": list(heldout),
            "duration": duration,
            "budget": budget,
            "trials": len(study.trials),
            "failed_trials": sum(t.state == TrialState.FAIL for t in study.trials),
            "objectives": list(OBJECTIVES),
            "rule": CHOICE_RULE,
            "chosen_trial": chosen["trial"],
            "command": f"auv-marl tune -m {method} --mode {mode} --seed {seed}"
            + ("" if budget == TRIALS_PER_DIMENSION * len(space) else f" --budget {budget}"),
            "wall_s_this_run": time.perf_counter() - t0,
            "date": datetime.date.today().isoformat(),
        },
        "params": chosen["params"],
        "values": chosen["values"],
        "heldout": {"failed": check is None, **({} if check is None else dict(zip(OBJECTIVES, check)))},
        "front": front,
    }
    if SPECS[method].periodic:  # every period's own gains, for the fronts at periods 1, 2, ..., 64
        result["periods"] = per_period([point(t) for t in complete])
    path = out / tuned_file(method, mode).name
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(
        f"# Written by `{result['meta']['command']}`; do not edit by hand.\n" + tomli_w.dumps(result)
    )
    os.replace(tmp, path)
    return result


def ship(out_dir: Path | str, method: str, mode: str = "moment") -> Path:
    """Copy a tuning result (``OUT/<method>[.heading].toml``, :func:`tune`'s output) to
    ``policies/tuned/``, where the registry reads it; a developer's step in a source checkout (an
    installed copy of the package is refused, naming where it would write). Returns the target."""
    import shutil

    from auv_marl.policies.registry import TUNED_DIR, tuned_file

    from .paths import refuse_installed

    name = tuned_file(method, mode).name
    src = Path(out_dir) / name
    if not src.is_file():
        raise ValueError(
            f"{src}: no tuning result to ship (run auv-marl tune -m {method} --mode {mode} first)"
        )
    dst = refuse_installed(TUNED_DIR, "the tuned parameters") / name
    tmp = dst.with_name(f".{name}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    return dst
