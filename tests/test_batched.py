"""The batched control stack as the runs use it: a batch of episodes is, episode for episode, the
same as each episode run alone, and the batched rollout records what the per-episode rollout of
the method's team records."""

from __future__ import annotations

import numpy as np
import pytest

from auv_marl.experiments.runner import is_batched, rollout, rollout_batch
from auv_marl.formation import FormationEnv
from auv_marl.policies.registry import SPECS, build_batch, make_team, method_params
from auv_marl.scenarios import load_scenario

BATCHED = [m for m in SPECS if is_batched(m)]


def _equal(a, b):
    for k, v in a.arrays().items():
        np.testing.assert_array_equal(v, b.arrays()[k], err_msg=k)


@pytest.mark.parametrize("method", BATCHED)
def test_a_batch_of_seeds_is_each_seed_run_alone_and_what_the_team_records(method):
    sc = load_scenario("cluttered").replace(duration=1.0)
    params = method_params(method, None, sc.action_mode)
    layout = FormationEnv(sc).layout
    seeds = [3, 0, 7]
    batch = rollout_batch([sc] * 3, build_batch(method, sc, layout, 3 * sc.n_agents, params), seeds)
    for seed, got in zip(seeds, batch):
        (alone,) = rollout_batch([sc], build_batch(method, sc, layout, sc.n_agents, params), [seed])
        _equal(got, alone)
        env = FormationEnv(sc)
        _equal(got, rollout(env, make_team(method, sc, env.layout), seed))


@pytest.mark.parametrize("method", ["backstepping", "rbfnn", "etm_mpc", "mpc", "rl_trigger"])
def test_a_batch_of_both_working_conditions_and_their_variants_is_each_run_alone(method):
    """The sweep batches episodes of one structure (:func:`~auv_marl.experiments.sweep.batch_key`):
    paper_wc1, paper_wc2 and a lossy, delayed channel in one batch, each the same as run alone."""
    from auv_marl.experiments.sweep import Job, batch_key, job_scenario

    jobs = [
        Job("paper_wc1", method, 0, 1.0),
        Job("paper_wc2", method, 1, 1.0),
        Job("paper_wc1", method, 2, 1.0, env={"loss": 0.3, "delay": 0.5}),
        Job("paper_wc2", method, 0, 1.0, env={"noise_free": True}),
    ]
    assert len({batch_key(j) for j in jobs}) == 1
    assert batch_key(Job("cluttered", method, 0, 1.0)) != batch_key(jobs[0])
    scs = [job_scenario(j) for j in jobs]
    layout = FormationEnv(scs[0]).layout
    params = method_params(method, None, scs[0].action_mode)
    n = scs[0].n_agents
    sensors = [s.sensors for s in scs for _ in range(n)]  # each row's episode's declared suite
    policy = build_batch(method, scs[0], layout, len(scs) * n, params, sensors=sensors)
    batch = rollout_batch(scs, policy, [j.seed for j in jobs])
    for j, sc, got in zip(jobs, scs, batch):
        (alone,) = rollout_batch([sc], build_batch(method, sc, layout, n, params), [j.seed])
        _equal(got, alone)


def _obs(sc, B, steps):
    """Observations of B episodes at steps 0 .. steps - 1 (held zero commands), (M, D) each."""
    from auv_marl.core import FormationCore

    core = FormationCore([sc] * B)
    out = core.reset(seeds=list(range(B)))
    seq = [np.asarray(out.obs).reshape(B * sc.n_agents, -1)]
    for _ in range(steps - 1):
        out = core.step(np.zeros((B, sc.n_agents, 5), np.float32))
        seq.append(np.asarray(out.obs).reshape(B * sc.n_agents, -1))
    return seq


@pytest.mark.parametrize("method", ["pd", "detm", "rbfnn", "etm_mpc", "rl_trigger", "rl_ppo"])
def test_a_bad_batch_is_refused_naming_the_method_rows_and_fields_and_changes_nothing(method):
    """A batch of the wrong shape, a live row's NaN observation: a ValueError naming the method,
    the episode and agent and the field, raised before any state changes, so the next good step
    is what it would have been without the bad one."""
    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout
    params = method_params(method, None, sc.action_mode)
    seq = _obs(sc, 2, 3)
    hit, clean = (build_batch(method, sc, layout, 10, params) for _ in range(2))
    hit.reset(), clean.reset()
    np.testing.assert_array_equal(hit.act(seq[0]), clean.act(seq[0]))
    with pytest.raises(ValueError, match=rf"{method}: observations of shape \(7, {layout.size}\).*2 episode"):
        hit.act(seq[1][:7])
    with pytest.raises(ValueError, match=rf"{method}: live of shape"):
        hit.act(seq[1], np.ones(3, bool))
    nan = seq[1].copy()
    nan[7, layout.slice("ref_pos")] = np.nan  # episode 1, auv_2
    with pytest.raises(
        ValueError, match=rf"{method}: non-finite observations of episode 1 auv_2 \(fields ref_pos\)"
    ):
        hit.act(nan)
    live = np.ones(10, bool)
    live[7] = False  # a dead row's observation is not read
    hit_dead, clean_dead = hit.act(nan, live), clean.act(seq[1], live)
    np.testing.assert_array_equal(hit_dead[live], clean_dead[live])
    np.testing.assert_array_equal(hit.act(seq[2]), clean.act(seq[2]))


def test_per_row_parameters_of_a_wrong_value_name_their_episode_and_agent():
    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout
    p = method_params("detm", None, sc.action_mode)
    rows = [p] * 6 + [{**p, "bs.k1": "fast"}] + [p] * 3
    with pytest.raises(ValueError, match=r"detm: bs\.k1 must be a number.*episode 1 auv_1, row 6"):
        build_batch("detm", sc, layout, 10, rows)
    with pytest.raises(ValueError, match="detm: 3 parameter sets for 10 rows"):
        build_batch("detm", sc, layout, 10, [p] * 3)
    with pytest.raises(ValueError, match=r"bs\.k1 must be a number"):  # one value for every row
        build_batch("detm", sc, layout, 10, {**p, "bs.k1": np.ones(10)})


def test_a_non_finite_command_is_refused_naming_the_method_and_rows_and_not_latched():
    from auv_marl.policies.batch import BatchController, BatchPolicy
    from auv_marl.policies.triggers import PeriodicBatch

    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout

    class Flaky(BatchController):
        rows = 10

        def compute(self, F, rows):
            cmd = np.full((10, 4), 0.25)
            cmd[8] = np.nan
            return cmd, {}

    pol = BatchPolicy(
        Flaky(), PeriodicBatch(10, np.ones(10, np.int64)), layout, sc.dt, 10, name="mine", n_agents=5
    )
    pol.reset()
    with pytest.raises(
        ValueError, match=r"mine: Flaky\.compute returned a non-finite command for episode 1 auv_3"
    ):
        pol.act(_obs(sc, 2, 1)[0])
    np.testing.assert_array_equal(pol.command, 0.0)  # nothing latched
