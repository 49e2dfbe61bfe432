"""Randomised scenario fuzz (``make fuzz``; not part of the suite: ``tests/test_bad_input.py`` runs
a small fixed slice of it).

Each case mutates one of the preset files in ``auv_marl/scenario_files/`` (1-3 mutations: wrong
types, huge, tiny, negative and non-finite numbers, deep nesting, unknown and missing keys, long
strings, huge arrays, random bytes, truncation, small sane perturbations) and checks that loading
it is either a ``ScenarioError`` or a sane scenario: one that loads and that ``FormationEnv``
resets and steps a few steps without error, observations within the observation space and
rewards finite. A case runs in a worker process and may take at most ``--timeout`` seconds (5):
a slower one is a failure, and one that does not answer is killed and reported.

    python -m tests.fuzz_scenarios --cases 500 --seed 0

prints the outcome counts (ScenarioError / sane / failures / slowest case) and exits 1 if any
case failed. ``--only N`` reruns case N and prints its traceback; ``--keep DIR`` keeps the files.
"""

from __future__ import annotations

import argparse
import copy
import math
import multiprocessing as mp
import random
import re
import sys
import tempfile
import time
import tomllib
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

PRESET_DIR = Path(__file__).resolve().parents[1] / "auv_marl" / "scenario_files"
PRESETS = ("paper_wc1", "paper_wc2", "obstacles", "cluttered", "tuning")
TIMEOUT = 5.0
STEPS = 3

# ------------------------------------------------------------------ generation
_DEEP = "@@deep:{}@@"  # placeholders swapped into the TOML text (tomli_w cannot write these)
_BIGINT = "@@bigint:{}@@"


def _nodes(data, path=()):
    """Every (path, value) under a TOML value, tables and arrays included (not the root)."""
    if isinstance(data, dict):
        items = data.items()
    elif isinstance(data, list):
        items = enumerate(data)
    else:
        return
    for k, v in items:
        yield path + (k,), v
        yield from _nodes(v, path + (k,))


def _parent(data, path):
    node = data
    for k in path[:-1]:
        node = node[k]
    return node


def _set(data, path, value):
    _parent(data, path)[path[-1]] = value


def _leaves(data):
    return [(p, v) for p, v in _nodes(data) if not isinstance(v, (dict, list))]


def _pick(rng, data, leaves_only=True):
    cands = _leaves(data) if leaves_only else list(_nodes(data))
    return rng.choice(cands) if cands else None


HUGE = [10**20, 2**63, 2**64, 10**308, 10**309, 10**400, 1e308, -1e308, 1.7e308, 10**6, 10**9]
TINY = [1e-320, 5e-324, 1e-300, 1e-9, 0, 0.0, -0.0]
NONFINITE = [math.nan, math.inf, -math.inf]


def _wrong_type(rng, value):
    options = ["text", True, False, [1.0, 2.0], {"a": 1}, 3, 2.5, [], {}, "", [[0.0, 0.0, 0.0]]]
    options = [o for o in options if type(o) is not type(value)]
    return copy.deepcopy(rng.choice(options))


