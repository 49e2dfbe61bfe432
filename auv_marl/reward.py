"""Formation errors and the per-agent reward, as pure functions of arrays (leading axis = agent,
optionally a batch axis before it).

Errors follow the paper's Eq. (1)/(7): for the leader ``z1 = p_0 - p_ref(t)``; for follower i
``z1 = p_i - p_0 - o_i`` (NED; the paper's o_i = -d_fi); ``z2`` is the velocity error (leader
``v_0 - v_ref``, follower ``v_i - v_0``) expressed in the agent's own body axes (u, v, w), the
components the paper tabulates. The environment evaluates them on true states.
"""

from __future__ import annotations

import numpy as np

from .dynamics import Rzyx

__all__ = ["formation_errors", "reward_terms", "REWARD_TERMS"]

REWARD_TERMS = ("r_z1", "r_z2", "r_heading", "r_effort", "r_trigger", "r_collision", "r_barrier")


def formation_errors(pos, vel_ned, euler, ref_pos, ref_vel, offsets, R=None):
    """z1 (...,N,3) in NED and z2 (...,N,3) in each agent's body axes.

    pos, vel_ned, euler: (...,N,3) true states (agent 0 the leader); ref_pos, ref_vel: (...,3) the
    leader's reference now; offsets: (...,N,3) formation offsets in NED, row 0 ignored; R: the
    rotation matrices Rzyx(euler) if the caller already has them.
    """
    pos = np.asarray(pos, dtype=float)
    vel = np.asarray(vel_ned, dtype=float)
    target = pos[..., :1, :] + np.asarray(offsets, dtype=float)
    target_v = np.repeat(vel[..., :1, :], pos.shape[-2], axis=-2)
    target[..., 0, :] = ref_pos
    target_v[..., 0, :] = ref_vel
    z1 = pos - target
    e_v = vel - target_v
    if R is None:
        euler = np.asarray(euler, dtype=float)
        R = Rzyx(euler[..., 0], euler[..., 1], euler[..., 2])
    z2 = np.einsum("...ji,...j->...i", R, e_v)  # R^T e_v
    return z1, z2


def reward_terms(
    z1, z2, tau_norm, triggered, collided, clearance, weights, heading_error=None
) -> dict[str, np.ndarray]:
    """Each signed reward term per agent (their sum is the reward).

    tau_norm (...,4) the held command normalised by the force limits; triggered, collided (...,)
    bool; clearance (...,) the smallest distance to an obstacle or another vehicle minus radii, m;
    heading_error (...,) each agent's heading minus the reference path's, wrapped, rad (None: 0);
    weights a :class:`auv_marl.scenarios.RewardWeights`.
    """
    w = weights
    barrier = (
        np.clip((w.safe_distance - np.asarray(clearance, dtype=float)) / w.safe_distance, 0.0, None) ** 2
    )
    he = np.zeros(np.shape(triggered)) if heading_error is None else np.asarray(heading_error, dtype=float)
    return {
        "r_z1": -w.z1 * np.sum(np.square(z1), axis=-1),
        "r_z2": -w.z2 * np.sum(np.square(z2), axis=-1),
        "r_heading": -w.heading * np.square(he),
        "r_effort": -w.effort * np.mean(np.square(tau_norm), axis=-1),
        "r_trigger": -w.trigger_price * np.asarray(triggered, dtype=float),
        "r_collision": -w.collision * np.asarray(collided, dtype=float),
        "r_barrier": -w.barrier * barrier,
    }
