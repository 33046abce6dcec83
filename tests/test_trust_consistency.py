"""Visibility consistency of candidate poses (issue 14, lps.pose.visibility).

The frame is the held-out scenario's confidently wrong one (beyond-kasami6-3.5m-tilt13, P3, 10 dB, trial 5,
seed 1), written out here as the ImagePoints rows the pipeline produced: 4 valid points within 10-20 um of
the truth, B3 and B5 gated ``outside_fov`` (B5's y ratio saturated, its x ratio a measurement). Before,
ml / rpnp / sqpnp answered ``ok`` with a pose 1.5 m off (NEES 420).
"""

from __future__ import annotations

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.msg import lps_v1_pb2 as pb
from lps.pose import solve
from lps.pose.visibility import contradictions, from_arrays, from_image_points
from lps.qada.geometry import Intrinsics

BEACONS = np.array([[2.35, 2.5, 3.5], [2.22, 1.47, 3.5], [0.23, 1.12, 3.5], [2.13, 0.76, 3.5], [0.43, 2.51, 3.5],
                    [1.45, 1.9, 3.5]])
IDS = ["B1", "B2", "B3", "B4", "B5", "B6"]
# beacon_id, valid, code, x_mm, y_mm, cov_xx, cov_xy, cov_yy, p_x, p_y, sigma_p_x, sigma_p_y
ROWS = [
    ("B1", True, 1, -0.8373841903915252, 0.180327007864357, 0.00016008167022399608, -5.0756398863965124e-06,
     0.00011820394070319207, 0.6090066839211092, -0.13114691481044144, 0.009201700747546776, 0.007907028051255495),
    ("B2", True, 1, 0.17559506681422196, 0.007380924920808735, 9.015208706058434e-05, 9.668747054755145e-06,
     7.26948194674223e-05, -0.12770550313761597, -0.005367945396951807, 0.006905342028307677, 0.006200818691558296),
    ("B3", False, 4, 0.0, 0.0, 0.0, 0.0, 0.0, -0.31202110580612186, 1.0228296661051293, 0.017189271921891243,
     0.0204095282023839),
    ("B4", True, 1, 0.8609853574280423, -0.1216524044146843, 0.0001897601053146697, 1.2294248544373933e-05,
     0.00010089423986602231, -0.6261711690385762, 0.08847447593795223, 0.010018432079096093, 0.007305172712461207),
    ("B5", False, 4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6859409406784475, 1.0013311132111158, 0.017213550276467388,
     0.019331348242261518),
    ("B6", True, 1, -0.3123794506839825, -0.7099321732517235, 0.00011813526949686943, 1.4164465221703853e-05,
     0.00011872446607064429, 0.22718505504289635, 0.5163143078194353, 0.007904730902628644, 0.00792441870460923),
]
INTR = Intrinsics(h_ap_mm=2.6, side_mm=2.75, radius_mm=3.9)
TRUTH_M = np.array([2.2, 1.56, 0.9])
TRUTH_R = rotation_from_euler(0.0, 0.029670597283903602, 1.6231562043547265)


def _msg() -> pb.ImagePoints:
    msg = pb.ImagePoints(model="linear")
    msg.intrinsics.h_ap_mm, msg.intrinsics.side_mm, msg.intrinsics.radius_mm, msg.intrinsics.lam = 2.6, 2.75, 3.9, 1.0
    for bid, valid, code, x, y, cxx, cxy, cyy, px, py, sx, sy in ROWS:
        msg.points.add(beacon_id=bid, valid=valid, code=code, x_mm=x, y_mm=y, cov_xx_mm2=cxx, cov_xy_mm2=cxy,
                       cov_yy_mm2=cyy, p_x=px, p_y=py, sigma_p_x=sx, sigma_p_y=sy, model="linear" if valid else "")
    return msg


def _arrays():
    pts = np.full((6, 2), np.nan)
    cov = np.tile(np.eye(2) * 1e-6, (6, 1, 1))
    for i, r in enumerate(ROWS):
        if r[1]:
            pts[i] = r[3:5]
            cov[i] = [[r[5], r[6]], [r[6], r[7]]]
    return pts, cov


