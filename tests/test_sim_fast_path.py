"""The simulator's channel-domain fast path (lps.acquisition.sim_source, "Fast path") against the reference
(four quadrants through OpticalWorld.render and FrontEnd.acquire), and its batch API."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
from lps.beacons import default_cell
from lps.world.channel import Ambient
from lps.world.trajectory import CircleTrajectory, StaticPose

TRAJ = CircleTrajectory((1.0, 1.0, 0.0), 0.3, 20.0)


@pytest.fixture(scope="module")
def cell():
    return default_cell()


def _pair(cell, world, **kw):
    return tuple(SimulatedReceiver(cell, "rx0", TRAJ, world=world, seed=3, path=path, **kw)
                 for path in ("channels", "quadrants"))


@pytest.mark.parametrize("world", [
    {"multipath": False, "noise": False},
    {"multipath": True, "noise": False},
    {"multipath": False, "noise": False, "ambient": Ambient(dc_w_m2=5.0, flicker_depth=0.3, sun_w_m2=10.0)},
])
def test_noise_free_frames_equal_the_reference_path(cell, world):
    """Same physics: without noise the codes, gains (AGC included) and truth are the reference's."""
    fast, ref = _pair(cell, world)
    for k in range(6):
        (ra, ta), (rb, tb) = fast.frame(k), ref.frame(k)
        # linear split of the band-pass: equal to float rounding; a code may flip only on an exact .5
        assert np.abs(ra.samples.astype(int) - rb.samples.astype(int)).max() <= 1
        assert np.mean(ra.samples != rb.samples) < 1e-4
        np.testing.assert_array_equal(ra.gains, rb.gains)
        np.testing.assert_array_equal(ta.visible, tb.visible)
        np.testing.assert_allclose(ta.image_points_mm, tb.image_points_mm)


def test_back_to_back_noise_free_frames_equal_the_reference_path():
    """Back to back the preroll sees the previous repetition: the cached window is keyed by its phase."""
    cell = default_cell()
    cell = dataclasses.replace(cell, sync=dataclasses.replace(cell.sync, back_to_back=True))
    fast, ref = _pair(cell, {"multipath": False, "noise": False}, frontend={"fixed_gains": (40.0, 100.0, 100.0)})
    for k in (0, 1, 2, 5):
        a, b = fast.frame(k)[0], ref.frame(k)[0]
        assert np.abs(a.samples.astype(int) - b.samples.astype(int)).max() <= 1


@pytest.mark.parametrize("model", ["quadrant", "sum", "thesis"])
def test_noise_has_the_reference_distribution(cell, model):
    """Noise per channel (after the band-pass) has the reference path's standard deviation, and its SNR."""
    w = {"multipath": False, "noise_model": model}
    gains = {"fixed_gains": (40.0, 100.0, 100.0)}
    fast = SimulatedReceiver(cell, "rx0", TRAJ, world=w, seed=3, frontend=gains)
    ref = SimulatedReceiver(cell, "rx0", TRAJ, world=w, seed=3, frontend=gains, path="quadrants")
    clean = SimulatedReceiver(cell, "rx0", TRAJ, world={**w, "noise": False}, seed=3, frontend=gains)
    n = 40
    sa, sb = [], []
    for k in range(n):
        c = clean.frame(k)[0].volts().astype(float)
        sa.append((fast.frame(k)[0].volts() - c).std(axis=1))
        sb.append((ref.frame(k)[0].volts() - c).std(axis=1))
        assert fast.frame(k)[1].snr_db == pytest.approx(ref.frame(k)[1].snr_db, abs=1e-9)
    sa, sb = np.mean(sa, axis=0), np.mean(sb, axis=0)
    # each std estimate over n·11560 correlated samples: relative scatter well below 1 %
    if model == "quadrant":
        np.testing.assert_allclose(sa, sb, rtol=0.02)
    else:   # common mode: all of it on v_sum, none on the differences
        assert sa[0] == pytest.approx(sb[0], rel=0.02)
        assert np.all(sa[1:] < 1e-3 * sa[0]) and np.all(sb[1:] < 1e-3 * sb[0])
    # different frames draw different noise; the same frame the same
    assert not np.array_equal(fast.frame(1)[0].samples, fast.frame(2)[0].samples)


def test_seeded_and_reproducible_in_any_order(cell):
    a = SimulatedReceiver(cell, "rx0", TRAJ, world={"multipath": False}, seed=7)
    b = SimulatedReceiver(cell, "rx0", TRAJ, world={"multipath": False}, seed=7)
    seq = [a.frame(k)[0].samples for k in range(4)]
    np.testing.assert_array_equal(b.frame(3)[0].samples, seq[3])
    np.testing.assert_array_equal(b.frame(0)[0].samples, seq[0])


def test_batch_equals_one_by_one(cell):
    """simulate_frames over many receivers (different poses, seeds, noise models, one static) gives the
    frames each receiver gives alone, in any mix of frame numbers."""
    def fleet():
        out = [SimulatedReceiver(cell, f"rx{i}", CircleTrajectory((1.0, 1.0, 0.0), 0.2 + 0.02 * i, 20.0 + i),
                                 world={"multipath": i % 3 == 0, "noise_model": ("quadrant", "sum")[i % 2]},
                                 seed=i) for i in range(6)]
        out.append(SimulatedReceiver(cell, "still", StaticPose([1.2, 0.7, 0.0]), world={"multipath": False}, seed=9))
        return out

    one, many = fleet(), fleet()
    ks = [0, 1, 2, 0, 3, 1, 2]
    alone = [rx.frame(k) for rx, k in zip(one, ks)]
    batch = simulate_frames(list(zip(many, ks)))
    for (ra, ta), (rb, tb) in zip(alone, batch):
        np.testing.assert_array_equal(ra.samples, rb.samples)
        np.testing.assert_array_equal(ra.gains, rb.gains)
        assert ta.frame_seq == tb.frame_seq and ta.receiver_id == tb.receiver_id
    # next frames in a batch after the AGC has run: still equal
    batch2 = simulate_frames([(rx, k + 1) for rx, k in zip(many, ks)])
    for rx, k, (rb, _) in zip(one, ks, batch2):
        np.testing.assert_array_equal(rx.frame(k + 1)[0].samples, rb.samples)


@pytest.mark.parametrize("model", ["sum", "thesis"])
def test_common_mode_models_draw_the_reference_noise(cell, model):
    """The common-mode models use the reference path's own draws: the same frames to float rounding."""
    fast, ref = _pair(cell, {"multipath": False, "noise_model": model})
    for k in range(4):
        a, b = fast.frame(k)[0], ref.frame(k)[0]
        assert np.abs(a.samples.astype(int) - b.samples.astype(int)).max() <= 1
        assert np.mean(a.samples != b.samples) < 1e-3
        np.testing.assert_array_equal(a.gains, b.gains)
