from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from auv_marl.obstacles import (
    CYLINDER,
    SPHERE,
    Cylinder,
    ObstacleSet,
    Sphere,
    clearance,
    gradient,
    min_separation,
    nearest,
    random_field,
    signed_distance,
    vehicle_separation,
)


@pytest.fixture
def mixed() -> ObstacleSet:
    return ObstacleSet.from_shapes(
        [Sphere((1.0, 2.0, 3.0), 2.0), Cylinder((-4.0, 0.0), 1.5), Sphere((10.0, -3.0, 20.0), 0.5)]
    )


# ---------------------------------------------------------------- shapes and packing


def test_shapes_convert_lists_to_float_tuples():
    s, c = Sphere([1, 2, 3], 2), Cylinder([4, 5], 1)
    assert s.center == (1.0, 2.0, 3.0) and type(s.center) is tuple and type(s.center[0]) is float
    assert c.center == (4.0, 5.0) and type(c.center) is tuple and type(c.radius) is float


def test_from_shapes_packs_arrays(mixed):
    assert len(mixed) == 3
    assert mixed.kind.dtype == np.int8 and mixed.kind.tolist() == [SPHERE, CYLINDER, SPHERE]
    np.testing.assert_array_equal(mixed.center, [[1, 2, 3], [-4, 0, 0], [10, -3, 20]])
    np.testing.assert_array_equal(mixed.radius, [2.0, 1.5, 0.5])


def test_shapes_round_trip(mixed):
    shapes = mixed.shapes()
    assert shapes == (Sphere((1, 2, 3), 2), Cylinder((-4, 0), 1.5), Sphere((10, -3, 20), 0.5))
    assert ObstacleSet.from_shapes(shapes) == mixed


def test_empty_set():
    empty = ObstacleSet.empty()
    assert len(empty) == 0 and empty.center.shape == (0, 3) and empty.shapes() == ()
    assert ObstacleSet.from_shapes([]) == empty


def test_set_copies_inputs_and_is_read_only():
    kind, center, radius = np.array([1]), np.array([[1.0, 2.0, 7.0]]), np.array([3.0])
    obs = ObstacleSet(kind, center, radius)
    assert obs.center[0, 2] == 0.0  # cylinder z is dropped ...
    assert center[0, 2] == 7.0  # ... without touching the caller's array
    center[0, 0] = radius[0] = 99.0
    assert obs.center[0, 0] == 1.0 and obs.radius[0] == 3.0
    with pytest.raises(ValueError):
        obs.radius[0] = 1.0


def test_pickle_round_trip(mixed):
    back = pickle.loads(pickle.dumps(mixed))
    assert back == mixed and not back.center.flags.writeable
    pts = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    np.testing.assert_array_equal(signed_distance(pts, back), signed_distance(pts, mixed))
    s = Sphere((1, 2, 3), 4)
    assert pickle.loads(pickle.dumps(s)) == s


def test_equality_detects_differences(mixed):
    other = ObstacleSet.from_shapes([Sphere((1, 2, 3), 2), Cylinder((-4, 0), 1.5), Sphere((10, -3, 20), 0.6)])
    assert other != mixed


# ---------------------------------------------------------------- signed distance


def test_sphere_signed_distance_analytic():
    obs = ObstacleSet.from_shapes([Sphere((1.0, 2.0, 3.0), 2.0)])
    pts = np.array([[1, 2, 3], [1, 2, 4], [3, 2, 3], [1, 2, 6], [4, 6, 3]], dtype=float)
    np.testing.assert_allclose(signed_distance(pts, obs)[:, 0], [-2.0, -1.0, 0.0, 1.0, 3.0], atol=1e-12)


def test_cylinder_signed_distance_ignores_depth():
    obs = ObstacleSet.from_shapes([Cylinder((1.0, 2.0), 1.5)])
    pts = np.array([[1, 2, 100], [1, 2.5, -3], [2.5, 2, 0], [4, 6, -50], [4, 6, 50]], dtype=float)
    np.testing.assert_allclose(signed_distance(pts, obs)[:, 0], [-1.5, -1.0, 0.0, 3.5, 3.5], atol=1e-12)


def test_signed_distance_columns_follow_obstacle_order(mixed):
    d = signed_distance(np.array([1.0, 2.0, 3.0]), mixed)
    assert d.shape == (3,)
    np.testing.assert_allclose(d, [-2.0, math.hypot(5, 2) - 1.5, math.sqrt(81 + 25 + 289) - 0.5])


