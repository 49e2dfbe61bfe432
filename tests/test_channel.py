"""Tests for auv_marl.channel (acoustic broadcast channel)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from auv_marl.channel import GRAPHS, AcousticChannel, ChannelConfig, listening_graph
from auv_marl.packets import (
    PACKET_SIZE,
    PKT_ACC,
    PKT_POS,
    PKT_PSI,
    PKT_R,
    PKT_SENDER,
    PKT_STAMP,
    PKT_VEL,
    make_packets,
)

DT = 0.02


# ----------------------------------------------------------------- helpers
def line_positions(n: int, spacing: float = 10.0) -> np.ndarray:
    """Agent i at (i * spacing, 0, 0)."""
    pos = np.zeros((n, 3))
    pos[:, 0] = spacing * np.arange(n)
    return pos


def packets_at(step: int, pos: np.ndarray) -> np.ndarray:
    n = pos.shape[0]
    vel = np.full((n, 3), 0.5) + np.arange(n)[:, None]
    acc = np.full((n, 3), -0.1) * np.arange(n)[:, None]
    psi = 0.1 * np.arange(n)
    return make_packets(np.arange(n), pos, vel, acc, psi, step * DT)


def all_sent(n: int) -> np.ndarray:
    return np.ones(n, dtype=bool)


def only(n: int, *who: int) -> np.ndarray:
    s = np.zeros(n, dtype=bool)
    s[list(who)] = True
    return s


class ScriptedRng:
    """Stand-in for np.random.Generator returning scripted uniforms.

    The channel draws ``rng.random((n_draws, E))`` per transmit, whatever was
    sent (loss row first, then the jitter row); ``rows`` gives each call's
    result."""

    def __init__(self, *rows: np.ndarray) -> None:
        self._rows = list(rows)

    def random(self, size):
        out = np.asarray(self._rows.pop(0), dtype=float)
        assert out.shape == tuple(size), (out.shape, size)
        return out


def jitter_uniform(jitter: np.ndarray, j_max: int) -> np.ndarray:
    """Uniforms that floor to the requested jitter values."""
    return (np.asarray(jitter, dtype=float) + 0.5) / (j_max + 1)


# ----------------------------------------------------------------- packets
def test_make_packets_layout() -> None:
    n = 3
    ids = np.array([0, 1, 2])
    pos = np.arange(9.0).reshape(3, 3)
    vel = pos + 100.0
    acc = pos + 200.0
    psi = np.array([0.1, 0.2, 0.3])
    r = np.array([-0.05, 0.0, 0.07])
    p = make_packets(ids, pos, vel, acc, psi, 1.25, r=r)
    assert p.shape == (n, PACKET_SIZE) and PACKET_SIZE == 13 and p.dtype == np.float64
    np.testing.assert_array_equal(p[:, PKT_SENDER], ids)
    np.testing.assert_array_equal(p[:, PKT_POS], pos)
    np.testing.assert_array_equal(p[:, PKT_VEL], vel)
    np.testing.assert_array_equal(p[:, PKT_ACC], acc)
    np.testing.assert_array_equal(p[:, PKT_PSI], psi)
    np.testing.assert_array_equal(p[:, PKT_R], r)
    np.testing.assert_array_equal(p[:, PKT_STAMP], 1.25)
    np.testing.assert_array_equal(make_packets(ids, pos, vel, acc, psi, 1.25)[:, PKT_R], 0.0)
    # The named fields tile the packet exactly once.
    cover = np.zeros(PACKET_SIZE, dtype=int)
    for f in (PKT_SENDER, PKT_POS, PKT_VEL, PKT_ACC, PKT_PSI, PKT_R, PKT_STAMP):
        cover[f] += 1
    np.testing.assert_array_equal(cover, 1)


@pytest.mark.parametrize("bad", ["pos", "vel", "acc", "psi", "r"])
def test_make_packets_bad_shape_names_field(bad: str) -> None:
    args = dict(
        ids=np.arange(2),
        pos=np.zeros((2, 3)),
        vel=np.zeros((2, 3)),
        acc=np.zeros((2, 3)),
        psi=np.zeros(2),
        stamp=0.0,
    )
    args[bad] = np.zeros(3) if bad in ("psi", "r") else np.zeros((3, 3))
    with pytest.raises(ValueError, match=bad):
        make_packets(**args)


# ------------------------------------------------------------------- graph
@pytest.mark.parametrize("n", [1, 2, 5, 9])
@pytest.mark.parametrize("graph", GRAPHS)
def test_listening_graph(n: int, graph: str) -> None:
    e = listening_graph(n, graph)
    assert e.ndim == 2 and e.shape[1] == 2 and np.issubdtype(e.dtype, np.integer)
    if graph == "leader":
        expected = {(i, 0) for i in range(1, n)}
        assert len(e) == n - 1
    elif graph == "leader+neighbours":
        expected = {(i, j) for i in range(1, n) for j in range(n) if i != j}
        assert len(e) == (n - 1) ** 2
    else:
        expected = {(i, j) for i in range(n) for j in range(n) if i != j}
        assert len(e) == n * (n - 1)
    assert {tuple(map(int, r)) for r in e} == expected
    assert np.all(e[:, 0] != e[:, 1])
    # Sorted lexicographically by (listener, sender).
    order = np.lexsort((e[:, 1], e[:, 0]))
    np.testing.assert_array_equal(order, np.arange(len(e)))


def test_listening_graph_bad_arguments() -> None:
    with pytest.raises(ValueError, match="graph"):
        listening_graph(4, "ring")
    with pytest.raises(ValueError, match="n_agents"):
        listening_graph(0, "leader")


# ------------------------------------------------------------------ config
def test_default_config_is_ideal_but_for_the_modems_capacity() -> None:
    c = ChannelConfig()
    assert c.delay_steps == 0 and c.delay_jitter_steps == 0
    assert c.loss_prob == 0.0 and math.isinf(c.max_range) and c.graph == "leader"
    assert c.packet_rate == 0.5 and not c.ideal
    assert ChannelConfig(packet_rate=math.inf).ideal
    assert not ChannelConfig(packet_rate=math.inf, loss_prob=0.1).ideal


@pytest.mark.parametrize(
    "field, value",
    [
        ("delay_steps", -1),
        ("delay_steps", 1.5),
        ("delay_jitter_steps", -2),
        ("loss_prob", 1.0),
        ("loss_prob", 1.5),
        ("loss_prob", -0.1),
        ("loss_prob", float("nan")),
        ("max_range", -5.0),
        ("max_range", 0.0),
        ("max_range", float("nan")),
        ("graph", "ring"),
    ],
)
def test_bad_config_raises_naming_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ChannelConfig(**{field: value})


def test_config_is_frozen_and_normalised() -> None:
    c = ChannelConfig(loss_prob=0, max_range=50)
    assert isinstance(c.loss_prob, float) and isinstance(c.max_range, float)
    with pytest.raises(AttributeError):
        c.delay_steps = 3  # type: ignore[misc]


# ------------------------------------------------------------ ideal channel
def test_ideal_packet_available_at_next_step_only() -> None:
    n, k = 5, 7
    ch = AcousticChannel(ChannelConfig(), n)
    pos = line_positions(n)
    pk = packets_at(k, pos)
    rng = np.random.default_rng(0)
    assert ch.transmit(k, all_sent(n), pk, pos, rng) == n - 1  # leader graph: N-1 edges
    got = ch.deliver(k)
    assert got.sum() == 0 and not ch.has.any()
    got = ch.deliver(k + 1)
    np.testing.assert_array_equal(got, [0, 1, 1, 1, 1])
    assert ch.has.all()
    np.testing.assert_array_equal(ch.last, np.repeat(pk[:1], n - 1, axis=0))
    # Nothing more arrives later.
    assert ch.deliver(k + 2).sum() == 0


@pytest.mark.parametrize("delay", [1, 3])
def test_fixed_delay_arrives_exactly(delay: int) -> None:
    n, k = 4, 10
    ch = AcousticChannel(ChannelConfig(delay_steps=delay), n)
    assert ch.n_slots == delay + 1
    pos = line_positions(n)
    ch.transmit(k, all_sent(n), packets_at(k, pos), pos, np.random.default_rng(0))
    for s in range(k + 1, k + 1 + delay):
        assert ch.deliver(s).sum() == 0, s
        assert not ch.has.any()
    assert ch.deliver(k + 1 + delay).sum() == n - 1
    assert ch.has.all()
    np.testing.assert_allclose(ch.last[:, PKT_STAMP], k * DT)


def test_steady_stream_with_delay_keeps_latest() -> None:
    """Sending every step with delay d: after deliver(s) the store holds the
    packet sent at s - 1 - d."""
    n, d = 3, 2
    ch = AcousticChannel(ChannelConfig(delay_steps=d), n)
    pos = line_positions(n)
    rng = np.random.default_rng(0)
    for s in range(20):
        ch.deliver(s)
        if s - 1 - d >= 0:
            np.testing.assert_allclose(ch.last[:, PKT_STAMP], (s - 1 - d) * DT)
        else:
            assert not ch.has.any()
        ch.transmit(s, all_sent(n), packets_at(s, pos), pos, rng)


def test_non_senders_send_nothing() -> None:
    n = 4
    ch = AcousticChannel(ChannelConfig(graph="all"), n)
    pos = line_positions(n)
    assert ch.transmit(0, only(n, 2), packets_at(0, pos), pos, np.random.default_rng(0)) == n - 1
    got = ch.deliver(1)
    np.testing.assert_array_equal(got, [1, 1, 0, 1])
    np.testing.assert_array_equal(ch.has, ch.edges[:, 1] == 2)
    assert ch.transmit(1, only(n), packets_at(1, pos), pos, np.random.default_rng(0)) == 0
    assert ch.deliver(2).sum() == 0


def test_leader_graph_leader_silent_sends_nothing() -> None:
    n = 4
    ch = AcousticChannel(ChannelConfig(), n)
    pos = line_positions(n)
    assert ch.transmit(0, only(n, 1, 2, 3), packets_at(0, pos), pos, np.random.default_rng(0)) == 0
    assert ch.deliver(1).sum() == 0 and not ch.has.any()


def test_deliver_counts_per_listener() -> None:
    n = 4
    ch = AcousticChannel(ChannelConfig(graph="leader+neighbours"), n)
    pos = line_positions(n)
    ch.transmit(0, only(n, 0, 1), packets_at(0, pos), pos, np.random.default_rng(0))
    # Listener 1 hears 0; listeners 2, 3 hear 0 and 1; the leader listens to nobody.
    np.testing.assert_array_equal(ch.deliver(1), [0, 1, 2, 2])


# ------------------------------------------------------------------ jitter
def _arrival_steps(config: ChannelConfig, n: int, seed: int, n_sends: int = 60):
    """Send one packet every `gap` steps; return arrival step - send step per
    (send, edge), -1 if none."""
    ch = AcousticChannel(config, n)
    pos = line_positions(n)
    rng = np.random.default_rng(seed)
    gap = config.delay_steps + config.delay_jitter_steps + 2  # no overlap between sends
    out = np.full((n_sends, ch.n_edges), -1)
    step = 0
    for i in range(n_sends):
        ch.reset()
        ch.transmit(step, all_sent(n), packets_at(step, pos), pos, rng)
        for s in range(step + 1, step + gap):
            ch.deliver(s)
            newly = ch.has & (out[i] < 0)
            out[i, newly] = s - step
        step += gap
    return out


def test_jitter_bounds_coverage_and_determinism() -> None:
    cfg = ChannelConfig(graph="all", delay_steps=2, delay_jitter_steps=3)
    a = _arrival_steps(cfg, 4, seed=123)
    assert np.all(a >= 1 + 2) and np.all(a <= 1 + 2 + 3)  # every packet arrives in bounds
    assert set(np.unique(a)) == {3, 4, 5, 6}  # every jitter value occurs
    np.testing.assert_array_equal(a, _arrival_steps(cfg, 4, seed=123))
    assert not np.array_equal(a, _arrival_steps(cfg, 4, seed=124))


def test_jitter_is_per_edge() -> None:
    a = _arrival_steps(ChannelConfig(graph="all", delay_jitter_steps=2), 5, seed=5, n_sends=10)
    # Different edges of the same broadcast get different delays somewhere.
    assert np.any(a.min(axis=1) != a.max(axis=1))


def test_out_of_order_arrival_does_not_overwrite() -> None:
    """Packet A (sent at 0, jitter 3) arrives after packet B (sent at 1,
    jitter 0): A must not replace B."""
    n, j = 2, 3
    ch = AcousticChannel(ChannelConfig(delay_jitter_steps=j), n)
    pos = line_positions(n)
    rng = ScriptedRng(jitter_uniform([[3]], j), jitter_uniform([[0]], j))
    ch.deliver(0)
    assert ch.transmit(0, all_sent(n), packets_at(0, pos), pos, rng) == 1
    ch.deliver(1)
    assert ch.transmit(1, all_sent(n), packets_at(1, pos), pos, rng) == 1
    assert ch.deliver(2).sum() == 1  # B arrives
    np.testing.assert_allclose(ch.last[0, PKT_STAMP], 1 * DT)
    assert ch.deliver(3).sum() == 0
    assert ch.deliver(4).sum() == 0  # A arrives late: not fresh
    np.testing.assert_allclose(ch.last[0, PKT_STAMP], 1 * DT)


def test_older_stamp_arriving_later_does_not_overwrite_without_jitter() -> None:
    """Freshness is by stamp: a later delivery carrying an older stamp is ignored."""
    n = 3
    ch = AcousticChannel(ChannelConfig(), n)
    pos = line_positions(n)
    rng = np.random.default_rng(0)
    new = packets_at(50, pos)
    old = packets_at(10, pos + 1.0)
    ch.transmit(0, all_sent(n), new, pos, rng)
    ch.deliver(1)
    ch.transmit(1, all_sent(n), old, pos, rng)
    assert ch.deliver(2).sum() == 0
    np.testing.assert_array_equal(ch.last, np.repeat(new[:1], n - 1, axis=0))


def test_same_slot_collision_keeps_newer_stamp() -> None:
    """A (sent 0, jitter 2) and B (sent 1, jitter 1) both land at step 3."""
    n, j = 2, 2
    ch = AcousticChannel(ChannelConfig(delay_jitter_steps=j), n)
    pos = line_positions(n)
    pa, pb = packets_at(0, pos), packets_at(1, pos + 3.0)
    ch.transmit(0, all_sent(n), pa, pos, ScriptedRng(jitter_uniform([[2]], j)))
    ch.deliver(1)
    ch.transmit(1, all_sent(n), pb, pos, ScriptedRng(jitter_uniform([[1]], j)))
    assert ch.n_pending == 1
    assert ch.deliver(2).sum() == 0
    assert ch.deliver(3).sum() == 1
    np.testing.assert_array_equal(ch.last[0], pb[0])
    # And the other way round: an older stamp cannot replace a pending newer one.
    ch.reset()
    ch.transmit(0, all_sent(n), pb, pos, ScriptedRng(jitter_uniform([[2]], j)))
    ch.deliver(1)
    assert ch.transmit(1, all_sent(n), pa, pos, ScriptedRng(jitter_uniform([[1]], j))) == 0
    ch.deliver(2)
    ch.deliver(3)
    np.testing.assert_array_equal(ch.last[0], pb[0])


def test_missing_deliver_raises() -> None:
    n = 3
    ch = AcousticChannel(ChannelConfig(), n)
    pos = line_positions(n)
    rng = np.random.default_rng(0)
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, rng)
    with pytest.raises(RuntimeError, match="deliver"):
        ch.transmit(1, all_sent(n), packets_at(1, pos), pos, rng)  # deliver(1) skipped


# -------------------------------------------------------------------- loss
def _loss_count(seed: int, n_sends: int, n: int = 5) -> tuple[int, int]:
    ch = AcousticChannel(ChannelConfig(loss_prob=0.3), n)
    pos = line_positions(n)
    rng = np.random.default_rng(seed)
    scheduled = 0
    received = 0
    for s in range(n_sends):
        ch.deliver(s)
        scheduled += ch.transmit(s, all_sent(n), packets_at(s, pos), pos, rng)
        received += int(ch.deliver(s + 1).sum())
        ch.reset()
    return scheduled, received


def test_loss_rate_binomial_and_deterministic() -> None:
    n_sends, n = 2000, 5
    trials = n_sends * (n - 1)
    scheduled, received = _loss_count(7, n_sends, n)
    assert scheduled == received
    lost = trials - received
    mean, sd = 0.3 * trials, math.sqrt(trials * 0.3 * 0.7)
    assert abs(lost - mean) < 5 * sd, (lost, mean, sd)
    assert _loss_count(7, n_sends, n) == (scheduled, received)
    assert _loss_count(8, n_sends, n) != (scheduled, received)


def test_loss_uses_given_rng_only() -> None:
    n = 5
    pos = line_positions(n)
    res = []
    for _ in range(2):
        ch = AcousticChannel(ChannelConfig(graph="all", loss_prob=0.5), n)
        np.random.seed(0)  # the legacy global state must not matter
        ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(42))
        ch.deliver(1)
        res.append(ch.has.copy())
        np.random.seed(1)
    np.testing.assert_array_equal(res[0], res[1])
    assert 0 < res[0].sum() < len(res[0])


# ------------------------------------------------------------------- range
def test_range_limit() -> None:
    n = 4
    ch = AcousticChannel(ChannelConfig(max_range=50.0), n)
    pos = np.array([[0.0, 0, 0], [10.0, 0, 0], [30.0, 40.0, 0.0], [0.0, 0.0, 50.1]])
    sched = ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(0))
    assert sched == 2
    np.testing.assert_array_equal(ch.deliver(1), [0, 1, 1, 0])  # exactly 50 m is in range
    np.testing.assert_array_equal(ch.has, [True, True, False])


def test_range_measured_at_send_time() -> None:
    n = 2
    ch = AcousticChannel(ChannelConfig(max_range=20.0, delay_steps=2), n)
    near = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    far = np.array([[0.0, 0, 0], [500.0, 0, 0]])
    ch.transmit(0, all_sent(n), packets_at(0, near), near, np.random.default_rng(0))
    ch.deliver(1)
    ch.deliver(2)
    # Listener moved away while the packet was in flight: it still arrives.
    ch.transmit(2, only(n), packets_at(2, far), far, np.random.default_rng(0))
    assert ch.deliver(3).sum() == 1
    # Sent while far: never arrives.
    ch.transmit(3, all_sent(n), packets_at(3, far), far, np.random.default_rng(0))
    for s in range(4, 8):
        assert ch.deliver(s).sum() == 0
    np.testing.assert_allclose(ch.last[0, PKT_STAMP], 0.0)


def test_range_local_neighbourhood() -> None:
    """leader+neighbours with a range: followers hear only nearby followers."""
    n = 5
    ch = AcousticChannel(ChannelConfig(graph="leader+neighbours", max_range=15.0), n)
    pos = line_positions(n)  # 10 m apart
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(0))
    ch.deliver(1)
    heard = {tuple(map(int, e)) for e, h in zip(ch.edges, ch.has) if h}
    assert heard == {(1, 0), (1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3)}


# ------------------------------------------------------------------- reset
def test_reset_clears_received_and_pending() -> None:
    n = 3
    ch = AcousticChannel(ChannelConfig(delay_steps=2, graph="all"), n)
    pos = line_positions(n)
    rng = np.random.default_rng(0)
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, rng)
    for s in (1, 2, 3):
        ch.deliver(s)
    ch.transmit(3, all_sent(n), packets_at(3, pos), pos, rng)
    assert ch.has.all() and ch.n_pending == ch.n_edges
    ch.reset()
    assert not ch.has.any() and ch.n_pending == 0
    np.testing.assert_array_equal(ch.last, 0.0)
    for s in range(4, 10):
        assert ch.deliver(s).sum() == 0
    assert not ch.has.any()
    # Usable again from step 0.
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, rng)
    for s in (1, 2):
        ch.deliver(s)
    assert ch.deliver(3).sum() == ch.n_edges


# ------------------------------------------------------------------- views
def test_views_are_read_only() -> None:
    ch = AcousticChannel(ChannelConfig(graph="all"), 3)
    for v in (ch.last, ch.has, ch.edges):
        with pytest.raises(ValueError):
            v[0] = 1


def test_latest_from() -> None:
    n = 4
    ch = AcousticChannel(ChannelConfig(graph="leader+neighbours"), n)
    pos = line_positions(n)
    pk = packets_at(0, pos)
    pk0, has0 = ch.latest_from(0)
    assert pk0.shape == (n, PACKET_SIZE) and has0.shape == (n,) and not has0.any()
    ch.transmit(0, only(n, 0, 2), pk, pos, np.random.default_rng(0))
    ch.deliver(1)
    pk0, has0 = ch.latest_from(0)
    np.testing.assert_array_equal(has0, [False, True, True, True])
    np.testing.assert_array_equal(pk0[1:], np.repeat(pk[:1], 3, axis=0))
    np.testing.assert_array_equal(pk0[0], 0.0)
    pk2, has2 = ch.latest_from(2)
    np.testing.assert_array_equal(has2, [False, True, False, True])  # leader has no edge; 2 no self loop
    np.testing.assert_array_equal(pk2[[1, 3]], np.repeat(pk[2:3], 2, axis=0))
    _, has1 = ch.latest_from(1)
    assert not has1.any()  # 1 never sent
    with pytest.raises(ValueError, match="sender"):
        ch.latest_from(n)


def test_latest_from_leader_graph_followers_unheard() -> None:
    n = 3
    ch = AcousticChannel(ChannelConfig(), n)
    pos = line_positions(n)
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(0))
    ch.deliver(1)
    assert not ch.latest_from(1)[1].any()
    np.testing.assert_array_equal(ch.latest_from(0)[1], [False, True, True])


def test_neighbour_table_order_padding_and_leader_excluded() -> None:
    n = 5
    ch = AcousticChannel(ChannelConfig(graph="leader+neighbours"), n)
    pos = np.array([[0.0, 0, 0], [0, 0, 0], [3.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0]])
    pk = packets_at(0, pos)
    ch.transmit(0, only(n, 0, 1, 2, 3), pk, pos, np.random.default_rng(0))  # 4 silent
    ch.deliver(1)
    snd, pkts, valid = ch.neighbour_table(4, pos)
    assert snd.shape == (n, 4) and pkts.shape == (n, 4, PACKET_SIZE) and valid.shape == (n, 4)
    # Listener 0 (leader) listens to nobody in this graph.
    assert not valid[0].any() and np.all(snd[0] == -1) and np.all(pkts[0] == 0.0)
    # Listener 1 at origin: 3 (1 m), 2 (3 m); never the leader; 4 never sent.
    np.testing.assert_array_equal(snd[1], [3, 2, -1, -1])
    np.testing.assert_array_equal(valid[1], [True, True, False, False])
    np.testing.assert_array_equal(pkts[1, 0], pk[3])
    np.testing.assert_array_equal(pkts[1, 1], pk[2])
    np.testing.assert_array_equal(pkts[1, 2:], 0.0)
    # Listener 4 at (0, 2, 0): 1 (2 m), 3 (sqrt 5), 2 (sqrt 13).
    np.testing.assert_array_equal(snd[4], [1, 3, 2, -1])
    # Truncation to k nearest.
    snd2, pkts2, valid2 = ch.neighbour_table(1, pos)
    np.testing.assert_array_equal(snd2[:, 0], [-1, 3, 1, 1, 1])
    assert valid2[1:].all()
    np.testing.assert_array_equal(pkts2[2, 0], pk[1])
    # k larger than the number of possible senders pads.
    snd9, _, valid9 = ch.neighbour_table(9, pos)
    assert snd9.shape == (n, 9) and valid9.sum(axis=1).tolist() == [0, 2, 2, 2, 3]
    # k = 0 gives empty tables.
    s0, p0, v0 = ch.neighbour_table(0, pos)
    assert s0.shape == (n, 0) and p0.shape == (n, 0, PACKET_SIZE) and v0.shape == (n, 0)


def test_neighbour_table_uses_packet_position_and_own_pos() -> None:
    """Distance is between the position in the received packet and the
    listener's own current position, not positions at send time."""
    n = 4
    ch = AcousticChannel(ChannelConfig(graph="all"), n)
    pos = line_positions(n)  # 0, 10, 20, 30
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(0))
    ch.deliver(1)
    own = pos.copy()
    own[1] = [31.0, 0, 0]  # listener 1 moved next to where 3 was
    snd, _, valid = ch.neighbour_table(3, own)
    np.testing.assert_array_equal(snd[1], [3, 2, -1])
    np.testing.assert_array_equal(valid[1], [True, True, False])
    # In the "all" graph the leader lists followers.
    np.testing.assert_array_equal(snd[0], [1, 2, 3])


