"""Optical world: channel gains, room, ambient light, noise definition, trajectories (REFERENCES §3)."""

from __future__ import annotations

import numpy as np
import pytest

from lps import constants as C
from lps.beacons import default_cell
from lps.conventions import project, rotation_from_euler
from lps.errors import ConfigError
from lps.qada.geometry import (
    image_point_from_spot_centre,
    linear_gain_mm,
    quadrant_areas,
    ratios_from_areas,
    spot_centre_from_image_point,
)
from lps.world import (
    Ambient,
    CircleTrajectory,
    OpticalWorld,
    Room,
    StaticPose,
    WaypointTrajectory,
    drone_path,
    first_reflection_gain,
    lambertian_order,
    los_gain,
    trajectory_from_dict,
)
from lps.world.simulator import WorldOptions


@pytest.fixture(scope="module")
def cell():
    return default_cell()


def test_lambertian_order_from_beam_angle():
    assert np.isclose(lambertian_order(120.0), 1.0)
    assert np.isclose(lambertian_order(150.0), -np.log(2) / np.log(np.cos(np.radians(75.0))))
    # half power at the half beam angle
    m = lambertian_order(150.0)
    assert np.isclose(np.cos(np.radians(75.0)) ** m, 0.5)
    with pytest.raises(ConfigError):
        lambertian_order(180.0)


def test_los_gain_closed_form_and_zeros():
    led, axis, A = np.array([[0.3, -0.2, 3.0]]), np.array([[0.0, 0.0, -1.0]]), 7.5e-6
    rx, up = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    H, cphi, cpsi = los_gain(led, axis, [0.5], rx, up, A)
    d = np.linalg.norm(led[0] - rx)
    c = 3.0 / d
    assert np.isclose(H[0], 1.5 * A / (2 * np.pi * d**2) * c**0.5 * c)
    assert np.isclose(cphi[0], c) and np.isclose(cpsi[0], c)
    # receiver facing away, LED facing away
    assert los_gain(led, axis, [0.5], rx, -up, A)[0][0] == 0.0
    assert los_gain(led, -axis, [0.5], rx, up, A)[0][0] == 0.0
    # the "beam" cone cuts at half the beam angle, the hemisphere does not
    far = np.array([[5.0, 0.0, 1.0]])                       # ~79 deg off the LED axis
    assert los_gain(far, axis, [0.5], rx, np.array([0.6, 0, 0.8]), A, [150.0], "beam")[0][0] == 0.0
    assert los_gain(far, axis, [0.5], rx, np.array([0.6, 0, 0.8]), A, [150.0], "hemisphere")[0][0] > 0.0


def test_first_reflection_gain_closed_form_and_facing():
    args = {"led_m": [[0, 0, 2.0]], "led_axis": [[0, 0, -1.0]], "m": [1.0], "centres_m": [[1.0, 0, 1.0]],
            "areas_m2": [0.01], "reflectance": [0.8], "rx_m": [0, 0, 0.0], "rx_axis": [0, 0, 1.0], "area_m2": 1e-5}
    n_in = [[-1.0, 0, 0]]
    g = first_reflection_gain(normals=n_in, **args)[0, 0]
    D1 = D2 = np.sqrt(2.0)
    cphi = cos_alpha = cos_beta = cos_psi = 1 / np.sqrt(2)
    expect = 2 * 1e-5 * 0.8 * 0.01 / (2 * np.pi**2 * D1**2 * D2**2) * cphi * cos_alpha * cos_beta * cos_psi
    assert np.isclose(g, expect)
    assert first_reflection_gain(normals=[[1.0, 0, 0]], **args)[0, 0] == 0.0     # patch faces away


