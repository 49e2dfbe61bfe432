"""The env step's pure stages (:mod:`auv_marl.stages`) on hand-built cases: every number below is
worked out by hand, not taken from a run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auv_marl import stages
from auv_marl.obstacles import ObstacleSet, padded_obstacles
from auv_marl.reference import Line
from auv_marl.reward import REWARD_TERMS
from auv_marl.scenarios import RewardWeights


def test_sanitise_leaves_a_sane_batch_alone_and_clips_an_insane_episode():
    x = np.zeros((3, 2, 12))
    x[0, 0, :3] = (1.0, -2.0, 3.0)
    same, insane = stages.sanitise(x, arena=10.0, v_bound=5.0)
    assert same is x and not insane.any()
    x[1, 1, 0] = np.nan  # not finite
    x[2, 0, 1] = -11.0  # outside the arena
    x[2, 1, 6] = 7.0  # too fast
    before = x.copy()
    out, insane = stages.sanitise(x, arena=10.0, v_bound=5.0)
    np.testing.assert_array_equal(x, before)  # the input is not changed
    assert insane.tolist() == [False, True, True]
    assert out[1, 1, 0] == 0.0 and out[2, 0, 1] == -10.0 and out[2, 1, 6] == 5.0
    np.testing.assert_array_equal(out[0], x[0])


def test_reference_now_of_a_straight_line_and_of_a_path_standing_still():
    line = Line(start=(1.0, 2.0, 5.0), velocity=(0.3, 0.4, 0.0))
    ref = stages.reference_now(line, np.array([0.0, 2.0]), np.array([0.0, 0.5]))
    np.testing.assert_allclose(ref["p"], [[1.0, 2.0, 5.0], [1.6, 2.8, 5.0]])
    np.testing.assert_allclose(ref["pos"][1, 1], [1.75, 3.0, 5.0])  # the preview at t + 0.5 s
    np.testing.assert_allclose(ref["psi"], [math.atan2(0.4, 0.3)] * 2)
    np.testing.assert_array_equal(ref["r"], [0.0, 0.0])  # a straight path turns at no rate
    still = Line(start=(0.0, 0.0, 5.0), velocity=(0.0, 0.0, 0.0))
    ref = stages.reference_now(still, np.array([1.0]), np.array([0.0]))
    assert ref["psi"][0] == still.heading(1.0) and ref["r"][0] == 0.0


def test_min_separation_of_three_vehicles_on_a_line_and_of_one_alone():
    pos = np.array([[[0.0, 0, 0], [3.0, 0, 0], [10.0, 0, 0]]])
    gap = stages.min_separation(pos, np.array([0.5]))
    np.testing.assert_allclose(gap, [[2.0, 2.0, 6.0]])  # centre distances 3, 3, 7 less two radii
    assert np.isinf(stages.min_separation(np.zeros((1, 1, 3)), np.array([0.5]))).all()


def test_judge_errors_clearance_collisions_and_the_reward_as_the_sum_of_its_terms():
    """A leader 0.1 m north of its reference, a follower on its slot 2 m west of the leader, an
    obstacle surface 0.9 m from the follower's centre (hull radius 0.3: clearance 0.6), no heading
    error; then the follower inside the obstacle."""
    x = np.zeros((1, 2, 12))
    x[0, 0, :3] = (0.1, 0.0, 5.0)
    x[0, 1, :3] = (0.1, -2.0, 5.0)
    R = np.broadcast_to(np.eye(3), (1, 2, 3, 3))
    vel = np.zeros((1, 2, 3))
    ref = {"p": np.array([[0.0, 0.0, 5.0]]), "v": np.zeros((1, 3)), "psi": np.zeros(1)}
    offsets = np.array([[[0.0, 0.0, 0.0], [0.0, -2.0, 0.0]]])
    surface = np.array([[[np.inf], [1.2 - 0.3]]])  # the obstacle's surface distance per agent
    sep = stages.min_separation(x[..., :3], np.array([0.3]))
    w = RewardWeights()
    z1, z2, clear, coll, terms, total = stages.judge(
        x, R, vel, ref, offsets, surface, np.array([0.3]), sep, np.zeros((1, 2, 3)), np.zeros((1, 2), bool), w
    )
    np.testing.assert_allclose(z1[0, 0], [0.1, 0.0, 0.0])
    np.testing.assert_allclose(z1[0, 1], [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(clear, [[1.4, 0.6]])  # the leader's nearest is the follower (2 - 0.6)
    assert not coll.any()
    np.testing.assert_allclose(terms["r_z1"], [[-w.z1 * 0.01, 0.0]], atol=1e-15)
    np.testing.assert_allclose(total, sum(terms[k] for k in REWARD_TERMS))
    # inside the obstacle: a collision, priced
    surface[0, 1, 0] = 0.1
    _, _, clear, coll, terms, _ = stages.judge(
        x,
        R,
        vel,
        ref,
        offsets,
        surface,
        np.array([0.3]),
        None,
        np.zeros((1, 2, 3)),
        np.zeros((1, 2), bool),
        w,
    )
    assert coll.tolist() == [[False, True]] and clear[0, 1] == pytest.approx(-0.2)
    assert terms["r_collision"][0, 1] == -w.collision


def test_obstacle_slots_sense_the_nearest_within_range_and_flatten_a_pillar():
    obstacles = ObstacleSet(
        np.array([0, 1], np.int8), np.array([[4.0, 0, 5], [0.0, 9.0, 0]]), np.array([1.0, 0.5])
    )
    padded = padded_obstacles([obstacles], size=3)
    pos = np.array([[[0.0, 0.0, 5.0]]])
    kind, rel, radius, valid, dist = stages.obstacle_slots(padded, pos, 3, sensor_range=10.0)
    assert valid.tolist() == [[[True, True, False]]]
    np.testing.assert_allclose(dist[0, 0, :2], [3.0, 8.5])  # the sphere's surface, then the pillar's
    np.testing.assert_allclose(rel[0, 0, 0], [4.0, 0.0, 0.0])
    np.testing.assert_allclose(rel[0, 0, 1], [0.0, 9.0, 0.0])  # a pillar's vertical part is 0
    assert kind[0, 0, :2].tolist() == [0, 1] and radius[0, 0, :2].tolist() == [1.0, 0.5]
    _, _, _, valid, dist = stages.obstacle_slots(padded, pos, 3, sensor_range=5.0)
    assert valid.tolist() == [[[True, False, False]]] and dist[0, 0, 1] == 5.0  # beyond range: the range


def test_ends_terminate_truncate_and_never_end_an_agent_twice():
    alive = np.array([[True, True], [True, False], [True, True]])
    collided = np.array([[False, True], [False, True], [False, False]])
    steps, limit = np.array([5, 5, 10]), np.array([10, 10, 10])
    diverged = np.array([False, True, False])
    term, trunc, done = stages.ends(collided, alive, steps, limit, diverged, True)
    assert term.tolist() == [[False, True], [False, False], [False, False]]
    assert trunc.tolist() == [False, True, True]
    assert done.tolist() == [[False, True], [True, False], [True, True]]  # the ended agent: not again
    term, _, done = stages.ends(collided, alive, steps, limit, diverged, False)
    assert not term.any() and done.tolist() == [[False, False], [True, False], [True, True]]
