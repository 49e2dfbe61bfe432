"""Acoustic broadcast channel between the vehicles of a formation (the packet's layout and what it
carries are in :mod:`auv_marl.packets`).

A triggered agent broadcasts a fixed-layout packet (its own state and a time
stamp).  Every listener that listens to that sender on the *listening graph*
receives it after a delay (``1 + delay_steps`` control steps plus an optional
random jitter), unless the delivery is lost or the listener is out of range at
send time.  Each listener keeps, per sender, the last (newest by time stamp)
packet it has received.

All state lives on the edge list of the listening graph, so a "leader" graph
costs O(N) memory and work, not O(N^2).  The per-step path (:meth:`transmit`,
:meth:`deliver`, :meth:`latest_from`, :meth:`neighbour_table`) is vectorised.

Step contract
-------------
``deliver(step)`` must be called for every control step ``step`` at which
packets may arrive, and before ``transmit(step)`` of the same step.  Both usual
env orders satisfy this::

    transmit(k); deliver(k + 1); observe(k + 1)      # or
    deliver(k); observe(k); transmit(k)

A packet sent at step ``k`` is available after ``deliver(k + 1 + delay_steps +
jitter)``.  If a ring-buffer slot still holds undelivered packets when
``transmit`` needs it, a :class:`RuntimeError` is raised rather than silently
mixing arrival steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .packets import (
    DEFAULT_PACKET_ACCELERATION,
    DEFAULT_PACKET_BYTES,
    DEFAULT_PACKET_RATE,
    PACKET_ACCELERATIONS,
    PACKET_SIZE,
    PKT_POS,
    PKT_STAMP,
    STATE_FRAME_BYTES,
)
from .validation import MAX_INT, choice, integer, number

__all__ = [
    "GRAPHS",
    "ChannelConfig",
    "listening_graph",
    "BatchChannel",
    "AcousticChannel",
]

GRAPHS: tuple[str, ...] = ("leader", "leader+neighbours", "all")
"""Accepted values of :attr:`ChannelConfig.graph`."""

LEADER: int = 0
"""Index of the leader agent."""


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelConfig:
    """Parameters of the acoustic channel. The default delivers every broadcast, at once, without
    loss, at any range, under an acoustic modem's capacity
    (:data:`~auv_marl.packets.DEFAULT_PACKET_RATE`: one frame per 2 s per vehicle)."""

    delay_steps: int = 0
    """Extra delivery delay in control steps (>= 0). 0: a packet sent at step
    k is available at step k + 1."""

    delay_jitter_steps: int = 0
    """If > 0, each (listener, sender) delivery gets an extra uniform random
    integer delay in [0, delay_jitter_steps] control steps."""

    loss_prob: float = 0.0
    """Independent probability that one delivery is lost, in [0, 1)."""

    max_range: float = math.inf
    """Acoustic range (m), > 0; a listener farther than this from the sender at
    send time receives nothing. ``inf`` means unlimited."""

    graph: str = "leader"
    """Listening graph, one of :data:`GRAPHS`: "leader" (followers listen to
    the leader), "leader+neighbours" (followers listen to the leader and every
    other follower), "all" (everyone listens to everyone else)."""

    packet_acceleration: str = DEFAULT_PACKET_ACCELERATION
    """What a packet's feed-forward acceleration is, one of
    :data:`~auv_marl.packets.PACKET_ACCELERATIONS` (the options, what each knows and the sources:
    :mod:`auv_marl.packets`). Default "reference": the acceleration of the reference the sender
    tracks, as it knows it."""

    packet_rate: float = DEFAULT_PACKET_RATE
    """Broadcasts per second each vehicle's modem makes at most, > 0 (``inf``: every step may
    broadcast, the paper's idealisation). A vehicle that triggers while its modem is busy updates
    its actuator at once, and its broadcast waits for the modem
    (:func:`~auv_marl.packets.modem_send`: sent at the first free step, with its state then)."""

    packet_bytes: int = DEFAULT_PACKET_BYTES
    """Bytes one broadcast frame carries, at least the state frame's
    (:data:`~auv_marl.packets.STATE_FRAME_BYTES`)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "packet_rate", number("ChannelConfig.packet_rate", self.packet_rate, 0.0, finite=False))
        set_(
            self,
            "packet_bytes",
            integer("ChannelConfig.packet_bytes", self.packet_bytes, STATE_FRAME_BYTES, MAX_INT),
        )
        # at most MAX_INT (2**53) steps: past the allocation limit long before, but the bound keeps
        # the buffer's size arithmetic in floats that never overflow
        set_(self, "delay_steps", integer("ChannelConfig.delay_steps", self.delay_steps, 0, MAX_INT))
        set_(
            self,
            "delay_jitter_steps",
            integer("ChannelConfig.delay_jitter_steps", self.delay_jitter_steps, 0, MAX_INT),
        )
        set_(
            self,
            "loss_prob",
            number("ChannelConfig.loss_prob", self.loss_prob, 0.0, strict=False, high=1.0, high_strict=True),
        )
        set_(self, "max_range", number("ChannelConfig.max_range", self.max_range, 0.0, finite=False))
        choice("ChannelConfig.graph", self.graph, GRAPHS)
        choice("ChannelConfig.packet_acceleration", self.packet_acceleration, PACKET_ACCELERATIONS)

    @property
    def ideal(self) -> bool:
        """True when there is no extra delay, no loss, unlimited range and no modem limit (every
        broadcast goes at once)."""
        return (
            math.isinf(self.packet_rate)
            and self.delay_steps == 0
            and self.delay_jitter_steps == 0
            and self.loss_prob == 0.0
            and math.isinf(self.max_range)
        )


