"""Training the learned methods: a short PPO run through the vector env is seeded, checkpoints
at rollout boundaries and resumes bit for bit; bad arguments fail before any training."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from auv_marl.experiments import train as tr  # noqa: E402

#: a tiny PPO: 2 episodes x 5 agents, 16-step rollouts (160 agent-steps), one epoch
TINY = {"n_episodes": 2, "n_steps": 16, "batch_size": 80, "n_epochs": 1, "net_arch": [16]}


@pytest.fixture(autouse=True)
def _short_evaluation(request, monkeypatch):
    """A tiny run's final evaluation over 12 s (2 s of steady state), not the recorded 20 s (the
    shipped policies' test reproduces the real one)."""
    if "shipped" not in request.node.name:
        monkeypatch.setitem(tr.EVALUATION, "duration", 12.0)


def _weights(path):
    import torch

    state = torch.load(path / "policy.pt", map_location="cpu", weights_only=True)
    return {k: v.detach().numpy().copy() for k, v in state.items()}


class _Kill(Exception):
    pass


@pytest.mark.parametrize(
    ("kind", "kill"), [("rl_ppo", 160 + 50), ("rl_trigger", 160 + 50), ("rl_trigger", 50)]
)
def test_resume_after_an_interruption_gives_the_uninterrupted_weights(tmp_path, kind, kill):
    """Killed in the second rollout (resumed from the checkpoint at its start) or in the first (from
    the one at 0 steps, before the env's first step)."""
    total = 3 * 160
    a = tr.train(kind, total, seed=3, out_dir=tmp_path / "a", checkpoint_s=0.0, hyper=TINY)
    assert a["done"] == total

    def kill_mid_second_rollout(n):
        if n >= kill:
            raise _Kill

    with pytest.raises(_Kill):
        tr.train(
            kind,
            total,
            seed=3,
            out_dir=tmp_path / "b",
            checkpoint_s=0.0,
            hyper=TINY,
            progress=kill_mid_second_rollout,
        )
    b = tr.train(kind, total, seed=3, out_dir=tmp_path / "b", resume=True, checkpoint_s=0.0, hyper=TINY)
    assert b["done"] == total
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert wa.keys() == wb.keys()
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)
    c = tr.train(kind, total, seed=4, out_dir=tmp_path / "c", checkpoint_s=1e9, hyper=TINY)
    assert c["done"] == total
    assert any(not np.array_equal(wa[k], v) for k, v in _weights(tmp_path / "c").items())  # the seed matters


def test_bad_arguments_fail_before_training(tmp_path):
    with pytest.raises(ValueError, match="unknown learned method"):
        tr.train("rl_magic", 100, 0, tmp_path / "x")
    for bad in (0, -5, 1.5, True):
        with pytest.raises(ValueError, match="timesteps"):
            tr.train("rl_ppo", bad, 0, tmp_path / "x")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="cannot write"):
        tr.train("rl_ppo", 100, 0, blocker / "sub")


def test_a_trained_policy_acts_deterministically_and_refuses_a_mismatched_env(tmp_path):
    from auv_marl.experiments.runner import rollout
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import load_team
    from auv_marl.scenarios import load_scenario

    run = tr.train("rl_trigger", 160, seed=1, out_dir=tmp_path, hyper=TINY)
    ev = run["evaluation"]
    assert ev["scenario"] == "paper_wc1" and 0 < ev["trigger_fraction"] <= 1
    assert tr.evaluate(tmp_path) == ev  # the recorded evaluation reproduces
    sc = load_scenario("paper_wc1").replace(duration=1.0)
    env = FormationEnv(sc)
    t1 = rollout(env, load_team(tmp_path, sc, env.layout), 0)
    t2 = rollout(env, load_team(tmp_path, sc, env.layout), 0)
    np.testing.assert_array_equal(t1.eta, t2.eta)
    np.testing.assert_array_equal(t1.trig, t2.trig)
    moment = sc.replace(action_mode="moment")
    with pytest.raises(ValueError, match="action_mode|version"):
        load_team(tmp_path, moment, FormationEnv(moment).layout)


def test_train_command_rejects_bad_arguments_before_training(tmp_path):
    from .test_experiments import cli

    blocker = tmp_path / "f"
    blocker.write_text("")
    for args, needle in (
        (("-m", "rl_magic", "--timesteps", 10, "-o", tmp_path / "a"), "rl_magic"),
        (("-m", "rl_ppo", "--timesteps", 0, "-o", tmp_path / "a"), "timesteps"),
        (("-m", "rl_ppo", "--timesteps", 10, "-o", blocker / "x"), "cannot write"),
    ):
        r = cli("train", *args)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert not (tmp_path / "a" / "checkpoint.zip").exists()


