"""TorchRL's route (``auv_marl.wrappers.torchrl_env``, ``PettingZooWrapper`` underneath): its specs
pass TorchRL's own ``check_env_specs``; a rollout is the native env's episode, step for step; an
AUV that collides is masked out while the formation goes on to its time limit (``use_mask=True``,
``done_on_any=False``, the env ignoring the actions TorchRL still sends for it)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.envs.utils import check_env_specs  # noqa: E402

import auv_marl  # noqa: E402
from auv_marl.wrappers import torchrl_env  # noqa: E402

from .test_dead_agents import trap  # noqa: E402

pytestmark = pytest.mark.routes
ACTION = np.array([0.2, 0.0, 0.0, 0.0, 1.0], np.float32)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def constant(td):
    td.set(("auv", "action"), torch.as_tensor(ACTION).expand(5, 5).clone())
    return td


def native_rewards(scenario, seed, after_seeding=True):
    """The native env's per-step rewards (NaN once an agent has ended): the episode after a
    ``reset(seed=seed)`` (what a wrapper made with ``seed`` rolls out: TorchRL seeds by resetting
    once), or that seeded episode itself."""
    env = auv_marl.parallel_env(scenario)
    env.reset(seed=seed)
    if after_seeding:
        env.reset()
    out = []
    while env.agents:
        _, r, *_ = env.step({a: ACTION for a in env.agents})
        out.append([r.get(a, np.nan) for a in env.possible_agents])
    return np.array(out)


def test_specs_pass_torchrls_check_and_one_group_holds_the_formation():
    env = torchrl_env("paper_wc1", max_cycles=10, seed=0)
    assert env.group_map == {"auv": [f"auv_{i}" for i in range(5)]}
    check_env_specs(env)
    size = auv_marl.parallel_env("paper_wc1").layout.size
    assert env.observation_spec["auv", "observation"].shape == (5, size)
    assert env.full_action_spec["auv", "action"].shape == (5, 5)
    with pytest.raises(ValueError, match="done_on_any"):
        torchrl_env("paper_wc1", done_on_any=True)


def test_a_rollout_is_the_native_episode_and_a_collided_auv_is_masked_out():
    sc = trap(duration=2.0)
    td = torchrl_env(sc, seed=0).rollout(1000, constant)
    steps = round(sc.duration / sc.dt)
    assert td.batch_size == (steps,)  # the formation went on to its time limit
    done = td["next", "done"].squeeze(-1)
    assert not done[:-1].any() and done[-1]
    mask = td["next", "auv", "mask"]
    assert not mask[:, 2].any()  # auv_2 hit the sphere on its first step
    assert mask[:-1][:, [0, 1, 3, 4]].all()  # the others stay live until the end
    term, trunc = td["next", "auv", "terminated"][:, 2, 0], td["next", "auv", "truncated"][:, 2, 0]
    assert term[0] and not trunc[0] and not td["next", "terminated"][0].item()  # its own ending step
    assert term[1:].all() and trunc[1:].all()  # then TorchRL's fill for an absent agent: both True
    ours = td["next", "auv", "reward"].squeeze(-1).numpy()
    ref = native_rewards(sc, seed=0)
    live = [0, 1, 3, 4]
    np.testing.assert_allclose(ours[:, live], ref[:, live], rtol=1e-5, atol=1e-5)


def test_a_seed_fixes_the_episodes_and_reset_with_a_seed_is_the_native_seeded_episode():
    sc = trap(duration=0.4)
    a, b = (torchrl_env(sc, seed=7).rollout(100, constant) for _ in range(2))
    torch.testing.assert_close(a["next", "auv", "observation"], b["next", "auv", "observation"])
    env = torchrl_env(sc, seed=0)
    td = env.rollout(100, constant, auto_reset=False, tensordict=env.reset(seed=7))
    live = [0, 1, 3, 4]
    ours = td["next", "auv", "reward"].squeeze(-1).numpy()[:, live]
    np.testing.assert_allclose(
        ours, native_rewards(sc, 7, after_seeding=False)[:, live], rtol=1e-5, atol=1e-5
    )
    assert not np.allclose(ours, native_rewards(sc, 7)[:, live], rtol=1e-5, atol=1e-5)


def test_the_readmes_torchrl_snippet_runs(tmp_path):
    from .test_packaging import run_route_snippets

    r = run_route_snippets("torchrl", tmp_path)
    assert "torch.Size([100])" in r.stdout
