"""The ``auv-marl`` command."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import click

from auv_marl.threads import pin_threads

pin_threads()


def _scenario_names():
    from auv_marl.scenarios import PRESETS

    return PRESETS


def _learned_names() -> list[str]:
    from auv_marl.policies.specs import learned_methods

    return list(learned_methods())


class _TriggerPriceType(click.ParamType):
    """A :class:`~auv_marl.price.TriggerPrice` from its text (``0.003`` or ``@trigger0.003``)."""

    name = "P"

    def convert(self, value, param, ctx):
        from auv_marl.price import TriggerPrice

        try:
            return TriggerPrice.parse(value)
        except ValueError as e:
            self.fail(str(e), param, ctx)


_TRIGGER_PRICE = _TriggerPriceType()


def _check_scenario(ctx, param, value):
    from auv_marl.scenarios import ScenarioError, load_scenario

    try:
        return load_scenario(value)
    except ScenarioError as e:
        raise click.BadParameter(str(e)) from e


def _check_method(ctx, param, value):
    from auv_marl.policies.registry import METHODS

    if value not in METHODS:
        raise click.BadParameter(f"unknown method {value!r}; valid methods: {', '.join(METHODS)}")
    return value


def _parse_params(values) -> dict:
    """``KEY=VALUE`` strings to a dict: integers, then floats, then true/false, else the text (a
    choice such as ``bs.filter=first_order``); a usage error naming the bad one otherwise, and for
    a key given twice. The methods check keys, types and ranges (:func:`_check_params`)."""
    out: dict = {}
    for item in values:
        key, sep, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not key or "." not in key or not raw:
            raise click.BadParameter(f"{item!r}: expected KEY=VALUE with a dotted key, e.g. etm.sigma=0.05")
        if key in out:
            raise click.BadParameter(f"{key!r} is given twice ({out[key]!r} and {raw!r}); give it once")
        value: object
        if raw.lower() in ("true", "false"):
            value = raw.lower() == "true"
        else:
            try:
                value = int(raw)
            except ValueError:
                try:
                    value = float(raw)
                except ValueError:
                    value = raw
            if isinstance(value, float) and not math.isfinite(value):
                raise click.BadParameter(f"{item!r}: the value must be finite")
        out[key] = value
    return out


def _check_params(methods, params: dict) -> None:
    """Each method takes every ``-p`` key, with a value of its type and range: a usage error naming
    the method and the key otherwise (before anything runs)."""
    from auv_marl.policies.registry import method_params

    for m in methods:
        try:
            method_params(m, params)
        except ValueError as e:
            raise click.BadParameter(str(e), param_hint="'-p' / '--param'") from e


def _console():
    """A rich console on standard output, for the terminal tables: its width is the terminal's
    (``COLUMNS`` overrides it; 80 when the output is not a terminal), colour only on a terminal
    (and never with ``NO_COLOR``)."""
    from rich.console import Console

    return Console(highlight=False)


def _print_tables(tables) -> None:
    """Terminal tables (:class:`~auv_marl.experiments.tables.TextTable`), one after the other, the
    padding rich adds at the end of each line removed. A table whose cells would have to wrap is
    shown transposed when that fits the terminal, or is narrower (the measures table of a few
    methods: one column per method)."""
    from rich.measure import Measurement

    console = _console()
    unbounded = console.options.update_width(1 << 16)

    def widths(table) -> tuple[int, int]:  # (every cell on one line, every cell wrapped at spaces)
        m = Measurement.get(console, unbounded, table)
        return m.maximum, m.minimum

    for t in tables:
        parts = t.rich()
        wide, least = widths(parts[1])
        if wide > console.width and t.transposable:  # it would wrap: swapped, if that fits or is narrower
            other = t.transposed().rich()
            other_wide, other_least = widths(other[1])
            if other_wide <= console.width or other_least < least:
                parts = other
        with console.capture() as out:
            for part in parts:
                console.print(part)
        click.echo("\n".join(line.rstrip() for line in out.get().splitlines()).rstrip("\n") + "\n")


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


class _Group(click.Group):
    """The command group: a reported error (:class:`~auv_marl.experiments.errors.ReportedError`, a
    :class:`~auv_marl.scenarios.ScenarioError`), a missing optional extra (an ImportError that
    names its ``pip install`` line) or a file system error (a directory where a result file
    belongs, a file where a directory does) is a message naming it, exit 1."""

    def invoke(self, ctx):
        from auv_marl.experiments.errors import ReportedError
        from auv_marl.scenarios import ScenarioError

        try:
            return super().invoke(ctx)
        except (ReportedError, ScenarioError) as e:
            raise click.ClickException(str(e)) from e
        except ImportError as e:
            if "pip install" not in str(e):  # not an optional extra's: a real fault, shown whole
                raise
            raise click.ClickException(str(e)) from e
        except (IsADirectoryError, NotADirectoryError, FileExistsError, PermissionError) as e:
            what = {
                IsADirectoryError: "a directory is where a file belongs",
                NotADirectoryError: "a file is where a directory belongs",
                FileExistsError: "a file is where a directory belongs",
                PermissionError: "permission denied",
            }[type(e)]
            where = e.filename2 or e.filename  # a rename names its target second
            raise click.ClickException(
                f"cannot write {where}: {what}; move it away (or fix the permissions) and run again"
            ) from e


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="auv-marl")
def main():
    """Multi-AUV formation control where every control update and broadcast costs something."""


@main.command("list")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def list_cmd(as_json):
    """List the scenarios, scenario distributions and methods, a table each; a method that needs an
    optional extra names it (and says when it is not installed)."""
    from auv_marl.experiments.output import list_doc
    from auv_marl.experiments.tables import TextTable

    doc = list_doc()
    if as_json:
        click.echo(json.dumps(doc, indent=1))
        return
    extras = doc["extras"]

    def needs(m):
        e = m["extra"]
        if e is None:
            return ""
        return f"[{e}] extra" + ("" if extras[e]["installed"] else ": not installed")

    notes = [
        f"[{e}]: {' + '.join(x['packages'])}"
        + ("" if x["installed"] else " (not installed)")
        + f"; {x['install']}"
        for e, x in extras.items()
        if any(m["extra"] == e for m in doc["methods"].values())
    ]
    _print_tables(
        [
            TextTable(
                "Scenarios",
                "",
                ["scenario", "what"],
                [[k, v] for k, v in doc["scenarios"].items()],
                transposable=False,
            ),
            TextTable(
                "Scenario distributions",
                "(training and tuning draws)",
                ["distribution", "what"],
                [[k, v] for k, v in doc["distributions"].items()],
                transposable=False,
            ),
            TextTable(
                "Methods",
                "",
                ["method", "what", "needs"],
                [[k, m["description"], needs(m)] for k, m in doc["methods"].items()],
                "\n".join(notes),
                transposable=False,
            ),
        ]
    )


def _backend_options(f):
    """``--backend {local,ray}``, ``--address`` and ``--ray-allow-network`` for the commands that
    run sweeps; the Ray backend's refusals (a local Ray listening on the network, an address that
    does not answer) are reported errors: the command ends with their message, not a traceback."""
    import functools

    @functools.wraps(f)
    def run(*args, **kwargs):
        if kwargs["ray_allow_network"] and (kwargs["backend"] != "ray" or kwargs["address"]):
            raise click.BadParameter(
                "only with --backend ray and no --address (it is about the local Ray)",
                param_hint="--ray-allow-network",
            )
        return f(*args, **kwargs)

    def check(ctx, param, value):
        if value is not None and ctx.params.get("backend") != "ray":
            raise click.BadParameter("only with --backend ray", param_hint="--address")
        return value

    run = click.option(
        "--ray-allow-network",
        is_flag=True,
        help="With --backend ray and no --address: run the local Ray even if some of its services "
        "would listen on the network (by default the sweep refuses to start, naming them).",
    )(run)
    run = click.option(
        "--address",
        default=None,
        callback=check,
        help="With --backend ray: the Ray cluster to run on (e.g. ray://head:10001, or 'auto' "
        "for the cluster this machine belongs to); none starts a local Ray of --jobs CPUs "
        "listening on 127.0.0.1 only.",
    )(run)
    return click.option(
        "--backend",
        type=click.Choice(["local", "ray"]),
        default="local",
        show_default=True,
        is_eager=True,
        help="Where episodes run: the local process pool, or Ray tasks (results written here).",
    )(run)


@main.command()
@click.option(
    "-s",
    "--scenario",
    "scenario",
    required=True,
    callback=_check_scenario,
    help=f"Preset name ({', '.join(_scenario_names())}) or a .toml path.",
)
@click.option(
    "-m", "--method", required=True, callback=_check_method, help="Method name (see `auv-marl list`)."
)
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Episode seed.")
@click.option(
    "-o", "--out", "out", default=None, help="Output directory for the run files and the top-view PNG."
)
@click.option("--steps", default=None, type=click.IntRange(min=1), help="Stop after this many control steps.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def run(scenario, method, seed, out, steps, as_json, quiet):
    """Run one episode and print its summary metrics."""
    from rich.progress import Progress

    from auv_marl.experiments.figures import top_view
    from auv_marl.experiments.runner import dumps, make_record, rollout, save_run
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import make_team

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
    record = make_record(traj, scenario, method, seed, wall)
    m = record["metrics"]
    if out_dir:
        from auv_marl.experiments.paths import confined

        stem = f"{scenario.name}__{method}__seed{seed}"
        save_run(out_dir, stem, traj, record)
        top_view(traj, scenario, confined(out_dir, f"{stem}_top.png"), obstacles=env.obstacles)
    if as_json:
        from auv_marl.experiments.output import run_doc

        click.echo(dumps(run_doc(record), indent=1))
        return
    from auv_marl.experiments.tables import TextTable
    from auv_marl.render import agent_label

    def conv(t):
        return "never" if not math.isfinite(t) else f"{t:.2f}"

    rows = [
        [
            agent_label(i),
            f"{m['mse_z1_per_agent'][i]:.4f}",
            f"{m['final_position_error'][i]:.3f}",
            conv(m["convergence_time"][i]),
            str(m["triggers"][i]),
            f"{100 * m['trigger_fraction'][i]:.1f}",
            f"{m['min_clearance'][i]:.2f}",
        ]
        for i in range(len(m["triggers"]))
    ]
    _print_tables(
        [
            TextTable(
                f"{scenario.name} / {method} / seed {seed}",
                f"({record['steps']} steps in {wall:.1f} s)",
                [
                    "agent",
                    "MSE z1 [m²]",
                    "final ‖z1‖ [m]",
                    "conv. t [s]",
                    "triggers",
                    "triggers [% of steps]",
                    "min clear [m]",
                ],
                rows,
                f"max ‖z1‖ {m['max_position_error']:.3f} m, max ‖z2‖ {m['max_velocity_error']:.3f} m/s; "
                f"conv. t: from when ‖z1‖ < {m['convergence_tol']} m for good",
            )
        ]
    )
    if out_dir:
        click.echo(f"wrote {out_dir}/{stem}.npz, .json and {stem}_top.png")


def _progress_cb(progress, task):
    def cb(job, rec):
        progress.advance(task)

    return cb


@main.command()
@click.option(
    "-s",
    "--scenario",
    "scenarios",
    multiple=True,
    required=True,
    callback=lambda c, p, v: [(x, _check_scenario(c, p, x).name) for x in v],
    help="Scenario preset or .toml path (repeatable).",
)
@click.option(
    "-m",
    "--method",
    "methods",
    multiple=True,
    required=True,
    callback=lambda c, p, v: [_check_method(c, p, x) for x in v],
    help="Method (repeatable).",
)
@click.option(
    "--seeds", default=3, show_default=True, type=click.IntRange(min=1), help="Seeds 0..N-1 per pair."
)
@click.option(
    "-j",
    "--jobs",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="Parallel episodes (process pool).",
)
@click.option(
    "-o", "--out", "out", default="results/compare", show_default=True, help="Output directory (resumable)."
)
@click.option(
    "--duration",
    default=None,
    type=click.FloatRange(min=0, min_open=True),
    help="Override the episode length, s.",
)
@click.option(
    "-p",
    "--param",
    "params",
    multiple=True,
    callback=lambda c, p, v: _parse_params(v),
    help="Override a parameter of every method, KEY=VALUE (repeatable), e.g. etm.sigma=0.05 or "
    "trig.every=8 (each method must take the key; see the API reference's method parameters); the "
    "results are stored apart from the tuned ones.",
)
@click.option(
    "--randomise-layout",
    "randomise",
    is_flag=True,
    help="Draw the start layout and the reference's phase per seed (within limits: "
    "auv_marl.distributions.randomised_layout), so that the CIs describe the method, not one layout.",
)
@click.option(
    "--mode",
    type=click.Choice(["heading", "moment"]),
    default=None,
    help="Action mode (default: the scenario's; the presets run in the heading set-point mode).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the tables as JSON.")
@click.option("-q", "--quiet", is_flag=True)
@_backend_options
def compare(
    scenarios,
    methods,
    seeds,
    jobs,
    out,
    duration,
    params,
    randomise,
    mode,
    as_json,
    quiet,
    backend,
    address,
    ray_allow_network,
):
    """Run every (scenario, method, seed) and write the Table 2/3 analogues."""
    from rich.progress import Progress

    from auv_marl.experiments import tables
    from auv_marl.experiments.sweep import Job, sweep

    if duration is not None:  # checked here, a usage error, not from inside the sweep
        from auv_marl.scenarios import ScenarioError, load_scenario

        if not math.isfinite(duration):
            raise click.BadParameter(
                f"{duration!r}: must be a finite number of seconds", param_hint="--duration"
            )
        for spec, name in scenarios:
            try:
                load_scenario(spec).replace(duration=duration)
            except ScenarioError as e:
                raise click.BadParameter(f"{name}: {e}", param_hint="--duration") from e
    _check_params(methods, params)
    out_dir = _out_dir(out)
    env = {**({"randomise": True} if randomise else {}), **({"action_mode": mode} if mode else {})}
    todo = [
        Job(spec, m, k, duration, params=params, env=env)
        for spec, _ in scenarios
        for k in range(seeds)
        for m in methods
    ]
    with Progress(disable=quiet or as_json, transient=True) as progress:
        task = progress.add_task("episodes", total=len(todo))
        records, ran = sweep(
            todo,
            out_dir / "runs",
            jobs,
            _progress_cb(progress, task),
            backend=backend,
            address=address,
            allow_network=ray_allow_network,
        )
    from auv_marl.experiments.output import compare_doc
    from auv_marl.experiments.runner import dumps
    from auv_marl.render import agent_name

    result, text = {}, {}
    for _, s in scenarios:
        mine = [r for r in records if r["scenario"] == s]
        duration = tables.run_length(mine, s)
        t3 = tables.table3(mine, s, list(methods))
        result[s] = {
            "duration_s": duration,
            "agents": [agent_name(i) for i in range(len(mine[0]["metrics"]["triggers"]))] if mine else [],
            "table2": tables.table2(mine, s, list(methods)),
            "table3": t3,
            "measures": tables.measures(mine, s, list(methods)),
        }
        text[s] = (
            tables.measures_tables(result[s]["measures"], s)
            + tables.paper_tables(result[s]["table2"], t3, s, duration)
            + [tables.causes_table(t3, s)]
        )
    md = "\n".join("\n".join(t.markdown() for t in ts) for ts in text.values())
    (out_dir / "tables.md").write_text(md)
    doc = compare_doc(result, len(todo), ran)
    (out_dir / "tables.json").write_text(dumps(doc, indent=1))
    if as_json:
        click.echo(dumps(doc, indent=1))
    else:
        _print_tables([t for ts in text.values() for t in ts])
        click.echo(f"{len(todo)} episodes ({ran} run now); wrote {out_dir}/tables.md and tables.json")


@main.command()
@click.option(
    "-o", "--out", "out", default="results/reproduce", show_default=True, help="Output directory (resumable)."
)
@click.option(
    "--quick", is_flag=True, help="The same plan, small: 1 seed, 20 s fronts of 3 points: a first look."
)
@click.option(
    "--seeds", default=None, type=click.IntRange(min=1), help="Seeds per pair (default 10, quick 1)."
)
@click.option(
    "-j", "--jobs", default=2, show_default=True, type=click.IntRange(min=1), help="Parallel episodes."
)
@click.option("--json", "as_json", is_flag=True, help="Print the claims and summary as JSON.")
@click.option("-q", "--quiet", is_flag=True)
@_backend_options
def reproduce(out, quick, seeds, jobs, as_json, quiet, backend, address, ray_allow_network):
    """The paper's whole evaluation: every method on the four scenarios, figures, tables, report."""
    from rich.progress import Progress

    from auv_marl.experiments.reproduce import FULL, QUICK, all_jobs, plan
    from auv_marl.experiments.reproduce import reproduce as run_reproduce
    from auv_marl.policies.registry import METHODS

    out_dir = _out_dir(out)
    p = (QUICK if quick else FULL).with_seeds(seeds)
    n = len(all_jobs(plan(list(METHODS), p)))
    with Progress(disable=quiet or as_json, transient=False) as progress:
        task = progress.add_task("episodes", total=n)
        res = run_reproduce(
            out_dir,
            quick=quick,
            seeds=seeds,
            workers=jobs,
            progress=_progress_cb(progress, task),
            backend=backend,
            address=address,
            allow_network=ray_allow_network,
        )
    if as_json:
        from auv_marl.experiments.output import reproduce_doc
        from auv_marl.experiments.runner import dumps

        click.echo(dumps(reproduce_doc(res["summary"], res["claims"]), indent=1))
        return
    for c in res["claims"]:
        v = {"holds": "holds", "fails": "FAILS", "undecided": "undecided"}.get(c.get("verdict"), "n/a")
        click.echo(f"- {c['claim']}: {v} -- {c['detail']}")
    click.echo(f"wrote {out_dir}/REPORT.md and {out_dir}/report.html")


