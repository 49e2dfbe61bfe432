"""Bad input gets a clear error naming the key or argument and the allowed range, never a
traceback from deep inside numpy, numba or the standard library, never a hang, never silent
acceptance (the safety issue's items 9 and 12): scenario files and the Python API, the batched
core's reset, the vector, Gymnasium and AEC faces, and a small fixed slice of the scenario fuzz
(``make fuzz`` runs 500 cases)."""

from __future__ import annotations

import copy
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

import auv_marl
from auv_marl import scenarios as scn
from auv_marl.core import FormationCore
from auv_marl.obstacles import Sphere
from auv_marl.scenarios import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from auv_marl.validation import integer, number, show, vector

WC1 = scenario_to_dict(load_scenario("paper_wc1"))


def _with(dotted: str, value, data=None) -> dict:
    out = copy.deepcopy(WC1 if data is None else data)
    node = out
    *head, last = dotted.split(".")
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return out


def _file(tmp_path, text: str, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _wc1_text(**top) -> str:
    """paper_wc1's TOML with top-level lines replaced by raw TOML text (values tomli_w cannot
    write, such as a 5,000-deep array)."""
    import tomli_w

    data = copy.deepcopy(WC1)
    for k in top:
        data.pop(k, None)
    return "".join(f"{k} = {v}\n" for k, v in top.items()) + tomli_w.dumps(data)


# ------------------------------------------------------------------ validation helpers
def test_show_is_bounded_for_deep_long_and_huge_values():
    deep = 0.0
    for _ in range(5000):
        deep = [deep]
    assert len(show(deep)) < 100  # repr() would raise RecursionError
    assert len(show("x" * 10**6)) < 100
    assert show(10**5000) == "<a 5001-digit integer>"  # repr() raises past 4,300 digits
    assert show(True) == "True" and show((0.1, 2.0)) == "(0.1, 2.0)"


@pytest.mark.parametrize("value", [10**400, -(10**400), [1.0, 10**400, 0.0]])
def test_an_integer_beyond_the_float_range_is_a_value_error_naming_the_key(value):
    with pytest.raises(ValueError, match=r"^key must be") as e:
        vector("key", value, 3) if isinstance(value, list) else number("key", value)
    assert "digit integer" in str(e.value) or "within the float range" in str(e.value)


def test_integer_names_the_range():
    with pytest.raises(ValueError, match=r"k must be in \[1, 64\], got <a 5001-digit integer>"):
        integer("k", 10**5000, 1, 64)


# ------------------------------------------------------------------ item 9: substeps, dt
@pytest.mark.parametrize("value", [65, 10**5, 10**9, 2**70, 10**23])
def test_substeps_beyond_the_bound_are_refused_naming_the_range(value, tmp_path):
    """10**9 hung, 2**70 was a numba TypingError, a 23-digit value an OverflowError."""
    with pytest.raises(ScenarioError, match=r"scenario\.substeps must be in \[1, 64\]"):
        load_scenario(_file(tmp_path, _wc1_text(substeps=str(value))))
    with pytest.raises(ScenarioError, match=r"scenario\.substeps must be in \[1, 64\]"):
        load_scenario("paper_wc1").replace(substeps=value)


def test_the_largest_substeps_loads_and_steps():
    sc = load_scenario("paper_wc1").replace(substeps=scn.MAX_SUBSTEPS)
    env = auv_marl.parallel_env(sc, max_cycles=2)
    env.reset(seed=0)
    env.step({a: np.zeros(5, np.float32) for a in env.agents})
    assert type(load_scenario("paper_wc1").replace(substeps=np.int64(3)).substeps) is int


@pytest.mark.parametrize("dt", [1e-320, 5e-324, 1e-300, 1e-5])
def test_a_control_period_below_the_bound_is_refused_naming_dt(dt, tmp_path):
    """1e-320 overflowed duration / dt (OverflowError)."""
    with pytest.raises(ScenarioError, match=r"scenario\.dt must be a finite number >= 0\.0001"):
        scenario_from_dict(_with("dt", dt))
    with pytest.raises(ScenarioError, match=r"scenario\.dt"):
        load_scenario(_file(tmp_path, _wc1_text(dt=repr(dt))))


def test_the_shortest_control_period_is_accepted():
    sc = scenario_from_dict(_with("duration", 0.01, _with("dt", scn.MIN_DT)))
    assert sc.steps == 100


# ------------------------------------------------------------------ item 9: deep nesting
def test_a_5000_deep_array_in_a_file_is_a_scenario_error_naming_file_and_key(tmp_path):
    path = _file(tmp_path, "[initial]\npositions = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ScenarioError, match=r"nested too deeply.*line 2 \(key 'positions'\)") as e:
        load_scenario(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("depth", [40, 300, 5000])
@pytest.mark.parametrize("key", ["initial.positions", "name", "reference.start", "obstacles"])
def test_deep_nesting_in_plain_data_names_the_key(key, depth):
    deep = 0.0
    for _ in range(depth):
        deep = [deep]
    with pytest.raises(ScenarioError, match=rf"^scenario\.{key}: arrays or tables nested more than 32"):
        scenario_from_dict(_with(key, deep))


def test_deep_nesting_through_the_python_api_is_refused_without_recursion():
    deep = "x"
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(ScenarioError, match=r"scenario\.name: expected a string, got list \[\[\["):
        load_scenario("paper_wc1").replace(name=deep)


def test_a_moderately_deep_file_parsed_by_tomllib_is_refused_naming_the_key(tmp_path):
    path = _file(tmp_path, _wc1_text(description="[" * 200 + "]" * 200))
    with pytest.raises(ScenarioError, match=r"^scenario\.description: arrays or tables nested"):
        load_scenario(path)


# ------------------------------------------------------------------ item 9: huge numbers anywhere
HUGE_FLOAT_KEYS = [
    "dt",
    "duration",
    "arena",
    "vehicle.mass",
    "mismatch.mass",
    "reference.period",
    "channel.loss_prob",
    "channel.max_range",
    "current.speed_std",
    "reward.z1",
    "observation.sensor_range",
    "obstacle_field.path_margin",
]


@pytest.mark.parametrize("key", HUGE_FLOAT_KEYS)
def test_an_integer_beyond_the_float_range_in_a_float_key_is_named(key):
    """float(10**400) raises OverflowError; it was a bare OverflowError from the converter."""
    with pytest.raises(ScenarioError, match=rf"scenario\.{re.escape(key)}\b.*float range"):
        scenario_from_dict(_with(key, 10**400))


@pytest.mark.parametrize(
    "key", ["initial.positions", "formation.offsets", "initial.headings", "force.amplitude"]
)
def test_an_integer_beyond_the_float_range_in_an_array_names_the_entry(key):
    data = copy.deepcopy(WC1)
    node = data
    for k in key.split("."):
        node = node[k]
    if isinstance(node[0], list):
        node[0][1] = 10**400
    else:
        node[0] = 10**400
    with pytest.raises(ScenarioError, match=rf"scenario\.{re.escape(key)}\[0\]"):
        scenario_from_dict(data)


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("dt", 10**400, "scenario.dt"),
        ("duration", 10**400, "scenario.duration"),
        ("arena", 10**400, "scenario.arena"),
    ],
)
def test_huge_integers_through_the_python_api_are_named(key, value, words):
    with pytest.raises(ScenarioError, match=words.replace(".", r"\.")):
        load_scenario("paper_wc1").replace(**{key: value})


def test_a_huge_mismatch_through_the_python_api_is_named():
    sc = load_scenario("paper_wc1")
    with pytest.raises(ScenarioError, match=r"scenario\.mismatch\.mass"):
        sc.replace(mismatch=scn.Mismatch(mass=10**400))
    with pytest.raises(ScenarioError, match=r"scenario\.mismatch\.mass"):
        sc.replace(mismatch=scn.Mismatch(mass=1e300))  # the plant's mass would be inf


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("observation.preview_points", 10**9, r"observation\.preview_points must be in \[0, 1000\]"),
        ("observation.neighbours", 10**30, r"observation\.neighbours must be in \[0, 1000\]"),
        ("observation.obstacles", 2**64, r"observation\.obstacles must be in \[0, 1000\]"),
        ("obstacle_field.count", 10**400, r"obstacle_field\.count must be in \[0, 9007199254740992\]"),
        ("obstacle_field.count", 5000, r"obstacle_field\.count: at most 1000 obstacles"),
        ("channel.delay_steps", 10**400, r"delay_steps must be in \[0, 9007199254740992\]"),
        ("channel.delay_jitter_steps", 10**30, r"delay_jitter_steps must be in \[0, 9007199254740992\]"),
    ],
)
def test_huge_integers_in_integer_keys_are_refused_naming_the_range(key, value, words):
    """preview_points = 10**9 was accepted (a 24 GB observation at reset); count and delays of
    10**400 overflowed the allocation estimate."""
    data = _with(key, value)
    with pytest.raises(ScenarioError, match=words):
        scenario_from_dict(data)


