"""The observation stage compiled: :func:`~auv_marl.layout.fill_observation` (what the env's step
calls) writes what the pure :func:`~auv_marl.layout.build_observation` does, bit for bit, on the
core's own inputs along episodes and on hand-built inputs at and beyond every bound."""

from __future__ import annotations

import numpy as np
import pytest

import auv_marl.core as core_module
from auv_marl.core import FormationCore
from auv_marl.layout import ObsInputs, build_observation, fill_observation


def _bits_equal(a, b):
    np.testing.assert_array_equal(np.asarray(a).view(np.uint32), np.asarray(b).view(np.uint32))


@pytest.mark.parametrize("scenario", ["paper_wc1", "paper_wc2", "cluttered", "obstacles"])
def test_the_kernel_writes_the_pure_functions_observation_along_episodes(scenario, monkeypatch):
    seen = []

    def both(layout, x, out):
        want = build_observation(layout, x)
        got = fill_observation(layout, x, out)
        _bits_equal(got, want)
        seen.append(1)
        return got

    monkeypatch.setattr(core_module, "fill_observation", both)
    core = FormationCore([scenario] * 3)
    core.reset(seeds=[0, 1, 2])
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-1, 1, (3, core.n, 5))
        a[..., 4] = np.where(rng.random((3, core.n)) < 0.3, 1.0, -1.0)
        core.step(a)
    assert len(seen) == 41


def _inputs(layout, B, n, rng, scale):
    P, K, Ko = layout.preview, layout.neighbours, layout.obstacles

    def r(*shape):
        return rng.normal(size=shape) * scale

    return ObsInputs(
        meas=r(B, n, 12),
        vel_ned=r(B, n, 3),
        t=np.abs(r(B)),
        offset=r(B, n, 3),
        ref_pos=r(B, 3),
        ref_vel=r(B, 3),
        ref_acc=r(B, 3),
        ref_psi=r(B),
        ref_r=r(B),
        preview_pos=r(B, P, 3),
        preview_vel=r(B, P, 3),
        lead_packet=r(B, n, 13),
        lead_valid=rng.random((B, n)) < 0.5,
        nb_id=rng.integers(0, n, (B, n, K)),
        nb_packet=r(B, n, K, 13),
        nb_valid=rng.random((B, n, K)) < 0.5,
        nb_offset=r(B, n, K, 3),
        obs_kind=rng.integers(0, 2, (B, n, Ko)).astype(np.int8),
        obs_rel=r(B, n, Ko, 3),
        obs_radius=np.abs(r(B, n, Ko)),
        obs_valid=rng.random((B, n, Ko)) < 0.5,
        obs_distance=r(B, n, Ko),
        sensor_range=30.0,
        held_tau=r(B, n, 4),
        since_trigger=np.abs(r(B, n)),
    )


@pytest.mark.parametrize("scale", [1.0, 10.0, 1e4])  # 1e4: every bound clips, angles wrap many times
def test_the_kernel_writes_the_pure_functions_observation_on_hand_built_inputs(scale):
    from auv_marl.formation import FormationEnv

    layout = FormationEnv("cluttered").layout
    x = _inputs(layout, 4, 5, np.random.default_rng(int(scale)), scale)
    out = np.zeros((4, 5, layout.size), np.float32)
    _bits_equal(fill_observation(layout, x, out), build_observation(layout, x))
