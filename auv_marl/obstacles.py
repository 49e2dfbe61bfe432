"""Static obstacles: spheres and vertical cylinders (pillars from seabed to surface).

Geometry is in the NED frame (x north, y east, z down), in metres. `Sphere` and
`Cylinder` are the plain records read from scenario files; `ObstacleSet` packs them
into arrays, and the module functions evaluate them vectorised over any leading axes
of ``points`` (shape ``(..., 3)``), with one trailing entry per obstacle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Union

import numpy as np

from .layout import POSITION_BOUND
from .validation import integer, number, vector

SPHERE = 0
"""`ObstacleSet.kind` code of a sphere."""
CYLINDER = 1
"""`ObstacleSet.kind` code of a vertical cylinder."""

_HORIZONTAL = np.array([1.0, 1.0, 0.0])
_BATCH = 128  # candidates drawn per round by `random_field`


def _points(points, name: str = "points") -> np.ndarray:
    """`points` as a finite float array of shape (..., 3)."""
    p = np.asarray(points, dtype=float)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} must be finite, got non-finite values")
    return p


def _check_set(obstacles) -> ObstacleSet:
    if not isinstance(obstacles, ObstacleSet):
        raise TypeError(f"obstacles must be an ObstacleSet, got {type(obstacles).__name__}")
    return obstacles


def _center(name: str, value, size: int) -> tuple[float, ...]:
    """An obstacle's centre: finite, within the observation's position bound (so that its offset
    from any vehicle in the arena is within the observation's ``obs_rel`` bound); radii likewise
    at most :data:`~auv_marl.layout.POSITION_BOUND`."""
    c = vector(name, value, size)
    if max(map(abs, c)) > POSITION_BOUND:
        raise ValueError(f"{name} must be within +-{POSITION_BOUND:g} m in every entry, got {c}")
    return c


@dataclass(frozen=True)
class Sphere:
    """A spherical obstacle."""

    center: tuple[float, float, float]
    """Centre (x, y, z) in m, NED."""
    radius: float
    """Radius in m, > 0."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _center("Sphere.center", self.center, 3))
        object.__setattr__(self, "radius", number("Sphere.radius", self.radius, 0.0, high=POSITION_BOUND))


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (axis along NED z), infinite in z: a pillar."""

    center: tuple[float, float]
    """Axis position (x, y) in m, NED."""
    radius: float
    """Radius in m, > 0."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _center("Cylinder.center", self.center, 2))
        object.__setattr__(self, "radius", number("Cylinder.radius", self.radius, 0.0, high=POSITION_BOUND))


Shape = Union[Sphere, Cylinder]


@dataclass(frozen=True, eq=False)
class ObstacleSet:
    """n obstacles packed into read-only arrays (copied and validated on construction)."""

    kind: np.ndarray
    """(n,) int8 shape codes: `SPHERE` (0) or `CYLINDER` (1)."""
    center: np.ndarray
    """(n, 3) float64 centres in m, NED; cylinders store z = 0 (z is ignored)."""
    radius: np.ndarray
    """(n,) float64 radii in m, > 0."""

    def __post_init__(self) -> None:
        kind = np.asarray(self.kind)
        if kind.ndim != 1 or not np.isin(kind, (SPHERE, CYLINDER)).all():
            raise ValueError(f"ObstacleSet.kind must be a 1-D array of 0/1 codes, got {self.kind!r}")
        n = kind.shape[0]
        center = np.array(self.center, dtype=float)
        if center.shape != (n, 3) or not np.isfinite(center).all():
            raise ValueError(f"ObstacleSet.center must be a finite ({n}, 3) array, got {self.center!r}")
        radius = np.array(self.radius, dtype=float)
        if radius.shape != (n,) or not (np.isfinite(radius) & (radius > 0)).all():
            raise ValueError(f"ObstacleSet.radius must be ({n},) finite values > 0, got {self.radius!r}")
        kind = kind.astype(np.int8)
        cylinder = kind == CYLINDER
        center[cylinder, 2] = 0.0
        # axis-major copies for the distance kernels; the z weight of cylinders is 0
        center_t = np.ascontiguousarray(center.T)
        weight_t = np.where(cylinder, _HORIZONTAL[:, None], 1.0)
        arrays = {
            "kind": kind,
            "center": center,
            "radius": radius,
            "_center_t": center_t,
            "_weight_t": weight_t,
        }
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def from_shapes(cls, shapes: Sequence[Shape]) -> ObstacleSet:
        """Pack `Sphere` / `Cylinder` records, keeping their order."""
        shapes = tuple(shapes)
        for i, s in enumerate(shapes):
            if not isinstance(s, (Sphere, Cylinder)):
                raise TypeError(f"shapes[{i}] must be a Sphere or Cylinder, got {type(s).__name__}")
        kind = [CYLINDER if isinstance(s, Cylinder) else SPHERE for s in shapes]
        center = [s.center + (0.0,) if isinstance(s, Cylinder) else s.center for s in shapes]
        return cls(
            np.array(kind, dtype=np.int8),
            np.array(center, dtype=float).reshape(len(shapes), 3),
            np.array([s.radius for s in shapes], dtype=float),
        )

    @classmethod
    def empty(cls) -> ObstacleSet:
        """A set without obstacles."""
        return cls(np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros(0))

    def shapes(self) -> tuple[Shape, ...]:
        """The obstacles back as `Sphere` / `Cylinder` records."""
        return tuple(
            Cylinder(c[:2], r) if k == CYLINDER else Sphere(c, r)
            for k, c, r in zip(self.kind.tolist(), self.center.tolist(), self.radius.tolist())
        )

    def __len__(self) -> int:
        return self.kind.shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObstacleSet):
            return NotImplemented
        return all(np.array_equal(getattr(self, f), getattr(other, f)) for f in ("kind", "center", "radius"))

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self):
        return (ObstacleSet, (self.kind, self.center, self.radius))


