"""Named layout of the flat observation vector, so that scripted policies never index by magic
numbers: ``layout.unpack(obs)["ref_pos"]``.

The layout depends only on the observation sizes (preview points, neighbour and obstacle slots),
the agent count and the action mode: its bounds are fixed (:data:`POSITION_BOUND`,
:data:`TIME_BOUND`, ...), not taken from a scenario, so a policy trained on one scenario is
accepted on another with the same signature (:attr:`ObsLayout.signature`). The version
(:data:`OBS_VERSION`) changes whenever a field's meaning, order or bound does.

Version history: 1 -- fixed bounds (before it the time bounds were the scenario's duration + 1 s
and the position bounds its arena); the action mode in the signature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .jit import kernel

__all__ = [
    "ObsLayout",
    "FIELD_DOCS",
    "ObsInputs",
    "build_observation",
    "fill_observation",
    "OBS_VERSION",
    "ACTION_MODES",
    "POSITION_BOUND",
    "TIME_BOUND",
    "SPEED_BOUND",
    "ACTION_SIZE",
    "PLAN_MOVE_SIZE",
    "INTENT_SIZE",
    "MAX_PLAN_MOVES",
    "action_size",
    "agent_names",
]

OBS_VERSION = 1
"""Version of the observation layout (see the module docstring's history)."""
ACTION_SIZE = 5
"""Width of one agent's action under the zero-order hold: X, Y, Z, N (normalised) and the trigger
(> 0 triggers)."""
PLAN_MOVE_SIZE = 4
"""Width of one move of a plan: X, Y, Z, N (normalised)."""
MAX_PLAN_MOVES = 64
"""The longest plan an actuator plays (``Scenario.plan_moves``)."""


INTENT_SIZE = 3
"""Width of the intended NED acceleration an agent supplies for its packets when they carry the
``commanded`` feed-forward (:mod:`auv_marl.packets`)."""


def action_size(plan_moves: int = 1, intent: bool = False) -> int:
    """Width of one agent's action when its actuator plays plans of ``plan_moves`` moves: the first
    move and the trigger (:data:`ACTION_SIZE`), then the moves of the next steps, 4 each (one move
    is the zero-order hold); then, where its packets carry the ``commanded`` feed-forward
    (``intent``), the NED acceleration its controller intends (:data:`INTENT_SIZE`, m/s^2)."""
    return ACTION_SIZE + PLAN_MOVE_SIZE * (plan_moves - 1) + (INTENT_SIZE if intent else 0)


def agent_names(n: int) -> list[str]:
    """The env's names of ``n`` AUVs (``FormationEnv.possible_agents``): ``auv_0`` is the leader."""
    return [f"auv_{i}" for i in range(n)]


ACTION_MODES = ("moment", "heading")
"""What the action's fourth component commands: the yaw moment N, or a heading set-point held by
the vehicle's autopilot."""
POSITION_BOUND = 1000.0
"""m: bound of every position-like field (a scenario's arena may not exceed it)."""
TIME_BOUND = 3600.0
"""s: bound of every time-like field (time, ages, time since trigger); the age of a packet never
received. A scenario's episode may not be longer."""
SPEED_BOUND = 50.0
"""m/s or rad/s beyond which a vehicle's state is not sane (the core truncates the episode as
diverged: :data:`auv_marl.core.V_BOUND`); a scenario's reference path may not be faster."""

#: What each field holds (units); the README's observation table is generated from this.
FIELD_DOCS = {
    "pos": "own NED position (measured), m",
    "euler": "own roll, pitch, yaw (phi, theta, psi), rad",
    "nu": "own body velocity (u, v, w, p, q, r), m/s and rad/s",
    "vel_ned": "own NED velocity R(Theta) v, m/s",
    "role": "1 for the leader, 0 for a follower",
    "index": "agent index / (N - 1) (0 for a team of one)",
    "offset": "own formation offset o_i in NED (leader: 0), m",
    "time": "episode time, s",
    "ref_pos": "leader: reference position now; follower: position in the last leader packet, m",
    "ref_vel": "the same for velocity, m/s",
    "ref_acc": "the same for acceleration, m/s^2",
    "ref_psi": "leader: reference heading now; follower: heading in the last leader packet, rad",
    "ref_r": "leader: heading rate of the reference path now; follower: yaw rate in the last leader "
    "packet, rad/s",
    "ref_age": "age of that information (leader: 0), s",
    "ref_valid": "1 if there is any (a follower before the leader's first packet: 0)",
    "preview_pos": "leader only: reference positions at t + k * preview_dt, k = 1..P (follower: 0), m",
    "preview_vel": "leader only: reference velocities at the same times, m/s",
    "nb_valid": "neighbour slot holds a received packet (1) or is empty (0)",
    "nb_id": "sender index of the packet in the slot",
    "nb_offset": "the sender's formation offset o_j in NED, m",
    "nb_pos": "position in the sender's last packet, m",
    "nb_vel": "velocity in the sender's last packet, m/s",
    "nb_age": "age of that packet, s",
    "obs_valid": "obstacle slot holds an obstacle within sensor range (1) or is empty (0)",
    "obs_kind": "0 sphere, 1 vertical cylinder",
    "obs_rel": "obstacle centre minus own position (cylinder: horizontal only), m",
    "obs_radius": "obstacle radius, m",
    "obs_distance": "signed distance from own position to the obstacle surface, m",
    "held_tau": "the command the actuator holds, X, Y, Z, N normalised by the force limits",
    "since_trigger": "time since own last trigger (or since the episode start), s",
}


@dataclass(frozen=True)
class ObsLayout:
    """Field name -> (slice, shape) over a flat float32 vector, with finite bounds."""

    preview: int
    neighbours: int
    obstacles: int
    n_agents: int
    action_mode: str = "moment"
    plan_moves: int = 1
    """Moves per plan the actuator plays (1: the zero-order hold): the action's width."""
    intent: bool = False
    """The action ends with the intended acceleration (the ``commanded`` packet option)."""

    #: the value of an absent time (the age of a packet never received), s
    horizon = TIME_BOUND

    def __post_init__(self):
        P, K, O = self.preview, self.neighbours, self.obstacles
        shapes = {
            "pos": (3,),
            "euler": (3,),
            "nu": (6,),
            "vel_ned": (3,),
            "role": (1,),
            "index": (1,),
            "offset": (3,),
            "time": (1,),
            "ref_pos": (3,),
            "ref_vel": (3,),
            "ref_acc": (3,),
            "ref_psi": (1,),
            "ref_r": (1,),
            "ref_age": (1,),
            "ref_valid": (1,),
            "preview_pos": (P, 3),
            "preview_vel": (P, 3),
            "nb_valid": (K,),
            "nb_id": (K,),
            "nb_offset": (K, 3),
            "nb_pos": (K, 3),
            "nb_vel": (K, 3),
            "nb_age": (K,),
            "obs_valid": (O,),
            "obs_kind": (O,),
            "obs_rel": (O, 3),
            "obs_radius": (O,),
            "obs_distance": (O,),
            "held_tau": (4,),
            "since_trigger": (1,),
        }
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode: {self.action_mode!r} is not one of {ACTION_MODES}")
        a, T, V, ANG, ACC = POSITION_BOUND, TIME_BOUND, 10.0, np.pi, 50.0
        bounds = {
            "pos": a,
            "euler": ANG,
            "nu": V,
            "vel_ned": V,
            "role": (0, 1),
            "index": (0, 1),
            "offset": a,
            "time": (0, T),
            "ref_pos": a,
            "ref_vel": V,
            "ref_acc": ACC,
            "ref_psi": ANG,
            "ref_r": V,
            "ref_age": (0, T),
            "ref_valid": (0, 1),
            "preview_pos": a,
            "preview_vel": V,
            "nb_valid": (0, 1),
            "nb_id": (0, max(self.n_agents - 1, 0)),
            "nb_offset": a,
            "nb_pos": a,
            "nb_vel": V,
            "nb_age": (0, T),
            "obs_valid": (0, 1),
            "obs_kind": (0, 1),
            "obs_rel": 2 * a,
            "obs_radius": (0, a),
            "obs_distance": (-a, a),
            "held_tau": 1.0,
            "since_trigger": (0, T),
        }
        slices, lo, hi, start = {}, [], [], 0
        for name, shape in shapes.items():
            size = int(np.prod(shape))
            slices[name] = (slice(start, start + size), shape)
            b = bounds[name]
            l, h = (-b, b) if np.isscalar(b) else b
            lo.append(np.full(size, l, dtype=np.float32))
            hi.append(np.full(size, h, dtype=np.float32))
            start += size
        object.__setattr__(self, "_slices", slices)
        object.__setattr__(self, "slices", {name: sl for name, (sl, _) in slices.items()})
        object.__setattr__(self, "size", start)
        object.__setattr__(self, "low", np.concatenate(lo))
        object.__setattr__(self, "high", np.concatenate(hi))

    @property
    def version(self) -> str:
        """``"obs-v<OBS_VERSION>/<action_mode>"``: what a checkpoint records and is matched on."""
        return f"obs-v{OBS_VERSION}/{self.action_mode}"

    @property
    def signature(self) -> dict:
        """Everything a trained policy depends on: version and action mode, agent count, slot
        sizes, the observation size and the action shape."""
        return {
            "version": self.version,
            "n_agents": self.n_agents,
            "preview": self.preview,
            "neighbours": self.neighbours,
            "obstacles": self.obstacles,
            "size": self.size,
            "action_shape": (self.action_size,),
        }

    @property
    def action_size(self) -> int:
        """Width of one agent's action (:func:`action_size`)."""
        return action_size(self.plan_moves, self.intent)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._slices)

    def slice(self, name: str) -> slice:
        return self._slices[name][0]

    def shape(self, name: str) -> tuple[int, ...]:
        return self._slices[name][1]

    def unpack(self, obs) -> dict[str, np.ndarray]:
        """Named views (no copies) of one observation (size,) or a batch (..., size); scalar
        fields come back with shape (...,) rather than (..., 1)."""
        obs = np.asarray(obs)
        if obs.shape[-1] != self.size:
            raise ValueError(f"observation: expected a trailing axis of {self.size}, got shape {obs.shape}")
        if obs.ndim == 1:  # the per-agent hot path
            return {
                name: (obs[sl.start] if shape == (1,) else obs[sl].reshape(shape))
                for name, (sl, shape) in self._slices.items()
            }
        lead = obs.shape[:-1]
        out = {}
        for name, (sl, shape) in self._slices.items():
            v = obs[..., sl]
            out[name] = v[..., 0] if shape == (1,) else v.reshape(lead + shape)
        return out

    def pack(self, **fields) -> np.ndarray:
        """Inverse of :meth:`unpack` for a single observation (missing fields are 0)."""
        out = np.zeros(self.size, dtype=np.float32)
        for name, value in fields.items():
            if name not in self._slices:
                raise KeyError(f"unknown observation field {name!r}; fields: {', '.join(self._slices)}")
            out[self.slice(name)] = np.asarray(value, dtype=np.float32).reshape(-1)
        return out