def test_an_integer_too_long_for_python_in_a_file_is_a_scenario_error(tmp_path):
    """tomllib raises a bare ValueError (int-to-str limit) for a 5,000-digit integer."""
    path = _file(tmp_path, _wc1_text(dt="1" + "0" * 5000))
    with pytest.raises(ScenarioError, match=r"not valid TOML.*4300 digits") as e:
        load_scenario(path)
    assert str(path) in str(e.value)


def test_error_messages_stay_short_for_long_values():
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(_with("action_mode", "x" * 10**6))
    assert len(str(e.value)) < 300
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(_with("reference", {"kind": [[0.0] * 3] * 10**4}))
    assert "scenario.reference.kind: unknown kind" in str(e.value) and len(str(e.value)) < 300


def test_an_unhashable_kind_is_a_scenario_error():
    """A list as an obstacle's kind was a TypeError (unhashable) from the kinds' dict."""
    data = scenario_to_dict(load_scenario("obstacles"))
    data["obstacles"][0]["kind"] = [1, 2]
    with pytest.raises(ScenarioError, match=r"scenario\.obstacles\[0\]\.kind: unknown kind"):
        scenario_from_dict(data)


# ------------------------------------------------------------------ item 9: files
def test_a_name_too_long_for_the_file_system_is_a_scenario_error():
    with pytest.raises(ScenarioError, match=r"cannot be read: File name too long"):
        load_scenario("x" * 5000 + ".toml")


