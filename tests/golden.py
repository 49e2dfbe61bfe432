"""Golden trajectories: recorded episodes that catch silent numerical drift.

Regenerate after an intended change of the physics, the scenario presets or the env's semantics
with ``python -m tests.golden`` (from the repository root) and say why in the commit. It rewrites
the three files in ``tests/data`` and prints, per env run, whether its digests changed: a
regeneration that nothing moved leaves the files as they were, byte for byte (except the machine's
signature in the JSON, when regenerated elsewhere). ``python -m tests.golden --measure`` measures
the tolerance (:data:`TOLERANCE`) against the stored runs.

**The physics golden** (``golden_paper_wc2_pd_seed3.npz``): the true states of a closed-loop PD
episode, compared at 1e-8 as do-mpc's tests do (``tests/test_substeps.py``).

**The env goldens** (``golden_env.json`` and ``golden_env.npz``): the whole env interface
(observations, rewards, terminations, truncations, every info value) on every preset under random
actions and two scripted teams (:data:`ENV_DRIVERS`), :data:`ENV_STEPS` steps each. They pin the
env's semantics, random draws included, through refactors. The JSON holds per-step SHA-256 digests
(the fast check) and the machine they were recorded on (:func:`fp_signature`); the ``.npz`` holds
the trajectories themselves, from which the digests are recomputed bit for bit (tested), so that a
mismatch is reported as the first differing step, field and agent and the largest deviation.

Where the digests must match (:func:`comparison_mode`): where :func:`fp_signature` equals the
recorded one -- same architecture, numba and numpy versions, and numpy's elementary functions
rounding as they did there (numpy dispatches float64 ``arctan2``, ``exp``, ``log``, ``power`` to
SIMD code by CPU: on an x86-64 CPU without AVX-512 they differ in the last bit, measured). The CPU
name is recorded for information only; numba compiles the kernels without fast-math, so its code
rounds alike on every x86-64 CPU (measured: ``NUMBA_CPU_NAME=generic`` and ``haswell`` give the
same digests). Elsewhere the comparison is numerical (:data:`TOLERANCE`, measured: see
:data:`TOLERANCE`) and every discrete decision must be the same (:data:`ENV_DECISIONS`), except one
whose recorded margin is below :data:`MARGIN_FLOOR`: such a flip is legitimate, and the episodes
are compared up to it.

**The record format**, reusable for controller goldens (a method's observations, actions, trigger
decisions with causes and margins): a :class:`Trajectory` is named arrays on a fixed agent axis,
``(steps, agents, *shape)``, with the mask of the entries the episode returned, and the decisions'
margins (``(steps, agents, *shape)`` of the decision's field: how far the quantity the decision
thresholds was from its threshold). :class:`Recorder` builds one step by step;
:func:`save_trajectories` / :func:`load_trajectories` store them losslessly in one ``.npz``
(LZMA-compressed byte planes, each distinct array once: 2.6 MB for the 15 env runs, of which the
float32 observations are half); :func:`compare_trajectories` compares two, bit for bit or
numerically, and returns a :class:`Report` (the first differing step, field, agent and component,
and each differing field's largest deviation).
"""

from __future__ import annotations

import hashlib
import json
import platform
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

import auv_marl
from auv_marl.jit import kernel
from auv_marl.policies.registry import build

DATA = Path(__file__).with_name("data")
GOLDEN = DATA / "golden_paper_wc2_pd_seed3.npz"
STEPS, EVERY, SEED = 300, 10, 3


def record_pd_episode(scenario="paper_wc2", seed=SEED, steps=None):
    """Closed-loop PD episode: returns x0, held commands (T,N,6), tau_d (T,N,6), currents (T,3),
    and the true states (T+1,N,12)."""
    # moment mode: the recorded commands are the whole actuation (an open-loop replay of them is
    # the physics check; the heading autopilot has its own kernel test)
    sc = auv_marl.load_scenario(scenario).replace(action_mode="moment")
    env = auv_marl.parallel_env(sc, max_cycles=steps)
    team = build("pd", env.scenario, env.layout)  # the PD at its defaults, every step
    obs, _ = env.reset(seed=seed)
    team.reset(seed)
    xs, taus, tds, vcs = [env.true_states], [], [], []
    while env.agents:
        vcs.append(env.current_velocity)
        obs, _, _, _, info = env.step(team.act(obs))
        taus.append(np.stack([info[a]["tau"] for a in env.possible_agents]))
        tds.append(np.stack([info[a]["tau_d"] for a in env.possible_agents]))
        xs.append(env.true_states)
    return env, np.array(xs), np.array(taus), np.array(tds), np.array(vcs)


