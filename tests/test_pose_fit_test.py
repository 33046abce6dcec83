"""The 6-DoF goodness-of-fit test (lps.pose.ml.fit_test, issue 14): an image point off its model by many
sigma (a saturated ratio that passed the field-of-view gate: its spot placed at the edge of the linear
region while it lies beyond) is refused, not reported as a confident fix; right frames pass at the rate
1 - alpha."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.pose import solve
from lps.pose.ml import FIT_TEST_ALPHA

B5 = np.array([[0.4, 0.3, 3.0], [1.9, 0.5, 3.0], [1.2, 1.6, 3.0], [0.3, 1.5, 3.0], [1.6, 1.4, 3.0]])
T = np.array([0.9, 0.8, 0.4])
R = rotation_from_euler(np.radians(4.0), np.radians(-3.0), 1.0)
SIGMA = 2e-4          # mm: ~50 dB


@pytest.mark.parametrize("method", ["ml", "ippe", "epnp", "sqpnp", "rpnp"])
def test_point_off_its_model_is_refused(method):
    rng = np.random.default_rng(7)
    p = project(B5, T, R, 2.6) + rng.normal(0, SIGMA, (5, 2))
    assert solve(B5, p, 2.6, method=method, sigma_mm=SIGMA).status == "ok"
    p[0, 0] += 20 * SIGMA          # the edge of the linear region instead of 4 um beyond it
    r = solve(B5, p, 2.6, method=method, sigma_mm=SIGMA)
    assert r.status == "no_fix" and r.position_m is None
    assert r.reason.startswith("inconsistent fit"), r.reason


def test_right_frames_pass_at_the_rate_one_minus_alpha():
    rng = np.random.default_rng(11)
    p0 = project(B5, T, R, 2.6)
    n = 400
    refused = sum(solve(B5, p0 + rng.normal(0, SIGMA, p0.shape), 2.6, method="ml", sigma_mm=SIGMA).reason
                  .startswith("inconsistent fit") for _ in range(n))
    assert refused <= 3            # Binomial(400, 1e-3): P(> 3) = 7e-4
    assert FIT_TEST_ALPHA == 1e-3


def test_no_redundancy_is_not_tested():
    p = project(B5[:3], T, R, 2.6)
    p[0, 0] += 0.05
    r = solve(B5[:3], p, 2.6, method="ml", sigma_mm=SIGMA)
    assert not r.reason.startswith("inconsistent fit")


def test_three_beacons_and_the_unsaturated_axes_of_gated_ones_give_a_fix():
    """Issue 14 Build 1 (low ceiling, deploy/scenarios/beyond-kasami6-2.6m-tilt12.toml): 3 beacons inside
    the linear region and 3 with one axis saturated. The 3 points alone fit every P3P root exactly (no_fix);
    the unsaturated axes of the others are the redundancy: ml answers the right root, consistently."""
    from lps.pose.crb import pose_crb
    from lps.pose.visibility import from_arrays
    from lps.qada.geometry import Intrinsics, in_field_of_view, ratios, spot_centre_from_image_point

    intr = Intrinsics(h_ap_mm=2.6, side_mm=2.75)
    b = np.array([[0.5, 0.4, 2.6], [1.9, 0.3, 2.6], [2.6, 1.5, 2.6], [1.6, 2.0, 2.6], [0.4, 2.9, 2.6],
                  [2.3, 3.1, 2.6]])
    t, R = np.array([2.0, 2.2, 0.5]), rotation_from_euler(0.0, np.radians(-5.0), np.radians(40.0))
    u = project(b, t, R, 2.6)
    s = spot_centre_from_image_point(u, intr)
    inside = in_field_of_view(s, intr, "linear")
    assert inside.sum() == 3
    sig_p = 2e-4
    rng = np.random.default_rng(3)
    pr = np.clip(ratios(s, intr) + rng.normal(0, sig_p, (6, 2)), -1.0, 1.0)
    sig_u = 0.5 * intr.side_mm * sig_p
    pts = np.where(inside[:, None], u + rng.normal(0, sig_u, u.shape), np.nan)
    cov = np.broadcast_to(np.eye(2) * sig_u ** 2, (6, 2, 2))
    alone = solve(b, pts, 2.6, method="ml", sigma_mm=cov)
    assert alone.status == "no_fix" and alone.position_m is None
    gated = np.flatnonzero(~inside)
    vis = from_arrays(gated, pr[gated], np.full((len(gated), 2), sig_p), intr)
    r = solve(b, pts, 2.6, method="ml", sigma_mm=cov, visibility=vis)
    assert r.status in ("ok", "ambiguous"), r.reason
    assert "ratio rows" in r.reason
    e = np.asarray(r.position_m) - t
    assert e @ np.linalg.solve(np.asarray(r.covariance)[:3, :3], e) < 25.0       # within 5 sigma
    assert np.linalg.norm(e) < 5 * np.sqrt(np.trace(pose_crb(b[inside], t, R, 2.6, sig_u)[:3, :3]))
