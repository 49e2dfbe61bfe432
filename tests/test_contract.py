"""The env contract (v3) a referee reads: what a packet carries and what its sender knew, the
declared sensors the rules' gates read, solves, actuator updates and broadcasts counted apart
under a modem's capacity, and the versions that mark the old contract."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import auv_marl
from auv_marl.channel import ChannelConfig
from auv_marl.core import FormationCore
from auv_marl.formation import FormationEnv
from auv_marl.packets import (
    DEFAULT_PACKET_ACCELERATION,
    GRAVITY,
    ORACLE_PACKET_ACCELERATIONS,
    PACKET_ACCELERATIONS,
    PKT_ACC,
    STATE_FRAME_BYTES,
    IMUModel,
    imu_update,
    modem_gap_steps,
    modem_send,
)
from auv_marl.scenarios import PRESETS, ScenarioError, load_scenario


def _with(sc, **channel):
    return sc.replace(channel=dataclasses.replace(sc.channel, **channel))


def _closed_loop(sc, seed=0, steps=None, method="pd"):
    """(core, results per step) of ``method``'s closed loop on ``sc``, one episode."""
    from auv_marl.policies.registry import build_batch, method_params

    core = FormationCore([sc])
    out = core.reset(seeds=[seed])
    n = sc.n_agents
    policy = build_batch(method, sc, FormationEnv(sc).layout, n, method_params(method, None, sc.action_mode))
    policy.reset(seeds=[seed])
    results = [out._replace(obs=out.obs.copy())]
    for _ in range(sc.steps if steps is None else steps):
        acts = policy.act(out.obs.reshape(n, -1), out.alive.reshape(-1)).reshape(1, n, -1)
        out = core.step(acts)
        results.append(out._replace(obs=out.obs.copy()))  # the core's buffer: kept as it was
    return core, results


# ------------------------------------------------------------------ packets
def test_the_default_packet_is_computable_from_the_senders_own_information_and_not_the_oracle():
    """The default feed-forward is not an oracle, and every packet's acceleration is what its
    sender knew at the send step: the leader's own pre-set path's acceleration then (its
    observation's ``ref_acc``), a follower's the acceleration of the leader packet it held. On
    paper_wc2 (disturbed and noisy) it differs from the true acceleration."""
    assert DEFAULT_PACKET_ACCELERATION not in ORACLE_PACKET_ACCELERATIONS
    assert ChannelConfig().packet_acceleration == DEFAULT_PACKET_ACCELERATION
    for name in PRESETS:
        assert load_scenario(name).channel.packet_acceleration == DEFAULT_PACKET_ACCELERATION, name
    sc = load_scenario("paper_wc2").replace(duration=2.0)
    core, res = _closed_loop(sc)
    layout = core.layout
    differs = 0
    for k in range(1, len(res)):
        before, out = res[k - 1], res[k]
        sent = out.sent[0] > 0
        ref_acc = np.stack([layout.unpack(before.obs[0, i])["ref_acc"] for i in range(sc.n_agents)])
        # what each sender knew (its observation at the send step, float32) is what it sent
        np.testing.assert_allclose(out.packet_accel[0][sent], ref_acc[sent], rtol=1e-6, atol=1e-7)
        # exactly: the leader's path at t_k
        if sent[0]:
            want = np.asarray(sc.reference.evaluate(float(before.t[0]))[2])
            np.testing.assert_array_equal(out.packet_accel[0, 0], want)
        differs += int(np.abs(out.packet_accel[0][sent] - out.accel[0][sent]).max(initial=0) > 1e-3)
    assert differs > 0.9 * (len(res) - 1)  # not the true acceleration


def test_the_default_packet_estimates_the_leaders_acceleration_better_than_sending_zero():
    """On the paper's noise-free working condition in steady state (pd's closed loop, 20 s), the
    default's error against the true acceleration is below zero's, and far below the nominal
    model's (biased by the disturbance: the contract before v3 sent it)."""
    from auv_marl.experiments.runner import episode_metrics, rollout_batch
    from auv_marl.policies.registry import build_batch, method_params

    base = load_scenario("paper_wc1").replace(duration=20.0)
    options = ("reference", "zero", "nominal")
    scs = [_with(base, packet_acceleration=o) for o in options]
    n = base.n_agents
    params = method_params("pd", None, base.action_mode)
    pol = build_batch("pd", base, FormationEnv(base).layout, 3 * n, params)
    err = {
        o: episode_metrics(t, sc)["packet_accel_error_steady"][0]
        for o, t, sc in zip(options, rollout_batch(scs, pol, [0, 0, 0]), scs)
    }
    assert err["reference"] < err["zero"] < err["nominal"]
    assert err["reference"] < 0.6 * err["zero"]