class ObsInputs(NamedTuple):
    """What every agent's observation is made of, each with leading axes (B, N) (episodes,
    agents) unless noted; the measured quantities are what the agent itself measures."""

    meas: np.ndarray
    """(B, N, 12) measured (eta, nu)."""
    vel_ned: np.ndarray
    """(B, N, 3) measured NED velocity."""
    t: np.ndarray
    """(B,) episode time, s."""
    offset: np.ndarray
    """(B, N, 3) own formation offset in NED, as the agent knows it."""
    ref_pos: np.ndarray
    """(B, 3) the leader's reference now (and ``ref_vel``, ``ref_acc``, (B, 3))."""
    ref_vel: np.ndarray
    ref_acc: np.ndarray
    ref_psi: np.ndarray
    """(B,) the reference heading now, rad (and ``ref_r``, its rate, rad/s)."""
    ref_r: np.ndarray
    preview_pos: np.ndarray
    """(B, P, 3) the reference at t + k preview_dt, k = 1..P (and ``preview_vel``)."""
    preview_vel: np.ndarray
    lead_packet: np.ndarray
    """(B, N, PACKET_SIZE) the last packet each agent received from the leader (row 0 unused)."""
    lead_valid: np.ndarray
    """(B, N) bool: there is one."""
    nb_id: np.ndarray
    """(B, N, K) sender of each neighbour slot (0 where empty)."""
    nb_packet: np.ndarray
    """(B, N, K, PACKET_SIZE) the packet in each slot."""
    nb_valid: np.ndarray
    """(B, N, K) bool."""
    nb_offset: np.ndarray
    """(B, N, K, 3) the sender's formation offset in NED."""
    obs_kind: np.ndarray
    """(B, N, Ko) obstacle slots: kind, centre minus own position (cylinder: z = 0), radius,
    whether the slot holds one within range, signed distance."""
    obs_rel: np.ndarray
    obs_radius: np.ndarray
    obs_valid: np.ndarray
    obs_distance: np.ndarray
    sensor_range: float
    """Obstacle sensing range, m: the distance of an empty slot."""
    held_tau: np.ndarray
    """(B, N, 4) the command the actuator holds, normalised."""
    since_trigger: np.ndarray
    """(B, N) time since own last trigger, s."""