# ============================================================================ record format
@dataclass
class Trajectory:
    """One recorded episode on a fixed agent axis.

    ``fields[name]`` is ``(steps, agents, *shape)`` in the dtype the episode returned, in the order
    it returned them; ``live[k, i]`` says whether step ``k`` returned agent ``i`` (other entries are
    zeros); ``first[name]`` is the first step that has the field (a reset returns no reward).
    ``margins[name]``, for a decision field, is how far the decided quantity was from its threshold
    (``inf`` where nothing was decided)."""

    agents: tuple[str, ...]
    fields: dict[str, np.ndarray]
    live: np.ndarray
    first: dict[str, int] = field(default_factory=dict)
    margins: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.live.shape[0])

    def mask(self, name: str) -> np.ndarray:
        """(steps, agents) the entries of ``name`` the episode returned."""
        m = self.live.copy()
        m[: self.first.get(name, 0)] = False
        return m

    def copy(self) -> Trajectory:
        return Trajectory(
            self.agents,
            {k: v.copy() for k, v in self.fields.items()},
            self.live.copy(),
            dict(self.first),
            {k: v.copy() for k, v in self.margins.items()},
        )


class Recorder:
    """Builds a :class:`Trajectory` step by step: ``add(agents, values)`` with, for each field, one
    value per agent of ``agents`` (the agents this step returned, a subset of the recorder's)."""

    def __init__(self, agents: Sequence[str]):
        self.agents = tuple(agents)
        self._index = {a: i for i, a in enumerate(self.agents)}
        self._steps: list[tuple[list[int], dict]] = []
        self._margins: list[dict] = []

    def __len__(self) -> int:
        """Steps recorded so far (the index of the next one)."""
        return len(self._steps)

    def index(self, agent: str) -> int:
        return self._index[agent]

    def add(
        self, agents: Sequence[str], values: Mapping[str, Sequence], margins: Mapping[str, Sequence] = ()
    ):
        rows = [self._index[a] for a in agents]
        for name, vals in {**values, **dict(margins)}.items():
            if len(vals) != len(rows):
                raise ValueError(f"{name}: {len(vals)} values for {len(rows)} agents")
        self._steps.append((rows, {k: [np.asarray(v) for v in vals] for k, vals in values.items()}))
        self._margins.append(
            {k: [np.asarray(v, dtype=float) for v in vals] for k, vals in dict(margins).items()}
        )

    def finish(self) -> Trajectory:
        T, N = len(self._steps), len(self.agents)
        live = np.zeros((T, N), bool)
        fields, first, margins = {}, {}, {}
        for k, (rows, values) in enumerate(self._steps):
            live[k, rows] = True
            for name, vals in values.items():
                if name not in fields:
                    v0 = vals[0]
                    fields[name] = np.zeros((T, N, *v0.shape), v0.dtype)
                    first[name] = k
                arr = fields[name]
                for i, v in zip(rows, vals):
                    if v.dtype != arr.dtype or v.shape != arr.shape[2:]:
                        raise ValueError(
                            f"{name} at step {k}: {v.dtype}{v.shape}, earlier {arr.dtype}{arr.shape[2:]}"
                        )
                    arr[k, i] = v
            for name, vals in self._margins[k].items():
                if name not in margins:
                    margins[name] = np.full((T, N, *vals[0].shape), np.inf)
                for i, v in zip(rows, vals):
                    margins[name][k, i] = v
        # a field that appears late (a reward after the reset) takes its place in its step's order
        order: list[str] = []
        for _, values in self._steps:
            for j, name in enumerate(values):
                if name not in order:
                    order.insert(order.index(list(values)[j - 1]) + 1 if j else 0, name)
        fields = {name: fields[name] for name in order}
        return Trajectory(self.agents, fields, live, {k: v for k, v in first.items() if v}, margins)


def _planes(a: np.ndarray) -> np.ndarray:
    """The values' bytes as (itemsize, count) planes: the sign-and-exponent bytes of slowly varying
    floats repeat, so the compressor packs the planes tighter than the interleaved values."""
    a = np.ascontiguousarray(a)
    return a.reshape(-1).view(np.uint8).reshape(-1, a.dtype.itemsize).T.copy()


def _unplanes(p: np.ndarray, dtype, shape) -> np.ndarray:
    return np.ascontiguousarray(p.T).view(np.dtype(dtype)).reshape(shape)


