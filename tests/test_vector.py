"""The SB3 vector env over the batched core (:mod:`auv_marl.vector`): sub-env layout, seeding,
time-limit ends with bootstrapping information, whole-episode ends on a collision, mixed
auto-resets, and a short PPO run through it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import auv_marl  # noqa: E402
from auv_marl.obstacles import Sphere  # noqa: E402
from auv_marl.scenarios import load_scenario  # noqa: E402
from auv_marl.vector import FormationVecEnv  # noqa: E402


def random_actions(rng, n_envs):
    return rng.uniform(-1, 1, (n_envs, 5)).astype(np.float32)


def test_sub_envs_are_the_agents_of_seeded_episodes():
    """Sub-env b * N + i is agent i of episode b; seed(s) gives episode b the seed s + b, so it is
    bit for bit FormationEnv.reset(seed=s + b) and its steps."""
    venv = FormationVecEnv("paper_wc2", n_episodes=3)
    n = venv.n_agents
    assert venv.num_envs == 3 * n
    seeds = venv.seed(20)
    assert seeds == [20] * n + [21] * n + [22] * n
    obs = venv.reset()
    rng = np.random.default_rng(0)
    acts = [random_actions(rng, venv.num_envs) for _ in range(5)]
    steps = [venv.step(a) for a in acts]
    for b in range(3):
        env = auv_marl.parallel_env("paper_wc2")
        o, _ = env.reset(seed=20 + b)
        np.testing.assert_array_equal(obs[b * n : (b + 1) * n], np.stack([o[a] for a in env.possible_agents]))
        for k, a in enumerate(acts):
            o, r, *_ = env.step({ag: a[b * n + i] for i, ag in enumerate(env.possible_agents)})
            np.testing.assert_array_equal(
                steps[k][0][b * n : (b + 1) * n], np.stack([o[x] for x in env.possible_agents])
            )
            np.testing.assert_array_equal(
                steps[k][1][b * n : (b + 1) * n], np.float32([r[x] for x in env.possible_agents])
            )
    assert venv.observation_space.contains(obs[0]) and venv.action_space.shape == (5,)


def test_time_limit_ends_are_truncations_with_terminal_observations():
    venv = FormationVecEnv("paper_wc1", n_episodes=2, max_cycles=4, seed=0)
    venv.reset()
    zeros = np.zeros((venv.num_envs, 5), np.float32)
    for _ in range(3):
        obs, rew, dones, infos = venv.step(zeros)
        assert not dones.any() and all(i == {} for i in infos)
    last_obs = venv.core.obs.copy()  # not yet the 4th step
    obs, rew, dones, infos = venv.step(zeros)
    assert dones.all()
    for j, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["episode"]["l"] == 4 and info["episode"]["t"] == pytest.approx(0.08)
        f = venv.layout.unpack(info["terminal_observation"])
        assert f["time"] == pytest.approx(0.08)
        assert not np.array_equal(info["terminal_observation"], last_obs.reshape(venv.num_envs, -1)[j])
    # auto-reset: the returned observation is the next episode's first
    assert np.allclose(venv.layout.unpack(obs)["time"], 0.0)
    assert venv.core.k.tolist() == [0, 0]


def test_a_collision_ends_the_whole_episode():
    """terminate_on_collision: the collided agent's sub-env terminates, its team-mates' are
    truncated with their terminal observations; the other episode runs on."""
    base = load_scenario("paper_wc1").replace(terminate_on_collision=True)
    p2 = base.initial.positions[2]
    trap = base.replace(obstacles=(Sphere(center=(p2[0] + 0.55, p2[1], p2[2]), radius=0.4),))
    venv = FormationVecEnv(scenarios=[base, trap], max_cycles=200, seed=1)
    venv.reset()
    n = venv.n_agents
    push = np.zeros((venv.num_envs, 5), np.float32)
    push[:, 0], push[:, 4] = 1.0, 1.0  # full surge north: agent 2 of episode 1 runs into the sphere
    for _ in range(200):
        obs, rew, dones, infos = venv.step(push)
        if dones.any():
            break
    assert not dones[:n].any() and dones[n:].all()
    trunc = [infos[n + i]["TimeLimit.truncated"] for i in range(n)]
    assert trunc[2] is False and sum(trunc) >= n - 2, trunc
    assert all("terminal_observation" in infos[n + i] for i in range(n))
    assert venv.core.k[1] == 0 and venv.core.k[0] > 0


def test_mixed_ends_reset_only_the_finished_episodes():
    short = load_scenario("paper_wc1").replace(duration=0.06)
    venv = FormationVecEnv(scenarios=[load_scenario("paper_wc1"), short], seed=5)
    venv.reset()
    n = venv.n_agents
    rng = np.random.default_rng(3)
    acts = [random_actions(rng, venv.num_envs) for _ in range(6)]
    out = [venv.step(a) for a in acts]
    assert [bool(o[2][n]) for o in out] == [False, False, True, False, False, True]
    assert not any(o[2][:n].any() for o in out)
    env = auv_marl.parallel_env("paper_wc1")
    env.reset(seed=5)
    for k, a in enumerate(acts):
        o, *_ = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
        np.testing.assert_array_equal(out[k][0][:n], np.stack([o[x] for x in env.possible_agents]))


def test_bad_actions_are_refused_before_stepping():
    venv = FormationVecEnv("paper_wc1", n_episodes=1, seed=0)
    venv.reset()
    a = np.zeros((venv.num_envs, 5), np.float32)
    a[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"actions\[3\]"):
        venv.step(a)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 5)))
    assert venv.core.k.tolist() == [0]
    with pytest.raises(ValueError, match="n_episodes"):
        FormationVecEnv("paper_wc1", n_episodes=0)


def test_vec_env_plumbing():
    venv = FormationVecEnv("paper_wc1", n_episodes=2)
    assert venv.get_attr("n_agents", [0, 3]) == [5, 5]
    assert venv.env_is_wrapped(object) == [False] * venv.num_envs
    assert venv.env_method("seed", 7, indices=[0]) == [[7] * 5 + [8] * 5]


def test_short_ppo_run(tmp_path):
    """SB3 PPO over the vector env (with VecMonitor and VecNormalize) learns for a few rollouts,
    saves, loads and acts deterministically."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    torch.set_num_threads(1)
    venv = VecNormalize(VecMonitor(FormationVecEnv("paper_wc1", n_episodes=2, max_cycles=40, seed=0)))
    model = PPO("MlpPolicy", venv, n_steps=40, batch_size=200, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=2 * 400)
    assert model.num_timesteps >= 800
    path = tmp_path / "ppo.zip"
    model.save(path)
    loaded = PPO.load(path, device="cpu")
    obs = venv.reset()
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
