"""Benchmarks (``auv-marl bench {env,mpc,vec,control,train,packets,all}``).

``packets``: per preset and packet acceleration option (:mod:`auv_marl.packets`), the RMS error
of the leader's broadcast feed-forward acceleration against its true acceleration at each send,
beside the true acceleration's RMS, under the same closed loop (:func:`bench_packets`).

``train``: each learned method's PPO training (the training's own env, features and model) at
B = 8 and 64 episodes: agent-steps/s and the shares of wall time in the env and in the features
(``rl_trigger``'s base controller included), timed apart in the same run (:func:`bench_train`).

``control``: µs per agent-step of each scripted method's batched control at M = 5, 80 and 1,280
agent rows, beside the env step in the same loop (:func:`bench_control`).

``env``: env steps/s of ``paper_wc1`` with random actions (sampled before the timed loop), the
per-step cost for 5, 50 and 500 agents (whole env step and the physics call alone), and, on the
same machine in the same run, the steps/s of the ``mpe2`` package's ``simple_spread`` parallel env
(``simple_spread_v4`` since mpe2 1.2, ``simple_spread_v3`` before) with 5 agents as the peer
reference. A benchmark without its peer is a number without a scale: a missing peer is an error
(:class:`PeerMissing`, exit status 2) unless the caller asks to skip it (``--no-peer``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from auv_marl.threads import pin_threads

pin_threads()

import numpy as np  # noqa: E402

from auv_marl.layout import ACTION_SIZE  # noqa: E402

__all__ = [
    "bench_env",
    "bench_vec",
    "bench_control",
    "bench_train",
    "bench_packets",
    "train_rate",
    "CONTROL_ROWS",
    "TRAIN_BATCHES",
    "scaled_scenario",
    "load_peer",
    "PeerMissing",
    "PEER_MODULES",
    "main",
]

#: The peer env's module, newest name first (mpe2 1.2 renamed ``simple_spread_v3`` to ``_v4``).
PEER_MODULES = ("mpe2.simple_spread_v4", "mpe2.simple_spread_v3")


class PeerMissing(RuntimeError):
    """The benchmark's peer reference (mpe2's ``simple_spread``) cannot be imported."""


def load_peer(modules: tuple[str, ...] | None = None):
    """``(name, parallel_env factory)`` of the first importable module of ``modules`` (default
    :data:`PEER_MODULES`)."""
    import importlib

    errors = []
    for name in PEER_MODULES if modules is None else modules:
        try:
            return name.rpartition(".")[2], importlib.import_module(name).parallel_env
        except ImportError as e:
            errors.append(f"{name}: {e}")
    raise PeerMissing(
        "the benchmark peer is missing (" + "; ".join(errors) + "): install it with "
        "pip install -e '.[bench]', or pass --no-peer to run without it"
    )


def _steps_per_second(env, n_steps: int, seed: int = 0, repeats: int = 3) -> float:
    """Median over ``repeats`` of env steps/s with pre-sampled uniform random actions."""
    rates = []
    for r in range(repeats):
        obs, _ = env.reset(seed=seed + r)
        agents = list(env.agents)
        spaces = {a: env.action_space(a) for a in agents}
        for a in agents:
            spaces[a].seed(seed + r)
        actions = [{a: spaces[a].sample() for a in agents} for _ in range(n_steps)]
        done = 0
        t0 = time.perf_counter()
        for act in actions:
            if not env.agents:
                env.reset(seed=seed + r)
            env.step({a: act[a] for a in env.agents})
            done += 1
        rates.append(done / (time.perf_counter() - t0))
    return statistics.median(rates)


def scaled_scenario(n_agents: int, graph: str = "leader"):
    """``paper_wc1`` with ``n_agents`` vehicles: followers on a grid behind the leader, the
    formation offsets a few metres from the start (as in the paper layout)."""
    from auv_marl.channel import ChannelConfig
    from auv_marl.scenarios import Formation, Initial, load_scenario

    base = load_scenario("paper_wc1")
    k = n_agents - 1
    side = int(np.ceil(np.sqrt(max(k, 1))))
    idx = np.arange(k)
    grid = np.stack([-(2.0 + 3.0 * (idx // side)), 22.0 - 3.0 * (1 + idx % side), np.full(k, 5.0)], -1)
    starts = np.vstack([[0.0, 22.0, 5.0], grid])
    offsets = grid - starts[0] + np.array([-1.0, -1.0, 0.5])
    return base.replace(
        name=f"paper_wc1_x{n_agents}",
        initial=Initial(positions=tuple(map(tuple, starts)), headings=(0.0,) * n_agents),
        formation=Formation(offsets=tuple(map(tuple, offsets))),
        channel=ChannelConfig(graph=graph),
        arena=max(base.arena, 10.0 * side),
    )


def _physics_cost_us(n_agents: int, repeats: int = 200) -> float:
    """Microseconds per control step for n vehicles of what the env's step runs for the physics:
    the compiled RK4 over the scenario's substeps (paper_wc1's dt and substeps) and the diagnostics
    kernel (true acceleration and lumped term), the kernels alone."""
    from auv_marl import dynamics
    from auv_marl.scenarios import load_scenario
    from auv_marl.vehicles import bluerov2_heavy

    sc = load_scenario("paper_wc1")
    p = np.ascontiguousarray(np.broadcast_to(bluerov2_heavy().params(), (n_agents, dynamics.N_PARAMS)))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n_agents, 12)) * 0.1
    tau = rng.normal(size=(n_agents, 6)) * 10
    zero6, zero3, out = np.zeros((n_agents, 6)), np.zeros((n_agents, 3)), np.empty((n_agents, 12))
    zero2 = np.zeros((n_agents, 2))
    acc, lumped = np.empty((n_agents, 3)), np.empty((n_agents, 3))

    def physics():
        dynamics.diagnostics_batch(x, tau, zero2, zero6, zero3, p, p, acc, lumped)
        dynamics.rk4_batch(x, tau, zero2, zero6, zero3, p, sc.dt / sc.substeps, sc.substeps, out)

    physics()
    t0 = time.perf_counter()
    for _ in range(repeats):
        physics()
    return (time.perf_counter() - t0) / repeats * 1e6


def bench_env(quick: bool = False, peer: bool = True) -> dict:
    """The env benchmark; ``peer=False`` skips the mpe2 reference, otherwise a missing peer raises
    :class:`PeerMissing` before anything is timed."""
    from auv_marl import parallel_env
    from auv_marl.formation import FormationEnv

    peer_name, peer_factory = load_peer() if peer else (None, None)
    n_steps = 500 if quick else 2500
    out: dict = {}
    env = parallel_env("paper_wc1")
    out["paper_wc1_steps_per_s"] = _steps_per_second(env, n_steps)
    out["paper_wc1_substeps"] = env.scenario.substeps
    scaling = {}
    for n in (5, 50, 500):
        e = FormationEnv(scaled_scenario(n))
        steps = max(50, n_steps // (1 if n <= 5 else 5 if n <= 50 else 25))
        rate = _steps_per_second(e, steps, repeats=1 if n == 500 else 3)
        scaling[n] = {
            "env_step_us": 1e6 / rate,
            "env_step_us_per_agent": 1e6 / rate / n,
            "physics_us": _physics_cost_us(n),
            "physics_us_per_agent": _physics_cost_us(n) / n,
        }
    out["scaling_leader_graph"] = scaling
    out["peer"] = peer_name
    if peer_factory is not None:
        env = peer_factory(N=5, max_cycles=10**9, continuous_actions=True)
        out["peer_5_agents_steps_per_s"] = _steps_per_second(env, n_steps)
        out["ratio_ours_to_peer"] = out["paper_wc1_steps_per_s"] / out["peer_5_agents_steps_per_s"]
    return out


def _solve_times(scenario_name: str, steps: int, shortcut: bool, solver: str = "daqp") -> dict:
    """Per-solve latency of the `mpc` team (every agent solves every step) in closed loop, with
    ``solver`` ("daqp" or "clarabel") for the QP; the batched MPC over one episode's 5 agents."""
    from auv_marl.experiments.runner import rollout_batch
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.mpc import SHORTCUT_STATUS, SOLVER_STATUS
    from auv_marl.policies.registry import build_batch, method_params
    from auv_marl.scenarios import load_scenario

    sc = load_scenario(scenario_name)
    layout = FormationEnv(sc).layout
    params = {**method_params("mpc", None, sc.action_mode), "mpc.qp_solver": solver, "trig.every": 1}
    policy = build_batch("mpc", sc, layout, sc.n_agents, params)
    policy.controller.shortcut = shortcut
    times, qp = [], []
    act = policy.act

    def timed_act(obs, live=None):
        out = act(obs, live)
        info = policy.info
        done = np.asarray(info["solver_status"]) >= 0
        codes = np.asarray(info["solver_status"])[done]
        secs = np.asarray(info["solve_time"])[done]
        times.extend(secs.tolist())
        qp.extend(s for s, c in zip(secs.tolist(), codes.tolist()) if SOLVER_STATUS[c] != SHORTCUT_STATUS)
        return out

    policy.act = timed_act
    t0 = time.perf_counter()
    rollout_batch([sc], policy, [0], max_steps=steps)
    wall = time.perf_counter() - t0
    t = np.array(times) * 1e3
    c = np.array(qp) * 1e3 if qp else np.array([np.nan])
    return {
        "solves": len(t),
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "qp_solves": len(qp),
        "qp_median_ms": float(np.median(c)),
        "qp_p95_ms": float(np.percentile(c, 95)),
        "step_ms": wall / steps * 1e3,
    }


