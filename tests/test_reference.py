from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from auv_marl.reference import REFERENCE_KINDS, Helix, Line, Sinusoid, Waypoints, max_speed

WAYPOINTS = ((0.0, 0.0, 5.0), (20.0, 5.0, 8.0), (35.0, -10.0, 8.0), (50.0, 0.0, 15.0))

REFS = {
    "line": Line((1.0, -2.0, 3.0), (1.5, 0.5, -0.2)),
    "sinusoid": Sinusoid((1.0, -2.0, 3.0), (1.0, 0.2, 0.0), (0.0, 4.0, 1.0), period=7.0, phase=0.6),
    "helix": Helix((5.0, 5.0, 10.0), radius=8.0, period=30.0, climb_rate=0.1, phase=0.3),
    "waypoints": Waypoints(WAYPOINTS, speed=1.2),
}


def _times(ref) -> np.ndarray:
    """Sample times inside the moving part of each trajectory."""
    end = ref.duration if isinstance(ref, Waypoints) else 40.0
    return np.linspace(0.03, 0.97, 37) * end


@pytest.fixture(params=list(REFS), ids=list(REFS))
def ref(request):
    return REFS[request.param]


def test_derivatives_match_finite_differences(ref):
    t = _times(ref)
    h = 1e-4
    p1, v1, _ = ref.evaluate(t + h)
    p0, v0, _ = ref.evaluate(t - h)
    _, v, a = ref.evaluate(t)
    # central differences: truncation ~ h^2 |p'''| / 6, round-off ~ 1e-16 |p| / h
    np.testing.assert_allclose(v, (p1 - p0) / (2 * h), rtol=0, atol=1e-7)
    np.testing.assert_allclose(a, (v1 - v0) / (2 * h), rtol=0, atol=1e-7)


def test_scalar_and_array_time_agree(ref):
    t = _times(ref)[::6]
    arrays = ref.evaluate(t)
    for out in arrays:
        assert out.shape == (len(t), 3) and out.dtype == np.float64
    for i, ti in enumerate(t):
        for scalar, array in zip(ref.evaluate(float(ti)), arrays):
            assert scalar.shape == (3,) and scalar.dtype == np.float64
            np.testing.assert_allclose(scalar, array[i], rtol=1e-14, atol=1e-14)


def test_heading_is_atan2_of_velocity_while_moving(ref):
    t = _times(ref)
    _, v, _ = ref.evaluate(t)
    np.testing.assert_allclose(ref.heading(t), np.arctan2(v[:, 1], v[:, 0]))
    assert isinstance(ref.heading(1.0), float)


def test_pickle_round_trip(ref):
    t = _times(ref)
    expected = ref.evaluate(t)
    back = pickle.loads(pickle.dumps(ref))
    assert back == ref and type(back) is type(ref)
    for got, want in zip(back.evaluate(t), expected):
        np.testing.assert_array_equal(got, want)


def test_outputs_are_fresh_arrays(ref):
    p, v, a = ref.evaluate(2.0)
    p[:] = v[:] = a[:] = np.nan
    assert np.all(np.isfinite(np.concatenate(ref.evaluate(2.0))))


# ---------------------------------------------------------------- analytic values


def test_line_analytic():
    line = Line((1.0, 2.0, 3.0), (0.5, -1.0, 0.25))
    p, v, a = line.evaluate(np.array([0.0, 4.0]))
    np.testing.assert_allclose(p, [[1, 2, 3], [3, -2, 4]])
    np.testing.assert_allclose(v, [[0.5, -1, 0.25]] * 2)
    np.testing.assert_array_equal(a, np.zeros((2, 3)))


