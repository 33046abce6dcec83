"""Coverage of the Table 3.1 cell (Fig. 4.6)."""

from __future__ import annotations

import numpy as np
import pytest

from lps.constants import TABLE_3_1_BEACONS_M
from lps.conventions import project, rot_z
from lps.errors import ConfigError
from lps.qada.coverage import coverage_map_png, max_receiver_height, received
from lps.qada.geometry import Intrinsics, lights_all_quadrants, spot_centre_from_image_point

B = np.array(TABLE_3_1_BEACONS_M)


def floor(step=0.1):
    xs = np.arange(0.0, 2.0 + 1e-9, step)
    X, Y = np.meshgrid(xs, xs)
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def test_fig_4_6_trend_large_aperture_reaches_higher():
    xy = floor()
    big = max_receiver_height(B, xy, Intrinsics(side_mm=7.8, h_ap_mm=2.6), beam_angle_deg=150.0)
    small = max_receiver_height(B, xy, Intrinsics(side_mm=2.75, h_ap_mm=2.6), beam_angle_deg=150.0)
    assert big.covered.all() and small.covered.all()
    assert big.mean_height_m() > small.mean_height_m() + 0.5
    assert np.all(big.max_height_m >= small.max_height_m)
    # the thesis: 7.8 mm reaches ~2 m over the whole area, 2.75 mm much less at the corners
    assert big.max_height_m.min() > 2.0
    assert small.max_height_m.min() < 1.0


def test_height_limit_is_the_spot_leaving_the_centre():
    """Under the cell centre the worst per-axis offset is 0.34 m: h_ap 0.34 / (3.4 - z) = l / 2."""
    for side in (7.8, 2.75):
        z = max_receiver_height(B, [[1.0, 1.0]], Intrinsics(side_mm=side), z_grid_m=np.arange(0, 3.4, 0.001))
        expect = 3.4 - 2.6 * 0.34 / (side / 2)
        assert z.max_height_m[0] == pytest.approx(expect, abs=1.5e-3)


def test_received_agrees_with_projection_and_geometry():
    rng = np.random.default_rng(20)
    intr = Intrinsics(side_mm=3.9, x_c_mm=0.05, lam=1.1, delta_rad=0.07)
    for _ in range(30):
        t = np.array([rng.uniform(0, 2), rng.uniform(0, 2), rng.uniform(0, 3)])
        yaw = rng.uniform(-np.pi, np.pi)
        got = received(B, t[None, :], intr, beam_angle_deg=150.0, yaw_rad=yaw)[0]
        u = project(B, t, rot_z(yaw), intr.h_ap_mm)
        s = spot_centre_from_image_point(u, intr)
        d = B - t
        in_beam = np.degrees(np.arccos(d[:, 2] / np.linalg.norm(d, axis=1))) <= 75.0
        np.testing.assert_array_equal(got, lights_all_quadrants(s, 3.9, 0.07) & in_beam)


def test_narrow_beam_limits_coverage():
    xy = floor(0.25)
    wide = max_receiver_height(B, xy, Intrinsics(side_mm=7.8), beam_angle_deg=150.0)
    narrow = max_receiver_height(B, xy, Intrinsics(side_mm=7.8), beam_angle_deg=40.0)
    assert narrow.mean_height_m() < wide.mean_height_m()
    assert not narrow.covered.all()
    assert np.all(narrow.max_height_m[~narrow.covered] == 0.0)


def test_criteria_and_requirements_are_ordered():
    xy = floor(0.25)
    intr = Intrinsics(side_mm=2.75)
    n4 = max_receiver_height(B, xy, intr)
    n3 = max_receiver_height(B, xy, intr, n_required=3)
    n1 = max_receiver_height(B, xy, intr, n_required=1)
    assert np.all(n1.max_height_m >= n3.max_height_m) and np.all(n3.max_height_m >= n4.max_height_m)
    assert n1.mean_height_m() > n4.mean_height_m()
    centre_ray = max_receiver_height(B, xy, intr, criterion="centre_ray")
    assert centre_ray.mean_height_m() > n4.mean_height_m()
    # the 2.75 mm spot always lies on the photodiode when it lights all quadrants (l <= r / sqrt 2)
    inside = max_receiver_height(B, xy, intr, criterion="inside_disc")
    np.testing.assert_array_equal(inside.max_height_m, n4.max_height_m)
    with pytest.raises(ConfigError):
        max_receiver_height(B, xy, intr, criterion="nope")
    with pytest.raises(ConfigError):
        max_receiver_height(B, xy, intr, n_required=5)


def test_coverage_png(tmp_path):
    path = tmp_path / "coverage.png"
    cov = coverage_map_png(path, B, Intrinsics(side_mm=7.8), step_m=0.2)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cov.covered.all()
