"""The Ray backend of sweeps: episodes as Ray tasks, results stored by the driver with the local
pool's atomic, digested storage; the same numbers as the local backend; a worker killed mid-task
(fault injection, not timing) is retried by Ray and nothing is lost or stored twice.

One local Ray cluster serves the whole module (and, with ``--dist loadgroup``, every test of the
``ray`` group runs in one xdist worker), listening on 127.0.0.1 only (checked as it starts) with no
dashboard. The local Ray's listeners, its refusal to run on the network and the bounded connection
to an address are tested in child processes, each with its own Ray."""

from __future__ import annotations

import json
import os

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


def test_an_address_is_refused_where_ray_already_runs_in_the_process(ray_cluster, tmp_path):
    """With Ray initialised here, an address would be ignored (the sweep runs on the connection
    there is): refused, naming it, before any episode runs."""
    from auv_marl.experiments.sweep import RayUnreachable

    with pytest.raises(RayUnreachable, match="already initialised.*'127.0.0.1:1'"):
        sweep(JOBS, tmp_path, backend="ray", address="127.0.0.1:1")
    assert not (tmp_path / RUN_LOG).exists() and not list(tmp_path.glob("*.npz"))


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


# A local Ray started in a child process (this process may hold the module's shared cluster), its
# listening sockets listed there from /proc (independently of the sweep's own psutil listing): the
# TCP sockets in LISTEN and the unconnected UDP ones of the child and its descendants. It prints
# one JSON object: the listing while Ray runs, or the refusal, the listing Ray had when the
# refusal shut it down, and the Ray processes left afterwards (polled, generously bounded).
LISTENERS_SCRIPT = r"""
import contextlib, ipaddress, json, os, sys, time
import ray
from auv_marl.experiments import sweep as S

def descendants(root):
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                state, ppid = open(f"/proc/{d}/stat").read().rpartition(")")[2].split()[:2]
            except (OSError, ValueError):
                continue
            if state != "Z":
                kids.setdefault(int(ppid), []).append(int(d))
    out, todo = [], [root]
    while todo:
        out.append(todo.pop())
        todo += kids.get(out[-1], [])
    return out

def sockets():
    socks = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in open(f"/proc/net/{proto}").read().splitlines()[1:]:
            f = line.split()
            listening = f[3] == "0A" if proto.startswith("tcp") else f[3] == "07" and f[2].endswith(":0000")
            if listening:
                ip, port = f[1].split(":")
                b = bytes.fromhex(ip)
                b = b"".join(b[i : i + 4][::-1] for i in range(0, len(b), 4))
                socks[f[9]] = (proto[:3].upper(), str(ipaddress.ip_address(b)), int(port, 16))
    return socks

def listeners(root):
    socks, found = sockets(), set()
    for pid in descendants(root):
        try:
            comm = open(f"/proc/{pid}/comm").read().strip()
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:  # gone meanwhile
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:  # closed meanwhile (in this process: the fd listdir used)
                continue
            if link.startswith("socket:[") and link[8:-1] in socks:
                found.add((comm, pid, *socks[link[8:-1]]))
    return sorted(found)

if sys.argv[1] == "as-ray-binds-it":  # the sweep's loopback measure off: Ray's own choice
    S._loopback_node_ip = contextlib.nullcontext
seen, real_shutdown = {}, ray.shutdown
def shutdown(*a, **k):
    seen.setdefault("at_shutdown", listeners(os.getpid()))
    return real_shutdown(*a, **k)
ray.shutdown = shutdown
result = {}
try:
    S.start_local_ray(2)
    result["listeners"] = listeners(os.getpid())
    real_shutdown()
except S.RayListensOnNetwork as e:
    result.update(refused=str(e), exposed=e.listeners, initialized=ray.is_initialized(), **seen)
deadline = time.monotonic() + 60
while len(descendants(os.getpid())) > 1 and time.monotonic() < deadline:
    time.sleep(0.1)
result["left"] = descendants(os.getpid())[1:]
print(json.dumps(result))
"""


