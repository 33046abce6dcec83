"""NEES in the evaluation (issue 14, item 4): the consistency figures of lps simulate, lps report and the
run.mcap judge (lps.evaluation.trust)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from lps.evaluation.metrics import (NEES_5SIGMA, NEES_INSIDE_95, compute_metrics, fix_position_covariance, nees,
                                    nees_stats)

ROOT = Path(__file__).resolve().parents[1]
CHI2_3_MEDIAN = float(scipy.stats.chi2.median(3))          # 2.366


def _median_tolerance(n: int, k_sigma: float = 4.0) -> float:
    """k standard deviations of the sample median of n chi-square(3) draws (asymptotic: sqrt(1/4n) / f(m))."""
    return k_sigma * math.sqrt(0.25 / n) / float(scipy.stats.chi2.pdf(CHI2_3_MEDIAN, 3))


def _draws(n: int, P: np.ndarray, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).multivariate_normal(np.zeros(3), P, size=n)


# A correlated, anisotropic 3 x 3 covariance (m^2): 1-5 cm sigmas, as a 6-DoF fix's position block.
_A = np.array([[0.02, 0.0, 0.0], [0.01, 0.03, 0.0], [-0.015, 0.02, 0.05]])
P_TRUE = _A @ _A.T


def test_constants_are_the_chi_square_quantiles():
    assert NEES_INSIDE_95 == pytest.approx(7.815, abs=1e-3)
    assert NEES_5SIGMA == 25.0
    assert CHI2_3_MEDIAN == pytest.approx(2.366, abs=1e-3)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_consistent_gaussian_draws_give_the_chi_square_median(seed):
    n = 4000
    e = _draws(n, P_TRUE, seed)
    q = nees(e, np.broadcast_to(P_TRUE, (n, 3, 3)))
    s = nees_stats(q)
    assert abs(s["nees_median"] - CHI2_3_MEDIAN) < _median_tolerance(n), s
    # share inside the 95 % ellipsoid: binomial, 4 sigma
    assert abs(s["inside_95"] - 0.95) < 4 * math.sqrt(0.95 * 0.05 / n), s
    # P(chi2_3 > 25) = 1.6e-5: a handful at most in 4000 draws
    assert s["beyond_5sigma"] <= 3 / n, s
    assert s["n_nees"] == n and s["no_cov"] == 0


@pytest.mark.parametrize("scale", [1.5, 4.0])
def test_inflated_and_deflated_covariances_are_detected(scale):
    """A covariance claiming 1.5x / 4x the true variance (inflated), or 1/1.5x, 1/4x (overconfident), gives a
    median outside the sample-size band around 2.37; the overconfident one also loses the 95 % share."""
    n = 2000
    e = _draws(n, P_TRUE, 11)
    tol = _median_tolerance(n)
    inflated = nees_stats(nees(e, P_TRUE * scale))
    deflated = nees_stats(nees(e, P_TRUE / scale))
    assert inflated["nees_median"] < CHI2_3_MEDIAN - tol
    assert inflated["nees_median"] == pytest.approx(CHI2_3_MEDIAN / scale, rel=0.1)
    assert deflated["nees_median"] > CHI2_3_MEDIAN + tol
    assert deflated["inside_95"] < 0.95 - 4 * math.sqrt(0.95 * 0.05 / n)
    if scale >= 4:
        assert deflated["beyond_5sigma"] > 0.02        # the 5-sigma goal fails too


def test_wrong_shape_of_the_ellipsoid_is_detected():
    """Right total variance, wrong orientation: the NEES sees it (the error norm would not)."""
    n = 2000
    e = _draws(n, P_TRUE, 5)
    w, V = np.linalg.eigh(P_TRUE)
    wrong = V @ np.diag(w[::-1]) @ V.T                      # the same eigenvalues, swapped axes
    s = nees_stats(nees(e, wrong))
    assert s["nees_median"] > CHI2_3_MEDIAN + _median_tolerance(n)


def test_missing_or_degenerate_covariances_are_counted_not_scored():
    e = np.array([[0.01, 0.0, 0.0], [0.01, 0.0, 0.0], [0.01, 0.0, 0.0]])
    P = np.stack([np.eye(3) * 1e-4, np.full((3, 3), np.nan), np.diag([1e-4, 1e-4, 0.0])])
    q = nees(e, P)
    assert q[0] == pytest.approx(1.0) and np.isnan(q[1]) and np.isnan(q[2])
    s = nees_stats(q, n_no_cov=2)
    assert s["n_nees"] == 1 and s["no_cov"] == 4 and s["nees_median"] == pytest.approx(1.0)
    empty = nees_stats(np.zeros(0), n_no_cov=3)
    assert empty["nees_median"] is None and empty["no_cov"] == 3


def test_fix_position_covariance_reads_the_fix_layout():
    C = np.arange(36, dtype=float).reshape(6, 6)
    assert np.array_equal(fix_position_covariance(C.ravel()), C[:3, :3])
    assert np.array_equal(fix_position_covariance(np.eye(3).ravel()), np.eye(3))
    assert fix_position_covariance([]) is None


def _small_scenario():
    """beyond-ls4-irregular cut to one point, one tilted rotation and both SNR variants."""
    import tomllib

    from lps.evaluation.scenario import scenario_from_dict

    data = tomllib.loads((ROOT / "deploy/scenarios/beyond-ls4-irregular.toml").read_text())
    data["points"] = {"labels": ["P1"], "xyz_m": [[1.0, 1.1, 0.5]]}
    data["rotations"] = {"alpha_deg": [8.0], "beta_deg": [-10.0], "gamma_deg": [20.0]}
    data["scenario"]["methods"] = ["ml", "ippe"]
    return scenario_from_dict(data, name="mini", source="test")


def test_metrics_and_the_run_mcap_judge_agree(tmp_path):
    """lps simulate's metrics.json NEES and the judge of run.mcap (Fix against GroundTruth joined by FrameRef)
    are the same numbers: every fix in the MCAP has its truth, and the covariance it carries is the one scored."""
    from lps.evaluation.runner import run_scenario
    from lps.evaluation.simulate import write_mcap
    from lps.evaluation.trust import check_goals, score_recording

    scn = _small_scenario()
    res = run_scenario(scn, trials=3, seed=2, jobs=1, progress=False)
    m = compute_metrics(res)
    path = write_mcap(res, tmp_path / "run.mcap")
    judged = score_recording(path)
    assert set(judged) == {"ml@snr10", "ml@snr50", "ippe@snr10", "ippe@snr50"}
    for series, s in judged.items():
        tot = m["results"][series]["total"]
        assert s["unmatched"] == 0
        assert s["fixes"] == tot["n"]
        assert s["fixes"] + s["no_fix"] == 3
        ne = tot["nees"]
        assert (s["n_nees"], s["no_cov"]) == (ne["n_nees"], ne["no_cov"])
        if ne["nees_median"] is not None:
            assert s["nees_median"] == pytest.approx(ne["nees_median"], abs=1e-3)
        if tot["e3d"]:
            assert s["e3d_p90_cm"] == pytest.approx(tot["e3d"]["p90_abs_cm"], abs=1e-3)
        assert s["snr_db"] == pytest.approx(10.0 if series.endswith("snr10") else 50.0, abs=0.01)
        assert isinstance(check_goals(series, s), list)
    assert m["results"]["ml@snr50"]["total"]["nees"]["n_nees"] >= 1     # ml fixes carry a covariance


def test_report_shows_the_consistency_table(tmp_path):
    import json

    from lps.evaluation.report import render_report
    from lps.evaluation.runner import run_scenario

    scn = _small_scenario()
    res = run_scenario(scn, trials=2, seed=3, jobs=1, progress=False)
    m = compute_metrics(res)
    (tmp_path / "metrics.json").write_text(json.dumps(m))
    (tmp_path / "run.json").write_text(json.dumps({"scenario": "mini", "thesis": "", "description": "d",
                                                   "file": "mini.toml", "kind": "montecarlo", "command": "lps simulate ...", "wall_time_s": 1.0, "jobs": 1,
                                                   "trials": 2, "seed": 3}))
    text = render_report([tmp_path])
    assert "median NEES" in text and "| ml@snr50 |" in text