def _mutate(rng: random.Random, data: dict, log: list) -> dict:
    kind = rng.choice(
        [
            "wrong_type",
            "huge",
            "tiny",
            "negative",
            "nonfinite",
            "deep",
            "unknown_key",
            "missing_key",
            "long_string",
            "huge_array",
            "perturb",
            "perturb",
            "bigint",
            "more_agents",
        ]
    )
    target = _pick(rng, data, leaves_only=kind not in ("missing_key", "deep", "huge_array"))
    if target is None:
        return data
    path, value = target
    where = ".".join(map(str, path))
    if kind == "wrong_type":
        _set(data, path, _wrong_type(rng, value))
    elif kind == "huge":
        _set(data, path, rng.choice(HUGE))
    elif kind == "tiny":
        _set(data, path, rng.choice(TINY))
    elif kind == "negative":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            _set(data, path, -value if value else -1)
        else:
            _set(data, path, -1)
    elif kind == "nonfinite":
        _set(data, path, rng.choice(NONFINITE))
    elif kind == "deep":
        _set(data, path, _DEEP.format(rng.choice([10, 40, 200, 900, 5000])))
    elif kind == "unknown_key":
        tables = [p for p, v in _nodes(data) if isinstance(v, dict)]
        table = _get(data, rng.choice(tables)) if tables and rng.random() < 0.7 else data
        table[f"bogus_{rng.randrange(1000)}"] = rng.choice([1, "x", 2.0, [1], {"y": 1}])
        where = "(a table)"
    elif kind == "missing_key":
        parent = _parent(data, path)
        del parent[path[-1]]
    elif kind == "long_string":
        _set(data, path, rng.choice(["x", "é", "\x00", "[", "\\"]) * rng.choice([10**3, 10**5, 10**6]))
    elif kind == "huge_array":
        n = rng.choice([10**3, 10**4, 10**5])
        item = rng.choice([0.0, 1.0, [0.0, 0.0, 0.0]])  # n distinct copies (a shared one, mutated
        _set(data, path, [copy.copy(item) for _ in range(n)])  # again, would nest n x n)
    elif kind == "perturb":
        if isinstance(value, float):
            _set(data, path, value * rng.uniform(0.5, 2.0))
        elif isinstance(value, int) and not isinstance(value, bool):
            _set(data, path, value + rng.choice([-1, 1, 2]))
        elif isinstance(value, bool):
            _set(data, path, not value)
    elif kind == "bigint":
        _set(data, path, _BIGINT.format(rng.choice([400, 4300, 5000])))
    elif kind == "more_agents":
        extra = rng.choice([1, 5, 50, 300])
        init, form = data.setdefault("initial", {}), data.setdefault("formation", {})
        pos, off = init.get("positions"), form.get("offsets")
        if isinstance(pos, list) and isinstance(off, list) and pos:
            for i in range(extra):
                pos.append([-3.0 - 2.0 * (i % 20), 2.0 * (i // 20), 5.0])
                off.append([-3.0 - 2.0 * (i % 20), 2.0 * (i // 20), 0.0])
            if isinstance(init.get("headings"), list):
                init["headings"] += [0.0] * extra
        where = f"+{extra} agents"
    log.append(f"{kind}@{where}")
    return data


def _get(data, path):
    node = data
    for k in path:
        node = node[k]
    return node


def _text(data: dict) -> str:
    text = tomli_w.dumps(data)
    # the placeholders: arrays too deep for tomli_w, integers beyond Python's str limit
    out, i = [], 0
    while True:
        j = text.find('"@@', i)
        if j < 0:
            out.append(text[i:])
            break
        k = text.index('@@"', j + 3)
        what, n = text[j + 3 : k].split(":")
        n = int(n)
        out += [text[i:j], "[" * n + "0.0" + "]" * n if what == "deep" else "1" + "0" * n]
        i = k + 3
    return "".join(out)


def generate(seed: int, case: int) -> tuple[bytes, list[str]]:
    """Case ``case`` of the fuzz run ``seed``: the file's bytes and what was done to it."""
    rng = random.Random(f"{seed}:{case}")
    preset = rng.choice(PRESETS)
    log = [preset]
    data = tomllib.loads((PRESET_DIR / f"{preset}.toml").read_text())
    for _ in range(rng.choice([1, 1, 2, 3])):
        try:
            data = _mutate(rng, data, log)
        except (IndexError, KeyError, TypeError, ValueError):  # a mutation that does not apply
            continue
    try:
        raw = _text(data).encode("utf-8")
    except (ValueError, TypeError, RecursionError) as e:  # tomli_w refuses (e.g. a NUL in a key)
        log.append(f"unwritable:{type(e).__name__}")
        raw = tomli_w.dumps({"name": "x"}).encode()
    r = rng.random()
    if r < 0.05:
        raw = bytes(rng.randrange(256) for _ in range(rng.choice([1, 64, 4096])))
        log.append("random_bytes")
    elif r < 0.10:
        at = rng.randrange(len(raw) + 1)
        raw = raw[:at] + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16))) + raw[at:]
        log.append("bytes_inserted")
    elif r < 0.13:
        raw = raw[: rng.randrange(len(raw) + 1)]
        log.append("truncated")
    return raw, log


# ------------------------------------------------------------------ one case
def check_file(path: str, seed: int) -> tuple[str, str]:
    """("scenario_error" | "sane" | "failure", detail) for one file (in the worker)."""
    import numpy as np

    import auv_marl
    from auv_marl.scenarios import ScenarioError, load_scenario

    try:
        sc = load_scenario(path)
    except ScenarioError as e:
        msg = str(e)
        if len(msg) > 2000:
            return "failure", f"ScenarioError message of {len(msg)} characters"
        return "scenario_error", msg[:200]
    except BaseException as e:  # noqa: BLE001 - anything else is the finding
        return "failure", "load: " + "".join(traceback.format_exception_only(e)).strip()[:2000]
    try:
        env = auv_marl.parallel_env(sc)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for k in range(STEPS + 1):
            for a, o in obs.items():
                if not env.observation_space(a).contains(o):
                    return "failure", f"step {k}: observation of {a} outside its space"
            if not env.agents:
                break
            acts = {a: rng.uniform(-1, 1, 5).astype(np.float32) for a in env.agents}
            obs, rew, *_ = env.step(acts)
            bad = [a for a, r in rew.items() if not math.isfinite(r)]
            if bad:
                return "failure", f"step {k}: non-finite reward for {bad[0]}: {rew[bad[0]]}"
    except BaseException as e:  # noqa: BLE001
        return "failure", "env: " + "".join(traceback.format_exception(e))[-2000:]
    return "sane", f"{sc.n_agents} agents"


def _worker(conn) -> None:
    import warnings

    warnings.simplefilter("ignore")  # numpy's overflow warnings on absurd but accepted values
    check_file(str(PRESET_DIR / "cluttered.toml"), 0)  # warm up: imports, compiled kernels
    conn.send("ready")
    while True:
        job = conn.recv()
        if job is None:
            return
        case, path, seed = job
        t0 = time.perf_counter()
        outcome, detail = check_file(path, seed)
        conn.send((case, outcome, detail, time.perf_counter() - t0))


class _Worker:
    def __init__(self):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        if not self.conn.poll(300) or self.conn.recv() != "ready":
            raise RuntimeError("fuzz worker did not start")

    def run(self, case: int, path: str, seed: int, timeout: float):
        self.conn.send((case, path, seed))
        if not self.conn.poll(timeout + 1.0):  # +1 s for the pipe; the worker times the case itself
            return None
        try:
            return self.conn.recv()
        except EOFError:
            return "crashed"

    def stop(self, kill: bool = False) -> None:
        if kill:
            self.proc.kill()  # this worker's own pid only
        else:
            try:
                self.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


@dataclass
class Result:
    counts: dict = field(default_factory=lambda: {"scenario_error": 0, "sane": 0, "failure": 0})
    failures: list = field(default_factory=list)
    slowest: tuple = (0.0, -1)
    errors: dict = field(default_factory=dict)

    def summary(self) -> str:
        c = self.counts
        return (
            f"{sum(c.values())} cases: ScenarioError {c['scenario_error']}, sane {c['sane']}, "
            f"failures {c['failure']}; slowest case {self.slowest[0]:.2f} s (case {self.slowest[1]})"
        )


def run(cases: int, seed: int = 0, timeout: float = TIMEOUT, keep: Path | None = None, progress=None):
    """Run cases 0..cases-1 of fuzz run ``seed``; returns a :class:`Result`."""
    res = Result()
    worker = _Worker()
    try:
        with tempfile.TemporaryDirectory(prefix="auv-marl-fuzz-") as tmp:
            folder = keep or Path(tmp)
            folder.mkdir(parents=True, exist_ok=True)
            for case in range(cases):
                raw, log = generate(seed, case)
                path = folder / f"case{case:04d}.toml"
                path.write_bytes(raw)
                got = worker.run(case, str(path), seed, timeout)
                if got is None or got == "crashed":
                    worker.stop(kill=True)
                    worker = _Worker()
                    what = f"no answer within {timeout:g} s (killed)" if got is None else "worker crashed"
                    outcome, detail, elapsed = "failure", what, math.inf
                else:
                    _, outcome, detail, elapsed = got
                    if elapsed > timeout:
                        outcome, detail = "failure", f"took {elapsed:.2f} s (> {timeout:g} s): {detail}"
                res.counts[outcome] += 1
                if outcome == "failure":
                    res.failures.append((case, log, detail))
                if outcome == "scenario_error":  # counted by key (file-level errors as one)
                    key = re.sub(r"\[\d+\]", "[i]", detail.split(":")[0].split(" ")[0])
                    if key.startswith(("/", "scenario file")):
                        why = re.search(
                            r"(not valid TOML|not UTF-8|nested too deeply|larger than|cannot be read)", detail
                        )
                        key = f"<the file>: {why.group(1) if why else '?'}"
                    res.errors[key] = res.errors.get(key, 0) + 1
                if elapsed > res.slowest[0]:
                    res.slowest = (elapsed, case)
                if progress:
                    progress(case, outcome, elapsed, log, detail)
    finally:
        worker.stop()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds per case (5)")
    ap.add_argument("--only", type=int, help="run this one case in-process and print its outcome")
    ap.add_argument("--keep", type=Path, help="write the generated files here")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per case")
    args = ap.parse_args(argv)
    if args.only is not None:
        raw, log = generate(args.seed, args.only)
        with tempfile.NamedTemporaryFile(suffix=".toml", delete=False) as f:
            f.write(raw)
        print(log, len(raw), "bytes ->", f.name)
        t0 = time.perf_counter()
        print(*check_file(f.name, args.seed), f"({time.perf_counter() - t0:.2f} s)", sep="\n")
        return 0

    def progress(case, outcome, elapsed, log, detail):
        if args.verbose or outcome == "failure":
            print(f"case {case:4d} {outcome:14s} {elapsed:6.2f} s  {' '.join(log)}  {detail[:160]!r}")
            sys.stdout.flush()

    t0 = time.monotonic()
    res = run(args.cases, args.seed, args.timeout, args.keep, progress)
    print(res.summary(), f"in {time.monotonic() - t0:.0f} s")
    print("ScenarioErrors by key, the most frequent:")
    for key, n in sorted(res.errors.items(), key=lambda kv: -kv[1])[:12]:
        print(f"  {n:4d} x {key}")
    for case, log, detail in res.failures:
        print(f"FAILED case {case}: {' '.join(log)}\n  {detail}")
    return 1 if res.failures else 0


if __name__ == "__main__":
    sys.exit(main())