def save_trajectories(path: Path, runs: Mapping[str, Trajectory]) -> None:
    """Every run's arrays, losslessly, in one ``.npz`` (LZMA-compressed members, which ``np.load``
    reads): each distinct array once, as byte planes, named by its digest (runs on one preset share
    their disturbance and clock); the layout in the member ``__meta__``."""
    import io
    import zipfile

    blobs, meta = {}, {}

    def put(a: np.ndarray) -> list:
        a = np.ascontiguousarray(a)
        name = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + a.tobytes()).hexdigest()[:20]
        blobs.setdefault(name, _planes(a))
        return [a.dtype.str, list(a.shape), name]

    for key, tr in runs.items():
        meta[key] = {
            "agents": list(tr.agents),
            "first": tr.first,
            "live": put(tr.live),
            "fields": {name: put(a) for name, a in tr.fields.items()},
            "margins": {name: put(a) for name, a in tr.margins.items()},
        }
    blobs["__meta__"] = np.array(json.dumps(meta))  # (json keeps the fields' order)
    with zipfile.ZipFile(path, "w") as zf:
        for name, a in blobs.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, a, allow_pickle=False)
            # a fixed date: the same runs give the same file, byte for byte
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, buf.getvalue(), compress_type=zipfile.ZIP_LZMA)


def load_trajectories(path: Path, keys: Iterable[str] | None = None) -> dict[str, Trajectory]:
    """The runs :func:`save_trajectories` stored (only ``keys``, when given)."""
    with np.load(path) as z:
        meta = json.loads(str(z["__meta__"]))

        def get(spec):
            dtype, shape, name = spec
            return _unplanes(z[name], dtype, tuple(shape))

        out = {}
        for key in meta if keys is None else keys:
            e = meta[key]
            out[key] = Trajectory(
                tuple(e["agents"]),
                {name: get(spec) for name, spec in e["fields"].items()},
                get(e["live"]),
                e["first"],
                {name: get(spec) for name, spec in e["margins"].items()},
            )
    return out


# ============================================================================ digests
def _header(a: np.ndarray) -> bytes:
    return str(a.dtype).encode() + str(a.shape).encode()


def digests(tr: Trajectory, names: Sequence[str]) -> dict:
    """``{"steps": [digest of step 0, of step 1, ...], "fields": {name: digest over the episode}}``
    of the fields ``names`` (in that order) and of the list of agents each step returned
    (``agents``, first): the first differing step, and which fields differ anywhere in the episode.

    A step's digest is the SHA-256 of each returned array's dtype, shape and bytes in turn (agents
    in order within a field), a field's the SHA-256 of its per-step digests."""
    per_field = {n: hashlib.sha256() for n in ("agents", *names)}
    headers = {n: _header(tr.fields[n][0, 0]) for n in names}  # (one dtype and shape per field)
    steps = []
    for k in range(tr.steps):
        rows = np.flatnonzero(tr.live[k]).tolist()
        step = hashlib.sha256()
        agents = np.array([tr.agents[i] for i in rows])
        chunks = {"agents": [_header(agents) + agents.tobytes()]}
        for n in names:
            if k >= tr.first.get(n, 0):
                a = tr.fields[n][k]
                chunks[n] = [headers[n] + a[i].tobytes() for i in rows]
        for n, parts in chunks.items():
            h = hashlib.sha256()
            for part in parts:
                h.update(part)
                step.update(part)
            per_field[n].update(h.hexdigest()[:16].encode())
        steps.append(step.hexdigest()[:16])
    return {"steps": steps, "fields": {n: h.hexdigest()[:16] for n, h in per_field.items()}}


# ============================================================================ comparison
@dataclass
class Deviation:
    """Where one field differs: its first differing entry (step, agent and, for an array field,
    component), and its largest deviation over the compared steps."""

    field: str
    step: int
    agent: str
    component: int | None
    got: object
    want: object
    entries: int
    """how many (step, agent) entries differ"""
    max_abs: float | None = None
    max_rel: float | None = None
    """the largest ``|got - want| / |want|`` (``inf`` where the golden is 0)"""
    max_at: tuple[int, str, int | None] | None = None
    """(step, agent, component) of the largest absolute deviation"""

    def where(self) -> str:
        c = "" if self.component is None else f"[{self.component}]"
        return f"step {self.step}, field {self.field}{c}, agent {self.agent}"

    def __str__(self) -> str:
        s = f"{self.where()}: got {self.got!r}, want {self.want!r} ({self.entries} entries differ"
        if self.max_abs is not None:
            k, a, c = self.max_at
            s += (
                f"; largest deviation {self.max_abs:.3g} absolute at step {k} {a}"
                f"{'' if c is None else f' [{c}]'}, {self.max_rel:.3g} relative at most"
            )
        return s + ")"


