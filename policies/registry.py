"""Named methods: ``make_team(name, scenario, layout)`` builds a team for a scenario.

| name | the paper's name | controller | trigger |
|---|---|---|---|
| ``etm_mpc`` | This paper | MPC + RBFNN estimate + command filter | prediction-error ETM |
| ``etm_mpc_dynamic`` | (variant) | the same | dynamic ETM (Girard 2015) |
| ``rbfnn`` | Method 1 | adaptive RBFNN command-filtered fixed-time backstepping | static ETM |
| ``detm`` | Method 2 | command-filtered fixed-time backstepping, distributed (consensus) | static ETM |
| ``backstepping`` | Backstepping | dynamic-surface backstepping (nominal model) | fixed-threshold ETM |
| ``mpc`` | (ablation) | the same MPC as etm_mpc | periodic, every step |
| ``pd`` | (reference) | PD with nominal feedforward | periodic, every step |

Gains and thresholds come from ``policies/tuned/<name>.toml`` when present (written by the
tuning procedure, ``auv-marl tune``); otherwise the defaults of the dataclasses.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from auv_marl.layout import ObsLayout
from auv_marl.scenarios import Scenario

from .base import EventTriggered, Team

__all__ = [
    "make_team",
    "method_params",
    "list_methods",
    "METHODS",
    "TUNED_DIR",
    "load_tuned",
    "tuned_file",
    "NOMINAL_SENSOR",
    "POLICIES_VERSION",
]

TUNED_DIR = Path(__file__).with_name("tuned")

POLICIES_VERSION = 2
"""Version of what the scripted methods compute: bumped by every change to a controller or rule
that alters an episode for the same scenario, seed and parameters (their defaults included), so
that stored results of the old behaviour are recomputed. 2: noise-aware rules (the nominal sensor
specification below), the plan anchored at the rule's prediction, trigger causes, heading set-point
mode (moment mode is bit for bit version 2's without it)."""

NOMINAL_SENSOR = {
    "noise_position": 0.025,
    "noise_attitude": 0.003,
    "noise_velocity": 0.01,
    "noise_rate": 0.003,
}
"""The nominal sensor specification every event-triggered rule is given (standard deviations: m,
rad, m/s, rad/s), as the controllers are given the nominal vehicle model: a USBL/DVL/AHRS-class
set for a BlueROV2-size vehicle, chosen by us and never read from a scenario. The rules count an
event only when what they watch is inconsistent with this noise (a chi-square test,
:class:`~auv_marl.policies.triggers.PredictionErrorETM`); the scenarios' true noise differs
(``paper_wc2``: 0.02 m, 0.002 rad, 0.01 m/s, 0.002 rad/s; ``paper_wc1``: none)."""

SAFETY_RATE = 1.0
"""Barrier rate (1/s) of the safety event every event-triggered rule carries, and of the
backstepping laws' safety filter (``apf.barrier_rate`` defaults to the same)."""


def tuned_file(name: str, mode: str = "moment") -> Path:
    """Where a method's tuned parameters for an action mode live (``<name>.toml`` for the moment
    mode, ``<name>.heading.toml`` for the heading set-point mode)."""
    return TUNED_DIR / (f"{name}.toml" if mode == "moment" else f"{name}.{mode}.toml")


def load_tuned(name: str, mode: str = "moment") -> dict[str, Any]:
    """The tuned parameters of a method in an action mode (empty when none are stored)."""
    path = tuned_file(name, mode)
    if not path.exists():
        return {}
    return tomllib.loads(path.read_text()).get("params", {})


def _team(scenario: Scenario, layout: ObsLayout, make: Callable[[], tuple]) -> Team:
    names = [f"auv_{i}" for i in range(scenario.n_agents)]
    policies = {}
    for a in names:
        controller, rule = make()
        policies[a] = EventTriggered(controller, rule, layout, scenario.dt)
    return Team(policies)


def build(name: str, scenario: Scenario, layout: ObsLayout, params: dict[str, Any] | None = None) -> Team:
    """A team of method ``name`` with parameters ``params`` (a flat dict; see each factory).
    ``"trig.every": P`` replaces any method's rule by periodic sampling every P control steps."""
    from .avoidance import APF
    from .backstepping import BacksteppingController, BacksteppingGains
    from .common import NominalModel
    from .pd import PDController
    from .rbfnn import RBFConfig
    from .triggers import DynamicETM, Periodic, PredictionErrorETM, StaticETM

    P = dict(params or {})
    every = P.pop("trig.every", None)
    if every is not None and (isinstance(every, bool) or int(every) != every or every < 1):
        raise ValueError(f"trig.every: a sampling period in control steps, >= 1; got {every!r}")
    # "trig.every": P samples the method periodically every P control steps instead of its own rule
    # (the periodic baselines at matched rates); the MPC then blocks its first move over the hold
    setpoint = scenario.action_mode == "heading"
    # heading set-point mode: the vehicle's autopilot holds the commanded heading at the physics
    # rate, the controllers send the desired heading, and the rules watch translation only (the
    # heading stays a measured quantity of the evaluation)
    model = NominalModel(scenario.vehicle, heading_setpoint=setpoint)
    apf = APF(
        **{
            "vehicle_radius": scenario.vehicle.radius,
            **{k[4:]: v for k, v in P.items() if k.startswith("apf.")},
        }
    )

    def take(prefix, cls, **defaults):
        keys = {k[len(prefix) :]: v for k, v in P.items() if k.startswith(prefix)}
        return cls(**{**defaults, **keys})

    # every event-triggered rule also fires on the obstacle barrier condition (triggers._Timed)
    safety = {"safety_rate": SAFETY_RATE, "radius": scenario.vehicle.radius, **NOMINAL_SENSOR}
    if setpoint:
        safety["heading_weight"] = 0.0

    if name == "pd":
        return _team(
            scenario,
            layout,
            lambda: (
                PDController(model, **{k[3:]: v for k, v in P.items() if k.startswith("pd.")}),
                Periodic(1 if every is None else int(every)),
            ),
        )
    if name in ("rbfnn", "detm", "backstepping"):
        defaults = {
            "rbfnn": {},
            "detm": {"bs.consensus": 0.3},
            "backstepping": {"bs.filter": "first_order", "bs.filter_wn": 10.0, "bs.alpha1": 0.0},
        }[name]
        P = {**defaults, **P}
        gains = take("bs.", BacksteppingGains)
        est = take("nn.", RBFConfig) if name == "rbfnn" else None
        etm_defaults = {"sigma": 0.0, "eps": 0.05} if name == "backstepping" else {}

        def rule():
            if every is not None:
                return Periodic(int(every))
            return take("etm.", StaticETM, **etm_defaults, **safety)

        return _team(scenario, layout, lambda: (BacksteppingController(model, gains, est, apf), rule()))
    if name in ("etm_mpc", "etm_mpc_dynamic", "mpc"):
        from .mpc import MPCConfig, MPCController

        cfg = take("mpc.", MPCConfig)
        hold = (1 if every is None else int(every)) * scenario.dt
        if hold > cfg.step + 1e-12:  # the first move is held as long as the command is: block it so
            import dataclasses

            span = cfg.horizon * cfg.step  # the same prediction span, in steps of the hold
            cfg = dataclasses.replace(cfg, step=hold, horizon=max(2, round(span / hold)))
        est = take("nn.", RBFConfig)
        fb = take("bs.", BacksteppingGains)

        def make():
            ctrl = MPCController(
                model, cfg, scenario, est, fallback=BacksteppingController(model, fb, None, apf)
            )
            if name == "mpc" or every is not None:
                return ctrl, Periodic(1 if every is None else int(every))
            if name == "etm_mpc_dynamic":
                return ctrl, take("etm.", DynamicETM, **safety)
            return ctrl, PredictionErrorETM(
                model,
                **{
                    "horizon": cfg.horizon * cfg.step,
                    "heading_wn": cfg.heading_wn,
                    "dt": scenario.dt,
                    **safety,
                    **{k[4:]: v for k, v in P.items() if k.startswith("etm.")},
                },
            )

        return _team(scenario, layout, make)
    raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")


#: name -> one-line description
METHODS: dict[str, str] = {
    "etm_mpc": "This paper: MPC (QP stated in cvxpy, solved by DAQP/Clarabel) + RBFNN estimate + "
    "command filter, prediction-error ETM",
    "etm_mpc_dynamic": "This paper's controller with the dynamic ETM of Girard 2015",
    "rbfnn": "Method 1: adaptive RBFNN command-filtered fixed-time backstepping, static ETM",
    "detm": "Method 2: command-filtered fixed-time backstepping, distributed static ETM",
    "backstepping": "Backstepping: dynamic-surface backstepping on the nominal model, fixed-threshold ETM",
    "mpc": "(ablation) the same MPC, triggered every step",
    "pd": "(reference) PD with nominal-model feedforward, triggered every step",
}


def list_methods() -> dict[str, str]:
    return dict(METHODS)


def method_params(name: str, overrides: dict[str, Any] | None = None, mode: str = "moment") -> dict[str, Any]:
    """The parameters method ``name`` runs with in action ``mode``: its stored tuned ones, then
    ``overrides`` (flat keys as in the tuned files, e.g. ``{"etm.delta": 0.02}``). What a stored
    result records."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return {**load_tuned(name, mode), **dict(overrides or {})}


def make_team(name: str, scenario: Scenario, layout: ObsLayout, params: dict[str, Any] | None = None) -> Team:
    """The named method with its stored tuned parameters for the scenario's action mode,
    overridden by ``params``."""
    return build(name, scenario, layout, method_params(name, params, scenario.action_mode))
