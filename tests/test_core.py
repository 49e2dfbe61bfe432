"""The batched core (:mod:`auv_marl.core`): an episode of a batch is bit for bit the same seed
run alone, whatever the other episodes are; a partial reset restarts only its episodes; the
pure observation assembly (:func:`auv_marl.layout.build_observation`) on hand-built cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import auv_marl
from auv_marl.channel import ChannelConfig
from auv_marl.core import FormationCore
from auv_marl.layout import ObsInputs, ObsLayout, build_observation
from auv_marl.packets import PACKET_SIZE, make_packets
from auv_marl.scenarios import Formation, load_scenario

STEPS = 60


def solo_run(scenario, seed, actions, reset_at=None, reset_seed=None):
    """Observations, rewards and chosen infos of one FormationEnv over ``actions`` (T, N, 5)."""
    env = auv_marl.parallel_env(scenario)
    obs, infos = env.reset(seed=seed)
    rec = [(np.stack([obs[a] for a in env.possible_agents]), None)]
    for k, act in enumerate(actions):
        if reset_at is not None and k == reset_at:
            obs, infos = env.reset(seed=reset_seed)
            rec.append((np.stack([obs[a] for a in env.possible_agents]), None))
        obs, rew, term, trunc, infos = env.step({a: act[i] for i, a in enumerate(env.possible_agents)})
        rec.append(
            (
                np.stack([obs[a] for a in env.possible_agents]),
                np.array(
                    [
                        [rew[a], infos[a]["clearance"], infos[a]["packets_received"]]
                        for a in env.possible_agents
                    ]
                ),
            )
        )
    return rec


def batch_scenarios():
    """Episodes that differ in what a batch may hold per episode: obstacles, channel, noise,
    disturbances, plant mismatch, start layout and formation."""
    wc1 = load_scenario("paper_wc1")
    lossy = wc1.replace(channel=ChannelConfig(graph="leader+neighbours", delay_steps=2, loss_prob=0.3))
    moved = wc1.replace(
        formation=Formation(offsets=tuple((o[0] + 0.5, o[1] - 0.5, o[2]) for o in wc1.formation.offsets)),
    )
    return [
        wc1,
        load_scenario("obstacles"),
        load_scenario("paper_wc2").replace(channel=lossy.channel),
        moved,
    ]


def test_batch_member_equals_solo_run():
    scenarios = batch_scenarios()
    B, n = len(scenarios), scenarios[0].n_agents
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (B, STEPS, n, 5))
    seeds = [11, 12, 13, 14]
    core = FormationCore(scenarios)
    out = core.reset(seeds=seeds)
    got = [[(out.obs[b].copy(), None)] for b in range(B)]
    for k in range(STEPS):
        out = core.step(actions[:, k])
        for b in range(B):
            extra = np.stack([out.reward[b], out.clearance[b], out.received[b]], axis=-1)
            got[b].append((out.obs[b].copy(), extra))
    for b in range(B):
        want = solo_run(scenarios[b], seeds[b], actions[b])
        for k, ((o1, e1), (o2, e2)) in enumerate(zip(got[b], want)):
            np.testing.assert_array_equal(o1, o2, err_msg=f"episode {b} obs at step {k}")
            if e1 is not None:
                np.testing.assert_array_equal(e1, e2, err_msg=f"episode {b} reward/info at step {k}")


def test_partial_reset_restarts_only_its_episodes():
    """Episode 1 is reset mid-run with a new seed; episodes 0 and 2 go on as if nothing happened,
    and episode 1 continues exactly as a fresh run of its new seed."""
    sc = load_scenario("paper_wc2")
    B, n, at = 3, sc.n_agents, 25
    rng = np.random.default_rng(8)
    actions = rng.uniform(-1, 1, (B, STEPS, n, 5))
    core = FormationCore([sc] * B)
    core.reset(seeds=[1, 2, 3])
    obs = {b: [] for b in range(B)}
    for k in range(STEPS):
        if k == at:
            out = core.reset(seeds=[99], episodes=[1])
            obs[1].append(out.obs[1].copy())
            assert core.k.tolist() == [at, 0, at]
        out = core.step(actions[:, k])
        for b in range(B):
            obs[b].append(out.obs[b].copy())
    for b, seed in ((0, 1), (2, 3)):
        want = [o for o, _ in solo_run(sc, seed, actions[b])[1:]]
        np.testing.assert_array_equal(np.array(obs[b]), np.array(want), err_msg=f"episode {b}")
    want = solo_run(sc, 2, actions[1], reset_at=at, reset_seed=99)
    np.testing.assert_array_equal(np.array(obs[1][at:]), np.array([o for o, _ in want[at + 1 :]]))


def test_episodes_end_independently():
    """Per-episode step limits: the shorter episode's agents end, the other runs on; stepping a
    batch with an ended episode asks for its reset first."""
    sc = load_scenario("paper_wc1")
    core = FormationCore([sc, sc.replace(duration=0.1)])
    core.reset(seeds=[0, 1])
    act = np.zeros((2, sc.n_agents, 5))
    for _ in range(5):
        out = core.step(act)
    assert out.truncated.tolist() == [False, True]
    assert core.alive[0].all() and not core.alive[1].any()
    with pytest.raises(RuntimeError, match="reset"):
        core.step(act)
    core.reset(episodes=[1])
    core.step(act)
    assert core.k.tolist() == [6, 1]


def test_batch_structure_is_checked():
    wc1 = load_scenario("paper_wc1")
    with pytest.raises(auv_marl.ScenarioError, match="dt"):
        FormationCore([wc1, wc1.replace(dt=0.04, duration=50.0)])
    with pytest.raises(auv_marl.ScenarioError, match="reference"):
        FormationCore([wc1, load_scenario("cluttered")])
    with pytest.raises(ValueError, match="seeds"):
        FormationCore([wc1, wc1]).reset(seeds=[1])


def test_rotating_offsets_follow_the_known_heading():
    """offsets_ned: Rz(psi) o for the episode's leader heading, per agent, and per listener."""
    wc1 = load_scenario("paper_wc1")
    sc = wc1.replace(formation=dataclasses.replace(wc1.formation, rotate_with_leader=True))
    core = FormationCore([sc, sc])
    o = core.offsets_body

    def rz(psi, v):
        c, s = np.cos(psi), np.sin(psi)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])

    psi = np.array([0.3, -1.2])
    got = core.offsets_ned(psi)
    for b in range(2):
        for i in range(sc.n_agents):
            np.testing.assert_allclose(got[b, i], rz(psi[b], o[b, i]), atol=1e-15)
    own = np.array([[0.1, 0.2, 0.3, 0.4, 0.5], [0.0, -0.1, -0.2, -0.3, -0.4]])
    got = core.offsets_ned(own)
    np.testing.assert_allclose(got[1, 3], rz(own[1, 3], o[1, 3]), atol=1e-15)
    table = core.offsets_ned(own[..., None])
    assert table.shape == (2, 5, 5, 3)
    np.testing.assert_allclose(table[0, 2, 4], rz(own[0, 2], o[0, 4]), atol=1e-15)
    # and the env runs with it: a follower's own offset rotates with the leader heading it heard
    env = auv_marl.parallel_env(sc, max_cycles=3)
    env.reset(seed=0)
    env.step({a: np.r_[0, 0, 0, 0, 1.0] for a in env.agents})
    obs, *_ = env.step({a: np.r_[0, 0, 0, 0, 1.0] for a in env.agents})
    f = env.layout.unpack(obs["auv_2"])
    np.testing.assert_allclose(f["offset"], rz(f["ref_psi"], o[0, 2]), atol=1e-6)


