"""One tuning procedure for every method: a seeded random search with the same budget, on the
``tuning`` scenario only (never on an evaluation scenario), minimising one objective.

Objective (the reward's own weights, from the tuning scenario): the per-step mean over agents and
time of w_z1 |z1|^2 + w_trigger [triggered] + w_collision [collided] -- formation MSE plus the cost
of triggering, plus collisions.

Candidate 0 is the method's defaults; candidates 1..budget are drawn (log-)uniformly from the
method's search space below with ``numpy.random.default_rng(seed)``; every candidate runs the same
episode seeds. The best is written to ``policies/tuned/<method>.toml`` with the command that
reproduces it and every trial's objective.
"""

from __future__ import annotations

import datetime
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import tomli_w

__all__ = ["SPACES", "objective", "evaluate", "tune", "sample"]

#: name -> parameter -> (scale, low, high); "log" draws log-uniformly, "lin" uniformly.
_BS = {
    "bs.k1": ("log", 0.2, 2.0),
    "bs.k2": ("log", 0.5, 5.0),
    "bs.filter_wn": ("log", 2.0, 20.0),
    "apf.gain": ("log", 0.1, 3.0),
    "apf.influence": ("lin", 1.0, 4.0),
    "apf.v_max": ("lin", 0.3, 1.0),
}
_FT = {"bs.alpha1": ("log", 0.02, 0.5), "bs.beta1": ("log", 0.01, 0.3)}
_NN = {"nn.gain": ("log", 5.0, 100.0), "nn.observer_gain": ("log", 2.0, 30.0)}
_MPC = {"mpc.q_pos": ("log", 0.5, 20.0), "mpc.q_vel": ("log", 0.2, 5.0), "mpc.filter_wn": ("log", 0.5, 5.0)}
_HEADING = (
    "log",
    2.0,
    6.0,
)  # the shared heading law's natural frequency, rad/s, tuned per method like the rest
SPACES: dict[str, dict[str, tuple[str, float, float]]] = {
    "pd": {"pd.wn": ("log", 0.3, 4.0), "pd.heading_wn": _HEADING},
    "backstepping": {**_BS, "bs.heading_wn": _HEADING, "etm.eps": ("log", 0.01, 0.3)},
    "detm": {
        **_BS,
        **_FT,
        "bs.heading_wn": _HEADING,
        "bs.consensus": ("lin", 0.0, 0.6),
        "etm.sigma": ("log", 0.01, 0.5),
        "etm.eps": ("log", 0.005, 0.2),
    },
    "rbfnn": {
        **_BS,
        **_FT,
        **_NN,
        "bs.heading_wn": _HEADING,
        "etm.sigma": ("log", 0.01, 0.5),
        "etm.eps": ("log", 0.005, 0.2),
    },
    "mpc": {**_MPC, **_NN, "mpc.heading_wn": _HEADING},
    "etm_mpc": {
        **_MPC,
        **_NN,
        "mpc.heading_wn": _HEADING,
        "etm.delta": ("log", 0.01, 0.2),
        "etm.max_interval": ("log", 0.5, 4.0),
        "etm.residual_filter": ("log", 0.02, 0.3),
    },
    "etm_mpc_dynamic": {
        **_MPC,
        **_NN,
        "mpc.heading_wn": _HEADING,
        "etm.sigma": ("log", 0.01, 0.5),
        "etm.lam": ("log", 0.1, 10.0),
        "etm.theta": ("log", 0.1, 10.0),
        "etm.eps": ("log", 0.005, 0.2),
    },
}


def sample(space, rng: np.random.Generator) -> dict[str, float]:
    out = {}
    for name, (scale, lo, hi) in space.items():
        out[name] = (
            float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
            if scale == "log"
            else float(rng.uniform(lo, hi))
        )
    return out


