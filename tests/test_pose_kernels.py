"""Compiled pose kernels (lps.pose._kernels) against their numpy reference (lps.pose.fast, backend="numpy")."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.pose import fast, solve, warm_up

H = 2.6


def _case(rng, n, tilt_deg=12.0):
    b = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(2.4, 3.6, n)])
    ang = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    R = rotation_from_euler(ang[0], ang[1], rng.uniform(-np.pi, np.pi))
    t = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0, 0.8)])
    return b, t, R


def _stack(rng, n, frames=6, sigma=2e-3, masked=False):
    b, t, R = _case(rng, n)
    p = project(b, t, R, H)[None] + rng.normal(0, sigma, (frames, n, 2))
    s = rng.uniform(0.5, 2.0, (frames, n)) * sigma
    W = np.eye(2)[None, None] / (s[..., None, None] ** 2)
    W[..., 0, 1] = W[..., 1, 0] = 0.2 * np.sqrt(W[..., 0, 0] * W[..., 1, 1])   # correlated axes
    if masked:   # a missing beacon: NaN point, zero weight
        p[:, 0] = np.nan
        W[:, 0] = 0.0
    t0 = t + rng.normal(0, 0.05, (frames, 3))
    R0 = np.array([R @ fast.exp_so3(rng.normal(0, 0.05, 3)) for _ in range(frames)])
    return b, p, W, t0, R0


BASES = {"6dof": None, "level": fast.basis_for(True, False), "z_fixed": fast.basis_for(False, True),
         "level_z": fast.basis_for(True, True)}


@pytest.mark.parametrize("basis", list(BASES))
@pytest.mark.parametrize("newton", [True, False])
def test_lm_kernel_equals_numpy_reference(basis, newton):
    rng = np.random.default_rng(11 + 2 * list(BASES).index(basis) + newton)
    A = BASES[basis]
    n_conv_differs = 0
    for trial in range(24):
        n = 3 + trial % 6                                              # 3..8 beacons
        b, p, W, t0, R0 = _stack(rng, n, masked=(trial % 4 == 0 and n > 3))
        ref = fast._lm_refine(b, p, W, t0, R0, H, A, 30, 1e-10, newton, backend="numpy")
        got = fast._lm_refine(b, p, W, t0, R0, H, A, 30, 1e-10, newton, backend="numba")
        assert np.all(np.isfinite(got[0])) and np.all(np.isfinite(got[1]))
        # the same minimum: 1e-6 m / 1e-6 rad (in practice ~1e-10; a budget-limited linear convergence
        # differs by round-off in where it stops)
        assert np.max(np.abs(got[0] - ref[0])) <= 1e-6
        assert np.max(np.abs(got[1] - ref[1])) <= 1e-6
        assert np.allclose(got[2], ref[2], rtol=1e-9, atol=1e-9)
        # convergence flags agree except where the last step is at the tolerance (round-off decides)
        n_conv_differs += int(np.sum(got[3] != ref[3]))
    assert n_conv_differs <= 2


def test_kernel_broadcast_rows_and_per_frame_budget():
    rng = np.random.default_rng(5)
    b, p, W, t0, R0 = _stack(rng, 5, frames=8)
    its = np.array([0, 1, 2, 5, 30, 30, 3, 30])
    tol = np.array([1e-10] * 4 + [1e-3, 1e-10, 1e-10, 1e-10])
    A = np.broadcast_to(fast.basis_for(True, False), (8, 6, 4))
    ref = fast._lm_refine(b, p, W[0], t0, R0, H, A, its, tol, backend="numpy")
    got = fast._lm_refine(b, p, W[0], t0, R0, H, A, its, tol, backend="numba")
    assert np.array_equal(got[0][0], t0[0])   # a zero budget leaves the start
    assert np.max(np.abs(got[0] - ref[0])) <= 1e-9 and np.max(np.abs(got[1] - ref[1])) <= 1e-9
    assert np.array_equal(got[3], ref[3])


def test_kernel_failures_signalled_like_the_reference():
    rng = np.random.default_rng(8)
    b, p, W, t0, R0 = _stack(rng, 4, frames=3)
    # a start behind the beacons: infinite cost, not refined, not converged, no NaN
    t0[1, 2] = 10.0
    # a frame whose points carry no weight: singular normal equations (least-squares fallback)
    W[2] = 0.0
    for backend in ("numpy", "numba"):
        t, R, c, conv = fast._lm_refine(b, p, W, t0, R0, H, None, 30, 1e-10, True, backend=backend)
        assert np.isinf(c[1]) and not conv[1] and np.array_equal(t[1], t0[1])
        assert np.all(np.isfinite(t)) and np.all(np.isfinite(R))
        assert conv[0]
    ref = fast._lm_refine(b, p, W, t0, R0, H, None, 30, 1e-10, True, backend="numpy")
    got = fast._lm_refine(b, p, W, t0, R0, H, None, 30, 1e-10, True, backend="numba")
    assert np.array_equal(got[3], ref[3])
    assert np.max(np.abs(got[0] - ref[0])) <= 1e-9


def test_cost_and_information_kernels_equal_reference():
    from lps.pose import _kernels

    rng = np.random.default_rng(2)
    b, p, W, t0, R0 = _stack(rng, 7, frames=5, masked=True)
    p0 = np.where(np.isfinite(p), p, 0.0)
    bb = np.broadcast_to(b, p.shape[:2] + (3,))
    assert np.allclose(fast.batch_cost(bb, p0, W, t0, R0, H), fast.batch_cost(bb, p0, W, t0, R0, H, backend="numpy"),
                       rtol=1e-12)
    A = fast.basis_for(True, False)
    info = _kernels.information_batch(b[None], W, t0, R0, H, A[None])
    assert np.allclose(info, fast.information(b, W, t0, R0, H, A), rtol=1e-10, atol=1e-6)
    w = rng.normal(0, 0.5, (9, 3))
    w[0] = 1e-9
    assert np.allclose(_kernels.exp_so3_batch(w), fast.exp_so3(w), atol=1e-15)


def test_solve_same_answers_and_covariances_on_both_backends(monkeypatch):
    """The whole solver (closed forms, ML, honest covariance) gives the same fix on the compiled path."""
    rng = np.random.default_rng(21)
    for trial in range(6):
        n = 4 + trial % 4
        b, t, R = _case(rng, n)
        p = project(b, t, R, H) + rng.normal(0, 3e-3, (n, 2))
        sig = np.broadcast_to(np.eye(2) * (3e-3) ** 2, (n, 2, 2))
        for method, cons in (("aoa", None), ("ippe", None), ("rpnp", None), ("ml", {"level": True}), ("ml", None)):
            out = {}
            for backend in ("numpy", "numba"):
                monkeypatch.setattr(fast, "BACKEND", backend)
                out[backend] = solve(b, p, H, method, sig, constraints=cons)
            a, c = out["numpy"], out["numba"]
            assert a.status == c.status, (trial, method)
            if not a.has_pose:
                continue
            assert np.max(np.abs(a.position_m - c.position_m)) <= 1e-6, (trial, method)
            assert np.max(np.abs(a.R - c.R)) <= 1e-6, (trial, method)
            if a.covariance is not None:
                scale = np.max(np.abs(a.covariance))
                rel = np.max(np.abs(a.covariance - c.covariance)) / scale
                assert rel <= 1e-7, (trial, method)   # measured <= 3e-9 (where LM stops: round-off)


def test_warm_up_compiles_every_kernel():
    assert warm_up() >= 0.0
    from lps.pose import _kernels

    for k in (_kernels.lm_batch, _kernels.cost_batch, _kernels.information_batch, _kernels.exp_so3_batch,
              _kernels.reprojection_rms, _kernels.rpnp_polynomial, _kernels.rpnp_poses, _kernels.polish_roots):
        assert k.signatures, k


def test_reprojection_rms_kernel_equals_reference(monkeypatch):
    from lps.pose._result import reprojection_rms_mm

    rng = np.random.default_rng(4)
    for trial in range(20):
        b, t, R = _case(rng, 3 + trial % 6)
        p = project(b, t, R, H) + rng.normal(0, 1e-3, (len(b), 2))
        if trial % 5 == 1:
            p[0] = np.nan                       # NaN point: NaN, as the reference
        if trial % 5 == 2:
            t = t + np.array([0, 0, 3.0])       # above a beacon: inf
        got = reprojection_rms_mm(b, p, t, R, H)
        monkeypatch.setattr(fast, "BACKEND", "numpy")
        ref = reprojection_rms_mm(b, p, t, R, H)
        monkeypatch.setattr(fast, "BACKEND", "numba")
        assert (np.isnan(got) and np.isnan(ref)) or got == pytest.approx(ref, rel=1e-12), (trial, got, ref)


def test_rpnp_closed_form_kernel_equals_numpy_reference():
    """RPnP's compiled closed form (roots of F' by the companion matrix, the pose per root) gives the same
    candidates as the numpy reference: closed-form poses to the conditioning of the roots (clustered roots
    of the degree-7 F' near x = 1 move by ~1e-8 between LAPACK's real and complex eigenvalue routines), and
    after the polish the same best pose (N >= 4) or the same set of P3P roots (N = 3)."""
    from lps.pose import rpnp

    rng = np.random.default_rng(11)
    checked = 0
    for trial in range(80):
        n = 3 + trial % 5
        b, t, R = _case(rng, n)
        p = project(b, t, R, H) + rng.normal(0, 1e-3, (n, 2))
        ref = rpnp._closed_candidates_numpy(b, p, H)
        got = rpnp._closed_candidates(b, p, H)
        assert len(got) == len(ref)
        for a, c in zip(ref, got):
            assert np.allclose(a.position_m, c.position_m, atol=1e-4) and np.allclose(a.R, c.R, atol=1e-4)
        polished = {}
        for name, fn in (("ref", rpnp._closed_candidates_numpy), ("got", rpnp._closed_candidates)):
            orig = rpnp._closed_candidates
            rpnp._closed_candidates = fn
            try:
                polished[name] = rpnp.solve_rpnp(b, p, H)
            finally:
                rpnp._closed_candidates = orig
        A, B = polished["ref"], polished["got"]
        if n >= 4:
            assert np.allclose(A[0].position_m, B[0].position_m, atol=1e-6)
        else:
            for a in A:
                assert min(np.abs(a.position_m - c.position_m).max() for c in B) < 1e-6
        checked += 1
    assert checked == 80


def test_rpnp_closed_form_kernel_degenerate_signalled():
    from lps.errors import LpsError
    from lps.pose import rpnp

    b = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0], [0.0, 1.0, 3.0]])
    for fn in (rpnp._closed_candidates_numpy, rpnp._closed_candidates):
        with pytest.raises(LpsError):
            fn(b[:2], np.zeros((2, 2)), H)


def test_rank_one_rows_same_minimum_on_both_backends():
    """A gated-out beacon's unsaturated axis enters the fit as a row of rank-1 information
    (lps.pose.visibility.ratio_rows): kernel and reference agree with such rows in the stack."""
    rng = np.random.default_rng(31)
    for trial in range(12):
        n = 4 + trial % 4
        b, p, W, t0, R0 = _stack(rng, n)
        for k in range(n - 2, n):            # the last two: one measured direction each
            g = rng.normal(0, 1, 2)
            W[:, k] = np.outer(g, g) / (2e-3) ** 2
        ref = fast._lm_refine(b, p, W, t0, R0, H, None, 30, 1e-10, True, backend="numpy")
        got = fast._lm_refine(b, p, W, t0, R0, H, None, 30, 1e-10, True, backend="numba")
        assert np.max(np.abs(got[0] - ref[0])) <= 1e-6
        assert np.max(np.abs(got[1] - ref[1])) <= 1e-6
        assert np.allclose(got[2], ref[2], rtol=1e-9, atol=1e-9)


def test_ml_with_ratio_rows_same_fix_on_both_backends(monkeypatch):
    """ml with the gated beacons' unsaturated axes in the fit (the diagnosed frame of
    tests/test_trust_consistency.py) gives the same fix and covariance on both backends."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_trust_consistency import BEACONS, IDS, INTR, _arrays, _msg

    from lps.pose.visibility import from_image_points

    pts, cov = _arrays()
    vis = from_image_points(_msg(), IDS, INTR)
    out = {}
    for backend in ("numpy", "numba"):
        monkeypatch.setattr(fast, "BACKEND", backend)
        out[backend] = solve(BEACONS, pts, H, "ml", cov, visibility=vis)
    a, c = out["numpy"], out["numba"]
    assert a.status == c.status == "ok" and "ratio rows" in a.reason
    assert np.max(np.abs(a.position_m - c.position_m)) <= 1e-6
    rel = np.max(np.abs(a.covariance - c.covariance)) / np.max(np.abs(a.covariance))
    assert rel <= 1e-6
