"""The evaluation's fronts: threshold and period sweeps, reading curves at rates and accuracies,
the trigger claim's paired tests, the scenario changes a job carries, and the reproduce plan end
to end on a tiny version."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auv_marl.distributions import LAYOUT_JITTER, randomised_layout
from auv_marl.experiments import fronts, reproduce, tune
from auv_marl.experiments.sweep import Job, job_scenario
from auv_marl.policies import registry
from auv_marl.scenarios import load_scenario


# ============================================================================ front points
def test_threshold_sweep_scales_the_rule_thresholds_around_the_tuned_point():
    for m in ("etm_mpc", "detm", "rbfnn", "backstepping", "etm_mpc_prediction"):
        spec = registry.SPECS[m]
        base = {**registry.rule_defaults(m), **spec.defaults, **registry.method_params(m, mode="heading")}
        pts = dict(fronts.front_points(m, "heading", factors=(0.5, 1.0, 2.0)))
        assert pts["x1"] == {}  # the tuned point is the tables' job, not a copy of it
        for label, k in (("x0.5", 0.5), ("x2", 2.0)):
            assert set(pts[label]) == set(spec.thresholds)
            for key in spec.thresholds:
                assert pts[label][key] == pytest.approx(k * base[key])
    assert fronts.front_points("pd", "heading") == [("every step", {})]


def test_periodic_front_uses_each_periods_own_gains(tmp_path, monkeypatch):
    doc = (
        '[params]\n"bs.k1" = 1.0\n"trig.every" = 8\n'
        '[periods.1.params]\n"bs.k1" = 0.3\n"trig.every" = 1\n'
        '[periods.8.params]\n"bs.k1" = 1.0\n"trig.every" = 8\n'
    )
    (tmp_path / "backstepping_periodic.heading.toml").write_text(doc)
    monkeypatch.setattr(registry, "TUNED_DIR", tmp_path)
    pts = dict(fronts.front_points("backstepping_periodic", "heading", periods=(1, 8, 64)))
    assert pts["P1"] == {"bs.k1": 0.3, "trig.every": 1}  # the period's own tuned gains
    assert pts["P8"] == {}  # the registry's point itself
    assert pts["P64"] == {"bs.k1": 1.0, "trig.every": 64}  # never tried: the registry's gains at P
    # a mode without its own tuning runs the heading mode's (the same gains in both panels)
    assert registry.load_tuned("backstepping_periodic", "moment") == {"bs.k1": 1.0, "trig.every": 8}


def test_tuner_period_dimension_and_per_period_table():
    d = tune.distributions({"trig.every": ("pow2", 1, 64)})["trig.every"]
    assert list(d.choices) == [1, 2, 4, 8, 16, 32, 64]
    trials = [
        {"trial": 0, "params": {"trig.every": 4, "g": 1}, "values": {"steady_rms_z1": 0.3}},
        {"trial": 1, "params": {"trig.every": 4, "g": 2}, "values": {"steady_rms_z1": 0.2}},
        {"trial": 2, "params": {"trig.every": 1, "g": 3}, "values": {"steady_rms_z1": 0.5}},
    ]
    table = tune.per_period(trials)
    assert list(table) == ["1", "4"] and table["4"]["trial"] == 1
    assert registry.SPECS["mpc"].periodic and registry.SPECS["backstepping_periodic"].periodic
    assert not registry.SPECS["pd"].periodic and registry.SPECS["pd"].every_step


# ============================================================================ reading curves
def test_rate_at_error_interpolates_the_first_crossing_and_says_when_never():
    rates, errs = [0.01, 0.04, 0.16], [0.5, 0.1, 0.05]
    assert fronts.rate_at_error(rates, errs, 0.5) == pytest.approx(0.01)
    assert fronts.rate_at_error(rates, errs, 0.05) == pytest.approx(0.16)
    mid = fronts.rate_at_error(rates, errs, 0.3)  # halfway in error between 0.01 and 0.04: log-rate
    assert mid == pytest.approx(math.exp(0.5 * (math.log(0.01) + math.log(0.04))))
    assert fronts.rate_at_error(rates, errs, 0.01) == math.inf  # never that accurate
    assert fronts.rate_at_error(rates[::-1], errs[::-1], 0.3) == pytest.approx(mid)  # order-free
    assert math.isnan(fronts.rate_at_error(rates, errs, math.nan))


def _seed_values(seed, rate, steady):
    return {"seed": seed, "rate": rate, "per_s": rate / 0.02, "steady": steady, "transient": 1.0}


def _front(curve, seeds=10, noise=0.0):
    """[per-seed values of each point] for a curve [(rate, steady)], seed k's errors shifted."""
    return [[_seed_values(k, r, e * (1 + noise * k)) for k in range(seeds)] for r, e in curve]