def build_observation(layout: ObsLayout, x: ObsInputs, out: np.ndarray | None = None) -> np.ndarray:
    """Every agent's flat observation, (B, N, layout.size) float32, clipped to the layout's
    bounds: a pure function of its inputs (``out``, if given, is filled and returned).

    Agent 0 is the leader: its reference fields are the reference now (age 0, valid), its
    preview the reference ahead; a follower's are the last leader packet it received (age
    ``t - stamp``, or the layout's horizon and invalid before the first) and its preview is 0.
    Empty neighbour and obstacle slots are 0, except an empty obstacle slot's distance, the
    sensor range.
    """
    from .dynamics import wrap_angle
    from .packets import PKT_ACC, PKT_POS, PKT_PSI, PKT_R, PKT_STAMP, PKT_VEL

    B, n = x.meas.shape[:2]
    if out is None:
        out = np.zeros((B, n, layout.size), dtype=np.float32)
    L = layout.slices
    t = np.asarray(x.t, dtype=float)[:, None]  # (B, 1)
    meas, pkt, has = x.meas, x.lead_packet, x.lead_valid
    out[..., L["pos"]] = meas[..., :3]
    out[..., L["euler"]] = wrap_angle(meas[..., 3:6])
    out[..., L["nu"]] = meas[..., 6:12]
    out[..., L["vel_ned"]] = x.vel_ned
    out[..., L["role"]] = 0.0
    out[:, 0, L["role"]] = 1.0
    out[..., L["index"]] = (np.arange(n) / max(n - 1, 1))[:, None]
    out[..., L["time"]] = t[..., None]
    out[..., L["offset"]] = x.offset
    out[..., L["ref_pos"]] = pkt[..., PKT_POS]
    out[..., L["ref_vel"]] = pkt[..., PKT_VEL]
    out[..., L["ref_acc"]] = pkt[..., PKT_ACC]
    out[..., L["ref_psi"]] = pkt[..., PKT_PSI, None]
    out[..., L["ref_r"]] = pkt[..., PKT_R, None]
    out[..., L["ref_age"]] = np.where(has, t - pkt[..., PKT_STAMP], layout.horizon)[..., None]
    out[..., L["ref_valid"]] = has[..., None]
    out[:, 0, L["ref_pos"]] = x.ref_pos
    out[:, 0, L["ref_vel"]] = x.ref_vel
    out[:, 0, L["ref_acc"]] = x.ref_acc
    out[:, 0, L["ref_psi"]] = np.asarray(x.ref_psi)[:, None]
    out[:, 0, L["ref_r"]] = np.asarray(x.ref_r)[:, None]
    out[:, 0, L["ref_age"]] = 0.0
    out[:, 0, L["ref_valid"]] = 1.0
    out[..., L["preview_pos"]] = 0.0
    out[..., L["preview_vel"]] = 0.0
    if layout.preview:
        out[:, 0, L["preview_pos"]] = x.preview_pos.reshape(B, -1)
        out[:, 0, L["preview_vel"]] = x.preview_vel.reshape(B, -1)
    if layout.neighbours:
        valid, nb = x.nb_valid, x.nb_packet
        out[..., L["nb_valid"]] = valid
        out[..., L["nb_id"]] = x.nb_id
        out[..., L["nb_offset"]] = (x.nb_offset * valid[..., None]).reshape(B, n, -1)
        v3 = valid[..., None]
        out[..., L["nb_pos"]] = np.where(v3, nb[..., PKT_POS], 0.0).reshape(B, n, -1)
        out[..., L["nb_vel"]] = np.where(v3, nb[..., PKT_VEL], 0.0).reshape(B, n, -1)
        out[..., L["nb_age"]] = np.where(valid, t[..., None] - nb[..., PKT_STAMP], 0.0)
    if layout.obstacles:
        valid = x.obs_valid
        out[..., L["obs_kind"]] = x.obs_kind * valid
        out[..., L["obs_rel"]] = (x.obs_rel * valid[..., None]).reshape(B, n, -1)
        out[..., L["obs_radius"]] = x.obs_radius * valid
        out[..., L["obs_valid"]] = valid
        out[..., L["obs_distance"]] = np.where(valid, x.obs_distance, x.sensor_range)
    out[..., L["held_tau"]] = x.held_tau
    out[..., L["since_trigger"]] = np.asarray(x.since_trigger)[..., None]
    np.clip(out, layout.low, layout.high, out=out)
    return out


