"""Tests of the scenario tree: presets, the TOML round trip, strict loading, the paper's set-up."""

from __future__ import annotations

import copy
import math
import re
import tomllib

import numpy as np
import pytest
import tomli_w

from auv_marl.channel import ChannelConfig
from auv_marl.disturbances import CompositeForce, OceanCurrent, SensorNoise
from auv_marl.obstacles import Cylinder, Sphere, signed_distance
from auv_marl.reference import Helix, Line, Sinusoid, Waypoints, max_speed
from auv_marl.scenarios import (
    PRESETS,
    SCENARIO_DIR,
    Formation,
    Initial,
    Mismatch,
    ObservationConfig,
    ObstacleField,
    RewardWeights,
    Scenario,
    ScenarioError,
    list_scenarios,
    load_scenario,
    save_scenario,
    scenario_from_dict,
    scenario_to_dict,
)


def preset_dict(name: str = "paper_wc1") -> dict:
    return scenario_to_dict(load_scenario(name))


def write(tmp_path, data: dict, name: str = "s.toml"):
    path = tmp_path / name
    path.write_text(tomli_w.dumps(data))
    return path


def raises_naming(tmp_path, data: dict, *fragments: str):
    """Loading `data` (from a file and from the dict) raises a ScenarioError naming every fragment."""
    with pytest.raises(ScenarioError) as from_file:
        load_scenario(write(tmp_path, data))
    with pytest.raises(ScenarioError) as from_dict:
        scenario_from_dict(copy.deepcopy(data))
    for err in (from_file, from_dict):
        for frag in fragments:
            assert frag in str(err.value), f"{frag!r} not in {str(err.value)!r}"
    return str(from_file.value)


# ---------------------------------------------------------------------------------------- presets
@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_loads(name):
    sc = load_scenario(name)
    assert isinstance(sc, Scenario) and sc.name == name
    assert sc.n_agents >= 1 and sc.steps == round(sc.duration / sc.dt)
    assert load_scenario(SCENARIO_DIR / f"{name}.toml") == sc  # by path too
    assert load_scenario(str(SCENARIO_DIR / f"{name}.toml")) == sc


def test_presets_are_exactly_the_scenario_files():
    files = {p.stem for p in SCENARIO_DIR.glob("*.toml")}
    assert files, f"no scenario files in {SCENARIO_DIR}"
    assert len(set(PRESETS)) == len(PRESETS), "a preset is registered twice"
    unregistered, missing = files - set(PRESETS), set(PRESETS) - files
    assert not unregistered, f"scenario files not registered in PRESETS: {sorted(unregistered)}"
    assert not missing, f"PRESETS without a file: {sorted(missing)}"


def test_list_scenarios_describes_every_preset():
    listed = list_scenarios()
    assert list(listed) == list(PRESETS)
    for name, desc in listed.items():
        assert isinstance(desc, str) and desc.strip(), f"{name} has no description"
        assert desc == load_scenario(name).description


