"""Statistics for comparing event-triggered methods as the field does: error against trigger rate
(curves, not points), read at matched rates and paired by seed, judged by paired tests with
effect sizes and a Holm correction within each claim.

Pure functions over plain arrays; nothing here reads a result file.

- :func:`at_rate`: one seed's error-vs-rate curve (the points of a threshold sweep or of a
  period sweep) read at a trigger rate by linear interpolation in log-rate, only inside the
  measured range (else nan: "n/a", never an extrapolation).
- :func:`paired_test`: the Wilcoxon signed-rank test on paired differences (exact for small
  samples, as scipy computes it) with the matched-pairs rank-biserial correlation as effect size
  (Kerby 2014, "The simple difference formula", Comprehensive Psychology 3) and the median
  difference.
- :func:`holm`: Holm's step-down adjustment of a family's p-values (Holm 1979, Scand. J. Stat. 6).
  With 10 seeds the smallest exact two-sided p is 2 / 2^10 = 0.002, so a family of more than ~25
  hypotheses can never reject at 0.05: keep families small.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["VERDICTS", "verdict", "combine", "at_rate", "paired_test", "holm", "min_exact_p"]


def at_rate(rates: Sequence[float], errors: Sequence[float], rate: float) -> float:
    """The error of one seed's curve at trigger ``rate``: linear interpolation in log(rate)
    between the measured points around it (the points sorted by rate; repeated rates averaged);
    nan outside [min rate, max rate] or with fewer than 2 finite points."""
    r = np.asarray(rates, dtype=float)
    e = np.asarray(errors, dtype=float)
    ok = np.isfinite(r) & np.isfinite(e) & (r > 0)
    r, e = r[ok], e[ok]
    if r.size < 2 or not (rate > 0 and math.isfinite(rate)):
        return math.nan
    ur = np.unique(r)
    ue = np.array([e[r == x].mean() for x in ur])
    if rate < ur[0] - 1e-12 or rate > ur[-1] + 1e-12:
        return math.nan
    if ur.size == 1:
        return float(ue[0])
    return float(np.interp(math.log(rate), np.log(ur), ue))


def min_exact_p(n: int) -> float:
    """The smallest two-sided p an exact signed-rank test can give with ``n`` pairs (every
    difference of one sign): 2 / 2^n, at most 1."""
    return min(1.0, 2.0 / 2.0**n)


def paired_test(a: Sequence[float], b: Sequence[float]) -> dict:
    """Paired comparison of ``a`` against ``b`` (one value per seed, same order): the Wilcoxon
    signed-rank test (two-sided; zero differences dropped, as Wilcoxon's own procedure), the
    rank-biserial correlation (+1: a > b in every pair, -1: a < b in every pair) and the median
    of a - b. Pairs with a nan on either side are dropped; with fewer than 2 left, p is nan."""
    from scipy import stats

    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    out = {"n": int(d.size), "median_difference": float(np.median(d)) if d.size else math.nan}
    nz = d[d != 0]
    if nz.size < 2:
        return {**out, "p": math.nan, "rank_biserial": math.nan if nz.size == 0 else float(np.sign(nz[0]))}
    res = stats.wilcoxon(nz, alternative="two-sided")
    ranks = stats.rankdata(np.abs(nz))
    pos, neg = ranks[nz > 0].sum(), ranks[nz < 0].sum()
    return {**out, "p": float(res.pvalue), "rank_biserial": float((pos - neg) / (pos + neg))}


VERDICTS = ("holds", "fails", "undecided", "n/a")
"""What a claim can read: it holds, it fails, the data cannot decide, or it is not a test."""


def verdict(
    p_holm: float, median_difference: float, n: int, family: int, alpha: float, favour: int = -1
) -> str:
    """One paired comparison's verdict, by power: "holds" when its Holm-adjusted p is below
    ``alpha`` with the median difference of the sign the claim needs (``favour``: -1, the claimed
    method lower; +1 higher), "fails" when it is below ``alpha`` against it, "undecided" otherwise,
    and always "undecided" when no outcome could be significant: the smallest exact p at ``n``
    pairs times the ``family`` size is at least ``alpha`` (3 seeds: 0.25 alone)."""
    if n < 2 or not math.isfinite(p_holm) or min_exact_p(n) * max(family, 1) >= alpha:
        return "undecided"
    if p_holm >= alpha or median_difference == 0 or not math.isfinite(median_difference):
        return "undecided"
    return "holds" if np.sign(median_difference) == favour else "fails"


def combine(verdicts: Sequence[str]) -> str:
    """A claim that needs each of its comparisons: "fails" if any fails, "holds" if every one holds,
    else "undecided" (no comparison: "undecided")."""
    v = list(verdicts)
    if "fails" in v:
        return "fails"
    if v and all(x == "holds" for x in v):
        return "holds"
    return "undecided"


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-adjusted p-values, in the given order (nan stays nan and is not counted)."""
    p = np.asarray(pvalues, dtype=float)
    idx = [i for i in np.argsort(p) if math.isfinite(p[i])]
    m = len(idx)
    adj = np.full(p.shape, math.nan)
    running = 0.0
    for k, i in enumerate(idx):
        running = max(running, min(1.0, (m - k) * p[i]))
        adj[i] = running
    return adj.tolist()
