"""Simulated acquisition: raw frames through the front end, ground truth, reproducibility, configuration."""

from __future__ import annotations

import numpy as np
import pytest
import tomllib

from lps.acquisition.frame import RawFrameData
from lps.acquisition.sim_source import (
    SimulatedReceiver,
    Truth,
    frame_rng,
    receivers_from_config,
    truth_to_proto,
)
from lps.beacons import default_cell
from lps.conventions import project, rotation_from_euler
from lps.errors import ConfigError
from lps.msg import pb
from lps.qada.geometry import Intrinsics, quadrant_areas, ratios_from_areas, spot_centre_from_image_point
from lps.world.channel import Ambient
from lps.world.trajectory import CircleTrajectory, StaticPose

POSE = ([1.25, 0.8, 0.1], (0.02, -0.03, np.radians(30.0)))


@pytest.fixture(scope="module")
def cell():
    return default_cell()


def fit_amplitudes(rx: SimulatedReceiver, raw: RawFrameData) -> np.ndarray:
    """Least-squares amplitudes (3, K) of each beacon's band-passed emission in the frame's channels."""
    pre, n = rx.n_preroll, raw.samples.shape[1]
    E = rx.world.emission(pre + n, -pre)                         # (K, pre + n), dark before the sync
    X = np.stack([rx.frontend.filter(np.tile(e, (3, 1)))[0, pre:] for e in E], axis=1)   # (n, K)
    a, *_ = np.linalg.lstsq(X, raw.volts().astype(float).T, rcond=None)
    return a.T


def geometry_ratios(cell, position, R, intr):
    u = project(cell.beacon_positions_m(), position, R, intr.h_ap_mm)
    A = quadrant_areas(spot_centre_from_image_point(u, intr), intr.side_mm, intr.radius_mm, intr.delta_rad)
    return np.stack(ratios_from_areas(A), axis=1)


@pytest.mark.parametrize("intr", [Intrinsics(), Intrinsics(x_c_mm=0.05, y_c_mm=-0.03, lam=1.1, delta_rad=0.08)])
def test_noise_free_frame_reproduces_the_geometry_ratios(cell, intr):
    R = rotation_from_euler(*POSE[1])
    amb = Ambient(dc_w_m2=5.0, flicker_depth=0.3, sun_w_m2=10.0)    # removed by the band-pass
    rx = SimulatedReceiver(cell, "rx0", StaticPose(POSE[0], POSE[1]), intr,
                           world={"multipath": False, "noise": False, "ambient": amb},
                           frontend={"fixed_gains": (40.0, 120.0, 120.0)})
    raw, truth = rx.frame(0)
    assert not raw.saturation().any()
    a = fit_amplitudes(rx, raw)
    p_fit = np.stack([a[1] / a[0], a[2] / a[0]], axis=1)
    p_geo = geometry_ratios(cell, POSE[0], R, intr)
    np.testing.assert_allclose(p_fit, p_geo, atol=1e-4)          # 12-bit rounding: ~2e-5
    # and without the ADC in the way the world's amplitudes are the geometry's to rounding
    sig = rx.world.beacon_signals(POSE[0], R)
    np.testing.assert_allclose(np.stack(ratios_from_areas(sig.total_v), axis=1), p_geo, atol=1e-12)
    # truth
    np.testing.assert_allclose(truth.image_points_mm, project(cell.beacon_positions_m(), POSE[0], R, intr.h_ap_mm))
    np.testing.assert_allclose(truth.rotation_rad, POSE[1], atol=1e-12)
    assert truth.visible.all() and truth.snr_db == float("inf")


def test_saturation_when_the_gain_is_forced_high(cell):
    rx = SimulatedReceiver(cell, "rx0", StaticPose(*POSE), world={"multipath": False},
                           frontend={"fixed_gains": (256.0, 256.0, 256.0)})
    raw, truth = rx.frame(0)
    assert raw.saturation().all() and truth.saturated.all()


def test_agc_settles_in_the_top_band(cell):
    rx = SimulatedReceiver(cell, "rx0", StaticPose(*POSE), world={"multipath": True}, seed=3)
    mv = []
    for k in range(14):
        raw, _ = rx.frame(k)
        mv.append(2000 + np.abs(raw.samples.astype(int) - 2000).max(axis=1))
    mv = np.array(mv)
    in_band = (mv >= 3500) & (mv < 4000)
    assert all(in_band[:10, c].any() for c in range(3)), mv
    # the gains travel with the frames and differ per channel (difference channels need more gain)
    raw, _ = rx.frame(13)
    assert raw.gains[1] > raw.gains[0] and raw.gains[2] > raw.gains[0]


def test_frames_are_reproducible_in_any_order(cell):
    def make(seed):
        return SimulatedReceiver(cell, "rx0", CircleTrajectory((1, 1, 0), 0.3, 20.0), world={"multipath": False},
                                 seed=seed)

    a, b = make(7), make(7)
    seq = [a.frame(k)[0] for k in range(4)]
    out_of_order = b.frame(3)[0]                  # runs the AGC through frames 0..2 first
    np.testing.assert_array_equal(seq[3].samples, out_of_order.samples)
    np.testing.assert_array_equal(seq[3].gains, out_of_order.gains)
    np.testing.assert_array_equal(b.frame(1)[0].samples, seq[1].samples)   # and back again
    c = make(8)
    assert not np.array_equal(c.frame(3)[0].samples, seq[3].samples)
    # the noise stream is keyed by (seed, receiver, frame)
    assert frame_rng(7, "rx0", 3).standard_normal() == frame_rng(7, "rx0", 3).standard_normal()
    assert frame_rng(7, "rx0", 3).standard_normal() != frame_rng(7, "rx1", 3).standard_normal()


