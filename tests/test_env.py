"""Tests of the formation environment: the PettingZoo API, spaces, the observation layout, trigger
semantics, info, determinism, bad input, divergence, collisions and closed-loop sanity."""

from __future__ import annotations

import functools
import pickle

import gymnasium
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg", force=True)  # headless: render_mode="human" must not open a window

from pettingzoo.test import (  # noqa: E402
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    state_test,
)

import auv_marl  # noqa: E402
from auv_marl import INFO_KEYS  # noqa: E402
from auv_marl.disturbances import CompositeForce, OceanCurrent  # noqa: E402
from auv_marl.obstacles import Cylinder, Sphere  # noqa: E402
from auv_marl.reward import REWARD_TERMS  # noqa: E402
from auv_marl.scenarios import PRESETS, Initial, Mismatch, ScenarioError, load_scenario  # noqa: E402

N_AGENTS = 5


# ---------------------------------------------------------------------------------------- helpers
def short(name: str, duration: float = 2.0, action_mode: str = "moment"):
    """A preset cut to a short episode, in the moment mode whose action contract these tests pin
    (the presets run in the heading set-point mode: tests/test_heading_mode.py)."""
    return load_scenario(name).replace(duration=duration, action_mode=action_mode)


def act(x=0.0, y=0.0, z=0.0, n=0.0, trig=-1.0) -> np.ndarray:
    return np.array([x, y, z, n, trig], dtype=np.float32)


def all_act(env, trig=-1.0, cmd=(0.0, 0.0, 0.0, 0.0)) -> dict:
    return {a: act(*cmd, trig=trig) for a in env.agents}


def random_actions(env, rng) -> dict:
    return {a: rng.uniform(-1.0, 1.0, 5).astype(np.float32) for a in env.agents}


def info_equal(i1: dict, i2: dict) -> bool:
    if set(i1) != set(i2):
        return False
    return all(
        set(i1[a]) == set(i2[a]) and all(np.array_equal(i1[a][k], i2[a][k]) for k in i1[a]) for a in i1
    )


def dict_arrays_equal(d1: dict, d2: dict) -> bool:
    return set(d1) == set(d2) and all(np.array_equal(d1[k], d2[k]) for k in d1)


def assert_steps_equal(out1, out2):
    obs1, rew1, term1, trunc1, info1 = out1
    obs2, rew2, term2, trunc2, info2 = out2
    assert dict_arrays_equal(obs1, obs2), "observations differ"
    assert rew1 == rew2, "rewards differ"
    assert term1 == term2 and trunc1 == trunc2, "terminations / truncations differ"
    assert info_equal(info1, info2), "infos differ"


def run_team(env, seed: int):
    """Run the PD team (its defaults, every step) over the whole episode; yield (obs, infos) after
    every step."""
    from auv_marl.policies.registry import build

    obs, _ = env.reset(seed=seed)
    team = build("pd", env.scenario, env.layout)
    team.reset(seed)
    while env.agents:
        obs, _, _, _, infos = env.step(team.act(obs))
        yield obs, infos


# ---------------------------------------------------------------------------------------- PettingZoo API
@pytest.mark.parametrize("name", PRESETS)
def test_parallel_api(name):
    parallel_api_test(auv_marl.parallel_env(name), num_cycles=40)


@pytest.mark.parametrize("name", PRESETS)
def test_parallel_seed(name):
    parallel_seed_test(lambda: auv_marl.parallel_env(name, max_cycles=30), num_cycles=30)


@pytest.mark.parametrize("name", PRESETS)
def test_aec_api(name):
    # max_cycles 12 < num_cycles: the play test also runs an episode to its end
    api_test(auv_marl.env(name, max_cycles=12), num_cycles=20)


@pytest.mark.parametrize("name", PRESETS)
def test_state(name):
    state_test(auv_marl.env(name), auv_marl.parallel_env(name), num_cycles=10)


def _check_frame(frame) -> bool:
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 100 and frame.shape[1] > 100
    colours = np.unique(frame.reshape(-1, 3), axis=0)
    assert len(colours) >= 8, f"frame looks blank: {len(colours)} distinct colours"
    # the leader's marker colour (#d62728) is drawn somewhere
    leader = np.array([0xD6, 0x27, 0x28])
    assert (np.abs(frame.astype(int) - leader).max(axis=-1) <= 12).any(), "no leader-coloured pixel"
    return True


@pytest.mark.parametrize("name", ["paper_wc1", "cluttered"])
def test_render(name):
    render_test(
        functools.partial(auv_marl.env, name, max_cycles=20), custom_tests={"rgb_array": _check_frame}
    )