def test_gradient_matches_finite_differences(mixed):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-12.0, 22.0, size=(50, 3))
    h = 1e-6
    fd = np.stack(
        [
            (signed_distance(pts + h * e, mixed) - signed_distance(pts - h * e, mixed)) / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    g = gradient(pts, mixed)
    assert g.shape == (50, 3, 3)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0)
    assert np.all(g[:, 1, 2] == 0.0)  # cylinder normals are horizontal


def test_gradient_at_centre_is_plus_x():
    obs = ObstacleSet.from_shapes([Sphere((1, 2, 3), 1), Cylinder((5, 5), 1)])
    g = gradient(np.array([[1.0, 2.0, 3.0], [5.0, 5.0, -7.0]]), obs)
    np.testing.assert_array_equal(g[0, 0], [1, 0, 0])
    np.testing.assert_array_equal(g[1, 1], [1, 0, 0])


def test_broadcasting_matches_point_loop(mixed):
    pts = np.random.default_rng(1).normal(0.0, 8.0, size=(4, 5, 3))
    sd, g, c = signed_distance(pts, mixed), gradient(pts, mixed), clearance(pts, 0.3, mixed)
    assert sd.shape == (4, 5, 3) and g.shape == (4, 5, 3, 3) and c.shape == (4, 5)
    for b in range(4):
        for i in range(5):
            np.testing.assert_array_equal(sd[b, i], signed_distance(pts[b, i], mixed))
            np.testing.assert_array_equal(g[b, i], gradient(pts[b, i], mixed))
            assert c[b, i] == clearance(pts[b, i], 0.3, mixed)


def test_inputs_are_not_mutated(mixed):
    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    before = pts.copy()
    (
        signed_distance(pts, mixed),
        gradient(pts, mixed),
        vehicle_separation(pts, 0.5),
        nearest(pts, mixed, 2, 50.0),
    )
    np.testing.assert_array_equal(pts, before)


# ---------------------------------------------------------------- clearance and separation


def test_clearance_analytic(mixed):
    # nearest surface is the cylinder: 3 m from its axis minus 1.5 m radius
    c = clearance(np.array([[-1.0, 0.0, 0.0], [-4.0, 10.0, 0.0]]), 0.25, mixed)
    np.testing.assert_allclose(c, [1.5 - 0.25, np.linalg.norm([5, 8, 3]) - 2.0 - 0.25])


def test_clearance_without_obstacles_is_inf():
    c = clearance(np.zeros((2, 4, 3)), 0.5, ObstacleSet.empty())
    assert c.shape == (2, 4) and np.all(np.isinf(c)) and np.all(c > 0)


def test_vehicle_separation_analytic():
    pts = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    sep = vehicle_separation(pts, 0.5)
    expected = np.array([[np.inf, 2.0, 3.0], [2.0, np.inf, 4.0], [3.0, 4.0, np.inf]])
    np.testing.assert_allclose(sep, expected)
    np.testing.assert_array_equal(sep, sep.T)
    np.testing.assert_allclose(min_separation(pts, 0.5), [2.0, 2.0, 3.0])


def test_separation_batched_and_single_vehicle():
    pts = np.random.default_rng(2).normal(size=(3, 4, 3))
    sep = vehicle_separation(pts, 0.1)
    assert sep.shape == (3, 4, 4)
    for b in range(3):
        np.testing.assert_array_equal(sep[b], vehicle_separation(pts[b], 0.1))
        assert np.all(np.isinf(np.diag(sep[b])))
    np.testing.assert_array_equal(min_separation(np.zeros((1, 3)), 0.5), [np.inf])


# ---------------------------------------------------------------- nearest


@pytest.fixture
def row() -> ObstacleSet:
    # unit spheres on the x axis at 10, 4, 7, 2: signed distances from the origin 9, 3, 6, 1
    return ObstacleSet.from_shapes([Sphere((x, 0.0, 0.0), 1.0) for x in (10.0, 4.0, 7.0, 2.0)])


def test_nearest_sorted_ascending(row):
    idx, valid, dist = nearest(np.zeros((1, 3)), row, 3, 100.0)
    assert idx.tolist() == [[3, 1, 2]] and valid.all()
    np.testing.assert_allclose(dist, [[1.0, 3.0, 6.0]])


def test_nearest_range_cut_and_padding(row):
    idx, valid, dist = nearest(np.zeros((1, 3)), row, 4, 5.0)
    assert idx.tolist() == [[3, 1, 0, 0]] and valid.tolist() == [[True, True, False, False]]
    np.testing.assert_allclose(dist, [[1.0, 3.0, 5.0, 5.0]])
    # range is inclusive
    assert nearest(np.zeros((1, 3)), row, 4, 6.0)[1].sum() == 3


def test_nearest_k_larger_than_n(row):
    idx, valid, dist = nearest(np.zeros((2, 3)), row, 6, 100.0)
    assert idx.shape == valid.shape == dist.shape == (2, 6)
    assert idx[0].tolist() == [3, 1, 2, 0, 0, 0] and valid[0].tolist() == [True] * 4 + [False] * 2
    np.testing.assert_allclose(dist[0], [1.0, 3.0, 6.0, 9.0, 100.0, 100.0])


def test_nearest_without_obstacles():
    idx, valid, dist = nearest(np.zeros((3, 3)), ObstacleSet.empty(), 2, 20.0)
    assert idx.shape == (3, 2) and np.issubdtype(idx.dtype, np.integer)
    assert not valid.any() and np.all(idx == 0) and np.all(dist == 20.0)


def test_nearest_matches_brute_force():
    rng = np.random.default_rng(3)
    obs = random_field(rng, 30, (-50, -50, 0), (50, 50, 40), (0.5, 3.0), 0.3)
    pts = rng.uniform(-50, 50, size=(20, 3))
    k, reach = 5, 30.0
    idx, valid, dist = nearest(pts, obs, k, reach)
    sd = signed_distance(pts, obs)
    for i in range(len(pts)):
        order = np.argsort(sd[i])[:k]
        ok = sd[i, order] <= reach
        assert valid[i].tolist() == ok.tolist()
        assert idx[i, ok].tolist() == order[ok].tolist()
        np.testing.assert_array_equal(dist[i], np.where(ok, sd[i, order], reach))


# ---------------------------------------------------------------- random field


def _overlaps(obs: ObstacleSet) -> bool:
    for i in range(len(obs)):
        for j in range(i):
            d = obs.center[i] - obs.center[j]
            if CYLINDER in (obs.kind[i], obs.kind[j]):
                d = d[:2]
            if np.linalg.norm(d) < obs.radius[i] + obs.radius[j]:
                return True
    return False


FIELD = dict(
    count=25, low=(0.0, -40.0, 5.0), high=(120.0, 40.0, 60.0), radius_range=(1.0, 4.0), cylinder_fraction=0.4
)


def test_random_field_deterministic_per_seed():
    a = random_field(np.random.default_rng(7), **FIELD)
    b = random_field(np.random.default_rng(7), **FIELD)
    c = random_field(np.random.default_rng(8), **FIELD)
    assert a == b and a != c and len(a) == 25


def test_random_field_respects_bounds_margins_and_overlap():
    path = np.stack([np.linspace(0, 120, 400), np.zeros(400), np.full(400, 20.0)], axis=-1)
    starts = np.array([[0.0, -5.0, 20.0], [0.0, 5.0, 20.0]])
    obs = random_field(np.random.default_rng(11), keep_clear=[(path, 6.0), (starts, 10.0)], **FIELD)
    assert len(obs) == 25 and {0, 1} <= set(obs.kind.tolist())
    assert signed_distance(path, obs).min() >= 6.0
    assert signed_distance(starts, obs).min() >= 10.0
    assert not _overlaps(obs)
    lo, hi = np.array(FIELD["low"]), np.array(FIELD["high"])
    sph = obs.kind == SPHERE
    assert np.all(obs.center[sph] >= lo) and np.all(obs.center[sph] <= hi)
    assert np.all(obs.center[~sph, :2] >= lo[:2]) and np.all(obs.center[~sph, :2] <= hi[:2])
    assert np.all((obs.radius >= 1.0) & (obs.radius <= 4.0))


@pytest.mark.parametrize("fraction, kind", [(0.0, SPHERE), (1.0, CYLINDER)])
def test_random_field_cylinder_fraction_extremes(fraction, kind):
    obs = random_field(np.random.default_rng(0), **{**FIELD, "cylinder_fraction": fraction})
    assert np.all(obs.kind == kind)


def test_random_field_pillars_block_the_whole_water_column():
    # a 1 m x 1 m column: a pillar of radius 1 excludes everything, spheres may stack in z
    fields = []
    for seed in range(12):
        try:
            rng = np.random.default_rng(seed)
            fields.append(random_field(rng, 3, (0, 0, 0), (1, 1, 60), (1.0, 1.0), 0.5, max_tries=2000))
        except ValueError:
            pass
    assert fields
    for obs in fields:
        assert np.all(obs.kind == SPHERE) and not _overlaps(obs)


def test_random_field_zero_count():
    assert len(random_field(np.random.default_rng(0), **{**FIELD, "count": 0})) == 0


def test_random_field_raises_when_impossible():
    # a 2 m box cannot hold two non-overlapping spheres of radius >= 1.5
    with pytest.raises(ValueError, match="count=2"):
        random_field(np.random.default_rng(0), 2, (0, 0, 0), (2, 2, 2), (1.5, 2.0), 0.0, max_tries=500)
    # a keep-clear point in the middle of a small box excludes everything
    with pytest.raises(ValueError, match="could not place"):
        random_field(
            np.random.default_rng(0),
            1,
            (0, 0, 0),
            (1, 1, 1),
            (0.5, 0.5),
            0.5,
            keep_clear=[(np.array([[0.5, 0.5, 0.5]]), 5.0)],
            max_tries=300,
        )


# ---------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Sphere((0, 0, 0), -1.0), "Sphere.radius"),
        (lambda: Sphere((0, 0, 0), 0.0), "Sphere.radius"),
        (lambda: Sphere((0, 0, 0), math.inf), "Sphere.radius"),
        (lambda: Sphere((0, math.nan, 0), 1.0), "Sphere.center"),
        (lambda: Sphere((0, 0), 1.0), "Sphere.center"),
        (lambda: Sphere("abc", 1.0), "Sphere.center"),
        (lambda: Cylinder((0, 0, 0), 1.0), "Cylinder.center"),
        (lambda: Cylinder((0, 0), -2.0), "Cylinder.radius"),
        (lambda: Cylinder((0, 0), "1"), "Cylinder.radius"),
        (lambda: ObstacleSet(np.array([2]), np.zeros((1, 3)), np.ones(1)), "ObstacleSet.kind"),
        (lambda: ObstacleSet(np.array([0]), np.zeros((1, 2)), np.ones(1)), "ObstacleSet.center"),
        (lambda: ObstacleSet(np.array([0]), np.full((1, 3), np.nan), np.ones(1)), "ObstacleSet.center"),
        (lambda: ObstacleSet(np.array([0]), np.zeros((1, 3)), -np.ones(1)), "ObstacleSet.radius"),
    ],
)
def test_bad_shapes_raise_naming_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda o: signed_distance(np.zeros(2), o), "points"),
        (lambda o: gradient(np.array([0.0, np.nan, 0.0]), o), "points"),
        (lambda o: clearance(np.zeros(3), -0.1, o), "radius"),
        (lambda o: vehicle_separation(np.zeros(3), 0.5), "points"),
        (lambda o: min_separation(np.zeros((2, 3)), math.nan), "radius"),
        (lambda o: nearest(np.zeros((1, 3)), o, -1, 10.0), "k"),
        (lambda o: nearest(np.zeros((1, 3)), o, 2.5, 10.0), "k"),
        (lambda o: nearest(np.zeros((1, 3)), o, 2, 0.0), "sensor_range"),
    ],
)
def test_bad_function_inputs_raise_naming_field(mixed, call, field):
    with pytest.raises(ValueError, match=field):
        call(mixed)


