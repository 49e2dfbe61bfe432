"""RLlib's route (``auv_marl.wrappers.rllib_env``, RLlib's ``ParallelPettingZooEnv`` underneath):
the agent order is the env's in every process, whatever the string hashing; an AUV that collides
ends alone while the others go on; a shared PPO policy
(``policy_mapping_fn``) trains for two iterations on local Ray with one remote env runner, and a
checkpoint restores to the same weights and the same greedy actions.

ray[rllib] 2.61 pins gymnasium 1.2.2, so these run in their own virtual environment (`make
test-rllib`, which also runs the Gymnasium and PettingZoo conformance tests there)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip(
    "ray.rllib.algorithms.ppo",
    reason="RLlib (ray[rllib]) is not installed here: its route runs in make test-rllib",
)
torch = pytest.importorskip("torch")

from auv_marl.wrappers import rllib_env  # noqa: E402

from .test_dead_agents import trap  # noqa: E402
from .test_packaging import ENV  # noqa: E402

pytestmark = [pytest.mark.routes, pytest.mark.xdist_group("ray")]
AGENTS = [f"auv_{i}" for i in range(5)]


def test_agent_order_is_the_envs_in_every_process():
    code = (
        "import json; from auv_marl.wrappers import rllib_env; e = rllib_env({'max_cycles': 3}); "
        "print(json.dumps([e.agents, e.possible_agents, list(e.observation_space), list(e.action_space)]))"
    )
    seen = set()
    for h in ("1", "2", "3"):
        r = subprocess.run(
            [sys.executable, "-c", code],
            env={**ENV, "PYTHONHASHSEED": h},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        seen.add(r.stdout.strip())
    assert len(seen) == 1 and json.loads(seen.pop()) == [AGENTS] * 4


def test_an_auv_that_collides_ends_alone_and_bad_config_is_refused():
    env = rllib_env({"scenario": trap(duration=0.1)})  # 5 steps; auv_2 starts on a sphere
    obs, _ = env.reset(seed=0)
    assert list(obs) == AGENTS
    obs, _, term, trunc, _ = env.step({a: np.zeros(5, np.float32) for a in obs})
    assert term["auv_2"] and not term["__all__"] and not trunc["__all__"] and set(obs) == set(AGENTS)
    acting = [a for a in AGENTS if a != "auv_2"]
    for _ in range(4):
        obs, _, term, trunc, _ = env.step({a: np.zeros(5, np.float32) for a in acting})
        assert list(obs) == acting
    assert trunc["__all__"] and env.agents == AGENTS
    with pytest.raises(ValueError, match="max_cyles"):
        rllib_env({"max_cyles": 3})


def test_the_readmes_rllib_snippet_runs(tmp_path):
    from .test_packaging import run_route_snippets

    run_route_snippets("ray[rllib]", tmp_path)
    assert (tmp_path / "results" / "rllib-ppo").is_dir()


def test_shared_ppo_trains_on_ray_and_restores_from_its_checkpoint(ray_cluster, tmp_path):
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.columns import Columns
    from ray.tune.registry import register_env

    register_env("auv_formation", rllib_env)
    config = (
        PPOConfig()
        # auv_2 collides on its first step of every episode and the others go on: RLlib's env
        # runner and its env check take an agent that ends alone
        .environment("auv_formation", env_config={"scenario": trap(duration=1.0)})
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
        .env_runners(num_env_runners=1, rollout_fragment_length=50, num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=500, minibatch_size=250, num_epochs=1)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        for _ in range(2):
            result = algo.train()
        runners = result["env_runners"]
        assert result["training_iteration"] == 2
        assert runners["num_env_steps_sampled_lifetime"] == 1000
        assert set(runners["num_module_steps_sampled"]) == {"shared"}  # one policy for all five
        assert set(runners["agent_episode_returns_mean"]) == set(AGENTS)
        steps = runners["num_agent_steps_sampled"]
        assert steps["auv_2"] < steps["auv_0"] == steps["auv_4"]
        assert np.isfinite(runners["episode_return_mean"])
        module = algo.get_module("shared")
        before = {k: v.clone() for k, v in module.state_dict().items()}
        algo.save(str(tmp_path / "ckpt"))
    finally:
        algo.stop()

    restored = Algorithm.from_checkpoint(str(tmp_path / "ckpt"))
    try:
        again = restored.get_module("shared")
        after = again.state_dict()
        assert before.keys() == after.keys()
        for k in before:
            torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)
        obs = torch.as_tensor(np.stack([rllib_env({}).reset(seed=s)[0]["auv_1"] for s in range(3)]))
        with torch.no_grad():
            a = module.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
            b = again.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert restored.training_iteration == 2
    finally:
        restored.stop()