@pytest.mark.parametrize("option", [o for o in PACKET_ACCELERATIONS if o != "commanded"])
def test_each_packet_option_carries_what_it_names(option):
    """``true``: the plant's acceleration at the send (the env's diagnostics); ``zero``: zeros;
    ``nominal``: the sender's nominal model under the held command at its measured state;
    ``reference``: the leader's path's acceleration; ``imu``: its accelerometer estimate, within
    its specification of the truth. Position, velocity, heading and yaw rate are measured."""
    from auv_marl import dynamics
    from auv_marl.packets import IMU
    from auv_marl.streams import EpisodeStreams

    sc = _with(load_scenario("paper_wc2"), packet_acceleration=option)
    core = FormationCore(sc)
    core.reset(seeds=[3])
    imu_rng = EpisodeStreams.spawn(3).imu  # the imu option's own stream: its bias, then its noise
    bias = IMU.bias_std * imu_rng.standard_normal((sc.n_agents, 3))
    filtered = np.zeros((sc.n_agents, 3))
    rng = np.random.default_rng(0)
    act = np.concatenate([rng.uniform(-0.3, 0.3, (1, sc.n_agents, 4)), np.ones((1, sc.n_agents, 1))], -1)
    for k in range(40):
        meas, t0, x = core.meas[0].copy(), float(core.t[0]), core.x[0].copy()
        out = core.step(act)
        pkt, has = core.channel.latest_from(0)
        got = pkt[0, 1, PKT_ACC]  # the leader's packet, as follower 1 holds it
        np.testing.assert_array_equal(got, out.packet_accel[0, 0])
        np.testing.assert_array_equal(pkt[0, 1, 1:4], meas[0, :3])
        true = out.accel[0, 0]
        if option == "true":
            np.testing.assert_array_equal(got, true)
        elif option == "zero":
            np.testing.assert_array_equal(got, 0.0)
        elif option == "reference":
            np.testing.assert_array_equal(got, sc.reference.evaluate(t0)[2])
        elif option == "nominal":
            held = out.tau[0, 0]
            nominal = dynamics.ned_acceleration(meas[0], dynamics.rhs(meas[0], held, sc.vehicle.params()))
            np.testing.assert_allclose(got, nominal, rtol=0, atol=1e-9)
        elif option == "imu":  # the model of auv_marl.packets, rebuilt from the truth and its stream
            R = np.stack([dynamics.Rzyx(*x[i, 3:6]) for i in range(sc.n_agents)])
            Rm = np.stack([dynamics.Rzyx(*meas[i, 3:6]) for i in range(sc.n_agents)])
            z = imu_rng.standard_normal((sc.n_agents, 3))
            filtered = imu_update(
                filtered, np.array([k > 0] * sc.n_agents), out.accel[0], R, Rm, bias, z, IMU, sc.dt
            )
            np.testing.assert_allclose(got, filtered[0], rtol=1e-12, atol=1e-13)


def test_the_imu_model_on_hand_built_cases():
    """Level and exact: the specific force comes back as the acceleration. A roll error d leaks
    g sin(d) into the east axis (R(d) applied to -g). The filter moves by alpha of the gap and
    starts at its first sample."""
    model = IMUModel(bias_std=0.0, noise_density=0.0, time_constant=0.5)
    eye = np.eye(3)[None]
    a = np.array([[0.1, -0.2, 0.05]])
    z = np.zeros((1, 3))
    first = imu_update(np.zeros((1, 3)), np.array([False]), a, eye, eye, z, z, model, 0.02)
    np.testing.assert_allclose(first, a, atol=1e-15)
    d = 0.003
    roll = np.array([[[1, 0, 0], [0, np.cos(d), -np.sin(d)], [0, np.sin(d), np.cos(d)]]])
    leak = imu_update(np.zeros((1, 3)), np.array([False]), np.zeros((1, 3)), eye, roll, z, z, model, 0.02)
    np.testing.assert_allclose(leak[0], [0.0, GRAVITY * np.sin(d), GRAVITY * (1 - np.cos(d))], atol=1e-14)
    alpha = model.alpha(0.02)
    step = imu_update(np.zeros((1, 3)), np.array([True]), a, eye, eye, z, z, model, 0.02)
    np.testing.assert_allclose(step, alpha * a, atol=1e-15)
    assert model.sigma(0.02) == 0.0 and IMUModel().sigma(0.02) == pytest.approx(1.2e-3 / np.sqrt(0.02))