def test_the_diag_frame_is_no_longer_confidently_wrong():
    pts, cov = _arrays()
    vis = from_image_points(_msg(), IDS, INTR)
    assert vis is not None and sorted(vis.index.tolist()) == [2, 4]
    for method in ("ml", "rpnp", "sqpnp"):
        before = solve(BEACONS, pts, 2.6, method, sigma_mm=cov)
        if method != "ml":   # the defect (closed forms without the visibility): ok, 1.5 m off
            assert before.status == "ok" and np.linalg.norm(before.position_m - TRUTH_M) > 1.0
        r = solve(BEACONS, pts, 2.6, method, sigma_mm=cov, visibility=vis)
        if r.status in ("ok", "ambiguous"):
            near = [r] + list(r.alternatives)
            assert min(np.linalg.norm(c.position_m - TRUTH_M) for c in near) < 0.3, method
            if r.status == "ok":     # honest: the truth inside its 95 % ellipsoid (chi2_3(0.95) = 7.81)
                e = r.position_m - TRUTH_M
                assert e @ np.linalg.solve(np.asarray(r.covariance)[:3, :3], e) < 7.81, method
        else:
            assert r.status == "no_fix" and "contradicts" in r.reason, (method, r.reason)
    # ml finds the near-truth minimum from the mirror starts
    r = solve(BEACONS, pts, 2.6, "ml", sigma_mm=cov, visibility=vis)
    assert r.status in ("ok", "ambiguous") and np.linalg.norm(r.position_m - TRUTH_M) < 0.3


def test_without_visibility_ml_finds_the_mirror_minimum_and_says_ambiguous():
    """4 points, 6 unknowns: the mirror search (every P3P root of every 3 points) finds the near-truth
    minimum the closed-form starts missed; it fits within chi2_6(0.95) of the wrong one, so ``ambiguous``
    with it as the alternative, and the covariance encloses both (the truth inside its 95 % ellipsoid)."""
    pts, cov = _arrays()
    r = solve(BEACONS, pts, 2.6, "ml", sigma_mm=cov)
    assert r.status == "ambiguous"
    assert min(np.linalg.norm(c.position_m - TRUTH_M) for c in [r] + list(r.alternatives)) < 0.3
    e = r.position_m - TRUTH_M
    assert e @ np.linalg.solve(np.asarray(r.covariance)[:3, :3], e) < 7.81


def test_the_wrong_pose_is_contradicted_by_the_unsaturated_axis_and_the_truth_is_not():
    pts, cov = _arrays()
    vis = from_image_points(_msg(), IDS, INTR)
    used = ~np.isnan(pts[:, 0])
    wrong = solve(BEACONS, pts, 2.6, "rpnp", sigma_mm=cov)
    assert np.linalg.norm(wrong.position_m - TRUTH_M) > 1.0
    why = contradictions(vis, BEACONS, used, wrong, 2.6, cov[used])
    assert any("reads p_x" in w and "unsaturated" in w for w in why), why

    class _T:
        position_m, R = TRUTH_M, TRUTH_R
    assert contradictions(vis, BEACONS, used, _T, 2.6, cov[used]) == []


@pytest.mark.parametrize("seed", [11, 12])
def test_a_true_pose_is_rarely_contradicted(seed):
    """At the true pose, with the ratios of the QADA model (lps.qada.geometry.ratios: disc clipping and
    saturation included) drawn with their sigma, a gated axis contradicts it at about the gate's alpha
    (1e-3) per axis: far below 2 % over many draws of tilted receivers under this cell."""
    from lps.image_points import gate_k
    from lps.qada.geometry import _ratios_and_sum, linear_gain_mm, spot_centre_from_image_point

    rng = np.random.default_rng(seed)
    k = gate_k()
    flagged = tested = 0
    for _ in range(300):
        t = np.array([rng.uniform(0.3, 2.4), rng.uniform(0.6, 2.4), rng.uniform(0.5, 1.2)])
        R = rotation_from_euler(*np.radians(rng.uniform(-15, 15, 2)), rng.uniform(-np.pi, np.pi))
        s = spot_centre_from_image_point(project(BEACONS, t, R, 2.6), INTR)
        p_true, S = _ratios_and_sum(s, INTR.side_mm, INTR.radius_mm, INTR.delta_rad)
        lit = S > 0
        sig = rng.uniform(0.006, 0.02, (6, 2))
        p = p_true + sig * rng.standard_normal((6, 2))
        gated = lit & np.any(np.abs(p) + k * sig >= 1.0, axis=1)
        used = lit & ~gated
        if used.sum() < 4 or not gated.any():
            continue
        vis = from_arrays(np.flatnonzero(gated), p[gated], sig[gated], INTR)
        # the used points' image-point covariance: the linear model's (u = -g p)
        g = linear_gain_mm(INTR.side_mm, INTR.delta_rad) * INTR.lam
        cov = np.array([np.diag((g * sv) ** 2) for sv in sig[used]])

        class _T:
            position_m = t
        _T.R = R
        tested += int(gated.sum()) * 2
        flagged += len(contradictions(vis, BEACONS, used, _T, 2.6, cov))
    assert tested > 100
    assert flagged / tested < 0.02, (flagged, tested)


