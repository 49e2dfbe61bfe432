"""Controller goldens: every scripted method's episodes recorded from the per-agent code, so that a
rewrite of the control stack (the batched controllers and rules over (B, N)) is held to them.

For each method of :data:`METHODS` on each scenario of :data:`SCENARIOS` and seed of :data:`SEEDS`,
:data:`STEPS` control steps of the method's team in the env: per step and agent, the action the
policy returned (float32, exact bytes), its trigger decision, the decision's cause (the index into
:data:`~auv_marl.policies.triggers.CAUSES`, -1 without a trigger) and margin (how far the rule's
state-dependent tests were from their thresholds, :attr:`~auv_marl.policies.base.TriggerRule.margin`),
the controller's estimate of the lumped term where it has one, a digest of the observation the
policy was fed (8 bytes of its SHA-256), the command the actuator holds in float64 (the action
carries it as float32), and the reward the env returned. The format is
:mod:`tests.golden`'s (:class:`~tests.golden.Trajectory`), in ``tests/data/golden_control.npz``.

The observations are not stored (72 runs of 300 steps would be ~100 MB): the env is a golden of its
own (``tests/test_golden_env.py``), so replaying the recorded actions through it gives the recorded
observations, which the stored digests prove bit for bit where the env's goldens hold exactly. A
replay of a controller (:func:`replay`) steps the env with the *recorded* actions (open loop) and
feeds each observation to the controller under test; its actions must then agree with the recorded
ones within :data:`RTOL`, and its decisions be identical but where the recorded margin is below
:data:`MARGIN_FLOOR`. ``python -m tests.golden_control`` regenerates the file (say why in the
commit).
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np

import auv_marl

from .golden import DATA, Recorder, Trajectory, fp_signature, load_trajectories, save_trajectories

METHODS = (
    "pd",
    "backstepping",
    "backstepping_periodic",
    "detm",
    "rbfnn",
    "etm_mpc",
    "etm_mpc_prediction",
    "mpc",
)
SCENARIOS = ("paper_wc1", "paper_wc2", "cluttered")
SEEDS = (0, 1, 2)
STEPS = 300
GOLDEN = DATA / "golden_control.npz"
META = DATA / "golden_control.json"
RTOL = 1e-9
"""Relative agreement of a replayed command with the recorded one (of the larger of the two's
magnitude, or 1e-9 absolute near zero)."""
MARGIN_FLOOR = 1e-9
"""A decision may differ from the recorded one only where the recorded margin was below this."""


def _obs_digest(o: np.ndarray) -> np.ndarray:
    return np.frombuffer(hashlib.sha256(np.ascontiguousarray(o).tobytes()).digest()[:8], np.uint8)


def record(method: str, scenario: str, seed: int, steps: int = STEPS) -> Trajectory:
    """One episode of ``method``'s team as the goldens hold it (they were recorded from the
    per-agent code the batched stack replaced; recording again records the batched stack)."""
    from auv_marl.policies.batch import CAUSES
    from auv_marl.policies.registry import make_team

    code = {c: i for i, c in enumerate(CAUSES)}
    env = auv_marl.parallel_env(scenario, max_cycles=steps)
    team = make_team(method, env.scenario, env.layout)
    obs, _ = env.reset(seed=seed)
    team.reset(seed)
    rec = Recorder(env.possible_agents)
    while env.agents:
        live = list(env.agents)
        actions = team.act(obs, live)
        infos = team.infos
        est = [np.asarray(infos[a].get("estimate", np.full(3, np.nan)), float) for a in live]
        cause = [
            np.int8(code.get(infos[a]["cause"], code["unspecified"]) if infos[a]["cause"] else -1)
            for a in live
        ]
        obs_digest = [_obs_digest(obs[a]) for a in live]
        obs, rewards, _, _, _ = env.step(actions)
        rec.add(
            live,
            {
                "obs": obs_digest,
                "action": [actions[a] for a in live],
                "command": [team.command[team.agents.index(a)] for a in live],
                "triggered": [np.bool_(infos[a]["triggered"]) for a in live],
                "cause": cause,
                "estimate": est,
                "reward": [np.float64(rewards[a]) for a in live],
            },
            {"triggered": [float(infos[a]["margin"]) for a in live]},
        )
    return rec.finish()


def keys() -> list[str]:
    return [f"{m}/{s}/{k}" for m in METHODS for s in SCENARIOS for k in SEEDS]


def record_all(progress=None) -> dict[str, Trajectory]:
    out = {}
    for key in keys():
        m, s, k = key.split("/")
        out[key] = record(m, s, int(k))
        if progress:
            progress(key)
    return out


def load(keys_=None) -> dict[str, Trajectory]:
    return load_trajectories(GOLDEN, keys_)


def recorded_signature() -> dict:
    return json.loads(META.read_text())["machine"]


def main(argv=None) -> None:
    runs = record_all(progress=lambda k: print(k, flush=True))
    GOLDEN.parent.mkdir(exist_ok=True)
    save_trajectories(GOLDEN, runs)
    meta = {
        "machine": fp_signature(),
        "methods": list(METHODS),
        "scenarios": list(SCENARIOS),
        "seeds": list(SEEDS),
        "steps": STEPS,
        "triggers": {k: int(tr.fields["triggered"].sum()) for k, tr in runs.items()},
    }
    META.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1e6:.2f} MB) and {META}")


if __name__ == "__main__":
    main(sys.argv[1:])


# ============================================================================== open-loop replay
class Replay:
    """What :func:`replay` found for one run: the largest relative deviation of a command, the
    decisions that differ (with their recorded margins), and where the comparison stopped (the
    first step a legitimate flip, one whose recorded margin is below :data:`MARGIN_FLOOR`, made
    the policy's internal state a different one: nothing after it is comparable)."""

    def __init__(self, key: str):
        self.key = key
        self.max_rel = 0.0
        self.worst: tuple | None = None
        self.bad_decisions: list[tuple] = []
        self.legit_flips: list[tuple] = []
        self.stopped: dict[int, int] = {}
        self.obs_mismatch: tuple | None = None
        self.steps = 0

    @property
    def ok(self) -> bool:
        return self.obs_mismatch is None and not self.bad_decisions and self.max_rel <= RTOL

    def __str__(self) -> str:
        parts = [f"{self.key}: {self.steps} steps, largest command deviation {self.max_rel:.3g} (rel)"]
        if self.worst:
            parts.append(
                f"at step {self.worst[0]}, agent {self.worst[1]}: got {self.worst[2]}, want {self.worst[3]}"
            )
        if self.bad_decisions:
            k, i, got, want, m = self.bad_decisions[0]
            parts.append(
                f"{len(self.bad_decisions)} decisions differ, the first at step {k}, agent {i}: "
                f"triggered {got}, recorded {want} (margin {m:.3g})"
            )
        if self.legit_flips:
            parts.append(f"{len(self.legit_flips)} flips within the margin floor (compared up to them)")
        if self.obs_mismatch:
            parts.append(f"the env's observation differs from the recorded one at {self.obs_mismatch}")
        return "; ".join(parts)


def replay(method: str, scenario: str, make_policy, seeds=SEEDS, runs: dict | None = None) -> list[Replay]:
    """Step the env with each run's *recorded* actions (open loop; the seeds as one batch of the
    core, each episode bit for bit the seed run alone) and feed every observation to the policy
    ``make_policy(scenario, layout, rows)`` returns (a :class:`~auv_marl.policies.batch.BatchPolicy`
    over B x N rows); compare its actions and decisions with the recorded ones."""
    from auv_marl.core import FormationCore
    from auv_marl.scenarios import load_scenario

    keys_ = [f"{method}/{scenario}/{k}" for k in seeds]
    runs = runs if runs is not None else load(keys_)
    sc = load_scenario(scenario)
    B = len(seeds)
    core = FormationCore([sc] * B, max_cycles=STEPS)
    res = core.reset(seeds=list(seeds))
    N = core.n
    policy = make_policy(sc, core.layout, B * N)
    policy.reset()
    trs = [runs[k] for k in keys_]
    reports = [Replay(k) for k in keys_]
    T = max(tr.steps for tr in trs)
    comparing = np.ones((B, N), bool)
    for k in range(T):
        live = np.zeros((B, N), bool)
        want_act = np.zeros((B, N, 5), np.float32)
        for b, tr in enumerate(trs):
            if k < tr.steps:
                live[b] = tr.live[k]
                want_act[b] = tr.fields["action"][k]
        obs = np.array(res.obs)
        for b, tr in enumerate(trs):
            for i in np.flatnonzero(live[b] & comparing[b]):
                if (
                    not np.array_equal(_obs_digest(obs[b, i]), tr.fields["obs"][k, i])
                    and reports[b].obs_mismatch is None
                ):
                    reports[b].obs_mismatch = (k, i)
        act = policy.act(obs.reshape(B * N, -1), live.reshape(-1)).reshape(B, N, 5)
        got_cmd = policy.command.reshape(B, N, 4)
        for b, tr in enumerate(trs):
            rep = reports[b]
            if k >= tr.steps:
                continue
            rep.steps = k + 1
            want_trig = tr.fields["triggered"][k]
            margin = tr.margins["triggered"][k]
            for i in np.flatnonzero(live[b] & comparing[b]):
                got_t, want_t = bool(act[b, i, 4] > 0), bool(want_trig[i])
                if got_t != want_t:
                    if margin[i] < MARGIN_FLOOR:
                        rep.legit_flips.append((k, i, float(margin[i])))
                        comparing[b, i] = False
                        rep.stopped[i] = k
                    else:
                        rep.bad_decisions.append((k, i, got_t, want_t, float(margin[i])))
                    continue
                g, w = got_cmd[b, i], tr.fields["command"][k, i]
                scale = np.maximum(np.maximum(np.abs(g), np.abs(w)), 1.0)
                rel = float(np.max(np.abs(g - w) / scale))
                if rel > rep.max_rel:
                    rep.max_rel, rep.worst = rel, (k, i, g.tolist(), w.tolist())
        if k + 1 < T:
            res = core.step(want_act)
    return reports