def test_room_patches_tile_the_surfaces():
    room = Room()
    p = room.patches(0.25, floor=True, ceiling=True)
    Lx, Ly, Lz = room.size_m
    assert np.isclose(p.areas_m2.sum(), 2 * (Lx * Lz + Ly * Lz + Lx * Ly))
    np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0)
    # normals point into the room: a step along the normal stays inside
    assert room.contains(p.centres_m + 0.01 * p.normals).all()
    assert len(room.patches(0.25)) == 896
    with pytest.raises(ConfigError) as e:
        Room.from_dict({"size_m": [4, 4, 3.4], "rho_wall": 0.5})
    assert e.value.key == "room.rho_wall"
    with pytest.raises(ConfigError):
        Room(rho_walls=1.5)


def test_los_amplitudes_follow_the_geometry_exactly(cell):
    world = OpticalWorld(cell, reflections=False, snr_db=None)
    R = rotation_from_euler(0.05, -0.03, 0.4)
    t = np.array([0.8, 1.3, 0.2])
    sig = world.beacon_signals(t, R)
    u = project(cell.beacon_positions_m(), t, R, 2.6)
    np.testing.assert_allclose(sig.image_points_mm, u)
    A = quadrant_areas(spot_centre_from_image_point(u, world.intrinsics), 2.75, 3.9)
    np.testing.assert_allclose(np.array(ratios_from_areas(sig.los_v)).T, np.array(ratios_from_areas(A)).T,
                               atol=1e-12)
    assert sig.visible.all() and not sig.reflected_v.any()


def test_near_far_amplitude_law(cell):
    """Amplitude ∝ cos^m(φ)·cos(ψ)/d² (spot fully on the photodiode)."""
    world = OpticalWorld(cell, reflections=False, snr_db=None)
    b = cell.beacon_positions_m()[0]
    m = lambertian_order(150.0)
    amps, law = [], []
    for t in ([1.3, 0.7, 0.0], [0.6, 1.4, 0.5], [1.0, 0.2, 1.0], [1.6, 0.4, 1.8]):
        for R in (np.eye(3), rotation_from_euler(0.1, 0.05, 1.0)):
            sig = world.beacon_signals(t, R)
            d = b - np.asarray(t)
            dist = np.linalg.norm(d)
            cphi = d[2] / dist                      # LED points down
            cpsi = (R[:, 2] @ d) / dist
            amps.append(sig.los_v[0].sum())
            law.append(cphi**m * cpsi / dist**2)
    ratio = np.array(amps) / np.array(law)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    expected_k = C.RESPONSIVITY_IR_A_PER_W * 1.5 * 5e4 * (m + 1) * (2.75e-3) ** 2 / (2 * np.pi)
    assert np.isclose(ratio[0], expected_k)


def _direction_from_ratios(v4, intr):
    """What a linear estimator would read: image point from the ratios, then X/Z, Y/Z."""
    px, py = ratios_from_areas(v4)
    s = -linear_gain_mm(intr.side_mm, intr.delta_rad) * np.stack([px, py], axis=1)
    u = image_point_from_spot_centre(s, intr)
    return -u / intr.h_ap_mm


def test_multipath_pulls_the_ratios_towards_the_nearer_wall(cell):
    world = OpticalWorld(cell, reflections=True, snr_db=None)
    t = np.array([2.6, 1.0, 0.0])             # 0.4 m from the x = 3 wall, centred in y (room y in [-1, 3])
    sig = world.beacon_signals(t, np.eye(3))
    assert np.all(sig.reflected_v.sum(axis=1) > 0.05 * sig.los_v.sum(axis=1))
    d_los = _direction_from_ratios(sig.los_v, world.intrinsics)
    d_mp = _direction_from_ratios(sig.total_v, world.intrinsics)
    shift = d_mp - d_los
    assert np.all(shift[:, 0] > 0.0), shift          # towards +x: the near wall
    assert np.all(np.abs(shift[:, 0]) > np.abs(shift[:, 1])), shift
    # and the mirror image: near the x = -1 wall the pull is towards -x
    sig = world.beacon_signals([-0.6, 1.0, 0.0], np.eye(3))
    shift = _direction_from_ratios(sig.total_v, world.intrinsics) - _direction_from_ratios(sig.los_v,
                                                                                          world.intrinsics)
    assert np.all(shift[:, 0] < 0.0), shift