def test_a_batch_of_packet_options_is_each_option_run_alone():
    """The option is an episode's: a batch holding every option the env fills gives each episode
    what it gives alone; a sender-supplied one (a wider action) cannot share a batch with them."""
    base = load_scenario("cluttered").replace(duration=1.0)
    scs = [_with(base, packet_acceleration=o) for o in PACKET_ACCELERATIONS if o != "commanded"]
    with pytest.raises(ScenarioError, match="sender-supplied or not"):
        FormationCore(scs + [_with(base, packet_acceleration="commanded")])
    rng = np.random.default_rng(1)
    acts = rng.uniform(-0.5, 0.5, (30, len(scs), base.n_agents, 5))
    batch = FormationCore(scs)
    batch.reset(seeds=list(range(len(scs))))
    alone = [FormationCore(sc) for sc in scs]
    for b, c in enumerate(alone):
        c.reset(seeds=[b])
    for k in range(30):
        out = batch.step(acts[k])
        for b, c in enumerate(alone):
            o = c.step(acts[k, b : b + 1])
            np.testing.assert_array_equal(out.obs[b], o.obs[0])
            np.testing.assert_array_equal(out.packet_accel[b], o.packet_accel[0])


# ------------------------------------------------------------------ declared sensors
def test_each_preset_declares_its_sensors_and_the_gates_read_the_declaration_not_the_truth():
    from auv_marl.disturbances import USBL_CLASS, SensorNoise, SensorSuite
    from auv_marl.policies.registry import declared_sensor
    from auv_marl.scenarios import scenario_from_dict, scenario_to_dict

    assert load_scenario("paper_wc1").sensors == SensorSuite()  # ideal, as it simulates
    for name in ("paper_wc2", "cluttered", "tuning"):
        sc = load_scenario(name)
        assert sc.sensors == USBL_CLASS and sc.noise != sc.sensors, name
    wc2 = load_scenario("paper_wc2")
    worse = wc2.replace(noise=SensorNoise(0.1, 0.01, 0.05, 0.01))  # the truth changes, not the declaration
    assert declared_sensor(worse) == declared_sensor(wc2)
    assert declared_sensor(wc2)["noise_position"] == USBL_CLASS.position
    data = scenario_to_dict(load_scenario("paper_wc1"))
    data["sensors"] = {"position": -1.0}
    with pytest.raises(ScenarioError, match=r"sensors\.position must be a finite number >= 0"):
        scenario_from_dict(data)


@pytest.mark.parametrize("method", ["detm", "rbfnn", "etm_mpc", "etm_mpc_prediction"])
def test_on_paper_wc1_the_noise_gate_never_blocks_an_event(method):
    """paper_wc1 declares ideal sensors: every row's gate is open (an error of a micrometre is
    already inconsistent with the declaration), while a USBL-class declaration gates it."""
    from auv_marl.disturbances import USBL_CLASS
    from auv_marl.policies.registry import build_batch, method_params

    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout
    params = method_params(method, None, sc.action_mode)
    for sensors, open_ in ((None, True), ([USBL_CLASS] * sc.n_agents, False)):
        rule = build_batch(method, sc, layout, sc.n_agents, params, sensors=sensors).rule
        tiny = np.full((sc.n_agents, rule.gate.inv_var.shape[1]), 1e-6)
        inconsistent, margin = rule.gate.test(tiny)
        assert inconsistent.all() == open_ and (not rule.gate.active.any()) == open_
        if open_:
            assert np.isinf(margin).all()


