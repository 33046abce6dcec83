"""IPPE on a layout slightly off its plane, and the fit check with known image noise."""

import numpy as np

from lps.constants import TABLE_3_1_BEACONS_M
from lps.conventions import project, rotation_from_euler
from lps.pose import solve


def test_ippe_solves_a_beacon_surveyed_1_cm_off_the_plane():
    b = np.array(TABLE_3_1_BEACONS_M)
    b[2, 2] += 0.01
    R = rotation_from_euler(0.0, 0.0, np.radians(120))
    t = np.array([1.2, 0.8, 0.0])
    u = project(b, t, R, 2.6)
    res = solve(b, u, 2.6, method="ippe")
    assert res.status in ("ok", "ambiguous"), res.reason
    best = min([res.position_m, *[c.position_m for c in res.alternatives]], key=lambda p: np.linalg.norm(p - t))
    assert np.linalg.norm(best - t) < 0.10   # closed form on the best-fit plane; ml refines further


def test_noisy_fixes_are_kept_when_the_residual_matches_the_noise():
    rng = np.random.default_rng(0)
    b = np.array(TABLE_3_1_BEACONS_M)
    R = rotation_from_euler(0.0, 0.0, np.radians(30))
    t = np.array([1.5, 1.4, 0.0])
    sigma = 0.02  # mm: large against the ~0.4 mm spread of the image points
    kept = 0
    for _ in range(50):
        u = project(b, t, R, 2.6) + rng.normal(0, sigma, (4, 2))
        kept += solve(b, u, 2.6, method="aoa", sigma_mm=sigma).status == "ok"
    assert kept >= 45
    # a pose that cannot explain the image points is still refused
    u = project(b, t, R, 2.6)
    u[0] = -u[0] * 3
    assert solve(b, u, 2.6, method="aoa", sigma_mm=1e-3).status == "no_fix"
