"""The trust judge says when a sample is too small to judge (lps.evaluation.trust, issue 14)."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from lps.evaluation.trust import check_goals, method_stats, min_fixes_to_judge, miss_probability, too_few_to_judge


def _series(nees_values, no_fix=0):
    """A series whose fixes have exactly these NEES (unit covariance, errors along x)."""
    v = np.asarray(nees_values, dtype=float)
    err = np.zeros((v.size, 3))
    err[:, 0] = np.sqrt(v) * 0.01
    return method_stats(err, np.repeat(np.eye(3)[None] * 1e-4, v.size, axis=0), no_fix, 0)


def test_miss_probability_matches_monte_carlo_of_a_consistent_method():
    """The union bound covers the simulated chance that chi-square(3) NEES samples miss a goal."""
    rng = np.random.default_rng(5)
    for n in (1, 5, 12, 20, 40):
        v = rng.chisquare(3, size=(20000, n))
        med = np.median(v, axis=1)
        miss = (med < 1.0) | (med > 4.5) | (np.mean(v < chi2.ppf(0.95, 3), axis=1) < 0.85) \
            | (np.mean(v > 25.0, axis=1) > 0.02)
        p = miss.mean()
        assert p <= miss_probability(n) + 3 * np.sqrt(p * (1 - p) / v.shape[0]) + 1e-4
        if n >= 12:     # then the events hardly overlap: the union bound is nearly exact
            assert miss_probability(n) - p < 0.02


def test_min_fixes_is_where_a_consistent_method_passes_by_chance():
    n = min_fixes_to_judge()
    assert all(miss_probability(m) <= 0.05 for m in range(n, 300))
    assert miss_probability(n - 1) > 0.05


def test_one_fix_is_too_few_to_judge_but_reported():
    s = _series([5.0], no_fix=79)           # 1 fix in 80 frames, NEES 5: "misses" the median goal by chance
    assert too_few_to_judge(s)
    assert check_goals("ml", s) == []
    assert s["availability"] == round(1 / 80, 4)


def test_a_fix_beyond_5_sigma_is_a_miss_even_in_a_small_sample():
    s = _series([1.0, 2.0, 40.0])
    assert too_few_to_judge(s)
    assert any("beyond 5 sigma" in m for m in check_goals("ml", s))


def test_enough_fixes_are_judged():
    s = _series(np.full(min_fixes_to_judge(), 8.0))      # every fix outside the 95 % ellipsoid
    assert not too_few_to_judge(s)
    assert check_goals("ml", s)
