"""A user's own per-agent controller and trigger rule: a controller computes, a trigger rule
decides when.

On every step a policy sees only its own observation (through the scenario's
:class:`~auv_marl.layout.ObsLayout`). The trigger rule runs first, on what the agent observes
now; only on a trigger step is the controller asked for a new command, which the env latches and
holds (zero-order hold) until the next trigger, and the agent broadcasts. Controllers may update
cheap internal estimates every step (:meth:`Controller.observe`), e.g. an adaptive law.

The built-in methods compose the same way over many agents and episodes at once
(:mod:`auv_marl.policies.batch`); a per-agent :class:`Controller` or :class:`TriggerRule` runs
there too, row by row (:class:`~auv_marl.policies.batch.PerAgentController`,
:class:`~auv_marl.policies.batch.PerAgentRule`), e.g. under a built-in method's rule
(``build_batch(..., controller=PerAgentController(...))``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from auv_marl.layout import ObsLayout

__all__ = ["Controller", "TriggerRule", "EventTriggered", "Team"]


class Controller:
    """Computes a normalised command (X, Y, Z, N in [-1, 1]) from one agent's observation."""

    def reset(self, rng: np.random.Generator) -> None:
        """Start of an episode."""

    def observe(self, f: Mapping[str, np.ndarray], dt: float) -> dict[str, Any]:
        """Every step, before the trigger decision: update internal estimates; return diagnostics."""
        return {}

    def compute(self, f: Mapping[str, np.ndarray]) -> tuple[np.ndarray, dict[str, Any]]:
        """On a trigger step: the new command (4,) and diagnostics."""
        raise NotImplementedError

    def commit(self, f: Mapping[str, np.ndarray], command: np.ndarray, triggered: bool) -> None:
        """Every step, after the decision: the normalised command the actuator will hold over the
        coming step (new on a trigger step, the previous one otherwise)."""


class TriggerRule:
    """Decides whether an agent triggers (recomputes, updates the actuator, broadcasts) now.

    A rule names why it fired in ``cause`` (one of :data:`auv_marl.policies.batch.CAUSES`, or
    any short string of a user's rule), set by ``should_trigger`` whenever it returns True; a rule
    that does not say is logged as "unspecified"."""

    cause: str | None = None
    margin: float = math.inf
    """The decision's margin: the smallest distance, in the compared quantity's own units, of any
    state-dependent comparison this step's decision made from its threshold (inf: none, e.g. a
    schedule). A replay of the decision by other arithmetic may differ only where it is tiny (the
    controller goldens record it)."""

    def reset(self) -> None:
        """Start of an episode."""

    def should_trigger(self, f: Mapping[str, np.ndarray], dt: float, info: Mapping[str, Any]) -> bool:
        """``info``: the controller's per-step diagnostics (e.g. its disturbance estimate)."""
        raise NotImplementedError

    def triggered(self, f: Mapping[str, np.ndarray], command: np.ndarray, info: Mapping[str, Any]) -> None:
        """Called after a trigger with the new command and the controller's diagnostics."""


class EventTriggered:
    """A policy: ``rule`` decides, ``controller`` computes on trigger steps."""

    def __init__(self, controller: Controller, rule: TriggerRule, layout: ObsLayout, dt: float):
        self.controller, self.rule, self.layout, self.dt = controller, rule, layout, float(dt)
        self.info: dict[str, Any] = {}

    def reset(self, rng: np.random.Generator) -> None:
        self.controller.reset(rng)
        self.rule.reset()
        self._command = np.zeros(4)

    @property
    def command(self) -> np.ndarray:
        """The normalised command (4,) the actuator holds, in float64 (the action carries it as
        float32)."""
        return self._command.copy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        f = self.layout.unpack(np.asarray(obs, dtype=np.float64))
        info = dict(self.controller.observe(f, self.dt))
        trig = bool(self.rule.should_trigger(f, self.dt, info))
        if trig:
            cmd, cinfo = self.controller.compute(f)
            cmd = np.asarray(cmd, dtype=float)
            if cmd.shape != (4,) or not np.all(np.isfinite(cmd)):
                raise ValueError(
                    f"{type(self.controller).__name__}.compute returned {cmd!r}; expected 4 finite numbers"
                )
            self._command = np.clip(cmd, -1.0, 1.0)
            info.update(cinfo)
            self.rule.triggered(f, self._command, info)
        self.controller.commit(f, self._command, trig)
        info["triggered"] = trig
        info["cause"] = (getattr(self.rule, "cause", None) or "unspecified") if trig else None
        info["margin"] = float(getattr(self.rule, "margin", math.inf))
        self.info = info
        return np.concatenate([self._command, [1.0 if trig else -1.0]]).astype(np.float32)


class Team:
    """Agent name -> policy; what a runner calls."""

    def __init__(self, policies: Mapping[str, EventTriggered]):
        self.policies = dict(policies)
        self.infos: dict[str, dict[str, Any]] = {}

    def reset(self, seed: int | None = None) -> None:
        root = np.random.default_rng(seed)
        for policy, child in zip(self.policies.values(), root.spawn(len(self.policies))):
            policy.reset(child)
        self.infos = {}

    def act(self, observations: Mapping[str, np.ndarray], agents=None) -> dict[str, np.ndarray]:
        """Actions for the observed agents, or only for ``agents`` among them (pass the env's
        ``agents``, the live ones: PettingZoo's ``step`` returns a last observation for agents that
        just ended, and an action for them is an error at the next step)."""
        unknown = set(observations) - set(self.policies)
        if unknown:
            raise KeyError(f"no policy for agent(s) {sorted(unknown)}; team has {sorted(self.policies)}")
        if agents is not None:
            live = set(agents)
            observations = {a: o for a, o in observations.items() if a in live}
        actions = {a: self.policies[a].act(o) for a, o in observations.items()}
        self.infos = {a: self.policies[a].info for a in observations}
        return actions

    def counts(self) -> dict[str, list[int] | None]:
        """Per agent: the QP solves its controller made (``qp_solves``) and, where a policy counts
        them itself (a learned policy's network runs every step), its command computations
        (``computations``, None: one per trigger)."""
        pols = list(self.policies.values())
        qp = [int(getattr(getattr(p, "controller", None), "qp_solves", 0)) for p in pols]
        comp = [getattr(p, "computations", None) for p in pols]
        return {"qp_solves": qp, "computations": None if all(c is None for c in comp) else comp}
