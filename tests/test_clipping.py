"""Clipped samples and the AGC's headroom (issue 15: a frame with one clipped sample lost every beacon).

* a handful of clipped samples on a noise-dominated channel keep every beacon, and the image points stay
  within their covariance of the truth; a heavily clipped channel still rejects them ("saturated");
* the bound of lps.correlation.clipping holds on the true shift of every peak (clipped frame vs the same
  frame unclipped) at its stated level;
* ``RawFrame.clipped_samples`` round-trips and is checked;
* the headroom AGC clips in at most its derived fraction of frames at 10 and 50 dB (several seeds), where
  the hold-to-full-scale table clips in many.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from lps.acquisition.frame import RawFrameData
from lps.acquisition.frontend import FrontEnd, FrontEndOptions, headroom_levels
from lps.acquisition.sim_source import SimulatedReceiver, static_receiver
from lps.beacons.cell import default_cell
from lps.correlation.clipping import CLIP_ALPHA, CLIP_BIAS_FRACTION, clip_excess_bound
from lps.errors import ConfigError, DecodeError
from lps.msg import pb
from lps.pipeline import CorrelationStage, ImagePointStage
from lps.qada.geometry import Intrinsics
from lps.world.trajectory import CircleTrajectory

CELL = default_cell()
INTR = Intrinsics(h_ap_mm=2.6, side_mm=2.75)          # deploy/default.toml's receiver
HOLD_TABLE = ((3000, 20), (3500, 10), (4000, 0))      # the deployments' table before issue 15
SEEDS = (0, 1, 2)
FRAMES = range(30, 38)                                 # after the AGC's ramp-up


@pytest.fixture(scope="module")
def stages():
    return CorrelationStage(CELL), ImagePointStage(INTR)


@pytest.fixture(scope="module")
def frames():
    """(raw, truth) at 10 dB, three seeds, the headroom AGC (no clipping of its own)."""
    out = []
    for seed in SEEDS:
        rx = static_receiver(CELL, "rx0", [1.0, 0.8, 0.0], (0.0, 0.0, 0.5), intrinsics_true=INTR, seed=seed,
                             world={"snr_db": 10.0, "multipath": False}, frontend={"agc_mode": "headroom"})
        out += [rx.frame(k) for k in FRAMES]
    assert not any(raw.saturation().any() for raw, _ in out)
    return out


def clip_top(raw: RawFrameData, channel: int, k: int) -> RawFrameData:
    """The frame as a gain ``alpha`` times higher on ``channel`` would have digitised it: ``alpha`` puts
    the full scale between the k-th and (k+1)-th largest |code - offset|, so about k samples clip."""
    off, fs = raw.adc_offset, raw.adc_full_scale
    x = raw.samples[channel].astype(float) - off
    a = np.sort(np.abs(x))[::-1]
    alpha = min(off, fs - off) / (0.5 * (a[k - 1] + a[k]))
    samples = raw.samples.copy()
    samples[channel] = np.clip(np.rint(off + alpha * x), 0, fs).astype(np.int16)
    gains = raw.gains.copy()
    gains[channel] *= alpha
    return RawFrameData(raw.receiver_id, raw.frame_seq, raw.acq_time_ns, samples, gains, adc_offset=off,
                        adc_full_scale=fs, codes_per_volt=raw.codes_per_volt)


def nees(ip: pb.ImagePoint, truth_mm) -> float:
    e = np.array([ip.x_mm - truth_mm[0], ip.y_mm - truth_mm[1]])
    cov = np.array([[ip.cov_xx_mm2, ip.cov_xy_mm2], [ip.cov_xy_mm2, ip.cov_yy_mm2]])
    return float(e @ np.linalg.solve(cov, e))


def test_a_handful_of_clipped_samples_keeps_the_beacons(stages, frames):
    corr, ips = stages
    d_clip, d_ref = [], []
    cases = [(c, k) for c in (1, 2) for k in (1, 2, 3)] + [(0, 1)]   # v_LR, v_BT: noise-dominated at 10 dB
    for raw, truth in frames:
        ref = [nees(ip, u) for ip, u in zip(ips.process(corr.process(raw.to_proto())[0]).points,
                                            truth.image_points_mm)]
        for c, k in cases:
            clipped = clip_top(raw, c, k)
            assert clipped.saturation()[c] and 1 <= clipped.clipped_counts()[c] <= k + 1
            pk, _, peaks = corr.process(clipped.to_proto())
            assert all(p.detected for p in peaks), [p.reason for p in peaks]
            assert all(p.saturated for p in peaks)              # the frame's flag is still reported
            for ip, u in zip(ips.process(pk).points, truth.image_points_mm):
                assert ip.valid, ip.reason
                d_clip.append(nees(ip, u))
            d_ref += ref
    d_clip, d_ref = np.array(d_clip), np.array(d_ref)
    # within their covariance of the truth: the Mahalanobis distance to the truth moves by at most the
    # clipping bias, <= CLIP_BIAS_FRACTION sigma per channel, so <= 2 f over a ratio pair (triangle inequality)
    assert np.all(np.sqrt(d_clip) <= np.sqrt(d_ref) + 2 * CLIP_BIAS_FRACTION), np.max(np.sqrt(d_clip) - np.sqrt(d_ref))
    # and the frames' NEES is that of a consistent covariance: mean 2 (99.9 % band of the 96 distinct points)
    n = len(frames) * 4
    assert np.mean(d_clip) < stats.chi2.isf(1e-3, 2 * n) / n, np.mean(d_clip)


def test_the_bound_holds_on_the_true_peak_shift(stages, frames):
    """|δ| of every beacon's peak (clipped minus unclipped correlation at the same lag) ≤ the bound, except
    in at most the stated fraction ``CLIP_ALPHA`` of (frame, channel) cases (binomial 99.9 % bound)."""
    corr, _ = stages
    w_peak = np.abs(corr.bank._waveforms).max(axis=1)
    violations = finite = 0
    for raw, _ in frames:
        _, res0, _ = corr.process(raw.to_proto())
        for c in range(3):
            for k in (1, 2, 3, 5):
                clipped = clip_top(raw, c, k)
                _, res, _ = corr.process(clipped.to_proto())
                bound_v, _ = clip_excess_bound(clipped)
                if not np.isfinite(bound_v[c]):
                    continue
                finite += 1
                lag = np.argmax(np.abs(res0.s), axis=1)
                cols = np.arange(res.n_beacons)
                shift = np.abs(res.corr[c, cols, lag] - res0.corr[c, cols, lag])
                violations += bool(np.any(shift > bound_v[c] * w_peak / res.energy))
    assert finite >= 0.9 * len(frames) * 12
    assert violations <= stats.binom.isf(1e-3, finite, CLIP_ALPHA), (violations, finite)


def test_a_heavily_clipped_channel_still_rejects_the_beacons(stages, frames):
    corr, ips = stages
    raw, _ = frames[0]
    clipped = clip_top(raw, 1, 300)                            # 300 samples of v_LR at the rails
    bound_v, why = clip_excess_bound(clipped)
    assert np.isinf(bound_v[1]) and "noise tail" in why[1]
    pk, _, peaks = corr.process(clipped.to_proto())
    assert not any(p.detected for p in peaks)
    assert all("v_LR" in p.reason and "saturated" in p.reason for p in peaks)
    assert [ip.code for ip in ips.process(pk).points] == [pb.IMAGE_POINT_SATURATED] * len(peaks)


def test_more_clipping_than_the_peaks_noise_allows_is_rejected(stages, frames):
    """v_sum at 10 dB is mostly signal: its samples' spread is ~3x the noise's, so a few clipped samples
    already exceed 0.1 sigma of the peak and the beacons go, with the bias in the reason."""
    corr, _ = stages
    raw, _ = frames[0]
    _, _, peaks = corr.process(clip_top(raw, 0, 8).to_proto())
    assert not any(p.detected for p in peaks)
    assert all(f"> {CLIP_BIAS_FRACTION:g})" in p.reason for p in peaks), [p.reason for p in peaks]


def test_without_a_bound_any_saturated_channel_rejects_every_beacon(stages, frames):
    from lps.correlation import detect

    corr, _ = stages
    raw, _ = frames[0]
    clipped = clip_top(raw, 1, 1)
    res = corr.bank.correlate(clipped.volts())
    peaks = detect(res, CELL.beacon_ids(), saturated=clipped.saturation())
    assert [p.reason for p in peaks] == ["channel v_LR saturated"] * 4
    with pytest.raises(ConfigError, match="clip_excess_v"):
        detect(res, CELL.beacon_ids(), saturated=clipped.saturation(), clip_excess_v=[0.0, 0.0])


def test_clipped_samples_round_trip_through_the_proto():
    x = np.full((3, 50), 2000, np.int16)
    x[0, :3], x[2, 7] = 4000, 0
    frame = RawFrameData("rx0", 3, 10, x, np.ones(3))
    assert frame.clipped_counts().tolist() == [3, 0, 1]
    msg = frame.to_proto()
    assert list(msg.clipped_samples) == [3, 0, 1]
    back = RawFrameData.from_proto(pb.RawFrame.FromString(msg.SerializeToString()))
    assert back.clipped_counts().tolist() == [3, 0, 1] and back.clipped_samples is not None
    # a producer's count travels as sent; an older producer (no field) is counted from the codes
    msg2 = RawFrameData("rx0", 4, 0, x, np.ones(3), clipped_samples=np.array([5, 0, 1])).to_proto()
    assert RawFrameData.from_proto(msg2).clipped_counts().tolist() == [5, 0, 1]
    del msg2.clipped_samples[:]
    old = RawFrameData.from_proto(msg2)
    assert old.clipped_samples is None and old.clipped_counts().tolist() == [3, 0, 1]
    # more reported than the codes show (not visible in the samples): not bounded
    assert np.isinf(clip_excess_bound(RawFrameData("rx0", 4, 0, x, np.ones(3),
                                                   clipped_samples=np.array([5, 0, 1])))[0][0])
    for bad in ([1, 2], [1, 2, 51]):
        del msg2.clipped_samples[:]
        msg2.clipped_samples.extend(bad)
        with pytest.raises(DecodeError, match="RawFrame.clipped_samples"):
            RawFrameData.from_proto(msg2)


def test_front_end_counts_its_clipped_samples():
    fe = FrontEnd(fixed_gains=(1.0, 1.0, 1.0), bandpass=False)
    v = np.zeros((3, 100))
    v[0, :4], v[1, 10] = 3.0, -3.0                             # ±3 V at 1000 codes/V: beyond ±2000 codes
    acq = fe.acquire_filtered(v)
    assert acq.saturated.tolist() == [True, True, False]
    assert acq.to_raw_frame("rx0", 0, 0).clipped_counts().tolist() == [4, 1, 0]


def test_headroom_levels_follow_the_peak_distribution():
    lo, hi = headroom_levels(11560, 1e-3)
    # the median peak of N Gaussian samples at hi - offset clips with probability 1e-3 (module doc)
    d_med = stats.norm.isf(np.log(2) / (2 * 11560))
    sigma = (hi - 2000) / d_med
    assert 1 - (1 - 2 * stats.norm.sf(2000 / sigma)) ** 11560 == pytest.approx(1e-3, rel=0.01)
    assert 2000 < lo < hi < 4000
    _, hi2 = headroom_levels(11560, 1e-4)
    assert hi2 < hi                                             # rarer clipping: more headroom
    with pytest.raises(ConfigError, match="agc_mode"):
        FrontEndOptions.from_dict({"agc_mode": "edge"})


def _clipping_frames(snr_db: float, seed: int, mode: str, n_frames: int) -> tuple[int, int]:
    """(frames with a clipped channel, frames counted) after the ramp-up (first 40), the default
    deployment's moving receiver."""
    fe = {"agc_ranges": [list(r) for r in HOLD_TABLE]}
    if mode == "headroom":
        fe["agc_mode"] = "headroom"
    traj = CircleTrajectory([1.0, 1.0, 0.0], 0.25, 60.0, gamma_offset_rad=np.deg2rad(30.0))
    rx = SimulatedReceiver(CELL, "rx0", traj, intrinsics_true=INTR, seed=seed, frontend=fe,
                           world={"snr_db": snr_db, "multipath": False}, start_time_ns=0)
    sat = [bool(rx.frame(k)[0].saturation().any()) for k in range(n_frames)]
    return sum(sat[40:]), len(sat[40:])