def test_timing_pose_and_protos(cell):
    traj = CircleTrajectory((1, 1, 0), 0.3, 20.0)
    rx = SimulatedReceiver(cell, "rx7", traj, world={"multipath": False}, start_time_ns=10**18)
    raw, truth = rx.frame(5)
    assert raw.acq_time_ns == truth.acq_time_ns == 10**18 + int(5 * 0.5e9)
    np.testing.assert_allclose(truth.position_m, traj.position_m(2.5))
    np.testing.assert_allclose(truth.R, traj.R(2.5))
    assert abs(truth.snr_db - 10.0) < 1e-9
    msg = truth_to_proto(truth)
    assert isinstance(msg, pb.GroundTruth)
    back = pb.GroundTruth.FromString(msg.SerializeToString())
    assert back.frame.receiver_id == "rx7" and back.frame.frame_seq == 5
    assert [ip.beacon_id for ip in back.image_points] == cell.beacon_ids()
    assert np.isclose(back.image_points[2].x_mm, truth.image_points_mm[2, 0])
    assert np.isclose(back.rotation_rad.z, truth.rotation_rad[2])
    raw2 = RawFrameData.from_proto(pb.RawFrame.FromString(raw.to_proto().SerializeToString()))
    np.testing.assert_array_equal(raw2.samples, raw.samples)
    assert raw2.source_kind == "sim" and raw2.sync


def test_back_to_back_frames_follow_the_repetitions():
    from lps.beacons.cell import CellConfig, SyncConfig

    def frames(cell):
        rx = SimulatedReceiver(cell, "rx0", StaticPose(*POSE), world={"multipath": False, "noise": False},
                               frontend={"fixed_gains": (40.0, 120.0, 120.0)})
        return rx.frame(0)[0], rx.frame(1)[0]

    ls = default_cell()
    ls.sync = SyncConfig(back_to_back=True)
    raw0, raw1 = frames(ls)
    assert raw1.acq_time_ns == round(ls.repetition_samples / 250e3 * 1e9)
    assert not raw1.sync and raw0.samples.shape == raw1.samples.shape
    # LS repetitions end in W guard zeros: a static receiver sees the same window every repetition
    np.testing.assert_array_equal(raw0.samples, raw1.samples)
    # Kasami repeats with no gap: frame 1 starts inside the previous repetition's tail (the shifted beacons)
    d = ls.to_dict()
    d.update(family="kasami", code_length=1023, shift_samples=5)
    for b in d["beacons"]:
        b.pop("shift_samples")
    kas = CellConfig.from_dict(d)
    kas.sync = SyncConfig(back_to_back=True)
    raw0, raw1 = frames(kas)
    assert not np.array_equal(raw0.samples[:, :40], raw1.samples[:, :40])
    assert raw1.acq_time_ns == round(1023 * 10 / 250e3 * 1e9)


TOML = """
[receivers.rx0]
position_m = [1.0, 1.0, 0.0]
rotation_deg = [0.0, 0.0, 30.0]
snr_db = 10.0
seed = 1
multipath = true
[receivers.rx0.intrinsics]
h_ap_mm = 2.6
side_mm = 2.75
[receivers.rx0.ambient]
dc_lux = 300

[receivers.rx1]
trajectory = { kind = "circle", centre_m = [1, 1, 0], radius_m = 0.3, period_s = 20 }
snr_db = "absolute"
[receivers.rx1.frontend]
fixed_gains = [30.0, 100.0, 100.0]
"""


def test_from_config(cell):
    rxs = receivers_from_config(tomllib.loads(TOML)["receivers"], cell, source="scenario.toml")
    rx0, rx1 = rxs["rx0"], rxs["rx1"]
    assert rx0.seed == 1 and rx0.world.options.multipath and rx0.world.options.snr_db == 10.0
    assert rx0.world.options.ambient.dc_w_m2 == 3.0
    np.testing.assert_allclose(rx0.trajectory.rotation_rad(0.0), [0, 0, np.radians(30.0)])
    assert rx1.world.options.snr_db is None and rx1.fixed_gains
    raw, truth = rx1.frame(0)
    assert isinstance(truth, Truth) and raw.gains.tolist() == [30.0, 100.0, 100.0]
    assert truth.snr_db > 30.0                  # the absolute noise model is far quieter than 10 dB


@pytest.mark.parametrize("table, key", [
    ({"position_m": [1, 1, 0], "positon": 1}, "receivers.rx0.positon"),
    ({"position_m": [1, 1, 0], "intrinsics": {"h_ap": 2.6}}, "receivers.rx0.intrinsics.h_ap"),
    ({"position_m": [1, 1, 0], "ambient": {"lux": 3}}, "receivers.rx0.ambient.lux"),
    ({"position_m": [1, 1, 0], "frontend": {"gain": 3}}, "receivers.rx0.frontend.gain"),
    ({"position_m": [1, 1, 0], "room": {"size": 3}}, "receivers.rx0.room.size"),
    ({"trajectory": {"kind": "circle", "centre": [1, 1, 0]}}, "receivers.rx0.trajectory.centre"),
    ({"position_m": [1, 1, 0], "snr_db": "loud"}, "receivers.rx0.snr_db"),
    ({"position_m": [1, 1, 0], "seed": -1}, "receivers.rx0.seed"),
    ({"rotation_deg": [0, 0, 1]}, "receivers.rx0.position_m"),
    ({"position_m": [1, 1, 0], "trajectory": {"kind": "static"}}, "receivers.rx0.position_m"),
])
def test_from_config_names_the_wrong_key(cell, table, key):
    with pytest.raises(ConfigError) as e:
        SimulatedReceiver.from_config(table, cell, "rx0", source="scenario.toml")
    assert e.value.key == key
    assert "scenario.toml" in str(e.value)