def test_matched_reads_inside_the_measured_range_only():
    cv = fronts.curves({"a": _front([(0.04, 0.2), (0.08, 0.1)])})
    mt = fronts.matched(cv, rates=(0.02, 0.05, 0.08))
    assert math.isnan(mt["a"][0.02][1][0])  # below the range: n/a, not an extrapolation
    assert mt["a"][0.08][1][0] == pytest.approx(0.1)
    assert 0.1 < mt["a"][0.05][1][0] < 0.2
    md = fronts.matched_markdown(mt, "paper_wc1", "heading", 0.02)
    assert "| a | n/a |" in md and "2% (1 /s)" in md


def test_trigger_claim_holds_only_when_clearly_fewer_triggers_and_better_than_periodic():
    good = _front([(0.02, 0.30), (0.04, 0.10), (0.08, 0.05), (0.2, 0.04)], noise=0.01)
    periodic = _front([(0.016, 0.6), (0.03, 0.4), (0.0625, 0.2), (0.125, 0.1), (0.25, 0.08)], noise=0.01)
    cv = fronts.curves({"etm_mpc": good, "mpc": periodic})
    tuned = {"detm": [_seed_values(k, 0.10, 0.10 * (1 + 0.01 * k)) for k in range(10)]}
    cl = fronts.trigger_claims(cv, tuned, "etm_mpc", ["detm"], "mpc")
    fewer, better = cl
    assert fewer["verdict"] == "holds" and fewer["rows"][0]["paper_rate_median"] < 0.05 < 0.10
    assert fewer["rows"][0]["p_holm"] < 0.05
    assert better["verdict"] == "holds" and sum(r["better"] for r in better["rows"]) >= 3
    # a baseline more accurate than anything on the paper method's front: never reached, fails
    sharp = {"detm": [_seed_values(k, 0.10, 0.01) for k in range(10)]}
    cl2 = fronts.trigger_claims(cv, sharp, "etm_mpc", ["detm"], "mpc")
    assert cl2[0]["verdict"] == "fails" and cl2[0]["rows"][0]["never_reached"] == 10
    # two seeds can never reject (smallest exact p 0.5): undecided, not "no"
    cv2 = fronts.curves({"etm_mpc": [s[:2] for s in good], "mpc": [s[:2] for s in periodic]})
    two = fronts.trigger_claims(cv2, {"detm": tuned["detm"][:2]}, "etm_mpc", ["detm"], "mpc")
    assert two[0]["verdict"] == two[1]["verdict"] == "undecided"