def bench_mpc(quick: bool = False) -> dict:
    """MPC solve latency (Clarabel every solve, DAQP every solve, and DAQP with the exact
    unconstrained shortcut, the controller's default), with and without obstacle constraints,
    beside an env step; and a 50 s paper_wc1 episode per method."""
    from auv_marl.experiments.runner import rollout
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import METHODS, make_team
    from auv_marl.scenarios import load_scenario

    steps = 200 if quick else 500
    out = {"solve": {}}
    for scen, label in (("paper_wc1", "without obstacles"), ("obstacles", "with obstacles")):
        for solver, shortcut in (("clarabel", False), ("daqp", False), ("daqp", True)):
            case = f"{label}, {solver}" + (" + shortcut (default)" if shortcut else " every solve")
            out["solve"][case] = _solve_times(scen, steps, shortcut, solver)
    episodes = {}
    sc = load_scenario("paper_wc1")
    for m in METHODS:
        env = FormationEnv(sc, max_cycles=500 if quick else None)
        team = make_team(m, sc, env.layout)
        t0 = time.perf_counter()
        rollout(env, team, 0)
        episodes[m] = time.perf_counter() - t0
    out["episode_wall_s"] = episodes
    out["episode_steps"] = 500 if quick else sc.steps
    return out


def _print_mpc(r: dict) -> None:
    print("MPC solve latency in closed loop (5 AUVs, every agent solving every step):")
    print(
        f"{'case':<52}{'solves':>7}{'median ms':>11}{'p95 ms':>9}{'QP solves':>11}{'median':>8}{'p95':>7}{'step ms':>9}"  # noqa: E501
    )
    for k, v in r["solve"].items():
        print(
            f"{k:<52}{v['solves']:>7}{v['median_ms']:>11.3f}{v['p95_ms']:>9.3f}{v['qp_solves']:>11}"
            f"{v['qp_median_ms']:>8.3f}{v['qp_p95_ms']:>7.3f}{v['step_ms']:>9.3f}"
        )
    print(f"episode wall time, paper_wc1, {r['episode_steps']} steps:")
    for m, s in r["episode_wall_s"].items():
        print(f"  {m:<16} {s:7.1f} s")


