"""Trigger rules: when an agent recomputes its command and broadcasts."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from .base import TriggerRule

__all__ = ["Periodic"]


class Periodic(TriggerRule):
    """Trigger every ``every`` control steps (``every=1``: time-triggered control)."""

    def __init__(self, every: int = 1):
        if int(every) != every or every < 1:
            raise ValueError(f"Periodic.every: must be a positive integer, got {every!r}")
        self.every = int(every)

    def reset(self) -> None:
        self._k = 0

    def should_trigger(self, f: Mapping[str, np.ndarray], dt: float) -> bool:
        trig = self._k % self.every == 0
        self._k += 1
        return trig
