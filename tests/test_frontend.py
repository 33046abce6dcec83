"""Receiver front end: channel combination, band-pass, ADC, AGC (thesis §3.1.2)."""

from __future__ import annotations

import numpy as np
import pytest

from lps.acquisition.frontend import FrontEnd, FrontEndOptions, bandpass_sos, combine_quadrants
from lps.errors import ConfigError

FS = 250e3


def tone(freq_hz, n, amp=1.0, phase=0.0):
    return amp * np.sin(2 * np.pi * freq_hz * np.arange(n) / FS + phase)


def test_combine_quadrants_matches_eqs_4_1_4_2():
    q = np.random.default_rng(0).normal(size=(4, 7))
    v = combine_quadrants(q)
    np.testing.assert_allclose(v[0], q.sum(axis=0))
    np.testing.assert_allclose(v[1], q[1] + q[2] - q[0] - q[3])
    np.testing.assert_allclose(v[2], q[2] + q[3] - q[0] - q[1])
    with pytest.raises(ConfigError):
        combine_quadrants(np.zeros((3, 5)))


def test_bandpass_removes_dc_and_attenuates_flicker_by_more_than_40_db():
    fe = FrontEnd(fixed_gains=(1.0, 1.0, 1.0))
    n = 50_000                          # 0.2 s: 20 periods of 100 Hz
    for f in (100.0, 200.0):
        x = np.tile(tone(f, n), (3, 1))
        y = fe.filter(x)[:, n // 2:]    # after the transient
        att_db = 20 * np.log10(np.sqrt(2) * y.std(axis=1).max())
        assert att_db < -40.0, (f, att_db)
    # DC: the filter starts in its steady state, so a DC level gives nothing from the first sample
    y = fe.filter(np.full((3, 2000), 3.0))
    assert np.abs(y).max() < 1e-9
    # the 25 kHz carrier passes (within 0.1 dB)
    y = fe.filter(np.tile(tone(25e3, 20_000), (3, 1)))[:, 5000:]
    assert abs(20 * np.log10(np.sqrt(2) * y.std(axis=1).mean())) < 0.1


def test_dc_and_flicker_do_not_reach_the_adc():
    fe = FrontEnd(fixed_gains=(50.0, 50.0, 50.0))
    n, pre = 11_560, 500
    amb = 0.3 + 0.03 * tone(100.0, n + pre) + 0.01 * tone(200.0, n + pre)   # volts on every quadrant
    acq = fe.acquire(np.tile(amb, (4, 1)), n_preroll=pre)
    dev = np.abs(acq.samples.astype(int) - 2000)
    assert dev[1:].max() == 0                # equal on all quadrants: cancels in v_LR, v_BT
    # v_sum: 4 × (30 mV at 100 Hz + 10 mV at 200 Hz) at gain 50 would swing 8000 codes; the band-pass
    # (-52 dB, -40 dB) leaves a few tens
    assert dev[0].max() <= 40


def test_filter_is_identical_on_every_channel_so_ratios_survive():
    rng = np.random.default_rng(1)
    s = rng.choice([-1.0, 1.0], size=8000)
    q = np.outer([0.2, 0.3, 0.1, 0.4], s)
    fe = FrontEnd(fixed_gains=(1.0, 1.0, 1.0))
    y = fe.filter(combine_quadrants(q))
    np.testing.assert_allclose(y[1], (0.3 + 0.1 - 0.2 - 0.4) * y[0] / 1.0, atol=1e-12)
    np.testing.assert_allclose(y[2], (0.1 + 0.4 - 0.2 - 0.3) * y[0], atol=1e-12)


def test_adc_law_and_volts_round_trip():
    fe = FrontEnd(fixed_gains=(2.0, 5.0, 10.0), bandpass=False)
    q = np.zeros((4, 4))
    q[0] = [0.0, 0.1, -0.1, 0.0123]
    acq = fe.acquire(q)
    v = combine_quadrants(q)
    expect = np.clip(np.rint(2000 + np.array([2.0, 5.0, 10.0])[:, None] * 1000 * v), 0, 4000)
    np.testing.assert_array_equal(acq.samples, expect.astype(np.int16))
    assert acq.samples.dtype == np.int16
    raw = acq.to_raw_frame("rx", 3, 123)
    np.testing.assert_allclose(raw.volts(), v, atol=0.5 / (1000 * 2.0))
    assert raw.gains.tolist() == [2.0, 5.0, 10.0] and raw.frame_seq == 3


def test_saturation_when_gain_is_forced_high():
    q = np.tile(tone(25e3, 5000, 0.02), (4, 1))
    q[0] *= 1.5
    acq = FrontEnd(fixed_gains=(256.0, 256.0, 256.0)).acquire(q)
    assert acq.saturated.all()
    assert acq.samples.min() >= 0 and acq.samples.max() <= 4000
    assert acq.samples.max() == 4000 and acq.samples.min() == 0
    acq = FrontEnd(fixed_gains=(1.0, 1.0, 1.0)).acquire(q)
    assert not acq.saturated.any()


def test_agc_rules_of_fig_3_8():
    fe = FrontEnd(initial_steps=(100, 100, 100))
    assert fe.gains.tolist() == [101.0, 101.0, 101.0]          # gain = 1 + step
    fe.agc_update(np.array([2500, 3200, 3700]), np.array([False, False, False]))
    assert fe.steps.tolist() == [120, 110, 101]
    fe.steps = np.array([100, 100, 100])
    fe.agc_update(np.array([4000, 3999, 3500]), np.array([True, False, False]))
    # saturated: gain 101 -> floor(0.85 * 101) = 85.85 -> step 84 (gain 85)
    assert fe.steps.tolist() == [84, 101, 101]
    fe.steps = np.array([0, 255, 1])
    fe.agc_update(np.array([4000, 100, 4000]), np.array([True, False, True]))
    assert fe.steps.tolist() == [0, 255, 0]                     # clamped


def test_gain_used_is_the_one_set_before_the_frame():
    fe = FrontEnd()
    q = np.tile(tone(25e3, 3000, 0.001), (4, 1))
    before = fe.gains.copy()
    acq = fe.acquire(q)
    np.testing.assert_array_equal(acq.gains, before)
    assert np.all(fe.gains > before)                          # small signal: AGC raised every channel


def test_agc_converges_into_the_top_band_within_a_few_frames():
    n = 11_560
    rng = np.random.default_rng(2)
    chips = np.repeat(rng.choice([-1.0, 1.0], size=n // 10 + 1), 10)[:n] * np.where(np.arange(n) % 10 < 5, 1, -1)
    # quadrant amplitudes of a beacon off-centre: v_sum 40 mV, v_LR and v_BT 12 mV (gains ~45 and ~150)
    q = np.outer([0.004, 0.010, 0.016, 0.010], chips)
    fe = FrontEnd()
    mv, sat = [], []
    for _ in range(40):
        acq = fe.acquire(q + 1e-4 * rng.standard_normal(q.shape))
        mv.append(acq.max_value)
        sat.append(acq.saturated)
    mv, sat = np.array(mv), np.array(sat)
    in_band = (mv >= 3500) & (mv < 4000)
    first = [int(np.argmax(in_band[:, c])) for c in range(3)]
    assert all(in_band[f, c] for c, f in enumerate(first)), first
    assert max(first) <= 10, first          # +20 steps a frame from the lowest gain
    settled = mv[max(first):]
    assert settled.min() >= 3000                     # never falls back below the middle range
    assert sat[max(first):].mean() < 0.35            # the thesis' +1 creep clips now and then


def test_options_from_dict_rejects_unknown_keys():
    with pytest.raises(ConfigError) as e:
        FrontEndOptions.from_dict({"gain_mx": 3}, prefix="receivers.rx0.frontend")
    assert e.value.key == "receivers.rx0.frontend.gain_mx"
    opts = FrontEndOptions.from_dict({"fixed_gains": [1, 2, 3]})
    assert opts.fixed_gains == (1, 2, 3)
    with pytest.raises(ConfigError):
        FrontEndOptions.from_dict({"fixed_gains": [1, -2, 3]})
    with pytest.raises(ConfigError):
        bandpass_sos(80e3, 75e3)
