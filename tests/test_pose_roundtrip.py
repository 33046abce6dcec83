"""Noise-free round trips and input handling of lps.pose.solve (thesis §4.3)."""

import numpy as np
import pytest

from lps.conventions import project, rot_z, rotation_from_euler
from lps.pose._result import ambiguity_limits
from lps.pose import PoseResult, solve
from lps.pose._result import rotation_distance_rad
from lps.pose.pnp import solve_epnp

F = 2.6


def scene(rng, n, planar, tilt_deg=30.0, level=False):
    """Random beacons above a random receiver, every beacon in view."""
    while True:
        b = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n),
                             np.full(n, 2.5) if planar else rng.uniform(2.0, 3.0, n)])
        t = np.r_[rng.uniform(-1, 1, 2), rng.uniform(0, 1)]
        a = (0.0, 0.0) if level else np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
        R = rotation_from_euler(a[0], a[1], rng.uniform(-np.pi, np.pi))
        p = project(b, t, R, F)
        s = np.linalg.svd(b - b.mean(0), compute_uv=False)
        if np.all(np.isfinite(p)) and np.all(np.abs(p) < 8.0) and s[1] > 0.2:
            return b, t, R, p


def close(r, t, R, tol=1e-6):
    return np.linalg.norm(r.position_m - t) < tol and rotation_distance_rad(r.R, R) < tol


CASES = [(n, planar, seed) for n in range(4, 9) for planar in (True, False) for seed in range(2)]


@pytest.mark.parametrize("n,planar,seed", CASES)
def test_pnp_methods_recover_tilted_pose(n, planar, seed):
    rng = np.random.default_rng(100 * n + 10 * planar + seed)
    b, t, R, p = scene(rng, n, planar)
    methods = ["ml", "rpnp"] + (["ippe"] if planar else [])
    for m in methods:
        r = solve(b, p, F, method=m)
        assert r.status == "ok", (m, r.reason)
        assert close(r, t, R), (m, r.position_m, t)
        assert r.residual_rms_mm < 1e-6
    if not planar and n >= 5:  # raw OpenCV EPnP is exact only here (see lps.pose.pnp)
        assert close(solve_epnp(b, p, F, refine=False)[0], t, R)


def test_sqpnp_mostly_exact():
    rng = np.random.default_rng(5)
    ok = 0
    for k in range(60):
        b, t, R, p = scene(rng, 4 + k % 5, planar=k % 2 == 0)
        r = solve(b, p, F, method="sqpnp")
        ok += r.status == "ok" and close(r, t, R)
    assert ok >= 54  # OpenCV's SQPnP occasionally stops in a wrong minimum with 4 coplanar points


def test_epnp_with_polish_mostly_exact_also_planar_and_four_points():
    rng = np.random.default_rng(3)
    ok = total = 0
    for k in range(80):
        b, t, R, p = scene(rng, 4 + k % 5, planar=k % 2 == 0)
        r = solve(b, p, F, method="epnp")
        total += 1
        ok += r.status == "ok" and close(r, t, R)
    assert ok / total >= 0.95  # OpenCV EPnP sometimes starts too far off for LM (documented)


@pytest.mark.parametrize("n", range(3, 9))
@pytest.mark.parametrize("planar", [True, False])
def test_aoa_level_receiver_any_layout(n, planar):
    rng = np.random.default_rng(n + 50 * planar)
    for _ in range(5):
        b, t, R, p = scene(rng, n, planar, level=True)
        r = solve(b, p, F, method="aoa")
        assert r.status == "ok", r.reason
        assert close(r, t, R, 1e-9)
        # the level-constrained ML (4-DoF) is unique even with 3 points
        r = solve(b, p, F, method="ml", constraints={"level": True})
        assert r.status == "ok" and close(r, t, R), r.reason
        assert np.all(r.covariance[3:5] == 0) and np.all(r.covariance[:, 3:5] == 0)


