"""The Gymnasium and PettingZoo conventions third-party libraries rely on: the registered
centralised Gymnasium form passes Gymnasium's and SB3's checkers, PettingZoo's ``*_v0`` module,
per-agent space objects, and a ``render`` that takes RLlib's call."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import auv_marl
from auv_marl import formation_v1
from auv_marl.central import ENV_ID, CentralFormationEnv


def test_central_env_is_registered_and_passes_gymnasiums_and_sb3s_checkers():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(ENV_ID, scenario="paper_wc1", max_cycles=20)
    assert isinstance(env.unwrapped, CentralFormationEnv)
    check_env(env.unwrapped, skip_render_check=True)
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3.check_env(CentralFormationEnv("paper_wc1", max_cycles=20), warn=True)


def test_central_env_is_the_parallel_env_stacked():
    c = CentralFormationEnv("paper_wc1", max_cycles=5)
    p = auv_marl.parallel_env("paper_wc1", max_cycles=5)
    co, _ = c.reset(seed=4)
    po, _ = p.reset(seed=4)
    np.testing.assert_array_equal(co, np.concatenate([po[a] for a in p.possible_agents]))
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, c.action_space.shape).astype(np.float32)
        co, r, term, trunc, info = c.step(a)
        po, pr, *_ = p.step({name: a[5 * i : 5 * i + 5] for i, name in enumerate(p.possible_agents)})
        np.testing.assert_array_equal(co, np.concatenate([po[n] for n in p.possible_agents]))
        assert r == pytest.approx(sum(pr.values()), rel=1e-12) and set(info["agents"]) == set(pr)
    assert trunc and not term  # the time limit ends the team's episode
    with pytest.raises(ValueError, match="shape"):
        c.step(np.zeros(3, np.float32))


def test_pettingzoo_module_convention_and_per_agent_spaces():
    assert formation_v1.parallel_env("paper_wc1").metadata["name"] == "auv_formation_v1"
    aec = formation_v1.env("paper_wc1")
    aec.reset(seed=0)
    assert aec.agents == sorted(aec.agents, key=lambda a: int(a.split("_")[1]))  # a stable order
    p = formation_v1.parallel_env("paper_wc1")
    s0, s1 = p.action_space("auv_0"), p.action_space("auv_1")
    assert s0 == s1 and s0 is not s1  # seeding one agent's space leaves the others alone
    s0.seed(1)
    s1.seed(2)
    assert not np.array_equal(s0.sample(), s1.sample())


def test_render_takes_rllibs_call_and_refuses_another_mode():
    p = auv_marl.parallel_env("paper_wc1", render_mode="rgb_array", max_cycles=3)
    p.reset(seed=0)
    frame = p.render(p.render_mode)  # what RLlib's ParallelPettingZooEnv.render() passes
    assert frame.ndim == 3 and frame.shape[2] == 3
    with pytest.raises(ValueError, match="render_mode"):
        p.render("human")


def test_supersuit_route_seeds_bootstraps_time_limits_and_keeps_final_infos():
    """SB3 through SuperSuit (auv_marl.wrappers.sb3_vec_env): PPO(seed=) works and is seeded; a
    time-limit end is flagged truncated (SB3 bootstraps from it) with its terminal observation; the
    final step's infos are the final step's, the reset's travel apart; VecMonitor sees episodes."""
    pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecMonitor

    from auv_marl.scenarios import load_scenario
    from auv_marl.wrappers import RESET_INFO, sb3_vec_env

    sc = load_scenario("paper_wc1").replace(duration=0.2)  # 10 steps
    with pytest.raises(ValueError, match="n_envs"):
        sb3_vec_env(sc, n_envs=0)

    def weights(seed):
        venv = VecMonitor(sb3_vec_env(sc, n_envs=2))
        model = sb3.PPO("MlpPolicy", venv, seed=seed, n_steps=8, batch_size=40, n_epochs=1, device="cpu")
        model.learn(16)
        return [p.detach().numpy().copy() for p in model.policy.parameters()]

    a, b, c = weights(0), weights(0), weights(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))

    venv = VecMonitor(sb3_vec_env(sc, n_envs=2))
    assert venv.num_envs == 2 * sc.n_agents
    venv.seed(5)
    first = venv.reset()
    venv.seed(5)
    np.testing.assert_array_equal(venv.reset(), first)  # the seed reaches the formations
    assert "reset_info" not in venv.venv.reset_infos[0]  # SB3 sees the reset's own infos
    unseeded = sb3_vec_env(sc, n_envs=2)  # no seed: the formations' draws still differ
    unseeded.reset()
    for _ in range(3):
        o, *_ = unseeded.step(np.zeros((unseeded.num_envs, 5), np.float32))
    assert not np.array_equal(o[:5], o[5:])
    for k in range(10):
        obs, _, dones, infos = venv.step(np.zeros((venv.num_envs, 5), np.float32))
        if k < 9:
            assert not dones.any()
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True and info["terminal_observation"].shape == obs.shape[1:]
        assert info["t"] == pytest.approx(0.2) and info[RESET_INFO]["t"] == 0.0
        assert info["episode"]["l"] == 10
