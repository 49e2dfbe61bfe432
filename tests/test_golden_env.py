"""The env's whole interface, bit for bit, against goldens recorded before the batched-core
refactor (see :mod:`tests.golden`): every preset, random actions and the ``pd`` and ``etm_mpc``
teams, 150 steps each."""

from __future__ import annotations

import json

import pytest

from .golden import ENV_DRIVERS, ENV_GOLDEN, cpu_signature, record_env_episode

RECORD = json.loads(ENV_GOLDEN.read_text())
GOLDENS = RECORD["runs"]


@pytest.mark.parametrize("key", sorted(GOLDENS))
def test_env_matches_golden(key):
    if cpu_signature() != RECORD["cpu"]:
        pytest.skip(
            f"goldens recorded on {RECORD['cpu']!r}, this is {cpu_signature()!r}: compiled rounding "
            "differs in the last bits; regenerate with python -m tests.golden (the 1e-8 physics golden "
            "in test_substeps still runs)"
        )
    scenario, driver = key.split("/")
    assert driver in ENV_DRIVERS
    got, want = record_env_episode(scenario, driver), GOLDENS[key]
    moved = sorted(k for k in want["fields"] if got["fields"].get(k) != want["fields"][k])
    first = next((i for i, (a, b) in enumerate(zip(got["steps"], want["steps"])) if a != b), None)
    assert not moved and got["steps"] == want["steps"], (
        f"{key}: the env moved from its golden at step {first} in {moved} "
        f"({len(got['steps'])} vs {len(want['steps'])} records); if intended, regenerate with "
        "python -m tests.golden and say why in the commit"
    )
