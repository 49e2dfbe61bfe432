"""Fixtures shared by test modules."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray for a test module (2 CPUs, no dashboard, listening on 127.0.0.1 only or
    refused by :func:`start_local_ray`), shut down after it; the modules that use it are in the
    ``ray`` xdist group, so one worker runs them in turn."""
    ray = pytest.importorskip("ray")
    from auv_marl.experiments.sweep import start_local_ray

    if not ray.is_initialized():
        start_local_ray(2)
    yield
    ray.shutdown()