#: the fields :func:`fill_observation`'s kernel writes, in the order of its offsets array
_FUSED_FIELDS = (
    "pos", "euler", "nu", "vel_ned", "role", "index", "offset", "time", "ref_pos", "ref_vel",
    "ref_acc", "ref_psi", "ref_r", "ref_age", "ref_valid", "preview_pos", "preview_vel",
    "nb_valid", "nb_id", "nb_offset", "nb_pos", "nb_vel", "nb_age", "obs_valid", "obs_kind",
    "obs_rel", "obs_radius", "obs_distance", "held_tau", "since_trigger",
)  # fmt: skip


def fill_observation(layout: ObsLayout, x: ObsInputs, out: np.ndarray) -> np.ndarray:
    """:func:`build_observation` into ``out`` (B, N, layout.size) float32 in one compiled pass
    over the agents (what the env's step calls): the same numbers, bit for bit (a test holds it to
    the pure function on hand-built and simulated inputs)."""
    from .packets import PKT_ACC, PKT_POS, PKT_PSI, PKT_R, PKT_STAMP, PKT_VEL

    missing = [f for f in layout.slices if f not in _FUSED_FIELDS]
    if missing:  # a layout with a field the kernel does not know: the pure function
        return build_observation(layout, x, out=out)
    starts = np.array(
        [layout.slices[f].start if f in layout.slices else -1 for f in _FUSED_FIELDS], dtype=np.int64
    )
    pk = np.array([PKT_POS.start, PKT_VEL.start, PKT_ACC.start, PKT_PSI, PKT_R, PKT_STAMP], dtype=np.int64)
    f64 = np.float64
    _observation_kernel(
        np.ascontiguousarray(x.meas, f64),
        np.ascontiguousarray(x.vel_ned, f64),
        np.ascontiguousarray(x.t, f64),
        np.ascontiguousarray(np.broadcast_to(x.offset, x.meas.shape[:2] + (3,)), f64),
        np.ascontiguousarray(x.ref_pos, f64),
        np.ascontiguousarray(x.ref_vel, f64),
        np.ascontiguousarray(x.ref_acc, f64),
        np.ascontiguousarray(x.ref_psi, f64),
        np.ascontiguousarray(x.ref_r, f64),
        np.ascontiguousarray(x.preview_pos, f64),
        np.ascontiguousarray(x.preview_vel, f64),
        np.ascontiguousarray(x.lead_packet, f64),
        np.ascontiguousarray(x.lead_valid, np.bool_),
        np.ascontiguousarray(x.nb_id, f64),
        np.ascontiguousarray(x.nb_packet, f64),
        np.ascontiguousarray(x.nb_valid, np.bool_),
        np.ascontiguousarray(x.nb_offset, f64),
        np.ascontiguousarray(x.obs_kind, f64),
        np.ascontiguousarray(x.obs_rel, f64),
        np.ascontiguousarray(x.obs_radius, f64),
        np.ascontiguousarray(x.obs_valid, np.bool_),
        np.ascontiguousarray(x.obs_distance, f64),
        float(x.sensor_range),
        np.ascontiguousarray(x.held_tau, f64),
        np.ascontiguousarray(np.broadcast_to(x.since_trigger, x.meas.shape[:2]), f64),
        float(layout.horizon),
        int(layout.preview),
        int(layout.neighbours),
        int(layout.obstacles),
        starts,
        pk,
        np.ascontiguousarray(layout.low, np.float32),
        np.ascontiguousarray(layout.high, np.float32),
        out,
    )
    return out


