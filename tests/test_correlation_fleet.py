"""The correlation stage's batched fleet path gives the answers of the frame-by-frame reference.

Frames of deploy/fleet.toml's receivers (simulated: LS-1151, four beacons, SNR 10 dB, the AGC from its
first frame), and variants that leave the common case: a weak beacon (the cancellation and re-detection of
``lps.correlation.peaks``), an empty frame, clipped channels (a few samples: a finite clipping bound; many:
the channel rejects the beacons). Checked:

* ``detect_many`` = ``detect`` frame by frame, every field, to 1e-12 relative (``ratio`` peak and lobe);
  the common case really takes the vectorised path;
* ``CorrelationBank.correlate_codes`` = ``correlate_many`` of the frames' volts = one frame at a time, exactly
  (replay determinism: a recording reprocessed frame by frame = the live batches); the banded-GEMM
  direct path in float64 = ``scipy.signal.correlate`` to 1e-12 of the peak, a subset bank's too;
* float32 costs nothing measurable: its error at every lag is below 0.1 of the correlation's ADC
  quantisation noise σ_q = Δ / sqrt(12 E) (Δ = one code in volts, E the waveform energy), i.e. adds at most
  1 % to a variance that is itself a small part of the channel noise;
* ``CorrelationStage.process_many`` over a batch publishes what ``detect`` gives each frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from lps.acquisition.frame import RawFrameData
from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
from lps.beacons.cell import CellConfig
from lps.config import REPO_ROOT, load_deployment
from lps.correlation import peaks as peaks_mod
from lps.correlation.bank import CorrelationBank
from lps.correlation.clipping import clip_excess_bound
from lps.correlation.peaks import detect, detect_many
from lps.pipeline import CorrelationStage

FIELDS = ("s", "r", "t", "p_x", "p_y", "psr_db", "snr_db", "sigma_p_x", "sigma_p_y", "cov_p_xy", "noise_dof")
N_RX, N_TICKS = 6, 4


def _fleet(cell_edit=None):
    dep = load_deployment(REPO_ROOT / "deploy" / "fleet.toml")
    table = dict(dep.table("cell"))
    if cell_edit is not None:
        table = cell_edit(table)
    cell = CellConfig.from_dict(table, source=str(dep.path)).validate()
    rx = dep.table("receivers")
    names = sorted(rx)[:N_RX]
    sims = [SimulatedReceiver.from_config(rx[r], cell, receiver_id=r, source=str(dep.path)) for r in names]
    frames = [f for k in range(N_TICKS) for f, _truth in simulate_frames([(s, k) for s in sims])]
    return cell, rx[names[0]].get("frontend"), frames


@pytest.fixture(scope="module")
def fleet():
    return _fleet()


@pytest.fixture(scope="module")
def weak_fleet():
    """B4 at 1/2000 of the others' power: not detected (the cancellation and re-detection path)."""
    def edit(t):
        t = dict(t)
        t["beacons"] = [dict(b, power_w=b["power_w"] / 2000.0) if b["id"] == "B4" else b for b in t["beacons"]]
        return t
    return _fleet(edit)


def _clipped(frame: RawFrameData, channel: int, n: int) -> RawFrameData:
    """``frame`` with ``channel`` clipped at n samples: a higher gain (same volts) that puts the n largest
    excursions past the rails (a noise tail: a finite clipping bound), or, for n > 20, n samples forced to
    the top rail (not a tail: the bound is infinite)."""
    x = frame.samples.astype(np.float64)
    gains = np.array(frame.gains, dtype=float)
    if n <= 20:
        dev = x[channel] - frame.adc_offset
        g = (frame.adc_full_scale - frame.adc_offset - 0.5) / np.sort(np.abs(dev))[-(n + 1)]
        x[channel] = frame.adc_offset + dev * g
        gains[channel] *= g
    else:
        x[channel, 100:100 + n] = frame.adc_full_scale
    x = np.clip(np.rint(x), 0, frame.adc_full_scale).astype(np.int16)
    return RawFrameData(frame.receiver_id, frame.frame_seq, frame.acq_time_ns, x, gains,
                        frame.sample_rate_hz, frame.adc_offset, frame.adc_full_scale, frame.codes_per_volt)


def _empty(frame: RawFrameData) -> RawFrameData:
    rng = np.random.default_rng(5)
    x = np.rint(frame.adc_offset + 3.0 * rng.standard_normal(frame.samples.shape)).astype(np.int16)
    return RawFrameData(frame.receiver_id, frame.frame_seq, frame.acq_time_ns, x, frame.gains,
                        frame.sample_rate_hz, frame.adc_offset, frame.adc_full_scale, frame.codes_per_volt)


def _scales(frames):
    return [np.float32(f.codes_per_volt) * np.asarray(f.gains, dtype=np.float32) for f in frames]


