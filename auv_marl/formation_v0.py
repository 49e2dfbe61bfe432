"""PettingZoo's module convention: ``from auv_marl import formation_v0``, then
``formation_v0.parallel_env(...)``, ``formation_v0.env(...)`` (AEC) or ``formation_v0.raw_env(...)``
(``metadata["name"]`` is ``auv_formation_v0``)."""

from __future__ import annotations

from . import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