# ------------------------------------------------------------------ solves, updates, broadcasts
def test_modem_send_on_hand_built_cases():
    """A wanted broadcast goes at once when the modem is free; while it is busy it waits, and goes
    at the first free step (one broadcast, however many triggers came meanwhile)."""
    gap = np.array([3])
    want = [True, True, False, True, False, False, False, True]
    since, pending, sent = 10**9, np.array([False]), []
    for w in want:
        send, pending = modem_send(np.array([w]), pending, np.array([since]), gap)
        sent.append(bool(send[0]))
        since = 1 if send[0] else since + 1
    assert sent == [True, False, False, True, False, False, False, True]
    assert modem_gap_steps(np.inf, 0.02) == 1 and modem_gap_steps(0.5, 0.02) == 100
    assert modem_gap_steps(50.0, 0.02) == 1 and modem_gap_steps(0.3, 0.02) == 167


def test_solves_updates_and_broadcasts_are_counted_apart_under_the_modems_capacity():
    """On cluttered (a modem of 0.5 broadcasts/s) pd updates its actuator every step, and
    broadcasts every 2 s: the episode record counts the three apart, per agent and per second,
    with the broadcasts' inter-event times; each packet carries the state at its send."""
    from auv_marl.experiments.runner import episode_metrics, rollout_batch
    from auv_marl.policies.registry import build_batch, method_params

    sc = load_scenario("cluttered").replace(duration=9.0)
    assert sc.channel.packet_rate == 0.5
    n = sc.n_agents
    pol = build_batch("pd", sc, FormationEnv(sc).layout, n, method_params("pd", None, sc.action_mode))
    (traj,) = rollout_batch([sc], pol, [0])
    m = episode_metrics(traj, sc)
    assert m["triggers"] == [sc.steps] * n and m["updates_per_s"] == pytest.approx([1 / sc.dt] * n)
    assert m["computations"] == m["triggers"]  # a scripted method solves once per update
    assert m["broadcasts"] == [5] * n  # t = 0, 2, 4, 6, 8 s
    assert m["broadcasts_per_s"] == pytest.approx([5 / 9.0] * n)
    assert m["inter_broadcast_min"] == pytest.approx([2.0] * n)
    assert m["inter_broadcast_median"] == pytest.approx([2.0] * n)
    # the paper's idealised channel broadcasts every update
    wc1 = load_scenario("paper_wc1").replace(duration=1.0)
    pol = build_batch("pd", wc1, FormationEnv(wc1).layout, n, method_params("pd", None, wc1.action_mode))
    (traj,) = rollout_batch([wc1], pol, [0])
    m = episode_metrics(traj, wc1)
    assert m["broadcasts"] == m["triggers"] == [wc1.steps] * n


def test_a_trigger_while_the_modem_is_busy_updates_the_actuator_and_its_broadcast_waits():
    """One trigger at step 3 (modem busy since the broadcast at step 0, gap 5): the actuator takes
    the command at once; the packet goes at step 5, stamped then, with the measured state then."""
    sc = _with(load_scenario("paper_wc1"), packet_rate=1.0 / (5 * 0.02))
    core = FormationCore(sc)
    core.reset(seeds=[0])
    assert core.modem_gap[0] == 5
    n = sc.n_agents
    sends, stamps = [], []
    for k in range(8):
        act = np.zeros((1, n, 5))
        act[0, :, 4] = 1.0 if k in (0, 3) else -1.0
        act[0, :, 0] = 0.3 if k == 3 else 0.0
        meas = core.meas[0, 0].copy()
        out = core.step(act)
        sends.append(int(out.sent[0, 0]))
        if k == 3:
            assert out.triggered[0, 0] and out.tau[0, 0, 0] > 0  # the actuator updated at once
        if out.sent[0, 0]:
            pkt, _ = core.channel.latest_from(0)
            stamps.append(pkt[0, 1, 12])
            np.testing.assert_array_equal(pkt[0, 1, 1:4], meas[:3])
    assert sends == [1, 0, 0, 0, 0, 1, 0, 0]
    assert stamps == pytest.approx([0.0, 5 * 0.02])


def test_the_channel_capacity_is_validated():
    with pytest.raises(ValueError, match="packet_rate"):
        ChannelConfig(packet_rate=0.0)
    with pytest.raises(ValueError, match="packet_bytes"):
        ChannelConfig(packet_bytes=STATE_FRAME_BYTES - 1)
    assert ChannelConfig(packet_bytes=STATE_FRAME_BYTES).packet_bytes == STATE_FRAME_BYTES


