"""PettingZoo's module convention: ``from auv_marl import formation_v1``, then
``formation_v1.parallel_env(...)``, ``formation_v1.env(...)`` (AEC) or ``formation_v1.raw_env(...)``
(``metadata["name"]`` is ``auv_formation_v1``)."""

from __future__ import annotations

from . import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
