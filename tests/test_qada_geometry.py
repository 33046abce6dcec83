"""QADA geometry: intrinsics, Eq. 4.39 both ways, exact quadrant areas (section 4.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lps.errors import ConfigError, LpsError
from lps.msg import pb
from lps.qada.geometry import (
    Intrinsics,
    image_point_from_spot_centre,
    in_linear_region,
    lights_all_quadrants,
    quadrant_areas,
    ratios,
    ratios_from_areas,
    spot_centre_from_image_point,
    spot_inside_disc,
)

R = 3.9


def random_intrinsics(rng, side_mm=2.75):
    return Intrinsics(side_mm=side_mm, x_c_mm=rng.uniform(-0.1, 0.1), y_c_mm=rng.uniform(-0.1, 0.1),
                      lam=rng.uniform(0.8, 1.3), delta_rad=rng.uniform(-0.1, 0.1))


def chord_areas(s, side, radius, delta, n=20000):
    """Reference areas: midpoint raster in x, exact vertical chords of spot ∩ disc ∩ half-plane in y."""
    h = side / 2
    x = (np.arange(n) + 0.5) / n * 2 * radius - radius
    dx = 2 * radius / n
    c, sn = math.cos(delta), math.sin(delta)
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    # spot: |c (x - sx) + sn (y - sy)| <= h and |-sn (x - sx) + c (y - sy)| <= h
    for a, b in ((sn, c * (x - s[0])), (c, -sn * (x - s[0]))):
        if abs(a) < 1e-15:
            bad = np.abs(b) > h
            lo[bad], hi[bad] = np.inf, -np.inf
            continue
        y1 = s[1] + (-h - b) / a
        y2 = s[1] + (h - b) / a
        lo = np.maximum(lo, np.minimum(y1, y2))
        hi = np.minimum(hi, np.maximum(y1, y2))
    rim = np.sqrt(np.maximum(radius**2 - x**2, 0.0))
    lo = np.maximum(lo, -rim)
    hi = np.minimum(hi, rim)
    top = np.clip(hi, 0, None) - np.clip(lo, 0, None)
    bottom = np.clip(hi, None, 0) - np.clip(lo, None, 0)
    top, bottom = np.maximum(top, 0) * dx, np.maximum(bottom, 0) * dx
    right = x > 0
    return np.array([top[right].sum(), top[~right].sum(), bottom[~right].sum(), bottom[right].sum()])


# --- intrinsics ---------------------------------------------------------------------------------

def test_intrinsics_defaults_and_linearity():
    intr = Intrinsics()
    assert (intr.h_ap_mm, intr.side_mm, intr.radius_mm, intr.lam) == (2.6, 2.75, 3.9, 1.0)
    assert intr.is_linear
    assert Intrinsics(side_mm=R / math.sqrt(2)).is_linear
    assert not Intrinsics(side_mm=2.76).is_linear
    assert not Intrinsics(side_mm=7.8).is_linear


def test_intrinsics_proto_and_dict_round_trip():
    intr = Intrinsics(h_ap_mm=2.55, side_mm=7.8, x_c_mm=0.055, y_c_mm=-0.035, lam=1.25, delta_rad=0.1)
    msg = intr.to_proto()
    assert isinstance(msg, pb.Intrinsics)
    back = pb.Intrinsics.FromString(msg.SerializeToString())
    assert Intrinsics.from_proto(back) == intr
    assert Intrinsics.from_dict(intr.as_dict()) == intr
    assert Intrinsics.from_dict({"side_mm": 7.8, "lam": 2}) == Intrinsics(side_mm=7.8, lam=2.0)


@pytest.mark.parametrize("d, key", [
    ({"side": 2.0}, "intrinsics.side"),
    ({"h_ap_mm": -1.0}, "intrinsics.h_ap_mm"),
    ({"lam": 0.0}, "intrinsics.lam"),
    ({"radius_mm": float("nan")}, "intrinsics.radius_mm"),
    ({"x_c_mm": "0.1"}, "intrinsics.x_c_mm"),
    ({"y_c_mm": True}, "intrinsics.y_c_mm"),
    ({"delta_rad": 1.0}, "intrinsics.delta_rad"),
])
def test_intrinsics_from_dict_rejects_bad_input(d, key):
    with pytest.raises(ConfigError) as err:
        Intrinsics.from_dict(d, source="rx.toml")
    assert err.value.key == key
    assert "rx.toml" in str(err.value)


def test_from_proto_of_unset_message_is_an_error():
    with pytest.raises(ConfigError):
        Intrinsics.from_proto(pb.Intrinsics())


# --- Eq. 4.39 -------------------------------------------------------------------------------------

def test_image_point_and_spot_centre_are_exact_inverses():
    rng = np.random.default_rng(1)
    for _ in range(20):
        intr = random_intrinsics(rng)
        u = rng.uniform(-3, 3, (50, 2))
        s = spot_centre_from_image_point(u, intr)
        np.testing.assert_allclose(image_point_from_spot_centre(s, intr), u, rtol=0, atol=1e-13)
        # Eq. 4.39 written out: u = lam [[1, d], [-d, 1]] s + c
        d, lam = intr.delta_rad, intr.lam
        expect = np.stack([lam * (s[:, 0] + d * s[:, 1]) + intr.x_c_mm,
                           lam * (-d * s[:, 0] + s[:, 1]) + intr.y_c_mm], axis=1)
        np.testing.assert_allclose(u, expect, rtol=0, atol=1e-13)


def test_ideal_receiver_spot_is_the_image_point():
    u = np.array([[0.4, -1.2]])
    np.testing.assert_array_equal(spot_centre_from_image_point(u, Intrinsics()), u)


# --- exact areas -----------------------------------------------------------------------------------

@pytest.mark.parametrize("side", [2.75, R / math.sqrt(2), 2.0])
def test_linear_region_is_eq_4_23_exactly(side):
    rng = np.random.default_rng(2)
    s = rng.uniform(-side / 2, side / 2, (2000, 2)) * 0.999
    A = quadrant_areas(s, side, R)
    h = side / 2
    # Eqs. 4.19-4.22
    expect = np.stack([(h + s[:, 0]) * (h + s[:, 1]), (h - s[:, 0]) * (h + s[:, 1]),
                       (h - s[:, 0]) * (h - s[:, 1]), (h + s[:, 0]) * (h - s[:, 1])], axis=1)
    np.testing.assert_allclose(A, expect, rtol=0, atol=1e-12)
    px, py = ratios_from_areas(A)
    np.testing.assert_allclose(-h * px, s[:, 0], rtol=0, atol=1e-12)   # Eq. 4.23
    np.testing.assert_allclose(-h * py, s[:, 1], rtol=0, atol=1e-12)


def test_rotated_spot_linear_relation_has_cos_delta():
    rng = np.random.default_rng(3)
    for delta in (0.1, -0.07):
        lim = 1.375 * (math.cos(delta) - abs(math.sin(delta)))
        s = rng.uniform(-lim, lim, (500, 2)) * 0.999
        assert in_linear_region(s, 2.75, R, delta).all()
        p = ratios(s, Intrinsics(side_mm=2.75, delta_rad=delta))
        np.testing.assert_allclose(-1.375 * math.cos(delta) * p, s, rtol=0, atol=1e-12)


@pytest.mark.parametrize("side, delta, s", [
    (7.8, 0.0, (0.7, -1.2)), (7.8, 0.0, (3.1, 2.9)), (7.8, 0.08, (2.1, 0.4)), (7.8, -0.1, (-3.5, 1.9)),
    (3.9, 0.0, (0.5, 0.9)), (3.9, -0.1, (-1.0, 0.3)), (3.9, 0.05, (1.7, -1.6)), (2.75, 0.1, (2.6, 2.4)),
])
def test_areas_match_a_raster(side, delta, s):
    A = quadrant_areas([s], side, R, delta)[0]
    ref = chord_areas(s, side, R, delta)
    assert np.all(np.abs(A - ref) <= 1e-3 * ref + 1e-9), (A, ref)


def test_areas_against_thesis_eqs_4_5_to_4_9():
    """l = 2r, spot in the first quadrant: the closed forms of section 4.2.1."""
    rng = np.random.default_rng(4)
    s = rng.uniform(0, R, (3000, 2))
    A = quadrant_areas(s, 2 * R, R)

    def half_segment(t):
        rho = 2 * np.arccos(1 - t / R)
        return 0.5 * (R**2 / 2) * (rho - np.sin(rho))

    q = math.pi * R**2 / 4
    np.testing.assert_allclose(A[:, 0], q, atol=1e-12)                              # Eq. 4.5
    np.testing.assert_allclose(A[:, 1], q - half_segment(s[:, 0]), atol=1e-12)      # Eq. 4.6
    np.testing.assert_allclose(A[:, 3], q - half_segment(s[:, 1]), atol=1e-12)      # Eq. 4.9
    corner_in = np.hypot(R - s[:, 0], R - s[:, 1]) <= R
    np.testing.assert_allclose(A[corner_in, 2], ((R - s[:, 0]) * (R - s[:, 1]))[corner_in], atol=1e-12)  # 4.7
    A32 = q - half_segment(s[:, 0]) - half_segment(s[:, 1])                                          # 4.8
    np.testing.assert_allclose(A[~corner_in, 2], A32[~corner_in], atol=1e-12)
    assert corner_in.any() and (~corner_in).any()


def test_area_sums():
    # spot over the centre covering the whole disc
    np.testing.assert_allclose(quadrant_areas([[0.0, 0.0]], 7.8, R), [[math.pi * R**2 / 4] * 4], atol=1e-12)
    # centred square of side 7 cut by the disc: pi r^2 - 4 segments at distance 3.5
    d = 3.5
    seg = R**2 * math.acos(d / R) - d * math.sqrt(R**2 - d**2)
    assert quadrant_areas([[0.0, 0.0]], 7.0, R).sum() == pytest.approx(math.pi * R**2 - 4 * seg, abs=1e-12)
    # anywhere: the four quadrants add up to spot ∩ disc
    rng = np.random.default_rng(5)
    for side, delta in ((7.8, 0.0), (3.9, 0.1), (5.0, -0.05)):
        s = rng.uniform(-4, 4, (6, 2))
        for si in s:
            total = chord_areas(si, side, R, delta).sum()
            assert quadrant_areas([si], side, R, delta).sum() == pytest.approx(total, rel=1e-4, abs=1e-6)


def test_area_symmetries():
    rng = np.random.default_rng(6)
    s = rng.uniform(-4, 4, (300, 2))
    for side in (7.8, 3.9, 2.75):
        A = quadrant_areas(s, side, R)
        # mirror x -> -x swaps 1<->2 and 3<->4
        np.testing.assert_allclose(quadrant_areas(s * [-1, 1], side, R), A[:, [1, 0, 3, 2]], atol=1e-12)
        # transpose x <-> y swaps 2<->4
        np.testing.assert_allclose(quadrant_areas(s[:, ::-1], side, R), A[:, [0, 3, 2, 1]], atol=1e-12)
        # rotated spots: point reflection swaps 1<->3, 2<->4; mirror x flips delta
        Ad = quadrant_areas(s, side, R, 0.09)
        np.testing.assert_allclose(quadrant_areas(-s, side, R, 0.09), Ad[:, [2, 3, 0, 1]], atol=1e-12)
        np.testing.assert_allclose(quadrant_areas(s * [-1, 1], side, R, -0.09), Ad[:, [1, 0, 3, 2]], atol=1e-12)
        assert np.all(A >= 0) and np.all(A.sum(axis=1) <= math.pi * R**2 + 1e-9)


def test_all_quadrants_lit_matches_the_areas():
    rng = np.random.default_rng(7)
    for side, delta in ((7.8, 0.0), (2.75, 0.1), (3.9, -0.08)):
        s = rng.uniform(-4.2, 4.2, (4000, 2))
        A = quadrant_areas(s, side, R, delta)
        lit = lights_all_quadrants(s, side, delta)
        np.testing.assert_array_equal(lit, np.all(A > 1e-12, axis=1))
        assert lit.any() and (~lit).any()


def test_spot_inside_disc_for_the_linear_aperture():
    rng = np.random.default_rng(8)
    s = rng.uniform(-1.5, 1.5, (3000, 2))
    lit = lights_all_quadrants(s, 2.75, 0.05)
    assert spot_inside_disc(s[lit], 2.75, R, 0.05).all()          # l <= r / sqrt(2)
    assert not spot_inside_disc([[0.0, 0.0]], 7.8, R).any()


def test_ratios_from_areas_and_errors():
    px, py = ratios_from_areas([[1.0, 2.0, 3.0, 2.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(px, [0.25, 0.0])
    np.testing.assert_allclose(py, [0.25, 0.0])
    with pytest.raises(LpsError):
        ratios_from_areas([[0.0, 0.0, 0.0, 0.0]])
    px, _ = ratios_from_areas([[0.0, 0.0, 0.0, 0.0]], dark_value=0.0)
    assert px[0] == 0.0
    with pytest.raises(LpsError):
        ratios([[10.0, 10.0]], Intrinsics())          # spot off the photodiode: no ratio
    with pytest.raises(LpsError):
        quadrant_areas(np.zeros((3, 3)), 2.75)


def test_quadrant_areas_ratios_agree_with_fast_ratios():
    rng = np.random.default_rng(9)
    s = rng.uniform(-3.9, 3.9, (500, 2))
    intr = Intrinsics(side_mm=7.8, delta_rad=0.06)
    px, py = ratios_from_areas(quadrant_areas(s, 7.8, R, 0.06))
    np.testing.assert_allclose(ratios(s, intr), np.stack([px, py], axis=1), atol=1e-12)