def test_aoa_on_tilted_receiver_is_biased_and_says_so_in_the_residual():
    rng = np.random.default_rng(9)
    b, t, _, _ = scene(rng, 4, True)
    p = project(b, t, rotation_from_euler(np.radians(20), 0.0, 0.5), F)
    r = solve(b, p, F, method="aoa")
    # a tilt mostly shifts the image, which AoA absorbs into the position: biased, with a visible misfit
    if r.status == "ok":
        assert np.linalg.norm(r.position_m - t) > 0.1 and r.residual_rms_mm > 1e-3
    else:
        assert r.status == "no_fix" and "level" in r.reason


def test_three_points_p3p_ambiguity_and_prior():
    rng = np.random.default_rng(11)
    for _ in range(10):
        b, t, R, p = scene(rng, 3, planar=False)
        for m in ("rpnp", "ml", "sqpnp"):
            # 6 equations, 6 unknowns: no redundancy, every root is exact -> no fix, the roots listed
            r = solve(b, p, F, method=m)
            assert r.status == "no_fix" and r.position_m is None and "no redundancy" in r.reason, r.reason
            assert any(close(c, t, R) for c in r.alternatives), m  # the truth is among the candidates
            assert all(c.residual_rms_mm < 1e-6 for c in r.alternatives)
        r = solve(b, p, F, method="ml", prior=(t + 0.05, R))
        assert r.status == "ok" and close(r, t, R)
        r = solve(b, p, F, method="ml", constraints={"z_m": t[2]}, prior=(t, R))
        assert r.status == "ok" and close(r, t, R) and r.covariance[2, 2] == 0


def test_ippe_two_fold_ambiguity_is_explicit():
    b = np.array([[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]])
    t, R = np.array([0.1, 0.35, 0.0]), rot_z(0.3)
    p = project(b, t, R, F)
    r = solve(b, p, F, method="ippe")
    assert r.status == "ok" and close(r, t, R) and len(r.alternatives) == 1
    # with noise far larger than the difference of the two solutions' fits, both are plausible
    rng = np.random.default_rng(0)
    statuses = set()
    for _ in range(40):
        q = p + rng.normal(0, 5e-3, p.shape)
        r = solve(b, q, F, method="ippe")
        statuses.add(r.status)
        if r.status == "ambiguous":
            alt = r.alternatives[0]
            # no noise given: the F test of the RMS ratio (2 residual degrees of freedom, lps.pose._result)
            assert alt.residual_rms_mm <= ambiguity_limits(6, 4)[1] * r.residual_rms_mm
            # the prior picks the solution with the closest rotation
            r2 = solve(b, q, F, method="ippe", prior=(alt.position_m, alt.R))
            assert r2.status == "ok" and np.allclose(r2.position_m, alt.position_m)
    assert "ambiguous" in statuses


def test_ambiguity_is_the_likelihood_ratio_test_with_known_noise():
    """With the image noise given, the planar twin is "ambiguous" exactly when its Mahalanobis cost is within
    chi2_6(0.95) = 12.59 of the best (Wilks), whatever the RMS ratio; a twin beyond it leaves the fix "ok"."""
    from lps.pose.crb import information_matrices
    from lps.pose.fast import batch_cost

    b = np.array([[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]])
    t, R = np.array([0.1, 0.35, 0.0]), rot_z(0.3)
    p = project(b, t, R, F)
    rng = np.random.default_rng(3)
    seen = set()
    for sig in (2e-3, 5e-3, 2e-2):
        W = information_matrices(sig, 4)
        for _ in range(15):
            q = p + rng.normal(0, sig, p.shape)
            r = solve(b, q, F, method="ippe", sigma_mm=sig)
            if r.status not in ("ok", "ambiguous") or not r.alternatives:
                continue
            c = [float(batch_cost(b[None], q[None], W[None], np.asarray(x.position_m)[None], np.asarray(x.R)[None], F)[0])
                 for x in [r] + list(r.alternatives)]
            assert (r.status == "ambiguous") == (min(c[1:]) - c[0] <= ambiguity_limits(6, 4)[0] + 1e-9), (r.status, c)
            seen.add(r.status)
    assert seen == {"ok", "ambiguous"}