def test_render_frames_change_and_no_render_mode_returns_none():
    env = auv_marl.parallel_env(short("obstacles"), render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    for _ in range(30):
        env.step(all_act(env, trig=1.0, cmd=(1.0, 1.0, 0.0, 0.0)))
    f1 = env.render()
    _check_frame(f0)
    _check_frame(f1)
    assert f0.shape == f1.shape and not np.array_equal(f0, f1)
    env.close()
    plain = auv_marl.parallel_env(short("paper_wc1"))
    plain.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None


def test_the_frames_colour_scale_and_agents_are_labelled_inside_the_frame():
    """The rgb_array frame's colour bar says what it encodes and in which unit, and its label is
    drawn inside the frame (it used to fall off its right edge); a legend keys each AUV's colour
    by the env's agent name (with the paper's number)."""
    env = auv_marl.parallel_env(short("obstacles"), render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    r = env._renderer
    label = r._cbar.ax.yaxis.label
    assert "depth" in label.get_text() and "[m]" in label.get_text()
    renderer = r.canvas.get_renderer()
    frame = r.fig.bbox
    for artist in (label, *r.fig.legends[0].get_texts()):
        box = artist.get_window_extent(renderer)
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1, (
            artist.get_text()
        )
    names = [t.get_text() for t in r.fig.legends[0].get_texts()]
    assert [n.split(" ")[0] for n in names[:-1]] == env.possible_agents
    assert names[0] == "auv_0 (AUV1, leader)" and names[-1] == "leader reference"
    env.close()


def test_both_faces_take_dead_actions_alike():
    """``dead_actions`` is one option of both faces (parallel and AEC, and PettingZoo's module
    convention), with the same default and values, refused alike when unknown, and documented
    in each factory."""
    import inspect

    from auv_marl import formation_v1
    from auv_marl.formation import DEAD_ACTIONS

    assert DEAD_ACTIONS == ("raise", "ignore")
    for factory in (auv_marl.parallel_env, auv_marl.env, auv_marl.raw_env, formation_v1.env):
        assert inspect.signature(factory).parameters["dead_actions"].default == "raise"
        assert "dead_actions" in factory.__doc__ and '"ignore"' in factory.__doc__, factory
        with pytest.raises(ValueError, match="dead_actions: 'drop' is not one of"):
            factory("paper_wc1", dead_actions="drop")
    assert auv_marl.parallel_env("paper_wc1", dead_actions="ignore").dead_actions == "ignore"
    assert auv_marl.env("paper_wc1", dead_actions="ignore").env.dead_actions == "ignore"  # its ValidatedAEC


def test_max_cycles():
    max_cycles_test(auv_marl)


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_bad_max_cycles_and_render_mode_are_rejected(bad):
    with pytest.raises(ValueError, match="max_cycles"):
        auv_marl.parallel_env("paper_wc1", max_cycles=bad)
    with pytest.raises(ValueError, match="render_mode"):
        auv_marl.parallel_env("paper_wc1", render_mode="ansi")


# ---------------------------------------------------------------------------------------- spaces
@pytest.mark.parametrize("name", PRESETS)
def test_spaces_equal_per_agent_cached_and_bounded(name):
    env = auv_marl.parallel_env(name)
    agents = env.possible_agents
    assert agents == [f"auv_{i}" for i in range(env.scenario.n_agents)]
    first_obs, first_act = env.observation_space(agents[0]), env.action_space(agents[0])
    for a in agents:  # equal for every agent, each agent's own object, cached
        assert env.observation_space(a) == first_obs and env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) == first_act and env.action_space(a) is env.action_space(a)
        assert a == agents[0] or env.action_space(a) is not first_act
    assert first_act == gymnasium.spaces.Box(-1.0, 1.0, (5,), dtype=np.float32)
    assert first_act.dtype == np.float32 and first_act.shape == (5,)
    assert isinstance(first_obs, gymnasium.spaces.Box) and first_obs.dtype == np.float32
    assert first_obs.shape == (env.layout.size,)
    assert np.all(np.isfinite(first_obs.low)) and np.all(np.isfinite(first_obs.high))
    assert np.all(first_obs.low < first_obs.high)
    with pytest.raises(KeyError, match="auv_99"):
        env.observation_space("auv_99")
    with pytest.raises(KeyError, match="auv_99"):
        env.action_space("auv_99")


@pytest.mark.parametrize("name", PRESETS)
def test_observations_float32_inside_bounds_with_random_actions(name):
    env = auv_marl.parallel_env(name, max_cycles=150)
    space = env.observation_space("auv_0")
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents)
    steps = 0
    while True:
        for o in obs.values():
            assert o.dtype == np.float32 and o.shape == space.shape
            assert np.all(np.isfinite(o)) and space.contains(o)
        assert env.state_space.contains(env.state())
        if not env.agents:
            break
        obs, *_ = env.step(random_actions(env, rng))
        steps += 1
    assert steps == 150


# ---------------------------------------------------------------------------------------- ObsLayout
def test_layout_unpack_pack_round_trip():
    env = auv_marl.parallel_env("cluttered")
    L = env.layout
    space = env.observation_space("auv_0")
    space.seed(0)
    for _ in range(5):
        obs = space.sample()
        fields = L.unpack(obs)
        assert set(fields) == set(L.names)
        for name in L.names:
            expected = L.shape(name)
            assert fields[name].shape == (() if expected == (1,) else expected)
            assert np.array_equal(np.asarray(fields[name]).reshape(-1), obs[L.slice(name)])
        assert np.array_equal(L.pack(**fields), obs)
    # slices tile the vector exactly, in order
    stops = 0
    for name in L.names:
        sl = L.slice(name)
        assert sl.start == stops
        stops = sl.stop
    assert stops == L.size
    # batched unpack gives the same fields
    batch = np.stack([space.sample() for _ in range(3)])
    fb = L.unpack(batch)
    for i in range(3):
        fi = L.unpack(batch[i])
        assert all(np.array_equal(fb[k][i], fi[k]) for k in L.names)
    with pytest.raises(KeyError, match="nonsense"):
        L.pack(nonsense=1.0)
    with pytest.raises(ValueError):
        L.unpack(np.zeros(L.size + 1))


