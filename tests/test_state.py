"""An object graph's state as arrays and JSON (:mod:`auv_marl.state`): captured, restored into a
graph built afresh so that it continues bit for bit, its sharing kept; a graph of another
structure refused naming the path; what is not state refused at capture."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pytest

from auv_marl.core import FormationCore
from auv_marl.state import StateError, capture, restore


@dataclass(frozen=True)
class _Config:
    gain: float
    sizes: tuple = (1, 2)


class _Pair(NamedTuple):
    a: np.ndarray
    b: np.ndarray


class _Leaf:
    def __init__(self, n: int):
        self.x = np.zeros(n)
        self.view = self.x[1:]  # a view: restored in place through its base
        self.count = 0
        self.last = None


class _Graph:
    def __init__(self, n: int = 3, gain: float = 1.0):
        self.cfg = _Config(gain)
        self.leaf = _Leaf(n)
        self.same = self.leaf  # one object, two paths
        self.pair = _Pair(np.zeros(n), np.ones(n, np.int64))
        self.rng = np.random.default_rng(7)
        self.items = [self.leaf.x, {"k": np.zeros(2)}]
        self.plain = {"seen": [1, 2.5, None], "t": (1, "a"), "inf": float("inf"), "i": np.int64(3)}

    def advance(self) -> None:
        self.leaf.x += self.rng.normal(size=self.leaf.x.shape)
        self.leaf.count += 1
        self.leaf.last = float(self.leaf.x[0])
        self.pair.b[:] += 1
        self.items[1]["k"] += self.rng.random()


def _round(arrays, tree):
    """Through the file formats: JSON for the tree, npz for the arrays."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}, json.loads(json.dumps(tree, allow_nan=False))


def test_a_restored_graph_continues_bit_for_bit_with_its_sharing_kept():
    g = _Graph()
    for _ in range(5):
        g.advance()
    arrays, tree = _round(*capture(g, root="g"))
    assert "g.leaf.x" in arrays and "g.rng" not in arrays
    h = _Graph()
    x_before, view_before = h.leaf.x, h.leaf.view
    restore(h, arrays, tree)
    assert h.leaf is h.same and h.items[0] is h.leaf.x and h.leaf.x is x_before  # in place, still shared
    np.testing.assert_array_equal(view_before, h.leaf.x[1:])
    assert (h.leaf.count, h.leaf.last, h.plain) == (g.leaf.count, g.leaf.last, g.plain)
    assert type(h.plain["i"]) is np.int64 and type(h.plain["t"]) is tuple
    for _ in range(5):
        g.advance()
        h.advance()
    np.testing.assert_array_equal(g.leaf.x, h.leaf.x)
    np.testing.assert_array_equal(g.pair.b, h.pair.b)
    assert g.rng.random() == h.rng.random()
    a2, t2 = capture(h, root="g")
    assert json.dumps(t2) == json.dumps(capture(g, root="g")[1])


def test_sharing_that_differs_from_the_fresh_graph_is_restored_as_saved():
    g = _Graph()
    g.items[0] = g.leaf.x.copy()  # saved unshared, the fresh graph shares it
    g.advance()
    h = _Graph()
    restore(h, *capture(g))
    assert h.items[0] is not h.leaf.x
    np.testing.assert_array_equal(h.items[0], g.items[0])
    np.testing.assert_array_equal(h.leaf.x, g.leaf.x)


@pytest.mark.parametrize(
    ("fresh", "words"),
    [
        (lambda: _Graph(n=5), r"env\.leaf\.x is \(3,\) float64 but this run builds \(5,\) float64"),
        (lambda: _Graph(gain=2.0), r"env\.cfg \(a _Config\) is not this run's"),
    ],
)
def test_a_graph_of_another_configuration_is_refused_naming_the_path(fresh, words):
    arrays, tree = capture(_Graph())
    with pytest.raises(StateError, match=words + ".*another configuration or version"):
        restore(fresh(), arrays, tree)


