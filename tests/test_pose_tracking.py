"""PoseTracker: tightly coupled EKF on image points with chi-square gating."""

import numpy as np

from lps.conventions import project, rotation_from_euler
from lps.pose.tracking import GATE_CHI2_2DOF_99, PoseTracker

B = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4],
              [1.0, 1.0, 3.2]])


def truth(ts):
    t = np.array([0.3 + 0.1 * ts, 0.5 + 0.05 * ts, 0.0])
    return t, rotation_from_euler(0.02, -0.01, 0.5 + 0.1 * ts)


def test_gate_value():
    assert abs(GATE_CHI2_2DOF_99 - 9.2103) < 1e-3


def test_tracks_and_rejects_outliers():
    rng = np.random.default_rng(0)
    sigma = 2e-3
    trk = PoseTracker(2.6, accel_std_m_s2=0.05, ang_accel_std_rad_s2=0.05)
    errs, rejected_outlier = [], 0
    for k in range(60):
        ts = 0.1 * k
        t, R = truth(ts)
        p = project(B, t, R, 2.6) + rng.normal(0, sigma, (len(B), 2))
        if k % 10 == 5:
            p[2] += 0.2  # a reflection: 0.2 mm off, 100 sigma
        if k % 7 == 3:
            p[4] = np.nan  # not detected
        r = trk.update(ts, B, p, sigma)
        assert r.status == "ok", r.reason
        if k % 10 == 5 and k > 0:
            rejected_outlier += (2 in trk.last_rejected) and not r.used[2]
        if k >= 20:
            errs.append(np.linalg.norm(r.position_m - t))
    assert rejected_outlier == 6
    assert trk.rejections >= 6
    assert trk.rejections <= 6 + 10  # few false rejections of good points (1 % each)
    assert np.sqrt(np.mean(np.square(errs))) < 0.05
    assert r.covariance.shape == (6, 6) and np.all(np.isfinite(r.covariance))


def test_updates_with_two_beacons_and_reinitialises():
    sigma = 1e-3
    trk = PoseTracker(2.6)
    t, R = truth(0.0)
    assert not trk.initialised
    r = trk.update(0.0, B, project(B, t, R, 2.6), sigma)
    assert r.status == "ok" and trk.initialised
    p = project(B, t, R, 2.6)
    p[2:] = np.nan
    r = trk.update(0.1, B, p, sigma)  # tightly coupled: two beacons still update
    assert r.status == "ok" and r.used.sum() == 2
    # the receiver jumps by 0.67 m: every beacon agrees with the frame's own fix, so the process noise is
    # scaled up to explain the move (maximum likelihood, lps.pose.tracking "Process noise") and the filter
    # follows at once; it used to reject three good frames and then re-initialise
    t2 = t + [0.6, -0.3, 0.0]
    r = trk.update(0.2, B, project(B, t2, R, 2.6), sigma)
    assert r.status == "ok" and r.used.all() and trk.last_process_scale[0] > 1.0
    assert np.linalg.norm(r.position_m - t2) < 1e-3


def test_first_update_without_fix_is_no_fix():
    trk = PoseTracker(2.6)
    p = np.full((len(B), 2), np.nan)
    r = trk.update(0.0, B, p, 1e-3)
    assert r.status == "no_fix" and not trk.initialised


def test_level_tracker_holds_alpha_beta_and_beats_the_6dof_tracker_and_per_frame_fixes():
    """level=True (the thesis' robot case): alpha = beta = 0 exactly, and with four coplanar beacons 3.4 m away
    the 4-DoF track is far better than the 6-DoF one and better than the per-frame ml-level fixes."""
    from lps.pose import solve

    b4 = B[:4]
    rng = np.random.default_rng(3)
    sigma = 9e-3                                       # ~ the image noise of SNR 10 dB (mm)
    lvl, full = PoseTracker(2.6, accel_std_m_s2=0.05, level=True), PoseTracker(2.6, accel_std_m_s2=0.05)
    e_lvl, e_full, e_fix = [], [], []
    for k in range(120):
        ts = 0.5 * k
        t = np.array([1.0 + 0.25 * np.cos(ts / 10), 1.0 + 0.25 * np.sin(ts / 10), 0.0])
        R = rotation_from_euler(0.0, 0.0, 0.5 + ts / 10)
        p = project(b4, t, R, 2.6) + rng.normal(0, sigma, (4, 2))
        a, f = lvl.update(ts, b4, p, sigma), full.update(ts, b4, p, sigma)
        fix = solve(b4, p, 2.6, method="ml", sigma_mm=sigma, constraints={"level": True})
        assert a.status == "ok" and a.rotation_rad[0] == 0.0 and a.rotation_rad[1] == 0.0
        assert np.all(a.covariance[3:5] == 0.0)
        if k >= 20:
            e_lvl.append(np.linalg.norm(a.position_m - t))
            e_full.append(np.linalg.norm(f.position_m - t))
            if fix.has_pose:       # the level model's test rejects a level frame with probability 1e-3
                e_fix.append(np.linalg.norm(fix.position_m - t))
    assert len(e_fix) >= 100 - 2
    rms = {n: float(np.sqrt(np.mean(np.square(e)))) for n, e in (("level", e_lvl), ("full", e_full), ("fix", e_fix))}
    print("RMS 3D error (m):", rms)
    assert rms["level"] < 0.25 * rms["full"] and rms["level"] < 0.8 * rms["fix"], rms


