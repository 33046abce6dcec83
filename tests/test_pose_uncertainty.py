"""Honest covariances (lps.pose.uncertainty): AoA propagation vs Monte Carlo, Gaussian limit, NEES bounds.

NEES bounds are those of issue 14 (REFERENCES §7): median in [1.0, 4.5], >= 85 % below chi2_3(0.95) = 7.81,
<= 2 % beyond 5 sigma (25). The 10 dB image noise (9 um) is the default deployment's (its ImagePoints).
"""

import numpy as np
import pytest

from lps.constants import TABLE_3_1_BEACONS_M
from lps.conventions import project, rotation_from_euler
from lps.pose import solve
from lps.pose.aoa import solve_aoa
from lps.pose.uncertainty import aoa_covariance

F = 2.6
SIGMA_10DB_MM = 9e-3


def _nees_stats(nees):
    a = np.asarray(nees)
    return float(np.median(a)), float(np.mean(a < 7.81)), float(np.mean(a > 25.0))


def test_aoa_covariance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    b = np.array(TABLE_3_1_BEACONS_M)
    t = np.array([1.1, 0.9, 0.0])
    R = rotation_from_euler(0, 0, np.radians(30))
    p0 = project(b, t, R, F)
    sig = 2e-3   # small enough for the first-order propagation to be the whole story
    S = np.broadcast_to(np.eye(2) * sig**2, (4, 2, 2))
    C = aoa_covariance(b, p0, F, S, solve_aoa)
    est = np.array([solve_aoa(b, p0 + rng.normal(0, sig, p0.shape), F)[0] for _ in range(3000)])
    emp = np.cov(est.T)
    # each variance within the Monte Carlo sampling error (3000 trials: ~2.6 % per variance, 4 sigma)
    assert np.allclose(np.diag(emp), np.diag(C[:3, :3]), rtol=0.12)
    assert np.all(C[3:5] == 0) and C[5, 5] > 0


def test_gaussian_limit_keeps_the_laplace_covariance():
    b = np.array([[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]])
    t, R = np.array([0.1, 0.35, 0.0]), np.eye(3)
    from lps.pose import pose_crb
    r = solve(b, project(b, t, R, F), F, method="ml", sigma_mm=1e-5, constraints={"level": True})
    crb = pose_crb(b, t, R, F, 1e-5, fixed=(3, 4))
    assert np.allclose(r.covariance[:3, :3], crb[:3, :3], rtol=2e-3, atol=1e-6 * np.trace(crb[:3, :3]))


def _default_frames(rng, n, sig):
    b = np.array(TABLE_3_1_BEACONS_M)
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        t = np.array([1.0 + 0.25 * np.cos(a), 1.0 + 0.25 * np.sin(a), 0.0])
        R = rotation_from_euler(0.0, 0.0, a + np.radians(30))
        out.append((b, t, R, project(b, t, R, F) + rng.normal(0, sig, (4, 2))))
    return out


@pytest.mark.parametrize("method,constraints", [("ml", None), ("ml", {"level": True}), ("aoa", None),
                                                ("ippe", None)])
def test_nees_default_geometry_at_10_db(method, constraints):
    """The default deployment's geometry: 6-DoF ml had median NEES 13 and 30 % beyond 5 sigma before."""
    rng = np.random.default_rng(11)
    nees = []
    for b, t, R, p in _default_frames(rng, 60, SIGMA_10DB_MM):
        r = solve(b, p, F, method=method, sigma_mm=SIGMA_10DB_MM, constraints=constraints)
        assert r.has_pose and r.covariance is not None
        e = r.position_m - t
        nees.append(e @ np.linalg.solve(r.covariance[:3, :3], e))
    med, inside, beyond = _nees_stats(nees)
    assert 1.0 <= med <= 4.5 and inside >= 0.85 and beyond <= 0.02, (med, inside, beyond)


@pytest.mark.parametrize("sigma_mm", [SIGMA_10DB_MM, SIGMA_10DB_MM / 100])   # 10 dB and 50 dB
def test_nees_irregular_tilted_layouts(sigma_mm):
    rng = np.random.default_rng(21)
    nees, err = [], []
    for g in range(12):
        n = int(rng.integers(4, 9))
        ceil = rng.uniform(2.5, 4.0)
        b = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), ceil - rng.uniform(0, 0.3, n)])
        t = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0, 1)])
        tilt, az = np.radians(rng.uniform(0, 15)), rng.uniform(0, 2 * np.pi)
        R = rotation_from_euler(tilt * np.cos(az), tilt * np.sin(az), rng.uniform(-np.pi, np.pi))
        p0 = project(b, t, R, F)
        vis = np.all(np.abs(p0) < 1.2, axis=1)      # inside the 2.75 mm aperture's linear field of view
        if vis.sum() < 4:
            continue
        for _ in range(5):
            p = p0[vis] + rng.normal(0, sigma_mm, (int(vis.sum()), 2))
            r = solve(b[vis], p, F, method="ml", sigma_mm=sigma_mm)
            if r.has_pose:
                e = r.position_m - t
                nees.append(e @ np.linalg.solve(r.covariance[:3, :3], e))
                err.append(np.linalg.norm(e))
    assert len(nees) >= 30
    med, inside, beyond = _nees_stats(nees)
    assert 1.0 <= med <= 4.5 and inside >= 0.85 and beyond <= 0.02, (med, inside, beyond)
    if sigma_mm < 1e-3:
        assert np.percentile(err, 90) < 0.02