#: Weight of the squared heading error (rad^2) relative to the reward's z1 weight (per m^2): a heading
#: 1 rad off the reference's costs as much as being 1 m out of formation (5 deg as 9 cm). Without
#: it the tuning let event-triggered methods hold yaw moments until the heading drifted 8 deg.
HEADING_WEIGHT = 1.0


def heading_error(traj, scenario) -> np.ndarray:
    """wrap(psi - psi_ref(t)), (T+1, N) rad: every vehicle against the reference path's heading."""
    ref = np.asarray(scenario.reference.heading(traj.t), dtype=float)[:, None]
    return (traj.eta[:, :, 5] - ref + np.pi) % (2 * np.pi) - np.pi


def objective(traj, scenario) -> float:
    w = scenario.reward
    z1 = np.sum(np.square(traj.z1[1:]), axis=-1)
    psi = np.square(heading_error(traj, scenario)[1:])
    return float(
        np.mean(w.z1 * (z1 + HEADING_WEIGHT * psi) + w.trigger * traj.trig + w.collision * traj.collided[1:])
    )


def evaluate(
    method: str, params: dict, scenario_name: str = "tuning", seeds=(1000,), max_steps=None
) -> float:
    """Mean objective of ``method`` with ``params`` over the episode seeds (diverged runs: inf)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from auv_marl.experiments.runner import rollout
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build
    from auv_marl.scenarios import load_scenario

    sc = load_scenario(scenario_name)
    values = []
    for seed in seeds:
        env = FormationEnv(sc)
        team = build(method, sc, env.layout, params)
        traj = rollout(env, team, seed, max_steps=max_steps)
        if traj.trig.shape[0] < (max_steps or env.max_cycles):
            return math.inf
        v = objective(traj, sc)
        values.append(v if math.isfinite(v) else math.inf)
    return float(np.mean(values))


def _eval_star(args):
    return evaluate(*args)


def tune(
    method: str,
    budget: int = 20,
    seed: int = 0,
    jobs: int = 1,
    scenario: str = "tuning",
    seeds=(1000,),
    out_dir: Path | None = None,
    progress=None,
) -> dict:
    """Run the search; write and return the result."""
    from auv_marl.policies.registry import METHODS, TUNED_DIR

    if method not in SPACES:
        raise ValueError(f"unknown method {method!r}; tunable methods: {', '.join(SPACES)}")
    if scenario != "tuning" and not scenario.startswith("tuning"):
        raise ValueError("tuning runs on the 'tuning' scenario only, never on an evaluation scenario")
    rng = np.random.default_rng(seed)
    candidates = [{}] + [sample(SPACES[method], rng) for _ in range(budget)]
    args = [(method, c, scenario, tuple(seeds), None) for c in candidates]
    values = []
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for v in pool.map(_eval_star, args):
                values.append(v)
                if progress:
                    progress()
    else:
        for a in args:
            values.append(_eval_star(a))
            if progress:
                progress()
    best = int(np.argmin(values))
    result = {
        "meta": {
            "method": method,
            "description": METHODS[method],
            "scenario": scenario,
            "budget": budget,
            "seed": seed,
            "episode_seeds": list(seeds),
            "objective": "mean_t,i( w_z1 (|z1|^2 + e_psi^2) + w_trigger trig + w_collision coll )",
            "best_value": values[best],
            "default_value": values[0],
            "best_trial": best,
            "command": f"auv-marl tune -m {method} --budget {budget} --seed {seed}",
            "date": datetime.date.today().isoformat(),
        },
        "params": candidates[best],
        "trials": [
            {"value": v if math.isfinite(v) else 1e300, **{k.replace(".", "__"): x for k, x in c.items()}}
            for c, v in zip(candidates, values)
        ],
    }
    out = Path(out_dir) if out_dir else TUNED_DIR
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{method}.toml").write_text(
        f"# Written by `{result['meta']['command']}`; do not edit by hand.\n" + tomli_w.dumps(result)
    )
    return result