def test_a_claim_on_three_seeds_or_an_unreached_rate_reads_undecided():
    """The verdict issue's rule: with 3 seeds the smallest exact p is 0.25, so no outcome is
    significant: undecided, whatever the data; a matched rate the paper's front never reaches is
    not measured, not a failure: decided over the rates both fronts reach."""
    good = _front([(0.02, 0.30), (0.04, 0.10), (0.08, 0.05), (0.2, 0.04)], noise=0.01)
    periodic = _front([(0.016, 0.6), (0.03, 0.4), (0.0625, 0.2), (0.125, 0.1), (0.25, 0.08)], noise=0.01)
    tuned = {"detm": [_seed_values(k, 0.10, 0.10 * (1 + 0.01 * k)) for k in range(10)]}
    cv3 = fronts.curves({"etm_mpc": [s[:3] for s in good], "mpc": [s[:3] for s in periodic]})
    three = fronts.trigger_claims(cv3, {"detm": tuned["detm"][:3]}, "etm_mpc", ["detm"], "mpc")
    assert [c["verdict"] for c in three] == ["undecided", "undecided"]
    # the paper's front confined to 4-6 % of steps: only the 5 % rate is matched, where it is better
    narrow = _front([(0.04, 0.10), (0.06, 0.08)], noise=0.01)
    cv = fronts.curves({"etm_mpc": narrow, "mpc": periodic})
    _, better = fronts.trigger_claims(cv, tuned, "etm_mpc", ["detm"], "mpc")
    measured = [r for r in better["rows"] if r["n"] >= 2]
    assert [r["rate"] for r in measured] == [0.05] and measured[0]["verdict"] == "holds"
    assert better["verdict"] == "holds"  # not "no" for the rates the front never reaches
    # nothing measured at all: undecided
    far = fronts.curves({"etm_mpc": _front([(0.3, 0.05), (0.4, 0.04)]), "mpc": periodic})
    assert fronts.trigger_claims(far, tuned, "etm_mpc", ["detm"], "mpc")[1]["verdict"] == "undecided"


def test_verdicts_by_power_on_hand_built_numbers():
    from auv_marl.experiments import stats

    assert stats.verdict(0.01, -0.2, 10, 3, 0.05) == "holds"
    assert stats.verdict(0.01, +0.2, 10, 3, 0.05) == "fails"
    assert stats.verdict(0.20, -0.2, 10, 3, 0.05) == "undecided"
    assert stats.verdict(0.25, -0.2, 3, 1, 0.05) == "undecided"  # min p 0.25 at 3 seeds
    assert stats.verdict(0.0156, -0.2, 6, 3, 0.05) == "undecided"  # 2/64 x 3 = 0.094 >= alpha
    assert stats.combine(["holds", "holds"]) == "holds"
    assert stats.combine(["holds", "undecided"]) == "undecided"
    assert stats.combine(["undecided", "fails"]) == "fails" and stats.combine([]) == "undecided"


# ============================================================================ scenario changes
def test_job_env_changes_the_scenario_and_the_stem():
    base = Job("paper_wc1", "pd", 3)
    j = Job("paper_wc1", "pd", 3, env={"action_mode": "moment", "loss": 0.1, "delay": 0.5})
    assert j.stem != base.stem and j.env == (("action_mode", "moment"), ("delay", 0.5), ("loss", 0.1))
    sc = job_scenario(j)
    assert sc.action_mode == "moment" and sc.channel.loss_prob == 0.1 and sc.channel.delay_steps == 25
    assert job_scenario(Job("paper_wc2", "pd", 0, env={"noise_free": True})).noise.position == 0.0
    assert Job("paper_wc1", "pd", 0).to_dict()["env"] == {}
    for bad, msg in (
        ({"gravity": 1.0}, "unknown key"),
        ({"loss": 1.5}, "packet-loss"),
        ({"delay": -1.0}, "delay"),
        ({"action_mode": "rudder"}, "action mode"),
        ({"randomise": 1}, "randomise"),
    ):
        with pytest.raises(ValueError, match=msg):
            Job("paper_wc1", "pd", 0, env=bad)


def test_randomised_layout_is_seeded_bounded_and_keeps_the_rest():
    sc = load_scenario("paper_wc1")
    a, b, c = randomised_layout(sc, 1), randomised_layout(sc, 1), randomised_layout(sc, 2)
    assert a == b and a != c
    d = np.asarray(a.initial.positions) - np.asarray(sc.initial.positions)
    assert np.all(np.abs(d[:, :2]) <= LAYOUT_JITTER["position"]) and np.all(d[:, 2] == 0)
    assert np.all(np.abs(np.asarray(a.initial.headings)) <= LAYOUT_JITTER["heading"])
    assert a.reference.phase != sc.reference.phase
    np.testing.assert_allclose(a.reference.evaluate(0.0)[0], sc.reference.evaluate(0.0)[0], atol=1e-12)
    assert (a.force, a.current, a.noise, a.formation) == (sc.force, sc.current, sc.noise, sc.formation)
    j = Job("paper_wc1", "pd", 1, env={"randomise": True})
    assert job_scenario(j) == a