def test_leader_ref_pos_is_the_reference_and_followers_see_no_preview():
    sc = short("paper_wc1")
    env = auv_marl.parallel_env(sc)
    L = env.layout
    assert L.preview > 0
    obs, infos = env.reset(seed=0)
    for k in range(6):
        t = infos["auv_0"]["t"]
        assert t == pytest.approx(k * sc.dt, abs=1e-12)
        p, v, a = sc.reference.evaluate(t)
        lead = L.unpack(obs["auv_0"])
        assert np.array_equal(lead["ref_pos"], p.astype(np.float32))
        assert np.array_equal(lead["ref_vel"], v.astype(np.float32))
        assert np.array_equal(lead["ref_acc"], a.astype(np.float32))
        assert lead["role"] == 1.0 and lead["ref_valid"] == 1.0 and lead["ref_age"] == 0.0
        assert lead["time"] == np.float32(t)
        tp = t + sc.observation.preview_dt * np.arange(1, L.preview + 1)
        pp, pv, _ = sc.reference.evaluate(tp)
        np.testing.assert_allclose(lead["preview_pos"], pp, rtol=0, atol=1e-5)
        np.testing.assert_allclose(lead["preview_vel"], pv, rtol=0, atol=1e-6)
        assert np.any(lead["preview_pos"] != 0)
        for i in range(1, sc.n_agents):
            f = L.unpack(obs[f"auv_{i}"])
            assert f["role"] == 0.0
            assert np.all(f["preview_pos"] == 0) and np.all(f["preview_vel"] == 0)
        obs, _, _, _, infos = env.step(all_act(env, trig=1.0, cmd=(0.2, 0.1, 0.0, 0.0)))


def test_follower_ref_valid_after_first_leader_packet_and_ref_age_grows():
    sc = short("paper_wc1")
    assert sc.channel.ideal
    env = auv_marl.parallel_env(sc)
    L = env.layout
    obs, _ = env.reset(seed=0)
    for i in range(1, sc.n_agents):
        f = L.unpack(obs[f"auv_{i}"])
        assert f["ref_valid"] == 0.0
        assert np.all(f["ref_pos"] == 0)
    x0 = env.true_states[0]
    acts = all_act(env)
    acts["auv_0"] = act(trig=1.0)  # only the leader triggers, once
    obs, *_ = env.step(acts)
    for i in range(1, sc.n_agents):
        f = L.unpack(obs[f"auv_{i}"])
        assert f["ref_valid"] == 1.0
        assert f["ref_age"] == pytest.approx(sc.dt, abs=1e-6)
        assert np.array_equal(f["ref_pos"], x0[:3].astype(np.float32))  # noise-free: the true start
        assert f["ref_psi"] == pytest.approx(x0[5], abs=1e-6)
    for k in range(2, 6):
        obs, *_ = env.step(all_act(env))
        for i in range(1, sc.n_agents):
            f = L.unpack(obs[f"auv_{i}"])
            assert f["ref_valid"] == 1.0
            assert f["ref_age"] == pytest.approx(k * sc.dt, abs=1e-6)
            assert np.array_equal(f["ref_pos"], x0[:3].astype(np.float32))


def test_held_tau_is_the_last_triggered_command_clipped_and_held():
    sc = short("paper_wc1")
    env = auv_marl.parallel_env(sc)
    L = env.layout
    obs, _ = env.reset(seed=0)
    for a in env.agents:
        f = L.unpack(obs[a])
        assert np.all(f["held_tau"] == 0) and f["since_trigger"] == 0.0
    cmd = (2.0, -3.0, 0.5, 0.25)  # outside the box on X, Y: clipped to the limits
    acts = all_act(env)
    acts["auv_2"] = act(*cmd, trig=1.0)
    obs, _, _, _, infos = env.step(acts)
    held = np.array([1.0, -1.0, 0.5, 0.25], dtype=np.float32)
    assert np.array_equal(L.unpack(obs["auv_2"])["held_tau"], held)
    tau_max = np.asarray(env.plant.tau_max)
    np.testing.assert_allclose(
        infos["auv_2"]["tau"],
        [tau_max[0], -tau_max[1], 0.5 * tau_max[2], 0, 0, 0.25 * tau_max[5]],
        rtol=1e-12,
    )
    assert L.unpack(obs["auv_2"])["since_trigger"] == pytest.approx(sc.dt, abs=1e-6)
    for k in range(2, 8):
        acts = all_act(env, trig=-1.0, cmd=(-0.9, 0.9, -0.9, 0.9))  # different command, no trigger
        acts["auv_2"] = act(-0.7, 0.7, -0.7, 0.7, trig=-0.01)
        obs, _, _, _, infos = env.step(acts)
        f = L.unpack(obs["auv_2"])
        assert np.array_equal(f["held_tau"], held)
        assert f["since_trigger"] == pytest.approx(k * sc.dt, abs=1e-5)
        for a in ("auv_0", "auv_1", "auv_3", "auv_4"):
            g = L.unpack(obs[a])
            assert np.all(g["held_tau"] == 0)
            assert g["since_trigger"] == pytest.approx(k * sc.dt, abs=1e-5)  # since the episode start
    # a new trigger replaces the held command and resets since_trigger
    acts = all_act(env)
    acts["auv_2"] = act(-0.1, 0.2, -0.3, 0.4, trig=1.0)
    obs, *_ = env.step(acts)
    f = L.unpack(obs["auv_2"])
    assert np.array_equal(f["held_tau"], np.array([-0.1, 0.2, -0.3, 0.4], dtype=np.float32))
    assert f["since_trigger"] == pytest.approx(sc.dt, abs=1e-6)