@dataclass
class Report:
    """What :func:`compare_trajectories` found; ``ok`` when nothing differs beyond what is allowed.
    :attr:`first` is the earliest differing entry (by step, then field in record order, then agent)."""

    exact: bool
    steps: int
    compared: int = 0
    """steps compared: all of them, or those before the first excused decision flip"""
    deviations: list[Deviation] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    excused: list[tuple[int, str, str, float]] = field(default_factory=list)
    """(step, field, agent, recorded margin) of each decision flip allowed by its small margin"""

    @property
    def ok(self) -> bool:
        return not self.deviations and not self.problems

    @property
    def first(self) -> Deviation | None:
        return self.deviations[0] if self.deviations else None

    def __str__(self) -> str:
        how = "bit for bit" if self.exact else "within the tolerance, every decision the same"
        lines = [f"compared {self.compared} of {self.steps} steps {how}: {'ok' if self.ok else 'DIFFERS'}"]
        f = self.first
        if f is not None:
            lines.append(f"first difference at {f.where()}: got {f.got!r}, want {f.want!r}")
            if f.max_abs is not None:
                lines.append(
                    f"largest deviation of {f.field}: {f.max_abs:.3g} absolute, {f.max_rel:.3g} relative"
                )
        lines += [f"  problem: {p}" for p in self.problems]
        lines += [f"  {d}" for d in self.deviations]
        lines += [
            f"  allowed: {name} flipped at step {k} ({agent}) where its recorded margin was {m:.3g}; "
            "compared up to that step"
            for k, name, agent, m in self.excused
        ]
        return "\n".join(lines)


def _components(a: np.ndarray) -> np.ndarray:
    """(steps, agents, components) view of a field."""
    return a.reshape(*a.shape[:2], -1)


def _differ(g: np.ndarray, w: np.ndarray, exact: bool, rtol: float, atol: float) -> np.ndarray:
    """(steps, agents, components) True where got and want differ: any bit when ``exact``, else
    beyond the tolerance for floats (NaN matches NaN, an infinity itself) and at all for the rest."""
    g, w = _components(g), _components(w)
    if exact:
        isz = g.dtype.itemsize
        return (
            np.ascontiguousarray(g).view(np.uint8).reshape(*g.shape, isz)
            != np.ascontiguousarray(w).view(np.uint8).reshape(*w.shape, isz)
        ).any(axis=-1)
    if w.dtype.kind == "f":
        with np.errstate(invalid="ignore", over="ignore"):
            close = np.abs(g - w) <= atol + rtol * np.abs(w)
        return ~(close | (g == w) | (np.isnan(g) & np.isnan(w)))
    return g != w


def _deviation(name, g, w, bad, agents, mask) -> Deviation:
    """The :class:`Deviation` of a field from its (steps, agents, components) ``bad`` entries."""
    scalar = g.ndim == 2
    g, w = _components(g), _components(w)
    k, i, c = np.argwhere(bad)[0]
    d = Deviation(
        name,
        int(k),
        agents[i],
        None if scalar else int(c),
        g[k, i, c].item(),
        w[k, i, c].item(),
        int(bad.any(axis=-1).sum()),
    )
    if w.dtype.kind == "f":
        m = np.broadcast_to(mask[..., None], g.shape)
        gf, wf = g.astype(float), w.astype(float)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            err = np.abs(gf - wf)
            err[(gf == wf) | (np.isnan(gf) & np.isnan(wf))] = 0.0
            err[np.isnan(err)] = np.inf
            err[~m] = 0.0
            rel = np.where(err == 0, 0.0, err / np.abs(wf))
        j = np.unravel_index(int(np.argmax(err)), err.shape)
        d.max_abs, d.max_rel = float(err[j]), float(rel.max())
        d.max_at = (int(j[0]), agents[j[1]], None if scalar else int(j[2]))
    return d