def _offsets(points, obstacles: ObstacleSet) -> np.ndarray:
    """(..., 3, n) vectors from each obstacle centre (cylinder axis) to each point.

    Axis-major, so the inner loops run over the obstacles (several times faster).
    """
    p = _points(points)
    obstacles = _check_set(obstacles)
    return (p[..., :, None] - obstacles._center_t) * obstacles._weight_t


def signed_distance(points, obstacles: ObstacleSet) -> np.ndarray:
    """(..., n) distance in m from each point to each obstacle surface, negative inside."""
    d = _offsets(points, obstacles)
    d *= d
    return np.sqrt(d[..., 0, :] + d[..., 1, :] + d[..., 2, :]) - obstacles.radius


def gradient(points, obstacles: ObstacleSet) -> np.ndarray:
    """(..., n, 3) unit outward normals, the gradient of `signed_distance`.

    Cylinder normals are horizontal. At a sphere centre or on a cylinder axis, where the
    gradient is undefined, the result is +x.
    """
    d = np.swapaxes(_offsets(points, obstacles), -1, -2)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    off_axis = norm > 0
    return np.where(off_axis, d / np.where(off_axis, norm, 1.0), (1.0, 0.0, 0.0))


def clearance(points, radius: float, obstacles: ObstacleSet) -> np.ndarray:
    """(...,) gap in m between a spherical vehicle of `radius` and the nearest obstacle.

    Negative when the vehicle intersects an obstacle; +inf when there are no obstacles.
    """
    r = number("radius", radius, 0.0, strict=False)
    return signed_distance(points, obstacles).min(axis=-1, initial=np.inf) - r


def vehicle_separation(points, radius: float) -> np.ndarray:
    """(..., N, N) gaps in m between spherical vehicles: centre distance - 2 radius.

    `points` has shape (..., N, 3); the diagonal is +inf.
    """
    r = number("radius", radius, 0.0, strict=False)
    p = _points(points)
    if p.ndim < 2:
        raise ValueError(f"points must have shape (..., N, 3), got shape {p.shape}")
    gap = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1) - 2.0 * r
    i = np.arange(p.shape[-2])
    gap[..., i, i] = np.inf
    return gap


_KDTREE_MIN_N = 64  # below this the dense N x N matrix is cheaper than building a k-d tree


