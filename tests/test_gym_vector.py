"""Gymnasium's vector form: ``make_vec`` on the id steps the batched core (the id's
``vector_entry_point``), and each sub-env is, step for step, the single env under Gymnasium's own
``SyncVectorEnv`` (same-step autoreset), through episode ends and resets."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import auv_marl  # noqa: F401  (registers the id)
from auv_marl.central import ENV_ID, CentralFormationVectorEnv


def _pair(B, **kw):
    vec = gymnasium.make_vec(ENV_ID, num_envs=B, vectorization_mode="vector_entry_point", **kw)
    ref = gymnasium.make_vec(
        ENV_ID,
        num_envs=B,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
        **kw,
    )
    return vec, ref


def test_make_vec_steps_the_batched_core_by_default():
    env = gymnasium.make_vec(ENV_ID, num_envs=4, scenario="paper_wc1", max_cycles=5)
    assert isinstance(env, CentralFormationVectorEnv) and env.core.batch == 4
    assert env.observation_space.shape[0] == 4 and env.action_space.shape == (4, 25)


@pytest.mark.parametrize("scenario", ["paper_wc2", "cluttered"])
def test_each_sub_env_is_the_single_env_under_sync_vector_env_through_resets(scenario):
    vec, ref = _pair(3, scenario=scenario, max_cycles=40)
    o1, _ = vec.reset(seed=11)
    o2, _ = ref.reset(seed=11)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    ends = 0
    for k in range(100):
        a = rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32)
        got, want = vec.step(a), ref.step(a)
        for x, y, name in zip(got[:4], want[:4], ("obs", "reward", "terminated", "truncated")):
            np.testing.assert_array_equal(x, y, err_msg=f"{name} at step {k}")
        if got[2].any() or got[3].any():
            ends += 1
            for b in np.flatnonzero(got[4]["_final_obs"]):
                np.testing.assert_array_equal(got[4]["final_obs"][b], want[4]["final_obs"][b])
    assert ends == 2  # the two time limits, each followed by a reset from the sub-env's own stream


def test_bad_actions_are_refused_before_anything_changes():
    vec = CentralFormationVectorEnv(2, "paper_wc1", max_cycles=10)
    clean = CentralFormationVectorEnv(2, "paper_wc1", max_cycles=10)
    vec.reset(seed=0), clean.reset(seed=0)
    a = np.zeros(vec.action_space.shape, np.float32)
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 25\)"):
        vec.step(a[:, :10])
    nan = a.copy()
    nan[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"non-finite values in sub-env\(s\) \[1\]"):
        vec.step(nan)
    with pytest.raises(ValueError, match="real numbers"):
        vec.step(np.full(vec.action_space.shape, "x"))
    np.testing.assert_array_equal(vec.step(a)[0], clean.step(a)[0])
    with pytest.raises(ValueError, match="num_envs"):
        CentralFormationVectorEnv(0)