def test_unknown_preset_lists_the_valid_names():
    with pytest.raises(ScenarioError, match="paper_wc3") as err:
        load_scenario("paper_wc3")
    for name in PRESETS:
        assert name in str(err.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("dt = = 0.02\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_overrides():
    sc = load_scenario("paper_wc1", duration=10.0, terminate_on_collision=True)
    assert sc.steps == 500 and sc.terminate_on_collision
    assert sc.replace(duration=50.0, terminate_on_collision=False) == load_scenario("paper_wc1")
    with pytest.raises(ScenarioError, match=re.escape("scenario.durration")):
        load_scenario("paper_wc1", durration=10.0)
    with pytest.raises(ScenarioError, match=re.escape("scenario.duration")):
        load_scenario("paper_wc1", duration=10.01)


# ---------------------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("name", PRESETS)
def test_preset_toml_round_trip(name, tmp_path):
    sc = load_scenario(name)
    path = save_scenario(sc, tmp_path / f"{name}.toml")
    back = load_scenario(path)
    assert back == sc
    assert back.obstacle_set() == sc.obstacle_set()
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    # and a second trip writes the same file
    assert save_scenario(back, tmp_path / "again.toml").read_text() == path.read_text()


REFERENCES = {
    "line": Line(start=(0.0, 0.0, 4.0), velocity=(0.2, -0.1, 0.01)),
    "sinusoid": Sinusoid(
        start=(1.0, 2.0, 5.0), velocity=(0.25, 0.0, 0.0), amplitude=(0.0, 1.5, 0.5), period=40.0, phase=0.3
    ),
    "helix": Helix(center=(0.0, 10.0, 5.0), radius=10.0, period=200.0, climb_rate=-0.01, phase=-math.pi / 2),
    "waypoints": Waypoints(points=((0.0, 0.0, 5.0), (5.0, 3.0, 6.0), (10.0, 0.0, 5.5)), speed=0.3),
}


def custom_scenario(reference) -> Scenario:
    return Scenario(
        name="custom_rt",
        description="every feature",
        dt=0.05,
        duration=20.0,
        substeps=2,
        mismatch=Mismatch(mass=0.2, added_mass=-0.1, damping=0.3),
        initial=Initial(
            positions=((0.0, 0.0, 5.0), (-2.0, 2.0, 5.0), (-2.0, -2.0, 5.5)), headings=(0.0, 0.1, -0.1)
        ),
        formation=Formation(offsets=((-2.0, 2.0, 0.0), (-2.0, -2.0, 0.5)), rotate_with_leader=True),
        reference=reference,
        obstacles=(Sphere(center=(20.0, 20.0, 5.0), radius=1.5), Cylinder(center=(-20.0, 15.0), radius=0.7)),
        obstacle_field=ObstacleField(
            count=3,
            seed=4,
            low=(30.0, 30.0, 2.0),
            high=(50.0, 50.0, 8.0),
            radius_range=(0.5, 1.0),
            cylinder_fraction=0.5,
            path_margin=1.0,
        ),
        current=OceanCurrent(
            velocity=(0.1, 0.0, 0.01), speed_std=0.02, direction_std=0.1, time_constant=15.0
        ),
        force=CompositeForce(
            amplitude=(0.1,) * 6, components=2, frequency_range=(0.05, 0.1), noise=(0.01,) * 6
        ),
        noise=SensorNoise(position=0.01, attitude=0.001, linear_velocity=0.02, angular_velocity=0.003),
        channel=ChannelConfig(
            delay_steps=1, delay_jitter_steps=2, loss_prob=0.2, max_range=40.0, graph="all"
        ),
        reward=RewardWeights(
            z1=2.0, z2=0.1, effort=0.0, trigger_price=0.05, collision=5.0, barrier=0.5, safe_distance=2.0
        ),
        observation=ObservationConfig(
            preview_points=5, preview_dt=0.5, neighbours=2, obstacles=3, sensor_range=10.0
        ),
        arena=200.0,
        terminate_on_collision=True,
    )


@pytest.mark.parametrize("kind", list(REFERENCES))
def test_custom_scenario_round_trip(kind, tmp_path):
    sc = custom_scenario(REFERENCES[kind])
    path = save_scenario(sc, tmp_path / "custom.toml")
    raw = tomllib.loads(path.read_text())
    assert raw["reference"]["kind"] == kind
    assert [o["kind"] for o in raw["obstacles"]] == ["sphere", "cylinder"]
    assert raw["formation"]["rotate_with_leader"] is True
    back = load_scenario(path)
    assert back == sc
    assert type(back.reference) is type(sc.reference)
    assert back.formation.rotate_with_leader is True
    assert back.obstacle_set() == sc.obstacle_set() and len(back.obstacle_set()) == 5
    t = np.linspace(0.0, sc.duration, 11)
    for a, b in zip(back.reference.evaluate(t), sc.reference.evaluate(t)):
        assert np.array_equal(a, b)


def test_equality_is_meaningful():
    """The round-trip tests compare with ==; make sure == notices a change deep in the tree."""
    sc = load_scenario("paper_wc1")
    assert sc != sc.replace(dt=0.01)
    assert sc != sc.replace(current=OceanCurrent(velocity=(0.05, 0.08, 0.001)))
    assert sc != sc.replace(formation=Formation(offsets=sc.formation.offsets, rotate_with_leader=True))


# ---------------------------------------------------------------------------------------- strictness
def test_unknown_top_level_key(tmp_path):
    data = preset_dict()
    data["durration"] = 50.0
    msg = raises_naming(tmp_path, data, "scenario.durration")
    assert "duration" in msg  # lists the valid keys


def test_unknown_nested_key(tmp_path):
    data = preset_dict()
    data["current"]["sped_std"] = 0.1
    msg = raises_naming(tmp_path, data, "scenario.current.sped_std")
    assert "speed_std" in msg


def test_unknown_key_in_the_toml_text(tmp_path):
    text = (SCENARIO_DIR / "paper_wc1.toml").read_text()
    path = tmp_path / "typo.toml"
    path.write_text(text.replace("[current]\n", "[current]\nsped_std = 0.1\n"))
    with pytest.raises(ScenarioError, match=re.escape("scenario.current.sped_std")):
        load_scenario(path)


@pytest.mark.parametrize(
    "where, key",
    [
        (("reward",), "wieght"),
        (("channel",), "loss"),
        (("reference",), "amplitud"),
        (("observation",), "previews"),
        (("initial",), "position"),
        (("force",), "amplitudes"),
        (("vehicle",), "mas"),
    ],
)
def test_unknown_key_anywhere_is_named(where, key, tmp_path):
    data = preset_dict()
    table = data
    for w in where:
        table = table[w]
    table[key] = 1.0
    raises_naming(tmp_path, data, "scenario." + ".".join(where) + "." + key)


def test_unknown_key_in_an_obstacle(tmp_path):
    data = preset_dict("obstacles")
    data["obstacles"][1]["radiuss"] = 1.0
    raises_naming(tmp_path, data, "scenario.obstacles[1].radiuss")


@pytest.mark.parametrize(
    "path, value, fragment",
    [
        (("dt",), "0.02", "scenario.dt"),
        (("dt",), True, "scenario.dt"),
        (("substeps",), 1.0, "scenario.substeps"),
        (("substeps",), True, "scenario.substeps"),
        (("duration",), "long", "scenario.duration"),
        (("reward", "z1"), True, "scenario.reward.z1"),
        (("current", "speed_std"), False, "scenario.current.speed_std"),
        (("terminate_on_collision",), 1, "scenario.terminate_on_collision"),
        (("name",), 3, "scenario.name"),
        (("observation", "neighbours"), 2.5, "scenario.observation.neighbours"),
        (("initial", "positions"), [[0.0, 22.0]], "scenario.initial.positions[0]"),
        (("current",), 0.1, "scenario.current"),
        (("reference", "period"), "50", "scenario.reference.period"),
    ],
)
def test_wrong_types_name_the_key(path, value, fragment, tmp_path):
    data = preset_dict()
    table = data
    for p in path[:-1]:
        table = table[p]
    table[path[-1]] = value
    raises_naming(tmp_path, data, fragment)


@pytest.mark.parametrize(
    "change, fragments",
    [
        (lambda d: d.update(dt=0.0), ("scenario.dt",)),
        (lambda d: d.update(dt=-0.02), ("scenario.dt",)),
        (lambda d: d.update(dt=math.nan), ("scenario.dt",)),
        (lambda d: d.update(duration=50.01), ("scenario.duration", "dt")),
        (lambda d: d.update(duration=0.0), ("scenario.duration",)),
        (lambda d: d.update(substeps=0), ("scenario.substeps",)),
        (lambda d: d.update(arena=-1.0), ("scenario.arena",)),
        (
            lambda d: d["formation"].update(offsets=d["formation"]["offsets"][:3]),
            ("scenario.formation.offsets", "5", "4"),
        ),
        (
            lambda d: d["initial"].update(positions=d["initial"]["positions"][:4]),
            ("scenario.formation.offsets",),
        ),
        (lambda d: d["initial"].update(headings=[0.0, 0.0]), ("scenario.initial.headings",)),
        (lambda d: d["initial"].update(positions=[]), ("scenario.initial.positions",)),
        (lambda d: d["channel"].update(loss_prob=1.0), ("scenario.channel", "loss_prob")),
        (lambda d: d["channel"].update(loss_prob=1.5), ("scenario.channel", "loss_prob")),
        (lambda d: d["channel"].update(graph="mesh"), ("scenario.channel", "graph")),
        (lambda d: d["reward"].update(trigger_price=-0.01), ("scenario.reward.trigger_price",)),
        (lambda d: d["reward"].update(safe_distance=0.0), ("scenario.reward.safe_distance",)),
        (lambda d: d["mismatch"].update(mass=-1.0), ("scenario.mismatch.mass",)),
        (lambda d: d["current"].update(speed_std=-0.1), ("scenario.current", "speed_std")),
        (lambda d: d["observation"].update(preview_points=-1), ("scenario.observation.preview_points",)),
        (lambda d: d["reference"].update(period=0.0), ("scenario.reference", "period")),
        (lambda d: d["obstacle_field"].update(count=-2), ("scenario.obstacle_field.count",)),
    ],
)
def test_impossible_values_name_the_key(change, fragments, tmp_path):
    data = preset_dict()
    change(data)
    raises_naming(tmp_path, data, *fragments)


@pytest.mark.parametrize("kind", ["sphere", "cylinder"])
def test_negative_obstacle_radius(kind, tmp_path):
    data = preset_dict("obstacles")
    idx = next(i for i, o in enumerate(data["obstacles"]) if o["kind"] == kind)
    data["obstacles"][idx]["radius"] = -1.0
    raises_naming(tmp_path, data, f"scenario.obstacles[{idx}]", "radius")


def test_unknown_obstacle_kind_lists_the_valid_kinds(tmp_path):
    data = preset_dict("obstacles")
    data["obstacles"][0]["kind"] = "cube"
    raises_naming(tmp_path, data, "scenario.obstacles[0].kind", "cube", "sphere", "cylinder")


def test_unknown_reference_kind_lists_the_valid_kinds(tmp_path):
    data = preset_dict()
    data["reference"]["kind"] = "spiral"
    raises_naming(
        tmp_path, data, "scenario.reference.kind", "spiral", "line", "sinusoid", "helix", "waypoints"
    )
    del data["reference"]["kind"]
    raises_naming(tmp_path, data, "scenario.reference.kind", "line", "sinusoid", "helix", "waypoints")


def test_reference_fields_are_checked_against_their_kind(tmp_path):
    data = preset_dict()
    data["reference"]["kind"] = "line"  # a sinusoid's fields under kind = "line"
    raises_naming(tmp_path, data, "scenario.reference.")


# ---------------------------------------------------------------------------------------- paper set-up
def test_paper_wc1_matches_the_paper():
    sc = load_scenario("paper_wc1")
    assert sc.n_agents == 5
    pos = np.asarray(sc.initial.positions)
    np.testing.assert_array_equal(pos[:, :2], [[0, 22], [0, 19], [0, 16], [0, 6], [0, 1]])
    assert sc.dt == 0.02 and sc.steps == 2500 and sc.duration == 50.0
    assert max_speed(sc.reference, sc.duration) <= 0.37
    assert len(sc.formation.offsets) == 4


@pytest.mark.parametrize("name", ["paper_wc1", "paper_wc2"])
def test_paper_reference_speed(name):
    sc = load_scenario(name)
    t = np.linspace(0.0, sc.duration, 5001)
    speed = np.linalg.norm(sc.reference.evaluate(t)[1], axis=-1)
    assert speed.max() <= 0.37
    assert max_speed(sc.reference, sc.duration) == pytest.approx(speed.max(), rel=1e-3)


def test_paper_wc2_shares_wc1_layout_and_is_harsher():
    wc1, wc2 = load_scenario("paper_wc1"), load_scenario("paper_wc2")
    assert wc2.initial == wc1.initial and wc2.formation == wc1.formation and wc2.reference == wc1.reference
    assert wc2.dt == wc1.dt and wc2.steps == wc1.steps
    assert wc2.mismatch.mass > wc1.mismatch.mass
    assert min(b - a for a, b in zip(wc1.force.amplitude, wc2.force.amplitude)) >= 0
    assert wc2.noise.active and not wc1.noise.active and wc2.current.varying


def test_cluttered_field_is_deterministic_and_keeps_clear():
    sc = load_scenario("cluttered")
    of = sc.obstacle_field
    assert of.count > 0
    ob = sc.obstacle_set()
    assert len(ob) == len(sc.obstacles) + of.count
    assert ob == sc.obstacle_set() == load_scenario("cluttered").obstacle_set()
    assert 0 < (ob.kind == 1).sum() < len(ob)  # both kinds present
    assert np.all(ob.radius >= of.radius_range[0]) and np.all(ob.radius <= of.radius_range[1])
    sph = ob.kind == 0
    assert np.all(ob.center[:, :2] >= np.asarray(of.low)[:2]) and np.all(
        ob.center[:, :2] <= np.asarray(of.high)[:2]
    )
    assert np.all(ob.center[sph, 2] >= of.low[2]) and np.all(ob.center[sph, 2] <= of.high[2])
    # the leader's reference path, sampled densely, and every start keep the margin
    t = np.linspace(0.0, sc.duration, 10_001)
    path = sc.reference.evaluate(t)[0]
    assert signed_distance(path, ob).min() >= of.path_margin - 1e-3
    starts = np.asarray(sc.initial.positions, dtype=float)
    assert signed_distance(starts, ob).min() >= of.path_margin
    # a different seed gives a different field
    other = sc.replace(obstacle_field=ObstacleField(**{**of.__dict__, "seed": of.seed + 1}))
    assert other.obstacle_set() != ob


def test_a_crowded_field_still_keeps_the_starts_and_the_path_clear():
    """A field whose box covers the start line: the clearance rule, not luck, keeps the margin."""
    sc = load_scenario("cluttered")
    of = ObstacleField(
        count=25,
        seed=1,
        low=(-4.0, -1.0, 3.0),
        high=(4.0, 25.0, 7.0),
        radius_range=(0.3, 0.8),
        cylinder_fraction=0.4,
        path_margin=1.5,
    )
    crowded = sc.replace(obstacle_field=of)
    ob = crowded.obstacle_set()
    assert len(ob) == 25 and ob == crowded.obstacle_set()
    starts = np.asarray(sc.initial.positions, dtype=float)
    assert signed_distance(starts, ob).min() >= of.path_margin
    t = np.linspace(0.0, sc.duration, 10_001)
    assert signed_distance(sc.reference.evaluate(t)[0], ob).min() >= of.path_margin - 1e-3


@pytest.mark.parametrize("change", ["swap_box", "negative_margin"])
def test_impossible_obstacle_field_is_a_scenario_error(change, tmp_path):
    data = preset_dict("cluttered")
    of = data["obstacle_field"]
    if change == "swap_box":
        of["low"], of["high"] = of["high"], of["low"]
    else:
        of["path_margin"] = -1.0
    raises_naming(tmp_path, data, "scenario.obstacle_field")


def test_the_trigger_price_is_one_type():
    """:class:`~auv_marl.TriggerPrice` checks itself, prints its short form and its folder label,
    and reads both back; the stored forms (a scenario's reward, a distribution) hold a plain float."""
    import pickle

    from auv_marl import TriggerPrice
    from auv_marl.distributions import ScenarioDistribution

    p = TriggerPrice(0.003)
    assert isinstance(p, float) and p == 0.003 and str(p) == "0.003" and f"{p}" == "0.003"
    assert p.label == "@trigger0.003" and repr(p) == "TriggerPrice(0.003)"
    for text in ("0.003", " 0.003 ", "@trigger0.003", "rl_trigger@trigger0.003", 0.003, p):
        assert TriggerPrice.parse(text) == p
    assert str(TriggerPrice(1.0)) == "1" and TriggerPrice(1.0).label == "@trigger1"  # as :g named them
    assert str(TriggerPrice(0.0123456789)) == "0.0123456789"  # exact where :g would round
    assert str(TriggerPrice(-0.0)) == "0" and TriggerPrice.optional(None) is None
    assert pickle.loads(pickle.dumps(p)) == p and type(pickle.loads(pickle.dumps(p))) is TriggerPrice
    for bad in (-0.01, math.inf, math.nan, True, None, "x", "@trigger", "-1", [0.1]):
        with pytest.raises(ValueError, match="trigger_price"):
            TriggerPrice.parse(bad)
    d = ScenarioDistribution(name="x", description="", base="paper_wc1", trigger_price=p)
    assert type(d.trigger_price) is float and d.template().reward.trigger_price == 0.003
    with pytest.raises(ScenarioError, match=r"distribution\.trigger_price: a finite number >= 0"):
        ScenarioDistribution(name="x", description="", base="paper_wc1", trigger_price=-1.0)


def test_the_reward_s_trigger_price_reads_its_older_key_too():
    """``[reward] trigger_price`` is the key; ``trigger``, its older spelling, is still read (never
    written), and a table giving both is refused."""
    data = scenario_to_dict(load_scenario("paper_wc1"))
    assert "trigger_price" in data["reward"] and "trigger" not in data["reward"]
    data["reward"]["trigger"] = data["reward"].pop("trigger_price") + 0.02
    assert scenario_from_dict(copy.deepcopy(data)).reward.trigger_price == 0.03
    data["reward"]["trigger_price"] = 0.03
    with pytest.raises(ScenarioError, match=r"scenario\.reward\.trigger: the older spelling"):
        scenario_from_dict(data)
