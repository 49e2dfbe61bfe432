"""An object graph's mutable state as arrays and plain JSON, and restored into a freshly built graph
of the same configuration: what the training checkpoint stores in place of a pickle.

:func:`capture` walks an object (e.g. a training run's normalised vector env with its episodes,
random streams and controllers) and returns ``(arrays, tree)``: every numpy array by its path
(``env.venv.venv.core.x``) and a JSON-able tree of the rest. :func:`restore` walks an object built
afresh by the same code (same configuration) beside that tree and writes the state into it. The
tree names no class or function to call: a restore only writes numbers into objects the running
code built, so a planted checkpoint can change numbers but never run code.

==========================  ===================================================================
What the walk meets          Captured as, and restored how
==========================  ===================================================================
``None``, bools, numbers,    Plain JSON values (numpy scalars keep their dtype, non-finite floats
strings; lists, tuples and   and tuples are tagged), set as saved: they may change kind (``None``
dicts of only those          or a list, an int or a float) between two states.
numpy array                  ``arrays[path]``; restored in place (``a[...] = saved``), so every
                             view of it and every other path to it see the restored values. Its
                             shape and dtype must be the fresh array's. A read-only array is
                             compared instead.
``np.random.Generator``      Its bit generator's ``state`` dict (and its seed sequence's entropy,
                             spawn key and children spawned), set on the fresh generator.
immutable configuration      A frozen dataclass holding no writeable array (a scenario, a
                             vehicle, an observation layout, a channel configuration), or a
                             dtype: a digest of its fields, compared, never restored.
objects                      Their type's name and attributes (``__dict__``, ``__slots__``), each
                             walked; the fresh object must be of the same type with the same
                             attributes. Lists, tuples (named tuples too) and dicts that hold
                             arrays or objects are walked item by item (same length, same keys).
the same object twice        An alias of its first path: restored shared as it was saved.
==========================  ===================================================================

Anything else (a function, a file, a lock, an object array) is a :class:`StateError` at capture,
naming its path: new kinds of state fail loudly, never silently drop out of a checkpoint. Any
difference between the saved structure and the fresh one is a :class:`StateError` naming the
first path that differs (``the checkpoint's env.venv.venv.core.x is (3,) float64 but this run builds
(5,) float64``).

Classes take part through three optional names, looked up on the object (nothing here imports
them):

- ``_state_skip``: attribute names that are neither captured nor checked (caches, views derived
  from other state), rebuilt by ``_state_restored``;
- ``_state_extra()`` -> plain data captured with the object, handed to ``_state_prepare(extra)``
  before the object's attributes are restored (the batched core re-applies its episodes' drawn
  scenarios there, :meth:`~auv_marl.core.FormationCore.set_episode`, so that everything derived
  from them is rebuilt by its own code);
- ``_state_restored()``: called after the object's attributes are restored.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
from collections.abc import Collection

import numpy as np

__all__ = ["capture", "restore", "StateError", "FORMAT"]

FORMAT = 1
"""Version of the tree's layout (:func:`capture` writes it, :func:`restore` requires it)."""

_SCALARS = (type(None), bool, int, float, str)
_NP_SCALARS = {"|b1", "<i8", "<i4", "<i2", "|i1", "<u8", "<u4", "<u2", "|u1", "<f8", "<f4", "<f2"}
"""The numpy scalar types a plain value may hold (kept as such)."""
_CODE = (
    types.FunctionType,
    types.BuiltinFunctionType,
    types.MethodType,
    types.ModuleType,
    type,
    property,
    staticmethod,
    classmethod,
)


class StateError(ValueError):
    """A state that cannot be captured, or a saved state that does not fit the object restored
    into (another configuration or version, or a damaged tree); the message names the path."""


# ---------------------------------------------------------------------------- plain values
def _is_plain(v, depth: int = 0) -> bool:
    """Whether ``v`` is a JSON-able value: scalars (numpy's too) and exact lists, tuples and dicts
    of them (dict keys scalars)."""
    if depth > 50:
        return False
    t = type(v)
    if t in _SCALARS or (isinstance(v, np.generic) and v.dtype.str in _NP_SCALARS):
        return True
    if t in (list, tuple):
        return all(_is_plain(x, depth + 1) for x in v)
    if t is dict:
        return all(
            (type(k) in _SCALARS or isinstance(k, np.generic)) and _is_plain(x, depth + 1)
            for k, x in v.items()
        )
    return False