def compare_trajectories(
    got: Trajectory,
    want: Trajectory,
    *,
    exact: bool = True,
    rtol: float = 0.0,
    atol: float = 0.0,
    decisions: Sequence[str] = (),
    margin_floor: float = 0.0,
) -> Report:
    """Compare a trajectory with its golden, field by field, entry by entry.

    ``exact``: every entry's bytes must be equal. Otherwise floating fields must satisfy
    ``|got - want| <= atol + rtol |want|`` (NaN where NaN, the same infinities) and every other
    field (booleans, counts) must be equal. A ``decisions`` field (booleans) whose entry flipped
    where the golden's margin (``want.margins[name]``) is below ``margin_floor`` is allowed, and the
    comparison stops before the earliest such step: what follows is another, equally valid,
    episode. The live agents must be the same at every compared step."""
    rep = Report(exact=exact, steps=want.steps)
    if got.agents != want.agents:
        rep.problems.append(f"agents {list(got.agents)}, golden {list(want.agents)}")
        return rep
    names = []
    for n, w in want.fields.items():
        g = got.fields.get(n)
        if g is None:
            rep.problems.append(f"{n}: not recorded")
        elif (g.dtype, g.shape[2:], got.first.get(n, 0)) != (w.dtype, w.shape[2:], want.first.get(n, 0)):
            rep.problems.append(
                f"{n}: {g.dtype}{g.shape[2:]} from step {got.first.get(n, 0)}, golden "
                f"{w.dtype}{w.shape[2:]} from step {want.first.get(n, 0)}"
            )
        else:
            names.append(n)
    rep.problems += [f"{n}: not in the golden" for n in got.fields if n not in want.fields]
    T = min(got.steps, want.steps)
    horizon = T
    if not exact:
        for n in decisions:
            if n not in names or n not in want.margins:
                continue
            flip = _differ(got.fields[n][:T], want.fields[n][:T], False, 0, 0) & want.mask(n)[:T, :, None]
            small = flip & (_components(want.margins[n][:T]) < margin_floor)
            rep.excused += [
                (int(k), n, want.agents[i], float(_components(want.margins[n])[k, i, c]))
                for k, i, c in np.argwhere(small)
            ]
        rep.excused.sort()
        if rep.excused:
            horizon = rep.excused[0][0]
    live_bad = got.live[:horizon] != want.live[:horizon]
    if live_bad.any():
        horizon = int(np.argwhere(live_bad)[0][0])
        i = int(np.argwhere(live_bad[horizon])[0][0])
        rep.problems.append(
            f"step {horizon}: {want.agents[i]} {'live' if got.live[horizon, i] else 'ended'}, in the golden "
            f"{'live' if want.live[horizon, i] else 'ended'}"
        )
    elif got.steps != want.steps and horizon == T:
        rep.problems.append(f"{got.steps} steps, golden {want.steps}")
    rep.compared = horizon
    for n in names:
        g, w = got.fields[n][:horizon], want.fields[n][:horizon]
        mask = want.mask(n)[:horizon]
        bad = _differ(g, w, exact, rtol, atol) & mask[..., None]
        if bad.any():
            rep.deviations.append(_deviation(n, g, w, bad, want.agents, mask))
    order = {n: j for j, n in enumerate(names)}
    rep.deviations.sort(key=lambda d: (d.step, order[d.field], want.agents.index(d.agent)))
    return rep


# ============================================================================ where bits must match
def _probe_inputs() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2024)
    x = np.concatenate([rng.normal(size=4096) * 4.0, rng.uniform(-1e3, 1e3, 1024), rng.uniform(-1, 1, 1024)])
    y = np.concatenate([rng.normal(size=4096) * 4.0, rng.uniform(-1e3, 1e3, 1024), rng.uniform(-1, 1, 1024)])
    return x, y


@kernel
def _libm_probe(x, y, out):  # pragma: no cover (compiled)
    """The elementary functions the kernels call, as numba compiles them (one row each)."""
    for i in range(x.size):
        a, b = x[i], y[i]
        out[0, i] = np.sin(a)
        out[1, i] = np.cos(a)
        out[2, i] = np.arctan2(b, a)
        out[3, i] = np.exp(min(a, 30.0))
        out[4, i] = np.sqrt(abs(a))
        out[5, i] = np.tanh(a)
        out[6, i] = np.log(abs(a) + 1e-3)
        out[7, i] = np.tan(a)


@cache
def numeric_fingerprint() -> str:
    """A digest of how this machine rounds what the env computes: numpy's elementary functions
    (float64 and float32) on fixed inputs and the same functions compiled by numba (the kernels'
    libm calls). numpy picks their SIMD code by CPU at run time, so the same numpy version gives
    other last bits on another CPU (measured: an x86-64 without AVX-512, emulated with
    ``NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"``, moves ``arctan2``, ``exp``,
    ``log``, ``arctan``, ``power`` and the env goldens' heading reward)."""
    x, y = _probe_inputs()
    ax = np.abs(x) + 1e-3
    h = hashlib.sha256()
    for dt in (np.float64, np.float32):
        xs, ys, axs = x.astype(dt), y.astype(dt), ax.astype(dt)
        for f in (np.sin, np.cos, np.tan, np.arctan, np.tanh, np.sinh, np.cosh, np.exp, np.expm1):
            h.update(f(np.clip(xs, -30, 30)).tobytes())
        for f in (np.log, np.log1p, np.log2, np.log10, np.sqrt, np.cbrt):
            h.update(f(axs).tobytes())
        for f in (np.arcsin, np.arccos, np.arctanh):
            h.update(f(np.clip(xs, -0.99, 0.99)).tobytes())
        h.update(
            np.arctan2(ys, xs).tobytes()
            + np.hypot(ys, xs).tobytes()
            + np.power(axs, np.clip(ys, -3, 3)).tobytes()
        )
        h.update(np.mod(xs, dt(2 * np.pi)).tobytes())

    out = np.empty((8, x.size))
    _libm_probe(x, y, out)
    h.update(out.tobytes())
    return h.hexdigest()[:16]