# ---------------------------------------------------------------------------------------- triggers
def _expected_tau(env, cmd4):
    tau_max = np.asarray(env.plant.tau_max, dtype=float)
    c = np.clip(np.asarray(cmd4, dtype=np.float32).astype(float), -1, 1)  # actions are float32
    return np.array([c[0] * tau_max[0], c[1] * tau_max[1], c[2] * tau_max[2], 0.0, 0.0, c[3] * tau_max[5]])


def test_trigger_latches_command_and_non_trigger_holds_it():
    sc = short("paper_wc1")  # ideal channel, leader+neighbours graph
    env = auv_marl.parallel_env(sc)
    env.reset(seed=0)
    c1 = (0.3, -0.2, 0.1, 0.05)
    obs, rew, _, _, infos = env.step(all_act(env, trig=1.0, cmd=c1))
    for a in env.agents:
        assert infos[a]["triggered"] and infos[a]["packets_sent"] == 1
        np.testing.assert_allclose(infos[a]["tau"], _expected_tau(env, c1), rtol=1e-12)
    # trigger exactly 0 and negative: nothing changes, nothing is sent
    for trig in (0.0, -0.5, -1.0):
        obs, rew, _, _, infos = env.step(all_act(env, trig=trig, cmd=(-0.9, 0.9, -0.9, 0.9)))
        for a in env.agents:
            assert not infos[a]["triggered"]
            assert infos[a]["packets_sent"] == 0 and infos[a]["packets_received"] == 0
            np.testing.assert_allclose(infos[a]["tau"], _expected_tau(env, c1), rtol=1e-12)
        assert env.channel.n_pending == 0
    # a tiny positive trigger latches a new command and broadcasts
    c3 = (-0.4, 0.6, 0.0, -0.2)
    acts = all_act(env, trig=-1.0, cmd=c3)
    acts["auv_3"] = act(*c3, trig=1e-4)
    obs, rew, _, _, infos = env.step(acts)
    np.testing.assert_allclose(infos["auv_3"]["tau"], _expected_tau(env, c3), rtol=1e-12)
    assert infos["auv_3"]["triggered"] and infos["auv_3"]["packets_sent"] == 1
    for a in ("auv_0", "auv_1", "auv_2", "auv_4"):
        np.testing.assert_allclose(infos[a]["tau"], _expected_tau(env, c1), rtol=1e-12)
        assert infos[a]["packets_sent"] == 0
    # leader+neighbours: every other follower hears auv_3; the leader listens to nobody
    assert [infos[f"auv_{i}"]["packets_received"] for i in range(5)] == [0, 1, 1, 0, 1]


def test_trigger_counts_and_trigger_cost_match_the_actions():
    sc = short("paper_wc2", 3.0)
    env = auv_marl.parallel_env(sc)
    w = sc.reward
    assert w.trigger_price > 0
    rng = np.random.default_rng(5)
    obs, infos = env.reset(seed=5)
    for a in env.agents:
        assert infos[a]["triggers"] == 0 and infos[a]["r_trigger"] == 0.0 and not infos[a]["triggered"]
    counts = np.zeros(sc.n_agents, dtype=int)
    n_trig_steps = n_idle_steps = 0
    while env.agents:
        acts = random_actions(env, rng)
        acts["auv_1"][4] = 0.0 if counts[1] % 2 else acts["auv_1"][4]  # exercise the boundary too
        obs, rew, _, _, infos = env.step(acts)
        for a, u in acts.items():
            i = int(a.split("_")[1])
            fired = bool(u[4] > 0)
            counts[i] += fired
            assert infos[a]["triggered"] is fired
            assert infos[a]["triggers"] == counts[i]
            if fired:
                assert infos[a]["r_trigger"] == -w.trigger_price
                n_trig_steps += 1
            else:
                assert infos[a]["r_trigger"] == 0.0
                n_idle_steps += 1
        assert np.array_equal(env.trigger_counts, counts)
    assert n_trig_steps > 50 and n_idle_steps > 50
    assert env.trigger_counts.sum() == counts.sum() > 0