def test_a_file_over_the_size_limit_is_refused_before_parsing(tmp_path, monkeypatch):
    monkeypatch.setattr(scn, "MAX_FILE_BYTES", 1000)
    path = _file(tmp_path, _wc1_text())
    with pytest.raises(ScenarioError, match=r"larger than a scenario file may be"):
        load_scenario(path)


# ------------------------------------------------------------------ item 9: what loads must run
def test_an_obstacle_field_that_cannot_be_placed_is_refused_at_load():
    """It loaded, and FormationEnv failed later with random_field's ValueError."""
    data = scenario_to_dict(load_scenario("cluttered"))
    data["obstacle_field"]["count"] = 500
    with pytest.raises(ScenarioError, match=r"scenario\.obstacle_field: random_field could not place"):
        scenario_from_dict(data)


def test_the_field_is_placed_once_and_reused():
    sc = load_scenario("cluttered")
    assert sc.__dict__["_field_set"] is not None
    again = sc.obstacle_set()
    assert again == sc.obstacle_set() and len(again) == len(sc.obstacles) + sc.obstacle_field.count
    assert sc == load_scenario("cluttered")  # not part of equality


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("formation.offsets", [[1e308, 0.0, 0.0]] * 4, r"formation\.offsets\[0\].*beyond every arena"),
        ("reference.start", [1e200, 0.0, 0.0], r"scenario\.reference: the path reaches"),
        ("reference.velocity", [1e4, 0.0, 0.0], r"scenario\.reference: the path reaches"),
        ("reference.period", 1e-300, r"scenario\.reference: (its speed|cannot be evaluated)"),
        ("reference.amplitude", [0.0, 400.0, 0.0], r"scenario\.reference: its speed reaches 50\.3"),
        ("reward.barrier", 1e308, r"scenario\.reward\.barrier must be .*<= 1e\+06"),
        ("reward.safe_distance", 1e-300, r"scenario\.reward\.safe_distance must be .*>= 0\.001"),
        ("noise.linear_velocity", 1e308, r"noise\.linear_velocity must be .*<= 50"),
        ("noise.attitude", 1e10, r"noise\.attitude"),
        ("current.velocity", [1e10, 0.0, 0.0], r"current\.velocity must be within"),
        ("force.amplitude", [1e308] * 6, r"force\.amplitude must be at most 100"),
        ("vehicle.stabiliser_wn", 1e200, r"vehicle\.stabiliser_wn must be at most 1e\+06"),
        ("vehicle.radius", 1e308, r"vehicle\.radius"),
        ("observation.sensor_range", 1e308, r"observation\.sensor_range must be .*<= 1000"),
        ("observation.preview_dt", 1e300, r"observation\.preview_dt"),
        ("mismatch.damping", 1e6, r"scenario\.mismatch\.damping"),
        ("channel.max_range", 1e200, None),  # accepted: beyond any distance, unlimited in effect
    ],
)
def test_values_that_would_make_an_accepted_scenario_fail_or_go_non_finite(key, value, words):
    """Each was accepted and then raised in FormationEnv (wn**2, max_range**2 overflows) or gave
    -inf rewards or observations outside the space (NaN) within a few steps."""
    data = _with(key, value)
    if words is None:
        sc = scenario_from_dict(data)
        env = auv_marl.parallel_env(sc, max_cycles=3)
        env.reset(seed=0)
        while env.agents:
            obs, rew, *_ = env.step({a: np.full(5, 0.5, np.float32) for a in env.agents})
            assert all(np.isfinite(list(rew.values())))
        return
    with pytest.raises(ScenarioError, match=words):
        scenario_from_dict(data)


