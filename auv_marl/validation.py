"""The checks that configuration dataclasses share: a value of the wrong type or out of range is
a ``ValueError`` naming the key, never numpy's or Python's own words later on.

Each check returns the value normalised (plain floats, ints, tuples), so a frozen dataclass can
store exactly what it checked (``object.__setattr__`` in ``__post_init__``).
"""

from __future__ import annotations

import json
import math
import operator
import re
import reprlib
from pathlib import Path

import numpy as np

__all__ = [
    "vector",
    "number",
    "integer",
    "boolean",
    "choice",
    "show",
    "MAX_ALLOCATION",
    "MAX_INT",
    "check_allocation",
    "json_loads",
    "json_load",
    "path_component",
    "NAME_CHARACTERS",
]

MAX_ALLOCATION = 1 << 30
"""Bytes a configuration may make the env allocate (1 GiB): a scenario whose estimated footprint
is larger (long channel delays x listening pairs, huge obstacle counts) is refused before any
allocation, naming the key that makes it so."""

MAX_INT = 2**53
"""The largest count or delay (in steps) a configuration may give: the largest integer a float
holds exactly. Counts enter float arithmetic (allocation estimates, times), where a larger one
would overflow deep inside; far larger than any allocation the limit lets through anyway."""


class _Short(reprlib.Repr):
    """A bounded ``repr`` for error messages: long strings and arrays are cut, deep nesting is
    shown as ``[...]`` (no RecursionError), and an integer too long for Python's int-to-str limit
    (4,300 digits) is described instead of printed."""

    def __init__(self):
        super().__init__()
        self.maxlevel, self.maxlist, self.maxtuple, self.maxdict = 4, 12, 12, 8
        self.maxstring, self.maxother, self.maxlong = 80, 80, 60

    def repr_int(self, x, level):
        if x.bit_length() > 1000:  # ~301 digits: never printed in full
            return f"<a {int(x.bit_length() * math.log10(2)) + 1}-digit integer>"
        return super().repr_int(x, level)

    def repr_bool(self, x, level):
        return repr(x)


_SHORT = _Short()


def show(value) -> str:
    """``value`` for an error message: its ``repr``, bounded in length and nesting depth (a
    5,000-deep list, a megabyte string or a 10**5000 integer each print as a short line)."""
    try:
        return _SHORT.repr(value)
    except Exception:  # a hostile __repr__: describe the type only
        return f"<{type(value).__name__}>"


def vector(
    name: str, value, size: int, low: float | None = None, *, strict: bool = False
) -> tuple[float, ...]:
    """``value`` as a tuple of ``size`` finite floats (each >= ``low``, or > if ``strict``), else
    ValueError naming ``name``. Strings and booleans are not numbers here."""
    try:
        if isinstance(value, (str, bytes)) or any(isinstance(v, (bool, np.bool_, str, bytes)) for v in value):
            raise TypeError
        arr = np.asarray(value, dtype=float)
    except OverflowError:  # an integer beyond the float range (10**400)
        raise ValueError(f"{name} must be {size} finite numbers, got {show(value)}") from None
    except (TypeError, ValueError, RecursionError):
        raise ValueError(f"{name} must be {size} numbers, got {show(value)}") from None
    if arr.shape != (size,):
        raise ValueError(f"{name} must have length {size}, got {show(value)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {show(value)}")
    if low is not None and ((arr <= low).any() if strict else (arr < low).any()):
        rel = ">" if strict else ">="
        raise ValueError(f"{name} must be {rel} {low:g} in every entry, got {show(value)}")
    return tuple(float(x) for x in arr)


