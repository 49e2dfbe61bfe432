"""auv-marl: a PettingZoo formation of Fossen 6-DOF AUVs where every control update and broadcast
costs something.

    >>> import auv_marl
    >>> env = auv_marl.parallel_env("paper_wc1")
    >>> obs, infos = env.reset(seed=0)
"""

from __future__ import annotations

from .core import ENV_SEMANTICS
from .formation import INFO_KEYS, FormationEnv
from .layout import ObsLayout
from .price import TriggerPrice
from .scenarios import Scenario, ScenarioError, list_scenarios, load_scenario
from .vehicles import Vehicle, bluerov2_heavy

__version__ = "0.1.0"

__all__ = [
    "FormationEnv",
    "parallel_env",
    "env",
    "raw_env",
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "list_scenarios",
    "ObsLayout",
    "INFO_KEYS",
    "ENV_SEMANTICS",
    "Vehicle",
    "bluerov2_heavy",
    "TriggerPrice",
    "__version__",
]


def parallel_env(
    scenario="paper_wc1", render_mode=None, max_cycles=None, dead_actions="raise"
) -> FormationEnv:
    """The PettingZoo parallel environment (the native form). ``dead_actions``: what an action for
    an agent no longer live gets, "raise" (default: a ValueError naming the agent; act for
    ``env.agents`` only) or "ignore" (dropped), as in the AEC form (:func:`env`)."""
    return FormationEnv(scenario, render_mode=render_mode, max_cycles=max_cycles, dead_actions=dead_actions)


def raw_env(scenario="paper_wc1", render_mode=None, max_cycles=None, dead_actions="raise"):
    """The AEC form without the order-enforcing wrapper; each action is validated when given.
    ``dead_actions``: what an action other than ``None`` for an agent no longer live gets, "raise"
    (default: an error naming the agent; PettingZoo's AEC convention steps it with ``None``) or
    "ignore" (dropped)."""
    from pettingzoo.utils.conversions import parallel_to_aec_wrapper

    from .formation import ValidatedAEC

    par = parallel_env(scenario, render_mode, max_cycles)
    return ValidatedAEC(parallel_to_aec_wrapper(par), dead_actions=dead_actions)


def env(scenario="paper_wc1", render_mode=None, max_cycles=None, dead_actions="raise"):
    """The AEC form: :func:`raw_env` inside PettingZoo's order-enforcing wrapper. ``dead_actions``:
    what an action other than ``None`` for an agent no longer live gets, "raise" (default: a
    ValueError naming the agent; PettingZoo's AEC convention steps it with ``None``) or "ignore"
    (dropped), as in the parallel form (:func:`parallel_env`)."""
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    return OrderEnforcingWrapper(raw_env(scenario, render_mode, max_cycles, dead_actions))


def _register() -> None:
    import gymnasium

    from .central import ENV_ID

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="auv_marl.central:CentralFormationEnv",
            vector_entry_point="auv_marl.central:CentralFormationVectorEnv",
        )


_register()
