"""The ``auv-marl`` command."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def _scenario_names():
    from auv_marl.scenarios import PRESETS

    return PRESETS


def _check_scenario(ctx, param, value):
    from auv_marl.scenarios import ScenarioError, load_scenario

    try:
        return load_scenario(value)
    except ScenarioError as e:
        raise click.BadParameter(str(e)) from e


def _check_method(ctx, param, value):
    from policies.registry import METHODS

    if value not in METHODS:
        raise click.BadParameter(f"unknown method {value!r}; valid methods: {', '.join(METHODS)}")
    return value


def _out_dir(path: str) -> Path:
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise click.UsageError(f"cannot write to output directory {str(p)!r}: {e.strerror or e}") from e
    return p


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="auv-marl")
def main():
    """Multi-AUV formation control where every control update and broadcast costs something."""


@main.command("list")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def list_cmd(as_json):
    """List the scenarios and methods, one line each."""
    from auv_marl.scenarios import list_scenarios
    from policies.registry import list_methods

    scen, meth = list_scenarios(), list_methods()
    if as_json:
        click.echo(json.dumps({"scenarios": scen, "methods": meth}, indent=1))
        return
    click.echo("scenarios:")
    for k, v in scen.items():
        click.echo(f"  {k:<12} {v}")
    click.echo("methods:")
    for k, v in meth.items():
        click.echo(f"  {k:<12} {v}")


@main.command()
@click.option("-s", "--scenario", "scenario", required=True, callback=_check_scenario,
              help=f"Preset name ({', '.join(_scenario_names())}) or a .toml path.")
@click.option("-m", "--method", required=True, callback=_check_method, help="Method name (see `auv-marl list`).")
@click.option("--seed", default=0, show_default=True, type=int, help="Episode seed.")
@click.option("-o", "--out", "out", default=None, help="Output directory for the run files and the top-view PNG.")
@click.option("--steps", default=None, type=click.IntRange(min=1), help="Stop after this many control steps.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def run(scenario, method, seed, out, steps, as_json, quiet):
    """Run one episode and print its summary metrics."""
    from auv_marl.env import FormationEnv
    from experiments.figures import top_view
    from experiments.runner import episode_metrics, rollout, save_run, _versions
    from auv_marl.scenarios import scenario_to_dict
    from policies.registry import make_team
    from rich.progress import Progress

    out_dir = _out_dir(out) if out else None
    env = FormationEnv(scenario)
    team = make_team(method, scenario, env.layout)
    total = min(steps or env.max_cycles, env.max_cycles)
    import time

    t0 = time.perf_counter()
    with Progress(disable=quiet or as_json, transient=True) as progress:
        task = progress.add_task(f"{scenario.name} / {method}", total=total)
        traj = rollout(env, team, seed, max_steps=steps, on_step=lambda k: progress.update(task, completed=k))
    wall = time.perf_counter() - t0
    m = episode_metrics(traj, scenario)
    record = {"scenario": scenario.name, "method": method, "seed": seed, "wall_time_s": wall,
              "steps": int(traj.trig.shape[0]), "metrics": m, "config": scenario_to_dict(scenario),
              "versions": _versions()}
    if out_dir:
        stem = f"{scenario.name}__{method}__seed{seed}"
        save_run(out_dir, stem, traj, record)
        top_view(traj, scenario, out_dir / f"{stem}_top.png", obstacles=env.obstacles)
    if as_json:
        click.echo(json.dumps({k: v for k, v in record.items() if k != "config"}, indent=1, default=str))
        return
    click.echo(f"{scenario.name} / {method} / seed {seed}: {record['steps']} steps in {wall:.1f} s")
    click.echo(f"{'agent':<8}{'MSE z1 [m^2]':>14}{'final |z1| [m]':>16}{'conv. t [s]':>13}{'triggers':>10}{'min clear [m]':>15}")
    for i in range(len(m["triggers"])):
        click.echo(f"auv_{i:<4}{m['mse_z1_per_agent'][i]:>14.4f}{m['final_position_error'][i]:>16.3f}"
                   f"{m['convergence_time'][i]:>13.2f}{m['triggers'][i]:>10d}{m['min_clearance'][i]:>15.2f}")
    click.echo(f"max |z1| {m['max_position_error']:.3f} m, max |z2| {m['max_velocity_error']:.3f} m/s "
               f"(convergence: |z1| < {m['convergence_tol']} m for good)")
    if out_dir:
        click.echo(f"wrote {out_dir}/{stem}.npz, .json and {stem}_top.png")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