@pytest.mark.parametrize("snr_db", [10.0, 50.0])
def test_headroom_agc_rarely_clips(snr_db):
    n_frames = 500
    clipped = counted = 0
    for seed in SEEDS:
        c, n = _clipping_frames(snr_db, seed, "headroom", n_frames)
        clipped, counted = clipped + c, counted + n
    # at most p = 1e-3 per channel and frame (at the band's top), three channels: binomial 99.9 % bound
    limit = stats.binom.isf(1e-3, counted, 3 * 1e-3)
    print(f"headroom AGC at {snr_db:g} dB: {clipped} of {counted} frames clipped (limit {limit:g})")
    assert clipped <= limit


def test_holding_up_to_full_scale_clips_often():
    """The contrast that makes the test above meaningful: the old hold table at 10 dB."""
    c, n = _clipping_frames(10.0, 0, "table", 500)
    print(f"hold table at 10 dB: {c} of {n} frames clipped")
    assert c > stats.binom.isf(1e-3, n, 3 * 1e-3)


def test_headroom_rules_hold_in_band_step_down_above_and_cap_the_climb():
    fe = FrontEnd(agc_mode="headroom", initial_steps=(100, 100, 100))
    n = 11560
    lo, hi = headroom_levels(n, 1e-3)
    g = float(fe.gain_of_step(100))
    steps = fe.agc_update(np.array([0.5 * (lo + hi), hi + 50.0, 2000.0 + 0.5 * (lo - 2000.0)]),
                          np.zeros(3, dtype=bool), n)
    assert steps[0] == 100                                      # in the band: hold
    centre = np.sqrt((lo - 2000.0) * (hi - 2000.0))
    assert steps[1] < 100 and fe.gain_of_step(steps[1]) * (hi + 50.0 - 2000.0) / g <= centre
    # below the band: the table's +20, capped where the expected peak would reach hi
    assert 100 < steps[2] <= 120 and fe.gain_of_step(steps[2]) * 0.5 * (lo - 2000.0) / g < hi - 2000.0
    low = FrontEnd(agc_mode="headroom", initial_steps=(5, 5, 5))   # gain 6: the table's +10 would be 2.7x
    s_low = low.agc_update(np.array([lo - 10.0] * 3), np.zeros(3, dtype=bool), n)
    assert 5 < s_low[0] < 15 and low.gain_of_step(s_low[0]) * (lo - 10.0 - 2000.0) / 6.0 < hi - 2000.0
    sat = fe.agc_update(np.array([4000.0] * 3), np.ones(3, dtype=bool), n)
    assert np.all(sat < steps)                                  # a clipped frame still steps down (0.85x)
    with pytest.raises(ConfigError, match="n_samples"):
        fe.agc_update(np.zeros(3), np.zeros(3, dtype=bool))