def fp_signature() -> dict:
    """What decides the last bits of the env's floating point here (the keys that must equal the
    recorded ones for the bit-for-bit comparison), and for information the CPU and numpy's SIMD."""
    import numba

    try:
        import llvmlite.binding as llvm

        cpu = llvm.get_host_cpu_name()
    except Exception:  # pragma: no cover
        cpu = platform.processor()
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

        simd = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
    except Exception:  # pragma: no cover
        simd = []
    return {
        "arch": platform.machine(),
        "numba": numba.__version__,
        "numpy": np.__version__,
        "numeric_fingerprint": numeric_fingerprint(),
        "cpu": cpu,
        "numpy_simd": simd,
    }


EXACT_KEYS = ("arch", "numba", "numpy", "numeric_fingerprint")
"""The keys of :func:`fp_signature` that must equal the recorded ones for the bit-for-bit
comparison (``cpu`` and ``numpy_simd`` are for information)."""


def comparison_mode(recorded: Mapping, here: Mapping | None = None) -> tuple[bool, str]:
    """``(exact, why)``: bit for bit where the :data:`EXACT_KEYS` match, numerical elsewhere."""
    here = fp_signature() if here is None else here
    differ = [
        f"{k} {here.get(k)} (recorded {recorded.get(k)})"
        for k in EXACT_KEYS
        if here.get(k) != recorded.get(k)
    ]
    if not differ:
        return True, f"bit for bit: {', '.join(f'{k} {here[k]}' for k in EXACT_KEYS)} as recorded"
    return False, "within the tolerance, decisions identical: here " + "; ".join(differ)


# ============================================================================ env goldens
ENV_GOLDEN = DATA / "golden_env.json"
ENV_TRAJECTORIES = DATA / "golden_env.npz"
ENV_STEPS, ENV_SEED = 150, 7
ENV_DRIVERS = ("random", "pd", "etm_mpc")
ENV_DECISIONS = ("info.triggered", "info.collided", "done", "info.diverged")
"""The env's discrete decisions whose margins are recorded (see :func:`record_env_episode`)."""
ACTION = "action"
"""The field holding the driver's actions (not an env return: outside the digests)."""
TOLERANCE = {"rtol": 1e-6, "atol": 1e-9}
"""The numerical comparison away from the recording machine's signature, of the env driven open
loop by the recorded actions (:func:`check_env_run`). Measured on the stored runs with ``python -m
tests.golden --measure`` (the largest ``|got - want| / (atol + rtol |want|)`` over each of the 15
runs' float fields): another machine's rounding, modelled as every vehicle state nudged by +-1 ulp
at every step, uses at most 1e-4 of it, and a sustained nudge of 1e-12 relative per step 0.2, while
1e-10 per step fails every run (1.4 to 24 times over); a change of the physics by 1e-8 relative
(the plant's parameters, or the step) exceeds it 3.4 to 19 times in every run (1e-9: 0.3 to 1.7).
No decision moved under any of them. An x86-64 without AVX-512 (``NPY_DISABLE_CPU_FEATURES="X86_V4
AVX512_ICL AVX512_SPR"``) moves only the heading reward, by an ulp."""
MARGIN_FLOOR = 1e-9
"""A decision whose recorded margin is below this may flip off the recording machine."""


def step_fields(obs, rewards, terms, truncs, infos, agents) -> dict:
    """Everything the env returned at one step, as named lists of arrays (agents in order)."""
    from auv_marl import INFO_KEYS

    fields = {"obs": [obs[a] for a in agents]}
    if rewards is not None:
        fields["reward"] = [np.float64(rewards[a]) for a in agents]
        fields["done"] = [np.array([terms[a], truncs[a]]) for a in agents]
    for k in INFO_KEYS:
        fields[f"info.{k}"] = [np.asarray(infos[a][k]) for a in agents]
    return fields


def _divergence_margin(env) -> float:
    """How far the true states are from the bounds that declare an episode diverged (positions
    within the arena, speeds within V_BOUND); ``inf`` once diverged (the state was clipped)."""
    from auv_marl.core import V_BOUND

    if env.core.diverged[0]:
        return np.inf
    x = env.core.x[0]
    return float(min(env.scenario.arena - np.abs(x[:, :3]).max(), V_BOUND - np.abs(x[:, 6:]).max()))