# ------------------------------------------------------------------ versions
def test_the_old_contract_is_recognised_as_such():
    """Gymnasium refuses Formation-v0 as deprecated; PettingZoo's formation_v0 module names v1; a
    stored result carries the env semantics; a trained policy of the old contract is labelled."""
    import gymnasium
    from pettingzoo.utils.deprecated_module import DeprecatedEnv

    from auv_marl import formation_v0, formation_v1
    from auv_marl.policies.registry import UNRECORDED_SEMANTICS, trained_semantics

    assert auv_marl.ENV_SEMANTICS.startswith("core-v3/")
    with pytest.raises(gymnasium.error.DeprecatedEnv, match="Formation-v1"):
        gymnasium.make("auv_marl/Formation-v0")
    with pytest.raises(DeprecatedEnv, match="formation_v1"):
        formation_v0.parallel_env("paper_wc1")
    assert formation_v1.parallel_env("paper_wc1").metadata["name"] == "auv_formation_v1"
    for name in ("rl_ppo", "rl_trigger"):
        got = trained_semantics(name)
        assert got in (None, UNRECORDED_SEMANTICS, auv_marl.ENV_SEMANTICS), got


# ------------------------------------------------------------------ the plan-playing actuator
def _planning(name="paper_wc1", moves=4, **changes):
    sc = load_scenario(name)
    return sc.replace(plan_moves=moves, channel=dataclasses.replace(sc.channel, packet_bytes=128), **changes)


@pytest.mark.parametrize("mode", ["moment", "heading"])
def test_a_plan_played_by_the_actuator_reproduces_the_planned_moves_and_counts_once(mode):
    """One trigger with a plan of 4 moves: the actuator plays move j at the j-th step after it,
    then holds the last; one actuator update and one broadcast are counted. In heading mode each
    move's fourth component is the autopilot's set-point then."""
    sc = _planning(action_mode=mode)
    core = FormationCore(sc)
    core.reset(seeds=[0])
    n, P = sc.n_agents, sc.plan_moves
    assert core.layout.action_size == 5 + 4 * (P - 1)
    rng = np.random.default_rng(2)
    moves = rng.uniform(-0.8, 0.8, (P, 4))
    act = np.zeros((1, n, core.layout.action_size))
    act[0, :, :4], act[0, :, 4], act[0, :, 5:] = moves[0], 1.0, moves[1:].reshape(-1)
    idle = np.zeros_like(act)
    idle[0, :, 4] = -1.0
    idle[0, :, 5:] = 0.9  # an idle step's plan is ignored
    for k in range(7):
        out = core.step(act if k == 0 else idle)
        want = moves[min(k, P - 1)]
        np.testing.assert_array_equal(core.held_norm[0, 0], want)
        scale = core.cmd_scale[0, 0]
        if mode == "moment":
            np.testing.assert_array_equal(out.tau[0, 0, [0, 1, 2, 5]], want * scale)
        else:
            np.testing.assert_array_equal(out.tau[0, 0, :3], want[:3] * scale[:3])
            assert core.heading_sp[0, 0] == pytest.approx(np.pi * want[3])
        assert out.triggers[0, 0] == 1 and out.sent[0, 0] == (k == 0)
    with pytest.raises(ValueError, match=r"expected shape \(1, 5, 17\)"):
        core.step(np.zeros((1, n, 5)))


def test_a_constant_plan_is_the_zero_order_hold():
    """In moment mode a scripted method without its own plan sends its command held over the
    plan: the episode is the zero-order hold's, bit for bit."""
    from auv_marl.experiments.runner import rollout_batch
    from auv_marl.policies.registry import build_batch, method_params

    base = load_scenario("paper_wc1").replace(duration=3.0, action_mode="moment")
    got = {}
    for P in (1, 3):
        sc = base if P == 1 else _planning(moves=P, duration=3.0, action_mode="moment")
        layout = FormationEnv(sc).layout
        pol = build_batch("detm", sc, layout, sc.n_agents, method_params("detm", None, "moment"))
        (got[P],) = rollout_batch([sc], pol, [0])
    for key in ("eta", "nu", "tau", "trig"):
        np.testing.assert_array_equal(getattr(got[1], key), getattr(got[3], key), err_msg=key)