def _encode(v):
    """A plain value as JSON (:func:`_is_plain`): tuples, dicts, numpy scalars and non-finite
    floats tagged, so that :func:`_decode` gives back an equal value of the same types."""
    t = type(v)
    if t is float:
        return v if math.isfinite(v) else {"$float": repr(v)}
    if t in _SCALARS:
        return v
    if isinstance(v, np.generic):
        return {"$np": v.dtype.str, "v": _encode(v.item())}
    if t is list:
        return [_encode(x) for x in v]
    if t is tuple:
        return {"$tuple": [_encode(x) for x in v]}
    if t is dict:
        return {"$dict": [[_encode(k), _encode(x)] for k, x in v.items()]}
    raise TypeError(f"not a plain value: {t.__name__}")  # pragma: no cover - _is_plain comes first


def _decode(v, path: str):
    if v is None or type(v) in (bool, int, float, str):
        return v
    if type(v) is list:
        return [_decode(x, path) for x in v]
    if type(v) is dict and len(v) in (1, 2):
        if set(v) == {"$float"} and v["$float"] in ("nan", "inf", "-inf"):
            return float(v["$float"])
        if set(v) == {"$tuple"} and type(v["$tuple"]) is list:
            return tuple(_decode(x, path) for x in v["$tuple"])
        if set(v) == {"$dict"} and type(v["$dict"]) is list:
            out = {}
            for pair in v["$dict"]:
                if type(pair) is not list or len(pair) != 2:
                    break
                key = _decode(pair[0], path)
                if type(key) in (list, dict):
                    break
                out[key] = _decode(pair[1], path)
            else:
                return out
        if set(v) == {"$np", "v"} and v["$np"] in _NP_SCALARS:
            x = _decode(v["v"], path)
            if type(x) in (bool, int, float):
                return np.dtype(v["$np"]).type(x)
    raise StateError(f"the checkpoint's {path}: a value this version does not read: {str(v)[:80]}")


# ---------------------------------------------------------------------------- configuration
def _is_config(o) -> bool:
    """Immutable configuration: a dtype, or a frozen dataclass none of whose fields is a writeable
    array (its state is its identity: compared, never written)."""
    if isinstance(o, np.dtype):
        return True
    if not (dataclasses.is_dataclass(o) and not isinstance(o, type)):
        return False
    if not type(o).__dataclass_params__.frozen:
        return False
    return not any(
        isinstance(getattr(o, f.name, None), np.ndarray) and getattr(o, f.name).flags.writeable
        for f in dataclasses.fields(o)
    )


def _canon(o, path: str, depth: int = 0):
    """A JSON-able canonical form of a configuration value (equal values, equal forms: numpy
    scalars as Python numbers, arrays by dtype, shape and bytes)."""
    if depth > 60:
        raise StateError(f"cannot capture {path}: configuration nested too deeply")
    if o is None or isinstance(o, str):
        return o
    if isinstance(o, (bool, np.bool_)):
        return ["b", bool(o)]
    if isinstance(o, (int, np.integer)):
        return ["i", int(o)]
    if isinstance(o, (float, np.floating)):
        return ["f", repr(float(o))]
    if isinstance(o, np.dtype):
        return ["dtype", o.str]
    if isinstance(o, np.ndarray):
        if o.dtype.hasobject:
            raise StateError(f"cannot capture {path}: an array of Python objects")
        digest = hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest()
        return ["ndarray", o.dtype.str, list(o.shape), digest]
    if isinstance(o, (tuple, list)):
        return ["seq", [_canon(x, f"{path}[{i}]", depth + 1) for i, x in enumerate(o)]]
    if isinstance(o, (dict, types.MappingProxyType)):
        items = [[_canon(k, path, depth + 1), _canon(x, f"{path}[{k!r}]", depth + 1)] for k, x in o.items()]
        return ["map", sorted(items, key=json.dumps)]
    if isinstance(o, (frozenset, set)):
        return ["set", sorted((_canon(x, path, depth + 1) for x in o), key=json.dumps)]
    if isinstance(o, type):
        return ["type", _type_name(o)]
    if dataclasses.is_dataclass(o):
        fields = {
            f.name: _canon(getattr(o, f.name), f"{path}.{f.name}", depth + 1) for f in dataclasses.fields(o)
        }
        return ["dataclass", _type_name(type(o)), fields]
    import enum

    if isinstance(o, enum.Enum):
        return ["enum", _type_name(type(o)), _canon(o.value, path, depth + 1)]
    raise StateError(f"cannot capture {path}: configuration holds a {_type_name(type(o))}")