@pytest.mark.parametrize("center", [(1e308, 0.0, 0.0), (2000.0, 0.0, 0.0)])
def test_obstacles_beyond_the_observation_bounds_are_refused(center):
    with pytest.raises(ValueError, match=r"Sphere\.center must be within"):
        Sphere(center=center, radius=1.0)
    with pytest.raises(ValueError, match=r"Sphere\.radius"):
        Sphere(center=(0.0, 0.0, 0.0), radius=1e308)


# ------------------------------------------------------------------ item 12: the core's reset
def _stepped_core(batch=2):
    core = FormationCore(["paper_wc1"] * batch)
    core.reset(seeds=list(range(batch)))
    act = np.zeros((batch, core.n, 5))
    act[..., 0], act[..., 4] = 0.3, 1.0
    for _ in range(3):
        core.step(act)
    return core


def _snapshot(core):
    arrays = {k: v.copy() for k, v in vars(core).items() if isinstance(v, np.ndarray)}
    streams = [[g.bit_generator.state for g in s] for s in core.streams]
    return arrays, streams, core.tick


@pytest.mark.parametrize(
    "episodes, words",
    [
        ([-1], r"episodes\[0\] must be in \[0, 1\]"),
        ([5], r"episodes\[0\] must be in \[0, 1\]"),
        (np.array([2]), r"episodes\[0\]: 2 is not an episode index"),
        (np.array([-1]), r"episodes\[0\]: -1 is not an episode index"),
        ([0, 0], r"episodes: 0 is given twice"),
        (np.array([1, 1]), r"episodes: 1 is given twice"),
        ([0.5], r"episodes\[0\] must be an integer"),
        ([1.0], r"episodes\[0\] must be an integer"),
        (np.array([0.0]), r"episodes\[0\] must be an integer"),
        ([True], r"episodes\[0\] must be an integer"),
        (np.array([True, False]), r"episodes\[0\] must be an integer"),
        ("0", r"episodes: expected episode indices"),
        ([[0]], r"episodes\[0\] must be an integer"),
        ({0: 1}, r"episodes: expected episode indices"),
    ],
)
def test_bad_episode_indices_are_refused_and_leave_the_core_untouched(episodes, words):
    """episodes=[-1] silently reset the last episode, [5] was a bare IndexError, [0.5] reset
    episode 0, duplicates reset twice."""
    core = _stepped_core()
    before = _snapshot(core)
    with pytest.raises(ValueError, match=words) as e:
        core.reset(episodes=episodes)
    assert "allowed" in str(e.value) or "expected" in str(e.value)
    after = _snapshot(core)
    assert before[1] == after[1] and before[2] == after[2]
    for k, v in before[0].items():
        np.testing.assert_array_equal(v, after[0][k], err_msg=k)