def _correlate(stage, frames):
    return stage.bank.correlate_codes([f.samples for f in frames], [f.adc_offset for f in frames], _scales(frames))


def _assert_same(ref, new):
    for pa, pn in zip(ref, new, strict=True):
        assert (pa.beacon_id, pa.lag_samples, pa.detected, pa.reason, pa.saturated) == \
               (pn.beacon_id, pn.lag_samples, pn.detected, pn.reason, pn.saturated)
        for f in FIELDS:
            a, b = getattr(pa, f), getattr(pn, f)
            assert a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b)), (pa.beacon_id, f, a, b)


@pytest.mark.parametrize("ratio", ["peak", "lobe"])
def test_detect_many_equals_detect_on_fleet_frames(fleet, weak_fleet, ratio, monkeypatch):
    cell, frontend, frames = fleet
    _wcell, _wfe, weak = weak_fleet
    stage = CorrelationStage(cell, frontend=frontend)
    batch = frames + weak[:3] + [_empty(frames[0]), _clipped(frames[1], 1, 3), _clipped(frames[2], 0, 400)]
    sats = [f.saturation() for f in batch]
    clips = [clip_excess_bound(f)[0] if s.any() else None for f, s in zip(batch, sats)]
    assert sats[-1].any() and sats[-2].any() and np.isinf(clips[-1][0]) and np.isfinite(clips[-2][1])
    results = _correlate(stage, batch)
    kw = dict(stage.detect_kwargs, ratio=ratio)
    ids, lags = cell.beacon_ids(), cell.expected_lags()
    ref = [detect(r, ids, lags, saturated=s, clip_excess_v=c, **kw) for r, s, c in zip(results, sats, clips)]
    calls = []
    monkeypatch.setattr(peaks_mod, "detect", lambda *a, **k: calls.append(1) or detect(*a, **k))
    new = detect_many(results, ids, lags, saturated=sats, clip_excess_v=clips, **kw)
    for a, b in zip(ref, new, strict=True):
        _assert_same(a, b)
    # the weak B4 and the empty frame go through detect (not every beacon passes the single-code checks);
    # the fleet frames and the clipped ones (every beacon present: a saturated channel only rejects) do not
    assert any(p.detected for p in new[len(frames)]) and not new[len(frames)][3].detected
    assert not any(p.detected for p in new[-3])
    assert all(p.detected for p in new[-2])                         # 3 clipped samples: within the bound
    assert all(not p.detected and "saturated" in p.reason for p in new[-1])
    common = [all(p.detected for p in ps) for ps in new[:len(frames)]]
    assert sum(common) >= len(frames) - 2
    assert len(calls) == len(frames) - sum(common) + 3 + 1


def test_correlate_codes_is_correlate_many_of_the_volts(fleet):
    cell, frontend, frames = fleet
    bank = CorrelationStage(cell, frontend=frontend).bank
    n = cell.frame_samples
    short = RawFrameData("rx", 0, 0, frames[0].samples[:, :n - 700].copy(), frames[0].gains)
    long = RawFrameData("rx", 0, 0, np.pad(frames[1].samples, ((0, 0), (0, 50)), constant_values=2000),
                        frames[1].gains)
    batch = [short, long] + frames[2:6]
    volts = []
    for f in batch:
        v = f.volts()
        volts.append(np.pad(v, ((0, 0), (0, n - v.shape[1]))) if v.shape[1] < n else v[:, :n])
    a = bank.correlate_codes([f.samples for f in batch], [f.adc_offset for f in batch], _scales(batch))
    b = bank.correlate_many(volts)
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.corr, rb.corr)
    one = bank.correlate_codes([batch[0].samples], [batch[0].adc_offset], _scales(batch[:1]))[0]
    assert np.array_equal(one.corr, a[0].corr)               # a frame's numbers do not depend on its batch


def test_direct_path_float64_matches_scipy_and_subsets(fleet):
    cell, _frontend, frames = fleet
    w = cell.waveforms()
    bank = CorrelationBank(w, cell.frame_samples, expected_lags=cell.expected_lags(), dtype=np.float64)
    assert bank.method == "direct"
    v = [(f.samples.astype(np.float64) - f.adc_offset) / (f.codes_per_volt * f.gains[:, None]) for f in frames[:3]]
    res = bank.correlate_many(v)
    sub = bank.subset([3, 1]).correlate_many(v)
    lags = bank.lags
    for vi, r, rs in zip(v, res, sub):
        for c in range(3):
            for k in range(w.shape[0]):
                full = scipy.signal.correlate(vi[c], w[k], mode="full", method="direct") / bank.energy[k]
                ref = full[lags + w.shape[1] - 1]      # full-mode index of lag τ: τ + Lw − 1 (lags >= −(Lw−1))
                assert np.max(np.abs(r.corr[c, k] - ref)) <= 1e-12 * np.max(np.abs(ref))
        assert np.allclose(rs.corr, r.corr[:, [3, 1]], rtol=0, atol=1e-12 * np.max(np.abs(r.corr)))


