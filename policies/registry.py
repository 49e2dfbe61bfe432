"""Named methods: ``make_team(name, scenario, layout)`` builds a team for a scenario.

.. list-table::
   :header-rows: 1

   * - name
     - the paper's name
     - controller
     - trigger
   * - ``etm_mpc``
     - This paper
     - MPC + RBFNN estimate + command filter
     - distributed error-state dynamic ETM
   * - ``etm_mpc_prediction``
     - (variant)
     - the same
     - prediction-error ETM
   * - ``rbfnn``
     - Method 1
     - adaptive RBFNN command-filtered fixed-time backstepping
     - static ETM
   * - ``detm``
     - Method 2
     - command-filtered fixed-time backstepping, distributed (consensus)
     - static ETM
   * - ``backstepping``
     - Backstepping
     - dynamic-surface backstepping (nominal model)
     - fixed-threshold ETM
   * - ``backstepping_periodic``
     - (periodic)
     - the same dynamic-surface backstepping
     - periodic, period tuned
   * - ``mpc``
     - (periodic)
     - the same MPC as etm_mpc
     - periodic, period tuned
   * - ``pd``
     - (reference)
     - PD with nominal feedforward
     - periodic, every step
   * - ``rl_trigger``
     - (learned)
     - the dynamic-surface backstepping of ``backstepping``
     - a learned trigger policy (PPO)
   * - ``rl_ppo``
     - (learned)
     - a learned policy end to end (PPO)
     - its own action's trigger component

(``auv-marl list`` prints the same from :data:`~auv_marl.policies.specs.SPECS`, with the extras
a method needs.)

Every method is declared once, as a :class:`~auv_marl.policies.specs.MethodSpec` in
:data:`~auv_marl.policies.specs.SPECS` (description, the paper's label, colour, controller family,
rule, tuning search space, defaults; re-exported here); the method list, the tuning's spaces, the
figures' colours and the tables' paper names are read from there. This module is the top of the
policies' layering: it builds the scripted methods' batches and, from
:mod:`~auv_marl.policies.rl`'s pieces, the learned methods' teams (:func:`load_team`, with
``rl_trigger``'s base controller, :func:`make_base_controller`).

Gains and thresholds come from ``policies/tuned/<name>[.heading].toml`` when present (written by
the tuning procedure, ``auv-marl tune``, per action mode; a mode without its own file runs the
heading-mode tuning, :data:`TUNED_MODE`); otherwise the spec's defaults over the dataclasses'.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from auv_marl.layout import ObsLayout, agent_names
from auv_marl.price import TriggerPrice
from auv_marl.scenarios import Scenario

from .parameters import check_params, method_keys
from .rl import (
    BASE_METHOD,
    POLICY_FILES,
    LearnedBatch,
    check_signature,
    learned_policy,
    load_policy,
    signature,
)
from .specs import SPECS, MethodSpec, learned_methods, scripted_methods

__all__ = [
    "make_team",
    "build_batch",
    "method_params",
    "list_methods",
    "METHODS",
    "SPECS",
    "MethodSpec",
    "build",
    "TUNED_DIR",
    "load_tuned",
    "tuned_file",
    "tuned_source",
    "TUNED_MODE",
    "declared_sensor",
    "POLICIES_VERSION",
    "rule_defaults",
    "period_params",
    "TRAINED_DIR",
    "trained_dir",
    "trained_prices",
    "PRICE_KEY",
    "trained_digest",
    "trained_semantics",
    "UNRECORDED_SEMANTICS",
    "is_available",
    "load_team",
    "make_base_controller",
    "learned_methods",
    "scripted_methods",
]

TUNED_DIR = Path(__file__).with_name("tuned")

POLICIES_VERSION = 6
"""Version of what the scripted methods compute: bumped by every change to a controller or rule
that alters an episode for the same scenario, seed and parameters (their defaults included), so
that stored results of the old behaviour are recomputed. 2: noise-aware rules (the nominal sensor
specification below), the plan anchored at the rule's prediction, trigger causes, heading set-point
mode (moment mode is bit for bit version 2's without it). 3: the paper's label on its own rule
(etm_mpc is MPC + the dynamic error-state ETM; the prediction-error rule is etm_mpc_prediction).
4: the batched control stack (the same laws over rows; its commands agree with version 3's within
1e-15 open loop, so closed loops drift apart at that level: the controller goldens). 5: compiled
kernels for the potential field, the barrier filters and the RBFNN, the MPC's QPs in force
coordinates (batched active set, screened DAQP): the same optima, rounded otherwise (1e-13). 6: the
rules' noise gates read the scenario's declared sensor suite (:func:`declared_sensor`), not one
fixed specification."""


def declared_sensor(scenario: Scenario) -> dict[str, float]:
    """The sensor specification every event-triggered rule is given (standard deviations: m, rad,
    m/s, rad/s, as the rules' ``noise_*`` keys): the suite the scenario *declares*
    (``Scenario.sensors``), as the controllers are given the nominal vehicle model, never its
    simulated noise (which a vehicle does not know). The rules count an event only when what they
    watch is inconsistent with this noise (a chi-square test,
    :class:`~auv_marl.policies.triggers.NoiseGates`); a declared ideal suite (``paper_wc1``) leaves
    every gate open. Before contract v3 every scenario's rules read one fixed USBL-class
    specification (:data:`~auv_marl.disturbances.USBL_CLASS`), which on the noise-free
    ``paper_wc1`` blocked every event until the error state had moved 18 cm or 7.2 cm/s (the
    contract review's figures)."""
    d = scenario.sensors
    return {
        "noise_position": d.position,
        "noise_attitude": d.attitude,
        "noise_velocity": d.linear_velocity,
        "noise_rate": d.angular_velocity,
    }


SAFETY_RATE = 1.0
"""Barrier rate (1/s) of the safety event every event-triggered rule carries, and of the
backstepping laws' safety filter (``apf.barrier_rate`` defaults to the same)."""


def tuned_file(name: str, mode: str = "moment") -> Path:
    """Where a method's tuned parameters for an action mode live (``<name>.toml`` for the moment
    mode, ``<name>.heading.toml`` for the heading set-point mode)."""
    return TUNED_DIR / (f"{name}.toml" if mode == "moment" else f"{name}.{mode}.toml")


TUNED_MODE = "heading"
"""The action mode the stored tuning is done in: the heading set-point mode, the paper scenarios'
mode (their states are translational). A mode without a tuning of its own runs this one's
parameters, so that the two modes compare the same gains and thresholds."""


def tuned_source(name: str, mode: str = "moment") -> Path | None:
    """The file a method's parameters in ``mode`` are read from: the mode's own tuning when stored,
    else the :data:`TUNED_MODE` tuning, else None (the spec's defaults)."""
    for path in (tuned_file(name, mode), tuned_file(name, TUNED_MODE)):
        if path.exists():
            return path
    return None


def _tuned_doc(name: str, mode: str) -> dict[str, Any]:
    path = tuned_source(name, mode)
    return tomllib.loads(path.read_text()) if path is not None else {}


def load_tuned(name: str, mode: str = "moment") -> dict[str, Any]:
    """The tuned parameters of a method in an action mode (:func:`tuned_source`; empty when none
    are stored)."""
    return dict(_tuned_doc(name, mode).get("params", {}))


TRAINED_DIR = Path(__file__).with_name("trained")
"""Where the shipped learned policies live, one folder per method (``auv-marl train``'s output)."""


PRICE_KEY = "trained.trigger_price"
"""A learned method's one parameter: the trigger price its policy was trained at (a
:class:`~auv_marl.price.TriggerPrice`; absent: the scenario's own price, the headline policy).
Each price is its own shipped policy."""


def trained_dir(name: str, price: float | str | None = None) -> Path:
    """The folder of ``name``'s shipped policy, trained at the scenario's trigger price or at
    ``price`` (``<name>`` and the price's :attr:`~auv_marl.price.TriggerPrice.label`:
    ``rl_trigger@trigger0.003``)."""
    return TRAINED_DIR / (name if price is None else name + TriggerPrice.parse(price).label)


def trained_prices(name: str) -> list[TriggerPrice]:
    """The other trigger prices ``name`` has a shipped policy for, ascending."""
    out = []
    for d in TRAINED_DIR.glob(f"{name}{TriggerPrice.LABEL}*"):
        try:
            price = TriggerPrice.parse(d.name[len(name) :])
        except ValueError:  # not one of ours
            continue
        if (d / "policy.pt").is_file():
            out.append(price)
    return sorted(out)


def _price(name: str, params: dict | None) -> TriggerPrice | None:
    params = dict(params or {})
    price = params.pop(PRICE_KEY, None)
    if params:
        raise ValueError(f"{name}: a learned method takes only {PRICE_KEY!r}, got {sorted(params)}")
    try:
        return TriggerPrice.optional(price)
    except ValueError as e:
        raise ValueError(f"{name}: {PRICE_KEY}: {e}") from None


def is_available(name: str, params: dict | None = None) -> bool:
    """A scripted method always; a learned one when its checkpoint (at that price) is there."""
    spec = SPECS[name]
    return not spec.learned or (trained_dir(name, _price(name, params)) / "policy.pt").is_file()


def trained_digest(name: str, params: dict | None = None) -> str | None:
    """SHA-256 of a learned method's stored policy (weights, architecture and normaliser): part of
    a stored result's provenance, so that a retrained policy's results are recomputed."""
    import hashlib

    if not SPECS[name].learned:
        return None
    h = hashlib.sha256()
    for f in POLICY_FILES:
        p = trained_dir(name, _price(name, params)) / f
        h.update(p.read_bytes() if p.is_file() else b"missing")
    return h.hexdigest()


UNRECORDED_SEMANTICS = "core-v2/obs-v1"
"""The env semantics of a trained policy whose ``run.json`` records none: trained before contract
v3 (:data:`auv_marl.core.SEMANTICS_VERSION`), when training began recording it."""


def trained_semantics(name: str, params: dict | None = None) -> str | None:
    """The env semantics (:data:`auv_marl.ENV_SEMANTICS`) a learned method's stored policy was
    trained under, as its ``run.json`` records it (:data:`UNRECORDED_SEMANTICS` if it does not);
    None for a scripted method or a policy not stored here."""
    if not SPECS[name].learned:
        return None
    d = trained_dir(name, _price(name, params))
    return _semantics_of(d) if (d / "run.json").is_file() else None


_WARNED: set[str] = set()  # the policies of an older contract this process has warned of


def _semantics_of(directory: Path) -> str:
    from auv_marl.validation import json_load

    run = json_load(directory / "run.json")
    got = run.get("env_semantics") if isinstance(run, dict) else None
    return got if isinstance(got, str) else UNRECORDED_SEMANTICS


#: name -> one-line description, of the methods available here (learned ones with a checkpoint)
METHODS: dict[str, str] = {name: spec.description for name, spec in SPECS.items() if is_available(name)}


def build(name: str, scenario: Scenario, layout: ObsLayout, params: dict[str, Any] | None = None):
    """A team of method ``name`` (:data:`SPECS`) with parameters ``params`` (a flat dict, over the
    spec's defaults): a scripted method's is the one-episode face
    (:class:`~auv_marl.policies.batch.BatchTeam`) of :func:`build_batch` over the scenario's agents,
    a learned method's its stored policy's team. ``"trig.every": P`` replaces any scripted method's
    rule by periodic sampling every P control steps (the MPC then blocks its first move over the
    hold)."""
    spec = SPECS.get(name)
    if spec is None:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    if spec.learned:
        price = _price(name, params)
        _check_available(name, params)
        return load_team(trained_dir(name, price), scenario, layout)
    from .batch import BatchTeam

    names = agent_names(scenario.n_agents)
    return BatchTeam(build_batch(name, scenario, layout, len(names), params), names)


def _blocked(cfg, every: int | None, dt: float):
    """An MPC config sampled every ``every`` control steps (None: event-triggered, every step
    possible): when the hold is longer than the MPC's step, the first move is held as long as the
    command is, so the config plans in steps of the hold over the same prediction span."""
    hold = (1 if every is None else int(every)) * dt
    if hold > cfg.step + 1e-12:
        span = cfg.horizon * cfg.step
        cfg = dataclasses.replace(cfg, step=hold, horizon=max(2, round(span / hold)))
    return cfg


def _prefixed(P: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in P.items() if k.startswith(prefix)}


def rule_defaults(name: str) -> dict[str, Any]:
    """The default parameters of method ``name``'s trigger rule, as ``etm.`` keys (the rule
    class's own keyword defaults; a periodic method has none)."""
    import inspect

    from .triggers import DynamicETMBatch, PredictionErrorETMBatch, StaticETMBatch

    rules = {"static": StaticETMBatch, "dynamic": DynamicETMBatch, "prediction": PredictionErrorETMBatch}
    cls = rules.get(SPECS[name].rule)
    if cls is None:
        return {}
    return {
        f"etm.{k}": p.default
        for k, p in inspect.signature(cls.__init__).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


def period_params(name: str, period: int, mode: str = "moment") -> dict[str, Any]:
    """A periodic baseline's parameters at sampling ``period``: that period's own tuned gains (the
    tuned file's ``periods`` table), or, for a period the tuning never tried, the registry point's
    gains at that period."""
    own = _tuned_doc(name, mode).get("periods", {}).get(str(int(period)))
    if own is not None:
        return dict(own["params"])
    return {**load_tuned(name, mode), "trig.every": int(period)}


def list_methods() -> dict[str, str]:
    return dict(METHODS)


def method_params(name: str, overrides: dict[str, Any] | None = None, mode: str = "moment") -> dict[str, Any]:
    """The parameters method ``name`` runs with in action ``mode``: its stored tuned ones, then
    ``overrides`` (flat keys as in the tuned files, e.g. ``{"etm.delta": 0.02}``). What a stored
    result records."""
    if name not in SPECS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    if SPECS[name].learned:
        _check_available(name, overrides)
        return dict(overrides or {})
    return check_params(SPECS[name], {**load_tuned(name, mode), **check_params(SPECS[name], overrides)})


def _check_available(name: str, params: dict | None = None) -> None:
    if not is_available(name, params):
        price = _price(name, params)
        flag = "" if price is None else f" --trigger-price {price}"
        raise ValueError(
            f"{name}: no trained policy in {trained_dir(name, price)}; train one with "
            f"`auv-marl train -m {name}{flag} --timesteps N -o DIR --ship`"
        )


def make_team(name: str, scenario: Scenario, layout: ObsLayout, params: dict[str, Any] | None = None):
    """The named method with its stored tuned parameters for the scenario's action mode,
    overridden by ``params`` (each checked: :func:`~auv_marl.policies.parameters.check_params`);
    a team as :func:`build` makes it."""
    return build(name, scenario, layout, method_params(name, params, scenario.action_mode))


def build_batch(
    name: str,
    scenario: Scenario,
    layout: ObsLayout,
    rows: int,
    params: dict[str, Any] | list | None = None,
    *,
    controller=None,
    sensors: list | None = None,
):
    """Method ``name`` over ``rows`` agent rows (B episodes x N agents, row = b N + i) as one
    :class:`~auv_marl.policies.batch.BatchPolicy`, with ``params`` for every row or one dict per
    row (each checked, over the spec's defaults). ``controller``: a
    :class:`~auv_marl.policies.batch.BatchController` over the rows to run instead of the method's
    own, under the method's rule (e.g. a :class:`~auv_marl.policies.batch.PerAgentController` of a
    user's own per-agent controllers). ``sensors``: the declared sensor suite of each row's episode
    (a :class:`~auv_marl.disturbances.SensorSuite` per row; default: ``scenario.sensors`` for
    every row), which the rules' noise gates read (:func:`declared_sensor`)."""
    from .avoidance import APF
    from .backstepping import BacksteppingBatch, BacksteppingGains
    from .batch import BatchPolicy, stack_params
    from .common import NominalModel
    from .pd import PDBatch
    from .rbfnn import RBFConfig
    from .triggers import DynamicETMBatch, PeriodicBatch, PredictionErrorETMBatch, StaticETMBatch

    spec = SPECS.get(name)
    if spec is None:
        raise ValueError(f"build_batch: unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    per_row = params if isinstance(params, list) else [params] * rows
    if len(per_row) != rows:
        raise ValueError(f"{name}: {len(per_row)} parameter sets for {rows} rows")
    if spec.learned:  # one stored policy (one trigger price) drives every row
        if controller is not None:
            raise ValueError(f"build_batch: {name} is a learned method; it takes no controller")
        prices = {_price(name, p) for p in per_row}
        if len(prices) > 1:
            raise ValueError(
                f"{name}: a batch runs one trained policy; rows ask for prices {sorted(map(str, prices))}"
            )
        _check_available(name, per_row[0])
        return load_batch(trained_dir(name, prices.pop()), scenario, layout, rows)
    named = {"name": name, "n_agents": scenario.n_agents}  # what the policy's errors name
    if isinstance(params, list):  # one set per row: an error names the row's episode and agent
        n = scenario.n_agents
        P = []
        for k, p in enumerate(per_row):
            try:
                P.append({**spec.defaults, **check_params(spec, p)})
            except ValueError as e:
                raise ValueError(f"{e} (the parameters of episode {k // n} auv_{k % n}, row {k})") from None
    else:
        P = [{**spec.defaults, **check_params(spec, params)}] * rows
    every = [p.get("trig.every", 1 if spec.rule == "periodic" else None) for p in P]
    if len({e is None for e in every}) > 1:
        raise ValueError(
            f"{name}: a batch is all periodic or all event-triggered (trig.every in some rows only)"
        )
    # heading set-point mode: the vehicle's autopilot holds the commanded heading at the physics
    # rate, the controllers send the desired heading, and the rules watch translation only (the
    # heading stays a measured quantity of the evaluation)
    model = NominalModel(scenario.vehicle, heading_setpoint=scenario.action_mode == "heading")
    defaults = method_keys(spec)

    def col(key: str):
        """(rows,) values of ``key``: each row's, else the class's default."""
        return np.array([p.get(key, defaults[key]) for p in P], dtype=float)

    setpoint = scenario.action_mode == "heading"
    # every event-triggered rule also fires on the obstacle barrier condition (triggers.TimedBatch)
    safety = {"safety_rate": SAFETY_RATE, "radius": scenario.vehicle.radius}
    if setpoint:
        safety["heading_weight"] = 0.0
    if sensors is None:
        gates = [declared_sensor(scenario)] * rows
    elif len(sensors) != rows:
        raise ValueError(f"{name}: {len(sensors)} declared sensor suites for {rows} rows")
    else:
        gates = [declared_sensor(scenario.replace(sensors=s)) for s in sensors]

    def rule():
        if every[0] is not None:
            return PeriodicBatch(rows, np.array(every, dtype=np.int64))
        args: tuple = ()
        kw = [{**safety, **g, **_prefixed(p, "etm.")} for p, g in zip(P, gates)]
        if spec.rule == "prediction":  # the MPC's span is the horizon, its heading law's wn
            from .mpc import MPCConfig

            cfgs = [MPCConfig(**_prefixed(p, "mpc.")) for p in P]
            kw = [
                {"horizon": c.horizon * c.step, "heading_wn": c.heading_wn, "dt": scenario.dt, **d}
                for c, d in zip(cfgs, kw)
            ]
            cls, args = PredictionErrorETMBatch, (model,)
        else:
            cls = {"static": StaticETMBatch, "dynamic": DynamicETMBatch}[spec.rule]
        keys = set().union(*kw)
        cols = {k: [d[k] if k in d else defaults[f"etm.{k}"] for d in kw] for k in keys}
        return cls(rows, *args, **{k: np.array(v, dtype=float) for k, v in cols.items()})

    def stacked(prefix: str, cls, **fixed):
        return stack_params([cls(**{**fixed, **_prefixed(p, prefix)}) for p in P])

    if controller is not None:
        if getattr(controller, "rows", rows) != rows:
            raise ValueError(f"{name}: the controller has {controller.rows} rows, the batch {rows}")
        return BatchPolicy(controller, rule(), layout, scenario.dt, rows, **named)
    if spec.family == "pd":
        ctrl = PDBatch(
            model, rows, col("pd.wn"), col("pd.zeta"), col("pd.heading_wn"), col("pd.heading_observer_wn")
        )
        return BatchPolicy(ctrl, rule(), layout, scenario.dt, rows, **named)
    if spec.family == "backstepping":
        gains = stacked("bs.", BacksteppingGains)
        est = stacked("nn.", RBFConfig) if spec.estimator else None
        apf = stacked("apf.", APF, vehicle_radius=scenario.vehicle.radius)
        ctrl = BacksteppingBatch(model, rows, gains, est, apf)
        return BatchPolicy(ctrl, rule(), layout, scenario.dt, rows, **named)
    if spec.family == "mpc":
        from .mpc import MPCBatch, MPCConfig

        # one RBF grid, one kind of fallback filter and APF for the batch (the MPC's own strings
        # and booleans, qp_solver and use_estimator, may differ: rows group by config)
        fallback_kinds = [
            k for k, v in defaults.items() if k.startswith(("bs.", "apf.")) and isinstance(v, (bool, str))
        ]
        for key in ("nn.centres_per_axis", "nn.span", "nn.width", *fallback_kinds):
            _one_value(name, key, [p.get(key, defaults[key]) for p in P])
        cfgs = [_blocked(MPCConfig(**_prefixed(p, "mpc.")), e, scenario.dt) for p, e in zip(P, every)]
        apf = stacked("apf.", APF, vehicle_radius=scenario.vehicle.radius)
        fallback = BacksteppingBatch(model, rows, stacked("bs.", BacksteppingGains), None, apf)
        ctrl = MPCBatch(model, cfgs, scenario, rows, stacked("nn.", RBFConfig), fallback=fallback)
        return BatchPolicy(ctrl, rule(), layout, scenario.dt, rows, **named)
    raise ValueError(f"build_batch: {name}'s controller family {spec.family!r} is unknown")


def _one_value(name: str, key: str, values: list) -> None:
    """A parameter one batch must share (a grid, a filter kind): a ValueError naming the rows that
    differ from row 0."""
    differ = [i for i, v in enumerate(values) if v != values[0]]
    if differ:
        more = " ..." if len(differ) > 10 else ""
        raise ValueError(
            f"{name}: {key} must be one value for every row of a batch; row 0 has {values[0]!r}, rows "
            f"{differ[:10]}{more} have {sorted({repr(values[i]) for i in differ})}"
        )


# ---------------------------------------------------------------------- the learned methods' teams
def make_base_controller(scenario: Scenario, layout: ObsLayout, rows: int, method: str = BASE_METHOD):
    """Scripted ``method``'s batched controller over ``rows`` agent rows, with its tuned parameters
    (``rows`` = episodes x agents, row = b N + i): a learned method's base controller (its spec's
    ``policy.base``; by default ``rl_trigger``'s, :data:`~auv_marl.policies.rl.BASE_METHOD`), in
    training and in evaluation."""
    params = method_params(method, None, scenario.action_mode)
    return build_batch(method, scenario, layout, rows, params).controller


def load_team(directory, scenario: Scenario, layout: ObsLayout):
    """A team of the learned policy stored in ``directory`` (:data:`~auv_marl.policies.rl.POLICY_FILES`
    and ``run.json``, as ``auv-marl train`` writes them): the one-episode
    :class:`~auv_marl.policies.batch.BatchTeam` of :func:`load_batch` over the scenario's agents."""
    from .batch import BatchTeam

    names = agent_names(scenario.n_agents)
    return BatchTeam(load_batch(directory, scenario, layout, len(names)), names)


def load_batch(directory, scenario: Scenario, layout: ObsLayout, rows: int) -> LearnedBatch:
    """The learned policy stored in ``directory`` over ``rows`` agent rows (B episodes x N agents,
    row = b N + i), checked against the env's signature, with its batched base controller when it
    has one. Imports torch and stable-baselines3 (the ``[sb3]`` extra) only here; nothing is
    unpickled."""
    from auv_marl.validation import json_load

    d = Path(directory)
    if not (d / "run.json").is_file():
        raise ValueError(f"{d}: no run.json (not a trained policy's folder)")
    run = json_load(d / "run.json")
    kind = run.get("kind") if isinstance(run, dict) else None
    if kind not in learned_methods():
        raise ValueError(f"{d / 'run.json'}: kind must be one of {learned_methods()}, got {kind!r}")
    check_signature(run.get("signature", {}), signature(layout, kind))
    from auv_marl import ENV_SEMANTICS

    if (trained := _semantics_of(d)) != ENV_SEMANTICS and str(d) not in _WARNED:  # once per policy
        import warnings

        _WARNED.add(str(d))
        warnings.warn(
            f"{d}: {kind} was trained under env semantics {trained}; it acts here under "
            f"{ENV_SEMANTICS} (retrain it: auv-marl train -m {kind})",
            stacklevel=2,
        )
    try:
        stored = load_policy(d)
    except ImportError as e:
        raise ImportError(
            f"{kind} needs stable-baselines3 and torch: pip install torch==2.13.0 'auv-marl[sb3]' ({e})"
        ) from e
    if rows % scenario.n_agents:
        raise ValueError(f"{kind}: {rows} rows is not whole episodes of {scenario.n_agents} agents")
    base_method = learned_policy(kind).base
    base = None if base_method is None else make_base_controller(scenario, layout, rows, base_method)
    return LearnedBatch(kind, stored, layout, scenario.dt, rows, n_agents=scenario.n_agents, base=base)
