"""Image points from the ratios: linear (Eq. 4.39) and non-linear (section 4.2.1) estimators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lps.errors import ConfigError, LpsError
from lps.image_points import estimate_image_points
from lps.image_points.linear import linear_image_points, linear_matrix
from lps.image_points.nonlinear import RatioTables, nonlinear_image_points, solve_spot_centres
from lps.qada.geometry import (
    Intrinsics,
    image_point_from_spot_centre,
    in_linear_region,
    lights_all_quadrants,
    ratio_tables,
    ratios,
    spot_centre_from_image_point,
)

R = 3.9


def random_intrinsics(rng, side_mm, delta=True):
    return Intrinsics(side_mm=side_mm, x_c_mm=rng.uniform(-0.1, 0.1), y_c_mm=rng.uniform(-0.1, 0.1),
                      lam=rng.uniform(0.8, 1.3), delta_rad=rng.uniform(-0.1, 0.1) if delta else 0.0)


def forward(u, intr):
    """The simulator's path: image point -> spot centre -> exact areas -> ratios."""
    return ratios(spot_centre_from_image_point(u, intr), intr)


def image_points_in(region, intr, rng, n):
    """Image points whose spots fall in ``region(s)``: drawn as spots, mapped with Eq. 4.39."""
    s = rng.uniform(-4.2, 4.2, (40 * n, 2))
    s = s[region(s)][:n]
    assert len(s) == n
    return image_point_from_spot_centre(s, intr)


@pytest.fixture(scope="module")
def tables_78():
    return ratio_tables(7.8, R)            # default 10 µm grid, delta = 0; cached per process


# --- linear -----------------------------------------------------------------------------------------

def test_ideal_linear_image_points_are_eqs_4_40_4_41():
    p = np.array([[0.2, -0.4], [-1.0, 1.0], [0.0, 0.0]])
    u, _ = linear_image_points(p, Intrinsics())
    np.testing.assert_allclose(u, -11.0 / 8.0 * p, atol=1e-15)


def test_linear_round_trip_random_intrinsics():
    rng = np.random.default_rng(10)
    for _ in range(25):
        intr = random_intrinsics(rng, 2.75)
        u = image_points_in(lambda s, d=intr.delta_rad: in_linear_region(s, 2.75, R, d), intr, rng, 200)
        est = estimate_image_points(forward(u, intr), intr)
        assert est.model == "linear" and est.valid.all()
        np.testing.assert_allclose(est.u_mm, u, rtol=0, atol=1e-9)


def test_linear_covariance_is_the_jacobian():
    rng = np.random.default_rng(11)
    intr = random_intrinsics(rng, 2.75)
    p = rng.uniform(-0.5, 0.5, (5, 2))
    L = rng.normal(size=(5, 2, 2)) * 0.01
    cov_p = L @ np.swapaxes(L, 1, 2)
    _, cov_u = linear_image_points(p, intr, cov_p)
    eps = 1e-6
    J = np.stack([(linear_image_points(p + eps * e, intr)[0] - linear_image_points(p - eps * e, intr)[0])
                  / (2 * eps) for e in np.eye(2)], axis=2)
    np.testing.assert_allclose(J[0], linear_matrix(intr), atol=1e-9)
    np.testing.assert_allclose(cov_u, J @ cov_p @ np.swapaxes(J, 1, 2), rtol=1e-6, atol=1e-15)
    # Monte Carlo agrees too (the map is affine)
    draws = rng.multivariate_normal(p[0], cov_p[0], 20000)
    u_draws, _ = linear_image_points(draws, intr)
    np.testing.assert_allclose(np.cov(u_draws.T), cov_u[0], rtol=0.05, atol=1e-9)


# --- non-linear -------------------------------------------------------------------------------------

