"""The env step's stages as pure functions over leading axes (B episodes, N agents).

:class:`~auv_marl.core.FormationCore` orchestrates them (its ``step`` and ``reset``), holding the
state and the random streams; each stage here takes arrays and returns arrays, and never changes its
inputs, so that it is tested on hand-built cases (``tests/test_stages.py``). The stages of the
packet (what a sender knows and broadcasts, its modem, its IMU) are in :mod:`auv_marl.packets`, the
reward's terms in :mod:`auv_marl.reward`, the observation's layout and kernel in
:mod:`auv_marl.layout`.

In step order: :func:`sanitise` (a diverged state), :func:`reference_now` (the leader's path now
and over the preview), :func:`judge` (the true errors, clearance, collisions and the reward),
:func:`obstacle_slots` (what each agent senses), :func:`ends` (who ends now).
"""

from __future__ import annotations

import numpy as np

from .dynamics import wrap_angle
from .obstacles import nearest_from_distances
from .reward import REWARD_TERMS, formation_errors, reward_terms

__all__ = ["sanitise", "reference_now", "judge", "obstacle_slots", "ends", "min_separation"]


def sanitise(x: np.ndarray, arena: float, v_bound: float) -> tuple[np.ndarray, np.ndarray]:
    """States (B, N, 12) of episodes whose state is not finite, leaves the arena (any position
    component beyond ``arena``) or moves faster than ``v_bound`` (any velocity component) clipped
    back into the bounds (NaN to 0, infinities to the bound). Returns (the states: ``x`` itself when
    every episode is sane, else a copy, insane (B,))."""
    insane = ~np.isfinite(x).all(axis=(1, 2)) | (np.abs(x[..., :3]) > arena).any(axis=(1, 2))
    insane |= (np.abs(x[..., 6:]) > v_bound).any(axis=(1, 2))
    if not insane.any():
        return x, insane
    out = x.copy()
    for b in np.flatnonzero(insane).tolist():
        xb = np.clip(np.nan_to_num(x[b], nan=0.0, posinf=arena, neginf=-arena), -arena, arena)
        xb[:, 6:] = np.clip(xb[:, 6:], -v_bound, v_bound)
        out[b] = xb
    return out, insane


def reference_now(reference, t: np.ndarray, ref_times: np.ndarray) -> dict[str, np.ndarray]:
    """The leader's reference path (a :mod:`~auv_marl.reference` trajectory) at the episodes' times
    ``t`` (B,) and over the preview ``t + ref_times`` (P + 1,): ``pos``, ``vel``, ``acc`` (B, P + 1,
    3); ``p``, ``v``, ``a`` their first rows; its course ``psi`` (its heading where it stands still)
    and turn rate ``r`` (B,). Evaluated once per distinct time (episodes in lockstep share one)."""
    t = np.asarray(t, dtype=float)
    P1 = ref_times.size
    if (t == t[0]).all():
        tu, at = t[:1], np.zeros(t.size, dtype=np.intp)
    else:
        tu, at = np.unique(t, return_inverse=True)
    ref_pv = reference.evaluate((tu[:, None] + ref_times).reshape(-1))
    pos, vel, acc = (np.asarray(a).reshape(tu.size, P1, 3)[at.reshape(-1)] for a in ref_pv)
    p, v, a = pos[:, 0], vel[:, 0], acc[:, 0]
    vn, ve = v[:, 0], v[:, 1]
    psi = np.arctan2(ve, vn)
    for b in np.flatnonzero(np.hypot(vn, ve) <= 1e-6).tolist():
        psi[b] = reference.heading(t[b])
    vh2 = vn * vn + ve * ve
    moving = vh2 > 1e-12
    r = np.where(moving, (vn * a[:, 1] - ve * a[:, 0]) / np.where(moving, vh2, 1.0), 0.0)
    return {"pos": pos, "vel": vel, "acc": acc, "p": p, "v": v, "a": a, "psi": psi, "r": r}