@main.command()
@click.option(
    "-s",
    "--scenario",
    "scenario",
    required=True,
    callback=_check_scenario,
    help="Scenario preset or .toml path.",
)
@click.option("-m", "--method", required=True, callback=_check_method, help="Method name.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@click.option(
    "-o", "--out", "out", required=True, help="Output file, .gif (or .mp4 when ffmpeg is installed)."
)
@click.option(
    "--every", default=10, show_default=True, type=click.IntRange(min=1), help="Draw every N-th control step."
)
@click.option("--steps", default=None, type=click.IntRange(min=1), help="Stop after this many control steps.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def render(scenario, method, seed, out, every, steps, quiet):
    """An animation of one episode (top view)."""
    import shutil

    from matplotlib.animation import FFMpegWriter, PillowWriter

    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import make_team

    path = Path(out)
    if path.suffix not in (".gif", ".mp4"):
        raise click.BadParameter(f"{out!r}: the output must end in .gif or .mp4", param_hint="--out")
    if path.is_dir():
        raise click.BadParameter(f"{out!r} is a directory", param_hint="--out")
    if path.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise click.UsageError("writing .mp4 needs ffmpeg on PATH (apt-get install ffmpeg); use .gif instead")
    _out_dir(str(path.parent) if str(path.parent) else ".")
    from rich.progress import Progress

    env = FormationEnv(scenario, render_mode="rgb_array", max_cycles=steps)
    team = make_team(method, scenario, env.layout)
    obs, _ = env.reset(seed=seed)
    team.reset(seed)
    frames = [env.render()]
    k = 0
    with Progress(disable=quiet, transient=True) as progress:
        task = progress.add_task(f"{scenario.name} / {method}: stepping and drawing", total=env.max_cycles)
        while env.agents:
            obs, *_ = env.step(team.act(obs, env.agents))
            k += 1
            if k % every == 0 or not env.agents:
                frames.append(env.render())
            progress.update(task, completed=k)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(frames[0].shape[1] / 100, frames[0].shape[0] / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    im = ax.imshow(frames[0])
    fps = max(1, int(round(1.0 / (scenario.dt * every))))
    writer = PillowWriter(fps=fps) if path.suffix == ".gif" else FFMpegWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=100), Progress(disable=quiet, transient=True) as progress:
        task = progress.add_task(f"writing {path.name}", total=len(frames))
        for fr in frames:
            im.set_data(fr)
            writer.grab_frame()
            progress.advance(task)
    plt.close(fig)
    click.echo(f"wrote {path} ({len(frames)} frames, {fps} fps)")


@main.command()
@click.argument("which", type=click.Choice(["env", "mpc", "vec", "control", "train", "packets", "all"]))
@click.option("--quick", is_flag=True, help="Fewer steps.")
@click.option("--json", "as_json", is_flag=True)
@click.option(
    "--no-peer",
    is_flag=True,
    help="Run the env benchmark without its mpe2 peer (else a missing peer is an error).",
)
def bench(which, quick, as_json, no_peer):
    """Benchmarks: env steps/s against mpe2, MPC solve latency, the batched control beside the env
    step, the vector env, the learned methods' training throughput, the packets' acceleration
    error per option."""
    from auv_marl.experiments import bench as b

    args = (
        [which]
        + (["--quick"] if quick else [])
        + (["--json"] if as_json else [])
        + (["--no-peer"] if no_peer else [])
    )
    raise SystemExit(b.main(args))


@main.command()
@click.option(
    "-m", "--method", "methods", multiple=True, help="Method to tune (repeatable; default: all tunable)."
)
@click.option(
    "--budget",
    default=None,
    type=click.IntRange(min=1),
    help="Trials per method (default: 8 per search-space dimension).",
)
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Seed of the study.")
@click.option(
    "--mode",
    default="moment",
    show_default=True,
    type=click.Choice(["moment", "heading"]),
    help="Action mode the gains are for (heading: the set-point mode).",
)
@click.option(
    "-j", "--jobs", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel trials."
)
@click.option(
    "-o",
    "--out",
    "out",
    default="results/tuning",
    show_default=True,
    help="Output directory: each study's journal (a rerun resumes it) and its front and chosen "
    "point, METHOD[.heading].toml.",
)
@click.option(
    "--ship",
    is_flag=True,
    help="At the end, copy each result to policies/tuned/ (where the registry reads it): a "
    "developer's step in a source checkout, refused for an installed package.",
)
@click.option("-q", "--quiet", is_flag=True)
def tune(methods, budget, seed, mode, jobs, out, ship, quiet):
    """Tune gains and thresholds with a seeded multi-objective Optuna study (NSGA-II) on draws of
    the `train` distribution (same objectives, budget rule and choice rule for every method); the
    front and the chosen point go to OUT/METHOD[.heading].toml. Resumable."""
    from rich.progress import Progress

    from auv_marl.experiments.tune import SPACES, TRIALS_PER_DIMENSION
    from auv_marl.experiments.tune import tune as run_tune

    methods = methods or tuple(SPACES)
    for m in methods:
        if m not in SPACES:
            raise click.BadParameter(
                f"unknown method {m!r}; tunable methods: {', '.join(SPACES)}", param_hint="--method"
            )
    _out_dir(out)
    if ship:  # refused before the tuning, not after it
        from auv_marl.experiments.paths import refuse_installed
        from auv_marl.policies.registry import TUNED_DIR

        refuse_installed(TUNED_DIR, "--ship: the tuned parameters")
    for m in methods:
        total = budget or TRIALS_PER_DIMENSION * len(SPACES[m])
        with Progress(disable=quiet, transient=True) as progress:
            task = progress.add_task(f"tuning {m} ({mode})", total=total)
            res = run_tune(
                m,
                budget=budget,
                seed=seed,
                jobs=jobs,
                mode=mode,
                out_dir=out,
                progress=lambda task=task: progress.advance(task),
            )
        v, h = res["values"], res["heldout"]
        held = "failed" if h["failed"] else f"{100 * h['steady_rms_z1']:.2f} cm at {h['trigger_rate']:.1%}"
        click.echo(
            f"{m:<16} front of {len(res['front'])}; chosen trial {res['meta']['chosen_trial']}: steady |z1| "
            f"{100 * v['steady_rms_z1']:.2f} cm at {v['trigger_rate']:.1%} of steps (held-out draws: {held})"
        )
        if ship:
            from auv_marl.experiments.tune import ship as ship_tuned

            click.echo(f"shipped to {ship_tuned(out, m, mode)}")


@main.command()
@click.option(
    "-m",
    "--method",
    "method",
    required=True,
    type=click.Choice(_learned_names()),
    help="Learned method.",
)
@click.option(
    "--timesteps", required=True, type=click.IntRange(min=1), help="Agent-steps to train for, in all."
)
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("-o", "--out", "out", required=True, help="Output directory (model, normaliser, logs).")
@click.option("--resume", is_flag=True, help="Continue from the directory's last checkpoint.")
@click.option(
    "--checkpoint-every",
    default=180.0,
    show_default=True,
    type=click.FloatRange(min=0),
    help="Seconds between checkpoints (taken at rollout boundaries).",
)
@click.option(
    "--ship", is_flag=True, help="At the end, copy the policy to policies/trained/METHOD/ (the registry's)."
)
@click.option(
    "--trigger-price",
    type=_TRIGGER_PRICE,
    default=None,
    help="Train at this reward price per trigger instead of the scenario's (a number >= 0, or its label "
    "@triggerP; a point of the learned rule's own front; shipped to policies/trained/METHOD@triggerP/).",
)
@click.option("-q", "--quiet", is_flag=True)
def train(method, timesteps, seed, out, resume, checkpoint_every, ship, trigger_price, quiet):
    """Train a learned method with PPO on the `train` distribution (the env's reward, trigger cost
    included); checkpoints, CSV logs and a final evaluation with the scripted methods' metrics."""
    from rich.progress import Progress

    out_dir = _out_dir(out)
    if ship:  # refused before the training, not after it
        from auv_marl.experiments.paths import refuse_installed
        from auv_marl.policies.registry import trained_dir

        refuse_installed(trained_dir(method, trigger_price), f"--ship: the {method} policy")
    train_module = _training()
    with Progress(disable=quiet, transient=False) as progress:
        task = progress.add_task(method, total=timesteps)
        try:
            res = train_module.train(
                method,
                timesteps,
                seed,
                out_dir,
                resume=resume,
                checkpoint_s=checkpoint_every,
                progress=lambda n: progress.update(task, completed=n),
                trigger_price=trigger_price,
            )
        except ValueError as e:
            raise click.UsageError(str(e)) from e
    ev = res["evaluation"]
    if ship:
        click.echo(f"shipped to {train_module.ship(out_dir)}")
    click.echo(
        f"{method}: {res['done']} agent-steps in {res['wall_s']:.0f} s ({res['agent_steps_per_s']:.0f}/s); "
        f"{_evaluation_line(ev)}; wrote {out_dir}"
    )


def _training():
    """The training module, or the ``pip install`` line when its extra is missing."""
    try:
        from auv_marl.experiments import train
    except ImportError as e:  # stable-baselines3 or torch missing
        raise click.ClickException(
            f"{e}; install the training extra (torch's CPU build first): "
            "pip install torch==2.13.0 'auv-marl[sb3]'"
        ) from e
    return train


def _evaluation_line(ev: dict) -> str:
    return (
        f"{ev['scenario']} seed {ev['seed']}, {ev['duration']:g} s: steady |z1| RMS "
        f"{100 * ev['steady_rms_z1_norm']:.1f} cm, {100 * ev['trigger_fraction']:.1f} % of steps triggered, "
        f"{ev['collision_steps']} collision steps, return {ev['return']:.1f}"
    )


@main.command()
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option(
    "-s",
    "--scenario",
    "scenario",
    default=None,
    callback=lambda c, p, v: None if v is None else (_check_scenario(c, p, v), v)[1],
    help="Scenario preset or .toml path (default: the training's fixed evaluation, paper_wc1).",
)
@click.option("--seed", default=None, type=click.IntRange(min=0), help="Episode seed (default 0).")
@click.option(
    "--duration",
    default=None,
    type=click.FloatRange(min=0, min_open=True),
    help="Episode length, s (default 20).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the evaluation as JSON.")
@click.option(
    "--record",
    is_flag=True,
    help="Write the fixed evaluation into the folder's run.json, with the env semantics it ran "
    "under (after an env contract change; the training's own record is kept).",
)
def evaluate(directory, scenario, seed, duration, as_json, record):
    """Score a trained policy's folder (auv-marl train's output, or a shipped one) without shipping
    it: one episode with the scripted methods' metrics. Nothing in the folder is unpickled."""
    train_module = _training()
    if duration is not None and not math.isfinite(duration):
        raise click.BadParameter(f"{duration!r}: must be a finite number of seconds", param_hint="--duration")
    if record and (scenario, seed, duration) != (None, None, None):
        raise click.BadParameter("records the fixed evaluation only", param_hint="--record")
    try:
        res = (
            train_module.record_evaluation(directory)
            if record
            else train_module.evaluate(directory, scenario, seed, duration)
        )
    except ValueError as e:
        raise click.ClickException(str(e)) from e
    if as_json:
        from auv_marl.experiments.runner import dumps

        click.echo(dumps(res, indent=1))
    else:
        click.echo(f"{directory}: {_evaluation_line(res)}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
