"""The checks that configuration dataclasses share: a value of the wrong type or out of range is
a ``ValueError`` naming the key, never numpy's or Python's own words later on.

Each check returns the value normalised (plain floats, ints, tuples), so a frozen dataclass can
store exactly what it checked (``object.__setattr__`` in ``__post_init__``).
"""

from __future__ import annotations

import math
import operator

import numpy as np

__all__ = ["vector", "number", "integer"]


def vector(name: str, value, size: int) -> tuple[float, ...]:
    """``value`` as a tuple of ``size`` finite floats, else ValueError naming ``name``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if arr.shape != (size,):
        raise ValueError(f"{name} must have length {size}, got {value!r}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    return tuple(float(x) for x in arr)


def number(name: str, value, low: float | None = None, *, strict: bool = True) -> float:
    """``value`` as a finite float, > ``low`` (or >= if not ``strict``), else ValueError."""
    try:
        if isinstance(value, (str, bytes, bool)):
            raise TypeError
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x) or (low is not None and (x <= low if strict else x < low)):
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return x


def integer(name: str, value, low: int) -> int:
    """``value`` as an int >= ``low`` (booleans are not integers here), else ValueError."""
    try:
        if isinstance(value, bool):
            raise TypeError
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if n < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    return n