def test_rotvec_jacobian_matches_finite_differences():
    from scipy.spatial.transform import Rotation

    from lps.pose.tracking import image_jacobian_rotvec

    t = np.array([0.4, 0.7, 0.1])
    R = rotation_from_euler(0.2, -0.3, 1.1)
    G = image_jacobian_rotvec(B, t, R, 2.6)
    eps = 1e-6
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        up = project(B, t + d[:3], R @ Rotation.from_rotvec(d[3:]).as_matrix(), 2.6)
        dn = project(B, t - d[:3], R @ Rotation.from_rotvec(-d[3:]).as_matrix(), 2.6)
        np.testing.assert_allclose(G[:, :, j], (up - dn) / (2 * eps), rtol=1e-5, atol=1e-8)


def test_tracks_through_beta_90_degrees():
    """Beacons on a wall, the receiver looking at it and pitching through beta = 90 deg (the Euler angles'
    gimbal lock): the multiplicative orientation state tracks it without a jump."""
    wall = np.array([[3.0, 0.4, 0.8], [3.0, 1.6, 0.9], [3.0, 1.5, 2.1], [3.0, 0.5, 2.0], [3.2, 1.0, 1.4]])
    rng = np.random.default_rng(1)
    trk = PoseTracker(2.6, accel_std_m_s2=0.05, ang_accel_std_rad_s2=0.2)
    pos_err, ang_err = [], []
    for k in range(100):
        ts = 0.1 * k
        t = np.array([0.5, 0.9 + 0.02 * ts, 1.3])
        R = rotation_from_euler(0.0, np.radians(90.0 + 12.0 * np.sin(ts / 2)), 0.05)
        p = project(wall, t, R, 2.6) + rng.normal(0, 1e-3, (len(wall), 2))
        r = trk.update(ts, wall, p, 1e-3)
        assert r.status == "ok", r.reason
        assert np.all(np.isfinite(r.covariance)) or abs(r.rotation_rad[1]) > np.radians(89.0)
        if k >= 10:
            pos_err.append(np.linalg.norm(r.position_m - t))
            c = (np.trace(r.R.T @ R) - 1.0) / 2.0
            ang_err.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    print("max errors through beta = 90 deg (m, deg):", max(pos_err), max(ang_err))
    assert max(pos_err) < 0.03 and max(ang_err) < 1.0, (max(pos_err), max(ang_err))   # Euler state: 2.5 deg


def test_widen_valley_sets_the_position_block_and_keeps_the_valley():
    """widen_valley: the position block becomes the given one; the rotation's regression on the position
    (the valley's slope) and its residual covariance are kept; nothing changes for the same block."""
    from lps.pose.tracking import widen_valley

    rng = np.random.default_rng(0)
    A = rng.normal(size=(12, 12))
    P = A @ A.T + 0.1 * np.eye(12)
    G = rng.normal(size=(3, 3))
    C_new = 4.0 * (G @ G.T + 0.5 * np.eye(3))
    pos, rot = [0, 1, 2], [6, 7, 8]
    Q = widen_valley(P, C_new)
    np.testing.assert_allclose(Q[np.ix_(pos, pos)], C_new, rtol=1e-10, atol=1e-12)
    slope = lambda M: np.linalg.solve(M[np.ix_(pos, pos)], M[np.ix_(pos, rot)]).T   # noqa: E731
    resid = lambda M: M[np.ix_(rot, rot)] - slope(M) @ M[np.ix_(pos, rot)]           # noqa: E731
    np.testing.assert_allclose(slope(Q), slope(P), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(resid(Q), resid(P), rtol=1e-9, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    np.testing.assert_allclose(widen_valley(P, P[np.ix_(pos, pos)]), P, rtol=1e-10, atol=1e-12)


def _circle_nees(seed: int, n: int, period_s: float) -> np.ndarray:
    """The 6-DoF tracker on the default deployment's circle (thesis Table 3.1 beacons, receiver level on the
    floor, r = 0.25 m in 60 s), pin-hole image points with the SNR-10-dB noise (9 um); position NEES."""
    b = B[:4]
    sig = 0.009
    rng = np.random.default_rng(seed)
    trk = PoseTracker(2.6)
    out = []
    for k in range(n):
        ts = k * period_s
        a = 2 * np.pi * ts / 60.0
        pos = np.array([1.0 + 0.25 * np.cos(a), 1.0 + 0.25 * np.sin(a), 0.0])
        R = rotation_from_euler(0.0, 0.0, a + np.pi / 6)
        r = trk.update(ts, b, project(b, pos, R, 2.6) + rng.normal(0.0, sig, (4, 2)), sig)
        assert r.status == "ok"
        e = r.position_m - pos
        out.append(float(e @ np.linalg.solve(r.covariance[:3, :3], e)))
    return np.array(out)


def test_6dof_track_is_consistent_at_20hz_in_the_tilt_position_valley():
    """Issue 14: at 20 frames/s the 6-DoF track was overconfident (its Joseph covariance, the MAP cost's
    curvature, is narrower than the valley's extent; the error then wandered along the valley with a
    covariance decimetres too small: 77.5 % inside the 95 % ellipsoid, 5.5 % beyond 5 sigma on this run). The
    posterior's extent and the prior's fading factor bring it to the issue's goals."""
    nees = _circle_nees(seed=4, n=200, period_s=0.05)
    assert 1.0 <= np.median(nees) <= 4.5
    assert np.mean(nees < 7.815) >= 0.85
    assert np.mean(nees > 25.0) <= 0.02