def test_a_learned_method_runs_from_the_registry_once_trained(tmp_path, monkeypatch):
    from auv_marl.experiments.runner import run_episode
    from auv_marl.experiments.sweep import Job, provenance
    from auv_marl.policies import registry
    from auv_marl.scenarios import load_scenario

    monkeypatch.setattr(registry, "TRAINED_DIR", tmp_path)
    sc = load_scenario("paper_wc1").replace(duration=0.5)
    with pytest.raises(ValueError, match="no trained policy.*auv-marl train -m rl_trigger"):
        run_episode(sc, "rl_trigger", 0)
    tr.train("rl_trigger", 160, seed=2, out_dir=tmp_path / "rl_trigger", hyper=TINY)
    assert registry.is_available("rl_trigger") and not registry.is_available("rl_ppo")
    traj, rec = run_episode(sc, "rl_trigger", 0)
    assert rec["steps"] == 25 and traj.trig[0].all()  # the first step triggers, as every rule's
    causes = rec["metrics"]["trigger_causes"]
    assert set(causes) <= {"learned"} and sum(causes.values()) == int(traj.trig.sum())
    assert rec["metrics"]["computations"] == [25] * 5  # the base controller runs every step
    with pytest.raises(ValueError, match="takes only 'trained.trigger_price'"):
        run_episode(sc, "rl_trigger", 0, params={"etm.eps": 0.1})
    p1 = provenance(Job("paper_wc1", "rl_trigger", 0))
    tr.train("rl_trigger", 160, seed=3, out_dir=tmp_path / "rl_trigger", hyper=TINY)  # retrained
    assert provenance(Job("paper_wc1", "rl_trigger", 0))["trained_sha256"] != p1["trained_sha256"]


def test_training_writes_csv_and_tensorboard_logs(tmp_path):
    run = tr.train("rl_ppo", 160, seed=0, out_dir=tmp_path, hyper=TINY)
    assert run["agent_steps_per_s"] > 0
    assert 0 < run["env_share"] and 0 < run["features_share"] and run["env_share"] + run["features_share"] < 1
    logs = tmp_path / "logs"
    assert (logs / "progress.csv").is_file() and (logs / "progress.csv").read_text().strip()
    pytest.importorskip("tensorboard")
    assert list(logs.glob("events.out.tfevents.*"))


def test_ship_copies_a_finished_run_where_the_registry_finds_it(tmp_path, monkeypatch):
    from auv_marl.policies import registry

    monkeypatch.setattr(registry, "TRAINED_DIR", tmp_path / "trained")
    run = tmp_path / "run"
    tr.train("rl_ppo", 160, seed=0, out_dir=run, hyper=TINY)
    assert not registry.is_available("rl_ppo")
    dst = tr.ship(run)
    assert dst == tmp_path / "trained" / "rl_ppo" and registry.is_available("rl_ppo")
    assert sorted(p.name for p in dst.iterdir()) == sorted(p.split("/")[-1] for p in tr.SHIPPED)
    assert sum(p.stat().st_size for p in dst.iterdir()) < 5e6  # a few MB at most
    assert tr.evaluate(dst) == tr.evaluate(run)
    unfinished = tmp_path / "half"
    unfinished.mkdir()
    (unfinished / "run.json").write_text('{"kind": "rl_ppo", "timesteps": 1000, "done": 160}')
    with pytest.raises(ValueError, match="not finished"):
        tr.ship(unfinished)


def test_a_policy_trained_at_another_trigger_price_is_a_point_of_its_own_front(tmp_path, monkeypatch):
    from auv_marl.experiments import fronts
    from auv_marl.experiments.runner import run_episode
    from auv_marl.policies import registry
    from auv_marl.scenarios import load_scenario

    monkeypatch.setattr(registry, "TRAINED_DIR", tmp_path / "trained")
    env = tr.make_env("rl_trigger", 0, 2, trigger_price=0.2)
    assert {s.reward.trigger_price for s in env.venv.venv.core.scenarios} == {0.2}  # every draw priced anew
    with pytest.raises(ValueError, match="trigger_price"):
        tr.train("rl_trigger", 160, 0, tmp_path / "x", trigger_price=-1.0)
    run = tr.train("rl_trigger", 160, seed=0, out_dir=tmp_path / "run", hyper=TINY, trigger_price=0.2)
    assert run["reward"]["trigger_price"] == 0.2 and run["trigger_price"] == 0.2
    assert "--trigger-price 0.2" in run["command"]
    with pytest.raises(ValueError, match="trigger price"):  # a resume must not change the price
        tr.train("rl_trigger", 160, seed=0, out_dir=tmp_path / "run", hyper=TINY, resume=True)
    assert tr.ship(tmp_path / "run") == tmp_path / "trained" / "rl_trigger@trigger0.2"
    assert not registry.is_available("rl_trigger")  # the headline policy is another one
    assert registry.is_available("rl_trigger", {registry.PRICE_KEY: 0.2})
    assert fronts.front_points("rl_trigger", "heading") == [
        ("trained", {}),
        ("price 0.2", {registry.PRICE_KEY: 0.2}),
    ]
    sc = load_scenario("paper_wc1").replace(duration=0.5)
    _, rec = run_episode(sc, "rl_trigger", 0, params={registry.PRICE_KEY: 0.2})
    assert rec["steps"] == 25
    with pytest.raises(ValueError, match=r"--trigger-price 0.5"):
        run_episode(sc, "rl_trigger", 0, params={registry.PRICE_KEY: 0.5})