# ---------------------------------------------------------------------------------------- info
@pytest.mark.parametrize("name", PRESETS)
def test_info_keys_and_reward_is_the_sum_of_its_terms(name):
    assert len(set(INFO_KEYS)) == len(INFO_KEYS)
    assert set(REWARD_TERMS) <= set(INFO_KEYS)
    env = auv_marl.parallel_env(short(name, 0.5))
    rng = np.random.default_rng(2)
    obs, infos = env.reset(seed=2)
    assert set(infos) == set(env.possible_agents)
    for a, info in infos.items():
        assert set(info) == set(INFO_KEYS), f"{a} at reset: {set(info) ^ set(INFO_KEYS)}"
        assert info["t"] == 0.0 and info["triggers"] == 0 and info["diverged"] is False
    steps = 0
    while env.agents:
        live = list(env.agents)
        obs, rew, term, trunc, infos = env.step(random_actions(env, rng))
        steps += 1
        assert set(infos) == set(rew) == set(obs) == set(term) == set(trunc) == set(live)
        for a, info in infos.items():
            assert set(info) == set(INFO_KEYS), f"{a} at step {steps}: {set(info) ^ set(INFO_KEYS)}"
            assert np.shape(info["z1"]) == (3,) and np.shape(info["z2"]) == (3,)
            assert np.shape(info["tau_d"]) == (6,) and np.shape(info["lumped"]) == (3,)
            assert np.shape(info["tau"]) == (6,)
            assert info["t"] == pytest.approx(steps * env.scenario.dt, abs=1e-12)
            assert isinstance(rew[a], float)
            total = sum(info[k] for k in REWARD_TERMS)
            assert rew[a] == pytest.approx(total, rel=1e-12, abs=1e-12)
            for k in REWARD_TERMS:
                assert info[k] <= 0.0
            np.testing.assert_allclose(
                info["r_z1"], -env.scenario.reward.z1 * np.sum(np.square(info["z1"])), rtol=1e-12
            )
            np.testing.assert_allclose(
                info["r_z2"], -env.scenario.reward.z2 * np.sum(np.square(info["z2"])), rtol=1e-12
            )
    assert steps == env.scenario.steps


def test_info_z1_is_the_formation_error_of_the_true_states():
    sc = short("paper_wc2", 0.2)  # with sensor noise: errors use the true states
    env = auv_marl.parallel_env(sc)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    offsets = np.vstack([np.zeros(3), np.asarray(sc.formation.offsets)])
    while env.agents:
        _, _, _, _, infos = env.step(random_actions(env, rng))
        x = env.true_states
        t = infos["auv_0"]["t"]
        p_ref = sc.reference.evaluate(t)[0]
        np.testing.assert_allclose(infos["auv_0"]["z1"], x[0, :3] - p_ref, atol=1e-12)
        for i in range(1, sc.n_agents):
            np.testing.assert_allclose(infos[f"auv_{i}"]["z1"], x[i, :3] - x[0, :3] - offsets[i], atol=1e-12)


# ---------------------------------------------------------------------------------------- determinism
def _rollout(env, seed, steps, action_seed=123):
    rng = np.random.default_rng(action_seed)
    out = [env.reset(seed=seed)]
    for _ in range(steps):
        out.append(env.step(random_actions(env, rng)))
    return out


def test_same_seed_same_actions_identical_rollouts():
    sc = load_scenario("paper_wc2")
    assert sc.noise.active and sc.current.varying and any(sc.force.noise)
    r1 = _rollout(auv_marl.parallel_env(sc), 11, 200)
    r2 = _rollout(auv_marl.parallel_env(sc), 11, 200)
    (o1, i1), (o2, i2) = r1[0], r2[0]
    assert dict_arrays_equal(o1, o2) and info_equal(i1, i2)
    for s1, s2 in zip(r1[1:], r2[1:]):
        assert_steps_equal(s1, s2)


def test_reset_with_the_same_seed_replays_the_episode():
    env = auv_marl.parallel_env("paper_wc2")
    r1 = _rollout(env, 4, 80)
    r2 = _rollout(env, 4, 80)  # same env object, reset again
    assert dict_arrays_equal(r1[0][0], r2[0][0])
    for s1, s2 in zip(r1[1:], r2[1:]):
        assert_steps_equal(s1, s2)


def test_different_seeds_give_different_disturbances():
    sc = load_scenario("paper_wc2")
    r1 = _rollout(auv_marl.parallel_env(sc), 1, 3)
    r2 = _rollout(auv_marl.parallel_env(sc), 2, 3)
    for a in r1[1][4]:
        assert not np.array_equal(r1[1][4][a]["tau_d"], r2[1][4][a]["tau_d"])
        assert np.any(r1[1][4][a]["tau_d"] != 0)
    assert not np.array_equal(r1[3][0]["auv_0"], r2[3][0]["auv_0"])


@pytest.mark.parametrize("name", ["paper_wc2", "cluttered"])  # cluttered: delayed, jittered, lossy channel
def test_pickle_round_trip_mid_episode_continues_identically(name):
    env = auv_marl.parallel_env(name)
    rng = np.random.default_rng(9)
    env.reset(seed=9)
    for _ in range(50):
        env.step(random_actions(env, rng))
    copy = pickle.loads(pickle.dumps(env))
    assert copy is not env and copy.time == env.time
    assert np.array_equal(copy.state(), env.state())
    for _ in range(100):
        acts = random_actions(env, rng)
        assert_steps_equal(env.step(acts), copy.step({a: u.copy() for a, u in acts.items()}))
    assert np.array_equal(copy.trigger_counts, env.trigger_counts)


def test_pickle_with_a_renderer():
    env = auv_marl.parallel_env(short("paper_wc1"), render_mode="rgb_array")
    env.reset(seed=0)
    env.step(all_act(env, trig=1.0))
    env.render()
    copy = pickle.loads(pickle.dumps(env))
    acts = all_act(env, trig=1.0, cmd=(0.1, 0.1, 0.0, 0.0))
    assert_steps_equal(env.step(acts), copy.step(acts))
    assert copy.render().shape == env.render().shape


# ---------------------------------------------------------------------------------------- bad input
def _valid(env, k=0):
    return {a: act(0.1 * k, -0.05, 0.02, 0.01 * i, trig=1.0) for i, a in enumerate(env.agents)}


def _bad_nan(acts):
    return {**acts, "auv_4": act(0.0, np.nan, 0.0, 0.0, 1.0)}