def test_neighbour_table_ties_broken_by_sender() -> None:
    n = 5
    ch = AcousticChannel(ChannelConfig(graph="leader+neighbours"), n)
    pos = np.array([[9.0, 9, 9], [0, 0, 0], [5.0, 0, 0], [-5.0, 0, 0], [0, 5.0, 0]])
    ch.transmit(0, all_sent(n), packets_at(0, pos), pos, np.random.default_rng(0))
    ch.deliver(1)
    snd, _, _ = ch.neighbour_table(2, pos)
    np.testing.assert_array_equal(snd[1], [2, 3])


def _reference_table(ch: AcousticChannel, k: int, own: np.ndarray) -> np.ndarray:
    ref = np.full((ch.n_agents, k), -1)
    for i in range(ch.n_agents):
        cand = [
            (float(np.sum((ch.last[e, PKT_POS] - own[i]) ** 2)), int(ch.edges[e, 1]))
            for e in range(ch.n_edges)
            if ch.edges[e, 0] == i and ch.edges[e, 1] != 0 and ch.has[e]
        ]
        cand.sort()
        for r, (_, s) in enumerate(cand[:k]):
            ref[i, r] = s
    return ref


@pytest.mark.parametrize("graph", ["leader+neighbours", "all"])
def test_neighbour_table_matches_reference_on_large_graph(graph: str) -> None:
    """Wide rows (> 32 candidates) take the argpartition path; integer grid
    positions give many exact distance ties."""
    n = 60
    rng = np.random.default_rng(3)
    ch = AcousticChannel(ChannelConfig(graph=graph, loss_prob=0.2), n)
    pos = rng.integers(-3, 4, size=(n, 3)).astype(float)
    ch.transmit(0, rng.random(n) < 0.8, packets_at(0, pos), pos, rng)
    ch.deliver(1)
    own = rng.integers(-3, 4, size=(n, 3)).astype(float)
    for k in (1, 3, 7, 70):
        snd, pkts, valid = ch.neighbour_table(k, own)
        np.testing.assert_array_equal(snd, _reference_table(ch, k, own))
        np.testing.assert_array_equal(valid, snd >= 0)
        np.testing.assert_array_equal(pkts[valid][:, PKT_SENDER], snd[valid])


