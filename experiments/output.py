"""What ``auv-marl ... --json`` prints: one labelled JSON document per command, and its schema.

Every document names its kind and version in ``"schema"`` (``"auv-marl/compare/1"``, ``".../run/1"``,
``".../list/1"``, ``".../reproduce/1"``) and is described by the JSON Schema (Draft 2020-12)
:data:`SCHEMA_PATH` (``auv_marl/experiments/output.schema.json``, installed with the package; its
``$defs`` hold one definition per kind). ``tables.json``, written by ``auv-marl compare``, is the
compare document itself. The rules:

- **Every number is labelled.** A mean over seeds is a *stat*, ``{"mean", "ci95", "n"}``: the
  mean, the half-width of its 95 % Student-t confidence interval (``null`` below 2 values) and the
  number of values (seeds) it is over; ``mean`` is ``null`` when there is none. A per-AUV value of
  a table is keyed by the agent's name (``"auv_0"``, ...); a per-AUV list of a run's metrics is in
  the order of the document's ``"agents"``. No JSON value is NaN or infinite (``null`` instead).
- **A quantity has one unit everywhere.** Each document carries ``"units"``: for every quantity
  key in it, its unit (for ``mse_max`` / ``mse_mean``, one per component). The units are those of
  :data:`UNITS`, the same in every document: SI (m, m/s, rad, s), a share of steps or of
  triggers as a 0-1 ``fraction``, counts as ``count``. A stat's ``mean`` and ``ci95`` are in its
  quantity's unit, ``n`` is a count. Only the terminal and Markdown renderings convert (to cm, %,
  deg), and their headers say so.

The documents:

``compare`` (and ``tables.json``)
    ``episodes``, ``run_now`` (counts), ``units``, and ``tables``: per scenario, ``duration_s``
    (the runs' configured length, ``null`` if they differ), ``agents``, and ``table2``
    (``mse_max`` / ``mse_mean``: method -> component -> stat, MSE in m² for z1 and m²/s² for z2;
    ``seeds``: method -> count), ``table3`` (method -> ``seeds``, ``triggers`` and
    ``trigger_fraction`` per agent, ``triggers_total``, ``computations_total``,
    ``broadcasts_total``, ``qp_solves_total``, ``cause_share``: cause -> stat) and ``measures``
    (method -> ``seeds``, ``failed``, ``collided``, and a stat per measure of
    :data:`~auv_marl.experiments.tables.MEASURES`).
``run``
    The run's record as stored (:func:`~auv_marl.experiments.runner.make_record`) without its
    config: ``scenario``, ``method``, ``seed``, ``steps``, ``wall_time_s``, ``failed``,
    ``metrics`` (:func:`auv_marl.metrics.summary` and the runner's additions), ``versions``; with
    ``agents`` and ``units``.
``list``
    ``scenarios`` and ``distributions`` (name -> description), ``methods`` (name ->
    ``description``, ``extra``: the optional extra it needs or ``null``, ``installed``: whether it
    can run here), ``extras`` (name -> ``packages``, ``installed``, ``install``: the pip line).
``reproduce``
    ``summary`` (episode counts, seeds, wall times in s, the plan: its channel grid as
    ``{"loss", "delay"}`` pairs) and ``claims`` (``claim``, ``holds``: true / false / null for
    n/a, ``detail``), with ``units``. ``summary.json`` holds the same, and ``learned_targets``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

__all__ = [
    "SCHEMA_PATH",
    "UNITS",
    "EXTRAS",
    "schema",
    "units_for",
    "compare_doc",
    "run_doc",
    "list_doc",
    "reproduce_doc",
    "method_extra",
    "extra_installed",
]

SCHEMA_PATH = Path(__file__).with_name("output.schema.json")
"""The JSON Schema of every document (Draft 2020-12)."""

_MSE = {
    **{f"z1_{c}": "m^2" for c in "xyz"},
    **{f"z2_{c}": "m^2/s^2" for c in "uvw"},
}

#: Every quantity key of the documents -> its unit (for ``mse_*``: component -> unit).
UNITS: dict[str, str | dict[str, str]] = {
    # counts and identifiers
    "n": "count",
    "seed": "id",
    "steps": "count",
    "episodes": "count",
    "run_now": "count",
    "episodes_run_now": "count",
    "seeds": "count",
    "moment_seeds": "count",
    "path_seeds": "count",
    "noise_seeds": "count",
    "contract_seeds": "count",
    "robustness_seeds": "count",
    "randomised_seeds": "count",
    "failed": "count",
    "collided": "count",
    # times
    "wall_time_s": "s",
    "sweep_wall_s": "s",
    "log_span_s": "s",
    "episode_seconds": "s",
    "wall_by_scenario_method": "s",
    "duration": "s",
    "duration_s": "s",
    "path_duration": "s",
    "convergence_time": "s",
    "transient_end": "s",
    "inter_event_min": "s",
    "inter_event_mean": "s",
    "inter_event_p10": "s",
    "inter_event_median": "s",
    "inter_event_p90": "s",
    "inter_broadcast_min": "s",
    "inter_broadcast_median": "s",
    "updates_per_s": "1/s",
    "solves_per_s": "1/s",
    "broadcasts_per_s": "1/s",
    "broadcasts": "count",
    # the plan's sweeps
    "factors": "multiplier of the tuned thresholds",
    "periods": "steps",
    "loss": "probability",
    "delay": "s",
    # errors
    "mse_max": _MSE,
    "mse_mean": _MSE,
    "mse_z1_per_agent": "m^2",
    "max_position_error": "m",
    "max_velocity_error": "m/s",
    "final_position_error": "m",
    "convergence_tol": "m",
    "min_clearance": "m",
    "steady_rms_z1": "m",
    "steady_rms_z2": "m/s",
    "steady_rms_z1_norm": "m",
    "steady_rms_z2_norm": "m/s",
    "steady_rms_heading": "rad",
    "transient_ise_z1": "m^2 s",
    "transient_ise_z2": "m^2/s",
    "transient_ise_heading": "rad^2 s",
    # triggers and effort
    "triggers": "count",
    "triggers_total": "count",
    "trigger_causes": "count",
    "computations": "count",
    "computations_total": "count",
    "qp_solves": "count",
    "packet_accel_error": "m/s^2",
    "packet_accel_rms": "m/s^2",
    "packet_accel_error_steady": "m/s^2",
    "packet_accel_rms_steady": "m/s^2",
    "qp_solves_total": "count",
    "broadcasts_total": "count",
    "collision_steps": "count",
    "trigger_fraction": "fraction",
    "inter_event_one_sample_share": "fraction",
    "cause_share": "fraction",
    "control_energy": "s",
    "return": "reward",
}

#: The optional extras a method can need: name -> (the distributions, the modules they import).
EXTRAS = {"sb3": (("stable-baselines3", "torch"), ("stable_baselines3", "torch"))}
_INSTALL = {"sb3": "pip install torch==2.13.0 'auv-marl[sb3]' (torch's CPU build first)"}


def schema() -> dict:
    """The JSON Schema of every document (:data:`SCHEMA_PATH`)."""
    import json

    return json.loads(SCHEMA_PATH.read_text())


def _numeric_keys(o, out: set) -> bool:
    """Adds to ``out`` every key of ``o`` whose value holds a number; whether ``o`` holds one."""
    if isinstance(o, bool) or o is None or isinstance(o, str):
        return False
    if isinstance(o, (int, float)):
        return True
    found = False
    for k, v in o.items() if isinstance(o, dict) else enumerate(o):
        if _numeric_keys(v, out):
            found = True
            if isinstance(k, str):
                out.add(k)
    return found


def units_for(doc) -> dict:
    """The units of every quantity key in ``doc`` that holds a number (a subset of :data:`UNITS`)."""
    keys: set = set()
    _numeric_keys(doc, keys)
    return {k: u for k, u in UNITS.items() if k in keys}


def _with_units(doc: dict) -> dict:
    return {"schema": doc["schema"], "units": units_for(doc), **doc}


def compare_doc(tables: dict, episodes: int, run_now: int) -> dict:
    """``auv-marl compare --json`` and ``tables.json``: ``tables`` is scenario -> its section
    (``duration_s``, ``agents``, ``table2``, ``table3``, ``measures``)."""
    return _with_units(
        {"schema": "auv-marl/compare/1", "episodes": episodes, "run_now": run_now, "tables": tables}
    )


def run_doc(record: dict) -> dict:
    """``auv-marl run --json``: the record without its config, with ``agents`` and ``units``."""
    rec = {k: v for k, v in record.items() if k not in ("config", "npz")}
    from auv_marl.render import agent_name

    agents = [agent_name(i) for i in range(len(rec["metrics"]["triggers"]))]
    return _with_units({"schema": "auv-marl/run/1", **rec, "agents": agents})


def method_extra(name: str) -> str | None:
    """The optional extra method ``name`` needs (``"sb3"`` for the learned methods), or None."""
    from auv_marl.policies.registry import SPECS

    return "sb3" if SPECS[name].learned else None


def extra_installed(extra: str) -> bool:
    """Whether every module extra ``extra`` brings can be imported here (not importing them)."""
    return all(importlib.util.find_spec(m) is not None for m in EXTRAS[extra][1])


def list_doc() -> dict:
    """``auv-marl list --json``."""
    from auv_marl.distributions import list_distributions
    from auv_marl.policies.registry import list_methods
    from auv_marl.scenarios import list_scenarios

    installed = {e: extra_installed(e) for e in EXTRAS}
    methods = {}
    for name, description in list_methods().items():
        extra = method_extra(name)
        methods[name] = {
            "description": description,
            "extra": extra,
            "installed": True if extra is None else installed[extra],
        }
    return {
        "schema": "auv-marl/list/1",
        "scenarios": list_scenarios(),
        "distributions": list_distributions(),
        "methods": methods,
        "extras": {
            e: {"packages": list(EXTRAS[e][0]), "installed": installed[e], "install": _INSTALL[e]}
            for e in EXTRAS
        },
    }


def reproduce_doc(summary: dict, claims: list) -> dict:
    """``auv-marl reproduce --json`` (and ``summary.json``'s summary and claims): the plan's
    channel grid as labelled ``{"loss", "delay"}`` pairs."""
    plan = dict(summary.get("plan", {}))
    if "robustness" in plan:
        plan["robustness"] = [{"loss": loss, "delay": delay} for loss, delay in plan["robustness"]]
    return _with_units(
        {"schema": "auv-marl/reproduce/1", "summary": {**summary, "plan": plan}, "claims": claims}
    )
