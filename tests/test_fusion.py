"""Trilateration (Gauss-Newton), the IR/US Kalman filter and the §6.3.3 robot experiment."""

import numpy as np
import pytest

from lps import constants as K
from lps.errors import ConfigError
from lps.fusion.experiment import IrErrorModel, run_robot_experiment
from lps.fusion.kalman import FusionConfig, FusionFilter
from lps.fusion.trilateration import range_residuals_m, trilaterate
from lps.fusion.ultrasonic import corner_beacons

BEACONS = corner_beacons(K.SCENARIO2_ROOM_SIZE_M)


# --- trilateration ------------------------------------------------------------------------------
def test_trilateration_noise_free_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = np.array([rng.uniform(0, 4), rng.uniform(0, 4), rng.uniform(0, 2.5)])
        r = np.linalg.norm(BEACONS - p, axis=1)
        for b, rr in ((BEACONS, r), (BEACONS[:3], r[:3])):  # over-determined and exactly 3
            fix = trilaterate(b, rr)
            assert fix.status == "ok"
            assert np.max(np.abs(fix.position_m - p)) < 1e-6
        fix = trilaterate(BEACONS[1:], r[1:], known_z=p[2])
        assert np.max(np.abs(fix.position_m - p)) < 1e-6 and "known z" in fix.reason


def test_trilateration_over_determined_noisy_and_missing():
    rng = np.random.default_rng(1)
    p = np.array([1.2, 2.7, 0.15])
    b = np.vstack([BEACONS, [[2.0, 2.0, 3.35], [2.0, 0.1, 3.35]]])
    errs = []
    for _ in range(200):
        r = np.linalg.norm(b - p, axis=1) + rng.normal(0, 0.01, len(b))
        r[rng.integers(len(b))] = np.nan  # one beacon not heard
        fix = trilaterate(b, r, sigma_m=0.01)
        assert fix.status == "ok" and fix.reason.startswith("5 ranges")
        errs.append(fix.position_m - p)
    errs = np.array(errs)
    assert np.all(np.abs(errs.mean(axis=0)) < 0.01)
    # The Jacobian covariance predicts the horizontal scatter (within sampling error).
    fix = trilaterate(b[:5], np.linalg.norm(b[:5] - p, axis=1), sigma_m=0.01)
    assert np.sqrt(fix.covariance[0, 0]) == pytest.approx(errs[:, 0].std(), rel=0.35)
    assert np.max(np.abs(range_residuals_m(b[:5], np.linalg.norm(b[:5] - p, axis=1), fix.position_m))) < 1e-9


def test_trilateration_no_fix_reasons():
    p = np.array([1.0, 2.0, 0.0])
    r = np.linalg.norm(BEACONS - p, axis=1)
    r2 = r.copy()
    r2[[0, 1]] = np.nan
    fix = trilaterate(BEACONS, r2)
    assert fix.status == "no_fix" and fix.position_m is None and "at least 3" in fix.reason
    line = np.array([[0, 0, 3.0], [1, 0, 3.0], [2, 0, 3.0], [3, 0, 3.0]])
    for kw in ({}, {"known_z": 0.0}):
        fix = trilaterate(line, np.linalg.norm(line - p, axis=1), **kw)
        assert fix.status == "no_fix" and "degenerate" in fix.reason
    with pytest.raises(ConfigError):
        trilaterate(BEACONS, r[:3])
    with pytest.raises(ConfigError):
        trilaterate(BEACONS, -r)


# --- Kalman filter --------------------------------------------------------------------------------
def test_thesis_config_matches_eqs_6_3_to_6_5():
    c = FusionConfig.thesis()
    assert c.motion_model == "random_walk" and c.q_step_m2 == 1e-2 and c.p0_m2 == 1e-2
    assert c.r_m2 == {"ir": 1e-4, "us": 1e-4} and c.r_joint_m2 == {"ir": 1e-4, "us": 1e-6}
    assert c.gate_distance_m == 0.35 and c.fallback_history == 4
    assert FusionConfig(gate="mahalanobis").gate_chi2 == pytest.approx(K.FUSION_CHI2_99_2DOF, abs=0.01)


@pytest.mark.parametrize("config", [FusionConfig(), FusionConfig.thesis(), FusionConfig(gate="mahalanobis"),
                                    FusionConfig(gate="both")])
def test_gating_rejects_and_counts_wild_fixes(config):
    kf = FusionFilter(config)
    rng = np.random.default_rng(3)
    truth = lambda t: np.array([0.5 + 0.15 * t, 1.0])
    wild = {5: "ir", 9: "us", 14: "ir", 20: "us"}
    for k in range(30):
        t = 0.5 * k
        ir = truth(t) + rng.normal(0, 0.03, 2)
        us = truth(t) + rng.normal(0, 0.01, 2)
        if wild.get(k) == "ir":
            ir = ir + [1.2, -0.8]
        if wild.get(k) == "us":
            us = us + [-0.6, 0.9]
        e = kf.step(t, ir_fix=ir, us_fix=us)
        if k in wild:
            assert e.inputs_rejected == (wild[k],) and e.status == "fused"
        assert np.linalg.norm(e.position_m - truth(t)) < 0.1
    assert kf.counters["ir"]["rejected"] == 2 and kf.counters["us"]["rejected"] == 2
    assert kf.counters["ir"]["accepted"] == 28 and kf.counters["us"]["accepted"] == 28