# --------------------------------------------------------------------- the pure observation
def _inputs(B=1, n=3, K=2, Ko=2, P=2, **over):
    z = np.zeros
    base = dict(
        meas=z((B, n, 12)),
        vel_ned=z((B, n, 3)),
        t=np.full(B, 2.0),
        offset=z((B, n, 3)),
        ref_pos=z((B, 3)),
        ref_vel=z((B, 3)),
        ref_acc=z((B, 3)),
        ref_psi=z(B),
        ref_r=z(B),
        preview_pos=z((B, P, 3)),
        preview_vel=z((B, P, 3)),
        lead_packet=z((B, n, PACKET_SIZE)),
        lead_valid=z((B, n), bool),
        nb_id=z((B, n, K), np.int64),
        nb_packet=z((B, n, K, PACKET_SIZE)),
        nb_valid=z((B, n, K), bool),
        nb_offset=z((B, n, K, 3)),
        obs_kind=z((B, n, Ko)),
        obs_rel=z((B, n, Ko, 3)),
        obs_radius=z((B, n, Ko)),
        obs_valid=z((B, n, Ko), bool),
        obs_distance=z((B, n, Ko)),
        sensor_range=15.0,
        held_tau=z((B, n, 4)),
        since_trigger=z((B, n)),
    )
    base.update(over)
    return ObsInputs(**base)