def test_nonlinear_round_trip_large_aperture_tables(tables_78):
    """l = 7.8 mm, 10 µm tables interpolated, over the whole region where all quadrants are lit."""
    rng = np.random.default_rng(12)
    for _ in range(4):
        intr = random_intrinsics(rng, 7.8, delta=False)
        u = image_points_in(lambda s: lights_all_quadrants(s, 7.8, 0.0), intr, rng, 1500)
        est = estimate_image_points(forward(u, intr), intr, tables=tables_78)
        assert est.model == "nonlinear" and est.valid.all(), set(est.reasons)
        err = np.hypot(*(est.u_mm - u).T)
        assert err.max() < 5e-3, err.max()
        assert np.median(err) < 1e-4
        assert est.iterations.max() <= 100


def test_nonlinear_round_trip_rotated_spot_exact_lookups():
    """Random delta up to 0.1 rad: on-demand exact tables (no build per delta)."""
    rng = np.random.default_rng(13)
    for _ in range(2):
        intr = random_intrinsics(rng, 7.8)
        tables = RatioTables(7.8, R, delta_rad=intr.delta_rad, grid_mm=None)
        u = image_points_in(lambda s, d=intr.delta_rad: lights_all_quadrants(s, 7.8, d), intr, rng, 150)
        est = estimate_image_points(forward(u, intr), intr, tables=tables)
        assert est.valid.all(), set(est.reasons)
        assert np.hypot(*(est.u_mm - u).T).max() < 5e-3


def test_table_lookups_match_exact_ratios(tables_78):
    exact = RatioTables(7.8, R, grid_mm=None)
    rng = np.random.default_rng(14)
    s = rng.uniform(-3.9, 3.9, (5000, 2))
    np.testing.assert_allclose(tables_78.ratios(s), exact.ratios(s), atol=2e-5)
    # at the nodes the table is the exact geometry, stored as sign(p) sqrt(|p|) (Fig. 4.8.b)
    nodes = tables_78.axis_mm[rng.integers(0, tables_78.axis_mm.size, (200, 2))]
    p = exact.ratios(nodes)
    np.testing.assert_allclose(tables_78.lookup(nodes), np.sign(p) * np.sqrt(np.abs(p)), atol=1e-12)
    assert tables_78.table.shape == (781, 781, 2)


def test_nonlinear_also_inverts_the_linear_aperture():
    rng = np.random.default_rng(15)
    intr = random_intrinsics(rng, 2.75)
    tables = RatioTables(2.75, R, delta_rad=intr.delta_rad, grid_mm=None)
    u = image_points_in(lambda s: lights_all_quadrants(s, 2.75, intr.delta_rad), intr, rng, 100)
    est = estimate_image_points(forward(u, intr), intr, model="nonlinear", tables=tables)
    assert est.valid.all()
    assert np.hypot(*(est.u_mm - u).T).max() < 5e-3


def test_gauss_newton_reports_iterations_and_failures(tables_78):
    _, conv, it = solve_spot_centres(np.array([[0.3, -0.2], [np.nan, 0.0]]), tables_78)
    assert conv.tolist() == [True, False]
    assert 1 <= it[0] <= 100 and it[1] == 0
    # a budget of one iteration cannot converge from (0, 0)
    _, conv1, it1 = solve_spot_centres(np.array([[0.5, 0.5]]), tables_78, max_iterations=1)
    assert not conv1[0] and it1[0] == 1


def test_nonlinear_covariance_matches_the_estimator_jacobian():
    intr = Intrinsics(side_mm=7.8, lam=1.1, delta_rad=0.05, x_c_mm=0.02)
    tables = RatioTables(7.8, R, delta_rad=0.05, grid_mm=None)
    s = np.array([[1.2, -0.8], [-2.5, 2.0]])
    p = ratios(s, intr)
    cov_p = np.array([np.diag([1e-6, 4e-6])] * 2)
    _, cov_u, conv, _ = nonlinear_image_points(p, intr, tables=tables, cov_p=cov_p)
    assert conv.all()
    eps = 1e-4
    J = np.stack([(nonlinear_image_points(p + eps * e, intr, tables)[0]
                   - nonlinear_image_points(p - eps * e, intr, tables)[0]) / (2 * eps) for e in np.eye(2)], axis=2)
    np.testing.assert_allclose(cov_u, J @ cov_p @ np.swapaxes(J, 1, 2), rtol=0.02)