def _print_env(r: dict) -> None:
    print(
        f"paper_wc1 (5 AUVs, RK4 x{r['paper_wc1_substeps']} substep): "
        f"{r['paper_wc1_steps_per_s']:8.0f} env steps/s"
    )
    if r.get("peer"):
        print(
            f"mpe2 {r['peer']} (5 agents):          {r['peer_5_agents_steps_per_s']:8.0f} env steps/s   "
            f"ratio ours/peer = {r['ratio_ours_to_peer']:.2f}"
        )
    else:
        print("peer reference skipped (--no-peer)")
    print(
        "agents | env step [us] | per agent [us] | physics [us] | physics per agent [us]   (leader "
        "listening graph)"
    )
    for n, s in r["scaling_leader_graph"].items():
        print(
            f"{n:6d} | {s['env_step_us']:13.1f} | {s['env_step_us_per_agent']:14.2f} | "
            f"{s['physics_us']:12.1f} | {s['physics_us_per_agent']:10.3f}"
        )


def _vec_rate(scenario: str, batch: int, seconds: float) -> float:
    """Agent-steps/s of FormationVecEnv with ``batch`` episodes (random actions drawn up front)."""
    from auv_marl.vector import FormationVecEnv

    venv = FormationVecEnv(scenario, n_episodes=batch, seed=0)
    venv.reset()
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (8, venv.num_envs, ACTION_SIZE)).astype(np.float32)
    return _steps_per_s(venv.step, acts, seconds) * venv.num_envs


