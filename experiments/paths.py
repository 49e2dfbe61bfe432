"""Where the experiments write: every path built from user text stays inside its output directory,
and nothing is written into an installed copy of the package.

- :func:`confined`: ``base / name`` resolved and checked to lie inside ``base`` (after following
  symlinks), ``name`` a safe single path component (:func:`auv_marl.validation.path_component`);
  anything else is a :class:`PathError` naming the path and the rule.
- :func:`refuse_installed`: a target inside ``site-packages`` (or any installed-packages folder of
  this interpreter) is refused, naming where the write would have gone: tuning and training write
  to their output directory, and shipping their results into the package's ``policies/tuned`` or
  ``policies/trained`` is a developer's step in a source checkout.
"""

from __future__ import annotations

import site
import sysconfig
from pathlib import Path

from auv_marl.validation import path_component

from .errors import PathError

__all__ = ["PathError", "confined", "installed_roots", "refuse_installed"]


def confined(base: str | Path, name: str, what: str = "file name") -> Path:
    """``base / name`` after checking that ``name`` is one safe path component and that the
    resolved path lies inside the resolved ``base``."""
    try:
        path_component(what, name)
    except ValueError as e:
        raise PathError(str(e)) from None
    root = Path(base).resolve()
    target = (root / name).resolve()
    if target.parent != root:  # a symlink named `name` pointing elsewhere
        raise PathError(f"{what} {name!r}: {root / name} resolves to {target}, outside {root}")
    return root / name


def installed_roots() -> list[Path]:
    """The folders this interpreter installs packages into (site-packages, dist-packages, the
    user site), resolved."""
    roots = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    roots.update(getattr(site, "getsitepackages", list)())
    user = getattr(site, "getusersitepackages", lambda: None)()
    if user:
        roots.add(user)
    return sorted({Path(r).resolve() for r in roots})


def refuse_installed(target: str | Path, what: str) -> Path:
    """``target`` (resolved) unless it lies inside an installed-packages folder: then a
    :class:`PathError` naming where ``what`` would have been written and what to do instead."""
    t = Path(target).resolve()
    for root in installed_roots():
        if t == root or root in t.parents:
            raise PathError(
                f"{what} would be written to {t}, inside the installed package ({root}); shipping "
                "into the package is a developer's step in a source checkout (pip install -e .), "
                "never into site-packages"
            )
    return t