def number(
    name: str,
    value,
    low: float | None = None,
    *,
    strict: bool = True,
    high: float | None = None,
    high_strict: bool = False,
    finite: bool = True,
) -> float:
    """``value`` as a float, > ``low`` (or >= if not ``strict``), <= ``high`` (or < if
    ``high_strict``), finite unless ``finite=False`` (never NaN), else ValueError naming ``name``."""
    try:
        if isinstance(value, (str, bytes, bool, np.bool_)):
            raise TypeError
        x = float(value)
    except OverflowError:  # an integer beyond the float range (10**400)
        raise ValueError(f"{name} must be a number within the float range, got {show(value)}") from None
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {show(value)}") from None
    bad = math.isnan(x) or (finite and not math.isfinite(x))
    bad |= low is not None and (x <= low if strict else x < low)
    bad |= high is not None and (x >= high if high_strict else x > high)
    if bad:
        parts = [] if low is None else [f"{'>' if strict else '>='} {low:g}"]
        parts += [] if high is None else [f"{'<' if high_strict else '<='} {high:g}"]
        kind = "a finite number" if finite else "a number"
        bounds = " " + " and ".join(parts) if parts else ""
        raise ValueError(f"{name} must be {kind}{bounds}, got {show(value)}")
    return x


def integer(name: str, value, low: int, high: int | None = None) -> int:
    """``value`` as an int in [``low``, ``high``] (booleans are not integers here), else ValueError."""
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {show(value)}") from None
    if n < low or (high is not None and n > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {rng}, got {show(value)}")
    return int(n)


def boolean(name: str, value) -> bool:
    """``value`` if it is a bool (a string such as "no" is not), else ValueError naming ``name``."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {type(value).__name__} {show(value)}")
    return bool(value)


def choice(name: str, value, options) -> str:
    """``value`` if it is one of ``options``, else ValueError naming ``name`` and the options."""
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name} must be one of {tuple(options)}, got {show(value)}")
    return value


def check_allocation(estimates: dict[str, float], limit: float | None = None) -> None:
    """Refuse a configuration whose estimated allocation (bytes per key that drives it) exceeds
    ``limit`` (default :data:`MAX_ALLOCATION`), naming the largest contributor."""
    limit = MAX_ALLOCATION if limit is None else limit
    total = sum(estimates.values())
    if total > limit:
        key = max(estimates, key=estimates.get)
        raise ValueError(
            f"{key}: the configuration would allocate about {total / 2**30:.3g} GiB, more than the "
            f"{limit / 2**30:g} GiB limit (auv_marl.validation.MAX_ALLOCATION); {key} accounts for "
            f"{estimates[key] / 2**30:.3g} GiB"
        )


def _no_constant(token: str):
    raise ValueError(f"{token} is not JSON (strict JSON has no NaN or Infinity)")


def json_loads(text: str | bytes, name: str = "JSON"):
    """Strict JSON: ``NaN``, ``Infinity`` and ``-Infinity`` tokens (which Python's ``json`` accepts
    and other parsers reject) are refused, as is anything unparsable; a ValueError naming
    ``name`` and the place."""
    try:
        return json.loads(text, parse_constant=_no_constant)
    except RecursionError:
        raise ValueError(f"{name}: nested too deeply") from None
    except ValueError as e:  # json.JSONDecodeError is one; so is _no_constant's
        raise ValueError(f"{name}: not strict JSON: {e}") from None


def json_load(path: str | Path):
    """:func:`json_loads` of a file; a missing file, a directory in its place or unreadable bytes
    are a ValueError naming the path."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror or e})") from None
    return json_loads(text, str(path))


#: the characters a name that becomes part of a file name may hold
NAME_CHARACTERS = "letters, digits and . _ - + @"
_NAME_RE = re.compile(r"[A-Za-z0-9_+@][A-Za-z0-9._+@-]{0,99}")


def path_component(name: str, value) -> str:
    """``value`` if it is a safe single path component (1-100 of :data:`NAME_CHARACTERS`, not
    starting with ``.`` or ``-``): a scenario or method name that output files are named after can
    then never leave the output directory (``..``, ``/``, an absolute path) or hide a file. Else a
    ValueError naming ``name`` and the allowed characters."""
    if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
        raise ValueError(
            f"{name} must be 1-100 characters of {NAME_CHARACTERS}, not starting with '.' or '-' "
            f"(it names output files), got {value!r}"
        )
    return value