def min_separation(points, radius: float) -> np.ndarray:
    """(..., N) gap in m from each vehicle to its nearest neighbour (+inf if alone).

    Large teams (N >= 64, unbatched) use a k-d tree (scipy.spatial.cKDTree), O(N log N) instead of
    the dense O(N^2) matrix; both give the same numbers."""
    p = _points(points)
    if p.ndim == 2 and p.shape[0] >= _KDTREE_MIN_N:
        from scipy.spatial import cKDTree

        r = number("radius", radius, 0.0, strict=False)
        d, _ = cKDTree(p).query(p, k=2)
        return d[:, 1] - 2.0 * r
    return vehicle_separation(p, radius).min(axis=-1, initial=np.inf)


def nearest(points, obstacles: ObstacleSet, k: int, sensor_range: float):
    """The `k` nearest obstacles of each point by signed distance, within `sensor_range`.

    Returns ``(idx, valid, dist)``, each of shape (..., k) for points (..., 3): obstacle
    indices (int), whether the slot holds an obstacle with signed distance <=
    `sensor_range`, and that distance in m, sorted ascending. Empty slots (fewer than `k`
    obstacles in range, including n < k and n == 0) hold idx 0, False, `sensor_range`.
    """
    k = integer("k", k, 0)
    reach = number("sensor_range", sensor_range, 0.0)
    return nearest_from_distances(signed_distance(points, obstacles), k, reach)


def nearest_from_distances(sd: np.ndarray, k: int, reach: float):
    """:func:`nearest` from signed distances ``sd`` (..., n) already computed (padding entries
    of a batch are +inf and never valid)."""
    m = min(k, sd.shape[-1])
    idx = np.zeros(sd.shape[:-1] + (k,), dtype=np.intp)
    dist = np.full(sd.shape[:-1] + (k,), reach)
    valid = np.zeros(sd.shape[:-1] + (k,), dtype=bool)
    if m:
        if m < sd.shape[-1]:
            cand = np.argpartition(sd, m - 1, axis=-1)[..., :m]
        else:
            cand = np.broadcast_to(np.arange(m), sd.shape)
        near = np.take_along_axis(sd, cand, axis=-1)
        order = np.argsort(near, axis=-1, kind="stable")
        near = np.take_along_axis(near, order, axis=-1)
        ok = near <= reach
        valid[..., :m] = ok
        idx[..., :m] = np.where(ok, np.take_along_axis(cand, order, axis=-1), 0)
        dist[..., :m] = np.where(ok, near, reach)
    return idx, valid, dist