@pytest.mark.parametrize(
    "seeds, episodes, words",
    [
        ([-1], [0], r"seeds\[0\] must be >= 0, got -1"),
        ([1.5], [0], r"seeds\[0\] must be an integer"),
        ([True], [0], r"seeds\[0\] must be an integer"),
        (["abc"], [0], r"seeds\[0\] must be an integer"),
        ("abc", [0], r"seeds: expected 1 seed"),
        ([1, 2], [0], r"seeds: 2 given for 1 episode"),
        ([1], None, r"seeds: 1 given for 2 episode"),
        ([0, -5], None, r"seeds\[1\] must be >= 0"),
    ],
)
def test_bad_seeds_are_refused_and_leave_the_core_untouched(seeds, episodes, words):
    """seeds=[-1] was numpy's 'expected non-negative integer'; a bad seed after a good one
    re-seeded the good one's episode before failing."""
    core = _stepped_core()
    before = _snapshot(core)
    with pytest.raises(ValueError, match=words):
        core.reset(seeds=seeds, episodes=episodes)
    after = _snapshot(core)
    assert before[1] == after[1] and before[2] == after[2]
    for k, v in before[0].items():
        np.testing.assert_array_equal(v, after[0][k], err_msg=k)


def test_valid_episode_indices_in_every_form_reset_the_same():
    outs = []
    for episodes in ([1], 1, np.int64(1), np.array([1]), np.array(1), (1,), [np.int32(1)]):
        core = _stepped_core()
        outs.append(core.reset(seeds=[7], episodes=episodes).obs.copy())
    for o in outs[1:]:
        np.testing.assert_array_equal(o, outs[0])
    core = _stepped_core()
    core.reset(seeds=[None, 3], episodes=[1, 0])  # any order, None keeps a stream going
    core.reset(episodes=[])  # nothing to reset


@pytest.mark.parametrize("max_cycles", [10**30, 2.5, "10", True, 0])
def test_bad_max_cycles_of_the_core_name_it(max_cycles):
    """10**30 was an OverflowError assigning to an int64 array."""
    with pytest.raises(ValueError, match="max_cycles"):
        FormationCore("paper_wc1", max_cycles=max_cycles)


def test_huge_max_cycles_of_the_env_name_it():
    with pytest.raises(ScenarioError, match=r"max_cycles: .*time bound"):
        auv_marl.parallel_env("paper_wc1", max_cycles=10**30)


# ------------------------------------------------------------------ item 12: the vector env
def FormationVecEnv(*args, **kwargs):
    pytest.importorskip("stable_baselines3")
    from auv_marl.vector import FormationVecEnv

    return FormationVecEnv(*args, **kwargs)


@pytest.fixture(scope="module")
def venv():
    v = FormationVecEnv("paper_wc1", n_episodes=2, max_cycles=50, seed=0)
    v.reset()
    return v


def _bad_actions(n):
    good = np.zeros((n, 5))
    ragged = [[0.0] * 5] * (n - 1) + [[0.0] * 4]
    return [
        (good.astype(complex), "real numbers, got complex128"),
        (good + 1j, "real numbers, got complex128"),
        (good.astype(object), "real numbers, got object"),
        (np.full((n, 5), "0.1"), "real numbers, got <U3"),
        (good.astype(bool), "real numbers, got bool"),
        (ragged, r"a \(10, 5\) array of real numbers"),
        (np.zeros((n, 4)), r"expected shape \(10, 5\), got \(10, 4\)"),
        (np.zeros(5), r"expected shape \(10, 5\), got \(5,\)"),
        (np.where(np.eye(n, 5) > 0, np.nan, 0.0), r"actions\[0\] \(episode 0, agent 0\): non-finite"),
        (np.where(np.eye(n, 5) > 0, np.inf, 0.0), r"actions\[0\] \(episode 0, agent 0\): non-finite"),
    ]