def test_reflections_flag_and_patch_convergence(cell):
    t = [2.0, 1.2, 0.0]
    off = OpticalWorld(cell, reflections=False, snr_db=None).beacon_signals(t, np.eye(3))
    assert not off.reflected_v.any()
    coarse = OpticalWorld(cell, snr_db=None, patch_size_m=0.25).beacon_signals(t, np.eye(3))
    fine = OpticalWorld(cell, snr_db=None, patch_size_m=0.1).beacon_signals(t, np.eye(3))
    np.testing.assert_allclose(coarse.los_v, off.los_v)
    np.testing.assert_allclose(coarse.reflected_v.sum(axis=1), fine.reflected_v.sum(axis=1), rtol=0.02)


def test_snr_definition_measured_within_half_a_db(cell):
    world = OpticalWorld(cell, reflections=False, snr_db=10.0, rng=np.random.default_rng(5))
    t, R, n = [1.2, 0.9, 0.0], np.eye(3), cell.frame_samples
    clean = world.render(t, R, n, noise=False).quadrant_volts
    for snr in (10.0, 0.0, 20.0):
        w = OpticalWorld(cell, reflections=False, snr_db=snr)
        r = w.render(t, R, n, rng=np.random.default_rng(7))
        noise = r.quadrant_volts - clean
        vsum_clean, vsum_noise = clean.sum(axis=0), noise.sum(axis=0)
        measured = 10 * np.log10(np.mean(vsum_clean**2) / np.var(vsum_noise))
        assert abs(measured - snr) < 0.5, (snr, measured)
        assert abs(r.snr_db - snr) < 1e-9
        # iid on the quadrants
        c = np.corrcoef(noise)
        assert np.abs(c - np.eye(4)).max() < 0.05


def test_absolute_noise_model(cell):
    amb = Ambient(sun_w_m2=20.0)
    world = OpticalWorld(cell, reflections=False, snr_db=None, ambient=amb)
    t = [1.0, 1.0, 0.0]
    sig = world.beacon_signals(t, np.eye(3))
    B = 125e3
    i_q = 20.0 * (2.75e-3) ** 2 * 0.65 / 4 + sig.dc_current_a
    expect = np.sqrt((15e-9) ** 2 * B + (5e4) ** 2 * 2 * 1.602176634e-19 * i_q * B)
    assert np.isclose(world.noise_sigma_absolute_v(sig), expect)
    r = world.render(t, np.eye(3), 20_000, rng=np.random.default_rng(0))
    clean = world.render(t, np.eye(3), 20_000, noise=False)
    assert np.isclose((r.quadrant_volts - clean.quadrant_volts).std(), expect, rtol=0.02)


def test_ambient_is_equal_on_every_quadrant(cell):
    amb = Ambient.from_dict({"dc_lux": 500, "flicker_depth": 0.3, "sun_w_m2": 10.0})
    assert amb.dc_w_m2 == 5.0
    w0 = OpticalWorld(cell, reflections=False, snr_db=None, noise=False)
    w1 = OpticalWorld(cell, reflections=False, snr_db=None, noise=False, ambient=amb)
    t, n = [1.0, 1.0, 0.0], 5000
    d = w1.quadrant_signals(t, np.eye(3), n) - w0.quadrant_signals(t, np.eye(3), n)
    np.testing.assert_allclose(d, np.tile(d[0], (4, 1)))
    spec = np.abs(np.fft.rfft(d[0] - d[0].mean()))
    f = np.fft.rfftfreq(n, 1 / 250e3)
    assert abs(f[np.argmax(spec)] - 100.0) < 50.0          # 100 Hz flicker (resolution 50 Hz)
    with pytest.raises(ConfigError) as e:
        Ambient.from_dict({"dc_luxx": 3})
    assert e.value.key == "ambient.dc_luxx"