def test_the_bound_is_scipy_stats_formula_to_the_bit():
    """clip_excess_bound (scipy.special) gives the module's formula in scipy.stats' norm / poisson to the bit:
    a few clipped samples on either rail, many (not a noise tail), and none."""
    rng = np.random.default_rng(5)
    for trial in range(30):
        sd = rng.uniform(200.0, 700.0)
        x = np.clip(np.rint(2000 + sd * rng.standard_normal((3, 11560))), 0, 4000).astype(np.int16)
        x[0, :trial % 5] = 4000
        x[1, 100:100 + trial % 3] = 0
        x[2, :trial * 20] = 4000
        frame = RawFrameData("rx0", 0, 0, x, np.array([30.0, 150.0, 150.0]))
        got, _ = clip_excess_bound(frame)
        for c in range(3):
            hi, lo = x[c] >= 4000, x[c] <= 0
            k_hi, k_lo = int(hi.sum()), int(lo.sum())
            k = k_hi + k_lo
            if k == 0:
                assert got[c] == 0.0
                continue
            u = x[c][~(hi | lo)].astype(np.float64)
            sigma, mu = float(u.std()), float(u.mean())
            d_hi, d_lo = (4000 - mu) / sigma, mu / sigma
            lam = x.shape[1] * (stats.norm.sf(d_hi) + stats.norm.sf(d_lo))
            if stats.poisson.sf(k - 1, lam) < CLIP_ALPHA:
                assert np.isinf(got[c])
                continue
            total = sum(kk * sigma * (float(stats.norm.isf(CLIP_ALPHA / k * stats.norm.sf(d))) - d)
                        for kk, d in ((k_hi, d_hi), (k_lo, d_lo)) if kk)
            assert got[c] == total / (float(frame.codes_per_volt) * 30.0 * (1 if c == 0 else 5))