@pytest.mark.parametrize("case", range(10))
def test_the_vector_env_refuses_actions_that_are_not_finite_reals_of_its_shape(venv, case):
    """Complex actions were accepted with only numpy's ComplexWarning (the imaginary part
    dropped)."""
    actions, words = _bad_actions(venv.num_envs)[case]
    state = venv.core.x.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no ComplexWarning on the way
        with pytest.raises(ValueError, match=words):
            venv.step_async(actions)
    assert venv._actions is None
    np.testing.assert_array_equal(venv.core.x, state)


def test_the_vector_env_still_steps_int_float32_and_float64_actions(venv):
    for dtype in (np.int64, np.float32, np.float64):
        venv.step(np.zeros((venv.num_envs, 5), dtype))


@pytest.mark.parametrize(
    "n_episodes, words",
    [(10**9, r"n_episodes: the configuration would allocate"), (2.5, "n_episodes"), ("4", "n_episodes")],
)
def test_bad_episode_counts_are_refused_before_allocating(n_episodes, words):
    with pytest.raises(ValueError, match=words):
        FormationVecEnv("paper_wc1", n_episodes=n_episodes)


def test_a_bad_vector_seed_names_seed():
    with pytest.raises(ValueError, match=r"seed must be an integer"):
        FormationVecEnv("paper_wc1", n_episodes=1).seed("abc")


def test_the_vector_env_without_stable_baselines3_says_what_to_install():
    """It was a bare ModuleNotFoundError traceback from the module's import line."""
    code = (
        "import sys; sys.modules['stable_baselines3'] = None\n"
        "try:\n"
        "    import auv_marl.vector\n"
        "except ImportError as e:\n"
        "    print(type(e).__name__, '|', e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (
        r.stdout.strip()
        == "ImportError | auv_marl.vector needs stable-baselines3: pip install 'auv-marl[sb3]'"
    )


# ------------------------------------------------------------------ item 12: the other faces
@pytest.mark.parametrize(
    "action, words",
    [
        (np.zeros(5, complex), "real numbers, got complex128"),
        (np.array([0.1, 0, 0, 0, 1j]), "real numbers, got complex128"),
        (np.array(["a"] * 5), "real numbers"),
    ],
)
def test_the_parallel_face_refuses_complex_actions_as_the_vector_env_does(action, words):
    env = auv_marl.parallel_env("paper_wc1", max_cycles=5)
    env.reset(seed=0)
    acts = {a: np.zeros(5, np.float32) for a in env.agents}
    acts["auv_1"] = action
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"actions\['auv_1'\]: expected " + words):
            env.step(acts)


def test_the_central_gymnasium_face_refuses_complex_actions():
    """It cast to float32 with a ComplexWarning and stepped."""
    import gymnasium

    env = gymnasium.make("auv_marl/Formation-v1", scenario="paper_wc1", max_cycles=5).unwrapped
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"action: expected real numbers, got complex128"):
            env.step(np.zeros(env.action_space.shape, complex))
    assert env.par.time == 0.0


def _trap():
    """paper_wc1 ending auv_2's episode on collision at its first step (a sphere on its start)."""
    base = load_scenario("paper_wc1").replace(terminate_on_collision=True, duration=2.0)
    p2 = base.initial.positions[2]
    return base.replace(obstacles=(Sphere(center=(p2[0] + 0.55, p2[1], p2[2]), radius=0.4),))


def _play_aec(env, dead_action, stop_at_dead=False):
    env.reset(seed=1)
    good = np.r_[0.2, 0.0, 0.0, 0.0, 1.0].astype(np.float32)
    seen_dead = False
    for agent in env.agent_iter(max_iter=60):
        _, _, term, trunc, _ = env.last()
        if term or trunc:
            if agent == "auv_2" and term and not seen_dead:
                seen_dead = True
                if stop_at_dead:
                    return agent
                env.step(dead_action)
                continue
            env.step(None)
        else:
            env.step(good)
    return env.unwrapped.true_states


