"""Compiled kernels: ``numba.njit(cache=True)`` with the cache kept out of the package directory.

numba writes its on-disk cache (``*.nbi``, ``*.nbc``) beside the source file by default, i.e. into
``site-packages/auv_marl/__pycache__`` for an installed wheel. ``pip uninstall`` does not know those
files and leaves the directory behind, and a later ``pip install -e .`` then imports ``auv_marl`` as
an empty namespace package. :func:`kernel` points numba's user-provided cache locator at a per-user
cache directory instead, for our kernels only (the setting is restored at once, so a program that
uses numba itself keeps its own configuration):

1. ``NUMBA_CACHE_DIR`` when the user has set it (numba's own setting, honoured as it is);
2. else ``$AUV_MARL_CACHE_DIR/numba``;
3. else ``$XDG_CACHE_HOME/auv_marl/numba``, or ``~/.cache/auv_marl/numba``.

numba names each cache file by the source file's full path, so two installs never share entries.

:func:`jitable` marks a plain Python function callable from the kernels too (numba's
``register_jitable``): it stays an ordinary function when called from Python. numba's cache does
not follow a kernel's calls into other files, so a jitable helper a cached kernel calls lives in the
kernel's own source file (a change to it then invalidates the kernel's cache entries).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["kernel", "jitable", "cache_dir"]


def cache_dir() -> Path:
    """The directory our kernels' numba cache goes to (see the module docstring)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    if os.environ.get("AUV_MARL_CACHE_DIR"):
        return Path(os.environ["AUV_MARL_CACHE_DIR"]) / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "auv_marl" / "numba"


def kernel(func):
    """``numba.njit(cache=True)(func)`` with the cache in :func:`cache_dir`; ``func`` itself when
    numba is missing (it is a declared dependency: the fallback only keeps imports working)."""
    try:
        import numba
    except ImportError:  # pragma: no cover
        return func
    saved = numba.config.CACHE_DIR
    # numba's UserProvidedCacheLocator reads config.CACHE_DIR when the dispatcher is made, so the
    # setting only needs to hold for the decoration itself.
    numba.config.CACHE_DIR = str(cache_dir())
    try:
        return numba.njit(cache=True)(func)
    finally:
        numba.config.CACHE_DIR = saved


def jitable(func):
    """``func``, made callable from :func:`kernel` code as well (``numba.extending.register_jitable``:
    numba compiles it into each kernel that calls it); called from Python it is ``func`` itself."""
    try:
        from numba.extending import register_jitable
    except ImportError:  # pragma: no cover
        return func
    return register_jitable(func)