def test_etm_mpc_plays_its_plan():
    """With a plan-playing actuator the MPC sends its planned moves: the first is the command it
    takes, the later ones follow its plan (they differ from the first), and the closed loop tracks."""
    from auv_marl.experiments.runner import episode_metrics, rollout_batch
    from auv_marl.policies.registry import build_batch, method_params

    sc = _planning(moves=12, duration=12.0)
    layout = FormationEnv(sc).layout
    pol = build_batch("etm_mpc", sc, layout, sc.n_agents, method_params("etm_mpc", None, sc.action_mode))
    core = FormationCore([sc])
    out = core.reset(seeds=[0])
    pol.reset(seeds=[0])
    varied = 0
    for _ in range(100):
        a = pol.act(out.obs.reshape(sc.n_agents, -1), out.alive.reshape(-1))
        trig = a[:, 4] > 0
        plan = np.concatenate([a[:, None, :4], a[:, 5:].reshape(sc.n_agents, -1, 4)], axis=1)
        varied += int(np.abs(plan[trig, 1:, :3] - plan[trig, :1, :3]).max(initial=0) > 1e-6)
        out = core.step(a.reshape(1, sc.n_agents, -1))
    assert varied > 0
    pol = build_batch("etm_mpc", sc, layout, sc.n_agents, method_params("etm_mpc", None, sc.action_mode))
    (traj,) = rollout_batch([sc], pol, [0])
    m = episode_metrics(traj, sc)
    assert max(m["steady_rms_z1_norm"]) < 0.5 and not traj.extra["diverged"]


def test_a_plan_must_fit_the_frame():
    with pytest.raises(ScenarioError, match=r"plan_moves: a plan of 4 moves makes a frame of 59 bytes"):
        load_scenario("paper_wc1").replace(plan_moves=4)
    assert _planning(moves=4).plan_moves == 4


# ------------------------------------------------------------------ the sender-supplied feed-forward
def test_the_commanded_packet_carries_what_the_senders_action_intends():
    """``commanded``: the action ends with 3 more values, the intended NED acceleration, which the
    packet carries (clipped to its bound); the registry's MPC supplies its plan's acceleration, a
    backstepping law its nominal model's under the new command, the RBFNN adds its estimate."""
    from auv_marl.packets import INTENT_BOUND
    from auv_marl.policies.common import ned_accelerations, setpoint_inputs, tau6_rows
    from auv_marl.policies.registry import build_batch, method_params

    sc = _with(load_scenario("paper_wc1"), packet_acceleration="commanded")
    core = FormationCore(sc)
    core.reset(seeds=[0])
    n = sc.n_agents
    assert core.layout.action_size == 8
    act = np.zeros((1, n, 8))
    act[0, :, 4] = 1.0
    act[0, :, 5:] = [[0.1, -0.2, 0.3]] * n
    act[0, 1, 5:] = [100.0, 0.0, -100.0]  # beyond the bound: clipped
    out = core.step(act)
    np.testing.assert_array_equal(out.packet_accel[0, 0], [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(out.packet_accel[0, 1], [INTENT_BOUND, 0.0, -INTENT_BOUND])
    layout = core.layout
    for method in ("etm_mpc", "detm", "rbfnn"):
        pol = build_batch(method, sc, layout, n, method_params(method, None, sc.action_mode))
        pol.reset(seeds=[0])
        c = FormationCore(sc)
        o = c.reset(seeds=[0])
        for _ in range(5):
            a = pol.act(o.obs.reshape(n, -1), o.alive.reshape(-1))
            o = c.step(a.reshape(1, n, -1))
        from auv_marl.policies.batch import Fields

        F = Fields(layout, np.asarray(res_obs := c.obs.reshape(n, -1)))
        a = pol.act(res_obs, np.ones(n, bool))
        intent = a[:, -3:].astype(float)
        if method == "etm_mpc":
            ctrl = pol.controller
            assert ctrl.has_plan.all()
            np.testing.assert_allclose(intent, ctrl.intent(F, pol.command, {}), rtol=1e-6, atol=1e-6)
        else:
            m = pol.controller.model
            nominal = ned_accelerations(m, F, tau6_rows(m, pol.command), setpoint_inputs(m, pol.command, F))
            est = pol.info.get("estimate")
            want = nominal + (np.where(np.isfinite(est), est, 0.0) if method == "rbfnn" else 0.0)
            np.testing.assert_allclose(intent, want, rtol=1e-5, atol=1e-6)
            if method == "rbfnn":
                assert np.abs(est).max() > 0
