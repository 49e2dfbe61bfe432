"""Agents that just ended (reliability issue, item 6): PettingZoo's ``step`` returns a last
observation for them; teams and runners act only for the live agents, and the env either refuses
an action for an agent no longer live with a clear error (default) or ignores it on request
(``dead_actions="ignore"``, what TorchRL's PettingZoo wrapper needs)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import auv_marl
from auv_marl.experiments.runner import run_episode
from auv_marl.obstacles import Sphere
from auv_marl.policies.registry import make_team
from auv_marl.scenarios import load_scenario, save_scenario


def trap(duration=4.0):
    """paper_wc1 ending an agent's episode on collision, with a sphere on follower 2's start."""
    base = load_scenario("paper_wc1").replace(terminate_on_collision=True, duration=duration)
    p2 = base.initial.positions[2]
    return base.replace(obstacles=(Sphere(center=(p2[0] + 0.55, p2[1], p2[2]), radius=0.4),))


def test_readme_loop_runs_past_a_terminated_agent():
    env = auv_marl.parallel_env(trap())
    team = make_team("pd", env.scenario, env.layout)
    obs, _ = env.reset(seed=0)
    team.reset(0)
    ended = None
    while env.agents:
        obs, _, term, _, _ = env.step(team.act(obs, env.agents))
        if ended is None and any(term.values()):
            ended = [a for a, v in term.items() if v]
            assert set(obs) > set(env.agents)  # the last observation of the ended agent
    assert ended == ["auv_2"] and env.time == pytest.approx(4.0)


def test_run_episode_and_the_cli_survive_a_collision_ending(tmp_path):
    traj, rec = run_episode(trap(), "pd", 0)
    assert traj.collided[:, 2].any()
    path = tmp_path / "trap.toml"
    save_scenario(trap(duration=1.0), path)
    cmd = [sys.executable, "-m", "auv_marl.experiments.cli", "run", "-s", str(path), "-m", "pd"]
    r = subprocess.run([*cmd, "-o", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr


def test_an_action_for_an_ended_agent_is_refused_or_ignored():
    sc = trap()
    strict, lenient, twin = (auv_marl.parallel_env(sc, dead_actions=m) for m in ("raise", "ignore", "raise"))
    for e in (strict, lenient, twin):
        e.reset(seed=1)
    act = {a: np.r_[0.2, 0.0, 0.0, 0.0, 1.0] for a in strict.possible_agents}
    for e in (strict, lenient, twin):
        e.step(act)
    assert "auv_2" not in strict.agents
    with pytest.raises(ValueError, match="no longer live.*dead_actions='ignore'"):
        strict.step(act)
    lenient.step(act)  # the action for auv_2 is dropped
    twin.step({a: act[a] for a in twin.agents})
    np.testing.assert_array_equal(lenient.true_states, twin.true_states)
    assert lenient.trigger_counts.tolist() == twin.trigger_counts.tolist()
    with pytest.raises(ValueError, match="dead_actions"):
        auv_marl.parallel_env("paper_wc1", dead_actions="drop")


def test_the_aec_form_validates_each_action_and_never_wedges():
    """Reliability issue, item 7: a NaN action for auv_0 is refused at auv_0's own step, naming it;
    the next valid actions play exactly as in a twin that never saw the bad one."""
    bad, twin = auv_marl.env("paper_wc1", max_cycles=5), auv_marl.env("paper_wc1", max_cycles=5)
    bad.reset(seed=3)
    twin.reset(seed=3)
    good = np.r_[0.1, 0.0, 0.0, 0.0, 1.0].astype(np.float32)
    with pytest.raises(ValueError, match=r"auv_0.*non-finite"):
        bad.step(np.r_[np.nan, 0, 0, 0, 1.0])
    with pytest.raises(ValueError, match=r"auv_0.*shape"):
        bad.step(np.zeros(3))
    for _ in range(10):
        for e in (bad, twin):
            e.step(good)
    np.testing.assert_array_equal(bad.unwrapped.true_states, twin.unwrapped.true_states)
    assert bad.agent_selection == twin.agent_selection


@pytest.mark.parametrize("seed", [-1, 1.5, "abc", True, np.float64(2.0)])
def test_bad_seeds_are_refused_naming_seed(seed):
    env = auv_marl.parallel_env("paper_wc1")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)
    env.reset(seed=np.int64(3))  # numpy integers are integers


@pytest.mark.parametrize("options", ["fast", [1], 3])
def test_bad_reset_options_are_refused(options):
    with pytest.raises(TypeError, match="options"):
        auv_marl.parallel_env("paper_wc1").reset(seed=0, options=options)


@pytest.mark.parametrize("max_cycles", [float("nan"), float("inf"), True, 0, 2.5, "10"])
def test_bad_max_cycles_are_refused(max_cycles):
    with pytest.raises(ValueError, match="max_cycles"):
        auv_marl.parallel_env("paper_wc1", max_cycles=max_cycles)


def test_scenario_gaps_are_closed():
    """Reliability issue, item 8 (part): non-finite start headings and a duration shorter than one
    step are refused naming the key."""
    wc1 = load_scenario("paper_wc1")
    with pytest.raises(auv_marl.ScenarioError, match="initial.headings"):
        wc1.replace(initial=type(wc1.initial)(positions=wc1.initial.positions, headings=(float("nan"),) * 5))
    with pytest.raises(auv_marl.ScenarioError, match="duration"):
        wc1.replace(duration=1e-9)