def test_an_aec_action_for_a_dead_agent_names_it_and_the_fix():
    """It was an AssertionError without a message from PettingZoo's parallel_to_aec."""
    env = auv_marl.env(_trap())
    assert _play_aec(env, None, stop_at_dead=True) == "auv_2"
    with pytest.raises(ValueError, match=r"'auv_2'.*no longer live.*step\(None\).*dead_actions='ignore'"):
        env.step(np.zeros(5, np.float32))
    env.step(None)  # the refused action left nothing behind: the convention's step goes on


def test_the_aec_dead_actions_option_drops_a_dead_agents_action():
    ignored = _play_aec(auv_marl.env(_trap(), dead_actions="ignore"), np.zeros(5, np.float32))
    twin = _play_aec(auv_marl.env(_trap()), None)
    np.testing.assert_array_equal(ignored, twin)
    with pytest.raises(ValueError, match="dead_actions"):
        auv_marl.env("paper_wc1", dead_actions="drop")
    assert auv_marl.raw_env("paper_wc1", dead_actions="ignore").dead_actions == "ignore"


# ------------------------------------------------------------------ the fuzz, a fixed slice
def test_a_fixed_slice_of_the_scenario_fuzz():
    """30 cases of ``python -m tests.fuzz_scenarios --seed 0`` (``make fuzz`` runs 500): each
    a ScenarioError or a scenario that resets and steps sanely, each within the 5 s cap (generous:
    cases take well under a second)."""
    from tests.fuzz_scenarios import run

    res = run(30, seed=0)
    assert res.failures == [], res.failures
    assert res.counts["scenario_error"] > 0 and res.counts["sane"] > 0, res.counts


def test_every_fuzz_outcome_kind_is_reachable_from_the_generator():
    from tests.fuzz_scenarios import generate

    logs = " ".join(" ".join(generate(0, i)[1]) for i in range(120))
    for kind in ("wrong_type", "huge", "tiny", "negative", "nonfinite", "deep", "unknown_key", "perturb"):
        assert kind in logs
    for kind in ("missing_key", "long_string", "huge_array", "bigint", "more_agents"):
        assert kind in logs
    for kind in ("random_bytes", "bytes_inserted", "truncated"):
        assert kind in logs
    assert generate(0, 7) == generate(0, 7)  # deterministic


# ---------------------------------------------------------------- method parameters (item 8)
def test_method_parameters_are_checked_by_key_type_and_range_through_the_api():
    """Through build/make_team: a misspelt key gets "did you mean", another method's key is named
    as such, a value of the wrong type, out of range or not finite is refused before anything is
    built, each naming the method and the key."""
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import build, make_team

    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout
    cases = [
        ("pd", {"pd.wnn": 1.0}, r"pd: unknown parameter 'pd\.wnn'.*did you mean 'pd\.wn'"),
        (
            "pd",
            {"etm.delta": 0.02},
            r"pd: unknown parameter 'etm\.delta' \(it is a parameter of other methods",
        ),
        ("pd", {"pd.wn": -5.0}, r"pd\.wn must be a finite number > 0"),
        ("pd", {"pd.wn": True}, r"pd: pd\.wn must be a number"),
        ("detm", {"apf.v_max": -1.0}, r"detm: apf\.v_max"),
        ("detm", {"etm.sigma": float("inf")}, r"detm: etm\.sigma"),
        ("detm", {"etm.sigma": float("nan")}, r"detm: etm\.sigma"),
    ]
    for method, params, words in cases:
        for make in (build, make_team):
            with pytest.raises(ValueError, match=words):
                make(method, sc, layout, params)


def test_the_cli_refuses_a_parameter_given_twice_and_one_its_method_does_not_take(tmp_path):
    """Before any episode runs, in one line: a key given twice, a misspelt key (with "did you mean")."""
    from .test_experiments import cli

    base = ("compare", "-s", "paper_wc1", "-m", "pd", "--seeds", 1, "--duration", 0.5, "-o", tmp_path)
    r = cli(*base, "-p", "pd.wn=1", "-p", "pd.wn=2")
    assert r.returncode == 2 and "'pd.wn' is given twice" in r.stderr and "Traceback" not in r.stderr
    r = cli(*base, "-p", "pd.wnn=1")
    assert r.returncode == 2 and "did you mean 'pd.wn'" in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.rglob("*.npz"))