@dataclass(frozen=True)
class PaddedObstacles:
    """The obstacle sets of ``B`` episodes padded to the largest count ``size`` with a mask:
    ``kind`` (B, size) int8, ``center`` (B, size, 3), ``radius`` (B, size), ``mask`` (B, size)."""

    kind: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    mask: np.ndarray
    center_t: np.ndarray
    """(B, 1, 3, size) axis-major centres (the distance kernel's layout, as :class:`ObstacleSet`)."""
    weight_t: np.ndarray
    """(B, 1, 3, size) 1, or 0 for a cylinder's z."""

    @property
    def size(self) -> int:
        return self.kind.shape[1]

    def write(self, b: int, obstacles: ObstacleSet) -> None:
        """Make ``obstacles`` episode b's (at most :attr:`size` of them; the rest is padding)."""
        m = len(obstacles)
        if m > self.size:
            raise ValueError(f"episode {b}: {m} obstacles, the batch holds at most {self.size}")
        self.kind[b], self.center[b], self.radius[b], self.mask[b] = 0, 0.0, 1.0, False
        self.center_t[b], self.weight_t[b] = 0.0, 1.0
        self.kind[b, :m], self.center[b, :m], self.radius[b, :m], self.mask[b, :m] = (
            obstacles.kind,
            obstacles.center,
            obstacles.radius,
            True,
        )
        self.center_t[b, 0, :, :m], self.weight_t[b, 0, :, :m] = obstacles._center_t, obstacles._weight_t

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(B, N, size) distance from each episode's points (B, N, 3) to its obstacle surfaces,
        negative inside, +inf for padding; the same arithmetic as :func:`signed_distance`."""
        if not self.size:  # nothing to measure (and nothing to pay for)
            return np.empty(points.shape[:-1] + (0,))
        d = (points[..., :, None] - self.center_t) * self.weight_t
        d *= d
        sd = np.sqrt(d[..., 0, :] + d[..., 1, :] + d[..., 2, :]) - self.radius[:, None]
        if not self.mask.all():
            sd = np.where(self.mask[:, None], sd, np.inf)
        return sd


def padded_obstacles(sets: Sequence[ObstacleSet], size: int | None = None) -> PaddedObstacles:
    """Stack the obstacle sets of a batch's episodes, padded with a mask to ``size`` (default: the
    largest set)."""
    B = len(sets)
    size = max((len(s) for s in sets), default=0) if size is None else int(size)
    kind = np.zeros((B, size), np.int8)
    center = np.zeros((B, size, 3))
    radius = np.ones((B, size))
    mask = np.zeros((B, size), bool)
    center_t = np.zeros((B, 1, 3, size))
    weight_t = np.ones((B, 1, 3, size))
    out = PaddedObstacles(kind, center, radius, mask, center_t, weight_t)
    for b, s in enumerate(sets):
        out.write(b, s)
    return out


def random_field(
    rng: np.random.Generator,
    count: int,
    low,
    high,
    radius_range,
    cylinder_fraction: float,
    keep_clear: Sequence[tuple[np.ndarray, float]] = (),
    max_tries: int = 10_000,
) -> ObstacleSet:
    """A seeded random obstacle field of `count` non-overlapping obstacles.

    Centres are uniform in the box [`low`, `high`) (m, NED; z unused by cylinders), radii
    uniform in `radius_range` (m), and each obstacle is a cylinder with probability
    `cylinder_fraction`. Candidates are rejected when any point of a ``(points (M, 3),
    margin)`` pair in `keep_clear` lies closer than `margin` (m) to their surface or when
    they overlap an accepted obstacle. Raises ValueError when `count` obstacles cannot be
    placed within `max_tries` candidates.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    count = integer("count", count, 0)
    lo, hi = np.array(vector("low", low, 3)), np.array(vector("high", high, 3))
    if (hi < lo).any():
        raise ValueError(f"high must be >= low componentwise, got low={low!r}, high={high!r}")
    r_lo, r_hi = vector("radius_range", radius_range, 2)
    if not 0.0 < r_lo <= r_hi:
        raise ValueError(f"radius_range must satisfy 0 < min <= max, got {radius_range!r}")
    frac = number("cylinder_fraction", cylinder_fraction)
    if not 0.0 <= frac <= 1.0:
        raise ValueError(f"cylinder_fraction must be in [0, 1], got {cylinder_fraction!r}")
    clear = []
    for i, item in enumerate(keep_clear):
        try:
            pts, margin = item
        except (TypeError, ValueError):
            raise ValueError(f"keep_clear[{i}] must be a (points, margin) pair") from None
        pts = _points(pts, f"keep_clear[{i}] points").reshape(-1, 3)
        clear.append((pts, number(f"keep_clear[{i}] margin", margin, 0.0, strict=False)))
    max_tries = integer("max_tries", max_tries, 1)

    kind, center, radius = np.zeros(count, np.int8), np.zeros((count, 3)), np.zeros(count)
    placed = tried = 0
    while placed < count and tried < max_tries:
        batch = min(_BATCH, max_tries - tried)
        tried += batch
        u = rng.random((batch, 5))
        cand = ObstacleSet(
            np.where(u[:, 4] < frac, CYLINDER, SPHERE),
            lo + u[:, :3] * (hi - lo),
            r_lo + u[:, 3] * (r_hi - r_lo),
        )
        ok = np.ones(batch, dtype=bool)
        for pts, margin in clear:
            ok &= signed_distance(pts, cand).min(axis=0, initial=np.inf) >= margin
        for j in np.flatnonzero(ok):
            # against accepted obstacles: horizontal distance if either one is a cylinder
            w = np.where((kind[:placed, None] == CYLINDER) | (cand.kind[j] == CYLINDER), _HORIZONTAL, 1.0)
            gap = np.linalg.norm((center[:placed] - cand.center[j]) * w, axis=-1)
            if (gap >= radius[:placed] + cand.radius[j]).all():
                kind[placed], center[placed], radius[placed] = cand.kind[j], cand.center[j], cand.radius[j]
                placed += 1
                if placed == count:
                    break
    if placed < count:
        raise ValueError(
            f"random_field could not place count={count} obstacles in max_tries={max_tries} "
            f"candidates (placed {placed}); enlarge the box, shrink radius_range or margins"
        )
    return ObstacleSet(kind, center, radius)
