"""Named layout of the flat observation vector, so that scripted policies never index by magic
numbers: ``layout.unpack(obs)["ref_pos"]``.

The layout depends only on the observation sizes of a scenario (preview points, neighbour and
obstacle slots), so it is the same for every agent and every episode of a scenario.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ObsLayout", "FIELD_DOCS"]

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
    arena: float
    horizon: float
    n_agents: int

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
        a, T, V, ANG, ACC = self.arena, self.horizon, 10.0, np.pi, 50.0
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
        object.__setattr__(self, "size", start)
        object.__setattr__(self, "low", np.concatenate(lo))
        object.__setattr__(self, "high", np.concatenate(hi))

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
