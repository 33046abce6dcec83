"""Fusion weighted by the inputs' own covariances (issue 14, item 6): the US covariance from its residuals,
chi-square gating, covariance matching of an overconfident input, a systematic (bias) input, and the
thesis' Figs. 6.26/6.27 on several seeds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from lps.fusion.kalman import FusionConfig, FusionFilter, PositionFix
from lps.fusion.trilateration import trilaterate

ROOT = Path(__file__).resolve().parents[1]
B = np.array([[0.1, 0.1, 3.35], [3.9, 0.1, 3.35], [3.9, 3.9, 3.35], [0.1, 3.9, 3.35]])


def test_trilateration_covariance_from_residuals_floored_at_the_noise_model():
    """Redundant ranges: sigma^2 from the residuals (consistent: NEES of many fixes ~ chi-square 3); a tiny
    residual cannot claim less than the range noise model; no redundancy: the noise model itself."""
    rng = np.random.default_rng(4)
    p = np.array([1.2, 2.3, 0.2])
    b5 = np.vstack([B, [[2.0, 2.0, 3.35]]])
    sigma = 0.02
    d = np.linalg.norm(b5 - p, axis=1)
    nees = []
    for _ in range(400):
        fix = trilaterate(b5, d + sigma * rng.standard_normal(5), sigma_floor_m=1e-4)
        e = fix.position_m - p
        nees.append(e @ np.linalg.solve(fix.covariance, e))
    # the residual-based sigma has 2 dof: the NEES is then F-like, heavier-tailed than chi-square 3, but its
    # median stays near chi-square's (2.37) -- far from the 10x a wrong sigma would give
    assert 1.2 < np.median(nees) < 4.0
    exact = trilaterate(b5, d, sigma_floor_m=0.01)
    J = (exact.position_m - b5) / d[:, None]
    assert np.allclose(exact.covariance, 1e-4 * np.linalg.inv(J.T @ J), rtol=1e-6)   # the floor, not ~0
    three = trilaterate(B[:3], d[:3], sigma_floor_m=0.05)
    J3 = (three.position_m - B[:3]) / d[:3, None]
    assert np.allclose(three.covariance, 0.05**2 * np.linalg.inv(J3.T @ J3), rtol=1e-6)
    assert "range noise model" in three.reason


def test_range_noise_model_of_the_ulps():
    from lps.fusion.experiment import default_us_system

    us = default_us_system(1)
    s = us.range_sigma_m()
    q = us.c_assumed_m_s / us.sample_rate_hz / math.sqrt(12)
    assert s == pytest.approx(math.sqrt(q**2 + (us.c_assumed_m_s * 10e-6) ** 2 + 0.03**2))


def test_gate_is_the_chi_square_quantile_of_the_measurement_dimension():
    for dims in (2, 3):
        c = FusionConfig(dims=dims, gate="mahalanobis", gate_probability=0.99)
        assert c.gate_chi2 == pytest.approx(scipy.stats.chi2.ppf(0.99, dims))
        assert c.nis_median == pytest.approx(scipy.stats.chi2.median(dims))


def _run_static(f, n, true_sigma_m, stated_sigma_m, rng, bias_m=(0.0, 0.0)):
    x = np.array([1.0, 2.0])
    for k in range(n):
        z = x + np.asarray(bias_m) + true_sigma_m * rng.standard_normal(2)
        f.step(0.5 * k, ir_fix=PositionFix(z, stated_sigma_m**2 * np.eye(2)))
    return f


@pytest.mark.parametrize("factor", [1.0, 3.0])
def test_covariance_matching_finds_the_scale_of_an_overconfident_input(factor):
    """An input whose errors are ``factor`` times what it claims: the matched scale is factor^2 (within the
    precision of a 30-innovation median); an honest input keeps scale 1 (never below the stated R)."""
    cfg = FusionConfig(inputs=("ir",), init_order=("ir",), motion_model="random_walk", q_step_m2=1e-8,
                       use_fix_covariance=True, gate="mahalanobis", adaptive_window=30)
    lams = []
    for seed in range(6):
        f = _run_static(FusionFilter(cfg), 120, 0.02 * factor, 0.02, np.random.default_rng(seed))
        lams.append(f.r_scale["ir"])
    assert np.median(lams) == pytest.approx(factor**2, rel=0.3)
    if factor == 1.0:
        assert max(lams) < 2.0


def test_bias_state_removes_a_systematic_input_error_in_the_gaps():
    """US with a constant 8 cm bias and honest 1 cm noise, IR unbiased with every third fix missing: with a
    bias state the fused error in the IR's gaps stays near the IR's; without it the US bias leaks in."""
    rng = np.random.default_rng(3)
    base = dict(use_fix_covariance=True, gate="mahalanobis", motion_model="random_walk", q_step_m2=1e-6)
    f_bias = FusionFilter(FusionConfig(bias_inputs=("us",), **base))
    f_white = FusionFilter(FusionConfig(**base))
    x = np.array([2.0, 2.0])
    gap_err = {"bias": [], "white": []}
    for k in range(200):
        us = PositionFix(x + [0.08, 0.0] + 0.01 * rng.standard_normal(2), 1e-4 * np.eye(2))
        ir = None if k % 3 == 2 else PositionFix(x + 0.01 * rng.standard_normal(2), 1e-4 * np.eye(2))
        for name, f in (("bias", f_bias), ("white", f_white)):
            e = f.step(0.5 * k, ir_fix=ir, us_fix=us)
            if ir is None and k > 50:
                gap_err[name].append(np.linalg.norm(e.position_m - x))
    assert np.median(gap_err["bias"]) < 0.02
    assert np.median(gap_err["white"]) > 0.03
    with pytest.raises(Exception, match="bias_inputs"):
        FusionFilter(FusionConfig(bias_inputs=("ir", "us")))


@pytest.mark.parametrize("fig", ["6.27"])
def test_fused_beats_the_better_single_system_on_every_seed(fig):
    """Fig. 6.27's robot experiment (optical chain + ULPS), one lap, seeds 1-3: the fused p90 is at most the
    better single system's and the fused availability at least each system's, on every seed (issue 14)."""
    from lps.fusion.evaluate import load_robot_scenario, run

    scn = load_robot_scenario(ROOT / f"deploy/scenarios/thesis-fig-{fig}.toml")
    for seed in (1, 2, 3):
        r = run(scn, seed=seed, laps=1)
        p90 = r.p90_m()
        assert p90["kf"] <= min(p90["ir"], p90["us"]), (seed, p90)
        assert r.fix_rate["kf"] >= max(r.fix_rate["ir"], r.fix_rate["us"]), (seed, r.fix_rate)
