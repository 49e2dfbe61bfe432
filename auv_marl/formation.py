"""The formation environment: a PettingZoo ``ParallelEnv`` in which every AUV is an agent.

The env orchestrates; the modules compute: :mod:`~auv_marl.dynamics` (one compiled call for all
vehicles), :mod:`~auv_marl.disturbances`, :mod:`~auv_marl.obstacles`, :mod:`~auv_marl.channel`,
:mod:`~auv_marl.reward`, :mod:`~auv_marl.render`.

==================  ==============================================================================
Agents              ``auv_0`` (the leader) ... ``auv_{N-1}``
Action              ``Box(-1, 1, (5,), float32)``: X, Y, Z, N normalised by the force limits, and a
                    trigger value. Trigger > 0: the actuator takes the new command (clipped to the
                    limits) and the agent broadcasts its state; otherwise the actuator holds its
                    last command (zero-order hold) and nothing is sent. Roll and pitch are held by
                    the vehicle's own stabiliser.
Observation         flat float32 ``Box`` with finite bounds; named fields in
                    :class:`~auv_marl.layout.ObsLayout` (``env.layout.unpack(obs)``)
Reward              ``-(w_z1|z1|^2 + w_z2|z2|^2 + w_effort|tau|^2/4 + w_trigger[trig]
                    + w_collision[coll] + w_barrier b(clearance))`` (:mod:`~auv_marl.reward`)
Termination         an agent that collides, when the scenario says so
Truncation          the scenario's duration (or ``max_cycles``); a non-finite or out-of-arena
                    state truncates everyone with ``info["diverged"] = True``
Info (every agent,  ``z1`` (3,) ``z2`` (3,) ``triggered`` ``collided`` ``clearance`` (m) ``tau_d``
reset and step)     (6,) body-frame external force over the step just taken, ``lumped`` (3,) true
                    minus nominal-model NED acceleration over that step, the reward terms
                    ``r_z1`` ... ``r_barrier``, ``packets_sent``, ``packets_received``,
                    ``triggers`` (count so far), ``tau`` (6,) the held generalised command, ``t``,
                    ``diverged``
==================  ==============================================================================

Timing within one ``step`` (control period dt, time t_k = k dt): the triggered agents' commands
are latched; tau_d(t_k) and the current are held over the period; the triggered agents' packets
(their measured state at t_k) enter the channel; the plant integrates with RK4 substeps; the
channel delivers what arrives at k+1; errors, reward and observations are formed at t_{k+1}.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from . import dynamics
from .channel import PKT_ACC, PKT_POS, PKT_PSI, PKT_R, PKT_STAMP, PKT_VEL, AcousticChannel, make_packets
from .layout import ObsLayout
from .obstacles import clearance as obstacle_clearance
from .obstacles import min_separation, nearest
from .reward import REWARD_TERMS, formation_errors, reward_terms
from .scenarios import Scenario, load_scenario

__all__ = ["FormationEnv", "INFO_KEYS"]

#: The keys of every agent's info dict, at reset and at every step.
INFO_KEYS = (
    "z1",
    "z2",
    "triggered",
    "collided",
    "clearance",
    "tau_d",
    "lumped",
    *REWARD_TERMS,
    "packets_sent",
    "packets_received",
    "triggers",
    "tau",
    "t",
    "diverged",
)

_V_BOUND = 50.0  # m/s or rad/s beyond which the state is not sane


class FormationEnv(ParallelEnv):
    """Leader-follower AUV formation with trigger costs. See the module docstring for the tables."""

    metadata = {
        "name": "auv_formation_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 25,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: Scenario | str = "paper_wc1",
        render_mode: str | None = None,
        max_cycles: int | None = None,
    ):
        if isinstance(scenario, str):
            scenario = load_scenario(scenario)
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario: expected a Scenario or a preset name, got {type(scenario).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']}")
        if max_cycles is not None and (int(max_cycles) != max_cycles or max_cycles < 1):
            raise ValueError(f"max_cycles: must be a positive integer, got {max_cycles!r}")
        self.scenario = scenario
        self.render_mode = render_mode
        self.max_cycles = int(max_cycles) if max_cycles is not None else scenario.steps
        n = scenario.n_agents
        self.n = n
        self.possible_agents = [f"auv_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}

        self.nominal = scenario.vehicle
        self.plant = scenario.plant
        self._p_true = np.ascontiguousarray(np.broadcast_to(self.plant.params(), (n, dynamics._NP)))
        self._p_nom = np.ascontiguousarray(np.broadcast_to(self.nominal.params(), (n, dynamics._NP)))
        self._tau_max = np.broadcast_to(np.asarray(self.plant.tau_max), (n, 6)).copy()
        self._cmd_scale = self._tau_max[:, [0, 1, 2, 5]]
        self._radius = self.plant.radius
        self.obstacles = scenario.obstacle_set()
        self._offsets_body = np.vstack(
            [np.zeros((1, 3)), np.asarray(scenario.formation.offsets, float).reshape(-1, 3)]
        )
        self._x0 = np.zeros((n, 12))
        self._x0[:, :3] = np.asarray(scenario.initial.positions, dtype=float)
        if scenario.initial.headings:
            self._x0[:, 5] = scenario.initial.headings
        self.channel = AcousticChannel(scenario.channel, n)

        o = scenario.observation
        horizon = max(scenario.duration, self.max_cycles * scenario.dt) + 1.0
        self.layout = ObsLayout(o.preview_points, o.neighbours, o.obstacles, scenario.arena, horizon, n)
        self._obs_space = gymnasium.spaces.Box(self.layout.low, self.layout.high, dtype=np.float32)
        self._act_space = gymnasium.spaces.Box(-1.0, 1.0, (5,), dtype=np.float32)
        a, V = scenario.arena, 10.0
        s_lo = np.concatenate(
            [np.tile(np.r_[[-a] * 3, [-np.pi] * 3, [-V] * 6, [-1] * 4], n), [0.0], [-a] * 3, [-V] * 3]
        )
        self._state_space = gymnasium.spaces.Box(
            s_lo.astype(np.float32), -s_lo.astype(np.float32), dtype=np.float32
        )
        self._state_space.low[12 * n + 4 * n] = 0.0
        self._state_space.high[12 * n + 4 * n] = horizon
        self._ref_times = o.preview_dt * np.arange(0, o.preview_points + 1)  # now + the preview
        self._R_meas = np.empty((n, 3, 3))
        self._R_true = np.empty((n, 3, 3))
        self._obs_buf = np.zeros((n, self.layout.size), dtype=np.float32)
        self._sl = {name: self.layout.slice(name) for name in self.layout.names}
        self._renderer = None
        self._rng = np.random.default_rng()
        self._episode_over = True
        self._started = False

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent):
        self._check_agent_name(agent)
        return self._obs_space

    def action_space(self, agent):
        self._check_agent_name(agent)
        return self._act_space

    @property
    def state_space(self):
        return self._state_space

    def _check_agent_name(self, agent):
        if agent not in self._index:
            raise KeyError(f"unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}")

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        sc, n, rng = self.scenario, self.n, self._rng
        self.agents = list(self.possible_agents)
        self._alive = np.ones(n, dtype=bool)
        self._k = 0
        self._t = 0.0
        self._x = self._x0.copy()
        self._held = np.zeros((n, 6))
        self._held_norm = np.zeros((n, 4))
        self._last_trigger_t = np.zeros(n)
        self._triggers = np.zeros(n, dtype=np.int64)
        self._current_state = sc.current.reset(rng)
        self._v_current = sc.current.velocity_of(self._current_state)
        self._force_state = sc.force.reset(rng, self._tau_max)
        self.channel.reset()
        self._diverged = False
        self._episode_over = False
        self._started = True
        zeros3 = np.zeros((n, 3))
        step_info = dict(
            triggered=np.zeros(n, bool),
            tau_d=np.zeros((n, 6)),
            lumped=zeros3,
            packets_sent=np.zeros(n, np.int64),
            packets_received=np.zeros(n, np.int64),
        )
        if self._renderer is not None:
            self._renderer.reset()
        obs, _, infos, _ = self._observe(step_info)
        return obs, infos

    # ------------------------------------------------------------------ step
    def _parse_actions(self, actions) -> np.ndarray:
        if self._episode_over:
            raise RuntimeError(
                "step() called after the episode ended (or before reset()); call reset() first"
            )
        if not isinstance(actions, dict):
            raise TypeError(f"actions: expected a dict agent -> action, got {type(actions).__name__}")
        A = np.zeros((self.n, 5))
        for agent, act in actions.items():
            i = self._index.get(agent)
            if i is None:
                raise ValueError(
                    f"actions: unknown agent {agent!r}; agents: {', '.join(self.possible_agents)}"
                )
            if not self._alive[i]:
                raise ValueError(f"actions: agent {agent!r} is no longer live (terminated or truncated)")
            try:
                arr = np.asarray(act, dtype=float)
            except (TypeError, ValueError) as e:
                raise ValueError(f"actions[{agent!r}]: not a numeric array: {act!r}") from e
            if arr.shape != (5,):
                raise ValueError(
                    f"actions[{agent!r}]: expected shape (5,) [X, Y, Z, N, trigger], got {arr.shape}"
                )
            A[i] = arr
        bad = ~np.isfinite(A).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"actions[{self.possible_agents[i]!r}]: non-finite values {A[i].tolist()}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: missing live agent(s) {', '.join(missing)}")
        return A

    def step(self, actions: dict[str, Any]):
        A = self._parse_actions(actions)  # validates everything before any state changes
        sc, n, rng = self.scenario, self.n, self._rng
        trig = (A[:, 4] > 0.0) & self._alive
        if trig.any():
            cmd = np.clip(A[trig, :4], -1.0, 1.0)
            self._held_norm[trig] = cmd
            self._held[trig] = 0.0
            self._held[np.ix_(trig, [0, 1, 2, 5])] = cmd * self._cmd_scale[trig]
            self._last_trigger_t[trig] = self._t
            self._triggers[trig] += 1

        tau_d = sc.force.sample(self._force_state, self._t, rng)
        v_c = np.tile(self._v_current, (n, 1))
        acc_ned, lumped = np.empty((n, 3)), np.empty((n, 3))
        dynamics._diagnostics_batch(
            self._x, self._held, tau_d, v_c, self._p_true, self._p_nom, acc_ned, lumped
        )

        sent = np.zeros(n, np.int64)
        if trig.any():
            m = self._meas
            packets = make_packets(
                np.arange(n), m[:, :3], self._meas_vel_ned, acc_ned, m[:, 5], self._t, r=m[:, 11]
            )
            self.channel.transmit(self._k, trig, packets, self._x[:, :3], rng)
            sent[trig] = 1

        x_new = np.empty_like(self._x)
        dynamics._rk4_batch(
            self._x, self._held, tau_d, v_c, self._p_true, sc.dt / sc.substeps, sc.substeps, x_new
        )
        self._x = x_new
        self._k += 1
        self._t = self._k * sc.dt
        self._current_state, self._v_current = sc.current.sample(self._current_state, sc.dt, rng)
        received = self.channel.deliver(self._k)
        step_info = dict(
            triggered=trig, tau_d=tau_d, lumped=lumped, packets_sent=sent, packets_received=received
        )
        obs, rewards, infos, collided = self._observe(step_info)
        term_mask = collided & self._alive if sc.terminate_on_collision else np.zeros(n, bool)
        trunc_all = self._k >= self.max_cycles or self._diverged
        live = list(self.agents)
        terminations = {a: bool(term_mask[self._index[a]]) for a in live}
        truncations = {a: bool(trunc_all) for a in live}
        for a in live:
            if terminations[a] or truncations[a]:
                i = self._index[a]
                self._alive[i] = False
                self._held[i] = 0.0
        self.agents = [a for a in live if self._alive[self._index[a]]]
        if not self.agents:
            self._episode_over = True
        if self._renderer is not None:
            self._renderer.record(self)
            if self.render_mode == "human":
                self.render()
        obs = {a: obs[a] for a in live}
        return obs, {a: rewards[a] for a in live}, terminations, truncations, {a: infos[a] for a in live}

    # ------------------------------------------------------------------ observation
    def _observe(self, step_info):
        sc, n, t = self.scenario, self.n, self._t
        x = self._x
        if (
            not np.all(np.isfinite(x))
            or np.any(np.abs(x[:, :3]) > sc.arena)
            or np.any(np.abs(x[:, 6:]) > _V_BOUND)
        ):
            self._diverged = True
            x = np.clip(np.nan_to_num(x, nan=0.0, posinf=sc.arena, neginf=-sc.arena), -sc.arena, sc.arena)
            x[:, 6:] = np.clip(x[:, 6:], -_V_BOUND, _V_BOUND)
            self._x = x
        meas = x + sc.noise.sample(self._rng, n) if sc.noise.active else x
        self._meas = meas
        R_meas = self._R_meas
        dynamics._rotation_batch(meas, R_meas)
        self._meas_vel_ned = np.einsum("nij,nj->ni", R_meas, meas[:, 6:9])

        # true errors, clearance, reward
        if sc.noise.active:
            R = self._R_true
            dynamics._rotation_batch(x, R)
            vel_ned = np.einsum("nij,nj->ni", R, x[:, 6:9])
        else:
            R, vel_ned = R_meas, self._meas_vel_ned
        ref_pv = sc.reference.evaluate(t + self._ref_times)
        ref_p, ref_v, ref_a = ref_pv[0][0], ref_pv[1][0], ref_pv[2][0]
        offsets = self._offsets_ned(x[0, 5])
        z1, z2 = formation_errors(x[:, :3], vel_ned, x[:, 3:6], ref_p, ref_v, offsets, R=R)
        clear = (
            obstacle_clearance(x[:, :3], self._radius, self.obstacles)
            if len(self.obstacles)
            else np.full(n, np.inf)
        )
        if n > 1:
            clear = np.minimum(clear, min_separation(x[:, :3], self._radius))
        collided = clear < 0.0
        terms = reward_terms(z1, z2, self._held_norm, step_info["triggered"], collided, clear, sc.reward)
        total = (
            terms["r_z1"]
            + terms["r_z2"]
            + terms["r_effort"]
            + terms["r_trigger"]
            + terms["r_collision"]
            + terms["r_barrier"]
        )

        # observations
        L, buf = self._sl, self._obs_buf
        buf[:, L["pos"]] = meas[:, :3]
        buf[:, L["euler"]] = dynamics.wrap_angle(meas[:, 3:6])
        buf[:, L["nu"]] = meas[:, 6:12]
        buf[:, L["vel_ned"]] = self._meas_vel_ned
        buf[:, L["role"]] = 0.0
        buf[0, L["role"]] = 1.0
        buf[:, L["index"]] = (np.arange(n) / max(n - 1, 1))[:, None]
        buf[:, L["time"]] = t
        lead_pkt, has_lead = self.channel.latest_from(0)
        psi_known = np.where(has_lead, lead_pkt[:, PKT_PSI], 0.0)
        psi_known[0] = meas[0, 5]
        own_offsets = (
            self._offsets_ned(psi_known)
            if sc.formation.rotate_with_leader
            else np.broadcast_to(offsets, (n, 3))
        )
        buf[:, L["offset"]] = own_offsets
        buf[:, L["ref_pos"]] = lead_pkt[:, PKT_POS]
        buf[:, L["ref_vel"]] = lead_pkt[:, PKT_VEL]
        buf[:, L["ref_acc"]] = lead_pkt[:, PKT_ACC]
        buf[:, L["ref_psi"]] = lead_pkt[:, PKT_PSI, None]
        buf[:, L["ref_r"]] = lead_pkt[:, PKT_R, None]
        buf[:, L["ref_age"]] = np.where(has_lead, t - lead_pkt[:, PKT_STAMP], self.layout.horizon)[:, None]
        buf[:, L["ref_valid"]] = has_lead[:, None]
        buf[0, L["ref_pos"]] = ref_p
        buf[0, L["ref_vel"]] = ref_v
        buf[0, L["ref_acc"]] = ref_a
        buf[0, L["ref_psi"]] = (
            math.atan2(ref_v[1], ref_v[0])
            if math.hypot(ref_v[0], ref_v[1]) > 1e-6
            else sc.reference.heading(t)
        )
        vh2 = ref_v[0] * ref_v[0] + ref_v[1] * ref_v[1]
        buf[0, L["ref_r"]] = (ref_v[0] * ref_a[1] - ref_v[1] * ref_a[0]) / vh2 if vh2 > 1e-12 else 0.0
        buf[0, L["ref_age"]] = 0.0
        buf[0, L["ref_valid"]] = 1.0
        buf[:, L["preview_pos"]] = 0.0
        buf[:, L["preview_vel"]] = 0.0
        if self.layout.preview:
            buf[0, L["preview_pos"]] = ref_pv[0][1:].reshape(-1)
            buf[0, L["preview_vel"]] = ref_pv[1][1:].reshape(-1)
        K = self.layout.neighbours
        if K:
            senders, pk, valid = self.channel.neighbour_table(K, meas[:, :3])
            s = np.where(valid, senders, 0)
            if sc.formation.rotate_with_leader:  # each listener rotates the offsets by the heading it knows
                nb_off = self._offsets_ned(psi_known[:, None])[np.arange(n)[:, None], s]
            else:
                nb_off = offsets[s]
            buf[:, L["nb_valid"]] = valid
            buf[:, L["nb_id"]] = s
            buf[:, L["nb_offset"]] = (nb_off * valid[..., None]).reshape(n, -1)
            buf[:, L["nb_pos"]] = pk[:, :, PKT_POS].reshape(n, -1)
            buf[:, L["nb_vel"]] = pk[:, :, PKT_VEL].reshape(n, -1)
            buf[:, L["nb_age"]] = np.where(valid, t - pk[:, :, PKT_STAMP], 0.0)
        Ko = self.layout.obstacles
        if Ko:
            idx, valid, dist = nearest(meas[:, :3], self.obstacles, Ko, sc.observation.sensor_range)
            if len(self.obstacles):
                ob = self.obstacles
                rel = ob.center[idx] - meas[:, None, :3]
                rel[..., 2] = np.where(ob.kind[idx] == 1, 0.0, rel[..., 2])
                v = valid[..., None]
                buf[:, L["obs_kind"]] = ob.kind[idx] * valid
                buf[:, L["obs_rel"]] = (rel * v).reshape(n, -1)
                buf[:, L["obs_radius"]] = ob.radius[idx] * valid
            else:
                buf[:, L["obs_kind"]] = 0.0
                buf[:, L["obs_rel"]] = 0.0
                buf[:, L["obs_radius"]] = 0.0
            buf[:, L["obs_valid"]] = valid
            buf[:, L["obs_distance"]] = np.where(valid, dist, sc.observation.sensor_range)
        buf[:, L["held_tau"]] = self._held_norm
        buf[:, L["since_trigger"]] = (t - self._last_trigger_t)[:, None]
        np.clip(buf, self.layout.low, self.layout.high, out=buf)

        obs, rewards, infos = {}, {}, {}
        tau_d, lumped = step_info["tau_d"], step_info["lumped"]
        trig, sent, recv = step_info["triggered"], step_info["packets_sent"], step_info["packets_received"]
        for a in self.agents:
            i = self._index[a]
            obs[a] = buf[i].copy()
            rewards[a] = float(total[i])
            info = {
                "z1": z1[i],
                "z2": z2[i],
                "triggered": bool(trig[i]),
                "collided": bool(collided[i]),
                "clearance": float(clear[i]),
                "tau_d": tau_d[i],
                "lumped": lumped[i],
                "packets_sent": int(sent[i]),
                "packets_received": int(recv[i]),
                "triggers": int(self._triggers[i]),
                "tau": self._held[i].copy(),
                "t": t,
                "diverged": self._diverged,
            }
            for name in REWARD_TERMS:
                info[name] = float(terms[name][i])
            infos[a] = info
        return obs, rewards, infos, collided

    def _offsets_ned(self, psi):
        """Formation offsets in NED for a leader heading psi (scalar or (N,1)); row 0 is 0."""
        if not self.scenario.formation.rotate_with_leader:
            return self._offsets_body
        psi = np.asarray(psi, dtype=float)
        c, s = np.cos(psi), np.sin(psi)
        o = self._offsets_body
        if psi.ndim == 0:
            return np.stack([c * o[:, 0] - s * o[:, 1], s * o[:, 0] + c * o[:, 1], o[:, 2]], -1)
        return np.stack(
            [
                c * o[:, 0] - s * o[:, 1],
                s * o[:, 0] + c * o[:, 1],
                np.broadcast_to(o[:, 2], c.shape[:-1] + (o.shape[0],)),
            ],
            -1,
        )

    # ------------------------------------------------------------------ state, render, pickling
    def state(self) -> np.ndarray:
        """Global state for centralised critics: every agent's true (eta, nu) and held normalised
        command, the time, and the leader's reference position and velocity (float32)."""
        if not self._started:
            raise RuntimeError("state() called before reset()")
        ref_p, ref_v, _ = self.scenario.reference.evaluate(self._t)
        x = self._x.copy()
        x[:, 3:6] = dynamics.wrap_angle(x[:, 3:6])
        s = np.concatenate([np.hstack([x, self._held_norm]).reshape(-1), [self._t], ref_p, ref_v]).astype(
            np.float32
        )
        return np.clip(s, self._state_space.low, self._state_space.high)

    @property
    def true_states(self) -> np.ndarray:
        """(N, 12) true (eta, nu) of every vehicle -- for recording and plotting, never for policies."""
        return self._x.copy()

    @property
    def current_velocity(self) -> np.ndarray:
        """NED ocean current that will act over the next step, (3,) -- for recording, not for policies."""
        return np.array(self._v_current, dtype=float)

    @property
    def time(self) -> float:
        return self._t

    @property
    def trigger_counts(self) -> np.ndarray:
        return self._triggers.copy()

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        if self._renderer is None:
            from .render import TopViewRenderer

            self._renderer = TopViewRenderer(self)
            if self._started:
                self._renderer.record(self)
        frame = self._renderer.draw(self)
        if self.render_mode == "rgb_array":
            return frame
        self._renderer.show(frame)
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state