def test_world_options_validation():
    with pytest.raises(ConfigError) as e:
        WorldOptions.from_dict({"patch_size": 0.1})
    assert e.value.key == "world.patch_size"
    with pytest.raises(ConfigError):
        WorldOptions.from_dict({"led_cone": "narrow"})
    assert WorldOptions.from_dict({"room": {"size_m": [5, 5, 3]}}).room.size_m == (5.0, 5.0, 3.0)


def test_visibility_behind_and_outside_the_photodiode(cell):
    world = OpticalWorld(cell, reflections=False, snr_db=None)
    # upside down: every beacon behind the aperture
    sig = world.beacon_signals([1.0, 1.0, 0.0], rotation_from_euler(np.pi, 0.0, 0.0))
    assert not sig.in_front.any() and not sig.visible.any()
    assert np.all(np.isfinite(sig.image_points_mm)) and not sig.los_v.any()
    # tilted 70 degrees: in front but the spots fall off the photodiode
    sig = world.beacon_signals([1.0, 1.0, 0.0], rotation_from_euler(0.0, np.radians(70.0), 0.0))
    assert sig.in_front.all() and not sig.visible.any()


# --- trajectories ------------------------------------------------------------------------------

def test_static_and_waypoint_trajectories():
    s = StaticPose([1, 2, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(s.position_m(5.0), [1, 2, 3])
    np.testing.assert_allclose(s.rotation_rad(5.0), [0.1, 0.2, 0.3])
    w = WaypointTrajectory([0.0, 2.0], [[0, 0, 0], [2, 0, 0]], [[0, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(w.position_m(1.0), [1, 0, 0])
    np.testing.assert_allclose(w.rotation_rad(1.0), [0, 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(w.position_m(9.0), [2, 0, 0])                # held at the end
    loop = WaypointTrajectory([0.0, 1.0, 2.0], [[0, 0, 0], [1, 0, 0], [0, 0, 0]], loop=True)
    np.testing.assert_allclose(loop.position_m(2.5), [0.5, 0, 0])
    with pytest.raises(ConfigError):
        WaypointTrajectory([0.0, 0.0], [[0, 0, 0], [1, 0, 0]])


def test_circle_heads_along_its_velocity():
    c = CircleTrajectory((1.0, 1.0, 0.0), 0.3, 20.0, phase_rad=0.4)
    for t in (0.0, 3.0, 7.5, 13.0):
        v = (c.position_m(t + 1e-4) - c.position_m(t - 1e-4)) / 2e-4
        np.testing.assert_allclose(c.R(t) @ [1.0, 0, 0], v / np.linalg.norm(v), atol=1e-6)
        assert np.isclose(np.linalg.norm(c.position_m(t)[:2] - 1.0), 0.3)
        assert np.isclose(np.linalg.norm(v), 2 * np.pi * 0.3 / 20.0, rtol=1e-6)


def test_drone_path_is_a_closed_tilting_6dof_loop():
    tr = drone_path(centre_m=(1.0, 1.0, 1.0), period_s=30.0, max_tilt_deg=10.0)
    np.testing.assert_allclose(tr.position_m(0.0), tr.position_m(30.0), atol=1e-12)
    ts = np.linspace(0, 30, 301)
    rot = np.array([tr.rotation_rad(t) for t in ts])
    pos = np.array([tr.position_m(t) for t in ts])
    assert np.abs(rot[:, :2]).max() <= np.radians(10.0) + 1e-9
    assert np.abs(rot[:, :2]).max() > np.radians(0.5)                 # it does tilt
    assert np.ptp(pos[:, 2]) > 0.05                                    # and climbs
    v = np.gradient(pos, ts, axis=0)
    heading = np.array([tr.R(t) @ [1.0, 0, 0] for t in ts])[:, :2]
    vh = v[:, :2] / np.linalg.norm(v[:, :2], axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", heading / np.linalg.norm(heading, axis=1, keepdims=True), vh)) > 0.99


def test_trajectory_from_dict():
    tr = trajectory_from_dict({"kind": "circle", "centre_m": [1, 1, 0], "radius_m": 0.3, "period_s": 20})
    np.testing.assert_allclose(tr.position_m(0.0), [1.3, 1.0, 0.0])
    tr = trajectory_from_dict({"kind": "static", "position_m": [1, 1, 0], "rotation_deg": [0, 0, 90]})
    np.testing.assert_allclose(tr.rotation_rad(0.0), [0, 0, np.pi / 2])
    tr = trajectory_from_dict({"kind": "waypoints", "times_s": [0, 1], "positions_m": [[0, 0, 0], [1, 1, 0]],
                               "rotations_deg": [[0, 0, 0], [0, 0, 10]]})
    np.testing.assert_allclose(tr.position_m(0.5), [0.5, 0.5, 0])
    with pytest.raises(ConfigError) as e:
        trajectory_from_dict({"kind": "circle", "centre_m": [1, 1, 0], "radius": 0.3, "period_s": 20},
                             prefix="receivers.rx0.trajectory")
    assert e.value.key == "receivers.rx0.trajectory.radius"
    with pytest.raises(ConfigError) as e:
        trajectory_from_dict({"kind": "spiral"})
    assert e.value.key == "trajectory.kind"


def test_square_quadrant_areas_equal_the_polygon_clipping():
    """The closed-form areas of the first reflections' spots (lps.world.channel.square_quadrant_areas) are
    the polygon-clipping areas of lps.qada.geometry.quadrant_areas for an unrotated aperture: spots inside,
    across the rim and outside the disc, spots larger than the disc."""
    from lps.qada.geometry import quadrant_areas
    from lps.world.channel import square_quadrant_areas

    rng = np.random.default_rng(7)
    s = rng.uniform(-7.0, 7.0, (20_000, 2))
    for side_mm, radius_mm in [(2.75, 3.9), (1.0, 3.9), (8.0, 3.9), (2.75, 1.0)]:
        a = square_quadrant_areas(s, side_mm, radius_mm)
        b = quadrant_areas(s, side_mm, radius_mm)
        assert np.allclose(a, b, rtol=0, atol=1e-9 * side_mm**2)
        assert np.all(a >= -1e-12) and np.all(a.sum(axis=1) <= min(side_mm**2, np.pi * radius_mm**2) + 1e-9)


def test_first_reflections_leg_split_equals_the_one_shot_gain():
    """FirstReflections (the LED -> patch leg computed once) gives first_reflection_gain's dH."""
    from lps.world.channel import FirstReflections, first_reflection_gain
    from lps.world.room import Room

    rng = np.random.default_rng(3)
    p = Room().patches(0.5)
    led = np.array([[1.0, 1.0, 3.4], [0.5, 1.5, 3.4]])
    axis = np.array([[0, 0, -1.0], [0, 0, -1.0]])
    fr = FirstReflections(led, axis, [1.0, 2.0], p.centres_m, p.normals, p.areas_m2, p.reflectance, [150.0, 150.0])
    for _ in range(5):
        rx = rng.uniform([0.3, 0.3, 0.0], [1.7, 1.7, 1.0])
        ref = first_reflection_gain(led, axis, [1.0, 2.0], p.centres_m, p.normals, p.areas_m2, p.reflectance,
                                    rx, [0, 0, 1.0], 1e-5, [150.0, 150.0])
        assert np.allclose(fr.gain(rx, [0, 0, 1.0], 1e-5), ref, rtol=1e-12, atol=0)
        idx = np.arange(0, len(p.centres_m), 3)
        assert np.allclose(fr.gain(rx, [0, 0, 1.0], 1e-5, idx), ref[:, idx], rtol=1e-12, atol=0)