LAYOUT = ObsLayout(preview=2, neighbours=2, obstacles=2, n_agents=3)


def test_observation_leader_gets_the_reference_and_preview():
    x = _inputs(
        ref_pos=np.array([[1.0, 2.0, 3.0]]),
        ref_psi=np.array([0.5]),
        preview_pos=np.arange(6.0).reshape(1, 2, 3),
    )
    f = LAYOUT.unpack(build_observation(LAYOUT, x)[0])
    np.testing.assert_array_equal(f["ref_pos"][0], [1, 2, 3])
    assert f["ref_valid"][0] == 1 and f["ref_age"][0] == 0 and f["ref_psi"][0] == np.float32(0.5)
    np.testing.assert_array_equal(f["preview_pos"][0], np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(f["preview_pos"][1:], 0)  # followers have no preview
    np.testing.assert_array_equal(f["role"], [1, 0, 0])
    np.testing.assert_array_equal(f["index"], [0, 0.5, 1])


def test_observation_follower_with_and_without_a_packet():
    pkt = np.zeros((1, 3, PACKET_SIZE))
    pkt[0, 1] = make_packets(
        np.array([0]), [[5.0, 6.0, 7.0]], [[0.1, 0, 0]], [[0, 0, 0]], [0.2], 1.5, r=[0.03]
    )[0]
    x = _inputs(lead_packet=pkt, lead_valid=np.array([[False, True, False]]))
    f = LAYOUT.unpack(build_observation(LAYOUT, x)[0])
    np.testing.assert_array_equal(f["ref_pos"][1], [5, 6, 7])
    assert f["ref_valid"][1] == 1 and f["ref_age"][1] == pytest.approx(0.5)
    assert f["ref_psi"][1] == np.float32(0.2) and f["ref_r"][1] == np.float32(0.03)
    # no packet yet: invalid, and as old as the layout's horizon
    assert f["ref_valid"][2] == 0 and f["ref_age"][2] == LAYOUT.horizon


def test_observation_masks_empty_neighbour_and_obstacle_slots():
    nb = np.zeros((1, 3, 2, PACKET_SIZE))
    nb[0, 1, 0, 1:4] = [9.0, 8.0, 7.0]
    nb[0, 1, 0, 12] = 1.0
    nb[0, 1, 1, 1:4] = [99.0, 99.0, 99.0]  # a stale slot marked invalid must not show
    x = _inputs(
        nb_packet=nb,
        nb_valid=np.array([[[False, False], [True, False], [False, False]]]),
        nb_id=np.array([[[0, 0], [2, 0], [0, 0]]]),
        nb_offset=np.ones((1, 3, 2, 3)),
        obs_valid=np.array([[[True, False], [False, False], [False, False]]]),
        obs_kind=np.ones((1, 3, 2)),
        obs_rel=np.full((1, 3, 2, 3), 4.0),
        obs_radius=np.full((1, 3, 2), 0.7),
        obs_distance=np.full((1, 3, 2), 3.0),
    )
    f = LAYOUT.unpack(build_observation(LAYOUT, x)[0])
    np.testing.assert_array_equal(f["nb_pos"][1], [[9, 8, 7], [0, 0, 0]])
    np.testing.assert_array_equal(f["nb_offset"][1], [[1, 1, 1], [0, 0, 0]])
    assert f["nb_id"][1, 0] == 2 and f["nb_age"][1, 0] == pytest.approx(1.0) and f["nb_age"][1, 1] == 0
    np.testing.assert_array_equal(f["obs_kind"][0], [1, 0])
    np.testing.assert_array_equal(f["obs_rel"][0], [[4, 4, 4], [0, 0, 0]])
    np.testing.assert_array_equal(f["obs_radius"][0], np.float32([0.7, 0]))
    np.testing.assert_array_equal(f["obs_distance"][0], [3.0, 15.0])  # empty slot: the sensor range
    np.testing.assert_array_equal(f["obs_distance"][1], [15.0, 15.0])


def test_observation_is_clipped_and_batched():
    meas = np.zeros((2, 3, 12))
    meas[1, 0, :3] = [1e4, -1e4, 5.0]  # beyond the position bound
    meas[0, 2, 5] = 7.0  # heading beyond pi is wrapped
    x = _inputs(B=2, meas=meas, t=np.array([1.0, 2.0]))
    out = build_observation(LAYOUT, x)
    assert out.shape == (2, 3, LAYOUT.size) and out.dtype == np.float32
    f = LAYOUT.unpack(out)
    np.testing.assert_array_equal(f["pos"][1, 0], [1000, -1000, 5])
    assert f["euler"][0, 2, 2] == pytest.approx(7.0 - 2 * np.pi, abs=1e-6)
    np.testing.assert_array_equal(f["time"], [[1, 1, 1], [2, 2, 2]])
    assert (out >= LAYOUT.low).all() and (out <= LAYOUT.high).all()


def test_random_streams_do_not_depend_on_the_trigger_pattern():
    """Per-stream randomness on `cluttered` (varying current, force noise, sensor noise, a lossy
    jittery channel): two runs on the same seed that trigger differently see the same external
    force, current, sensor noise and channel draws, step by step, and every stream has drawn
    exactly as much at the end."""
    sc = load_scenario("cluttered")
    n, T = sc.n_agents, 80
    rng = np.random.default_rng(2)
    cmd = rng.uniform(-0.3, 0.3, (T, n, 4))
    always = np.concatenate([cmd, np.ones((T, n, 1))], axis=-1)
    sparse = np.concatenate([cmd, np.where(rng.random((T, n, 1)) < 0.1, 1.0, -1.0)], axis=-1)
    runs = []
    for acts in (always, sparse):
        core = FormationCore(sc)
        core.reset(seeds=[42])
        rec = []
        for k in range(T):
            out = core.step(acts[k][None])
            rec.append((out.tau_d.copy(), core.v_current.copy(), core.meas - core.x))
        runs.append((core, rec))
    (ca, ra), (cb, rb) = runs
    assert ca.triggers.sum() > 3 * cb.triggers.sum()  # the patterns differ
    for k, (a, b) in enumerate(zip(ra, rb)):
        np.testing.assert_array_equal(a[0], b[0], err_msg=f"tau_d at step {k}")
        np.testing.assert_array_equal(a[1], b[1], err_msg=f"current at step {k}")
        np.testing.assert_allclose(a[2], b[2], rtol=0, atol=1e-9, err_msg=f"sensor noise at step {k}")
    for name in ("disturbance", "noise", "channel", "np_random"):
        sa, sb = getattr(ca.streams[0], name), getattr(cb.streams[0], name)
        assert sa.bit_generator.state == sb.bit_generator.state, name


def test_streams_are_spawned_from_the_seed():
    """Each purpose has its own generator, spawned from the episode seed: same seed, same
    streams; the streams differ from one another."""
    from auv_marl.core import EpisodeStreams

    a, b = EpisodeStreams.spawn(7), EpisodeStreams.spawn(7)
    draws = [g.random(4) for g in a]
    np.testing.assert_array_equal(draws, [g.random(4) for g in b])
    assert len({d.tobytes() for d in draws}) == len(EpisodeStreams._fields)
    env = auv_marl.parallel_env("paper_wc1")
    env.reset(seed=7)
    np.testing.assert_array_equal(env.np_random.random(4), EpisodeStreams.spawn(7).np_random.random(4))


def test_observation_bounds_do_not_depend_on_the_scenario():
    """A policy trained on one scenario is accepted on another: same signature, same spaces,
    whatever the duration (the `--quick` 40 s runs included) or arena."""
    from auv_marl.scenarios import PRESETS

    envs = [auv_marl.parallel_env(p) for p in PRESETS]
    envs.append(auv_marl.parallel_env(load_scenario("paper_wc1").replace(duration=40.0)))
    envs.append(auv_marl.parallel_env(load_scenario("paper_wc1").replace(arena=200.0), max_cycles=7))
    ref = envs[0]
    for env in envs[1:]:
        if env.layout.signature["n_agents"] != ref.layout.signature["n_agents"]:
            continue
        assert env.layout.signature == ref.layout.signature, env.scenario.name
        assert env.observation_space("auv_0") == ref.observation_space("auv_0"), env.scenario.name
        assert env.state_space == ref.state_space
    assert ref.layout.version == "obs-v1/heading"  # every preset's mode
    with pytest.raises(ValueError, match="action_mode"):
        ObsLayout(1, 1, 1, 3, action_mode="thrust")
    with pytest.raises(auv_marl.ScenarioError, match="arena"):
        load_scenario("paper_wc1").replace(arena=5000.0)
