"""The batched control stack against the controller goldens (:mod:`tests.golden_control`): every
scripted method on paper_wc1, paper_wc2 and cluttered, three seeds as one batch, 300 steps,
replayed open loop. Each command agrees with the one the per-agent code recorded within 1e-9 and
each decision is the recorded one, except where the recorded margin was below 1e-9."""

from __future__ import annotations

import pytest

from auv_marl.policies.registry import build_batch, method_params

from .golden_control import METHODS, SCENARIOS, load, replay

BATCHED = METHODS
"""Every scripted method runs on the batched stack."""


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