def record_env_episode(
    scenario: str, driver: str, seed: int = ENV_SEED, steps: int = ENV_STEPS, replay: Trajectory | None = None
) -> Trajectory:
    """One env golden run: every field the env returned at reset and at each step, the driver's
    actions, and the margins of its decisions (:data:`ENV_DECISIONS`):

    - ``info.triggered``: ``|action[4]|`` (the env triggers on ``action[4] > 0``);
    - ``info.collided``: ``|clearance|`` (collided is ``clearance < 0``);
    - ``done``: [terminated: ``|clearance|`` where the scenario ends on a collision, else ``inf``;
      truncated: the divergence margin, ``inf`` at the time limit (an integer count)];
    - ``info.diverged``: the smallest distance of a true position to the arena's bound or of a
      speed to ``V_BOUND`` (``inf`` on and after the step it diverged: the state was clipped).
    """
    from auv_marl.policies.registry import make_team

    env = auv_marl.parallel_env(scenario, max_cycles=steps)
    obs, infos = env.reset(seed=seed)
    rec = Recorder(env.possible_agents)
    inf = [np.inf] * len(env.agents)
    rec.add(
        env.agents,
        step_fields(obs, None, None, None, infos, env.agents),
        {
            "info.triggered": inf,
            "info.collided": [abs(infos[a]["clearance"]) for a in env.agents],
            "info.diverged": [_divergence_margin(env)] * len(env.agents),
        },
    )
    team = None if driver == "random" or replay is not None else make_team(driver, env.scenario, env.layout)
    if team is not None:
        team.reset(seed)
    act_rng = np.random.default_rng(10_000 + seed)
    terminal = env.scenario.terminate_on_collision
    while env.agents:
        k = len(rec)
        if replay is not None:  # open loop: the recorded actions (zeros where it has none)
            known = k < replay.steps
            actions = {
                a: replay.fields[ACTION][min(k, replay.steps - 1), rec.index(a)] * known for a in env.agents
            }
        elif team is None:
            actions = {a: act_rng.uniform(-1, 1, 5).astype(np.float32) for a in env.agents}
        else:
            actions = {a: v for a, v in team.act(obs).items() if a in env.agents}
        live = list(env.agents)
        obs, rew, term, trunc, infos = env.step(actions)
        k_end = env.core.k[0] >= env.max_cycles
        div = _divergence_margin(env)
        values = step_fields(obs, rew, term, trunc, infos, live)
        values[ACTION] = [np.asarray(actions[a]) for a in live]
        clear = [abs(infos[a]["clearance"]) for a in live]
        margins = {
            "info.triggered": [abs(float(actions[a][4])) for a in live],
            "info.collided": clear,
            "done": [[c if terminal else np.inf, np.inf if k_end else div] for c in clear],
            "info.diverged": [div] * len(live),
        }
        rec.add(live, values, margins)
    return rec.finish()


def env_digests(tr: Trajectory) -> dict:
    """The digests of an env run (every field but the driver's actions)."""
    return digests(tr, [n for n in tr.fields if n != ACTION])


def record_env_goldens() -> dict[str, Trajectory]:
    from auv_marl.scenarios import PRESETS

    return {f"{s}/{d}": record_env_episode(s, d) for s in PRESETS for d in ENV_DRIVERS}


def compare_env_run(got: Trajectory, want: Trajectory, exact: bool) -> Report:
    """:func:`compare_trajectories` as the env goldens compare: bit for bit, or within
    :data:`TOLERANCE` with the decisions :data:`ENV_DECISIONS` the same above :data:`MARGIN_FLOOR`."""
    tol = {} if exact else TOLERANCE
    return compare_trajectories(
        got, want, exact=exact, decisions=ENV_DECISIONS, margin_floor=MARGIN_FLOOR, **tol
    )


def check_env_run(
    key: str, record: Mapping, golden: Trajectory | None = None
) -> tuple[Trajectory, Report | None]:
    """Run the env golden ``key`` here and compare it as :func:`comparison_mode` says for the
    recording machine in ``record`` (the JSON file's content): the run, and ``None`` if it matches,
    else the :class:`Report` that says where it moved. ``golden``: the stored run (read from
    :data:`ENV_TRAJECTORIES` when needed).

    Bit for bit, the closed loop runs and its digests are compared (the stored run is read only to
    report a difference). Numerically, the env is driven open loop by the stored actions (for the
    random driver they are the same draws anyway): another machine's last-bit differences now and
    then flip the rounding of a float32 observation, and a scripted team's gains amplify that one
    ulp to 1e-4 relative in its command (measured: up to 180 times the tolerance within 75 steps),
    which says nothing about the env. The teams get goldens of their own, replayed open loop too."""
    exact, _ = comparison_mode(record["recorded_on"])
    scenario, driver = key.split("/")

    def want() -> Trajectory:
        return golden if golden is not None else load_trajectories(ENV_TRAJECTORIES, [key])[key]

    if exact:
        got = record_env_episode(scenario, driver, steps=record.get("steps", ENV_STEPS))
        if env_digests(got) == {k: record["runs"][key][k] for k in ("steps", "fields")}:
            return got, None
        rep = compare_env_run(got, want(), exact=True)
        if rep.ok:  # the digests differ, yet the stored run matches: the two files disagree
            rep.problems.append("the digests differ from the JSON but not from the stored run: regenerate")
        return got, rep
    w = want()
    got = record_env_episode(scenario, driver, steps=record.get("steps", ENV_STEPS), replay=w)
    rep = compare_env_run(got, w, exact=False)
    return got, None if rep.ok else rep


