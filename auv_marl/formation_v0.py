"""The PettingZoo module of the env contract before v3 (:data:`auv_marl.core.SEMANTICS_VERSION`):
deprecated, as PettingZoo deprecates an env's old version. Its functions raise
:class:`pettingzoo.utils.deprecated_module.DeprecatedEnv` naming :mod:`auv_marl.formation_v1`."""

from __future__ import annotations

from pettingzoo.utils.deprecated_module import DeprecatedEnv

__all__ = ["env", "parallel_env", "raw_env"]


def _deprecated(*args, **kwargs):
    raise DeprecatedEnv(
        "formation_v0 is deprecated: the env contract changed (v3: packets carry the reference "
        "acceleration, the rules read the declared sensors); use auv_marl.formation_v1"
    )


env = parallel_env = raw_env = _deprecated