def test_pose_stage_builds_the_visibility_and_keeps_the_fix_near_the_truth():
    from lps.beacons.cell import Beacon, CellConfig
    from lps.pipeline import PoseStage, _visibility

    vis = _visibility(_msg(), IDS, 2.6)
    assert vis is not None and vis.saturated[list(vis.index).index(4)].tolist() == [False, True]
    bs = [Beacon(id=b, position_m=p, code_index=i, shift_samples=10 * i) for i, (b, p) in enumerate(zip(IDS, BEACONS))]
    cell = CellConfig(cell_id="kasami6", family="kasami", code_length=63, beacons=bs).validate()
    fixes = {f.method: f for f in PoseStage(cell, ("ml",)).process(_msg())}
    r = fixes["ml"].result
    assert r.status in ("ok", "ambiguous") and np.linalg.norm(r.position_m - TRUTH_M) < 0.3


def _exact_cost(vis, pts, cov, t, R):
    """The ML cost with the gated beacons' unsaturated axes under the exact QADA ratio model (no linearising)."""
    from lps.pose.visibility import _predicted

    used = ~np.isnan(pts[:, 0])
    e = pts[used] - project(BEACONS[used], t, R, 2.6)
    c = float(np.einsum("na,nab,nb->", e, np.linalg.inv(cov[used]), e))
    _, _, p_hat, _, _ = _predicted(vis, BEACONS, t, R, 2.6)
    m = ~vis.saturated
    return c + float(np.sum(((vis.p - p_hat)[m] / vis.sigma_p[m]) ** 2))


def test_ml_fits_the_unsaturated_axes_and_lands_on_the_exact_likelihood_stationary_point():
    """ml with the gated beacons' unsaturated axes inside the fit (lps.pose.ml.refine_with_ratios): on the
    diagnosed frame it lands within 5 cm of the truth (13 cm with the axes as a check only), with the truth
    inside its 95 % ellipsoid, and the pose is a stationary point of the exact cost (the ratio model not
    linearised): no small move of the position lowers it by more than round-off."""
    from lps.pose.visibility import ratio_rows

    pts, cov = _arrays()
    vis = from_image_points(_msg(), IDS, INTR)
    r = solve(BEACONS, pts, 2.6, "ml", sigma_mm=cov, visibility=vis)
    assert r.status == "ok" and "ratio rows" in r.reason
    e = r.position_m - TRUTH_M
    assert np.linalg.norm(e) < 0.05
    assert e @ np.linalg.solve(np.asarray(r.covariance)[:3, :3], e) < 7.81
    rows = ratio_rows(vis, BEACONS, r.position_m, r.R, 2.6)
    assert rows is not None and sorted(rows.index.tolist()) == [2, 4]
    assert all(np.linalg.matrix_rank(W, tol=1e-6 * np.abs(W).max()) == 1 for W in rows.W)   # one axis each
    c0 = _exact_cost(vis, pts, cov, r.position_m, r.R)
    for k in range(3):
        for s in (-1e-4, 1e-4):      # 0.1 mm: the quadratic rise is ~1e-3 of the cost scale, a slope 10x that
            d = np.zeros(3)
            d[k] = s
            assert _exact_cost(vis, pts, cov, r.position_m + d, r.R) > c0 - 1e-6


def test_the_level_batch_leaves_a_frame_with_gated_beacons_to_solve():
    """lps.pose.batch.solve_level_frames: a frame with a visibility is not vectorised (lps.pose.solve tests
    its candidates and fits its unsaturated axes); the frame without one is solved in the batch as before."""
    from lps.pose.batch import solve_level_frames

    pts, cov = _arrays()
    vis = from_image_points(_msg(), IDS, INTR)
    P, S = np.array([pts, pts]), np.array([cov, cov])
    ml, ao = solve_level_frames(BEACONS, P, 2.6, S, [None, None], [None, None], aoa=True, visibility=[vis, None])
    assert ml[0] is None and ao[0] is None
    assert ml[1] is not None and ao[1] is not None
    ml0, _ = solve_level_frames(BEACONS, P[1:], 2.6, S[1:], [None], [None], aoa=True)
    assert np.array_equal(ml0[0].position_m, ml[1].position_m)
    r = solve(BEACONS, pts, 2.6, "ml", sigma_mm=cov, constraints={"level": True}, visibility=vis)
    assert r.status == "ok" and "ratio rows" in r.reason     # what the pipeline gives that frame instead
