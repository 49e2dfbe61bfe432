"""Golden trajectories: small recorded episodes that catch silent numerical drift (compared at
1e-8, as do-mpc's tests do). Regenerate after an intended change of the physics or the scenario
presets with ``python -m tests.golden`` and say why in the commit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import auv_marl
from auv_marl.policies.pd import pd_team

GOLDEN = Path(__file__).with_name("data") / "golden_paper_wc2_pd_seed3.npz"
STEPS, EVERY, SEED = 300, 10, 3


def record_pd_episode(scenario="paper_wc2", seed=SEED, steps=None):
    """Closed-loop PD episode: returns x0, held commands (T,N,6), tau_d (T,N,6), currents (T,3),
    and the true states (T+1,N,12)."""
    # moment mode: the recorded commands are the whole actuation (an open-loop replay of them is
    # the physics check; the heading autopilot has its own kernel test)
    sc = auv_marl.load_scenario(scenario).replace(action_mode="moment")
    env = auv_marl.parallel_env(sc, max_cycles=steps)
    team = pd_team(env.scenario, env.layout)
    obs, _ = env.reset(seed=seed)
    team.reset(seed)
    xs, taus, tds, vcs = [env.true_states], [], [], []
    while env.agents:
        vcs.append(env.current_velocity)
        obs, _, _, _, info = env.step(team.act(obs))
        taus.append(np.stack([info[a]["tau"] for a in env.possible_agents]))
        tds.append(np.stack([info[a]["tau_d"] for a in env.possible_agents]))
        xs.append(env.true_states)
    return env, np.array(xs), np.array(taus), np.array(tds), np.array(vcs)


# ----------------------------------------------------------------------------- env goldens
# Bit-for-bit records of the whole env interface (observations, rewards, terminations,
# truncations and every info value) on every preset, under random actions and two scripted teams.
# They pin the env's semantics, random draws included, through refactors: a change that moves any
# bit shows the first step and the field that moved. Each step is stored as short SHA-256 digests;
# regenerate only after an intended change (``python -m tests.golden``) and say why in the commit.
ENV_GOLDEN = Path(__file__).with_name("data") / "golden_env.json"
ENV_STEPS, ENV_SEED = 150, 7
ENV_DRIVERS = ("random", "pd", "etm_mpc")


def _digest(arrays) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in arrays:
        a = np.asarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def step_fields(obs, rewards, terms, truncs, infos, agents) -> dict:
    """Everything the env returned at one step, as named lists of arrays (agents in order)."""
    from auv_marl import INFO_KEYS

    fields = {"agents": [np.array(list(agents))], "obs": [obs[a] for a in agents]}
    if rewards is not None:
        fields["reward"] = [np.float64(rewards[a]) for a in agents]
        fields["done"] = [np.array([terms[a], truncs[a]]) for a in agents]
    for k in INFO_KEYS:
        fields[f"info.{k}"] = [np.asarray(infos[a][k]) for a in agents]
    return fields


def record_env_episode(scenario: str, driver: str, seed: int = ENV_SEED, steps: int = ENV_STEPS) -> dict:
    """``{"steps": [digest of reset, of step 1, ...], "fields": {name: digest over the episode}}``:
    the first differing step, and which fields differ anywhere in the episode."""
    import hashlib

    from auv_marl.policies.registry import make_team

    env = auv_marl.parallel_env(scenario, max_cycles=steps)
    obs, infos = env.reset(seed=seed)
    records = [step_fields(obs, None, None, None, infos, env.agents)]
    team = None if driver == "random" else make_team(driver, env.scenario, env.layout)
    if team is not None:
        team.reset(seed)
    act_rng = np.random.default_rng(10_000 + seed)
    while env.agents:
        if team is None:
            actions = {a: act_rng.uniform(-1, 1, 5).astype(np.float32) for a in env.agents}
        else:
            actions = {a: v for a, v in team.act(obs).items() if a in env.agents}
        live = list(env.agents)
        obs, rew, term, trunc, infos = env.step(actions)
        records.append(step_fields(obs, rew, term, trunc, infos, live))
    per_field = {}
    for rec in records:
        for name, arrays in rec.items():
            per_field.setdefault(name, hashlib.sha256()).update(_digest(arrays).encode())
    return {
        "steps": [_digest(a for arrays in rec.values() for a in arrays) for rec in records],
        "fields": {name: h.hexdigest()[:16] for name, h in per_field.items()},
    }


def cpu_signature() -> str:
    """What decides the last bits of compiled floating point here: numba compiles for the host
    CPU, so FMA and vector-width features change rounding. The goldens are valid where this
    matches the machine that recorded them."""
    import platform

    import numba

    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
        name = llvm.get_host_cpu_name()
    except Exception:  # pragma: no cover
        features, name = "", platform.processor()
    wanted = ("fma", "avx2", "avx512f")
    flags = ",".join(f for f in wanted if f"+{f}" in features.split(","))
    return f"{platform.machine()} {name} [{flags}] numba {numba.__version__} numpy {np.__version__}"


def record_env_goldens() -> dict:
    from auv_marl.scenarios import PRESETS

    runs = {f"{s}/{d}": record_env_episode(s, d) for s in PRESETS for d in ENV_DRIVERS}
    return {"cpu": cpu_signature(), "runs": runs}


def main():
    import json

    _, xs, _, _, _ = record_pd_episode(steps=STEPS)
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, states=xs[::EVERY])
    print(f"wrote {GOLDEN} ({xs[::EVERY].shape})")
    ENV_GOLDEN.write_text(json.dumps(record_env_goldens(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {ENV_GOLDEN}")


if __name__ == "__main__":
    main()
