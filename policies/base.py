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
    """A policy: ``rule`` decides, ``controller`` computes on trigger steps; the one-agent face of
    a :class:`~auv_marl.policies.batch.BatchPolicy` of one row over the user's objects (the step's
    order, the held command and its checks live there once)."""

    def __init__(self, controller: Controller, rule: TriggerRule, layout: ObsLayout, dt: float):
        from .batch import BatchPolicy, PerAgentController, PerAgentRule

        self.controller, self.rule, self.layout, self.dt = controller, rule, layout, float(dt)
        self._policy = BatchPolicy(PerAgentController([controller]), PerAgentRule([rule]), layout, dt, 1)
        self.info: dict[str, Any] = {}

    def reset(self, rng: np.random.Generator) -> None:
        self._policy.controller.rngs = [rng]
        self._policy.reset()
        self.info = {}

    @property
    def command(self) -> np.ndarray:
        """The normalised command (4,) the actuator holds, in float64 (the action carries it as
        float32)."""
        return self._policy.command[0].copy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        from .batch import row_info

        action = self._policy.act(np.asarray(obs, dtype=np.float64)[None])[0]
        self.info = row_info(self._policy.info, 0, 1)
        return action


class Team:
    """Agent name -> policy; what a runner calls: the agents' controllers and rules run as one
    :class:`~auv_marl.policies.batch.BatchTeam` (a row per agent), their generators spawned from
    the episode's seed."""

    def __init__(self, policies: Mapping[str, EventTriggered]):
        from .batch import BatchPolicy, BatchTeam, PerAgentController, PerAgentRule

        self.policies = dict(policies)
        pols = list(self.policies.values())
        if not pols:
            raise ValueError("Team: no policies")
        first = pols[0]
        for a, p in self.policies.items():
            if (p.layout is not first.layout and p.layout != first.layout) or p.dt != first.dt:
                raise ValueError(f"Team: {a}'s layout or dt differs from the first agent's (one env's team)")
        ctrl = PerAgentController([p.controller for p in pols])
        policy = BatchPolicy(ctrl, PerAgentRule([p.rule for p in pols]), first.layout, first.dt, len(pols))
        self._team = BatchTeam(policy, list(self.policies))
        self.infos: dict[str, dict[str, Any]] = {}

    def reset(self, seed: int | None = None) -> None:
        self._team.policy.controller.rngs = list(np.random.default_rng(seed).spawn(len(self.policies)))
        self._team.reset(seed)
        self.infos = {}

    def act(self, observations: Mapping[str, np.ndarray], agents=None) -> dict[str, np.ndarray]:
        """Actions for the observed agents, or only for ``agents`` among them (pass the env's
        ``agents``, the live ones: PettingZoo's ``step`` returns a last observation for agents that
        just ended, and an action for them is an error at the next step)."""
        actions = self._team.act(observations, agents)
        self.infos = self._team.infos
        return actions

    def counts(self) -> dict[str, list[int] | None]:
        """Per agent: the QP solves its controller made (``qp_solves``, a controller's own count)
        and its command computations (None: one per trigger)."""
        qp = [int(getattr(p.controller, "qp_solves", 0)) for p in self.policies.values()]
        return {"qp_solves": qp, "computations": None}