@pytest.mark.parametrize(
    "override, field",
    [
        ({"count": -1}, "count"),
        ({"low": (0, 0)}, "low"),
        ({"high": (1, 1, math.nan)}, "high"),
        ({"high": (-1, 0, 0)}, "high"),
        ({"radius_range": (2.0, 1.0)}, "radius_range"),
        ({"radius_range": (0.0, 1.0)}, "radius_range"),
        ({"cylinder_fraction": 1.5}, "cylinder_fraction"),
        ({"keep_clear": [(np.zeros((2, 3)), -1.0)]}, "margin"),
        ({"keep_clear": [np.zeros((2, 3))]}, "keep_clear"),
        ({"max_tries": 0}, "max_tries"),
    ],
)
def test_bad_random_field_inputs_raise_naming_field(override, field):
    with pytest.raises(ValueError, match=field):
        random_field(np.random.default_rng(0), **{**FIELD, **override})


def test_wrong_types_raise_type_error():
    with pytest.raises(TypeError, match="shapes"):
        ObstacleSet.from_shapes([Sphere((0, 0, 0), 1), (0, 0, 0)])
    with pytest.raises(TypeError, match="obstacles"):
        signed_distance(np.zeros(3), [Sphere((0, 0, 0), 1)])
    with pytest.raises(TypeError, match="rng"):
        random_field(0, **FIELD)