def test_float32_error_is_far_below_the_adc_quantisation(fleet):
    cell, frontend, frames = fleet
    b32 = CorrelationStage(cell, frontend=frontend).bank
    b64 = CorrelationBank(cell.waveforms(), cell.frame_samples, expected_lags=cell.expected_lags(), dtype=np.float64)
    r32 = b32.correlate_codes([f.samples for f in frames], [f.adc_offset for f in frames], _scales(frames))
    r64 = b64.correlate_many([(f.samples.astype(np.float64) - f.adc_offset) / (f.codes_per_volt * f.gains[:, None])
                              for f in frames])
    worst = 0.0
    for f, a, b in zip(frames, r32, r64):
        step_v = 1.0 / (f.codes_per_volt * f.gains)                         # one ADC code, volts at the input
        sigma_q = step_v[:, None] / np.sqrt(12.0 * b64.energy)[None, :]      # (3, K) quantisation σ of a corr value
        worst = max(worst, float(np.max(np.max(np.abs(a.corr - b.corr), axis=2) / sigma_q)))
    assert worst < 0.1, worst


def test_stage_batch_publishes_the_reference_peaks(fleet):
    cell, frontend, frames = fleet
    stage = CorrelationStage(cell, frontend=frontend)
    msgs = [f.to_proto() for f in frames]
    out = stage.process_many(msgs)
    ids, lags = cell.beacon_ids(), cell.expected_lags()
    for msg, f, (pk, result, peaks) in zip(msgs, frames, out, strict=True):
        assert pk.frame.receiver_id == msg.frame.receiver_id and pk.frame.frame_seq == msg.frame.frame_seq
        assert np.array_equal(stage.bank.correlate(f.volts()).corr, result.corr)     # frame by frame: the same
        sat = f.saturation()
        ref = detect(result, ids, lags, saturated=sat, clip_excess_v=clip_excess_bound(f)[0] if sat.any() else None,
                     **stage.detect_kwargs)
        _assert_same(ref, peaks)
        for p, m in zip(peaks, pk.peaks, strict=True):
            assert m.beacon_id == p.beacon_id and m.detected == p.detected
            assert m.p_x == p.p_x and (m.sigma_p_x == p.sigma_p_x or math.isinf(p.sigma_p_x))


def test_stage_bench_reports_both_stages():
    from lps.correlation.stage_bench import stage_costs

    r = stage_costs(n_ticks=2, n_receivers=3, batch=2, warmup=1)
    assert r["stage_bench_frames"] == 6 and r["correlation_method"] == "direct" and r["lags_searched"] == 71
    assert r["correlation_ms"] > 0 and r["image_points_ms"] > 0
    assert set(r["correlation_parts_ms"]) == {"decode", "correlate", "detect", "encode"}


def test_direct_bank_pins_blas_to_one_thread():
    """A multi-threaded GEMM may sum differently with the thread count: a direct bank pins the loaded BLAS
    to one thread, so lps simulate --jobs 1 (in-process) and its one-thread workers give the same numbers."""
    import lps.correlation.bank as bank_mod

    bank_mod._blas_pinned = False
    assert bank_mod.pin_blas_one_thread() is True and bank_mod._blas_pinned


def test_noise_dof_terms_counts_pairs_as_the_float_products_did(fleet):
    """``noise_dof_terms``' pair counts (booleans counted, ±v once) are the float sums of 0/1 products of every
    lag -D..D to the bit: boolean masks of one frame and of a batch, and a float mask (the float path)."""
    cell, frontend, frames = fleet
    stage = CorrelationStage(cell, frontend=frontend)
    results = _correlate(stage, frames[:3])
    r0, ct = results[0], results[0].crosstalk()
    assert ct is not None
    rng = np.random.default_rng(3)
    n_lags = r0.s.shape[-1]
    for shape in ((len(cell.beacons), n_lags), (3, len(cell.beacons), n_lags)):
        mask = rng.random(shape) < 0.7
        n, S = peaks_mod.noise_dof_terms(r0, mask, ct)
        m = mask.astype(np.float64)
        D = min(2 * int(r0.samples_per_chip), m.shape[-1] - 1)
        rho = next(iter(ct.__dict__["_noise_rho"].values()))
        L = m.shape[-1]
        c = np.stack([np.sum(m[..., :L - abs(v)] * m[..., abs(v):], axis=-1) for v in range(-D, D + 1)], axis=-1)
        np.testing.assert_array_equal(n, m.sum(axis=-1))
        np.testing.assert_array_equal(S, np.sum(c * rho * rho, axis=-1))
        n_f, S_f = peaks_mod.noise_dof_terms(r0, m, ct)
        np.testing.assert_array_equal(n_f, n)
        np.testing.assert_array_equal(S_f, S)