def _bad_inf(acts):
    return {**acts, "auv_2": act(np.inf, 0.0, 0.0, 0.0, 1.0)}


def _bad_inf_trigger(acts):
    return {**acts, "auv_1": act(0.0, 0.0, 0.0, 0.0, -np.inf)}


def _bad_short(acts):
    return {**acts, "auv_3": np.zeros(4, np.float32)}


def _bad_2d(acts):
    return {**acts, "auv_3": np.zeros((5, 1), np.float32)}


def _bad_scalar(acts):
    return {**acts, "auv_0": 1.0}


def _bad_text(acts):
    return {**acts, "auv_4": "full ahead"}


def _bad_unknown(acts):
    return {**acts, "auv_9": act(trig=1.0)}


def _bad_missing(acts):
    return {a: u for a, u in acts.items() if a != "auv_3"}


def _bad_list(acts):
    return list(acts.values())


def _bad_array(acts):
    return np.stack(list(acts.values()))


def _bad_numeric_strings(acts):
    return {**acts, "auv_1": np.array(["1", "0", "0", "0", "1"])}


def _bad_complex(acts):
    return {**acts, "auv_2": np.array([1j, 0, 0, 0, 1])}


def _bad_bool(acts):
    return {**acts, "auv_0": np.array([True, False, False, False, True])}


def _bad_mixed(acts):
    return {**acts, "auv_3": [1.0, 0.0, 0.0, 0.0, "1"]}


BAD_INPUTS = {
    "numeric-strings": (_bad_numeric_strings, ValueError, r"auv_1.*real numbers"),
    "complex": (_bad_complex, ValueError, r"auv_2.*real numbers"),
    "bool": (_bad_bool, ValueError, r"auv_0.*real numbers"),
    "mixed": (_bad_mixed, ValueError, r"auv_3.*real numbers"),
    "nan": (_bad_nan, ValueError, r"auv_4.*non-finite"),
    "inf": (_bad_inf, ValueError, r"auv_2.*non-finite"),
    "inf-trigger": (_bad_inf_trigger, ValueError, r"auv_1.*non-finite"),
    "short": (_bad_short, ValueError, r"auv_3.*shape \(5,\).*\(4,\)"),
    "2d": (_bad_2d, ValueError, r"auv_3.*shape"),
    "scalar": (_bad_scalar, ValueError, r"auv_0.*shape"),
    "text": (_bad_text, ValueError, r"auv_4"),
    "unknown-agent": (_bad_unknown, ValueError, r"unknown agent 'auv_9'"),
    "missing-agent": (_bad_missing, ValueError, r"missing live agent.*auv_3"),
    "list": (_bad_list, TypeError, r"dict.*list"),
    "array": (_bad_array, TypeError, r"dict.*ndarray"),
}


def _snapshot(env):
    return (
        env.state().copy(),
        env.true_states,
        env.time,
        env.trigger_counts,
        list(env.agents),
        pickle.dumps(env),
    )


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises_clearly_and_changes_nothing(case):
    make_bad, exc, match = BAD_INPUTS[case]
    sc = load_scenario("paper_wc2")  # noise, varying current, force noise: any stray draw shows
    env, fresh = auv_marl.parallel_env(sc), auv_marl.parallel_env(sc)
    env.reset(seed=3)
    fresh.reset(seed=3)
    for k in range(3):
        assert_steps_equal(env.step(_valid(env, k)), fresh.step(_valid(fresh, k)))
    before = _snapshot(env)
    with pytest.raises(exc, match=match):
        env.step(make_bad(_valid(env, 7)))
    after = _snapshot(env)
    assert np.array_equal(before[0], after[0]), "state() changed"
    assert np.array_equal(before[1], after[1])
    assert before[2] == after[2] and np.array_equal(before[3], after[3]) and before[4] == after[4]
    assert before[5] == after[5], "the env's internal state changed"
    # a valid step still works and matches an env that never saw the bad input
    for k in range(3, 6):
        assert_steps_equal(env.step(_valid(env, k)), fresh.step(_valid(fresh, k)))


def test_step_before_reset_raises():
    env = auv_marl.parallel_env("paper_wc1")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: act() for a in env.possible_agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    env.reset(seed=0)
    env.step({a: act() for a in env.possible_agents})


