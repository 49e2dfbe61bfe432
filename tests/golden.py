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
    env = auv_marl.parallel_env(scenario, max_cycles=steps)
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


def main():
    _, xs, _, _, _ = record_pd_episode(steps=STEPS)
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, states=xs[::EVERY])
    print(f"wrote {GOLDEN} ({xs[::EVERY].shape})")


if __name__ == "__main__":
    main()