# --------------------------------------------------------------------------
# Listening graph
# --------------------------------------------------------------------------
def listening_graph(n_agents: int, graph: str) -> np.ndarray:
    """Edges ``(E, 2)`` of ``(listener, sender)``, no self loops, sorted
    lexicographically by listener then sender.

    "leader": E = N - 1; "leader+neighbours": E = (N - 1)^2; "all": E = N(N - 1).
    """
    n = integer("n_agents", n_agents, 1)
    if graph == "leader":
        listeners = np.arange(1, n, dtype=np.int64)
        return np.stack([listeners, np.zeros_like(listeners)], axis=1)
    if graph not in GRAPHS:
        raise ValueError(f"graph must be one of {GRAPHS}, got {graph!r}")
    listener, sender = np.divmod(np.arange(n * n, dtype=np.int64), n)
    keep = listener != sender
    if graph == "leader+neighbours":
        keep &= listener != LEADER
    return np.stack([listener[keep], sender[keep]], axis=1)


# --------------------------------------------------------------------------
# Channel
# --------------------------------------------------------------------------
class BatchChannel:
    """Broadcast channels of ``B`` independent episodes over one listening graph, advanced
    together: every array has the episode as its leading axis.

    Episodes may differ in delay, jitter, loss and range (one :class:`ChannelConfig` each, all
    with the same ``graph``). The ring buffer of pending packets is indexed by the *tick* (the
    caller's global step counter, the same for every episode; an episode's own step count may
    differ after an auto-reset) modulo ``max(delay_steps + delay_jitter_steps) + 1`` slots.

    State (per episode ``b`` and edge ``e = (listener, sender)``): ``last[b, e]`` the last packet
    received, ``has[b, e]`` whether any was, and the pending packets ``(slots, B, E,
    PACKET_SIZE)`` with their mask. Picklable (plain numpy state). All randomness comes from the
    generators passed to :meth:`transmit`.
    """

    def __init__(self, configs, n_agents: int, n_slots: int | None = None) -> None:
        configs = tuple(configs)
        if not configs:
            raise ValueError("configs: need at least one ChannelConfig")
        for c in configs:
            if not isinstance(c, ChannelConfig):
                raise ValueError(f"config must be a ChannelConfig, got {type(c).__name__}")
        graphs = {c.graph for c in configs}
        if len(graphs) != 1:
            raise ValueError(f"configs: one graph per batch, got {sorted(graphs)}")
        self.configs = list(configs)
        self.batch = len(configs)
        self._edges = listening_graph(n_agents, configs[0].graph)
        self.n_agents = int(n_agents)
        self.n_edges = int(self._edges.shape[0])
        need = max(c.delay_steps + c.delay_jitter_steps for c in configs) + 1
        self.n_slots = need if n_slots is None else int(n_slots)
        if self.n_slots < need:
            raise ValueError(f"n_slots: {self.n_slots} cannot hold a delay of {need - 1} steps")

        self._lst = np.ascontiguousarray(self._edges[:, 0])
        self._snd = np.ascontiguousarray(self._edges[:, 1])
        # Edges grouped by sender (CSR) for latest_from.
        self._by_sender = np.argsort(self._snd, kind="stable")
        self._sender_ptr = np.zeros(self.n_agents + 1, dtype=np.int64)
        np.cumsum(np.bincount(self._snd, minlength=self.n_agents), out=self._sender_ptr[1:])
        # Edges whose sender is not the leader, laid out as a padded (listener, column) table for
        # neighbour_table; columns follow sender order (edges are sorted by listener, then sender).
        nb = np.flatnonzero(self._snd != LEADER)
        nb_lst = self._lst[nb]
        counts = np.bincount(nb_lst, minlength=self.n_agents)
        width = int(counts.max()) if nb.size else 0
        col = np.arange(nb.size) - (np.cumsum(counts) - counts)[nb_lst]
        self._nb_edges = nb
        self._nb_lst = nb_lst
        self._nb_width = width
        self._nb_flat = nb_lst * width + col
        self._nb_table = np.zeros(self.n_agents * width, dtype=np.int64)
        self._nb_table[self._nb_flat] = nb
        self._nb_table = self._nb_table.reshape(self.n_agents, width)
        self._nb_row_offset = np.arange(0, self.n_agents * width, max(width, 1))[:, None]

        b = self.batch
        self._delay = np.zeros(b, dtype=np.int64)
        self._jitter = np.zeros(b, dtype=np.int64)
        self._loss = np.zeros(b)
        self._range2 = np.zeros(b)
        self._n_draws = np.zeros(b, dtype=np.int64)
        self.configs = list(configs)
        for i, c in enumerate(configs):
            self.configure(i, c)

        b, e = self.batch, self.n_edges
        self._last = np.zeros((b, e, PACKET_SIZE), dtype=np.float64)
        self._has = np.zeros((b, e), dtype=bool)
        self._pend = np.zeros((self.n_slots, b, e, PACKET_SIZE), dtype=np.float64)
        self._pmask = np.zeros((self.n_slots, b, e), dtype=bool)
        # Arrival tick held by each slot, -1 when the slot is empty.
        self._slot_step = np.full(self.n_slots, -1, dtype=np.int64)

    def configure(self, b: int, config: ChannelConfig) -> None:
        """Make ``config`` episode b's channel (same graph as the batch; its delay must fit the
        ring buffer). Takes effect for the packets sent from now on."""
        if config.graph != self.configs[0].graph:
            raise ValueError(f"episode {b}: the channel's graph is shared by the batch")
        if config.delay_steps + config.delay_jitter_steps >= self.n_slots:
            raise ValueError(
                f"episode {b}: a delay of {config.delay_steps + config.delay_jitter_steps} steps does not "
                f"fit the batch's {self.n_slots} slots"
            )
        self.configs[b] = config
        self._delay[b] = 1 + config.delay_steps
        self._jitter[b] = config.delay_jitter_steps
        self._loss[b] = config.loss_prob
        r = config.max_range  # a range past 1e150 m is unlimited (its square would overflow)
        self._range2[b] = r**2 if r < 1e150 else math.inf
        self._n_draws[b] = int(config.loss_prob > 0.0) + int(config.delay_jitter_steps > 0)
        self._ranged = bool(np.isfinite(self._range2).any())
        self._random = bool(self._n_draws.any())

    # ----------------------------------------------------------------- views
    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int ``(listener, sender)`` edges (read-only view)."""
        return _ro(self._edges)

    @property
    def listeners(self) -> np.ndarray:
        """(E,) listener of each edge (read-only view)."""
        return _ro(self._lst)

    @property
    def senders(self) -> np.ndarray:
        """(E,) sender of each edge (read-only view)."""
        return _ro(self._snd)

    @property
    def draws(self) -> bool:
        """Whether some episode's channel is random (loss or jitter): then :meth:`transmit` draws
        a block every call and must be called every step, sending or not."""
        return self._random

    @property
    def buffer_shape(self) -> tuple[int, ...]:
        """Shape of the pending-packet ring buffer: (slots, B, E, PACKET_SIZE), O(E) per episode."""
        return self._pend.shape

    # ------------------------------------------------------------ lifecycle
    def reset(self, episodes=None) -> None:
        """Forget every received and pending packet of ``episodes`` (a (B,) mask or indices;
        default: all)."""
        sel = slice(None) if episodes is None else episodes
        self._last[sel] = 0.0
        self._has[sel] = False
        self._pend[:, sel] = 0.0
        self._pmask[:, sel] = False
        if episodes is None:
            self._slot_step.fill(-1)

    def transmit(self, tick: int, sent, packets, positions, rngs=None) -> np.ndarray:
        """Broadcast, in every episode, the packets of the agents with ``sent`` (B, N) True.

        Every edge whose sender sent is scheduled for delivery at ``tick + 1 + delay_steps +
        jitter`` unless it is lost (probability ``loss_prob``) or the listener is farther than
        ``max_range`` from the sender (between ``positions`` (B, N, 3) at send time). In an
        episode with loss or jitter, one ``rngs[b].random((n_draws, E))`` call draws a uniform
        per edge for each (loss first, then jitter as ``floor(u * (J + 1))``), *whatever was
        sent*: the draws are a fixed-shape block per call, so two runs that trigger differently
        see the same channel (call it every step, as the core does). If an edge already has a
        pending packet arriving at the same tick, the newer time stamp wins.

        Returns (B,) int: the deliveries scheduled per episode.
        """
        b, n = self.batch, self.n_agents
        sent = np.asarray(sent, dtype=bool)
        packets = np.asarray(packets, dtype=np.float64)
        if sent.shape != (b, n):
            raise ValueError(f"transmit: sent must have shape ({b}, {n}), got {sent.shape}")
        if packets.shape != (b, n, PACKET_SIZE):
            raise ValueError(
                f"transmit: packets must have shape ({b}, {n}, {PACKET_SIZE}), got {packets.shape}"
            )
        if self._ranged:
            positions = np.asarray(positions, dtype=np.float64)
            if positions.shape != (b, n, 3):
                raise ValueError(f"transmit: positions must have shape ({b}, {n}, 3), got {positions.shape}")
        if not self.n_edges:
            return np.zeros(b, dtype=np.int64)
        keep = sent[:, self._snd]  # (B, E) edges whose sender sent
        extra = None
        if self._random:
            # each episode's block from its own generator; the tests on them over the batch at once
            drawing = np.flatnonzero(self._n_draws)
            block = np.zeros((b, 2, self.n_edges))
            for i in drawing.tolist():
                k = int(self._n_draws[i])
                block[i, :k] = rngs[i].random((k, self.n_edges))
            first = block[:, 0]
            last = block[np.arange(b), np.maximum(self._n_draws, 1) - 1]
            lossy = self._loss > 0.0
            keep &= ~lossy[:, None] | (first >= self._loss[:, None])
            if self._jitter[drawing].any():
                extra = np.where(
                    (self._jitter > 0)[:, None], (last * (self._jitter + 1)[:, None]).astype(np.int64), 0
                )
        if self._ranged:
            d2 = _dist2(positions[:, self._lst], positions[:, self._snd])
            keep &= ~np.isfinite(self._range2)[:, None] | (d2 <= self._range2[:, None])
        if not keep.any():
            return np.zeros(b, dtype=np.int64)

        # every slot a sending episode may use is marked with its arrival tick, jitter range
        # included, so a skipped deliver() is caught whatever the draws were (the whole window the
        # sending episodes may use: its ticks map to distinct slots)
        sending = keep.any(axis=1)
        lo = tick + self._delay[sending]
        ticks = np.arange(lo.min(), (lo + self._jitter[sending]).max() + 1)
        slots = ticks % self.n_slots
        held = self._slot_step[slots]
        stale = (held >= 0) & (held != ticks)
        if stale.any():
            raise RuntimeError(_stale_msg(int(held[stale][0]), tick))
        self._slot_step[slots] = ticks

        bi, ei = np.nonzero(keep)
        si = tick + self._delay[bi]  # the arrival tick of each delivery, then its slot
        if extra is not None:
            si += extra[bi, ei]
        si %= self.n_slots
        new = packets[bi, self._snd[ei]]
        ok = ~self._pmask[si, bi, ei] | (new[:, PKT_STAMP] > self._pend[si, bi, ei, PKT_STAMP])
        if not ok.all():
            si, bi, ei, new = si[ok], bi[ok], ei[ok], new[ok]
        self._pend[si, bi, ei] = new
        self._pmask[si, bi, ei] = True
        return np.bincount(bi, minlength=b)

    def deliver(self, tick: int) -> np.ndarray:
        """Move the packets arriving at ``tick`` into the "last received" store, only where the
        arriving stamp is newer than the stored one (an older packet arriving late never
        overwrites newer information).

        Returns ``(B, N)`` int: number of fresh packets each listener got.
        """
        s = tick % self.n_slots
        if self._slot_step[s] != tick:
            return np.zeros((self.batch, self.n_agents), dtype=np.int64)
        self._slot_step[s] = -1
        pmask = self._pmask[s]
        pend = self._pend[s]
        fresh = pmask & (~self._has | (pend[..., PKT_STAMP] > self._last[..., PKT_STAMP]))
        pmask.fill(False)
        np.copyto(self._last, pend, where=fresh[..., None])
        self._has |= fresh
        counts = np.zeros((self.batch, self.n_agents), dtype=np.int64)
        bi, ei = np.nonzero(fresh)
        np.add.at(counts, (bi, self._lst[ei]), 1)
        return counts

    # ------------------------------------------------------ observation API
    def latest_from(self, sender: int) -> tuple[np.ndarray, np.ndarray]:
        """Last packet every listener received from ``sender``: ``packets (B, N, PACKET_SIZE)``
        (zeros where none) and ``has (B, N)`` bool (False where nothing was received or there
        is no edge from ``sender`` to that listener)."""
        sender = integer("latest_from: sender", sender, 0, self.n_agents - 1)
        e = self._by_sender[self._sender_ptr[sender] : self._sender_ptr[sender + 1]]
        out = np.zeros((self.batch, self.n_agents, PACKET_SIZE), dtype=np.float64)
        has = np.zeros((self.batch, self.n_agents), dtype=bool)
        lst = self._lst[e]
        out[:, lst] = self._last[:, e]
        has[:, lst] = self._has[:, e]
        return out, has

    def neighbour_table(self, k: int, own_pos) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to ``k`` received packets per listener from non-leader senders, nearest first by
        distance between the packet's position and the listener's ``own_pos`` (B, N, 3) (ties
        broken by sender id).

        Returns ``senders (B, N, k)`` int (-1 padding), ``packets (B, N, k, PACKET_SIZE)`` (zero
        padding) and ``valid (B, N, k)`` bool.
        """
        k = integer("neighbour_table: k", k, 0)
        b, n = self.batch, self.n_agents
        own_pos = np.asarray(own_pos, dtype=np.float64)
        if own_pos.shape != (b, n, 3):
            raise ValueError(f"neighbour_table: own_pos must have shape ({b}, {n}, 3), got {own_pos.shape}")
        g = self._nb_width
        if k == 0 or g == 0:
            return (
                np.full((b, n, k), -1, dtype=np.int64),
                np.zeros((b, n, k, PACKET_SIZE), dtype=np.float64),
                np.zeros((b, n, k), dtype=bool),
            )
        nb = self._nb_edges
        d2 = _dist2(self._last[:, nb, PKT_POS], own_pos[:, self._nb_lst])
        d2[~self._has[:, nb]] = np.inf  # nothing received yet: never a neighbour
        dist = np.full((b, n * g), np.inf)
        dist[:, self._nb_flat] = d2
        dist = dist.reshape(b * n, g)
        if k >= g or g <= _FULL_SORT_WIDTH:
            order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        else:
            order = _k_nearest_columns(dist, k)
        m = order.shape[1]
        flat = order.reshape(b, n, m) + self._nb_row_offset
        bi = np.arange(b)[:, None, None]
        valid = dist.reshape(b, n * g)[bi, flat] < np.inf  # False for inf and NaN
        e = self._nb_table.ravel()[flat]
        senders = np.where(valid, self._snd[e], -1)
        packets = self._last[bi, e]
        packets[~valid] = 0.0
        if k > g:  # fewer candidate senders than k: pad
            pad = k - g
            senders = np.concatenate([senders, np.full((b, n, pad), -1, dtype=np.int64)], axis=2)
            packets = np.concatenate([packets, np.zeros((b, n, pad, PACKET_SIZE))], axis=2)
            valid = np.concatenate([valid, np.zeros((b, n, pad), dtype=bool)], axis=2)
        return senders, packets, valid

    @property
    def n_pending(self) -> int:
        """Number of packets in flight (all episodes)."""
        return int(np.count_nonzero(self._pmask))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(batch={self.batch}, n_agents={self.n_agents}, n_edges={self.n_edges}, "
            f"n_slots={self.n_slots})"
        )