def test_tables_must_match_the_intrinsics(tables_78):
    with pytest.raises(LpsError):
        nonlinear_image_points([[0.1, 0.1]], Intrinsics(side_mm=7.8, delta_rad=0.01), tables=tables_78)


# --- the front door --------------------------------------------------------------------------------

def test_front_door_picks_the_model():
    assert estimate_image_points([[0.1, 0.1]], Intrinsics()).model == "linear"
    t = RatioTables(7.8, R, grid_mm=None)
    assert estimate_image_points([[0.1, 0.1]], Intrinsics(side_mm=7.8), tables=t).model == "nonlinear"
    with pytest.raises(ConfigError):
        estimate_image_points([[0.1, 0.1]], Intrinsics(), model="cubic")


def test_front_door_marks_invalid_rows_without_nan():
    intr = Intrinsics(delta_rad=0.1)
    p = np.array([[0.2, 0.1], [np.nan, 0.0], [1.2, 0.0], [0.99, 0.99], [1.0, 0.0], [-0.3, 0.4]])
    cov = np.array([np.eye(2) * 1e-6] * 6)
    est = estimate_image_points(p, intr, cov_p=cov)
    assert est.valid.tolist() == [True, False, False, False, False, True]
    assert all(est.reasons[i] for i in (1, 2, 3, 4)) and est.reasons[0] == "" == est.reasons[5]
    assert "not finite" in est.reasons[1] and "> 1" in est.reasons[2] and "lit" in est.reasons[3]
    assert np.isfinite(est.u_mm).all() and np.isfinite(est.cov_mm2).all()
    assert np.all(est.u_mm[~est.valid] == 0.0) and np.all(est.cov_mm2[~est.valid] == 0.0)
    assert np.all(np.linalg.eigvalsh(est.cov_mm2[est.valid]) > 0)


def test_front_door_nonlinear_rejects_unlit_and_unconverged(tables_78):
    intr = Intrinsics(side_mm=7.8)
    # a spot beyond the lit region saturates p_x at -1: no image point
    p_out = ratios([[4.5, 0.0]], intr)
    est = estimate_image_points(np.vstack([p_out, [[0.2, 0.3]], [[np.inf, 0.0]]]), intr, tables=tables_78)
    assert est.valid.tolist() == [False, True, False]
    assert np.isfinite(est.u_mm).all()


def test_noisy_ratios_stay_close():
    """Small ratio noise moves the linear and non-linear answers by about J sigma, never to NaN."""
    rng = np.random.default_rng(16)
    for side in (2.75, 7.8):
        intr = Intrinsics(side_mm=side)
        t = RatioTables(side, R, grid_mm=None) if side > 3 else None
        u = image_points_in(lambda s, l=side: lights_all_quadrants(s, l, 0.0, margin_mm=0.3), intr, rng, 50)
        p = forward(u, intr) + rng.normal(0, 1e-4, (50, 2))
        est = estimate_image_points(p, intr, tables=t)
        assert est.valid.all()
        assert np.hypot(*(est.u_mm - u).T).max() < 0.05
        assert math.isfinite(est.u_mm.sum())


def test_image_point_stage_warm_builds_the_nonlinear_tables_once():
    """The image-point service warms its stage at setup: a non-linear aperture's ratio tables are built
    there (not at the first frame); a linear aperture needs none."""
    from lps.pipeline import ImagePointStage
    from lps.qada import geometry

    lin = ImagePointStage(Intrinsics(side_mm=2.75))
    assert not lin.nonlinear
    before = geometry._cached_tables.cache_info()
    lin.warm()
    assert geometry._cached_tables.cache_info() == before
    odd = Intrinsics(side_mm=7.7)                    # a side no other test builds tables for
    st = ImagePointStage(odd)
    assert st.nonlinear
    st.warm()
    info = geometry._cached_tables.cache_info()
    assert info.misses == before.misses + 1
    st.warm()
    assert geometry._cached_tables.cache_info().hits == info.hits + 1