# -------------------------------------------------------------------- misc
def test_pickle_round_trip_keeps_state() -> None:
    n, j = 5, 2
    ch = AcousticChannel(ChannelConfig(graph="all", delay_steps=1, delay_jitter_steps=j, loss_prob=0.2), n)
    pos = line_positions(n)
    rng = np.random.default_rng(11)
    for s in range(6):
        ch.deliver(s)
        ch.transmit(s, all_sent(n), packets_at(s, pos), pos, rng)
    assert ch.n_pending > 0 and ch.has.any()
    clone = pickle.loads(pickle.dumps(ch))
    assert clone.config == ch.config
    np.testing.assert_array_equal(clone.last, ch.last)
    np.testing.assert_array_equal(clone.has, ch.has)
    np.testing.assert_array_equal(clone.edges, ch.edges)
    assert clone.n_pending == ch.n_pending
    rng_a, rng_b = np.random.default_rng(99), np.random.default_rng(99)
    for s in range(6, 14):
        np.testing.assert_array_equal(clone.deliver(s), ch.deliver(s))
        assert clone.transmit(s, all_sent(n), packets_at(s, pos), pos, rng_a) == ch.transmit(
            s, all_sent(n), packets_at(s, pos), pos, rng_b
        )
        np.testing.assert_array_equal(clone.last, ch.last)
    np.testing.assert_array_equal(clone.neighbour_table(2, pos)[0], ch.neighbour_table(2, pos)[0])