def test_sinusoid_analytic():
    s = Sinusoid((1.0, 2.0, 3.0), (1.0, 0.0, 0.0), (0.0, 2.0, 0.5), period=8.0, phase=0.7)
    np.testing.assert_allclose(s.evaluate(0.0)[0], [1, 2, 3], atol=1e-14)
    # one full period later only the drift remains
    np.testing.assert_allclose(s.evaluate(8.0)[0], [9, 2, 3], atol=1e-12)
    zero_phase = Sinusoid((0, 0, 0), (0, 0, 0), (0, 2, 0), period=8.0)
    p, v, a = zero_phase.evaluate(2.0)  # quarter period: peak of the sine
    np.testing.assert_allclose(p, [0, 2, 0], atol=1e-14)
    np.testing.assert_allclose(v, [0, 0, 0], atol=1e-14)
    np.testing.assert_allclose(a, [0, -2 * (2 * math.pi / 8) ** 2, 0])


def test_helix_analytic():
    h = Helix((1.0, 2.0, 3.0), radius=4.0, period=8.0, climb_rate=0.5, phase=math.pi / 2)
    np.testing.assert_allclose(h.evaluate(0.0)[0], [1, 6, 3], atol=1e-12)
    p, v, a = h.evaluate(2.0)  # a quarter turn later: angle pi, west of the axis, 1 m deeper
    w = 2 * math.pi / 8
    np.testing.assert_allclose(p, [-3, 2, 4], atol=1e-12)
    np.testing.assert_allclose(v, [0, -4 * w, 0.5], atol=1e-12)
    np.testing.assert_allclose(a, [4 * w**2, 0, 0], atol=1e-12)
    speeds = np.linalg.norm(h.evaluate(np.linspace(0, 20, 9))[1], axis=-1)
    np.testing.assert_allclose(speeds, math.hypot(4 * w, 0.5))


def test_line_start_and_heading():
    for vel in [(1, 0, 0), (0, 2, 0), (-1, -1, 3), (-3, 0.5, 0)]:
        line = Line((4.0, 5.0, 6.0), vel)
        np.testing.assert_array_equal(line.evaluate(0.0)[0], [4, 5, 6])
        assert line.heading(3.0) == pytest.approx(math.atan2(vel[1], vel[0]))
        np.testing.assert_allclose(line.heading(np.arange(4.0)), math.atan2(vel[1], vel[0]))


def test_heading_fallbacks():
    # pure dive: neither horizontal velocity nor acceleration
    assert Line((0, 0, 0), (0, 0, 1)).heading(1.0) == 0.0
    # at rest at the start of a path heading east: the acceleration gives the heading
    east = Waypoints(((0, 0, 0), (0, 10, 0)), speed=1.0)
    assert np.allclose(east.evaluate(0.0)[1], 0.0)
    assert east.heading(0.0) == pytest.approx(math.pi / 2)
    # held after the end: zero velocity and acceleration
    assert east.heading(east.duration + 1.0) == 0.0


# ---------------------------------------------------------------- waypoints


def test_waypoints_pass_through_points_at_knot_times():
    wp = REFS["waypoints"]
    pts = np.array(WAYPOINTS)
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]) / 1.2
    np.testing.assert_allclose(wp.knots, knots)
    assert wp.duration == pytest.approx(knots[-1])
    np.testing.assert_allclose(wp.evaluate(knots)[0], pts, atol=1e-12)


def test_waypoints_start_and_end_at_rest_and_hold():
    wp = REFS["waypoints"]
    end = wp.duration
    _, v, _ = wp.evaluate(np.array([0.0, end]))
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    assert np.linalg.norm(wp.evaluate(end / 2)[1]) > 0.5
    for t, point in [(end + 0.5, WAYPOINTS[-1]), (end + 100.0, WAYPOINTS[-1]), (-3.0, WAYPOINTS[0])]:
        p, v, a = wp.evaluate(t)
        np.testing.assert_allclose(p, point, atol=1e-12)
        np.testing.assert_array_equal(v, 0.0)
        np.testing.assert_array_equal(a, 0.0)


