"""Every method parameter's key, type and range, and the check that every way in (the CLI's ``-p``,
``make_team``/``build``, a tuned file, a sweep's job) goes through.

A method's keys are read off the classes it builds (``pd.`` the PD controller's keywords
(:class:`~auv_marl.policies.pd.PDBatch`), ``bs.``
:class:`~auv_marl.policies.backstepping.BacksteppingGains`' fields, ``apf.``
:class:`~auv_marl.policies.avoidance.APF`'s, ``nn.``
:class:`~auv_marl.policies.rbfnn.RBFConfig`'s, ``mpc.``
:class:`~auv_marl.policies.mpc.MPCConfig`'s, ``etm.`` its trigger rule's keywords, and
``trig.every`` for every scripted method), so a key exists exactly when the class takes it; each
key's type and range are declared once in :data:`RANGES` (a test holds the two the same). A value
of the wrong type, out of its range or not finite, an unknown key (with "did you mean" for a near
miss) or a key the method does not take is a ValueError naming the method, the key and what is
allowed, before anything is built.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
from dataclasses import dataclass
from typing import Any

from auv_marl.validation import boolean, choice, integer, number

from .specs import SPECS

__all__ = ["Range", "RANGES", "method_keys", "check_params"]


@dataclass(frozen=True)
class Range:
    """A parameter's type and range: ``kind`` "float" (finite, ``low`` < x, or <= with
    ``closed``, x <= ``high``), "int" (``low`` <= n <= ``high``), "bool", or "choice" (one of
    ``choices``)."""

    kind: str
    low: float | None = None
    high: float | None = None
    closed: bool = True
    """Whether ``low`` itself is allowed (floats)."""
    choices: tuple[str, ...] = ()

    def check(self, name: str, value):
        if self.kind == "float":
            return number(name, value, self.low, strict=not self.closed, high=self.high)
        if self.kind == "int":
            return integer(name, value, int(self.low), None if self.high is None else int(self.high))
        if self.kind == "bool":
            return boolean(name, value)
        return choice(name, value, self.choices)

    def describe(self) -> str:
        if self.kind == "float":
            lo = "" if self.low is None else f"{'>=' if self.closed else '>'} {self.low:g}"
            hi = "" if self.high is None else f"<= {self.high:g}"
            return (
                "a finite number"
                + (f" {lo}" if lo else "")
                + (f" and {hi}" if lo and hi else f" {hi}" if hi else "")
            )
        if self.kind == "int":
            return f"an integer in [{int(self.low)}, {int(self.high)}]"
        if self.kind == "bool":
            return "true or false"
        return f"one of {', '.join(self.choices)}"


_POS = Range("float", 0.0, closed=False)  # > 0
_NONNEG = Range("float", 0.0)  # >= 0
_RATE = Range("float", 0.0, 1000.0, closed=False)  # a natural frequency or rate, rad/s or 1/s
_TIME = Range("float", 0.0, 3600.0)  # an interval, s

RANGES: dict[str, Range] = {
    # the PD reference controller
    "pd.wn": _RATE,
    "pd.zeta": Range("float", 0.0, 100.0, closed=False),
    "pd.heading_wn": _RATE,
    "pd.heading_observer_wn": Range("float", 0.0, 1000.0),
    # the backstepping laws (and the MPC's fallback)
    "bs.k1": _RATE,
    "bs.k2": _RATE,
    "bs.alpha1": _NONNEG,
    "bs.beta1": _NONNEG,
    "bs.p": Range("float", 0.0, 1.0, closed=False),
    "bs.q": Range("float", 1.0, 10.0, closed=False),
    "bs.alpha2": _NONNEG,
    "bs.beta2": _NONNEG,
    "bs.filter": Range("choice", choices=("second_order", "first_order")),
    "bs.filter_wn": _RATE,
    "bs.filter_zeta": Range("float", 0.0, 100.0, closed=False),
    "bs.deadzone": _NONNEG,
    "bs.consensus": Range("float", 0.0, 1.0),
    "bs.heading_wn": _RATE,
    "bs.heading_observer_wn": Range("float", 0.0, 1000.0),
    # the artificial potential field and safety filter
    "apf.gain": _NONNEG,
    "apf.influence": Range("float", 0.0, 1000.0, closed=False),
    "apf.v_max": Range("float", 0.0, 100.0, closed=False),
    "apf.vehicle_radius": Range("float", 0.0, 100.0),
    "apf.neighbours": Range("bool"),
    "apf.barrier_rate": Range("float", 0.0, 1000.0),
    "apf.barrier_margin": Range("float", 0.0, 100.0),
    # the RBFNN estimator
    "nn.centres_per_axis": Range("int", 1, 9),
    "nn.span": _POS,
    "nn.width": _POS,
    "nn.gain": _POS,
    "nn.leakage": _NONNEG,
    "nn.observer_gain": _RATE,
    "nn.w_max": _POS,
    # the MPC
    "mpc.horizon": Range("int", 2, 200),
    "mpc.step": Range("float", 0.0, 10.0, closed=False),
    "mpc.q_pos": _NONNEG,
    "mpc.q_vel": _NONNEG,
    "mpc.r_acc": _POS,
    "mpc.n_obstacles": Range("int", 0, 16),
    "mpc.n_neighbours": Range("int", 0, 16),
    "mpc.obstacle_margin": Range("float", 0.0, 100.0),
    "mpc.separation_margin": Range("float", 0.0, 100.0),
    "mpc.slack_penalty": Range("float", None, 1e9),
    "mpc.force_fraction": Range("float", 0.0, 1.0, closed=False),
    "mpc.filter_wn": Range("float", 0.0, 1000.0),
    "mpc.qp_solver": Range("choice", choices=("daqp", "clarabel")),
    "mpc.use_estimator": Range("bool"),
    "mpc.heading_wn": _RATE,
    "mpc.heading_observer_wn": Range("float", 0.0, 1000.0),
    # the trigger rules
    "etm.sigma": _NONNEG,
    "etm.eps": _NONNEG,
    "etm.lam": _POS,
    "etm.theta": _POS,
    "etm.eta0": _NONNEG,
    "etm.delta": _POS,
    "etm.min_interval": _TIME,
    "etm.max_interval": Range("float", 0.0, 3600.0, closed=False),
    "etm.velocity_weight": _NONNEG,
    "etm.heading_weight": _NONNEG,
    "etm.heading_wn": _RATE,
    "etm.residual_filter": _TIME,
    "etm.noise_position": _NONNEG,
    "etm.noise_attitude": _NONNEG,
    "etm.noise_velocity": _NONNEG,
    "etm.noise_rate": _NONNEG,
    "etm.false_alarm": Range("float", 0.0, 0.5, closed=False),
    "etm.safety_rate": Range("float", 0.0, 1000.0),
    "etm.safety_margin": Range("float", 0.0, 100.0),
    "etm.radius": Range("float", 0.0, 100.0),
    # periodic sampling, for every scripted method
    "trig.every": Range("int", 1, 100_000),
}
"""Every scripted method parameter's type and range (the units are the classes' docstrings')."""

