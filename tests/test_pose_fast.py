"""Fast pose solver (lps.pose.fast) against the scipy reference; batch API; RPnP exact; quaternions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lps.constants import TABLE_3_1_BEACONS_M
from lps.conventions import project, quaternion_xyzw, rotation_from_euler
from lps.pose import solve, solve_batch
from lps.pose._result import candidate
from lps.pose.fast import basis_for, exp_so3, jacobian, lm_refine
from lps.pose.ml import refine
from lps.pose.pnp import solve_ippe
from lps.pose.rpnp import solve_rpnp

F = 2.6


def _case(rng, n=None, tilt_deg=10.0):
    n = n or int(rng.integers(4, 9))
    b = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(2.4, 3.2, n)])
    ang = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    R = rotation_from_euler(ang[0], ang[1], rng.uniform(-np.pi, np.pi))
    t = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0, 0.8)])
    return b, t, R


def test_residual_curvature_matches_finite_differences():
    rng = np.random.default_rng(1)
    b = rng.uniform(-1, 1, (1, 5, 3))
    b[..., 2] += 3
    t = np.array([[0.1, 0.2, 0.0]])
    R = exp_so3(np.array([[0.1, -0.2, 0.3]]))
    p = rng.normal(0, 0.3, (1, 5, 2))
    We = rng.normal(size=(1, 5, 2))

    def e_of(d):
        return jacobian(b, p, t + d[:3], R @ exp_so3(d[3:])[None], F)[0]

    C = jacobian(b, p, t, R, F, We=We)[2][0]
    eps = 1e-4
    num = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            di, dj = np.eye(6)[i] * eps, np.eye(6)[j] * eps
            num[i, j] = np.sum(We * (e_of(di + dj) - e_of(di - dj) - e_of(dj - di) + e_of(-di - dj))) / (4 * eps**2)
    assert np.abs(C - num).max() < 1e-5 * np.abs(num).max()


@pytest.mark.parametrize("level", [False, True])
def test_lm_refine_equals_scipy_reference(level):
    rng = np.random.default_rng(3)
    starts, cases = [], []
    for _ in range(12):
        b, t, R = _case(rng, n=6, tilt_deg=0.0 if level else 10.0)
        p = project(b, t, R, F) + rng.normal(0, 2e-3, (6, 2))
        W = np.broadcast_to(np.eye(2) / 2e-3**2, (6, 2, 2))
        R0 = R @ exp_so3(rng.normal(0, 0.02, 3))
        if level:
            R0 = rotation_from_euler(0, 0, np.arctan2(R0[1, 0], R0[0, 0]))
        cases.append((b, p, W))
        starts.append((t + rng.normal(0, 0.05, 3), R0))
    ts, Rs, _, conv = lm_refine(np.array([c[0] for c in cases]), np.array([c[1] for c in cases]),
                                np.array([c[2] for c in cases]), np.array([s[0] for s in starts]),
                                np.array([s[1] for s in starts]), F, basis=basis_for(level))
    assert conv.all()
    for i, (b, p, W) in enumerate(cases):
        ref = refine(b, p, F, candidate(b, p, *starts[i], F), W, {"level": True} if level else None)
        assert np.linalg.norm(ts[i] - ref.position_m) < 1e-6
        assert np.linalg.norm(Rs[i] - ref.R) < 1e-6


def test_solve_batch_equals_solve():
    rng = np.random.default_rng(5)
    b = np.array(TABLE_3_1_BEACONS_M)
    R = rotation_from_euler(0.0, 0.0, np.radians(30))
    t = np.array([1.0, 0.9, 0.0])
    sig = 9e-3
    P = project(b, t, R, F)[None] + rng.normal(0, sig, (8, 4, 2))
    P[3, 1] = np.nan                       # a frame with a missing beacon goes through solve()
    S = np.broadcast_to(np.eye(2) * sig**2, (8, 4, 2, 2))
    for cons in ({"level": True}, None):
        fast = solve_batch(b, P, F, "ml", S, cons)
        for f in range(8):
            ref = solve(b, P[f], F, "ml", S[f], None, cons)
            assert fast[f].status == ref.status
            if ref.has_pose:
                assert np.linalg.norm(fast[f].position_m - ref.position_m) < 1e-6
                assert np.allclose(fast[f].covariance, ref.covariance, rtol=1e-4, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_rpnp_exact_on_noise_free_data(seed):
    rng = np.random.default_rng(seed)
    b = np.array(TABLE_3_1_BEACONS_M)  # the square layout where the closed form was 3.5 mm off
    R = rotation_from_euler(*np.radians(rng.uniform(-10, 10, 2)), rng.uniform(-np.pi, np.pi))
    t = np.array([rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5), rng.uniform(0, 1)])
    best = solve_rpnp(b, project(b, t, R, F), F)
    err = min(np.linalg.norm(c.position_m - t) for c in best)
    assert err < 1e-6
    b2, t2, R2 = _case(rng)
    c2 = solve_rpnp(b2, project(b2, t2, R2, F), F)[0]
    assert np.linalg.norm(c2.position_m - t2) < 1e-6


def test_quaternion_matches_scipy():
    for r in Rotation.random(200, random_state=2):
        q = np.array(quaternion_xyzw(r.as_matrix()))
        s = r.as_quat()
        s = s if s[3] >= 0 else -s
        assert np.abs(q - s).max() < 1e-12


def test_ippe_start_refined_like_reference():
    rng = np.random.default_rng(8)
    b = np.array(TABLE_3_1_BEACONS_M)
    R = rotation_from_euler(0.05, -0.03, 1.0)
    t = np.array([0.9, 1.1, 0.2])
    p = project(b, t, R, F) + rng.normal(0, 9e-3, (4, 2))
    W = np.broadcast_to(np.eye(2) / 9e-3**2, (4, 2, 2))
    for c in solve_ippe(b, p, F):
        ref = refine(b, p, F, c, W)
        ts, Rs, _, conv = lm_refine(b, p[None], W[None], c.position_m[None], c.R[None], F)
        assert conv[0] and np.linalg.norm(ts[0] - ref.position_m) < 1e-6