def test_waypoints_cache_is_not_state():
    a, b = Waypoints(WAYPOINTS, 1.2), Waypoints([list(p) for p in WAYPOINTS], 1.2)
    a.evaluate(1.0)  # builds a's spline only
    assert a == b and hash(a) == hash(b)
    assert "_spline" not in a.__getstate__() and "_spline" in a.__dict__
    assert "_spline" not in repr(a)


# ---------------------------------------------------------------- max_speed and kinds


def test_max_speed_analytic():
    assert max_speed(Line((0, 0, 0), (3.0, 4.0, 12.0)), 10.0) == pytest.approx(13.0)
    # clamped cubic between two points: p = D (3 s^2 - 2 s^3), peak speed 1.5 D / T
    assert max_speed(Waypoints(((0, 0, 0), (10, 0, 0)), 2.0), 5.0) == pytest.approx(3.0)
    h = Helix((0, 0, 0), 2.0, 10.0, 0.3)
    assert max_speed(h, 25.0, samples=11) == pytest.approx(math.hypot(2 * 2 * math.pi / 10, 0.3))


def test_reference_kinds_build_from_plain_params():
    assert REFERENCE_KINDS == {"line": Line, "sinusoid": Sinusoid, "helix": Helix, "waypoints": Waypoints}
    params = {"center": [0, 0, 5], "radius": 10, "period": 60, "climb_rate": 0}
    h = REFERENCE_KINDS["helix"](**params)
    assert h.center == (0.0, 0.0, 5.0) and type(h.center) is tuple and type(h.radius) is float
    w = REFERENCE_KINDS["waypoints"](points=[[0, 0, 0], [1, 2, 3]], speed=1)
    assert w.points == ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)) and type(w.points[0]) is tuple


# ---------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Line((0, math.nan, 0), (1, 0, 0)), "Line.start"),
        (lambda: Line((0, 0, 0), (1, 0)), "Line.velocity"),
        (lambda: Sinusoid((0, 0, 0), (1, 0, 0), (0, 1, 0), period=0.0), "Sinusoid.period"),
        (lambda: Sinusoid((0, 0, 0), (1, 0, 0), (0, 1, 0), period=-2.0), "Sinusoid.period"),
        (lambda: Sinusoid((0, 0, 0), (1, 0, 0), (0, 1), period=2.0), "Sinusoid.amplitude"),
        (lambda: Sinusoid((0, 0, 0), (1, 0, 0), (0, 1, 0), period=2.0, phase=math.inf), "Sinusoid.phase"),
        (lambda: Helix((0, 0, 0), 1.0, -5.0, 0.0), "Helix.period"),
        (lambda: Helix((0, 0, 0), -1.0, 5.0, 0.0), "Helix.radius"),
        (lambda: Helix((0, 0, 0), 1.0, 5.0, math.nan), "Helix.climb_rate"),
        (lambda: Waypoints(((0, 0, 0), (1, 0, 0)), 0.0), "Waypoints.speed"),
        (lambda: Waypoints(((0, 0, 0), (1, 0, 0)), -1.0), "Waypoints.speed"),
        (lambda: Waypoints(((0, 0, 0),), 1.0), "Waypoints.points"),
        (lambda: Waypoints(((0, 0, 0), (1, 0)), 1.0), "Waypoints.points"),
        (lambda: Waypoints(((0, 0, 0), (1, math.nan, 0)), 1.0), "Waypoints.points"),
        (lambda: Waypoints(((0, 0, 0), (1, 0, 0), (1, 0, 0)), 1.0), r"Waypoints.points\[1\]"),
    ],
)
def test_bad_parameters_raise_naming_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: REFS["line"].evaluate(np.zeros((2, 2))), "t"),
        (lambda: REFS["waypoints"].evaluate(math.nan), "t"),
        (lambda: max_speed(REFS["line"], -1.0), "duration"),
        (lambda: max_speed(REFS["line"], 1.0, samples=1), "samples"),
    ],
)
def test_bad_call_arguments_raise_naming_field(call, field):
    with pytest.raises(ValueError, match=field):
        call()
