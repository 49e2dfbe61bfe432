"""What bad input gets, at every entry point: the reliability review's scenario gaps, the same
typed checks for the Python API as for TOML files, the allocation limit, and property-based
tests (hypothesis, derandomised so CI sees the same cases) over random actions and random
scenario perturbations."""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import auv_marl
from auv_marl import scenarios as scn
from auv_marl.scenarios import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from auv_marl.validation import MAX_ALLOCATION

PROPERTY = settings(
    derandomize=True,
    deadline=None,
    database=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow],
)


def _with(data: dict, dotted: str, value) -> dict:
    """A deep copy of a scenario dict with one dotted key set."""
    import copy

    out = copy.deepcopy(data)
    node = out
    *head, last = dotted.split(".")
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return out


WC1 = scenario_to_dict(load_scenario("paper_wc1"))


# ------------------------------------------------------------------ the review's scenario gaps
@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("obstacle_field.seed", -1, "obstacle_field.seed"),
        ("obstacle_field.low", [0.0, float("nan"), 0.0], "obstacle_field.low"),
        ("obstacle_field.high", [10.0, float("inf"), 10.0], "obstacle_field.high"),
        ("obstacle_field.radius_range", [0.5, float("inf")], "obstacle_field.radius_range"),
        ("initial.headings", [float("nan")] * 5, "initial.headings"),
        ("dt", 1e300, "duration"),  # no whole number of steps: refused, not an overflow to inf
        ("duration", 1e-9, "duration"),
        ("arena", 1.0, "initial.positions"),
        ("terminate_on_collision", "no", "terminate_on_collision"),
        ("substeps", True, "substeps"),
    ],
)
def test_scenario_gaps_are_refused_naming_the_key(key, value, words):
    with pytest.raises(ScenarioError, match=words.replace(".", r"\.")):
        scenario_from_dict(_with(WC1, key, value))