def test_transmit_shape_errors() -> None:
    n = 3
    ch = AcousticChannel(ChannelConfig(max_range=10.0), n)
    pos = line_positions(n)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="sent"):
        ch.transmit(0, np.ones(n + 1, bool), packets_at(0, pos), pos, rng)
    with pytest.raises(ValueError, match="packets"):
        ch.transmit(0, all_sent(n), np.zeros((n, 5)), pos, rng)
    with pytest.raises(ValueError, match="positions"):
        ch.transmit(0, all_sent(n), packets_at(0, pos), pos[:2], rng)
    with pytest.raises(ValueError, match="own_pos"):
        ch.neighbour_table(2, pos[:2])
    with pytest.raises(ValueError, match="k"):
        ch.neighbour_table(-1, pos)


def test_single_agent_channel_is_empty() -> None:
    ch = AcousticChannel(ChannelConfig(graph="all"), 1)
    pos = np.zeros((1, 3))
    assert ch.n_edges == 0
    assert ch.transmit(0, all_sent(1), packets_at(0, pos), pos, np.random.default_rng(0)) == 0
    np.testing.assert_array_equal(ch.deliver(1), [0])
    snd, _, valid = ch.neighbour_table(2, pos)
    assert snd.shape == (1, 2) and not valid.any()