def test_us_weighs_more_than_ir_in_the_thesis_filter():
    kf = FusionFilter(FusionConfig.thesis())
    kf.step(0.0, us_fix=[1.0, 1.0])
    e = kf.step(0.5, ir_fix=[1.2, 1.0], us_fix=[1.0, 1.0])
    assert e.position_m[0] == pytest.approx(1.0, abs=0.01)  # 100x weight: next to the US fix


def test_both_outliers_fall_back_to_the_mean_of_four_then_reinit():
    kf = FusionFilter(FusionConfig(reinit_after=3))
    for k, x in enumerate([1.0, 1.02, 1.04, 1.06, 1.08]):
        kf.step(0.5 * k, ir_fix=[x, 2.0], us_fix=[x, 2.0])
    last4 = np.array(list(kf.history))
    e = kf.step(2.5, ir_fix=[3.0, 3.0], us_fix=[-1.0, 0.0])
    assert e.status == "reset" and e.inputs_rejected == ("ir", "us")
    assert np.allclose(e.position_m, last4.mean(axis=0))
    kf.step(3.0, ir_fix=[3.0, 3.0], us_fix=[3.0, 3.0])
    e = kf.step(3.5, ir_fix=[3.0, 3.0], us_fix=[3.0, 3.0])  # the robot really is there now
    assert e.status == "reinit" and np.allclose(e.position_m, [3.0, 3.0]) and kf.reinits == 1
    e = kf.step(4.0, ir_fix=[3.01, 3.0])
    assert e.status == "fused"


def test_filter_statuses_and_bad_input():
    kf = FusionFilter()
    assert kf.step(0.0).status == "no_fix"
    assert kf.step(0.5, ir_fix=[1.0, 1.0]).status == "init"  # no US yet: starts on IR
    assert kf.step(1.0).status == "predicted"
    assert kf.step(1.5, ir_fix=[3.0, 3.0]).status == "rejected"
    with pytest.raises(ConfigError):
        kf.step(1.0, ir_fix=[1.0, 1.0])  # time going backwards
    with pytest.raises(ConfigError):
        kf.step(2.0, ir_fix=[np.nan, 1.0])
    with pytest.raises(ConfigError):
        FusionFilter(FusionConfig(gate="maybe"))
    with pytest.raises(ConfigError):
        FusionFilter(FusionConfig(r_m2={"ir": 1e-4}))


def test_fix_objects_with_status_and_covariance():
    kf = FusionFilter(FusionConfig(use_fix_covariance=True))
    good = trilaterate(BEACONS, np.linalg.norm(BEACONS - [1, 1, 0.1], axis=1), sigma_m=0.01)
    bad = trilaterate(BEACONS[:2], np.ones(2))
    assert kf.step(0.0, us_fix=good).status == "init"
    e = kf.step(0.5, us_fix=bad, ir_fix=[1.0, 1.0])
    assert e.inputs_used == ("ir",) and kf.counters["us"]["missing"] == 1


# --- the §6.3.3 experiment ------------------------------------------------------------------------
@pytest.mark.parametrize("path", ["outer", "inner"])
def test_robot_experiment_fusion_beats_single_systems(path):
    r = run_robot_experiment(path, n_laps=1, seed=0)
    p90 = r.p90_m()
    better, worse = sorted([p90["ir"], p90["us"]])
    # Availability: the fused filter answers whenever either system does (thesis: "increases the
    # availability"); strictly more than either unless one system never drops out.
    assert r.fix_rate["kf"] >= max(r.fix_rate["ir"], r.fix_rate["us"])
    assert r.fix_rate["kf"] > min(r.fix_rate["ir"], r.fix_rate["us"])
    if max(r.fix_rate["ir"], r.fix_rate["us"]) < 1.0:
        assert r.fix_rate["kf"] > max(r.fix_rate["ir"], r.fix_rate["us"])
    # Accuracy: with our models the fused p90 is within 25 % of the better system's (the thesis
    # reports it at or below it) and far below the worse one's; the thesis' bounds hold.
    assert p90["kf"] <= 1.25 * better
    assert p90["kf"] < 0.5 * worse
    bound = K.FUSION_THESIS_P90_OUTER_M if path == "outer" else K.FUSION_THESIS_P90_INNER_M
    assert p90["kf"] < bound
    assert sum(c["rejected"] for c in r.counters.values()) > 0  # the gate did work


def test_ir_model_is_a_swappable_callable():
    calls = []

    def perfect_ir(t_s, position_m, rng):
        calls.append(t_s)
        return np.asarray(position_m, dtype=float)

    r = run_robot_experiment("inner", ir_error_model=perfect_ir, seed=2, duration_s=10.0)
    assert len(calls) == r.n_epochs == 20
    assert r.fix_rate["ir"] == 1.0 and np.max(r.errors_m["ir"]) < 1e-12
    m = IrErrorModel(seed=0)
    rng = np.random.default_rng(0)
    centre = [m(0.0, [2.0, 2.0, 0.15], rng) for _ in range(300)]
    corner = [m(0.0, [3.5, 3.5, 0.15], rng) for _ in range(300)]
    err_c = [np.linalg.norm(f[:2] - 2.0) for f in centre if f is not None]
    n_corner = sum(f is not None for f in corner)
    assert np.median(err_c) < 0.05 and n_corner < 200  # good at the centre, poor coverage at corners