def _steps_per_s(step, acts, seconds: float) -> float:
    """Calls per second of ``step`` cycling through the pre-drawn actions ``acts`` for at least
    ``seconds`` and 3 calls, after one untimed warm-up call."""
    step(acts[0])
    steps, t0 = 0, time.perf_counter()
    while True:
        step(acts[steps % len(acts)])
        steps += 1
        elapsed = time.perf_counter() - t0
        if elapsed > seconds and steps >= 3:
            return steps / elapsed


def _loop_rate(scenario: str, batch: int, seconds: float) -> float:
    """Agent-steps/s of ``batch`` FormationEnvs stepped one after the other (the peer in the run)."""
    from auv_marl import parallel_env

    envs = [parallel_env(scenario) for _ in range(batch)]
    for b, e in enumerate(envs):
        e.reset(seed=b)
    n = envs[0].n
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (8, n, ACTION_SIZE)).astype(np.float32)
    names = envs[0].possible_agents
    steps, t0 = 0, time.perf_counter()
    while True:
        a = {name: acts[steps % 8, i] for i, name in enumerate(names)}
        for e in envs:
            if not e.agents:
                e.reset()
            e.step(a)
        steps += 1
        elapsed = time.perf_counter() - t0
        if elapsed > seconds and steps >= 2:
            return steps * batch * n / elapsed


