"""The tracker's compiled kernels (lps.pose._track_kernels) against the numpy reference (PoseTracker.backend)."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.pose import _track_kernels as tk
from lps.pose.tracking import PoseTracker, image_jacobian_rotvec

H = 2.6
SQUARE = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
IRREGULAR = np.array([[0.2, 0.3, 2.9], [1.8, 0.4, 3.1], [1.5, 1.9, 3.0], [0.3, 1.6, 2.8], [1.0, 1.1, 3.2]])


def _spd(rng, k, scale=1.0):
    X = rng.normal(size=(k, k + 2))
    return scale * (X @ X.T) / k + 1e-3 * np.eye(k)


def test_nll_axes_is_nll_grid_on_the_product_grid():
    rng = np.random.default_rng(3)
    for k, s in ((6, 3), (4, 3)):
        A = _spd(rng, k)
        B0 = np.zeros((k, k))
        B0[:s, :s] = _spd(rng, s, 1e-2)                  # the position block only, as Q_t
        B1 = np.zeros((k, k))
        B1[s:, s:] = _spd(rng, k - s, 1e-2)
        B2 = _spd(rng, k)
        d = rng.normal(size=k)
        axes = [np.linspace(0, 5, 7), np.linspace(0, 3, 4), np.array([0.0, 0.5, 2.0])]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        ref = tk.nll_grid(A, np.stack([B0, B1, B2]), d, grid)
        got = tk.nll_axes(A, B0, B1, B2, d, *axes).reshape(-1)
        np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-11)
        # and the grid's values are -2 log N(d; 0, S) less a constant
        S = A + np.exp(grid[5, 0]) * B0 + np.exp(grid[5, 1]) * B1 + np.exp(grid[5, 2]) * B2
        assert abs(ref[5] - (np.linalg.slogdet(S)[1] + d @ np.linalg.solve(S, d))) < 1e-10
    # a matrix that is not positive definite has no likelihood
    A = -np.eye(6)
    out = tk.nll_axes(A, np.diag([1.0, 1, 1, 0, 0, 0]), np.zeros((6, 6)), np.zeros((6, 6)), np.ones(6),
                      np.zeros(2), np.zeros(1), np.zeros(1))
    assert np.all(np.isinf(out))


def test_gate_nis_is_the_linearised_innovation():
    rng = np.random.default_rng(1)
    R = rotation_from_euler(0.1, -0.05, 0.7)
    t = np.array([0.9, 1.1, 0.3])
    p = project(IRREGULAR, t, R, H) + rng.normal(0, 3e-3, (5, 2))
    Rm = np.array([_spd(rng, 2, 1e-5) for _ in range(5)])
    Pp = _spd(rng, 6, 1e-3)
    dpose = rng.normal(0, 1e-2, 6)
    nis = tk.gate_nis(IRREGULAR, p, Rm, t, R, H, Pp, dpose)
    G = image_jacobian_rotvec(IRREGULAR, t, R, H)
    z = project(IRREGULAR, t, R, H)
    for i in range(5):
        S = G[i] @ Pp @ G[i].T + Rm[i]
        nu = p[i] - (z[i] + G[i] @ dpose)
        assert nis[i] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-10)
    behind = IRREGULAR.copy()
    behind[0, 2] = -1.0                                 # a beacon behind the receiver: never passes the gate
    assert np.isinf(tk.gate_nis(behind, p, Rm, t, R, H, Pp, dpose)[0])


def _run(backend, beacons, level, seed, n=30, tilt=True):
    rng = np.random.default_rng(seed)
    trk = PoseTracker(H, level=level)
    trk.backend = backend
    out = []
    for k in range(n):
        ts = 0.05 * k
        t = np.array([1.0 + 0.25 * np.cos(ts), 1.0 + 0.25 * np.sin(ts), 0.1 * np.sin(2 * ts)])
        a, b = (0.0, 0.0) if level or not tilt else (0.05 * np.sin(ts), -0.03 * np.cos(ts))
        R = rotation_from_euler(a, b, 0.5 + 0.4 * ts)
        p = project(beacons, t, R, H) + rng.normal(0, 2e-3, (len(beacons), 2))
        if k % 9 == 4:
            p[1] += 0.4                                 # a reflection: 200 sigma
        if k % 7 == 3:
            p[2] = np.nan                               # not detected
        r = trk.update(ts, beacons, p, 2e-3)
        out.append((r, trk.last_process_scale, trk.last_prior_scale, list(trk.last_rejected)))
    return out


@pytest.mark.parametrize("level", [False, True])
@pytest.mark.parametrize("beacons", ["square", "irregular"])
def test_tracker_backends_agree(level, beacons):
    """The compiled tracker gives the reference's fixes: the same gate decisions and process-noise scales,
    positions within 1e-6 m and covariances within 1e-4. (The two stop their iterations, both converged, at
    points ~1e-6 of a standard deviation apart: the iterated update stops when the MAP cost falls by less
    than 1e-12 of itself, the profile when no point gains 1e-4 chi-square units.)"""
    b = SQUARE if beacons == "square" else IRREGULAR
    for seed in (0, 1):
        ref, got = _run("numpy", b, level, seed), _run("numba", b, level, seed)
        for (r0, lam0, mu0, rej0), (r1, lam1, mu1, rej1) in zip(ref, got):
            assert r0.status == r1.status == "ok"
            assert rej0 == rej1 and np.array_equal(r0.used, r1.used)
            assert lam0 == pytest.approx(lam1, rel=1e-9) and mu0 == pytest.approx(mu1, rel=1e-9)
            assert np.max(np.abs(r0.position_m - r1.position_m)) < 1e-6
            scale = np.max(np.abs(r0.covariance))
            assert np.max(np.abs(r0.covariance - r1.covariance)) < 1e-4 * scale
        # The gate is exercised by the 6-DoF square (a 6-DoF fix of five beacons absorbs the reflection; a level
        # tracker's frame with a 200-sigma reflection fails the level model's goodness-of-fit test first, and the
        # track coasts over it: lps.pose._result.level_test)
        if not level and beacons == "square":
            assert any(rej for *_, rej in got)
        assert any(max(lam) > 1.0 or mu > 1.0 for _, lam, mu, _ in got)   # and the scale estimate


def test_tracker_is_deterministic():
    a, b = _run("numba", IRREGULAR, False, 4, n=12), _run("numba", IRREGULAR, False, 4, n=12)
    for (r0, *_), (r1, *_) in zip(a, b):
        assert np.array_equal(r0.position_m, r1.position_m) and np.array_equal(r0.covariance, r1.covariance)


def test_warm_up_runs():
    tk.warm_up()


def test_widen_valley_kernel_is_widen_valley():
    from lps.pose.tracking import widen_valley

    rng = np.random.default_rng(5)
    for n, rot in ((12, np.array([6, 7, 8])), (6, np.array([3, 4, 5]))):
        P = _spd(rng, n, 1e-2)
        C = _spd(rng, 3, 3e-2)
        got, ok = tk.widen_valley_k(P, C, np.arange(3), rot)
        assert ok
        np.testing.assert_allclose(got, widen_valley(P, C, pos=(0, 1, 2), rot=tuple(rot)), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got[:3, :3], C, rtol=1e-9)          # the position block is the new one
        assert not tk.widen_valley_k(P, -C, np.arange(3), rot)[1]      # not a covariance: refused


def test_psd_inverse_is_pinv_of_a_covariance_with_held_rows():
    rng = np.random.default_rng(6)
    P = _spd(rng, 12, 1e-2)
    P[[6, 7, 9, 10], :] = 0.0                                          # a level tracker's held tilt
    P[:, [6, 7, 9, 10]] = 0.0
    got, ok = tk.psd_inverse(P)
    assert ok
    np.testing.assert_allclose(got, np.linalg.pinv(P, hermitian=True), rtol=1e-9, atol=1e-9)
    assert not tk.psd_inverse(-np.eye(3))[1]


def test_closed_form_euler_rates_are_the_central_differences():
    from lps.pose.tracking import _dtheta_of_euler, _dtheta_rates, _euler_of_dtheta, _euler_rates

    rng = np.random.default_rng(7)
    for _ in range(20):
        ang = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)])
        R = rotation_from_euler(*ang)
        np.testing.assert_allclose(_dtheta_rates(ang), _dtheta_of_euler(ang), atol=1e-7)
        np.testing.assert_allclose(_euler_rates(R), _euler_of_dtheta(R), atol=1e-6)
        np.testing.assert_allclose(_euler_rates(R) @ _dtheta_rates(ang), np.eye(3), atol=1e-12)
    assert _euler_rates(rotation_from_euler(0.2, np.pi / 2 - 1e-5, 0.3)) is None   # gimbal lock: differences
