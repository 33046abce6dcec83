"""Weak beacons and interferers in the joint MAI model (lps.correlation.peaks, issue 17).

On a site a receiver's bank holds beacons of the next rooms seen through a door: lit, weak, often hidden under
the strong beacons' Kasami sidelobes. They are

* detected on the correlations with the detected beacons' parts removed (successive cancellation), with the
  same SNR / PSR thresholds, so a beacon that hid under the sidelobes becomes a ratio of its own;
* else, when their amplitude at the expected lag exceeds its own standard deviation (a_k^2 > var(a_k): the
  others' error is smaller with them in the model than without), modelled as interferers: their MAI no
  longer biases the detected beacons;
* an absent bank beacon (no light) is detected on the cleaned correlations no more often than the threshold's
  false-alarm rate.
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from lps.acquisition.frontend import bandpass_sos
from lps.beacons.emission import bpsk_waveform
from lps.codes import code_family
from lps.correlation import CorrelationBank, detect
from lps.correlation.peaks import (
    MIN_COVERAGE,
    _cancel_and_redetect,
    _joint_amplitudes,
    _outside_main_lobe,
    _peak_index,
)

SOS = bandpass_sos()


def _kasami(k):
    return np.stack([bpsk_waveform(c, 10, 1, "square") for c in code_family("kasami", 1023, k)])


def _received(w, lags, amp, n, noise=0.0, rng=None):
    K, _ = w.shape
    x = scipy.signal.sosfilt(SOS, np.concatenate([w, np.zeros((K, n))], axis=1), axis=-1)
    v = np.zeros((3, n))
    for k, lag in enumerate(lags):
        v[:, lag:] += amp[:, k:k + 1] * x[k, :n - lag]
    if noise:
        q = scipy.signal.sosfilt(SOS, noise * rng.standard_normal((4, n)), axis=-1)
        v += np.stack([q.sum(0), q[1] + q[2] - q[0] - q[3], q[2] + q[3] - q[0] - q[1]])
    return v


def _amps(a, rng):
    a = np.asarray(a, dtype=float)
    return np.stack([a, a * rng.uniform(-0.8, 0.8, a.size), a * rng.uniform(-0.8, 0.8, a.size)])


def _ratio_error(peaks, amp, rows):
    truth = (amp[1:] / amp[0]).T
    return max(max(abs(peaks[k].p_x - truth[k, 0]), abs(peaks[k].p_y - truth[k, 1])) for k in rows)


def test_weak_beacons_under_the_sidelobes_are_detected_and_every_ratio_is_exact():
    rng = np.random.default_rng(7)
    w = _kasami(7)
    lags = np.arange(7) * 5
    n = w.shape[1] + 60
    amp = _amps([1.0, 0.9, 1.1, 1.0, 0.03, 0.04, 0.05], rng)       # four in the room, three through a door
    res = CorrelationBank(w, n, expected_lags=lags, dtype=np.float64, template_sos=SOS).correlate(
        _received(w, lags, amp, n))
    ids = [f"B{i}" for i in range(7)]
    single = detect(res, ids, mai="none")
    assert not all(p.detected for p in single[4:])                  # hidden under the strong ones' sidelobes
    joint = detect(res, ids)
    assert all(p.detected for p in joint)
    assert _ratio_error(joint, amp, range(7)) < 1e-9


def test_undetected_interferer_in_the_bank_is_modelled():
    """A weak beacon the cancellation does not detect (here: no detection on the cleaned correlations at all,
    an infinite threshold) is put in the model at its expected lag when its amplitude exceeds its own σ: the
    strong beacons' ratios are then exact on a noise-free frame; the model of the detected ones alone leaves
    its MAI in them."""
    rng = np.random.default_rng(3)
    w = _kasami(5)
    lags = np.arange(5) * 5
    n = w.shape[1] + 60
    amp = _amps([1.0, 1.0, 0.8, 1.2, 0.3], rng)
    res = CorrelationBank(w, n, expected_lags=lags, dtype=np.float64, template_sos=SOS).correlate(
        _received(w, lags, amp, n))
    ct = res.crosstalk()
    idx = _peak_index(res)
    present = np.array([True, True, True, True, False])
    noise_lags = _outside_main_lobe(res, idx) & (res.coverage >= MIN_COVERAGE)
    truth = (amp[1:] / amp[0]).T

    def error(j):
        c = j.clean
        return max(abs(c[1, k, idx[k]] / c[0, k, idx[k]] - truth[k, 0]) for k in range(4))

    alone = _joint_amplitudes(res, ct, idx, present, noise_lags)
    joint, pres, _idx, _nl, found, interferers = _cancel_and_redetect(res, ct, idx, present, lags, 20, np.inf, 3.0)
    assert not found and not pres[4] and interferers.tolist() == [False] * 4 + [True]
    assert error(alone) > 1e-3
    assert error(joint) < 1e-9


def test_absent_bank_beacon_false_alarms_stay_at_the_threshold_rate():
    """An unlit beacon of the bank, 200 noisy frames: detected on the cleaned correlations at most a few
    times (12 dB over ~70 correlated noise lags: ~1e-3 per frame, lps.correlation.peaks.SNR_THRESHOLD_DB)."""
    rng = np.random.default_rng(9)
    w = _kasami(5)
    lags = np.arange(5) * 5
    n = w.shape[1] + 60
    amp = _amps([1.0, 1.0, 0.8, 1.2, 0.0], rng)
    bank = CorrelationBank(w, n, expected_lags=lags, template_sos=SOS)
    ids = [f"B{i}" for i in range(5)]
    false = 0
    for _ in range(200):
        peaks = detect(bank.correlate(_received(w, lags, amp, n, noise=0.05, rng=rng)), ids)
        assert all(p.detected for p in peaks[:4])
        false += peaks[4].detected
    assert false <= 3