def test_missing_and_degenerate_inputs():
    b = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
    p = project(b, [0.5, 0.8, 0.0], rot_z(1.0), F)
    q = p.copy()
    q[[1, 3]] = np.nan
    r = solve(b, q, F)
    assert r.status == "no_fix" and r.reason == "fewer than 3 beacons detected (2 of 4)"
    assert r.position_m is None and r.R is None and r.rotation_rad is None
    q = p.copy()
    q[2] = np.nan
    r = solve(b, q, F, method="ippe")
    assert r.status == "no_fix" and "at least 4" in r.reason
    assert solve(b, q, F, method="rpnp").used.tolist() == [True, True, False, True]
    line = np.array([[0, 0, 3.0], [1, 0, 3.0], [2, 0, 3.0], [3, 0, 3.0]])
    assert "collinear" in solve(line, project(line, [0.5, 0.5, 0], np.eye(3), F), F).reason
    dup = b.copy()
    dup[1] = dup[0]
    assert "same position" in solve(dup, p, F).reason
    nonplanar = b + np.array([[0, 0, 0], [0, 0, 0.3], [0, 0, 0], [0, 0, -0.2]])
    assert "coplanar" in solve(nonplanar, project(nonplanar, [0.5, 0.8, 0], np.eye(3), F), F).reason
    # receiver in the beacons' plane: image points collinear
    assert "collinear" in solve(b, np.array([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.5, 0.0]]), F,
                                method="rpnp").reason


@pytest.mark.parametrize("bad", [
    dict(image_points_mm=np.zeros((3, 2))),
    dict(beacons_m=np.zeros((4, 2))),
    dict(image_points_mm=np.array([[0.1, 0.2], [np.inf, 0.0], [0.3, 0.1], [0.0, 0.4]])),
    dict(image_points_mm=np.array([[0.1, 0.2], [np.nan, 0.0], [0.3, 0.1], [0.0, 0.4]])),
    dict(beacons_m=np.array([[1, 0, 3], [0, 1, 3], [np.nan, 1, 3], [0, 0, 3.0]])),
    dict(h_ap_mm=-1.0), dict(h_ap_mm=float("nan")),
    dict(sigma_mm=-1e-3), dict(sigma_mm=np.ones(7)),
    dict(beacons_m="abc"),
])
def test_invalid_inputs_answer_invalid(bad):
    b = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
    args = dict(beacons_m=b, image_points_mm=project(b, [0.5, 0.8, 0], np.eye(3), F), h_ap_mm=F)
    args.update(bad)
    r = solve(**args, method="ml")
    assert isinstance(r, PoseResult) and r.status == "invalid" and r.reason
    assert r.position_m is None


def test_results_never_nan():
    rng = np.random.default_rng(4)
    for _ in range(30):
        b, t, R, p = scene(rng, 4, planar=True)
        q = p + rng.normal(0, 0.3, p.shape)  # wild noise
        for m in ("aoa", "epnp", "ippe", "rpnp", "sqpnp", "ml"):
            r = solve(b, q, F, method=m, sigma_mm=0.3)
            if r.has_pose:
                assert np.all(np.isfinite(r.position_m)) and np.all(np.isfinite(r.rotation_rad))
                assert r.covariance is None or np.all(np.isfinite(r.covariance))
            else:
                assert r.position_m is None and r.reason


def test_ml_covariance_matches_crb_at_truth():
    from lps.pose import pose_crb
    b = np.array([[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]])
    t, R = np.array([0.1, 0.35, 0.0]), np.eye(3)
    r = solve(b, project(b, t, R, F), F, method="ml", sigma_mm=1e-3)
    crb = pose_crb(b, t, R, F, 1e-3)
    # the Laplace covariance is the CRB at the estimate ...
    from lps.pose.ml import ml_covariance
    lap = ml_covariance(b, project(b, t, R, F), F, r, 1e-3, None)
    assert np.allclose(lap, crb, rtol=1e-6, atol=1e-15)
    # ... and the reported (honest, lps.pose.uncertainty) one covers it, close to it where the likelihood is
    # nearly Gaussian (sigma 1 um: the valley's curvature widens the position block by a few per cent)
    D = r.covariance[:3, :3] - crb[:3, :3]
    assert np.linalg.eigvalsh(D).min() >= -1e-12 * np.trace(crb[:3, :3])
    assert np.trace(r.covariance[:3, :3]) <= 1.1 * np.trace(crb[:3, :3])
