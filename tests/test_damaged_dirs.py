"""What a damaged output directory gets: a directory where a result file belongs (an npz, a JSON, the
lock file, the run log, ``tables.md``), a file where ``runs/`` belongs, or a directory still in use
by another sweep is a one-line error naming the path, exit 1, never a traceback; once the obstacle
is moved away the same command completes, with nothing lost or run twice."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner

from auv_marl.experiments.cli import main
from auv_marl.experiments.sweep import LOCK_FILE, RUN_LOG, Job


def _compare(out, seeds=2):
    r = CliRunner().invoke(
        main,
        [
            "compare",
            "-s",
            "paper_wc1",
            "-m",
            "pd",
            "--seeds",
            str(seeds),
            "--duration",
            "0.5",
            "-o",
            str(out),
            "-q",
        ],
    )
    return r


def _stem(seed):
    return Job("paper_wc1", "pd", seed, 0.5).stem


@pytest.mark.parametrize(
    "obstacle",
    ["npz", "json", "lock", "run log", "tables.md", "runs as a file"],
)
def test_an_obstacle_in_the_output_directory_is_a_message_and_a_rerun_completes(tmp_path, obstacle):
    out = tmp_path / "cmp"
    runs = out / "runs"
    runs.mkdir(parents=True)
    target = {
        "npz": runs / f"{_stem(1)}.npz",
        "json": runs / f"{_stem(1)}.json",
        "lock": runs / LOCK_FILE,
        "run log": runs / RUN_LOG,
        "tables.md": out / "tables.md",
        "runs as a file": runs,
    }[obstacle]
    if obstacle == "runs as a file":
        runs.rmdir()
        runs.write_text("not a directory")
    else:
        target.mkdir()
    r = _compare(out)
    assert r.exit_code == 1, (r.exit_code, r.output)
    assert "Traceback" not in r.output and str(target) in r.output, r.output
    if obstacle == "runs as a file":
        target.unlink()
    else:
        shutil.rmtree(target)
    again = _compare(out)
    assert again.exit_code == 0, again.output
    logged = [json.loads(line)["stem"] for line in (runs / RUN_LOG).read_text().splitlines()]
    assert sorted(logged) == sorted({_stem(0), _stem(1)}), "every result logged once"


def test_a_second_compare_on_a_directory_in_use_is_a_message(tmp_path):
    import fcntl
    import os

    out = tmp_path / "cmp"
    (out / "runs").mkdir(parents=True)
    fd = os.open(out / "runs" / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        r = _compare(out, seeds=1)
    finally:
        os.close(fd)
    assert r.exit_code == 1 and "another sweep" in r.output and "Traceback" not in r.output
    assert _compare(out, seeds=1).exit_code == 0
