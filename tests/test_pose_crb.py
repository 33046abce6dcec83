"""Cramér-Rao bound of the pose (REFERENCES §4) and the statistical efficiency of the ML solver."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.pose import pose_crb, solve
from lps.pose.crb import image_jacobian

SQUARE = np.array([[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]])
REF_POS = np.array([0.10, 0.35, 0.0])  # the layout that reproduces REFERENCES §4 (documented in crb.py)


def test_references_number():
    C = pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, 1e-3)
    per_axis_mm = np.sqrt(np.diag(C[:3, :3])) * 1e3
    assert np.sqrt(np.trace(C[:3, :3])) * 1e3 == pytest.approx(16.0, abs=0.05)
    assert per_axis_mm == pytest.approx([11.2, 11.0, 2.9], abs=0.05)
    Ck = pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, 1e-3, known_rotation=True)
    assert np.sqrt(np.trace(Ck[:3, :3])) * 1e3 == pytest.approx(1.8, abs=0.1)  # REFERENCES: 1.8 mm
    assert np.all(Ck[3:] == 0)


def test_jacobian_matches_finite_differences():
    b = SQUARE + [[0, 0, 0], [0, 0, 0.2], [0, 0, 0], [0, 0, -0.1]]
    ang = np.array([0.2, -0.1, 1.0])
    t = np.array([0.1, -0.2, 0.3])
    G = image_jacobian(b, t, rotation_from_euler(*ang), 2.6)
    x0 = np.r_[t, ang]
    h = 1e-6
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = h
        pp = project(b, (x0 + dx)[:3], rotation_from_euler(*(x0 + dx)[3:]), 2.6)
        pm = project(b, (x0 - dx)[:3], rotation_from_euler(*(x0 - dx)[3:]), 2.6)
        assert np.allclose((pp - pm) / (2 * h), G[:, :, k], atol=1e-6)


def test_crb_scales_with_sigma_and_accepts_covariances():
    C1 = pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, 1e-3)
    C2 = pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, 2e-3)
    assert np.allclose(C2, 4 * C1)
    S = np.broadcast_to(np.eye(2) * 1e-6, (4, 2, 2))
    assert np.allclose(pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, S), C1)
    assert np.allclose(pose_crb(SQUARE, REF_POS, np.eye(3), 2.6, np.full(4, 1e-3)), C1)


EFF_LAYOUTS = [
    ("ref16", SQUARE, REF_POS, (0.0, 0.0, 0.3), 1e-3),
    ("nonplanar", np.array([[0.3, -1.1, 2.5], [0.9, 0.8, 2.6], [-0.7, 0.7, 2.65], [-0.7, -0.1, 2.7],
                            [-0.5, -0.5, 3.0], [0.9, -0.5, 2.85]]), np.array([0.2, -0.1, 0.3]),
     (np.radians(10), np.radians(-5), 0.8), 1e-3),
    ("planar8-tilted", np.column_stack([1.2 * np.cos(np.arange(8) * np.pi / 4), 0.9 * np.sin(np.arange(8) * np.pi / 4),
                                        np.full(8, 3.0)]), np.array([-0.3, 0.4, 0.0]),
     (np.radians(-15), np.radians(8), 2.0), 2e-3),
]


@pytest.mark.slow
@pytest.mark.parametrize("name,b,t,ang,sigma", EFF_LAYOUTS, ids=[x[0] for x in EFF_LAYOUTS])
def test_ml_is_efficient(name, b, t, ang, sigma):
    """Position RMSE of ML over 500 trials within 1.15x the CRB (and not implausibly below it)."""
    R = rotation_from_euler(*ang)
    p0 = project(b, t, R, 2.6)
    bound = np.sqrt(np.trace(pose_crb(b, t, R, 2.6, sigma)[:3, :3]))
    rng = np.random.default_rng(2024)
    err, refused = [], 0
    for _ in range(500):
        r = solve(b, p0 + rng.normal(0, sigma, p0.shape), 2.6, method="ml", sigma_mm=sigma)
        if not r.has_pose and r.reason.startswith("inconsistent fit"):
            refused += 1      # the goodness-of-fit test refuses a right frame with probability 1e-3 by design
            continue
        assert r.has_pose, r.reason
        err.append(r.position_m - t)
    assert refused <= 3       # Binomial(500, 1e-3): P(> 3) = 1.7e-3
    rmse = np.sqrt(np.mean(np.sum(np.square(err), axis=1)))
    ratio = rmse / bound
    print(f"{name}: ML RMSE {rmse * 1e3:.2f} mm, CRB {bound * 1e3:.2f} mm, ratio {ratio:.3f}")
    assert 0.85 < ratio < 1.15
