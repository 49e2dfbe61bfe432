"""The comparison statistics (experiments/stats.py) against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auv_marl.experiments import stats


def test_at_rate_interpolates_in_log_rate_inside_the_measured_range_only():
    rates, errors = [0.01, 0.04, 0.16], [4.0, 2.0, 1.0]
    assert stats.at_rate(rates, errors, 0.04) == pytest.approx(2.0)
    assert stats.at_rate(rates, errors, 0.02) == pytest.approx(3.0)  # halfway in log(rate)
    assert math.isnan(stats.at_rate(rates, errors, 0.005))  # below: n/a, not extrapolated
    assert math.isnan(stats.at_rate(rates, errors, 0.2))
    assert stats.at_rate([0.16, 0.01, 0.04], [1.0, 4.0, 2.0], 0.02) == pytest.approx(3.0)  # any order
    assert math.isnan(stats.at_rate([0.1], [1.0], 0.1))
    assert stats.at_rate([0.1, 0.1, 0.2], [1.0, 3.0, 0.0], 0.1) == pytest.approx(2.0)  # repeats averaged
    assert stats.at_rate([0.1, np.nan, 0.2], [1.0, 5.0, 0.0], 0.1) == pytest.approx(1.0)


def test_paired_test_exact_wilcoxon_and_effect_size():
    a = np.arange(10, dtype=float) + 1.0
    b = np.zeros(10)
    r = stats.paired_test(a, b)
    assert r["n"] == 10 and r["rank_biserial"] == 1.0
    assert r["p"] == pytest.approx(stats.min_exact_p(10))  # every pair the same way: the smallest p
    assert stats.paired_test(b, a)["rank_biserial"] == -1.0
    mixed = stats.paired_test([1, 2, 3, 4, 5, 6], [2, 1, 4, 3, 6, 5])
    assert mixed["p"] > 0.5 and abs(mixed["rank_biserial"]) < 0.5
    assert math.isnan(stats.paired_test([1.0], [0.0])["p"])
    nan_pair = stats.paired_test([1, 2, np.nan, 4], [0, 0, 0, 0])
    assert nan_pair["n"] == 3


def test_holm_step_down():
    adj = stats.holm([0.01, 0.04, 0.03, 0.005])
    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 -> max(0.06, 0.04) = 0.06
    assert adj == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, math.nan])[0] == pytest.approx(0.5) and math.isnan(stats.holm([0.5, math.nan])[1])
    assert stats.holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])
    assert stats.min_exact_p(10) == pytest.approx(0.001953125)