def test_step_after_the_episode_ended_raises_and_reset_recovers():
    env = auv_marl.parallel_env("paper_wc1", max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        obs, rew, term, trunc, infos = env.step(all_act(env))
    assert env.agents == [] and all(trunc.values()) and not any(term.values())
    before = env.state().copy()
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step({})
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step({a: act() for a in env.possible_agents})
    assert np.array_equal(env.state(), before)
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents and set(obs) == set(env.agents)
    env.step(all_act(env))


# ---------------------------------------------------------------------------------------- divergence
def _force(index, value):
    def go(env):
        env.core.x[0][index] = value  # the true state of the one episode

    return go


DIVERGE = {
    "far": _force((0, 0), 1e9),
    "nan-velocity": _force((2, 7), np.nan),
    "inf-depth": _force((3, 2), -np.inf),
    # stays finite and in the arena: only the rate bound catches it (the roll damping and stabiliser
    # slow 500 rad/s down within the step, but not below the 50 rad/s bound)
    "spinning": _force((1, 9), 500.0),
    "fast": _force((4, 6), 80.0),
}


def _check_diverged_step(env, out):
    obs, rew, term, trunc, infos = out
    assert set(trunc) == set(env.possible_agents) and all(trunc.values())
    assert env.agents == []
    space = env.observation_space("auv_0")
    for a in env.possible_agents:
        assert infos[a]["diverged"] is True
        assert np.all(np.isfinite(obs[a])) and space.contains(obs[a])
        assert np.isfinite(rew[a])
    assert np.all(np.isfinite(env.true_states))
    assert env.state_space.contains(env.state())


@pytest.mark.parametrize("case", list(DIVERGE))
def test_forced_divergence_truncates_everyone(case):
    env = auv_marl.parallel_env("paper_wc1")
    obs, infos = env.reset(seed=0)
    assert not any(i["diverged"] for i in infos.values())
    DIVERGE[case](env)
    _check_diverged_step(env, env.step(all_act(env, trig=1.0)))
    with pytest.raises(RuntimeError):
        env.step({})
    obs, infos = env.reset(seed=0)  # and a reset clears it
    assert not any(i["diverged"] for i in infos.values()) and len(env.agents) == N_AGENTS


def test_leaving_a_tiny_arena_truncates_with_diverged():
    sc = load_scenario("paper_wc1").replace(arena=23.0)  # leader starts at y = 22
    env = auv_marl.parallel_env(sc)
    env.reset(seed=0)
    history = []
    while env.agents:
        history.append(env.step(all_act(env, trig=1.0, cmd=(0.0, 1.0, 0.0, 0.0))))  # full thrust east
    assert 10 < len(history) < sc.steps  # it took a while, and it ended early
    assert not any(info["diverged"] for info in history[-2][4].values())
    assert not any(history[-2][3].values())
    _check_diverged_step(env, history[-1])


def test_starting_outside_the_arena_is_refused_naming_the_start():
    # (it used to load and diverge at the first step: the reliability review's finding)
    with pytest.raises(ScenarioError, match=r"initial\.positions\[0\].*outside the arena"):
        load_scenario("paper_wc1").replace(arena=5.0)


# ---------------------------------------------------------------------------------------- collisions
def _overlapping_scenario(**kw):
    sc = short("paper_wc1")
    pos = [list(p) for p in sc.initial.positions]
    pos[1] = [pos[0][0] + 0.3, pos[0][1], pos[0][2]]  # 0.3 m apart, radius 0.4 each
    return sc.replace(initial=Initial(positions=tuple(map(tuple, pos)), headings=sc.initial.headings), **kw)


def test_overlapping_vehicles_collide():
    sc = _overlapping_scenario()
    env = auv_marl.parallel_env(sc)
    r = env.plant.radius
    obs, infos = env.reset(seed=0)
    assert infos["auv_0"]["clearance"] == pytest.approx(0.3 - 2 * r, abs=1e-9)
    _, rewards, term, _, step_infos = env.step(all_act(env))
    for out_infos in (infos, step_infos):
        for a in ("auv_0", "auv_1"):
            assert out_infos[a]["collided"] is True
            assert out_infos[a]["clearance"] < 0
            assert out_infos[a]["r_collision"] == -sc.reward.collision
            assert out_infos[a]["r_barrier"] < -sc.reward.barrier  # deeper than touching
        for a in ("auv_2", "auv_3", "auv_4"):
            assert out_infos[a]["collided"] is False and out_infos[a]["r_collision"] == 0.0
            assert out_infos[a]["clearance"] > 0
    for (
        a,
        info,
    ) in step_infos.items():  # the reward still is the sum of its terms, collision and barrier included
        assert rewards[a] == pytest.approx(sum(info[k] for k in REWARD_TERMS), rel=1e-12)
    assert rewards["auv_0"] < -sc.reward.collision
    assert not any(term.values()) and len(env.agents) == N_AGENTS  # not terminated by default


def test_obstacle_at_a_start_position_collides_and_terminates_when_asked():
    base = short("paper_wc1")
    start = base.initial.positions[3]
    obstacles = (Sphere(center=start, radius=1.0), Cylinder(center=(50.0, 50.0), radius=1.0))
    for terminate in (False, True):
        sc = base.replace(obstacles=obstacles, terminate_on_collision=terminate)
        env = auv_marl.parallel_env(sc)
        obs, infos = env.reset(seed=0)
        assert infos["auv_3"]["collided"] and infos["auv_3"]["clearance"] < 0
        assert infos["auv_3"]["clearance"] == pytest.approx(-1.0 - env.plant.radius, abs=1e-9)
        assert infos["auv_3"]["r_collision"] == -sc.reward.collision
        obs, rew, term, trunc, infos = env.step(all_act(env))
        assert infos["auv_3"]["collided"] and infos["auv_3"]["r_collision"] == -sc.reward.collision
        for a in ("auv_0", "auv_1", "auv_2", "auv_4"):
            assert not infos[a]["collided"] and not term[a]
        assert term["auv_3"] is terminate and not trunc["auv_3"]
        if terminate:
            assert env.agents == ["auv_0", "auv_1", "auv_2", "auv_4"]
            with pytest.raises(ValueError, match="auv_3.*no longer live"):
                env.step({a: act() for a in env.possible_agents})
            obs, rew, term, trunc, infos = env.step(all_act(env))  # the others carry on
            assert set(obs) == set(env.agents) == {"auv_0", "auv_1", "auv_2", "auv_4"}
            assert "auv_3" not in infos
        else:
            assert len(env.agents) == N_AGENTS


def test_terminate_on_collision_terminates_both_overlapping_vehicles():
    env = auv_marl.parallel_env(_overlapping_scenario(terminate_on_collision=True))
    env.reset(seed=0)
    _, _, term, trunc, _ = env.step(all_act(env))
    assert term == {"auv_0": True, "auv_1": True, "auv_2": False, "auv_3": False, "auv_4": False}
    assert env.agents == ["auv_2", "auv_3", "auv_4"]


# ---------------------------------------------------------------------------------------- closed loop
def test_attitude_stays_small_under_pd_with_every_disturbance():
    sc = load_scenario("paper_wc1")
    assert any(sc.force.amplitude) and any(sc.current.velocity) and sc.mismatch.mass != 0
    env = auv_marl.parallel_env(sc)
    worst, steps = 0.0, 0
    for _ in run_team(env, seed=0):
        worst = max(worst, float(np.abs(env.true_states[:, 3:5]).max()))
        steps += 1
    assert steps == sc.steps == 2500
    assert np.degrees(worst) < 10.0, f"|phi|/|theta| reached {np.degrees(worst):.2f} deg"
    assert worst > 0.0  # the disturbances do tilt the vehicles


def test_attitude_stays_small_with_random_actions_on_paper_wc2():
    sc = load_scenario("paper_wc2")
    env = auv_marl.parallel_env(sc)
    space = env.observation_space("auv_0")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    worst, steps = 0.0, 0
    while env.agents:
        obs, _, _, trunc, infos = env.step(random_actions(env, rng))
        worst = max(worst, float(np.abs(env.true_states[:, 3:5]).max()))
        steps += 1
        if steps % 50 == 0 or not env.agents:
            assert all(space.contains(o) for o in obs.values())
    assert steps == sc.steps
    assert not infos["auv_0"]["diverged"]
    assert np.degrees(worst) < 10.0, f"|phi|/|theta| reached {np.degrees(worst):.2f} deg"


def test_pd_team_converges_without_disturbances():
    sc = load_scenario("paper_wc1").replace(
        force=CompositeForce(), current=OceanCurrent(), mismatch=Mismatch()
    )
    env = auv_marl.parallel_env(sc)
    infos = None
    for _, infos in run_team(env, seed=0):  # noqa: B007  (the last step's infos)
        pass
    assert infos is not None and infos["auv_0"]["t"] == pytest.approx(sc.duration)
    errors = {a: float(np.linalg.norm(i["z1"])) for a, i in infos.items()}
    assert set(errors) == set(env.possible_agents)
    assert max(errors.values()) < 0.2, errors


# ---------------------------------------------------------------------------------------- rotating formation
def _rz(psi, o):
    c, s = np.cos(psi), np.sin(psi)
    o = np.asarray(o, dtype=float)
    return np.array([c * o[0] - s * o[1], s * o[0] + c * o[1], o[2]])


def _rotating_scenario(neighbours):
    from auv_marl.scenarios import Formation, ObservationConfig

    sc = short("paper_wc1", 1.0)
    return sc.replace(
        formation=Formation(offsets=sc.formation.offsets, rotate_with_leader=True),
        initial=Initial(positions=sc.initial.positions, headings=(np.pi / 2, 0.0, 0.0, 0.0, 0.0)),
        observation=ObservationConfig(neighbours=neighbours),
    )


def test_rotating_formation_offsets_and_errors():
    sc = _rotating_scenario(neighbours=0)
    env = auv_marl.parallel_env(sc)
    L = env.layout
    offsets = np.asarray(sc.formation.offsets)
    obs, infos = env.reset(seed=0)
    # before the leader's first packet a follower knows no heading: the offset is unrotated
    np.testing.assert_allclose(L.unpack(obs["auv_1"])["offset"], offsets[0], atol=1e-6)
    obs, _, _, _, infos = env.step(all_act(env, trig=1.0))
    x = env.true_states
    for i in range(1, sc.n_agents):
        psi_pkt = L.unpack(obs[f"auv_{i}"])["ref_psi"]
        assert psi_pkt == pytest.approx(np.pi / 2, abs=1e-6)
        np.testing.assert_allclose(
            L.unpack(obs[f"auv_{i}"])["offset"], _rz(psi_pkt, offsets[i - 1]), atol=1e-5
        )
        np.testing.assert_allclose(
            infos[f"auv_{i}"]["z1"], x[i, :3] - x[0, :3] - _rz(x[0, 5], offsets[i - 1]), atol=1e-12
        )


def test_rotating_formation_with_neighbour_slots():
    sc = _rotating_scenario(neighbours=4)
    env = auv_marl.parallel_env(sc)
    L = env.layout
    offsets = np.vstack([np.zeros(3), np.asarray(sc.formation.offsets)])
    env.reset(seed=0)
    env.step(all_act(env, trig=1.0))
    obs, *_ = env.step(all_act(env, trig=1.0))
    for i in range(1, sc.n_agents):
        f = L.unpack(obs[f"auv_{i}"])
        assert f["nb_valid"].sum() == 3  # the other three followers
        for k in range(L.neighbours):
            if f["nb_valid"][k]:
                j = int(f["nb_id"][k])
                np.testing.assert_allclose(f["nb_offset"][k], _rz(f["ref_psi"], offsets[j]), atol=1e-5)
