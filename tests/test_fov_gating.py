"""Field-of-view gating of the image points (lps.qada.geometry.in_field_of_view, lps.image_points).

* the linear region's half-width is the geometry's (straddle limit, or the disc for a large aperture);
* noise-free ratios at the validity boundary: just inside is placed exactly, just outside (saturated) refused;
* a ratio whose ±kσ box reaches saturation is refused (``outside_fov``), one beyond 1 + kσ is
  ``ratio_out_of_range``; ``auto`` places with the non-linear model what the linear one cannot;
* the simulator's truth and the coverage maps use the same function;
* issue 14's defect: a tilted receiver under an irregular layout at 50 dB gave ``ok`` fixes a metre off
  from beacons beyond l/2; now those beacons are refused with ``outside_fov`` and no ``ok`` fix is off.
"""

from __future__ import annotations

import numpy as np
import pytest

from lps.image_points import GATE_ALPHA, estimate_image_points, gate_k
from lps.msg import pb
from lps.qada.coverage import received
from lps.qada.geometry import (
    Intrinsics,
    image_point_from_spot_centre,
    in_field_of_view,
    in_linear_region,
    linear_half_width_mm,
    ratios,
)

LIN = Intrinsics(side_mm=2.75)


@pytest.mark.parametrize("side, delta", [(2.75, 0.0), (2.75, 0.08), (4.0, 0.0), (5.0, -0.05)])
def test_linear_half_width_is_the_largest_square_of_the_linear_region(side, delta):
    intr = Intrinsics(side_mm=side, delta_rad=delta)
    a = linear_half_width_mm(intr)
    g = np.linspace(-1.0, 1.0, 41)
    X, Y = np.meshgrid(g, g)
    sq = np.stack([X.ravel(), Y.ravel()], axis=1)
    assert in_linear_region(sq * a * (1 - 1e-9), side, intr.radius_mm, delta).all()
    # maximal: a slightly larger square has a point outside
    assert not in_linear_region(sq * a * (1 + 1e-6), side, intr.radius_mm, delta).all()


def test_noise_free_ratios_at_the_validity_boundary():
    a = linear_half_width_mm(LIN)
    assert a == pytest.approx(1.375)
    s_in, s_out = np.array([[a * (1 - 1e-6), 0.3]]), np.array([[a * (1 + 1e-6), 0.3], [2.0, -0.4]])
    p = ratios(np.vstack([s_in, s_out]), LIN)
    assert np.all(np.abs(p[1:, 0]) == 1.0)                      # beyond l/2 the ratio saturates
    est = estimate_image_points(p, LIN, cov_p=np.zeros((3, 2, 2)))
    assert est.valid.tolist() == [True, False, False]
    np.testing.assert_allclose(est.u_mm[0], image_point_from_spot_centre(s_in, LIN)[0], atol=1e-12)
    assert est.codes[1:] == ["outside_fov", "outside_fov"]
    assert est.models == ["linear", "", ""]


def test_ratio_ellipse_reaching_saturation_is_refused():
    k = gate_k(GATE_ALPHA)
    sig = 1e-3
    cov = np.tile(np.eye(2) * sig**2, (4, 1, 1))
    p = np.array([[1 - 5 * sig, 0.0], [1 - 2 * sig, 0.0], [1 + 2 * sig, 0.0], [-1 - 5 * sig, 0.0]])
    assert 2 < k < 5
    est = estimate_image_points(p, LIN, cov_p=cov)
    assert est.valid.tolist() == [True, False, False, False]
    assert est.codes == ["", "outside_fov", "outside_fov", "ratio_out_of_range"]
    assert est.reasons[1].startswith("outside_fov:")


def test_auto_places_with_the_nonlinear_model_what_the_linear_one_cannot():
    """A rotated aperture (δ = 0.1): the linear square (l/2)(cos δ − sin δ) is smaller than the lit region;
    a spot between the two is refused by the linear model and placed by the non-linear one."""
    from lps.qada.geometry import RatioTables

    intr = Intrinsics(side_mm=2.75, delta_rad=0.1)
    a = linear_half_width_mm(intr)
    s = np.array([[a + 0.08, 0.1]])
    assert in_field_of_view(s, intr, "nonlinear") and not in_field_of_view(s, intr, "linear")
    p = ratios(s, intr)
    lin = estimate_image_points(p, intr, model="linear")
    assert not lin.valid[0] and lin.codes[0] == "outside_fov"
    tables = RatioTables(2.75, delta_rad=0.1, grid_mm=None)
    auto = estimate_image_points(p, intr, model="auto", tables=tables)
    assert auto.valid[0] and auto.models[0] == "nonlinear"
    np.testing.assert_allclose(auto.u_mm, image_point_from_spot_centre(s, intr), atol=2e-3)


