"""Correlation bank and peak detection on synthetic signals built from ±1 codes (§4.1, Eqs. 4.3–4.4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from lps.codes import ls_codes
from lps.correlation import CorrelationBank, detect, factor_waveforms
from lps.correlation.peaks import BeaconPeakData
from lps.errors import ConfigError, DecodeError

M = 4                         # samples per carrier period (small, for speed)
PULSE = np.array([1.0, 1.0, -1.0, -1.0])


def _codes(k=3, n_bits=7, seed=0):
    """k distinct ±1 m-sequence phases / random codes of length 2^n − 1."""
    seq = scipy.signal.max_len_seq(n_bits)[0].astype(float) * 2 - 1
    rng = np.random.default_rng(seed)
    rows = [seq] + [rng.choice([-1.0, 1.0], size=seq.size) for _ in range(k - 1)]
    return np.array(rows)


def _ls(k=3):
    """LS-71 codes: zero auto/cross-correlation sidelobes within ±7 chips (the IFW)."""
    return ls_codes(71)[:k].astype(float)


def _bpsk(codes):
    return (codes[:, :, None] * PULSE).reshape(codes.shape[0], -1)


def _frame(w, lags, amp, px, py, n, noise=0.0, rng=None, quadrant_noise=True):
    """Three channels [v_sum, v_LR, v_BT] of beacons with amplitude amp and ratios (px, py)."""
    v = np.zeros((3, n))
    for k, lag in enumerate(lags):
        seg = slice(lag, lag + w.shape[1])
        v[0, seg] += amp[k] * w[k]
        v[1, seg] += amp[k] * px[k] * w[k]
        v[2, seg] += amp[k] * py[k] * w[k]
    if noise:
        q = noise * rng.standard_normal((4, n))       # iid quadrant noise, combined as the front end does
        v += np.stack([q.sum(0), q[1] + q[2] - q[0] - q[3], q[2] + q[3] - q[0] - q[1]])
    return v


def _reference(v, w, lags):
    """scipy.signal.correlate, full mode, at the requested lags, normalised by the waveform energy."""
    Lw = w.shape[1]
    out = np.empty((3, w.shape[0], lags.size))
    for c in range(3):
        for k in range(w.shape[0]):
            full = scipy.signal.correlate(v[c], w[k], mode="full", method="direct")
            out[c, k] = full[lags + Lw - 1] / np.dot(w[k], w[k])
    return out


@pytest.mark.parametrize("method", ["direct", "fft"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("pulse", ["square", "sine"])
def test_bank_matches_scipy_correlate_windowed(method, dtype, pulse):
    rng = np.random.default_rng(1)
    codes = _codes()
    if pulse == "square":
        w = _bpsk(codes)
    else:   # a sine carrier period: no constant runs, the multiply-add pulse filter
        w = (codes[:, :, None] * np.sin(2 * np.pi * (np.arange(M) + 0.5) / M)).reshape(codes.shape[0], -1)
    n = w.shape[1] + 40
    v = rng.standard_normal((3, n))
    bank = CorrelationBank(w, n, expected_lags=[0, 4, 8], search_halfwidth=12, dtype=dtype, method=method)
    res = bank.correlate(v)
    assert res.lags.tolist() == list(range(-12, 21))           # negative lags: waveform runs off the start
    ref = _reference(v, w, res.lags)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    assert np.max(np.abs(res.corr - ref)) <= tol * np.max(np.abs(ref))
    assert res.corr.dtype == dtype and res.method == method
    assert res.s.shape == res.r.shape == res.t.shape == (3, res.lags.size)


def test_bank_full_range_matches_scipy_and_picks_fft():
    rng = np.random.default_rng(2)
    w = _bpsk(_codes(k=2))
    n = w.shape[1] + 17
    v = rng.standard_normal((3, n))
    bank = CorrelationBank(w, n)
    assert bank.method == "fft"                              # the cost rule: thousands of lags
    res = bank.correlate(v)
    assert res.lags[0] == -(w.shape[1] - 1) and res.lags[-1] == n - 1
    ref = _reference(v, w, res.lags)
    assert np.max(np.abs(res.corr - ref)) <= 1e-5 * np.max(np.abs(ref))
    direct = bank.correlate(v, method="direct")
    assert np.max(np.abs(direct.corr - ref)) <= 1e-5 * np.max(np.abs(ref))
    # coverage: the fraction of the waveform energy inside the frame
    assert res.coverage[0, res.lags.tolist().index(0)] == pytest.approx(1.0)
    assert res.coverage[0, 0] == pytest.approx(w[0, -1] ** 2 / np.dot(w[0], w[0]))


def test_cost_rule_picks_direct_for_a_small_window():
    w = _bpsk(_codes())
    bank = CorrelationBank(w, w.shape[1] + 40, expected_lags=[0, 4, 8])
    assert bank.method == "direct"
    assert bank.cost["direct"] < bank.cost["fft"]


def test_factorisation_finds_the_chip_length():
    w = _bpsk(_codes())
    assert set(factor_waveforms(w)) >= {1, 2, 4}
    assert 8 not in factor_waveforms(w)
    assert CorrelationBank(w, w.shape[1]).samples_per_chip == M
    raw = _codes()                                             # a bare ±1 code: one sample per chip
    assert CorrelationBank(raw, raw.shape[1]).samples_per_chip == 1
    assert CorrelationBank(w, w.shape[1] + 10, expected_lags=[0, 0, 0]).search_halfwidth == 2 * M


def test_noise_free_peaks_give_exact_ratios():
    w = _bpsk(_ls())
    lags = [3, 7, 11]
    amp, px, py = [1.0, 0.4, 0.2], [0.3, -0.5, 0.9], [-0.2, 0.6, 0.0]
    n = w.shape[1] + 30
    v = _frame(w, lags, amp, px, py, n)
    bank = CorrelationBank(w, n, expected_lags=lags, search_halfwidth=2 * M)
    peaks = detect(bank.correlate(v), ["A", "B", "C"])
    for k, p in enumerate(peaks):
        assert p.lag_samples == lags[k]
        # LS codes, lags inside the IFW: no MAI, exact to float32 rounding
        assert p.detected and p.reason == ""
        assert p.s == pytest.approx(amp[k], rel=1e-5)
        assert p.p_x == pytest.approx(px[k], abs=1e-5) and p.p_y == pytest.approx(py[k], abs=1e-5)
        assert math.isfinite(p.psr_db) and math.isfinite(p.snr_db) and p.snr_db > 60
    # random codes have cross-correlation sidelobes: the single-code reading carries MAI, and the weak
    # beacon C hides under A's and B's sidelobes (psr below threshold)
    wr = _bpsk(_codes())
    nr = wr.shape[1] + 30
    vr = _frame(wr, lags, amp, px, py, nr)
    res = CorrelationBank(wr, nr, expected_lags=lags, search_halfwidth=2 * M).correlate(vr)
    pr = detect(res, ["A", "B", "C"], mai="none")
    assert max(abs(p.p_x - x) for p, x in zip(pr, px)) > 1e-3
    assert not pr[2].detected and "psr" in pr[2].reason
    # joint: A's and B's parts removed, C is detected on the cleaned correlations and every ratio is exact
    pj = detect(res, ["A", "B", "C"])
    assert all(p.detected for p in pj)
    assert max(abs(p.p_x - x) for p, x in zip(pj, px)) < 1e-5
    assert max(abs(p.p_y - y) for p, y in zip(pj, py)) < 1e-5


def _mc(n_frames, noise, amp, px, py, seed=3):
    # LS codes: the lags outside the main lobes hold noise only, so the noise floor is unbiased
    w = _bpsk(_ls(2))
    lags = [0, 2 * M]
    n = w.shape[1] + 4 * M
    bank = CorrelationBank(w, n, expected_lags=lags, search_halfwidth=4 * M)
    rng = np.random.default_rng(seed)
    P, S = [], []
    for _ in range(n_frames):
        v = _frame(w, lags, amp, px, py, n, noise, rng)
        pk = detect(bank.correlate(v), ["A", "B"])
        assert all(p.detected for p in pk)
        P.append([[p.p_x, p.p_y] for p in pk])
        S.append([[p.sigma_p_x, p.sigma_p_y, p.cov_p_xy] for p in pk])
    return w, np.array(P), np.array(S)


def test_predicted_ratio_sigma_matches_monte_carlo_and_references_formula():
    amp, px, py = np.array([1.0, 0.5]), np.array([0.4, -0.6]), np.array([-0.3, 0.5])
    sigma_q = 0.1
    w, P, S = _mc(300, sigma_q, amp, px, py)
    emp = P.std(axis=0)                                       # (2 beacons, 2 ratios)
    pred = np.sqrt(np.mean(S[:, :, :2] ** 2, axis=0))
    assert np.all(np.abs(pred / emp - 1) < 0.2), (pred, emp)
    # REFERENCES §4: var(p_x) = 4σ_A²(1 + p_x²)/S², with σ_A² = σ_q²/E the matched-filter amplitude variance
    E = np.sum(w[0] ** 2)
    theory_x = np.sqrt(4 * sigma_q**2 / E * (1 + px**2)) / amp
    theory_cov = 4 * sigma_q**2 / E * px * py / amp**2
    assert np.all(np.abs(pred[:, 0] / theory_x - 1) < 0.1)
    assert np.all(np.abs(S[:, :, 2].mean(axis=0) / theory_cov - 1) < 0.25)


def test_beacon_buried_in_noise_is_not_detected():
    w = _bpsk(_codes())
    lags = [0, 8, 16]
    n = w.shape[1] + 30
    rng = np.random.default_rng(4)
    v = _frame(w, lags, [1.0, 1e-4, 0.8], [0.1, 0.9, -0.2], [0.2, -0.9, 0.1], n, noise=0.2, rng=rng)
    peaks = detect(CorrelationBank(w, n, expected_lags=lags).correlate(v), ["A", "B", "C"])
    a, b, c = peaks
    assert a.detected and c.detected
    assert not b.detected and "snr" in b.reason and "threshold" in b.reason
    assert b.p_x == 0.0 and b.p_y == 0.0 and math.isinf(b.sigma_p_x) and math.isinf(b.sigma_p_y)
    assert b.snr_db < 12.0


def test_peak_outside_the_expected_window_and_negative_peak():
    w = _bpsk(_codes())
    n = w.shape[1] + 60
    v = _frame(w, [40, 0, 8], [1.0, -1.0, 0.5], [0.1, 0.1, 0.1], [0.0, 0.0, 0.0], n)
    bank = CorrelationBank(w, n, lag_range=(-10, 50), expected_lags=[0, 0, 8], search_halfwidth=8)
    a, b, c = detect(bank.correlate(v), ["A", "B", "C"])
    assert not a.detected and "peak at lag 40, expected 0 ± 8" in a.reason
    assert not b.detected and "not positive" in b.reason
    assert c.detected


def test_saturated_channel_is_reported():
    w = _bpsk(_codes())
    n = w.shape[1] + 30
    v = _frame(w, [0, 8, 16], [1.0, 1.0, 1.0], [0.1] * 3, [0.1] * 3, n)
    res = CorrelationBank(w, n, expected_lags=[0, 8, 16]).correlate(v)
    peaks = detect(res, ["A", "B", "C"], saturated=[True, False, True])
    assert all(p.saturated and not p.detected for p in peaks)
    assert "channels v_sum, v_BT saturated" in peaks[0].reason
    kept = detect(res, ["A", "B", "C"], saturated=[True, False, False], reject_saturated=False)
    assert all(p.saturated and p.detected for p in kept)


def test_peak_proto_round_trip():
    p = BeaconPeakData("B1", 30, 1.5, 0.3, -0.2, 0.2, -0.1333, 40.0, 45.0, False, True, "", 1e-3, 2e-3, 1e-7)
    msg = p.to_proto()
    assert msg.beacon_id == "B1" and msg.lag_samples == 30 and msg.detected
    assert BeaconPeakData.from_proto(type(msg).FromString(msg.SerializeToString())) == p
    assert p.cov_p[0, 1] == pytest.approx(1e-7)


def test_traces_proto():
    w = _bpsk(_codes())
    n = w.shape[1] + 30
    res = CorrelationBank(w, n, expected_lags=[0, 8, 16]).correlate(np.ones((3, n)))
    msg = res.to_traces_proto(["A", "B", "C"])
    assert msg.first_lag == res.lags[0] and msg.n_lags == res.lags.size
    s = np.frombuffer(msg.s, dtype="<f4").reshape(3, -1)
    assert np.allclose(s, res.s)


def test_bad_input_raises():
    w = _bpsk(_codes())
    n = w.shape[1] + 30
    bank = CorrelationBank(w, n, expected_lags=[0, 8, 16])
    with pytest.raises(DecodeError, match="shape"):
        bank.correlate(np.zeros((3, n - 1)))
    bad = np.zeros((3, n))
    bad[1, 5] = np.nan
    with pytest.raises(DecodeError, match="non-finite"):
        bank.correlate(bad)
    with pytest.raises(ConfigError, match="search_halfwidth"):
        CorrelationBank(w, n, expected_lags=[0, 8, 16], search_halfwidth=M - 1)
    with pytest.raises(ConfigError, match="expected_lags"):
        CorrelationBank(w, n, expected_lags=[0, 8])
    with pytest.raises(ConfigError, match="waveforms"):
        CorrelationBank(np.zeros((2, 10)), 20)
    with pytest.raises(ConfigError, match="method"):
        CorrelationBank(w, n, method="magic")
    with pytest.raises(ConfigError, match="beacon_ids"):
        detect(bank.correlate(np.zeros((3, n))), ["A"])


def test_result_unpacks_as_s_r_t():
    w = _bpsk(_ls())
    n = w.shape[1] + 30
    res = CorrelationBank(w, n, expected_lags=[0, 8, 16]).correlate(np.ones((3, n)))
    s, r, t = res
    assert s is res.s or np.shares_memory(s, res.corr)
    assert r.shape == t.shape == (3, res.lags.size)


def test_full_range_detection_without_expected_lags():
    w = _bpsk(_ls(2))
    n = w.shape[1] + 40
    rng = np.random.default_rng(5)
    v = _frame(w, [13, 21], [1.0, 0.0], [0.2, 0.0], [0.1, 0.0], n, noise=0.05, rng=rng)
    bank = CorrelationBank(w, n)                      # no sync: every lag of the full correlation
    a, b = detect(bank.correlate(v), ["A", "B"])
    assert a.lag_samples == 13 and a.detected
    assert a.p_x == pytest.approx(0.2, abs=5 * a.sigma_p_x) and a.p_y == pytest.approx(0.1, abs=5 * a.sigma_p_y)
    assert 0 < a.sigma_p_x < 0.05
    assert not b.detected                             # B is dark: only A's cross-correlation in its row


def test_threshold_aliases_of_the_service_config():
    w = _bpsk(_ls())
    n = w.shape[1] + 30
    v = _frame(w, [0, 8, 16], [1.0, 1.0, 1.0], [0.1] * 3, [0.1] * 3, n, noise=0.05, rng=np.random.default_rng(6))
    res = CorrelationBank(w, n, expected_lags=[0, 8, 16]).correlate(v)
    assert all(p.detected for p in detect(res, ["A", "B", "C"], min_snr_db=12.0, min_psr_db=3.0))
    strict = detect(res, ["A", "B", "C"], min_snr_db=200.0)
    assert not any(p.detected for p in strict) and "below 200 dB threshold" in strict[0].reason


def test_lobe_ratio_is_exact_without_noise_and_removes_the_peak_choice_bias():
    """ratio="lobe" (least squares over the main lobe): the noise-free ratios of every beacon as "peak" gives
    them; with a peak straddling two lags and noise on v_sum only (common mode), "peak" reads the ratio where
    the noise inflated s, so |p| comes out low; the lobe fit is nearly unbiased."""
    w = _bpsk(_ls())
    lags = [3, 7, 11]
    amp, px, py = [1.0, 0.4, 0.2], [0.3, -0.5, 0.9], [-0.2, 0.6, 0.0]
    n = w.shape[1] + 30
    bank = CorrelationBank(w, n, expected_lags=lags, search_halfwidth=2 * M)
    res = bank.correlate(_frame(w, lags, amp, px, py, n))
    for a, b in zip(detect(res, "ABC"), detect(res, "ABC", ratio="lobe")):
        assert b.p_x == pytest.approx(a.p_x, abs=1e-5) and b.p_y == pytest.approx(a.p_y, abs=1e-5)
    # one beacon half a sample late: equal weights on two adjacent lags
    w1 = _bpsk(_ls(1))
    n1 = w1.shape[1] + 4 * M
    b1 = CorrelationBank(w1, n1, expected_lags=[M], search_halfwidth=2 * M)
    clean = 0.5 * (_frame(w1, [M], [1.0], [0.5], [0.5], n1) + _frame(w1, [M + 1], [1.0], [0.5], [0.5], n1))
    rng = np.random.default_rng(7)
    est = {"peak": [], "lobe": []}
    for _ in range(300):
        v = clean.copy()
        v[0] += 0.25 * rng.standard_normal(n1)               # noise on v_sum only
        r = b1.correlate(v)
        for mode in est:
            (p,) = detect(r, ["A"], ratio=mode)
            assert p.detected
            est[mode].append(p.p_x)
    bias = {m: float(np.mean(v)) - 0.5 for m, v in est.items()}
    assert bias["peak"] < -2e-3 and abs(bias["lobe"]) < 0.3 * abs(bias["peak"]), bias
    for bad, key in (({"ratio": "mean"}, "correlation.ratio"), ({"ratio": "lobe", "lobe_halfwidth": M},
                                                                 "correlation.lobe_halfwidth")):
        with pytest.raises(ConfigError) as exc:
            detect(res, "ABC", **bad)
        assert exc.value.key == key
