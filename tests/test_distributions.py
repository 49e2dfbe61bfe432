"""Scenario distributions (:mod:`auv_marl.distributions`): seeded draws that keep the base's
structure, a batch drawing each episode's scenario from its own stream, auto-resets that redraw."""

from __future__ import annotations

import numpy as np
import pytest

import auv_marl
from auv_marl.core import EpisodeStreams, FormationCore
from auv_marl.distributions import DISTRIBUTIONS, ScenarioDistribution, list_distributions, load_distribution
from auv_marl.scenarios import ScenarioError, load_scenario


def test_train_draws_are_seeded_valid_and_varied():
    dist = load_distribution("train")
    draws = [dist.sample(np.random.default_rng(s)) for s in range(12)]
    assert dist.sample(np.random.default_rng(3)) == draws[3]
    base = load_scenario(dist.base)
    for d in draws:
        assert d.n_agents == base.n_agents and d.dt == base.dt and d.reference == base.reference
        assert d.observation == base.observation and d.channel.graph == base.channel.graph
        assert len(d.obstacle_set()) <= dist.max_obstacles
        assert d.channel.delay_steps <= dist.delay_steps[1]
        # obstacles never sit on a start position
        if len(d.obstacle_set()):
            from auv_marl.obstacles import clearance

            assert (clearance(np.asarray(d.initial.positions), d.plant.radius, d.obstacle_set()) > 0.5).all()
    for field in ("initial", "formation", "current", "force", "mismatch", "noise", "channel"):
        assert len({repr(getattr(d, field)) for d in draws}) > 6, field
    assert any(len(d.obstacles) for d in draws) and any(not d.obstacles for d in draws)
    assert "train" in list_distributions() and "train" in DISTRIBUTIONS
    with pytest.raises(ScenarioError, match="unknown distribution"):
        load_distribution("evaluation")
    with pytest.raises(ScenarioError, match="loss_prob"):
        ScenarioDistribution(name="bad", description="", loss_prob=(0.0, 1.0))


def test_a_batch_draws_each_episode_from_its_own_stream():
    """Episode b reset with seed s plays dist.sample(<s's scenario stream>), bit for bit the same
    as that drawn scenario run alone with seed s (the scenario stream is separate from the others)."""
    dist = load_distribution("train")
    core = FormationCore.from_distribution(dist, 3)
    seeds = [4, 5, 6]
    core.reset(seeds=seeds)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (20, 3, 5, 5))
    obs = [core.step(a).obs.copy() for a in acts]
    for b, s in enumerate(seeds):
        drawn = dist.sample(EpisodeStreams.spawn(s).scenario)
        assert core.scenarios[b] == drawn
        env = auv_marl.parallel_env(drawn)
        env.reset(seed=s)
        for k, a in enumerate(acts):
            o, *_ = env.step({x: a[b, i] for i, x in enumerate(env.possible_agents)})
            np.testing.assert_array_equal(
                obs[k][b], np.stack([o[x] for x in env.possible_agents]), err_msg=f"{b} {k}"
            )


def test_auto_resets_redraw():
    pytest.importorskip("stable_baselines3")
    from auv_marl.vector import FormationVecEnv

    venv = FormationVecEnv(distribution="train", n_episodes=2, max_cycles=3, seed=0)
    venv.reset()
    first = list(venv.core.scenarios)
    z = np.zeros((venv.num_envs, 5), np.float32)
    for _ in range(3):
        venv.step(z)
    assert all(a != b for a, b in zip(first, venv.core.scenarios))