class AcousticChannel(BatchChannel):
    """The channel of one episode: :class:`BatchChannel` with ``B = 1`` and the episode axis
    dropped from every argument and result.

    Step contract: ``deliver(step)`` must be called for every control step at which packets may
    arrive, and before ``transmit(step)`` of the same step (see the module docstring).
    """

    def __init__(self, config: ChannelConfig, n_agents: int) -> None:
        if not isinstance(config, ChannelConfig):
            raise ValueError(f"config must be a ChannelConfig, got {type(config).__name__}")
        super().__init__((config,), n_agents)
        self.config = config

    @property
    def last(self) -> np.ndarray:
        """(E, PACKET_SIZE) last packet received on each edge (read-only view; zeros where
        ``has`` is False)."""
        return _ro(self._last[0])

    @property
    def has(self) -> np.ndarray:
        """(E,) bool, whether each edge has received any packet (read-only view)."""
        return _ro(self._has[0])

    def reset(self) -> None:
        """Forget every received and pending packet."""
        super().reset()

    def transmit(self, step: int, sent, packets, positions, rng) -> int:
        """:meth:`BatchChannel.transmit` for one episode: ``sent`` (N,), ``packets`` (N,
        PACKET_SIZE), ``positions`` (N, 3), one generator; returns the deliveries scheduled."""
        n = self.n_agents
        sent, packets = np.asarray(sent, dtype=bool), np.asarray(packets, dtype=np.float64)
        if sent.shape != (n,):
            raise ValueError(f"transmit: sent must have shape ({n},), got {sent.shape}")
        if packets.shape != (n, PACKET_SIZE):
            raise ValueError(f"transmit: packets must have shape ({n}, {PACKET_SIZE}), got {packets.shape}")
        if self._ranged:
            positions = np.asarray(positions, dtype=np.float64)
            if positions.shape != (n, 3):
                raise ValueError(f"transmit: positions must have shape ({n}, 3), got {positions.shape}")
            positions = positions[None]
        return int(super().transmit(step, sent[None], packets[None], positions, (rng,))[0])

    def deliver(self, step: int) -> np.ndarray:
        """(N,) int: number of fresh packets each listener got at ``step``."""
        return super().deliver(step)[0]

    def latest_from(self, sender: int) -> tuple[np.ndarray, np.ndarray]:
        """``packets (N, PACKET_SIZE)`` and ``has (N,)`` from ``sender``."""
        out, has = super().latest_from(sender)
        return out[0], has[0]

    def neighbour_table(self, k: int, own_pos) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``senders (N, k)``, ``packets (N, k, PACKET_SIZE)``, ``valid (N, k)``."""
        n = self.n_agents
        own_pos = np.asarray(own_pos, dtype=np.float64)
        if own_pos.shape != (n, 3):
            raise ValueError(f"neighbour_table: own_pos must have shape ({n}, 3), got {own_pos.shape}")
        s, p, v = super().neighbour_table(k, own_pos[None])
        return s[0], p[0], v[0]

    def __repr__(self) -> str:
        return (
            f"AcousticChannel(n_agents={self.n_agents}, n_edges={self.n_edges}, "
            f"n_slots={self.n_slots}, config={self.config!r})"
        )


_FULL_SORT_WIDTH = 32
"""Up to this many candidate neighbours per listener, neighbour_table sorts
whole rows; above it, it selects the k nearest with argpartition first."""


def _k_nearest_columns(dist: np.ndarray, k: int) -> np.ndarray:
    """Column indices (n, k) of the k smallest entries of each row of ``dist``
    (0 < k < dist.shape[1]), ascending by value, ties by column -- the same
    result as a stable full-row argsort, in O(n * width)."""
    n = dist.shape[0]
    dist = np.where(np.isnan(dist), np.inf, dist)
    part = np.argpartition(dist, k - 1, axis=1)[:, :k]
    kth = np.take_along_axis(dist, part, axis=1).max(axis=1)[:, None]
    less = dist < kth
    eq = dist == kth
    need = k - np.count_nonzero(less, axis=1)
    sel = less | (eq & (np.cumsum(eq, axis=1) <= need[:, None]))
    cols = np.nonzero(sel)[1].reshape(n, k)  # exactly k per row, column order
    by_value = np.argsort(np.take_along_axis(dist, cols, axis=1), axis=1, kind="stable")
    return np.take_along_axis(cols, by_value, axis=1)


def _dist2(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Row-wise squared distances between two (..., 3) point arrays."""
    d = p - q
    d *= d
    return d[..., 0] + d[..., 1] + d[..., 2]


def _ro(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


def _stale_msg(held: int, step: int) -> str:
    return (
        f"transmit(step={step}): packets due at step {held} were never delivered; "
        f"call deliver(s) for every step s, and deliver(step) before transmit(step)"
    )
