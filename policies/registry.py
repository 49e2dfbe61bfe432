"""Named methods: ``make_team(name, scenario, layout)`` builds a team for a scenario."""

from __future__ import annotations

from typing import Callable

from auv_marl.layout import ObsLayout
from auv_marl.scenarios import Scenario

from .base import Team

__all__ = ["make_team", "list_methods", "METHODS"]


def _pd(scenario: Scenario, layout: ObsLayout) -> Team:
    from .pd import pd_team

    return pd_team(scenario, layout)


#: name -> (description, factory)
METHODS: dict[str, tuple[str, Callable[[Scenario, ObsLayout], Team]]] = {
    "pd": ("(reference) PD with nominal-model feedforward, triggered every step", _pd),
}


def list_methods() -> dict[str, str]:
    return {name: desc for name, (desc, _) in METHODS.items()}


def make_team(name: str, scenario: Scenario, layout: ObsLayout) -> Team:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name][1](scenario, layout)