@pytest.mark.parametrize(
    ("key", "value"),
    [("obstacle_field.count", 10**9), ("channel.delay_steps", 10**6), ("channel.delay_jitter_steps", 10**7)],
)
def test_a_scenario_beyond_the_allocation_limit_is_refused_before_allocating(key, value):
    import tracemalloc

    data = _with(WC1, key, value)
    if key == "obstacle_field.count":
        data["obstacle_field"].setdefault("seed", 0)
    tracemalloc.start()
    try:
        with pytest.raises(ScenarioError, match=r"GiB limit") as e:
            scenario_from_dict(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert key.split(".")[0] in str(e.value)
    assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB allocated before refusing"


def test_a_large_but_sane_scenario_is_within_the_limit():
    sc = load_scenario("cluttered")
    assert sum(sc.allocation_estimate().values()) < MAX_ALLOCATION / 10
    long = scenario_from_dict(_with(WC1, "channel.delay_steps", 500))  # 10 s of delay: allowed
    assert long.channel.delay_steps == 500


@pytest.mark.parametrize(
    "payload",
    [
        b"\x00\x01\x02\xff\xfe binary",
        'name = "caf\xe9"\n'.encode("latin-1"),
        'name = "x"\n'.encode("utf-16"),
    ],
    ids=("binary", "latin-1", "utf-16"),
)
def test_files_that_are_not_utf8_are_a_scenario_error(tmp_path, payload):
    f = tmp_path / "bad.toml"
    f.write_bytes(payload)
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(f)


# ------------------------------------------------------------------ the Python API: the TOML path's types
def _leaf_paths(cls, prefix=""):
    """(dotted path, type) of every plain field under a dataclass (not into tagged unions)."""
    hints = typing.get_type_hints(cls, globalns=vars(sys.modules[cls.__module__]) | vars(scn))
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _leaf_paths(tp, f"{prefix}{f.name}.")
        elif typing.get_origin(tp) in (typing.Union, types.UnionType):
            continue  # reference, obstacles: their own classes check themselves (tests elsewhere)
        else:
            yield f"{prefix}{f.name}", tp


def _wrong_values(tp):
    origin = typing.get_origin(tp)
    if tp is float:
        return ["1.0", True, None, [1.0]]
    if tp is int:
        return [1.5, True, "1", None]
    if tp is bool:
        return ["no", 1, None]
    if tp is str:
        return [3, None, b"x"]
    if origin is tuple:
        return ["abc", 5, None]
    return []


def _set_path(sc, dotted: str, value):
    head, _, last = dotted.rpartition(".")
    if not head:
        return sc.replace(**{last: value})
    parts = head.split(".")
    objs = [sc]
    for p in parts:
        objs.append(getattr(objs[-1], p))
    new = dataclasses.replace(objs[-1], **{last: value})
    for obj, p in zip(reversed(objs[:-1]), reversed(parts)):
        new = obj.replace(**{p: new}) if obj is sc else dataclasses.replace(obj, **{p: new})
    return new


CASES = [(p, v) for p, tp in _leaf_paths(scn.Scenario) for v in _wrong_values(tp)]


def test_every_leaf_is_covered():
    paths = {p for p, _ in CASES}
    assert {
        "dt",
        "channel.loss_prob",
        "vehicle.mass",
        "terminate_on_collision",
        "obstacle_field.seed",
    } <= paths
    assert len(CASES) > 150


@pytest.mark.parametrize(("path", "value"), CASES, ids=[f"{p}={v!r}" for p, v in CASES])
def test_a_wrong_type_through_the_python_api_names_the_key(path, value):
    sc = load_scenario("paper_wc1")
    with pytest.raises(ValueError) as e:  # ScenarioError is a ValueError; never TypeError/AttributeError
        _set_path(sc, path, value)
    assert path.rpartition(".")[2] in str(e.value), str(e.value)


def test_replace_with_an_unknown_key_names_it():
    with pytest.raises(ScenarioError, match=r"scenario\.dtt: unknown key"):
        load_scenario("paper_wc1").replace(dtt=0.1)


# ------------------------------------------------------------------ properties
_FIELDS = {
    "dt": st.sampled_from([0.01, 0.02, 0.05, 0.1]),
    "substeps": st.integers(1, 4),
    "channel.loss_prob": st.floats(0.0, 0.95),
    "channel.delay_steps": st.integers(0, 20),
    "channel.delay_jitter_steps": st.integers(0, 5),
    "channel.graph": st.sampled_from(["leader", "leader+neighbours", "all"]),
    "channel.max_range": st.floats(1.0, 200.0),
    "current.speed_std": st.floats(0.0, 0.2),
    "noise.position": st.floats(0.0, 0.1),
    "force.noise": st.lists(st.floats(0.0, 0.05), min_size=6, max_size=6),
    "mismatch.mass": st.floats(-0.5, 0.5),
    "action_mode": st.sampled_from(["moment", "heading"]),
    "observation.neighbours": st.integers(0, 6),
    "observation.obstacles": st.integers(0, 6),
}


@st.composite
def perturbed_scenarios(draw):
    data = scenario_to_dict(load_scenario(draw(st.sampled_from(["paper_wc1", "obstacles", "cluttered"]))))
    keys = draw(st.lists(st.sampled_from(sorted(_FIELDS)), max_size=5, unique=True))
    for k in keys:
        data = _with(data, k, draw(_FIELDS[k]))
    data["duration"] = data["dt"] * draw(st.integers(3, 12))
    return scenario_from_dict(data)


_action = st.lists(
    st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([-1.0, 1.0, 0.0, 1e-300])),
    min_size=5,
    max_size=5,
)


def _roll(sc, seed, actions):
    env = auv_marl.parallel_env(sc)
    obs, infos = env.reset(seed=seed)
    space = env.observation_space("auv_0")
    seen = [obs]
    for a in actions:
        if not env.agents:
            break
        obs, rew, term, trunc, infos = env.step({name: np.array(a, np.float32) for name in env.agents})
        for name, o in obs.items():
            assert space.contains(o), name
            assert math.isfinite(rew[name]), name
            assert math.isfinite(infos[name]["clearance"]) or infos[name]["clearance"] == math.inf
        seen.append(obs)
    return seen


@PROPERTY
@given(
    sc=perturbed_scenarios(),
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(_action, min_size=1, max_size=12),
)
def test_random_actions_on_perturbed_scenarios_keep_the_env_sane_and_replayable(sc, seed, actions):
    first, again = _roll(sc, seed, actions), _roll(sc, seed, actions)
    assert len(first) == len(again)
    for a, b in zip(first, again):  # the same seed and actions replay bit for bit
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


_junk = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
    st.lists(st.floats(allow_nan=True), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)
_paths = sorted({p for p, _ in CASES} | {"reference.kind", "reference.velocity", "obstacles", "bogus"})


@PROPERTY
@given(changes=st.dictionaries(st.sampled_from(_paths), _junk, min_size=1, max_size=4))
def test_random_junk_in_a_scenario_file_is_a_scenario_error_or_loads(changes):
    data = WC1
    for k, v in changes.items():
        data = _with(data, k, v)
    try:
        sc = scenario_from_dict(data)
    except ScenarioError:
        return
    assert sc.steps >= 1 and sc.n_agents >= 1  # accepted: then it is a sane scenario
    auv_marl.parallel_env(sc).reset(seed=0)