def test_simulator_truth_and_coverage_use_the_same_gate():
    from lps.beacons.cell import default_cell
    from lps.conventions import project, rotation_from_euler
    from lps.qada.geometry import spot_centre_from_image_point
    from lps.world.simulator import OpticalWorld

    cell = default_cell()
    world = OpticalWorld(cell, LIN, reflections=False, snr_db=None)
    b = cell.beacon_positions_m()
    rng = np.random.default_rng(4)
    seen_out = 0
    for _ in range(40):
        pos = np.array([rng.uniform(-1.0, 3.0), rng.uniform(-1.0, 3.0), rng.uniform(0.0, 1.0)])
        R = rotation_from_euler(*np.deg2rad(rng.uniform(-15, 15, 3)))
        sig = world.beacon_signals(pos, R)
        s = spot_centre_from_image_point(project(b, pos, R, LIN.h_ap_mm), LIN)
        gate = in_field_of_view(s, LIN) & (sig.los_gain > 0)
        np.testing.assert_array_equal(sig.visible, gate)
        seen_out += int(np.sum(~gate & (sig.los_v.sum(axis=1) > 0)))       # lit, yet outside the field of view
    assert seen_out > 0
    pos = np.array([[1.0, 1.0, 0.5], [2.6, 2.4, 1.2]])
    s = np.array([spot_centre_from_image_point(project(b, p, np.eye(3), LIN.h_ap_mm), LIN) for p in pos])
    for crit, model in (("all_quadrants", "nonlinear"), ("linear", "linear")):
        np.testing.assert_array_equal(received(b, pos, LIN, criterion=crit),
                                      np.array([in_field_of_view(si, LIN, model) for si in s]))


def test_saturated_channel_gives_the_saturated_code():
    from lps.pipeline import ImagePointStage

    msg = pb.CorrelationPeaks()
    msg.peaks.add(beacon_id="B1", detected=False, saturated=True, reason="channel v_sum saturated")
    msg.peaks.add(beacon_id="B2", detected=False, saturated=False, reason="snr 3 dB below 12 dB threshold")
    msg.peaks.add(beacon_id="B3", detected=True, p_x=0.999, p_y=0.0, sigma_p_x=1e-3, sigma_p_y=1e-3)
    msg.peaks.add(beacon_id="B4", detected=True, p_x=0.2, p_y=-0.1, sigma_p_x=1e-3, sigma_p_y=1e-3)
    out = ImagePointStage(LIN).process(msg)
    assert [ip.code for ip in out.points] == [pb.IMAGE_POINT_SATURATED, pb.IMAGE_POINT_NOT_DETECTED,
                                              pb.IMAGE_POINT_OUTSIDE_FOV, pb.IMAGE_POINT_USED]
    assert [ip.reason.split(":")[0] for ip in out.points] == ["saturated", "not_detected", "outside_fov", ""]
    assert out.points[3].model == "linear" and out.points[3].valid


# --- issue 14: tilted receiver, irregular layout, 50 dB ------------------------------------------------
BEACONS = [(0.35, 0.30, 3.1), (1.85, 0.55, 2.9), (1.55, 1.90, 3.2), (0.20, 1.45, 2.95)]


def _irregular_cell():
    from lps.beacons.cell import Beacon, CellConfig

    bs = [Beacon(id=f"B{i + 1}", position_m=p, code_index=i, shift_samples=10 * i) for i, p in enumerate(BEACONS)]
    return CellConfig(cell_id="irr", family="ls", code_length=1151, beacons=bs).validate()


def test_beacon_outside_the_field_of_view_is_refused_with_its_reason():
    """Issue 14, reproduced: 2.75 mm aperture tilted 8-13 deg under an irregular layout at SNR 50 dB. On main,
    13 % of the frames (60 poses, seed 3) gave `ok` ml fixes 0.6-1.6 m off, every one with a beacon imaged
    beyond l/2. Now those beacons are refused (outside_fov), the truth agrees they are outside the field of
    view, and no ok fix is grossly off (> 0.3 m: the good ones are at the millimetre level at 50 dB)."""
    from lps.acquisition.frontend import combine_quadrants
    from lps.acquisition.sim_source import SimulatedReceiver
    from lps.conventions import rotation_from_euler
    from lps.pipeline import CorrelationStage, ImagePointStage, PoseStage
    from lps.world.simulator import OpticalWorld
    from lps.world.trajectory import StaticPose

    cell = _irregular_cell()
    rng = np.random.default_rng(3)
    corr, ips, pose = CorrelationStage(cell), ImagePointStage(LIN), PoseStage(cell, ["ml"])
    world = OpticalWorld(cell, LIN, reflections=False, snr_db=None)
    refused = ok = 0
    for k in range(24):
        pos = np.array([rng.uniform(0.3, 1.8), rng.uniform(0.3, 1.8), rng.uniform(0.0, 0.5)])
        tilt, az = np.deg2rad(rng.uniform(8, 13)), rng.uniform(0, 2 * np.pi)
        rot = (tilt * np.cos(az), tilt * np.sin(az), rng.uniform(-np.pi, np.pi))
        q = world.render(pos, rotation_from_euler(*rot), cell.frame_samples, n_preroll=500, noise=False).quadrant_volts
        gains = tuple(float(1.2 / max(v, 1e-9)) for v in np.abs(combine_quadrants(q)).max(axis=1))
        rx = SimulatedReceiver(cell, "rx0", StaticPose(pos, rot), intrinsics_true=LIN,
                               world={"multipath": False, "snr_db": 50.0}, frontend={"fixed_gains": gains}, seed=k)
        raw, truth = rx.frame(0)
        points = ips.process(corr.process(raw.to_proto())[0])
        for ip, vis in zip(points.points, truth.visible):
            if ip.valid:
                assert vis, "an image point used for a beacon the truth has outside the field of view"
            if ip.code == pb.IMAGE_POINT_OUTSIDE_FOV:
                refused += 1
                assert ip.reason.startswith("outside_fov")
        pose.priors.clear()
        (fix,) = pose.process(points)
        if fix.fix.status == pb.FIX_OK:
            ok += 1
            p = fix.fix.position_m
            assert np.linalg.norm([p.x - pos[0], p.y - pos[1], p.z - pos[2]]) < 0.3
    assert refused > 0 and ok > 0
