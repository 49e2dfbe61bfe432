"""The batched control stack against the controller goldens (:mod:`tests.golden_control`): every
scripted method on paper_wc1, paper_wc2 and cluttered, three seeds as one batch, 300 steps,
replayed open loop. Each command agrees with the one the per-agent code recorded within 1e-9 and
each decision is the recorded one, except where the recorded margin was below 1e-9."""

from __future__ import annotations

import numpy as np
import pytest

from auv_marl.policies.batch import PerAgentController
from auv_marl.policies.registry import build, build_batch, method_params
from auv_marl.policies.triggers import PredictionErrorETMBatch

from .golden_control import METHODS, SCENARIOS, SEEDS, load, replay

BATCHED = ("pd", "backstepping", "backstepping_periodic", "detm", "rbfnn", "etm_mpc", "mpc")
"""The methods ported to the batched stack so far (the others are the per-agent code's)."""


@pytest.fixture(scope="module")
def runs():
    return load()


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("method", [m for m in METHODS if m in BATCHED])
def test_the_batched_method_replays_the_per_agent_goldens(runs, method, scenario):
    def make(sc, layout, rows):
        return build_batch(method, sc, layout, rows, method_params(method, None, sc.action_mode))

    for rep in replay(method, scenario, make, runs=runs):
        assert rep.ok, str(rep)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_batched_prediction_rule_replays_on_the_per_agent_mpc(runs, scenario):
    """etm_mpc_prediction's batched rule (build_batch's) deciding for the per-agent MPC
    controllers, one per row, each seed's built by registry.build as its team's (until the MPC is
    batched and the test above covers the pair)."""
    method = "etm_mpc_prediction"

    def make(sc, layout, rows):
        params = method_params(method, None, sc.action_mode)
        teams = [build(method, sc, layout, params) for _ in SEEDS]
        ctrls = [p.controller for t in teams for p in t.policies.values()]
        assert len(ctrls) == rows
        # the generators Team.reset(seed) gives its agents
        rngs = [g for s in SEEDS for g in np.random.default_rng(s).spawn(sc.n_agents)]
        policy = build_batch(method, sc, layout, rows, params, controller=PerAgentController(ctrls, rngs))
        assert isinstance(policy.rule, PredictionErrorETMBatch)
        return policy

    for rep in replay(method, scenario, make, runs=runs):
        assert rep.ok, str(rep)