def _used_tolerance(got: np.ndarray, want: np.ndarray, mask: np.ndarray) -> float:
    """The largest ``|got - want| / (atol + rtol |want|)`` of a float field (0 for the others)."""
    if want.dtype.kind != "f" or not mask.any():
        return 0.0
    g, w = got[mask].astype(float), want[mask].astype(float)
    return float((np.abs(g - w) / (TOLERANCE["atol"] + TOLERANCE["rtol"] * np.abs(w))).max())


def measure_tolerance(keys: Sequence[str] | None = None) -> dict[str, float]:
    """The worst, over the stored env runs replayed open loop, of ``|got - want| / (atol + rtol
    |want|)`` (:data:`TOLERANCE`) under perturbations: rounding-like nudges of the vehicle states
    and small changes of the physics. Also checks that every decision stays as recorded."""
    import auv_marl.dynamics as dyn

    runs = load_trajectories(ENV_TRAJECTORIES, keys)
    rk4 = dyn.rk4_batch
    rng = np.random.default_rng(0)

    def nudge(scale, ulp=False):
        def step(*a):
            out = rk4(*a)
            n = (
                rng.integers(-1, 2, a[-1].shape) * 2.0**-52
                if ulp
                else rng.uniform(-1, 1, a[-1].shape) * scale
            )
            a[-1][:] *= 1 + n
            return out

        return step

    def scaled(index, rel):
        def step(*a):
            a = list(a)
            a[index] = a[index] * (1 + rel)
            return rk4(*a)

        return step

    cases = {
        "states nudged by +-1 ulp per step": nudge(0, ulp=True),
        "states nudged by 1e-12 per step": nudge(1e-12),
        "states nudged by 1e-10 per step": nudge(1e-10),
        "plant parameters x (1 + 1e-9)": scaled(5, 1e-9),
        "plant parameters x (1 + 1e-8)": scaled(5, 1e-8),
        "step x (1 + 1e-8)": scaled(6, 1e-8),
    }
    worst = {}
    try:
        for name, fn in cases.items():
            dyn.rk4_batch = fn
            ratios, decided = [], True
            for key, want in runs.items():
                got = record_env_episode(*key.split("/"), replay=want)
                r = max(_used_tolerance(got.fields[n], w, want.mask(n)) for n, w in want.fields.items())
                ratios.append(r)
                decided &= all(np.array_equal(got.fields[n], want.fields[n]) for n in ENV_DECISIONS)
            worst[name] = max(ratios)
            print(
                f"{name:36s} {min(ratios):9.3g} to {max(ratios):9.3g} of the tolerance; decisions "
                f"{'as recorded' if decided else 'MOVED'}"
            )
    finally:
        dyn.rk4_batch = rk4
    return worst


def main(argv: Sequence[str] | None = None):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tests.golden", description=__doc__.split("\n")[0])
    ap.add_argument("--measure", action="store_true", help="measure the tolerance against the stored runs")
    if ap.parse_args(argv).measure:
        measure_tolerance()
        return
    _, xs, _, _, _ = record_pd_episode(steps=STEPS)
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, states=xs[::EVERY])
    print(f"wrote {GOLDEN} ({xs[::EVERY].shape})")
    old = json.loads(ENV_GOLDEN.read_text())["runs"] if ENV_GOLDEN.exists() else {}
    runs = record_env_goldens()
    record = {
        "format": 2,
        "recorded_on": fp_signature(),
        "steps": ENV_STEPS,
        "seed": ENV_SEED,
        "trajectories": ENV_TRAJECTORIES.name,
        "runs": {key: env_digests(tr) for key, tr in runs.items()},
    }
    for key, d in record["runs"].items():
        was = old.get(key)
        same = was is not None and was["steps"] == d["steps"] and was["fields"] == d["fields"]
        print(f"  {key}: {'digests unchanged' if same else 'NEW' if was is None else 'DIGESTS CHANGED'}")
    ENV_GOLDEN.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    save_trajectories(ENV_TRAJECTORIES, runs)
    for p in (ENV_GOLDEN, ENV_TRAJECTORIES):
        print(f"wrote {p} ({p.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