# ============================================================================ the plan, end to end
def test_reproduce_plan_runs_resumes_and_reports(tmp_path, monkeypatch):
    """A tiny plan (the paper's method and one baseline, two seeds, 11 s) through the whole
    pipeline: fronts in both modes, the tables, robustness, the randomised layout and the noise
    check; a second run runs nothing and writes the same claims. Figures at 30 dpi (their pixels
    are not what is tested here; saving at 200 dpi was a third of the test)."""
    from auv_marl.experiments import figures

    monkeypatch.setattr(figures, "DPI", 30)
    p = reproduce.Plan(
        seeds=2,
        moment_seeds=1,
        moment_scenarios=("paper_wc1",),
        robustness_seeds=1,
        duration=11.0,
        path_duration=3.0,
        factors=(0.5, 1.0),
        periods=(1, 8),
        robustness=((0.0, 0.0), (0.3, 0.1)),
        randomised=True,
        randomised_seeds=1,
        path_seeds=1,
        noise_seeds=1,
        contract_seeds=1,
    )
    methods = ["etm_mpc", "detm"]
    parts = reproduce.plan(methods, p)
    jobs = reproduce.all_jobs(parts)
    # fronts: (2 + 2 points) x (2 seeds x 2 heading scenarios + 1 seed x 1 moment); paths 2 x 2 x 1;
    # robustness: 1 new condition x 2; randomised 2 x 1 x 2; noise-free 2 x 1; the contract's 7
    # variants x 2 methods x 1 seed (its default runs are the fronts' tuned points)
    contract = len(reproduce.CONTRACT_VARIANTS)
    assert len(jobs) == 4 * (2 * 2 + 1) + 4 + 2 + 4 + 2 + contract * 2
    res = reproduce.reproduce(tmp_path, methods=methods, plan_=p, workers=1, log=lambda *a: None)
    assert res["summary"]["episodes_run_now"] == len(jobs)
    md = (tmp_path / "REPORT.md").read_text()
    for part in (
        "## Error against trigger rate",
        "front_paper_wc1_heading.png",
        "front_paper_wc1_moment.png",
        "at matched trigger rates, paper_wc2, heading mode",
        "randomised layout",
        "## Chattering, noise and heading",
        "## Robustness to the channel",
        "fewer triggers at each baseline's accuracy",
        "the paper's trigger claim: comparable accuracy with fewer triggers (paper_wc1, heading mode",
    ):
        assert part in md, part
    assert res["summary"]["episode_seconds"] > 0 and res["summary"]["log_span_s"] > 0
    # what `reproduce --json` prints of it, and summary.json holds: the output schema's document
    import json

    from auv_marl.experiments import output
    from auv_marl.experiments.runner import dumps
    from tests.test_experiments import validate

    doc = json.loads(dumps(output.reproduce_doc(res["summary"], res["claims"])))
    validate(doc, "reproduce")
    written = json.loads((tmp_path / "summary.json").read_text())
    assert {k: v for k, v in written.items() if k != "learned_targets"} == doc
    assert "as printed" not in md and "these runs last 11 s" in md  # the paper's values are of 50 s runs
    again = reproduce.reproduce(tmp_path, methods=methods, plan_=p, workers=1, log=lambda *a: None)
    assert again["summary"]["episodes_run_now"] == 0
    assert again["claims"] == res["claims"]


def _curve(rates, errs):
    return (np.asarray(rates, float), np.asarray(errs, float), np.zeros(len(rates)))


