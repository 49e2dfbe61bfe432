"""An episode's random streams (:class:`EpisodeStreams`), one per purpose, spawned from its seed.

The bottom of the env's layering (numpy only): the core (:mod:`auv_marl.core`) draws an episode's
disturbance, noise and channel from them, and a scenario distribution
(:mod:`auv_marl.distributions`) its draw, so neither imports the other for them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["EpisodeStreams"]


class EpisodeStreams(NamedTuple):
    """An episode's random streams, one per purpose, spawned from its seed
    (``np.random.SeedSequence(seed).spawn``), so that what one purpose draws never shifts
    another's draws: two methods on the same seed see the same disturbance, sensor noise and
    channel, however differently they trigger (each stream draws a fixed-shape block per step)."""

    disturbance: np.random.Generator
    """The external force (its sinusoids at reset, its noise every step) and the current."""
    noise: np.random.Generator
    """Sensor noise."""
    channel: np.random.Generator
    """Packet loss and delay jitter."""
    scenario: np.random.Generator
    """Scenario randomisation (a scenario distribution's draw for this episode)."""
    np_random: np.random.Generator
    """Left to wrappers and users (``env.np_random``); the simulation never draws from it."""
    imu: np.random.Generator
    """The ``imu`` packet option's accelerometer (its bias at reset, its noise every step); last,
    so the others are the streams they were before it (``SeedSequence.spawn``'s children are
    fixed by their index)."""

    @classmethod
    def spawn(cls, seed) -> EpisodeStreams:
        return cls(*(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(cls._fields))))