def _digest(o, path: str) -> str:
    text = json.dumps(_canon(o, path), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _type_name(t: type) -> str:
    return f"{t.__module__}.{t.__qualname__}"


def _shape(a) -> str:
    return f"{tuple(a.shape)} {a.dtype}"


# ---------------------------------------------------------------------------- attributes
def _attributes(o, skip: Collection[str]) -> dict:
    """``o``'s instance attributes (its ``__dict__``, then its ``__slots__``), but the skipped."""
    skip = set(skip) | set(getattr(type(o), "_state_skip", ()))
    out = {k: v for k, v in getattr(o, "__dict__", {}).items() if k not in skip}
    for cls in type(o).__mro__:
        slots = cls.__dict__.get("__slots__", ())
        for name in (slots,) if isinstance(slots, str) else slots:
            if name in ("__dict__", "__weakref__") or name in skip or name in out:
                continue
            try:
                out[name] = object.__getattribute__(o, name)
            except AttributeError:  # an empty slot
                continue
    return out


def _is_object(o) -> bool:
    return hasattr(o, "__dict__") or any("__slots__" in c.__dict__ for c in type(o).__mro__[:-1])


# ---------------------------------------------------------------------------- capture
class _Capture:
    def __init__(self, skip: Collection[str]):
        self.skip = skip
        self.arrays: dict[str, np.ndarray] = {}
        self.seen: dict[int, str] = {}
        self.keep: list = []  # the objects seen, alive until the walk ends (their ids stay theirs)

    def node(self, o, path: str) -> dict:
        if type(o) in (list, dict) and id(o) in self.seen:
            return {"k": "alias", "to": self.seen[id(o)]}
        if _is_plain(o):
            if type(o) in (list, dict):  # mutable: another path may share it
                self.seen[id(o)] = path
                self.keep.append(o)
            return {"k": "value", "v": _encode(o)}
        if _is_config(o):
            return {"k": "config", "type": _type_name(type(o)), "digest": _digest(o, path)}
        if id(o) in self.seen:
            return {"k": "alias", "to": self.seen[id(o)]}
        self.seen[id(o)] = path
        self.keep.append(o)
        if isinstance(o, np.ndarray):
            if o.dtype.kind not in "biufc" or o.dtype.fields is not None:
                raise StateError(f"cannot capture {path}: an array of dtype {o.dtype} (numbers only)")
            self.arrays[path] = np.array(o, copy=True)
            return {
                "k": "array",
                "shape": list(o.shape),
                "dtype": o.dtype.str,
                "writeable": o.flags.writeable,
            }
        if isinstance(o, np.random.Generator):
            return self.generator(o, path)
        t = type(o)
        if t is list or t is tuple or isinstance(o, tuple):
            items = [self.node(x, f"{path}[{i}]") for i, x in enumerate(o)]
            kind = "list" if t is list else "tuple"
            out = {"k": kind, "items": items}
            if kind == "tuple":
                out["type"] = _type_name(t)
            return out
        if t is dict:
            if not all(type(k) is str for k in o):
                raise StateError(f"cannot capture {path}: a dict with keys other than strings")
            return {"k": "dict", "items": {k: self.node(v, f"{path}[{k!r}]") for k, v in o.items()}}
        if isinstance(o, _CODE) or callable(o) and not _is_object(o):
            raise StateError(f"cannot capture {path}: a {_type_name(t)} (code, not state)")
        if isinstance(o, (np.random.RandomState, np.random.BitGenerator, np.random.SeedSequence)):
            raise StateError(f"cannot capture {path}: a {_type_name(t)} outside a Generator")
        if not _is_object(o) or isinstance(o, (set, frozenset, bytes, bytearray, memoryview)):
            raise StateError(f"cannot capture {path}: a {_type_name(t)}")
        out = {"k": "object", "type": _type_name(t)}
        extra = getattr(o, "_state_extra", None)
        if extra is not None:
            data = extra()
            if not _is_plain(data):
                raise StateError(f"cannot capture {path}: its _state_extra() is not plain data")
            out["extra"] = _encode(data)
        out["attrs"] = {k: self.node(v, f"{path}.{k}") for k, v in _attributes(o, self.skip).items()}
        return out

    def generator(self, g: np.random.Generator, path: str) -> dict:
        bg = g.bit_generator
        state = bg.state
        if not _is_plain(state):  # MT19937's key array, say: not a bit generator auv-marl uses
            raise StateError(
                f"cannot capture {path}: a {type(bg).__name__} generator (its state is not plain)"
            )
        ss = getattr(bg, "seed_seq", None)
        seq = None
        if isinstance(ss, np.random.SeedSequence) and _is_plain(ss.entropy):
            seq = {
                "entropy": _encode(ss.entropy),
                "spawn_key": list(ss.spawn_key),
                "pool_size": int(ss.pool_size),
                "n_children_spawned": int(ss.n_children_spawned),
            }
        return {
            "k": "generator",
            "bit_generator": type(bg).__name__,
            "state": _encode(state),
            "seed_seq": seq,
        }


def capture(obj, skip: Collection[str] = (), root: str = "env") -> tuple[dict[str, np.ndarray], dict]:
    """``(arrays, tree)``: every array of ``obj``'s graph (copies) by its path from ``root``, and the
    JSON-able rest (see the module docstring). ``skip``: attribute names ignored on every object
    (e.g. a class's member table). A :class:`StateError` names what cannot be captured."""
    c = _Capture(skip)
    try:
        node = c.node(obj, root)
    except RecursionError:
        raise StateError(f"cannot capture {root}: nested too deeply") from None
    if node["k"] != "object":
        raise StateError(f"cannot capture {root}: the root must be an object, got a {type(obj).__name__}")
    return c.arrays, {"format": FORMAT, "root": root, "node": node}


# ---------------------------------------------------------------------------- restore
_MUTABLE = ("array", "generator", "list", "tuple", "dict", "object")


class _Restore:
    def __init__(self, arrays, skip: Collection[str], buffers: Collection[str] = ()):
        self.arrays = arrays
        self.skip = skip
        self.buffers = set(buffers)
        self.done: dict[str, object] = {}  # path -> the object now holding that path's state
        self.fresh_seen: dict[int, str] = {}
        self.keep: list = []
        self.used: set[str] = set()

    @staticmethod
    def differs(path: str, saved: str, fresh: str) -> StateError:
        return StateError(
            f"the checkpoint's {path} is {saved} but this run builds {fresh}: written by another "
            "configuration or version"
        )

    def node(self, fresh, node, path: str):
        """The object that holds ``path``'s restored state: ``fresh`` restored in place, or a new
        one for the caller to bind there."""
        if type(node) is not dict or "k" not in node:
            raise StateError(f"the checkpoint's {path}: damaged state tree")
        k = node["k"]
        if k == "value":
            value = _decode(node.get("v"), path)
            if type(value) in (list, dict):
                self.done[path] = value
            return value
        if k == "alias":
            to = node.get("to")
            if to not in self.done:
                raise StateError(f"the checkpoint's {path}: an alias of {to!r}, which it does not hold")
            return self.done[to]
        if k == "config":
            if not _is_config(fresh) or _type_name(type(fresh)) != node.get("type"):
                raise self.differs(path, str(node.get("type")), _type_name(type(fresh)))
            if _digest(fresh, path) != node.get("digest"):
                raise StateError(
                    f"the checkpoint's {path} (a {type(fresh).__name__}) is not this run's: written by "
                    "another configuration or version"
                )
            return fresh
        if k not in _MUTABLE:
            raise StateError(f"the checkpoint's {path}: a state of kind {k!r} this version does not read")
        shared = id(fresh) in self.fresh_seen and not _is_plain(fresh)
        if not shared and not _is_plain(fresh):
            self.fresh_seen[id(fresh)] = path
            self.keep.append(fresh)
        out = getattr(self, f"_{k}")(fresh, node, path, shared)
        self.done[path] = out
        return out

    def _array(self, fresh, node, path, shared):
        saved = self.arrays.get(path)
        if not isinstance(saved, np.ndarray):
            raise StateError(f"the checkpoint's {path}: its array is missing")
        self.used.add(path)
        if list(saved.shape) != node.get("shape") or saved.dtype.str != node.get("dtype"):
            raise StateError(f"the checkpoint's {path}: its array is not the one its tree describes")
        if saved.dtype.hasobject:  # pragma: no cover - np.load(allow_pickle=False) refuses them
            raise StateError(f"the checkpoint's {path}: an object array")
        if _is_plain(fresh):  # None here (a buffer not yet allocated): the saved array, a copy
            return np.array(saved, copy=True)
        if not isinstance(fresh, np.ndarray):
            raise self.differs(path, f"an array {_shape(saved)}", _type_name(type(fresh)))
        if fresh.shape != saved.shape or fresh.dtype != saved.dtype:
            if path in self.buffers:  # allocated as the code runs: its shape is state
                return np.array(saved, copy=True)
            raise self.differs(path, _shape(saved), _shape(fresh))
        if shared or not fresh.flags.writeable:
            if not fresh.flags.writeable and not node.get("writeable", True):
                if not np.array_equal(fresh, saved, equal_nan=fresh.dtype.kind in "fc"):
                    raise StateError(
                        f"the checkpoint's {path} (read-only) is not this run's: written by another "
                        "configuration or version"
                    )
                return fresh
            return np.array(saved, copy=True)
        fresh[...] = saved
        return fresh

    def _generator(self, fresh, node, path, shared):
        if not isinstance(fresh, np.random.Generator):
            raise self.differs(path, "a random Generator", _type_name(type(fresh)))
        bg = fresh.bit_generator
        if type(bg).__name__ != node.get("bit_generator"):
            raise self.differs(path, f"a {node.get('bit_generator')} generator", f"a {type(bg).__name__} one")
        seq = node.get("seed_seq")
        now = getattr(bg, "seed_seq", None)
        if seq is not None and isinstance(now, np.random.SeedSequence):
            try:
                want = (
                    _decode(seq["entropy"], path),
                    tuple(seq["spawn_key"]),
                    int(seq["pool_size"]),
                    int(seq["n_children_spawned"]),
                )
            except (KeyError, TypeError, ValueError):
                raise StateError(f"the checkpoint's {path}: a damaged seed sequence") from None
            have = (now.entropy, tuple(now.spawn_key), now.pool_size, now.n_children_spawned)
            if shared or want != have:  # another seed sequence: a generator of its own
                try:
                    ss = np.random.SeedSequence(
                        want[0], spawn_key=want[1], pool_size=want[2], n_children_spawned=want[3]
                    )
                except (TypeError, ValueError) as e:
                    raise StateError(f"the checkpoint's {path}: a damaged seed sequence ({e})") from None
                fresh = np.random.Generator(type(bg)(ss))
                bg = fresh.bit_generator
        elif shared:
            fresh = np.random.Generator(type(bg)())
            bg = fresh.bit_generator
        state = _decode(node.get("state"), path)
        try:
            bg.state = state
        except (TypeError, ValueError, KeyError, OverflowError) as e:
            raise StateError(f"the checkpoint's {path}: not a {type(bg).__name__} state ({e})") from None
        return fresh

    def _items(self, fresh, node, path, kind: str):
        items = node.get("items")
        if type(items) is not list:
            raise StateError(f"the checkpoint's {path}: damaged state tree")
        if len(items) != len(fresh):
            raise self.differs(path, f"a {kind} of {len(items)}", f"one of {len(fresh)}")
        return [self.node(x, n, f"{path}[{i}]") for i, (x, n) in enumerate(zip(fresh, items))]

    def _list(self, fresh, node, path, shared):
        if type(fresh) is not list:
            raise self.differs(path, "a list", _type_name(type(fresh)))
        if shared:
            raise self.differs(path, "a list of its own", f"one shared with {self.fresh_seen[id(fresh)]}")
        for i, (old, new) in enumerate(zip(list(fresh), self._items(fresh, node, path, "list"))):
            if new is not old:
                fresh[i] = new
        return fresh

    def _tuple(self, fresh, node, path, shared):
        if not isinstance(fresh, tuple) or _type_name(type(fresh)) != node.get("type"):
            raise self.differs(path, f"{node.get('type')}", _type_name(type(fresh)))
        new = self._items(fresh, node, path, "tuple")
        if all(a is b for a, b in zip(fresh, new)):
            return fresh
        return type(fresh)._make(new) if hasattr(type(fresh), "_make") else type(fresh)(new)

    def _dict(self, fresh, node, path, shared):
        items = node.get("items")
        if type(fresh) is not dict:
            raise self.differs(path, "a dict", _type_name(type(fresh)))
        if shared:
            raise self.differs(path, "a dict of its own", f"one shared with {self.fresh_seen[id(fresh)]}")
        if type(items) is not dict:
            raise StateError(f"the checkpoint's {path}: damaged state tree")
        if set(items) != set(fresh):
            raise _members(path, "keys", set(items), set(fresh))
        for key, n in items.items():
            old = fresh[key]
            new = self.node(old, n, f"{path}[{key!r}]")
            if new is not old:
                fresh[key] = new
        return fresh

    def _object(self, fresh, node, path, shared):
        want = node.get("type")
        if _type_name(type(fresh)) != want:
            raise self.differs(path, want, _type_name(type(fresh)))
        if shared:
            raise self.differs(path, "an object of its own", f"one shared with {self.fresh_seen[id(fresh)]}")
        attrs = node.get("attrs")
        if type(attrs) is not dict:
            raise StateError(f"the checkpoint's {path}: damaged state tree")
        if ("extra" in node) != hasattr(fresh, "_state_extra"):
            saved, now = ("with", "without") if "extra" in node else ("without", "with")
            raise self.differs(path, f"{want} {saved} extra state", f"one {now}")
        if "extra" in node:
            prepare = fresh._state_prepare
            try:
                prepare(_decode(node["extra"], path))
            except StateError:
                raise
            except Exception as e:  # its own validation: a damaged or foreign checkpoint
                raise StateError(
                    f"the checkpoint's {path} does not fit this run's ({type(e).__name__}: {e}): written by "
                    "another configuration or version"
                ) from None
        current = _attributes(fresh, self.skip)
        if set(attrs) != set(current):
            raise _members(path, "attributes", set(attrs), set(current))
        for name, n in attrs.items():
            old = current[name]
            new = self.node(old, n, f"{path}.{name}")
            if new is not old:
                object.__setattr__(fresh, name, new)
        restored = getattr(fresh, "_state_restored", None)
        if restored is not None:
            restored()
        return fresh


def _members(path: str, what: str, saved: set, fresh: set) -> StateError:
    only_saved, only_fresh = sorted(saved - fresh), sorted(fresh - saved)
    parts = []
    if only_saved:
        parts.append(f"{what} {', '.join(map(str, only_saved))} that this run's lacks")
    if only_fresh:
        parts.append(f"no {', '.join(map(str, only_fresh))}, which this run's has")
    return StateError(
        f"the checkpoint's {path} has {' and '.join(parts)}: written by another configuration or version"
    )


def restore(
    obj,
    arrays: dict[str, np.ndarray],
    tree: dict,
    skip: Collection[str] = (),
    buffers: Collection[str] = (),
) -> None:
    """Write the state :func:`capture` returned (``arrays``, ``tree``) into ``obj``, an object built
    afresh by the same code and configuration (module docstring), in place. ``skip`` as for
    :func:`capture`; ``buffers``: the paths of arrays that the code allocates as it runs, whose
    shape and dtype are state rather than configuration (e.g. an empty array until a first step):
    bound as saved where they differ. A :class:`StateError` names the first path where the saved
    state does not fit ``obj`` (some of its state may then be restored: discard it)."""
    if type(tree) is not dict or tree.get("format") != FORMAT or type(tree.get("root")) is not str:
        raise StateError(f"not a state tree of format {FORMAT}")
    root = tree["root"]
    r = _Restore(arrays, skip, buffers)
    node = tree.get("node")
    if type(node) is not dict or node.get("k") != "object":
        raise StateError(f"the checkpoint's {root}: damaged state tree")
    try:
        r.node(obj, node, root)
    except RecursionError:
        raise StateError(f"the checkpoint's {root}: nested too deeply") from None
    unused = sorted(set(arrays) - r.used)
    if unused:
        raise StateError(
            f"the checkpoint holds the array {unused[0]}, which this run's state has no place for"
        )