def test_learned_targets_read_the_hand_rules_fronts_at_the_learned_error():
    from auv_marl.experiments import learned

    # per seed: periodic backstepping from every step down to P64; the ETM's front; the base
    # controller every step at 10 cm; the learned rule at 10.5 cm with 4 % of steps
    cv = {
        "backstepping_periodic": {s: _curve([1 / 64, 1 / 8, 1.0], [0.4, 0.2, 0.09]) for s in (0, 1)},
        "backstepping": {s: _curve([0.05, 0.1, 0.2], [0.3, 0.2, 0.10]) for s in (0, 1)},
        "rl_trigger": {0: _curve([0.04], [0.105]), 1: _curve([0.04], [0.105])},
    }
    base = {0: 0.10, 1: 0.10}
    t = learned.rl_trigger_target(cv, base)
    assert t["seeds"] == 2 and t["error_ok"]  # 10.5 cm against 10 cm: within 10 %
    for row in t["rows"]:
        assert row["base_error"] == 0.10  # the base controller's own run, not a front's point
        # the ETM reaches 10.5 cm between 10 % and 20 % (log-rate interpolation); periodic later
        assert 0.1 < row["hand"]["backstepping"] < 0.2 < row["hand"]["backstepping_periodic"] <= 1.0
        assert row["best"] == row["hand"]["backstepping"] and not row["floor"]
    assert t["triggers_ok"]  # 4 % is under half of the ETM's ~19 %
    cv["rl_trigger"] = {0: _curve([0.04], [0.05]), 1: _curve([0.15], [0.12])}  # seed 0: beyond any
    t = learned.rl_trigger_target(cv, base)
    assert t["never"] == 1 and t["rate_share"][0] > 0.5 and not t["triggers_ok"]  # seed 1: 15 % vs ~14 %
    cv["rl_trigger"] = {0: _curve([0.01], [0.45]), 1: _curve([0.01], [0.45])}  # reached at the floor
    t = learned.rl_trigger_target(cv, base)
    assert t["at_floor"] == 2 and not t["triggers_ok"] and not t["error_ok"]
    cv["rl_trigger"] = {0: _curve([0.04], [0.105]), 1: _curve([0.04], [math.nan])}  # seed 1 failed
    t = learned.rl_trigger_target(cv, base)
    assert t["failed"] == 1 and not t["error_ok"] and not t["triggers_ok"]
    assert learned.rl_trigger_target({"backstepping": cv["backstepping"]}, base) is None  # not trained

    def pts(errs):
        return [{"seed": s, "steady": e} for s, e in enumerate(errs)]

    rec = {"method": "rl_ppo", "scenario": "obstacles", "metrics": {"collision_steps": [0, 0, 3, 0, 0]}}
    p = learned.rl_ppo_target({"rl_ppo": pts([0.3, 0.3]), "etm_mpc": pts([0.2, 0.25])}, [rec])
    assert p["ratio"][0] == pytest.approx((1.5 + 1.2) / 2) and p["error_ok"]  # 1.35 <= 1.5
    assert p["collided_episodes"] == 1 and not p["collision_ok"]
    p = learned.rl_ppo_target({"rl_ppo": pts([0.4, 0.4]), "etm_mpc": pts([0.2, 0.25])}, [])
    assert not p["error_ok"] and not p["collision_ok"]  # 1.8x; and no obstacle run is no evidence
    lines = learned.section([], {}, None, None, None)
    assert any("make train" in x for x in lines)


def test_a_front_point_whose_triggers_are_mostly_heartbeats_is_refused():
    """The cause log decides: a point whose event condition caused under half its triggers
    measures the heartbeat's floor, not the rule, and is no front point."""

    def rec(seed, causes):
        return {"seed": seed, "metrics": {"trigger_causes": causes}}

    assert fronts.event_share(rec(0, {"first": 1, "heartbeat": 9, "error_translation": 30})) == 0.75
    assert math.isnan(fronts.event_share(rec(0, {})))
    good = [dict(_seed_values(k, 0.05, 0.1), event_share=0.9) for k in range(3)]
    floor = [dict(_seed_values(k, 0.02, 0.3), event_share=0.2) for k in range(3)]
    kept, refused = fronts.admit([good, floor], ["x1", "x4"])
    assert kept == [good] and refused == {"x4": pytest.approx(0.2)}
    # the values of a record carry their share
    r = {
        "seed": 2,
        "failed": False,
        "metrics": {
            "trigger_fraction": [0.1],
            "steady_rms_z1_norm": [0.1],
            "transient_ise_z1": [1.0],
            "steady_rms_heading": [0.0],
            "trigger_causes": {"heartbeat": 3, "safety": 1},
        },
    }
    assert fronts.point_values(r, 0.02)["event_share"] == 0.0