def _shipped():
    from auv_marl.policies.registry import TRAINED_DIR

    return sorted(d for d in TRAINED_DIR.glob("*") if (d / "policy.pt").is_file())


@pytest.mark.parametrize("directory", _shipped(), ids=lambda d: d.name)
def test_each_shipped_policy_reproduces_its_recorded_evaluation(directory):
    """The shipped checkpoint, loaded as the registry loads it, scores what its run recorded. The
    tolerance (1e-3 relative) allows another CPU's float rounding in the MLP to flip a decision or
    two in 1,000 agent-steps; nothing larger."""
    import json

    run = json.loads((directory / "run.json").read_text())
    got = tr.evaluate(directory)
    want = run["evaluation"]
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k] == (pytest.approx(v, rel=1e-3, abs=1e-9) if isinstance(v, float) else v), k


def _meta(kind="rl_trigger", seed=0, n_episodes=2, price=None) -> dict:
    return {"kind": kind, "seed": seed, "hyper": {"n_episodes": n_episodes}, "trigger_price": price}


def test_the_env_state_restores_only_into_an_env_of_its_configuration():
    """The checkpoint's env state (:mod:`auv_marl.state`) fits only an env built as its run built
    it: another episode count, trigger price or method is refused, naming the first path that
    differs; another seed only seeds what the state then replaces."""
    import json

    from auv_marl.state import StateError, restore

    arrays, tree = tr.env_state(tr.build_env(_meta(), running=True))
    tree = json.loads(json.dumps(tree, allow_nan=False))  # as the checkpoint holds it
    for other, words in (
        (_meta(n_episodes=3), r"env\.venv\.feats\.\S+ is \(10,\) float64 but this run builds \(15,\) "),
        (_meta(price=0.2), r"env\.venv\.venv\.core does not fit this run's .*reward"),
        (_meta("rl_ppo"), r"env\.venv\.feats\.base is \S+BacksteppingBatch but this run builds \S+NoneType"),
    ):
        with pytest.raises(StateError, match=words + ".*another configuration or version"):
            tr.restore_env_state(tr.build_env(other, running=True), arrays, tree)
    zero = tr.build_env(_meta())
    zero.reset()  # a checkpoint at 0 steps: SB3's normaliser has no last rewards yet
    zero_state = tr.env_state(zero)
    fresh = tr.build_env(_meta(), running=True)
    with pytest.raises(
        StateError, match=r"env\.old_reward is \(0,\) float64 but this run builds \(10,\) float32"
    ):
        restore(fresh, *zero_state, skip=["class_attributes"])  # were it not a buffer
    tr.restore_env_state(fresh, *zero_state)
    assert fresh.old_reward.shape == (0,)
    fresh = tr.build_env(_meta(seed=5), running=True)
    tr.restore_env_state(fresh, arrays, tree)
    again, _ = tr.env_state(fresh)
    assert again.keys() == arrays.keys()
    for k, v in arrays.items():
        np.testing.assert_array_equal(again[k], v, err_msg=k)


def test_the_learned_methods_are_listed_once_in_the_specs():
    """Every list of the learned methods (the CLI's choice, rl's, the training's hyperparameters)
    is the specs with a LearnedPolicy, and each policy interface is what rl.Features computes: its
    extra inputs, its action, its base controller."""
    from auv_marl.experiments import cli
    from auv_marl.formation import FormationEnv
    from auv_marl.policies import registry, rl, specs
    from auv_marl.scenarios import load_scenario

    names = specs.learned_methods()
    assert names == tuple(n for n, s in specs.SPECS.items() if s.policy is not None) and len(names) >= 2
    assert rl.RL_METHODS == names and tuple(tr.KIND_HYPER) == names == tuple(rl.TRIGGER_INDEX)
    (method,) = [p for p in cli.train.params if p.name == "method"]
    assert tuple(method.type.choices) == names
    assert set(specs.scripted_methods()) == set(specs.SPECS) - set(names)
    with pytest.raises(ValueError, match="one of"):
        rl.extra_size("pd")
    sc = load_scenario("paper_wc1")
    env = FormationEnv(sc)
    assert tuple(env.layout.signature["action_shape"]) == (specs.ENV_ACTION_SIZE,)
    obs, _ = env.reset(seed=0)
    x = np.stack([obs[a] for a in env.agents])
    n = len(env.agents)
    for name in names:
        policy = specs.SPECS[name].policy
        base = None if policy.base is None else registry.make_base_controller(sc, env.layout, n, policy.base)
        feats = rl.Features(name, env.layout, sc.dt, n, base)
        assert feats.features(x).shape == (n, env.layout.size + rl.extra_size(name))
        a = np.zeros((n, policy.action_size))
        a[:, policy.trigger_index] = 1.0
        act = feats.action(a)
        assert act.shape == (n, specs.ENV_ACTION_SIZE) and np.all(act[:, 4] > 0)
        assert rl.signature(env.layout, name)["action_size"] == policy.action_size