def test_closed_form_in_a_rejected_basin_is_enclosed_with_the_ml_minimum():
    """A closed form whose refinement lands in another basin than the likelihood's global minimum (here IPPE's
    planar twin, 1.9 m off, its cost 54 above the minimum) gets a covariance around the frame's ML pose plus its offset:
    the truth lies inside it. Analysing only the basin it landed in (search=False) claims centimetres about a
    wrong pose (the truth outside its 95 % ellipsoid; an ippe fix 2.2 m off had NEES 2475 in
    beyond-kasami6-2.5m at 10 dB)."""
    from lps.pose._result import candidate
    from lps.pose.fast import lm_refine
    from lps.pose.pnp import solve_ippe
    from lps.pose.uncertainty import fix_covariance

    # four of beyond-kasami6-2.5m's beacons, a receiver tilted ~10 deg, 10 um image noise (10 dB)
    B = np.array([[0.3, 0.3, 2.5], [1.4, 0.2, 2.5], [2.1, 0.9, 2.5], [1.7, 1.9, 2.5], [0.6, 2.0, 2.5],
                  [0.95, 1.1, 2.5]])
    rng = np.random.default_rng(185)
    b = B[rng.choice(6, 4, replace=False)]
    t = np.array([rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.5), rng.uniform(0, 1)])
    R = rotation_from_euler(*np.radians([rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(0, 360)]))
    sig = 1e-2
    p = project(b, t, R, F) + rng.normal(0, sig, (4, 2))
    S = np.broadcast_to(np.eye(2) * sig**2, (4, 2, 2))
    W = np.broadcast_to(np.eye(2) / sig**2, (4, 2, 2))
    far = max(solve_ippe(b, p, F), key=lambda c: np.linalg.norm(c.position_m - t))
    tt, RR, _, conv = lm_refine(b, p, W, far.position_m[None], far.R[None], F)
    assert conv[0] and np.linalg.norm(tt[0] - t) > 1.0   # a distinct local minimum, a metre off
    wrong = candidate(b, p, tt[0], RR[0], F, "ippe")
    e = wrong.position_m - t
    own = fix_covariance("ippe", b, p, F, wrong, [], S, search=False)[:3, :3]
    assert float(e @ np.linalg.solve(own, e)) > 7.81          # the basin's own extent misses the truth
    C = fix_covariance("ippe", b, p, F, wrong, [], S)[:3, :3]
    assert float(e @ np.linalg.solve(C, e)) < 7.81             # with the ML minimum: honest


def _synthetic_profile(P, profile):
    """A plan around the origin for the Laplace covariance ``P`` and a profile ``Lambda = profile(rho, ray)`` on
    straight rays (the traced path: the ray points themselves), as _likelihood_analysis hands them over."""
    from lps.pose.uncertainty import _profile_plan

    plan = _profile_plan(np.zeros(3), P)
    n_r = plan["n_r"]
    rho = np.asarray(plan["rho"])
    dc = np.array([[profile(r, j) for r in rho] for j in range(n_r)])
    return plan, plan["T"].copy(), dc.reshape(-1)


@pytest.mark.parametrize("batch", [False, True])
def test_profile_covariance_is_the_valley_moment_not_its_enclosure(batch):
    """A 95 % region that is not an ellipse (one ray reaches 1.5x further) keeps its mean extent: the old
    smallest enclosing factor (every boundary point inside) made it 2.25x wider along that ray and about 1.5x
    overall (10 dB fixes of beyond-ls4-irregular: median NEES 1.63 instead of ~2.4). A valley that flattens
    beyond the 95 % region (its 5-sigma crossing 1.3x further out than a Gaussian's) widens it by the
    5-sigma region's mean extent, 1.3² (module doc)."""
    from lps.pose.uncertainty import _profile_finish, profile_finish_batch

    P = np.diag([4e-4, 1e-4, 1e-6])

    def finish(plan, t, dc):
        if batch:
            from lps.pose.uncertainty import profile_plans_batch
            pb = profile_plans_batch(np.zeros((1, 3)), P[None])
            return profile_finish_batch(pb, t, dc, np.zeros(1), [()])[0]
        return _profile_finish(plan, t, dc, 0.0)[0]

    plan, t, dc = _synthetic_profile(P, lambda r, j: r * r)              # Gaussian: P back exactly
    assert np.allclose(finish(plan, t, dc), P, rtol=1e-9)
    stretch = lambda j: 1.5 if j == 0 else 1.0                               # noqa: E731
    plan, t, dc = _synthetic_profile(P, lambda r, j: (r / stretch(j)) ** 2)
    C = finish(plan, t, dc)
    assert np.trace(np.linalg.solve(P, C)) / 3 < 1.2                        # the region's moments, not 2.25x
    from lps.pose.uncertainty import LEVEL_5SIGMA, LEVEL_95
    r95, r5 = np.sqrt(LEVEL_95[3]), np.sqrt(LEVEL_5SIGMA[3])
    # sqrt(Lambda) = rho up to the 95 % radius, then slower: the 5-sigma level reached at 1.3x its Gaussian radius
    slope = (r5 - r95) / (1.3 * r5 - r95)
    slow = lambda r, j: (r if r <= r95 else r95 + (r - r95) * slope) ** 2  # noqa: E731
    plan, t, dc = _synthetic_profile(P, slow)
    C = finish(plan, t, dc)
    assert np.trace(np.linalg.solve(P, C)) / 3 > 1.3