def _listeners_run(mode: str) -> dict:
    import subprocess
    import sys

    from .test_experiments import ENV

    r = subprocess.run(
        [sys.executable, "-c", LISTENERS_SCRIPT, mode], env=ENV, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _loopback(ip: str) -> bool:
    import ipaddress

    a = ipaddress.ip_address(ip)
    return (a.ipv4_mapped or a).is_loopback if a.version == 6 else a.is_loopback


def _check_refusal(res: dict) -> None:
    """The refusal names every non-loopback listener it found (service and address), each one is
    in the independent /proc listing taken as Ray was shut down, and Ray is down, nothing left."""
    exposed = res["exposed"]
    assert exposed and not res["initialized"] and res["left"] == [], res
    at_shutdown = {(pid, ip, port) for _, pid, _, ip, port in res["at_shutdown"] if not _loopback(ip)}
    for service, pid, proto, addr in exposed:
        assert f"{service} (pid {pid}) on {addr} ({proto}" in res["refused"]
        ip, _, port = addr.rpartition(":")
        assert (pid, ip.strip("[]"), int(port)) in at_shutdown, (addr, at_shutdown)
    assert {"gcs_server", "raylet"} <= {s for s, *_ in exposed}, exposed
    assert "--ray-allow-network" in res["refused"]


def test_the_local_ray_listens_on_loopback_only_or_refuses_to_start():
    """Every socket the local Ray listens on (GCS, raylet, agents, the worker of its first task,
    the driver), listed from /proc: all on 127.0.0.1/::1, or else the start was refused, naming
    them. Ray 2.61 here: all loopback (the node address kept at 127.0.0.1)."""
    res = _listeners_run("as-shipped")
    if "refused" in res:
        _check_refusal(res)
        return
    listening = res["listeners"]
    assert all(_loopback(ip) for *_, ip, _ in listening), listening
    names = {comm for comm, *_ in listening}
    assert {"gcs_server", "raylet", "ray::IDLE"} <= names, names  # ray::IDLE: a worker
    assert res["left"] == [], res


def test_a_local_ray_that_would_listen_on_the_network_is_refused_and_shut_down():
    """The sweep's loopback measure switched off, Ray binds as it chooses (Ray 2.61: the GCS, the
    raylet, the workers and the driver on every interface, the runtime-env agent on the external
    address): the start is refused and the refusal names them. On a machine whose only address
    is loopback it runs instead, all on loopback."""
    res = _listeners_run("as-ray-binds-it")
    if "refused" not in res:  # no network address here: Ray's choice is loopback too
        assert all(_loopback(ip) for *_, ip, _ in res["listeners"]), res
        return
    _check_refusal(res)


def test_a_refused_sweep_runs_no_job_and_with_allow_network_it_runs(tmp_path):
    """The listener check made to find a raylet on every interface: the sweep is refused before
    any job was submitted (the fault-injection counter counts the submissions: none); with
    ``allow_network=True`` (``--ray-allow-network``) the same sweep runs, the check not made."""
    from .test_experiments import ENV, log_stems

    counts = tmp_path / "counts"
    counts.mkdir()
    script = f"""
import json, sys
from auv_marl.experiments import sweep as S

def refuse(before=()):
    return [("raylet", 1, "TCP", "[::]:1")]  # as if the raylet listened on every interface

S._ray_listeners = refuse
jobs = [S.Job("paper_wc1", "pd", 0, 0.5)]
try:
    S.sweep(jobs, sys.argv[1], workers=1, backend="ray")
    refused = None
except S.RayListensOnNetwork as e:
    refused = str(e)
import os
submitted = len(os.listdir({str(counts)!r}))
S._ray_listeners = None  # not called with allow_network
_, ran = S.sweep(jobs, sys.argv[1], workers=1, backend="ray", allow_network=True)
print(json.dumps(dict(refused=refused, submitted=submitted, ran=ran)))
"""
    import subprocess
    import sys

    env = {**ENV, faults.ENV_VAR: "submitted:SIGKILL:self@1000", faults.DIR_VAR: str(counts)}
    out = tmp_path / "runs"
    r = subprocess.run(
        [sys.executable, "-c", script, str(out)], env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert "raylet (pid 1) on [::]:1 (TCP, every interface)" in res["refused"], res
    assert res["submitted"] == 0 and res["ran"] == 1, res
    assert log_stems(out) == [Job("paper_wc1", "pd", 0, 0.5).stem]


def test_the_clis_ray_allow_network_reaches_the_sweep_and_is_only_for_the_local_ray(tmp_path, monkeypatch):
    """``--ray-allow-network`` on compare and reproduce is the sweep's ``allow_network`` (the
    sweep stubbed: it records its arguments, then refuses as a local Ray on the network would;
    the command ends with the message, no traceback); without ``--backend ray``, or with an
    ``--address``, it is a usage error."""
    from click.testing import CliRunner

    from auv_marl.experiments import cli, reproduce
    from auv_marl.experiments import sweep as sweep_mod

    calls = []

    def stub(*args, **kwargs):
        calls.append(kwargs)
        raise sweep_mod.RayListensOnNetwork("the local Ray listens beyond this machine: raylet", [])

    monkeypatch.setattr(sweep_mod, "sweep", stub)
    monkeypatch.setattr(reproduce, "sweep", stub)
    run = CliRunner().invoke
    compare = ["compare", "-s", "paper_wc1", "-m", "pd", "--seeds", "1", "-o", str(tmp_path / "c")]
    for argv in (compare, ["reproduce", "--quick", "-o", str(tmp_path / "r")]):
        for flag, allowed in (([], False), (["--ray-allow-network"], True)):
            r = run(cli.main, [*argv, "--backend", "ray", *flag])
            assert r.exit_code == 1 and "Error: the local Ray listens beyond" in r.output, r.output
            assert calls[-1]["allow_network"] is allowed and calls[-1]["backend"] == "ray"
            assert isinstance(r.exception, SystemExit)  # click's message, not a traceback
        for bad in (
            ["--ray-allow-network"],
            ["--backend", "ray", "--address", "auto", "--ray-allow-network"],
        ):
            n = len(calls)
            r = run(cli.main, [*argv, *bad])
            assert r.exit_code == 2 and "--ray-allow-network" in r.output and len(calls) == n, r.output


def test_an_address_where_no_ray_answers_fails_fast_with_a_clear_message(tmp_path, monkeypatch, request):
    """A port on 127.0.0.1 nobody listens on (bound, never listening), as a GCS address and as a Ray
    Client address: the command ends with a message naming the address and what to check, no
    traceback, well within a minute (Ray alone retried for many minutes)."""
    import socket
    import time

    from .test_experiments import cli

    # the port stays bound (never listening) for the whole test: a connection to it is refused, and
    # no other process (another test's Ray, whose workers bind ephemeral ports) can take it meanwhile
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    port = held.getsockname()[1]
    request.addfinalizer(held.close)
    args = ("compare", "-s", "paper_wc1", "-m", "pd", "--seeds", 1, "--duration", 0.5, "-o", tmp_path)
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        t0 = time.monotonic()
        # a process of its own: in this one another test's module may have Ray initialised already
        r = cli(*args, "--backend", "ray", "--address", address, env=dict(os.environ), timeout=120)
        assert time.monotonic() - t0 < 60
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
        assert f"no Ray cluster answers at {address!r}" in r.stderr and "ray status" in r.stderr
    assert not (tmp_path / "runs" / RUN_LOG).exists()
    # 'auto' is probed where Ray resolves it (here RAY_ADDRESS); the error is a ConnectionError too
    from auv_marl.experiments.sweep import RayUnreachable, connect_ray, ray_target

    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    with pytest.raises(RayUnreachable, match=rf"at 'auto' \(Ray connects to it as .*:{port}\)") as e:
        connect_ray("auto")
    assert isinstance(e.value, ConnectionError)
    assert ray_target("ray://head") == ("head", 10001)  # Ray Client's default port
    assert ray_target("ray://[::1]:10001") == ("::1", 10001)