def test_a_graph_of_another_structure_is_refused_naming_the_path():
    arrays, tree = capture(_Graph())
    h = _Graph()
    h.leaf.extra = np.zeros(1)
    with pytest.raises(StateError, match=r"env\.leaf has no extra, which this run's has"):
        restore(h, arrays, tree)
    h = _Graph()
    h.items.append(1)
    with pytest.raises(StateError, match=r"env\.items is a list of 2 but this run builds one of 3"):
        restore(h, arrays, tree)
    h = _Graph()
    h.leaf = object.__new__(_Graph)
    with pytest.raises(StateError, match=r"env\.leaf is .*_Leaf but this run builds .*_Graph"):
        restore(h, arrays, tree)


def test_a_damaged_tree_or_missing_array_is_refused():
    arrays, tree = capture(_Graph())
    with pytest.raises(StateError, match="env.leaf.x: its array is missing"):
        restore(_Graph(), {k: v for k, v in arrays.items() if k != "env.leaf.x"}, tree)
    with pytest.raises(StateError, match="has no place for"):
        restore(_Graph(), {**arrays, "env.nowhere": np.zeros(1)}, tree)
    with pytest.raises(StateError, match="not the one its tree describes"):
        restore(_Graph(), {**arrays, "env.leaf.x": np.zeros(3, np.float32)}, tree)
    bad = json.loads(json.dumps(tree))
    bad["node"]["attrs"]["plain"]["v"] = {"$call": "os.system"}
    with pytest.raises(StateError, match="a value this version does not read"):
        restore(_Graph(), arrays, bad)
    bad = json.loads(json.dumps(tree))
    bad["node"]["attrs"]["rng"]["state"] = {"$dict": [["bit_generator", "PCG64"]]}
    with pytest.raises(StateError, match=r"env\.rng: not a PCG64 state"):
        restore(_Graph(), arrays, bad)
    with pytest.raises(StateError, match="format"):
        restore(_Graph(), arrays, {**tree, "format": 99})


def test_what_is_not_state_is_refused_at_capture():
    for value, words in (
        (len, "code, not state"),
        (lambda x: x, "code, not state"),
        (np.array([object()]), "dtype object"),
        (np.random.RandomState(0), "outside a Generator"),
        ({1: np.zeros(1)}, "keys other than strings"),
    ):
        g = _Graph()
        g.leaf.odd = value
        with pytest.raises(StateError, match=r"cannot capture env\.leaf\.odd: .*" + words):
            capture(g)


def test_the_core_restores_its_drawn_episodes_and_continues_identically():
    """A distribution's batch: every episode's drawn scenario (obstacles, channel, plant) comes back
    through the core's own set_episode, then the arrays; the continuation is bit for bit."""
    a = FormationCore.from_distribution("train", 2)
    a.reset(seeds=[3, 4])
    rng = np.random.default_rng(0)
    for _ in range(20):
        a.step(rng.uniform(-1, 1, (2, a.n, 5)))
    arrays, tree = _round(*capture(a, root="core"))
    b = FormationCore.from_distribution("train", 2)
    b.reset(seeds=[0, 1])  # other draws: restored to the checkpoint's
    restore(b, arrays, tree)
    assert b.scenarios == a.scenarios and len(b.obstacle_sets[0]) == len(a.obstacle_sets[0])
    acts = np.random.default_rng(1).uniform(-1, 1, (30, 2, a.n, 5))
    for act in acts:
        ra, rb = a.step(act), b.step(act)
        np.testing.assert_array_equal(ra.obs, rb.obs)
        np.testing.assert_array_equal(ra.reward, rb.reward)
    a.reset(episodes=[0])
    b.reset(episodes=[0])  # the next draw, from the restored scenario stream
    assert a.scenarios[0] == b.scenarios[0]
    with pytest.raises(StateError, match=r"checkpoint's core does not fit .*2 episodes' scenarios for .* 3"):
        restore(FormationCore.from_distribution("train", 3), arrays, tree)
