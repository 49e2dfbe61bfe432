"""The Ray backend of sweeps: episodes as Ray tasks, results stored by the driver with the local
pool's atomic, digested storage; the same numbers as the local backend; a worker killed mid-task
(fault injection, not timing) is retried by Ray and nothing is lost or stored twice.

One local Ray cluster serves the whole module (and, with ``--dist loadgroup``, every test of the
``ray`` group runs in one xdist worker), bound to 127.0.0.1 with no dashboard."""

from __future__ import annotations

import json

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from auv_marl.experiments import faults  # noqa: E402
from auv_marl.experiments.sweep import RUN_LOG, Job, is_complete, sweep  # noqa: E402

pytestmark = [pytest.mark.routes, pytest.mark.xdist_group("ray")]

JOBS = [Job("paper_wc1", m, s, 1.0) for m in ("pd", "backstepping") for s in (0, 1)]


@pytest.fixture(scope="module")
def local_results(tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    records, ran = sweep(JOBS, d, workers=1)
    assert ran == len(JOBS)
    return d, {(r["method"], r["job"]["seed"]): r for r in records}


def _log(d):
    return [json.loads(x)["stem"] for x in (d / RUN_LOG).read_text().splitlines()]


def test_a_ray_sweep_gives_the_local_numbers_and_resumes(ray_cluster, local_results, tmp_path):
    local_dir, local = local_results
    records, ran = sweep(JOBS, tmp_path, workers=2, backend="ray")
    assert ran == len(JOBS) and all(is_complete(tmp_path, j) for j in JOBS)
    for r in records:
        ref = local[(r["method"], r["job"]["seed"])]
        assert r["metrics"] == ref["metrics"] and r["provenance"] == ref["provenance"]
        assert "ray_worker" in r
    for j in JOBS:  # the stored trajectories too, bit for bit
        with np.load(tmp_path / f"{j.stem}.npz") as a, np.load(local_dir / f"{j.stem}.npz") as b:
            for k in b.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert sorted(_log(tmp_path)) == sorted(j.stem for j in JOBS)  # one line each
    _, again = sweep(JOBS, tmp_path, workers=2, backend="ray")
    assert again == 0 and len(_log(tmp_path)) == len(JOBS)  # nothing repeated


def test_a_worker_killed_mid_task_is_retried_and_nothing_is_lost(
    ray_cluster, local_results, tmp_path, monkeypatch
):
    _, local = local_results
    counts = tmp_path / "counts"
    counts.mkdir()
    monkeypatch.setenv(faults.ENV_VAR, "ray_task:SIGKILL:self@2")  # the second task's worker dies
    monkeypatch.setenv(faults.DIR_VAR, str(counts))
    out = tmp_path / "runs"
    records, ran = sweep(JOBS, out, workers=2, backend="ray")
    fired = sorted(p.name for p in counts.iterdir())
    assert len(fired) == len(JOBS) + 1, fired  # one task ran twice: killed, then retried
    assert ran == len(JOBS) and sorted(_log(out)) == sorted(j.stem for j in JOBS)
    for r in records:
        assert r["metrics"] == local[(r["method"], r["job"]["seed"])]["metrics"]


def test_bad_backend_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        sweep(JOBS, tmp_path, backend="dask")
    with pytest.raises(ValueError, match="address"):
        sweep(JOBS, tmp_path, address="ray://x:10001")


def test_compare_on_ray_stops_on_sigterm_as_the_local_pool_does_and_then_resumes(tmp_path):
    """``ray.init`` installs its own SIGTERM handler; the sweep puts its own back. The signal
    comes from the fault injection right after the first task is submitted (no timing): the
    command stops with 143 and no traceback, nothing is half-stored, and the rerun completes."""
    from .test_experiments import ENV, cli, log_stems, tmp_files

    counts = tmp_path / "counts"
    counts.mkdir()
    env = {**ENV, faults.ENV_VAR: "submitted:SIGTERM:parent@1", faults.DIR_VAR: str(counts)}
    args = ("compare", "-s", "paper_wc1", "-m", "pd", "--seeds", 2, "--duration", 0.5, "-j", 1)
    out = tmp_path / "c"
    r = cli(*args, "--backend", "ray", "-o", out, env=env, timeout=300)
    assert r.returncode == 143 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert tmp_files(out) == []
    r = cli(*args, "--backend", "ray", "-o", out, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(log_stems(out / "runs")) == sorted({s for s in log_stems(out / "runs")})  # once each
    assert len(log_stems(out / "runs")) == 2
    r = cli(*args, "--address", "auto", "-o", out)
    assert r.returncode == 2 and "only with --backend ray" in r.stderr


def test_the_readmes_ray_snippets_run(tmp_path):
    from .test_packaging import run_route_snippets

    run_route_snippets("ray", tmp_path)
    assert (tmp_path / "results" / "ray-demo").is_dir()
