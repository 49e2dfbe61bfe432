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
batches of ``jobs``, evaluated in parallel and told in trial order, with the sampler re-seeded
from (seed, batch) for each batch, so a seed reproduces the study, and a study interrupted and
resumed from its SQLite file (``results/tuning/<method>.<mode>.db``) continues as the
uninterrupted one would.

The registry's single tuned point is chosen from the Pareto front by one rule for every method
(:data:`CHOICE_RULE`): the lowest steady-state RMS among the front's points with a trigger rate
of at most :data:`TRIGGER_CAP` (time-triggered methods: among all), and re-checked on the held-out
draws :data:`HELDOUT_SEEDS`. The whole front is stored with it in
``policies/tuned/<method>[.heading].toml``.
"""

from __future__ import annotations

import datetime
import math
import os
from pathlib import Path

import numpy as np
import tomli_w

__all__ = [
    "SPACES",
    "OBJECTIVES",
    "TUNING_SEEDS",
    "HELDOUT_SEEDS",
    "CHOICE_RULE",
    "evaluate",
    "episode_values",
    "tuning_scenarios",
    "choose",
    "per_period",
    "tune",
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


def episode_values(method: str, params: dict, scenario, seed: int) -> tuple[float, ...] | None:
    """One episode's objective values, or None when it diverged or collided (stopped there)."""
    from auv_marl import metrics
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build

    env = FormationEnv(scenario)
    team = build(method, scenario, env.layout, params)
    obs, infos = env.reset(seed=seed)
    team.reset(seed)
    names = env.possible_agents
    ref = scenario.reference
    t, z1, head, trig = [0.0], [[infos[a]["z1"] for a in names]], [], []
    head.append([float(env.true_states[i, 5]) - ref.heading(0.0) for i in range(len(names))])
    while env.agents:
        obs, _, _, _, infos = env.step(team.act(obs, env.agents))
        if any(infos[a]["diverged"] or infos[a]["collided"] for a in infos):
            return None
        t.append(env.time)
        z1.append([infos[a]["z1"] for a in names])
        trig.append([infos[a]["triggered"] for a in names])
        head.append([float(env.true_states[i, 5]) - ref.heading(env.time) for i in range(len(names))])
    t, z1, he = np.asarray(t), np.asarray(z1), metrics.wrap(np.asarray(head))
    return (
        float(np.mean(metrics.steady_rms(t, np.linalg.norm(z1, axis=-1)))),
        float(np.mean(np.sum(metrics.transient_ise(t, z1, scenario.dt), axis=1))),
        float(np.mean(metrics.steady_rms(t, he))),
        float(np.mean(trig)),
    )


def evaluate(method: str, params: dict, seeds=TUNING_SEEDS, mode: str = "moment", duration=TUNING_DURATION):
    """Mean objective values over the draws, or None if any episode failed."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    values = []
    for sc, seed in zip(tuning_scenarios(seeds, mode, duration), seeds):
        v = episode_values(method, params, sc, seed)
        if v is None or not all(math.isfinite(x) for x in v):
            return None
        values.append(v)
    return tuple(float(x) for x in np.mean(values, axis=0))


def _eval_star(args):
    return evaluate(*args)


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


def tune(
    method: str,
    budget: int | None = None,
    seed: int = 0,
    jobs: int = 1,
    mode: str = "moment",
    study_dir: Path | str = "results/tuning",
    out_dir: Path | None = None,
    seeds=TUNING_SEEDS,
    heldout=HELDOUT_SEEDS,
    duration: float = TUNING_DURATION,
    progress=None,
) -> dict:
    """Run (or resume) the method's study, store its front and chosen point; returns the result."""
    import time

    import optuna
    from optuna.trial import TrialState

    from auv_marl.policies.registry import METHODS, TUNED_DIR, tuned_file

    if method not in SPACES:
        raise ValueError(f"unknown method {method!r}; tunable methods: {', '.join(SPACES)}")
    if mode not in ("moment", "heading"):
        raise ValueError(f"mode: 'moment' or 'heading', got {mode!r}")
    space = SPACES[method]
    budget = TRIALS_PER_DIMENSION * len(space) if budget is None else int(budget)
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{(study_dir / f'{method}.{mode}.db').resolve()}"
    study = optuna.create_study(
        study_name=f"{method}.{mode}.seed{seed}",
        storage=storage,
        directions=["minimize"] * len(OBJECTIVES),
        load_if_exists=True,
    )
    dists = distributions(space)
    population = max(8, 2 * len(space))
    t0 = time.perf_counter()
    pool = None
    if jobs > 1:
        import multiprocessing

        pool = multiprocessing.get_context("fork").Pool(jobs)

    def run(trials):
        args = [(method, dict(tr.params), tuple(seeds), mode, duration) for tr in trials]
        results = pool.map(_eval_star, args) if pool is not None else [_eval_star(a) for a in args]
        for tr, res in zip(trials, results):  # told in trial order
            if res is None:
                study.tell(tr.number, state=TrialState.FAIL)
            else:
                study.tell(tr.number, list(res))
            if progress:
                progress()

    try:
        # trials a kill left running hold their asked parameters: evaluate them now, as the
        # uninterrupted study did, so that a resumed study continues as it would have
        run(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
        while (n := len(study.trials)) < budget:
            trials = []
            for k in range(n, min(n + jobs, budget)):  # each trial's sampler seeded by (seed, trial)
                study.sampler = optuna.samplers.NSGAIISampler(
                    population_size=population,
                    seed=int(np.random.SeedSequence([seed, k]).generate_state(1)[0]),
                )
                trials.append(study.ask(dists))
            run(trials)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    if not complete:
        raise RuntimeError(f"{method}: every trial failed (diverged or collided); widen the search space")

    def point(t):
        return {"trial": t.number, "params": dict(t.params), "values": dict(zip(OBJECTIVES, t.values))}

    front = [point(t) for t in sorted(study.best_trials, key=lambda t: t.values[3])]
    from auv_marl.policies.registry import SPECS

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
    out = Path(out_dir) if out_dir else TUNED_DIR
    out.mkdir(parents=True, exist_ok=True)
    path = out / tuned_file(method, mode).name
    path.write_text(
        f"# Written by `{result['meta']['command']}`; do not edit by hand.\n" + tomli_w.dumps(result)
    )
    return result