@kernel
def _observation_kernel(
    meas, vel, t, offset, ref_pos, ref_vel, ref_acc, ref_psi, ref_r, pv_pos, pv_vel, pkt, has,
    nb_id, nb_pkt, nb_valid, nb_off, ob_kind, ob_rel, ob_rad, ob_valid, ob_dist, sensor_range,
    held, since, horizon, P, K, Ko, st, pk, low, high, out,
):  # fmt: skip  # pragma: no cover - compiled
    B, n = meas.shape[0], meas.shape[1]
    D = out.shape[2]
    row = np.empty(D)
    for b in range(B):
        for i in range(n):
            for j in range(3):
                row[st[0] + j] = meas[b, i, j]
                row[st[1] + j] = (meas[b, i, 3 + j] + np.pi) % (2 * np.pi) - np.pi
                row[st[3] + j] = vel[b, i, j]
                row[st[6] + j] = offset[b, i, j]
            for j in range(6):
                row[st[2] + j] = meas[b, i, 6 + j]
            row[st[4]] = 1.0 if i == 0 else 0.0
            row[st[5]] = i / max(n - 1, 1)
            row[st[7]] = t[b]
            if i == 0:
                for j in range(3):
                    row[st[8] + j] = ref_pos[b, j]
                    row[st[9] + j] = ref_vel[b, j]
                    row[st[10] + j] = ref_acc[b, j]
                row[st[11]] = ref_psi[b]
                row[st[12]] = ref_r[b]
                row[st[13]] = 0.0
                row[st[14]] = 1.0
            else:
                for j in range(3):
                    row[st[8] + j] = pkt[b, i, pk[0] + j]
                    row[st[9] + j] = pkt[b, i, pk[1] + j]
                    row[st[10] + j] = pkt[b, i, pk[2] + j]
                row[st[11]] = pkt[b, i, pk[3]]
                row[st[12]] = pkt[b, i, pk[4]]
                row[st[13]] = t[b] - pkt[b, i, pk[5]] if has[b, i] else horizon
                row[st[14]] = 1.0 if has[b, i] else 0.0
            for k in range(P):
                for j in range(3):
                    row[st[15] + 3 * k + j] = pv_pos[b, k, j] if i == 0 else 0.0
                    row[st[16] + 3 * k + j] = pv_vel[b, k, j] if i == 0 else 0.0
            for k in range(K):
                v = nb_valid[b, i, k]
                fv = 1.0 if v else 0.0
                row[st[17] + k] = fv
                row[st[18] + k] = nb_id[b, i, k]
                for j in range(3):
                    row[st[19] + 3 * k + j] = nb_off[b, i, k, j] * fv
                    row[st[20] + 3 * k + j] = nb_pkt[b, i, k, pk[0] + j] if v else 0.0
                    row[st[21] + 3 * k + j] = nb_pkt[b, i, k, pk[1] + j] if v else 0.0
                row[st[22] + k] = t[b] - nb_pkt[b, i, k, pk[5]] if v else 0.0
            for k in range(Ko):
                v = ob_valid[b, i, k]
                fv = 1.0 if v else 0.0
                row[st[23] + k] = fv
                row[st[24] + k] = ob_kind[b, i, k] * fv
                for j in range(3):
                    row[st[25] + 3 * k + j] = ob_rel[b, i, k, j] * fv
                row[st[26] + k] = ob_rad[b, i, k] * fv
                row[st[27] + k] = ob_dist[b, i, k] if v else sensor_range
            for j in range(4):
                row[st[28] + j] = held[b, i, j]
            row[st[29]] = since[b, i]
            for d in range(D):  # float32, then clipped to the bounds in float32 (np.clip's)
                v32 = np.float32(row[d])
                if v32 < low[d]:
                    v32 = low[d]
                elif v32 > high[d]:
                    v32 = high[d]
                out[b, i, d] = v32