def test_500_agent_leader_channel_is_linear() -> None:
    n = 500
    ch = AcousticChannel(ChannelConfig(delay_steps=1, loss_prob=0.1, max_range=4000.0), n)
    assert ch.n_edges == n - 1
    assert ch.last.shape == (n - 1, PACKET_SIZE) and ch.has.shape == (n - 1,)
    assert ch.buffer_shape == (2, 1, n - 1, PACKET_SIZE)  # O(N) storage
    rng = np.random.default_rng(0)
    pos = line_positions(n)  # 10 m spacing: agents beyond 4000 m are out of range
    total = 0
    for s in range(20):
        total += int(ch.deliver(s).sum())
        ch.transmit(s, all_sent(n), packets_at(s, pos), pos, rng)
    total += int(ch.deliver(20).sum()) + int(ch.deliver(21).sum())
    in_range = 400  # followers 1..400
    expected = 20 * in_range * 0.9
    assert abs(total - expected) < 5 * math.sqrt(20 * in_range * 0.09)
    assert not ch.has[in_range:].any() and ch.has[:in_range].all()
    snd, _, valid = ch.neighbour_table(3, pos)
    assert not valid.any()  # only the leader is heard in this graph


def test_draws_do_not_depend_on_what_was_sent() -> None:
    """A fixed-shape block per transmit: two runs that send differently consume the same
    uniforms, so every later draw (and every other stream of the env) stays aligned."""
    n = 5
    cfg = ChannelConfig(graph="all", delay_jitter_steps=2, loss_prob=0.2)
    a, b = AcousticChannel(cfg, n), AcousticChannel(cfg, n)
    ra, rb = np.random.default_rng(3), np.random.default_rng(3)
    pos = line_positions(n)
    for s in range(12):
        a.deliver(s)
        b.deliver(s)
        a.transmit(s, all_sent(n), packets_at(s, pos), pos, ra)
        b.transmit(s, only(n, s % n) if s % 3 else np.zeros(n, bool), packets_at(s, pos), pos, rb)
        assert ra.bit_generator.state == rb.bit_generator.state
