"""The batched control stack: every scripted method over M = B x N rows (episodes x agents) at once.

A *controller* and a *trigger rule* keep their state in arrays with one row per agent, and read
one step's observations of every row through :class:`Fields` (named float64 arrays, one copy per
step, no per-agent dict unpacking). :class:`BatchPolicy` composes them as the per-agent
:class:`~auv_marl.policies.base.EventTriggered` does (the rule decides on what each agent observes
now; the controller computes only for the rows that trigger; every row commits the command its
actuator will hold). Parameters are per row (:func:`stack_params`): one batch can hold a threshold
sweep x seeds, or many tuning trials, of one method.

- :class:`BatchController`: ``reset(rows)``, ``observe(F, dt) -> info``, ``compute(F, rows) ->
  (command (M, 4), info)`` (only ``rows`` need be right), ``commit(F, command, triggered)``.
- :class:`BatchRule`: ``reset(rows)``, ``decide(F, dt, info) -> Decision`` (trigger, cause and
  margin per row), ``triggered(F, command, info, rows)``.

The per-agent interfaces of :mod:`auv_marl.policies.base` stay for a user's own controller or rule
(the README's snippet): :class:`PerAgentController` and :class:`PerAgentRule` run them row by row
inside a batch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from auv_marl.dynamics import wrap_angle
from auv_marl.layout import ObsLayout

__all__ = [
    "Fields",
    "Desired",
    "desired_rows",
    "BatchController",
    "BatchRule",
    "Decision",
    "BatchPolicy",
    "stack_params",
    "PerAgentController",
    "PerAgentRule",
    "row_info",
    "wrap",
    "CAUSES",
    "CAUSE_CODES",
]


wrap = wrap_angle
"""Angles wrapped to [-pi, pi): :func:`auv_marl.dynamics.wrap_angle` under its older name here."""


class Desired(NamedTuple):
    """What each row should do now (:meth:`Fields.desired`), every array with a leading row axis."""

    p: np.ndarray
    """(M, 3) desired NED position, m."""
    v: np.ndarray
    """(M, 3) desired NED velocity, m/s."""
    a: np.ndarray
    """(M, 3) desired NED acceleration, m/s^2."""
    psi: np.ndarray
    """(M,) desired heading, rad."""
    valid: np.ndarray
    """(M,) bool: a reference (the leader's own, or a packet from it) exists."""
    r: np.ndarray
    """(M,) desired yaw rate, rad/s."""


class Fields:
    """One step's observations of M rows as named float64 arrays (``F["pos"]`` is (M, 3)), read
    through the layout from one float64 copy, with the quantities several parts ask for memoised
    (:meth:`desired`)."""

    def __init__(self, layout: ObsLayout, obs):
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != layout.size:
            raise ValueError(f"observations: expected (rows, {layout.size}), got shape {np.shape(obs)}")
        self.layout, self.x, self.rows = layout, x, x.shape[0]
        self._f = layout.unpack(x)
        self._desired: Desired | None = None
        self.cache: dict = {}
        """What the step's parts compute once and share (e.g. the barrier slots of a config)."""

    _state_skip = ("_f", "cache")
    """Not in a checkpoint (:mod:`auv_marl.state`): views of ``x`` and a memo of this step."""

    def _state_restored(self) -> None:
        self._f = self.layout.unpack(self.x)
        self.cache = {}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._f[name]

    def row(self, i: int) -> dict[str, np.ndarray]:
        """Row ``i``'s fields as the per-agent interfaces see them (``layout.unpack`` of one)."""
        return self.layout.unpack(self.x[i])

    def desired(self) -> Desired:
        """What each row should do now: the reference (leader) or the leader's last packet
        extrapolated over its age plus the formation offset (follower); hold position without any
        (:func:`~auv_marl.policies.common.desired_motion` is its face for one agent's fields)."""
        if self._desired is None:
            self._desired = desired_rows(self)
        return self._desired


_R_MAX = 0.5  # bound on the desired heading rate, rad/s
_V_MIN = 0.1  # horizontal speed below which a path's heading rate is regularised, m/s


def desired_rows(F) -> Desired:
    """What each row should do now (:meth:`Fields.desired`), from any mapping of named arrays with
    a leading row axis (``pos``, ``euler``, ``role``, the ``ref_*`` fields, ``offset``)."""
    pos, euler = F["pos"], F["euler"]
    valid = F["ref_valid"] >= 0.5
    leader = F["role"] > 0.5
    rp, rv, ra = F["ref_pos"], F["ref_vel"], F["ref_acc"]
    # a follower: the packet extrapolated over its age (common.extrapolate_packet's arithmetic, its
    # acceleration decaying with tau_a = 1 s), plus the offset
    age = F["ref_age"]
    e = np.exp(-age / 1.0)[:, None]
    fv = rv + ra * 1.0 * (1 - e)
    fp = rp + rv * age[:, None] + ra * 1.0 * (age[:, None] - 1.0 * (1 - e)) + F["offset"]
    fa = ra * e
    lead = leader[:, None]
    p = np.where(lead, rp, fp)
    v = np.where(lead, rv, fv)
    a = np.where(lead, ra, fa)
    # the leader: its path's heading rate (v_x a_y - v_y a_x) / |v_h|^2, regularised below the
    # horizontal speed _V_MIN and clipped to +-_R_MAX (at rest the heading rate of a path is
    # undefined, and noisy packets of a slow leader would otherwise ask for wild yaw rates); a
    # follower: the leader's heading and yaw rate as it measured and sent them, the heading advanced
    # over the packet's age (a rate taken from the packet's acceleration, the leader's
    # instantaneous one and jerky under held commands, swung by +-0.5 rad/s and cost followers
    # 20 deg; the course of the leader's velocity strays from the path heading whenever the leader
    # corrects a position error)
    h2 = np.maximum(rv[:, 0] * rv[:, 0] + rv[:, 1] * rv[:, 1], _V_MIN * _V_MIN)
    r_lead = np.clip((rv[:, 0] * ra[:, 1] - rv[:, 1] * ra[:, 0]) / h2, -_R_MAX, _R_MAX)
    r_fol = np.clip(F["ref_r"], -_R_MAX, _R_MAX)
    r = np.where(leader, r_lead, r_fol)
    psi = np.where(leader, F["ref_psi"], F["ref_psi"] + r_fol * age)
    inv = ~valid
    if inv.any():
        ii = inv[:, None]
        p, v, a = np.where(ii, pos, p), np.where(ii, 0.0, v), np.where(ii, 0.0, a)
        psi, r = np.where(inv, euler[:, 2], psi), np.where(inv, 0.0, r)
    return Desired(p, v, a, psi, valid, r)


class Decision(NamedTuple):
    """A rule's decision for every row."""

    trigger: np.ndarray
    """(M,) bool."""
    cause: np.ndarray
    """(M,) int8: the index into :data:`CAUSES`, -1 without a trigger."""
    margin: np.ndarray
    """(M,) the smallest distance of any state-dependent test from its threshold (inf: none)."""


CAUSES = (
    "first",  # the first step of an episode
    "heartbeat",  # max_interval passed (or the prediction's horizon used up)
    "safety",  # the barrier condition on an obstacle
    "periodic",  # a time-triggered rule's schedule
    "prediction_error",  # measured state left the held-command prediction
    "plan_position",  # the prediction left the plan, by its position part
    "plan_heading",  # ... by its heading part
    "error_translation",  # an error-state event, the change in (p, v) the larger part of ||e||^2
    "error_heading",  # ... the change in (psi, r) the larger part
    "unspecified",  # a rule that does not say
    "learned",  # a learned trigger policy's decision (auv_marl.policies.rl)
)
"""Why a rule fired (:attr:`Decision.cause` indexes it; a per-agent ``TriggerRule.cause`` names
one, or any short string of a user's rule, logged as "unspecified"), as the runner records it per
trigger. (Also importable from :mod:`auv_marl.policies.triggers`.)"""

CAUSE_CODES = {c: i for i, c in enumerate(CAUSES)}
"""Cause name -> its code in :data:`CAUSES`."""


class BatchController:
    """Computes normalised commands (X, Y, Z, N in [-1, 1]) for M rows (module docstring)."""

    rows: int

    def reset(self, rows: np.ndarray) -> None:
        """Start of an episode for the rows where ``rows`` (M,) is True."""

    def observe(self, F: Fields, dt: float) -> dict[str, np.ndarray]:
        """Every step, before the decision: update internal estimates; per-row diagnostics."""
        return {}

    def compute(self, F: Fields, rows: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The new command (M, 4) for the triggering ``rows`` (other rows' values are ignored)."""
        raise NotImplementedError

    def commit(self, F: Fields, command: np.ndarray, triggered: np.ndarray) -> None:
        """Every step, after the decision: the command each row's actuator holds next (M, 4)."""


class BatchRule:
    """Decides for M rows whether each triggers now (module docstring)."""

    def reset(self, rows: np.ndarray) -> None:
        """Start of an episode for the rows where ``rows`` is True."""

    def decide(self, F: Fields, dt: float, info: Mapping[str, np.ndarray]) -> Decision:
        raise NotImplementedError

    def triggered(
        self, F: Fields, command: np.ndarray, info: Mapping[str, np.ndarray], rows: np.ndarray
    ) -> None:
        """After the decision, for the rows that triggered, with their new commands."""


class BatchPolicy:
    """A method over M rows: ``rule`` decides, ``controller`` computes for the rows that trigger
    (the batched :class:`~auv_marl.policies.base.EventTriggered`). :meth:`act` takes (M, D)
    observations and which rows are live, and returns (M, 5) actions and per-row diagnostics; a
    row that is not live neither triggers nor changes its held command."""

    def __init__(
        self,
        controller: BatchController,
        rule: BatchRule,
        layout: ObsLayout,
        dt: float,
        rows: int,
        *,
        name: str | None = None,
        n_agents: int | None = None,
    ):
        self.controller, self.rule, self.layout, self.dt, self.rows = (
            controller,
            rule,
            layout,
            float(dt),
            rows,
        )
        self.name = name or type(controller).__name__
        """What the errors name: the method (``build_batch`` sets it), else the controller's class."""
        self.n_agents = n_agents or rows
        """N: rows b N .. b N + N - 1 are episode b's agents (what the errors name)."""
        self.command = np.zeros((rows, 4))
        """The command each row's actuator holds (plays, under a plan-playing actuator) next."""
        P = layout.plan_moves
        self.moves = np.zeros((rows, P, 4))  # the plan each row's actuator plays (P = 1: the hold)
        self.move_k = np.full(rows, P - 1, np.int64)
        self.info: dict[str, np.ndarray] = {}

    def where(self, rows) -> str:
        """Rows as the errors name them: ``episode b auv_i``, the first few."""
        idx = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows, int)
        named = [f"episode {i // self.n_agents} auv_{i % self.n_agents}" for i in idx[:4]]
        return ", ".join(named) + (f" and {idx.size - 4} more" if idx.size > 4 else "")

    def _checked(self, obs, live) -> tuple[Fields, np.ndarray]:
        """The step's fields and live rows, or a ValueError naming the method, the rows and the
        fields, before any state changes."""
        x = np.asarray(obs)
        if x.ndim != 2 or x.shape != (self.rows, self.layout.size):
            raise ValueError(
                f"{self.name}: observations of shape {x.shape}; this policy takes ({self.rows}, "
                f"{self.layout.size}): {self.rows // self.n_agents} episode(s) x {self.n_agents} agents, "
                "one row per agent"
            )
        if live is None:
            live = np.ones(self.rows, bool)
        else:
            live = np.asarray(live)
            if live.shape != (self.rows,):
                raise ValueError(f"{self.name}: live of shape {live.shape}; this policy takes ({self.rows},)")
            live = live.astype(bool)
        F = Fields(self.layout, x)
        # a row sum is finite when every entry is (or overflows: the exact test then decides)
        bad = live & ~np.isfinite(F.x.sum(axis=1))
        if bad.any():
            bad &= ~np.isfinite(F.x).all(axis=1)
        if bad.any():
            cols = ~np.isfinite(F.x[bad]).all(axis=0)  # the columns with a non-finite value
            names = [n for n in self.layout.names if cols[self.layout.slice(n)].any()]
            raise ValueError(
                f"{self.name}: non-finite observations of {self.where(bad)} (fields {', '.join(names)})"
            )
        return F, live

    def reset(self, rows: np.ndarray | None = None, seeds: Sequence[int | None] | None = None) -> None:
        """Start the episodes of ``rows`` (every row when None). ``seeds``: one per episode of the
        batch (a stochastic policy's draws, e.g. a learned trigger's, come from it; a scripted
        method is deterministic given its observations and ignores it)."""
        rows = np.ones(self.rows, bool) if rows is None else np.asarray(rows, bool)
        self.controller.reset(rows)
        self.rule.reset(rows)
        self.command[rows] = 0.0
        self.moves[rows] = 0.0
        self.move_k[rows] = self.layout.plan_moves - 1

    def act(self, obs, live: np.ndarray | None = None) -> np.ndarray:
        """(M, A) actions for (M, D) observations (A = ``layout.action_size``: 5, or a plan's
        under a plan-playing actuator, :meth:`_plans`); a batch of another shape, or a live row's
        non-finite observation, is a ValueError before any state changes, and a non-finite command
        is refused before it is latched (the rows' estimates have advanced: reset them)."""
        F, live = self._checked(obs, live)
        P = self.layout.plan_moves
        if P > 1:  # what each actuator plays now, as the env's does, for the laws that model it
            step = live & (self.move_k < P - 1)
            self.move_k[step] += 1
            self.command[step] = self.moves[step, self.move_k[step]]
        info = dict(self.controller.observe(F, self.dt))
        d = self.rule.decide(F, self.dt, info)
        trig = d.trigger & live
        if trig.any():
            cmd, cinfo = self.controller.compute(F, trig)
            new = np.asarray(cmd, dtype=float)[trig]
            if new.shape[1:] != (4,) or not np.all(np.isfinite(new)):
                bad = np.flatnonzero(trig)[~np.all(np.isfinite(new), axis=1)]
                raise ValueError(
                    f"{self.name}: {type(self.controller).__name__}.compute returned a non-finite "
                    f"command for {self.where(bad)}: {new[~np.all(np.isfinite(new), axis=1)][:3].tolist()}"
                )
            self.command[trig] = np.clip(new, -1.0, 1.0)
            info.update(cinfo)
            self.rule.triggered(F, self.command, info, trig)
        self.controller.commit(F, self.command, trig)
        cause = np.where(trig, d.cause, -1).astype(np.int8)
        self.info = {**info, "triggered": trig, "cause": cause, "margin": d.margin}
        out = [self.command, np.where(trig, 1.0, -1.0)[:, None]]
        if P > 1:
            if trig.any():
                self.moves[trig] = self._plans(F, trig)[trig]
                self.move_k[trig] = 0
            out.append(self.moves[:, 1:].reshape(self.rows, -1))
        if self.layout.intent:
            out.append(self._intent(F, info))
        return np.concatenate(out, axis=1).astype(np.float32)

    def _intent(self, F: Fields, info: Mapping[str, np.ndarray]) -> np.ndarray:
        """(M, 3) the NED acceleration each row's controller intends over the coming step, for the
        ``commanded`` packet option: the controller's ``intent(F, command, info)`` (the MPC's plan;
        the other registry methods' nominal model under the held command plus their estimate of
        the unknown acceleration, :func:`~auv_marl.policies.common.nominal_intent`); zeros from a
        controller that states none."""
        own = getattr(self.controller, "intent", None)
        if own is None:
            return np.zeros((self.rows, 3))
        return np.asarray(own(F, self.command, info), dtype=float)

    def _plans(self, F: Fields, trig: np.ndarray) -> np.ndarray:
        """(M, P, 4) the plans of the triggering rows ``trig``, their first move the command just
        taken: the controller's own (``controller.plan(F, command, trig, P, dt)``, the MPC's
        planned moves) where it has one, else the command held over the plan (in heading mode its
        set-point advanced at the rate feed-forward the row knows, ``ref_r``, as the env advances
        it under the hold: the zero-order hold as a plan)."""
        P = self.layout.plan_moves
        own = getattr(self.controller, "plan", None)
        if own is not None:
            plans = np.asarray(own(F, self.command, trig, P, self.dt), dtype=float)
        else:
            plans = np.repeat(self.command[:, None], P, axis=1)
            if self.layout.action_mode == "heading":
                ahead = np.arange(P) * self.dt * F["ref_r"][:, None]
                plans[..., 3] = wrap_angle(np.pi * self.command[:, None, 3] + ahead) / np.pi
        plans[:, 0] = self.command
        return np.clip(plans, -1.0, 1.0)


def stack_params(configs: Sequence[Any]) -> Any:
    """One config per row (frozen dataclasses of one class) as one object whose numeric fields are
    (M,) arrays and whose other fields (strings, booleans) are the rows' common value; rows that
    differ in a non-numeric field are a ValueError (a batch holds one variant of a method)."""
    first = configs[0]
    if not all(type(c) is type(first) for c in configs):
        raise ValueError(
            f"stack_params: configs of one class expected, got {sorted({type(c).__name__ for c in configs})}"
        )
    out = {}
    for f in dataclasses.fields(first):
        vals = [getattr(c, f.name) for c in configs]
        v0 = vals[0]
        if isinstance(v0, (bool, str)) or v0 is None:
            if any(v != v0 for v in vals):
                raise ValueError(
                    f"stack_params: {type(first).__name__}.{f.name} differs between rows: {set(vals)}"
                )
            out[f.name] = v0
        else:
            out[f.name] = np.asarray(vals, dtype=float)
    return _Stacked(type(first).__name__, out)


class _Stacked:
    def __init__(self, name: str, values: dict):
        self._name = name
        self.__dict__.update(values)

    def __repr__(self) -> str:
        return f"stacked {self._name}"


class PerAgentController(BatchController):
    """A user's per-agent :class:`~auv_marl.policies.base.Controller` objects, one per row, run
    row by row in a batch."""

    def __init__(self, controllers: Sequence[Any], rngs: Sequence[np.random.Generator] | None = None):
        self.controllers = list(controllers)
        self.rows = len(self.controllers)
        self.rngs = list(rngs) if rngs is not None else [np.random.default_rng(i) for i in range(self.rows)]
        self._f: list = [None] * self.rows

    def reset(self, rows):
        for i in np.flatnonzero(rows):
            self.controllers[i].reset(self.rngs[i])

    def observe(self, F, dt):
        self._f = [F.row(i) for i in range(self.rows)]
        return _stack_infos([c.observe(f, dt) for c, f in zip(self.controllers, self._f)], self.rows)

    def compute(self, F, rows):
        out = np.zeros((self.rows, 4))
        infos: list[dict] = [{} for _ in range(self.rows)]
        for i in np.flatnonzero(rows):
            c = self.controllers[i]
            cmd, infos[i] = c.compute(self._f[i])
            cmd = np.asarray(cmd, dtype=float)
            if cmd.shape != (4,) or not np.all(np.isfinite(cmd)):
                raise ValueError(
                    f"{type(c).__name__}.compute returned {cmd.tolist()!r} for row {i}; expected 4 "
                    "finite numbers"
                )
            out[i] = cmd
        return out, _stack_infos(infos, self.rows)

    def commit(self, F, command, triggered):
        for i, c in enumerate(self.controllers):
            c.commit(self._f[i], command[i], bool(triggered[i]))


class PerAgentRule(BatchRule):
    """A user's per-agent :class:`~auv_marl.policies.base.TriggerRule` objects, one per row."""

    def __init__(self, rules: Sequence[Any]):
        self.rules = list(rules)
        self.rows = len(self.rules)
        self._f: list = [None] * self.rows

    def reset(self, rows):
        for i in np.flatnonzero(rows):
            self.rules[i].reset()

    def decide(self, F, dt, info):
        self._f = [F.row(i) for i in range(self.rows)]
        trig = np.zeros(self.rows, bool)
        cause = np.full(self.rows, -1, np.int8)
        margin = np.full(self.rows, math.inf)
        for i, (r, f) in enumerate(zip(self.rules, self._f)):
            row_info = {k: v[i] for k, v in info.items()}
            trig[i] = bool(r.should_trigger(f, dt, row_info))
            if trig[i]:
                name = getattr(r, "cause", None) or "unspecified"
                cause[i] = CAUSE_CODES.get(name, CAUSE_CODES["unspecified"])
            margin[i] = float(getattr(r, "margin", math.inf))
        return Decision(trig, cause, margin)

    def triggered(self, F, command, info, rows):
        for i in np.flatnonzero(rows):
            self.rules[i].triggered(self._f[i], command[i], {k: v[i] for k, v in info.items()})


def _stack_infos(infos: Sequence[Mapping[str, Any]], rows: int) -> dict[str, np.ndarray]:
    """Per-row info dicts as arrays per key (rows without the key: NaN, or False for a bool)."""
    keys = {k for d in infos for k in d}
    out = {}
    for k in keys:
        vals = [d.get(k) for d in infos]
        sample = next(v for v in vals if v is not None)
        arr = np.asarray(sample)
        if arr.dtype == bool:
            out[k] = np.array([bool(v) if v is not None else False for v in vals])
        elif np.issubdtype(arr.dtype, np.number):
            fill = np.full(arr.shape, np.nan)
            out[k] = np.stack([np.asarray(v, float) if v is not None else fill for v in vals])
    return out


def row_info(info: Mapping[str, Any], i: int, rows: int) -> dict[str, Any]:
    """Row ``i`` of a :class:`BatchPolicy`'s ``info`` as one agent's: its per-row diagnostics
    (scalars as Python numbers), ``triggered``, ``cause`` (a name, None without a trigger) and
    ``margin``."""
    out = {
        k: (v[i].item() if v[i].ndim == 0 else v[i])
        for k, v in info.items()
        if isinstance(v, np.ndarray) and v.shape[:1] == (rows,)
    }
    out["triggered"] = bool(info["triggered"][i])
    out["cause"] = CAUSES[int(info["cause"][i])] if out["triggered"] else None
    out["margin"] = float(info["margin"][i])
    return out


class BatchTeam:
    """One episode's team of a batched method: the B = 1 face of a :class:`BatchPolicy` over its N
    agents (what :func:`~auv_marl.policies.registry.make_team` returns), with the per-agent
    :class:`~auv_marl.policies.base.Team`'s interface: ``reset(seed)``, ``act(observations,
    agents)``, ``infos`` (per agent: triggered, cause, margin, the controller's per-row
    diagnostics) and :meth:`counts`."""

    def __init__(self, policy: BatchPolicy, agents: Sequence[str]):
        if len(agents) != policy.rows:
            raise ValueError(f"BatchTeam: {len(agents)} agents for a policy of {policy.rows} rows")
        self.policy, self.agents = policy, list(agents)
        self._index = {a: i for i, a in enumerate(self.agents)}
        self._obs = np.zeros((policy.rows, policy.layout.size), np.float32)
        self.infos: dict[str, dict[str, Any]] = {}

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seeds=[seed])
        self._obs[:] = 0.0
        self.infos = {}

    def act(self, observations: Mapping[str, np.ndarray], agents=None) -> dict[str, np.ndarray]:
        """Actions for the observed agents, or only for ``agents`` among them (the env's live ones);
        an agent without an observation this step keeps its last one and does not act."""
        unknown = set(observations) - set(self._index)
        if unknown:
            raise KeyError(f"no policy for agent(s) {sorted(unknown)}; team has {self.agents}")
        acting = [a for a in observations if agents is None or a in set(agents)]
        live = np.zeros(self.policy.rows, bool)
        for a, o in observations.items():
            self._obs[self._index[a]] = o
        for a in acting:
            live[self._index[a]] = True
        act = self.policy.act(self._obs, live)
        self.infos = {a: row_info(self.policy.info, self._index[a], self.policy.rows) for a in acting}
        return {a: act[self._index[a]] for a in acting}

    def counts(self) -> dict[str, list[int] | None]:
        """Per agent: the QP solves its controller made (``qp_solves``) and the command computations
        when they differ from its triggers (``computations``, None: one per trigger)."""
        qp = getattr(self.policy.controller, "qp_solves", None)
        comp = getattr(self.policy, "computations", None)
        return {
            "qp_solves": [0] * self.policy.rows if qp is None else [int(q) for q in np.asarray(qp)],
            "computations": None if comp is None else [int(c) for c in np.asarray(comp)],
        }

    @property
    def command(self) -> np.ndarray:
        """(N, 4) the commands the actuators hold, float64."""
        return self.policy.command.copy()