def _ppo_env_share(batch: int, timesteps: int, n_epochs: int = 2, batch_size: int = 1024) -> dict:
    """A short SB3 PPO run over the vector env: wall time, and the share of it spent in the env's
    ``step_wait`` (timed by a wrapper in the same run). The share depends on how much learning a
    rollout buys: ``n_epochs`` passes of ``batch_size`` minibatches (SB3's default is 10 epochs)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from auv_marl.vector import FormationVecEnv

    pin_threads(torch=True)

    class Timed(VecEnvWrapper):
        seconds = 0.0

        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            t0 = time.perf_counter()
            out = self.venv.step_wait()
            Timed.seconds += time.perf_counter() - t0
            return out

    venv = Timed(FormationVecEnv("paper_wc1", n_episodes=batch, seed=0))
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=batch_size,
        n_epochs=n_epochs,
        seed=0,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    wall = time.perf_counter() - t0
    return {
        "batch": batch,
        "n_epochs": n_epochs,
        "batch_size": batch_size,
        "timesteps": int(model.num_timesteps),
        "wall_s": wall,
        "env_s": Timed.seconds,
        "env_share": Timed.seconds / wall,
        "agent_steps_per_s": model.num_timesteps / wall,
    }


def _physics_per_vehicle_step_us(scenario: str, batch: int, repeats: int = 20) -> float:
    """Microseconds per vehicle-step of the physics alone as the core calls it (RK4 with the
    scenario's substeps, then the diagnostics kernel) on a core of ``batch`` episodes: the floor
    the whole step is measured against, in the same run (the machine's speed varies by 2x)."""
    from auv_marl import dynamics
    from auv_marl.core import FormationCore

    core = FormationCore([scenario] * batch)
    core.reset(seeds=list(range(batch)))
    sc, M = core.scenario, batch * core.n
    x = np.array(core.true_states).reshape(M, 12)
    tau = np.random.default_rng(0).uniform(-1, 1, (M, 6)) * core.tau_max.reshape(M, 6) * 0.3
    hs, taud, vc = np.zeros((M, 2)), np.zeros((M, 6)), np.zeros((M, 3))
    p, pn = core.p_true.reshape(M, -1), core.p_nom.reshape(M, -1)
    out, acc, lumped = np.empty((M, 12)), np.empty((M, 3)), np.empty((M, 3))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        dynamics.diagnostics_batch(x, tau, hs, taud, vc, p, pn, acc, lumped)
        dynamics.rk4_batch(x, tau, hs, taud, vc, p, sc.dt / sc.substeps, sc.substeps, out)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / M * 1e6


def _vmas_rate(batch: int, seconds: float, n_agents: int = 5) -> float | None:
    """Agent-steps/s of VMAS's ``navigation`` scenario with ``n_agents`` agents and ``batch``
    environments on CPU torch, one thread (random actions drawn up front): the peer of
    :func:`_vec_rate` in the same run; None when VMAS is not installed (the ``[bench]`` extra)."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    pin_threads(torch=True)
    env = vmas.make_env(
        "navigation", num_envs=batch, device="cpu", continuous_actions=True, seed=0, n_agents=n_agents
    )
    env.reset()
    acts = [[env.get_random_action(a) for a in env.agents] for _ in range(8)]
    with torch.no_grad():
        return _steps_per_s(env.step, acts, seconds) * batch * n_agents


def bench_vec(quick: bool = False, repeats: int | None = None) -> dict:
    """Agent-steps/s of the vector env at B = 1, 16, 256, 1024 on paper_wc1 and cluttered beside
    the same number of FormationEnvs stepped in a loop and, when installed, VMAS's ``navigation``
    with 5 agents at the same B (each the median of ``repeats`` interleaved runs, 5 by default, 1
    with ``quick``); the physics floor as the core calls it; a short PPO run's env share."""
    seconds = 0.3 if quick else 0.6
    repeats = (1 if quick else 5) if repeats is None else repeats
    out: dict = {"agent_steps_per_s": {}, "repeats": repeats}
    for scenario in ("paper_wc1", "cluttered"):
        rows = {}
        for batch in (1, 16, 256, 1024):
            vecs, peers = [], []
            for _ in range(repeats):  # interleaved, so a slow spell of the machine hits both
                vecs.append(_vec_rate(scenario, batch, seconds))
                peers.append(_vmas_rate(batch, seconds))
            vec = statistics.median(vecs)
            vmas_rate = None if peers[0] is None else statistics.median(peers)
            loop = _loop_rate(scenario, batch, seconds)
            physics = _physics_per_vehicle_step_us(scenario, batch)
            rows[batch] = {
                "vec": vec,
                "loop": loop,
                "ratio": vec / loop,
                "us_per_agent_step": 1e6 / vec,
                "vmas": vmas_rate,
                "us_over_vmas": None if vmas_rate is None else vmas_rate / vec,
                "physics_us_per_vehicle_step": physics,
                "step_over_physics": 1e6 / vec / physics,
            }
        out["agent_steps_per_s"][scenario] = rows
    for batch in (1, 16, 256, 1024):
        a = out["agent_steps_per_s"]["paper_wc1"][batch]["vec"]
        out["agent_steps_per_s"]["cluttered"][batch]["over_paper_wc1"] = (
            a / out["agent_steps_per_s"]["cluttered"][batch]["vec"]
        )
    steps = 64 * 5 * 64 * (1 if quick else 3)
    out["ppo"] = _ppo_env_share(64, steps)  # a lean update: the env's share at its largest
    out["ppo_sb3_epochs"] = _ppo_env_share(64, steps, n_epochs=10, batch_size=2048)
    return out


def _print_vec(r: dict) -> None:
    print(
        "vector env (SB3 FormationVecEnv) vs the same number of FormationEnvs in a loop and VMAS "
        f"navigation (5 agents, CPU torch), agent-steps/s, median of {r['repeats']} interleaved runs:"
    )
    print(
        f"{'scenario':<11}{'B':>6}{'vec':>12}{'loop':>12}{'vec/loop':>10}{'us/agent-step':>15}"
        f"{'vmas':>12}{'us/vmas us':>12}{'physics us':>12}{'step/physics':>14}"
    )
    for scenario, rows in r["agent_steps_per_s"].items():
        for b, v in rows.items():
            vm = "n/a" if v["vmas"] is None else f"{v['vmas']:.0f}"
            rel = "n/a" if v["us_over_vmas"] is None else f"{v['us_over_vmas']:.2f}"
            print(
                f"{scenario:<11}{b:>6}{v['vec']:>12.0f}{v['loop']:>12.0f}{v['ratio']:>10.1f}"
                f"{v['us_per_agent_step']:>15.2f}{vm:>12}{rel:>12}{v['physics_us_per_vehicle_step']:>12.2f}"
                f"{v['step_over_physics']:>14.2f}"
            )
    clut = r["agent_steps_per_s"]["cluttered"]
    print(
        "cluttered over paper_wc1 (us per agent-step): "
        + ", ".join(f"B = {b}: {v['over_paper_wc1']:.2f}" for b, v in clut.items())
    )
    for key in ("ppo", "ppo_sb3_epochs"):
        p = r[key]
        print(
            f"PPO (B = {p['batch']}, {p['timesteps']} agent-steps, {p['n_epochs']} epochs of "
            f"{p['batch_size']}-sample minibatches): {p['agent_steps_per_s']:.0f} agent-steps/s, "
            f"env share of wall time {p['env_share']:.0%}"
        )


#: µs per agent-step of a method's control is measured at these M = B x N rows (paper_wc1: 5 agents)
CONTROL_ROWS = (5, 80, 1280)


def _control_us(
    method: str, scenario, rows: int, steps: int, params: dict | None = None
) -> tuple[float, float]:
    """(control, env) µs per agent-step: the batched method over ``rows`` agent rows (B = rows / N
    episodes) in closed loop on the core, ``steps`` steps after one warm-up step; the control part
    is ``policy.act``, the env part ``core.step``, timed apart in the same loop."""
    from auv_marl.core import FormationCore
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build_batch, method_params

    n = scenario.n_agents
    B = max(1, rows // n)
    core = FormationCore([scenario] * B)
    layout = FormationEnv(scenario).layout
    p = {**method_params(method, None, scenario.action_mode), **(params or {})}
    policy = build_batch(method, scenario, layout, B * n, p)
    out = core.reset(seeds=list(range(B)))
    policy.reset()
    t_ctrl = t_env = 0.0
    for k in range(steps + 1):
        t0 = time.perf_counter()
        acts = policy.act(np.asarray(out.obs).reshape(B * n, -1), out.alive.reshape(-1))
        t1 = time.perf_counter()
        out = core.step(acts.reshape(B, n, ACTION_SIZE))
        t2 = time.perf_counter()
        if k:  # the first step (numba and solver set-up) is not timed
            t_ctrl += t1 - t0
            t_env += t2 - t1
    per = 1e6 / (steps * B * n)
    return t_ctrl * per, t_env * per


def bench_control(quick: bool = False, methods=None, rows=CONTROL_ROWS) -> dict:
    """µs per agent-step of each scripted method's batched control at M = 5, 80 and 1,280 rows
    on paper_wc1 (its tuned parameters), beside the env's step in the same loop (the ratio is the
    measure: both vary with the machine); the QP methods also on cluttered at 5 % and 50 % of
    steps (periodic sampling every 20 and 2 steps, which fixes their rate)."""
    from auv_marl.policies.specs import SPECS, scripted_methods
    from auv_marl.scenarios import load_scenario

    steps = 40 if quick else 150
    methods = list(scripted_methods()) if methods is None else list(methods)
    wc1 = load_scenario("paper_wc1")
    out: dict = {"rows": list(rows), "steps": steps, "paper_wc1": {}, "cluttered": {}}
    for m in methods:
        out["paper_wc1"][m] = {}
        for M in rows:
            c, e = _control_us(m, wc1, M, steps)
            out["paper_wc1"][m][M] = {"control_us": c, "env_us": e, "ratio": c / e}
    cl = load_scenario("cluttered")
    for m in [m for m in methods if SPECS[m].family == "mpc"]:
        out["cluttered"][m] = {}
        for every, label in ((20, "5 %"), (2, "50 %")):
            c, e = _control_us(m, cl, rows[-1], steps, {"trig.every": every})
            out["cluttered"][m][label] = {"control_us": c, "env_us": e, "ratio": c / e}
    return out


def _print_control(r: dict) -> None:
    print(
        f"control µs per agent-step, batched, against the env's step in the same loop ({r['steps']} steps):"
    )
    print(f"{'paper_wc1':<22}" + "".join(f"{f'M = {M}':>26}" for M in r["rows"]))
    for m, per in r["paper_wc1"].items():
        cells = "".join(
            f"{v['control_us']:>9.2f} / {v['env_us']:>6.2f} ({v['ratio']:.2f}x)" for v in per.values()
        )
        print(f"{m:<22}{cells}")
    if r["cluttered"]:
        print(f"cluttered, M = {r['rows'][-1]}, control / env (ratio):")
        for m, per in r["cluttered"].items():
            cells = "   ".join(
                f"{k}: {v['control_us']:.2f} / {v['env_us']:.2f} ({v['ratio']:.2f}x)" for k, v in per.items()
            )
            print(f"  {m:<20} {cells}")


#: training throughput is measured at these numbers of episodes in the vector env
TRAIN_BATCHES = (8, 64)


def train_rate(kind: str, batch: int, timesteps: int) -> dict:
    """One learned method's PPO training at ``batch`` episodes: agent-steps/s over ``timesteps``
    agent-steps after a warm-up rollout (numba and torch set-up), the env's and the features'
    shares of that wall time. The rollout holds as many agent-steps at every B (``n_steps`` scaled),
    so each B buys the same learning per update."""

    from auv_marl.experiments import train as T

    pin_threads(torch=True)
    h = {**T.HYPER, **T.KIND_HYPER[kind], "n_episodes": batch}
    h["n_steps"] = max(16, T.HYPER["n_steps"] * T.HYPER["n_episodes"] // batch)
    model = T.make_model(T.make_env(kind, 0, batch), 0, None, h)
    per_rollout = h["n_steps"] * model.get_env().num_envs
    model.learn(total_timesteps=per_rollout)
    venv = model.get_env().venv
    venv.seconds = {"env": 0.0, "features": 0.0}
    n0, t0 = model.num_timesteps, time.perf_counter()
    model.learn(total_timesteps=max(timesteps, per_rollout), reset_num_timesteps=False)
    wall = time.perf_counter() - t0
    done = model.num_timesteps - n0
    return {
        "agent_steps": int(done),
        "agent_steps_per_s": done / wall,
        "env_share": venv.seconds["env"] / wall,
        "features_share": venv.seconds["features"] / wall,
    }


def bench_train(quick: bool = False, kinds=None, batches=TRAIN_BATCHES) -> dict:
    """Each learned method's training throughput at B = 8 and 64 episodes (:func:`train_rate`)."""
    from auv_marl.policies.specs import learned_methods

    kinds = list(learned_methods()) if kinds is None else list(kinds)
    steps = 10_240 if quick else 40_960
    return {k: {b: train_rate(k, b, steps) for b in batches} for k in kinds}


def _print_train(r: dict) -> None:
    print("PPO training (the training's env, features and model), agent-steps/s and shares of wall time:")
    print(f"{'method':<14}{'B':>5}{'agent-steps/s':>15}{'env':>8}{'features':>10}")
    for kind, per in r.items():
        for b, v in per.items():
            print(
                f"{kind:<14}{b:>5}{v['agent_steps_per_s']:>15.0f}{v['env_share']:>8.0%}"
                f"{v['features_share']:>10.0%}"
            )


def bench_packets(quick: bool = False, method: str = "pd", seeds=(0, 1, 2)) -> dict:
    """For every preset and packet option: the leader's packets' acceleration error RMS (m/s^2)
    against its true acceleration at each send, pooled over ``seeds`` (``duration`` s of
    ``method``'s closed loop; the leader listens to no one, so its motion, and the true acceleration
    compared, is the same under every option: one batch holds the options the env fills x seeds,
    and ``commanded``, which the sender supplies, its own), beside the true acceleration's RMS and
    the packets counted."""
    import dataclasses

    from auv_marl.formation import FormationEnv
    from auv_marl.metrics import TRANSIENT_END
    from auv_marl.packets import PACKET_ACCELERATIONS, SENDER_SUPPLIED
    from auv_marl.policies.registry import build_batch, method_params
    from auv_marl.scenarios import PRESETS, load_scenario

    from .runner import rollout_batch

    duration = TRANSIENT_END + (2.0 if quick else 10.0)  # a steady part after the transient
    out = {"method": method, "duration_s": duration, "seeds": list(seeds), "presets": {}}
    for name in PRESETS:
        base = load_scenario(name).replace(duration=duration)
        n = base.n_agents
        params = method_params(method, None, base.action_mode)
        trajs = []
        # the options the env fills share a batch; a sender-supplied one widens the action: its own
        for group in [[o for o in PACKET_ACCELERATIONS if o not in SENDER_SUPPLIED]] + [
            [o] for o in SENDER_SUPPLIED
        ]:
            scs = [
                base.replace(channel=dataclasses.replace(base.channel, packet_acceleration=o))
                for o in group
                for _ in seeds
            ]
            policy = build_batch(method, scs[0], FormationEnv(scs[0]).layout, len(scs) * n, params)
            got = rollout_batch(scs, policy, [s for _ in group for s in seeds])
            trajs += [(o, got[k * len(seeds) : (k + 1) * len(seeds)]) for k, o in enumerate(group)]
        by_option = dict(trajs)
        row = {}
        for option in PACKET_ACCELERATIONS:
            mine = by_option[option]
            cell = {}
            # the leader's sends (agent 0): the whole episode, and from the transient's end on
            for window, rows in (("all", slice(None)), ("steady", slice(1, 2))):
                count = sum(int(t.extra["packets"][rows, 0].sum()) for t in mine)
                sq = sum(float(t.extra["packet_sq_error"][rows, 0].sum()) for t in mine)
                acc = sum(float(t.extra["packet_sq_accel"][rows, 0].sum()) for t in mine)
                cell[window] = {
                    "error_rms": float(np.sqrt(sq / count)) if count else None,
                    "true_rms": float(np.sqrt(acc / count)) if count else None,
                    "packets": count,
                }
            row[option] = cell
        out["presets"][name] = row
    return out


def _print_packets(r: dict) -> None:
    from auv_marl.packets import PACKET_ACCELERATIONS

    print(
        f"\npacket feed-forward: the leader's acceleration error RMS against its true one, m/s^2 "
        f"({r['method']}, {r['duration_s']:g} s, seeds {r['seeds']})"
    )
    head = "".join(f"{o:>11}" for o in PACKET_ACCELERATIONS)
    print(f"{'preset':<12}{'window':<8}{'true RMS':>10}{head}{'packets':>9}")

    def fmt(v):
        return f"{'-':>11}" if v is None else f"{v:>11.4f}"

    for name, row in r["presets"].items():
        for window in ("all", "steady"):
            first = row[PACKET_ACCELERATIONS[0]][window]
            cells = "".join(fmt(row[o][window]["error_rms"]) for o in PACKET_ACCELERATIONS)
            print(f"{name:<12}{window:<8}{fmt(first['true_rms'])[1:]}{cells}{first['packets']:>9}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m auv_marl.experiments.bench", description=__doc__.splitlines()[0]
    )
    ap.add_argument(
        "which", choices=["env", "mpc", "vec", "control", "train", "packets", "all"], help="which benchmark"
    )
    ap.add_argument("--quick", action="store_true", help="fewer steps")
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--no-peer", action="store_true", help="run the env benchmark without its mpe2 peer")
    args = ap.parse_args(argv)
    results = {}
    if args.which in ("env", "all"):
        try:
            results["env"] = bench_env(args.quick, peer=not args.no_peer)
        except PeerMissing as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.which in ("mpc", "all"):
        results["mpc"] = bench_mpc(args.quick)
    if args.which in ("vec", "all"):
        results["vec"] = bench_vec(args.quick)
    if args.which in ("control", "all"):
        results["control"] = bench_control(args.quick)
    if args.which in ("train", "all"):
        results["train"] = bench_train(args.quick)
    if args.which in ("packets", "all"):
        results["packets"] = bench_packets(args.quick)
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    if "env" in results:
        _print_env(results["env"])
    if "mpc" in results:
        _print_mpc(results["mpc"])
    if "vec" in results:
        _print_vec(results["vec"])
    if "control" in results:
        _print_control(results["control"])
    if "train" in results:
        _print_train(results["train"])
    if "packets" in results:
        _print_packets(results["packets"])
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