#: keywords a class takes that the registry sets from the scenario or the method's other settings
#: (and the batched classes' row count)
_FIXED = {"model", "dt", "horizon", "rows"}


def _keywords(cls) -> dict[str, Any]:
    """A class's settable keywords and their defaults: a dataclass's fields, or its ``__init__``'s
    keywords through the ``**kwargs`` it passes to its bases."""
    if dataclasses.is_dataclass(cls):
        return {f.name: f.default for f in dataclasses.fields(cls) if f.init}
    out: dict[str, Any] = {}
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        params = inspect.signature(init).parameters.values()
        for p in params:
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in ("self", *_FIXED):
                out.setdefault(p.name, p.default)
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return out


def method_keys(spec) -> dict[str, Any]:
    """The keys a scripted method (a :class:`~auv_marl.policies.specs.MethodSpec`) takes, with
    the classes' defaults."""
    from .avoidance import APF
    from .backstepping import BacksteppingGains
    from .mpc import MPCConfig
    from .pd import PDBatch
    from .rbfnn import RBFConfig
    from .triggers import DynamicETMBatch, PredictionErrorETMBatch, StaticETMBatch

    classes: dict[str, Any] = {}
    if spec.family == "pd":
        classes["pd."] = PDBatch
    else:
        classes.update({"bs.": BacksteppingGains, "apf.": APF})
        if spec.family == "mpc":
            classes.update({"mpc.": MPCConfig, "nn.": RBFConfig})
        elif spec.estimator:
            classes["nn."] = RBFConfig
    rules = {"static": StaticETMBatch, "dynamic": DynamicETMBatch, "prediction": PredictionErrorETMBatch}
    rule = rules.get(spec.rule)
    if rule is not None:
        classes["etm."] = rule
    keys = {f"{prefix}{k}": v for prefix, cls in classes.items() for k, v in _keywords(cls).items()}
    keys["trig.every"] = None
    return keys


def check_params(spec, params: dict | None) -> dict[str, Any]:
    """``params`` checked for method ``spec``: each key one the method takes (a near miss gets "did
    you mean"), each value of its key's type and range (:data:`RANGES`); returns them normalised
    (an int given for a float key made a float). A ValueError naming the method and the key."""
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ValueError(
            f"{spec.name}: parameters must be a dict of key -> value, got {type(params).__name__}"
        )
    keys = method_keys(spec)
    out = {}
    for key, value in params.items():
        if key not in keys:
            near = difflib.get_close_matches(str(key), list(keys), n=1, cutoff=0.75)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            other = (
                f" (it is a parameter of other methods: {', '.join(_takers(key))})" if _takers(key) else ""
            )
            names = ", ".join(sorted(keys))
            raise ValueError(f"{spec.name}: unknown parameter {key!r}{other}{hint}; its parameters: {names}")
        rng = RANGES[key]
        try:
            v = rng.check(f"{spec.name}: {key}", value)
        except ValueError as e:
            allowed = rng.describe()
            raise ValueError(str(e) if allowed in str(e) else f"{e} ({key} must be {allowed})") from None
        out[key] = v
    return out


def _takers(key: str) -> list[str]:
    return [name for name, s in SPECS.items() if not s.learned and key in method_keys(s)]