def min_separation(pos: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(B, N) gap from each vehicle's hull to its nearest neighbour's (positions (B, N, 3), hull
    radii (B,)); +inf for a vehicle alone. The dense matrix per episode (for large teams the core
    uses a k-d tree per episode, :func:`~auv_marl.obstacles.min_separation`)."""
    n = pos.shape[-2]
    d = pos[..., :, None, :] - pos[..., None, :, :]
    gap = np.sqrt(np.add.reduce(d * d, axis=-1)) - 2.0 * radius[:, None, None]
    i = np.arange(n)
    gap[:, i, i] = np.inf
    return gap.min(axis=-1, initial=np.inf)


def judge(
    x: np.ndarray,
    R: np.ndarray,
    vel_ned: np.ndarray,
    ref: dict[str, np.ndarray],
    offsets: np.ndarray,
    obstacle_distance: np.ndarray,
    radius: np.ndarray,
    separation: np.ndarray | None,
    effort: np.ndarray,
    triggered: np.ndarray,
    weights,
):
    """The true formation errors z1, z2 (B, N, 3) (paper Eq. (1)/(7),
    :func:`~auv_marl.reward.formation_errors`) of the true states ``x`` (B, N, 12), with their
    rotations ``R`` (B, N, 3, 3) and NED velocities (B, N, 3), against the reference ``ref``
    (:func:`reference_now`) and the NED ``offsets`` (B, N, 3). The clearance (B, N): the least
    surface distance ``obstacle_distance`` (B, N, K) minus the hull ``radius`` (B,), and the gap to
    the nearest vehicle ``separation`` (B, N) where given; collisions where it is below 0. The
    reward's terms (:data:`~auv_marl.reward.REWARD_TERMS`: ``effort`` the normalised commands it
    prices, ``triggered`` who updated, the heading error against the path's course) and their sum,
    in the terms' order. Returns (z1, z2, clearance, collided, terms, reward)."""
    z1, z2 = formation_errors(x[..., :3], vel_ned, x[..., 3:6], ref["p"], ref["v"], offsets, R=R)
    clear = obstacle_distance.min(axis=-1, initial=np.inf) - radius[:, None]
    if separation is not None:
        clear = np.minimum(clear, separation)
    collided = clear < 0.0
    heading_error = wrap_angle(x[..., 5] - ref["psi"][:, None])  # true, as the evaluation scores it
    terms = reward_terms(z1, z2, effort, triggered, collided, clear, weights, heading_error)
    total = terms[REWARD_TERMS[0]]
    for name in REWARD_TERMS[1:]:  # the reward is the sum of its terms, in their order
        total = total + terms[name]
    return z1, z2, clear, collided, terms, total


def obstacle_slots(obstacles, meas_pos: np.ndarray, slots: int, sensor_range: float):
    """What each agent senses of the obstacles from its measured position ``meas_pos`` (B, N, 3):
    the ``slots`` nearest within ``sensor_range`` of the batch's padded obstacles
    (:class:`~auv_marl.obstacles.PaddedObstacles`), as (kind, centre relative to it (a cylinder's
    vertical part 0), radius, valid, surface distance) per slot, (B, N, slots[, 3])."""
    B, n = meas_pos.shape[:2]
    sd = obstacles.signed_distance(meas_pos)
    idx, valid, dist = nearest_from_distances(sd, slots, sensor_range)
    if not obstacles.size:
        return np.zeros((B, n, slots)), np.zeros((B, n, slots, 3)), np.zeros((B, n, slots)), valid, dist
    bi = np.arange(B)[:, None, None]
    kind = obstacles.kind[bi, idx]
    rel = obstacles.center[bi, idx] - meas_pos[..., None, :]
    rel[..., 2] = np.where(kind == 1, 0.0, rel[..., 2])
    return kind, rel, obstacles.radius[bi, idx], valid, dist


def ends(
    collided: np.ndarray,
    alive: np.ndarray,
    steps: np.ndarray,
    max_cycles: np.ndarray,
    diverged: np.ndarray,
    terminate_on_collision: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Who ends now: a live agent that collided where the scenario ends on it (terminated (B, N)),
    every agent of an episode at its time limit (``steps`` >= ``max_cycles``) or diverged
    (truncated (B,)). Returns (terminated, truncated, done (B, N): the live agents that end)."""
    terminated = collided & alive if terminate_on_collision else np.zeros(alive.shape, bool)
    truncated = (steps >= max_cycles) | diverged
    done = (terminated | truncated[:, None]) & alive
    return terminated, truncated, done
