"""Where the learned methods stand: their training records, learning curves and the issue's two
targets, measured on the same fronts and paired seeds as every other method.

- ``rl_trigger`` (a learned rule on the backstepping base controller): its steady-state error
  within 10 % of the base controller's every-step error, with at most half the triggers the best
  hand-designed rule on the same controller (its fixed-threshold ETM ``backstepping``, or periodic
  sampling ``backstepping_periodic``) needs for that error. Per seed: the hand rule's rate is read
  off that seed's front at the learned rule's error (:func:`fronts.rate_at_error`; "never" when
  its measured range does not get that accurate).
- ``rl_ppo``: within 1.5x the paper method's steady-state error on ``paper_wc1`` (paired seeds at
  the tuned points), with no collisions on ``obstacles``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from auv_marl.policies.rl import BASE_METHOD
from auv_marl.price import TriggerPrice

from . import fronts, tables

__all__ = ["run_trigger_price", "training_records", "rl_trigger_target", "rl_ppo_target", "section"]

BASE = BASE_METHOD
"""The learned trigger's base controller (:data:`auv_marl.policies.rl.BASE_METHOD`, its spec's)."""
HAND_RULES = ("backstepping", "backstepping_periodic")
BASE_EVERY_STEP = {"trig.every": 1}
"""The base controller sending every step: ``backstepping`` with its own tuned gains, its rule
replaced by sampling every step (the reference error of the ``rl_trigger`` target)."""


def run_trigger_price(run: dict) -> TriggerPrice | None:
    """The trigger price a training run's record (its ``run.json``) trained at: its
    ``reward.trigger_price``; in a record of an earlier version its ``trained_price``, or else its
    override ``trigger_price`` (None: the distribution's, unrecorded)."""
    price = (run.get("reward") or {}).get("trigger_price", run.get("trained_price", run.get("trigger_price")))
    return TriggerPrice.optional(price)


def training_records(names) -> list[dict]:
    """Each shipped learned policy's run record and learning curve (``run.json`` and the CSV log):
    ``[{"name", "dir", "run", "curve": (timesteps, mean episode return)}]``."""
    from auv_marl.policies.registry import TRAINED_DIR

    out = []
    for name in names:
        for d in sorted(TRAINED_DIR.glob(f"{name}*")):
            if not (d / "run.json").is_file() or d.name.split("@")[0] != name:
                continue
            run = json.loads((d / "run.json").read_text())
            steps, ret = [], []
            log = d / "progress.csv"
            if log.is_file():
                with open(log, newline="") as fh:
                    for row in csv.DictReader(fh):
                        r = row.get("rollout/ep_rew_mean", "")
                        if r not in ("", None):
                            steps.append(float(row["time/total_timesteps"]))
                            ret.append(float(r))
            out.append({"name": d.name, "dir": d, "run": run, "curve": (np.asarray(steps), np.asarray(ret))})
    return out


def rl_trigger_target(cv: dict, base: dict[int, float], learned: str = "rl_trigger") -> dict | None:
    """The learned rule against its base controller and the hand rules on it, per seed, on one
    front's curves (:func:`fronts.curves`; the learned method's headline point is its first).
    ``base``: {seed: the base controller's steady-state error when it sends every step} (the
    ``backstepping`` law with its own tuned gains, as ``rl_trigger`` uses it).

    Per seed the hand rules' rate for the learned rule's error is read off their fronts: "never"
    (no hand rule gets that accurate in its measured range) counts for the learned rule; "at the
    floor" (already reached at a hand rule's lowest measured rate, so it may need fewer triggers
    than measured) decides nothing and counts against the target; a failed episode of the learned
    rule fails both targets."""
    if learned not in cv:
        return None
    rows = []
    for seed, (rates, steady, _) in cv[learned].items():
        if not rates.size or seed not in base:
            continue
        rate, err = float(rates[0]), float(steady[0])
        row = {"seed": seed, "rate": rate, "error": err, "base_error": float(base[seed]), "failed": False}
        if not math.isfinite(err):
            rows.append({**row, "failed": True, "hand": {}, "best": math.nan, "floor": False})
            continue
        hand, floor = {}, {}
        for m in HAND_RULES:
            c = cv.get(m, {}).get(seed)
            if c is None:
                continue
            hand[m] = fronts.rate_at_error(c[0], c[1], err)
            ok = np.isfinite(c[0]) & np.isfinite(c[1]) & (c[0] > 0)
            floor[m] = bool(ok.any() and math.isfinite(hand[m]) and hand[m] <= float(np.min(c[0][ok])))
        finite = {m: v for m, v in hand.items() if not math.isnan(v)}
        best_m = min(finite, key=finite.get) if finite else None
        best = finite[best_m] if best_m else math.nan
        rows.append({**row, "hand": hand, "best": best, "floor": bool(best_m and floor[best_m])})
    if not rows:
        return None
    ok = [r for r in rows if not r["failed"]]
    ratio = np.array([r["error"] / r["base_error"] for r in ok])
    measured = [r for r in ok if math.isfinite(r["best"]) and r["best"] > 0]
    share = np.array([r["rate"] / r["best"] for r in measured])
    failed = len(rows) - len(ok)
    never = sum(math.isinf(r["best"]) for r in ok)
    at_floor = sum(r["floor"] for r in measured)
    return {
        "seeds": len(rows),
        "failed": failed,
        "rate": tables.mean_ci([r["rate"] for r in rows]),
        "error": tables.mean_ci([r["error"] for r in ok]),
        "base_error": tables.mean_ci([r["base_error"] for r in rows]),
        "error_ratio": tables.mean_ci(ratio) if ratio.size else (math.nan, math.nan),
        "never": int(never),
        "at_floor": int(at_floor),
        "rate_share": tables.mean_ci(share) if share.size else (math.nan, math.nan),
        "best_rate": tables.mean_ci([r["best"] for r in measured]) if measured else (math.nan, math.nan),
        "error_ok": bool(failed == 0 and ratio.size and np.mean(ratio) <= 1.1),
        "triggers_ok": bool(failed == 0 and at_floor == 0 and (share.size or never) and np.all(share <= 0.5)),
        "rows": rows,
    }


def rl_ppo_target(
    tuned: dict, path_recs: list, learned: str = "rl_ppo", paper: str = "etm_mpc"
) -> dict | None:
    """``tuned``: {method: per-seed :func:`fronts.point_values`} on ``paper_wc1``; ``path_recs``:
    the ``obstacles`` scenario's stored records."""
    if learned not in tuned or paper not in tuned:
        return None
    a = {v["seed"]: v["steady"] for v in tuned[learned]}
    b = {v["seed"]: v["steady"] for v in tuned[paper]}
    seeds = sorted(set(a) & set(b))
    ratio = np.array([a[s] / b[s] for s in seeds])
    obs = [r for r in path_recs if r["method"] == learned and r["scenario"] == "obstacles"]
    collided = sum(sum(r["metrics"].get("collision_steps", [])) > 0 for r in obs)
    return {
        "seeds": len(seeds),
        "error": tables.mean_ci([a[s] for s in seeds]),
        "paper_error": tables.mean_ci([b[s] for s in seeds]),
        "ratio": tables.mean_ci(ratio[np.isfinite(ratio)]) if np.isfinite(ratio).any() else (math.nan,) * 2,
        "failed": int(np.sum(~np.isfinite(ratio))),
        "obstacle_episodes": len(obs),
        "collided_episodes": int(collided),
        "error_ok": bool(np.isfinite(ratio).all() and np.mean(ratio) <= 1.5),
        "collision_ok": bool(obs) and collided == 0,
    }


def _cm(x) -> str:
    return tables.pm((100 * x[0], 100 * x[1]), 2)


def _pct(x) -> str:
    return tables.pm((100 * x[0], 100 * x[1]), 1)


def _yes(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def section(records, trig: dict, ppo: dict | None, figure: Path | None, out: Path) -> list[str]:
    """The report's section on the learned methods (markdown lines)."""
    L = ["## The learned methods", ""]
    if not records:
        return L + [
            "No learned policy is shipped in `policies/trained/`; train them with `make train` "
            "(`auv-marl train -m {rl_ppo,rl_trigger} ... --ship`).",
            "",
        ]
    L += [
        "Each is one PPO policy shared by all five AUVs, trained on draws of the `train` distribution "
        "(never the evaluation scenarios exactly), on the env's reward with its trigger price.",
        "",
        "| policy | trigger price | agent-steps | wall time | agent-steps/s | command |",
        "|---|---|---|---|---|---|",
    ]
    for r in records:
        run = r["run"]
        price = run_trigger_price(run)
        L.append(
            f"| {r['name']} | {price if price is not None else 'scenario'} | {int(run['done']):,} | "
            f"{run['wall_s'] / 60:.1f} min | {run['agent_steps_per_s']:.0f} | `{run['command']}` |"
        )
    L.append("")
    if figure is not None:
        L += [f"![learning curves]({figure.relative_to(out).as_posix()})", ""]
    for s, t in trig.items():
        if t is None:
            continue
        L += [
            f"**rl_trigger against its base controller on {s}** ({t['seeds']} paired seeds, mean ± 95 % CI): "
            f"{_cm(t['error'])} cm steady ‖z1‖ RMS at {_pct(t['rate'])} % of steps; the base controller "
            f"(backstepping with its tuned gains) every step {_cm(t['base_error'])} cm (ratio "
            f"{t['error_ratio'][0]:.2f} ± {t['error_ratio'][1]:.2f}; target ≤ 1.10: {_yes(t['error_ok'])}). "
            "The best hand rule on backstepping needs "
            + (
                f"{_pct(t['best_rate'])} % of steps for that error (the learned rule's share of it "
                f"{t['rate_share'][0]:.2f} ± {t['rate_share'][1]:.2f})"
                if math.isfinite(t["best_rate"][0])
                else "a rate outside its measured range"
            )
            + (f"; on {t['never']} seed(s) no hand rule reaches it" if t["never"] else "")
            + (
                f"; on {t['at_floor']} seed(s) a hand rule reaches it at its lowest measured rate "
                "(it may need fewer: undecided, counted against the target)"
                if t["at_floor"]
                else ""
            )
            + (f"; {t['failed']} failed episode(s)" if t["failed"] else "")
            + f" (target ≤ 0.5 on every seed: {_yes(t['triggers_ok'])}).",
            "",
        ]
    if ppo is not None:
        L += [
            f"**rl_ppo against etm_mpc on paper_wc1** ({ppo['seeds']} paired seeds): {_cm(ppo['error'])} cm "
            f"against {_cm(ppo['paper_error'])} cm, ratio {ppo['ratio'][0]:.2f} ± {ppo['ratio'][1]:.2f}"
            + (f", {ppo['failed']} failed episode(s)" if ppo["failed"] else "")
            + f" (target ≤ 1.5: {_yes(ppo['error_ok'])}); on `obstacles` {ppo['collided_episodes']} of "
            f"{ppo['obstacle_episodes']} episodes collided (target none: {_yes(ppo['collision_ok'])}).",
            "",
        ]
    return L
