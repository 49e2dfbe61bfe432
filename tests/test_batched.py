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
