"""The simulator's compiled kernels (lps.acquisition._sim_kernels) against scipy and the front end's numpy methods,
and the fleet's frames through them against the scipy/numpy backend (LPS_SIM_BACKEND=numpy): the same frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from lps.acquisition import _sim_kernels as K
from lps.acquisition import sim_source
from lps.acquisition.frontend import FrontEnd
from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
from lps.beacons import default_cell
from lps.world.channel import Ambient
from lps.world.trajectory import CircleTrajectory, StaticPose


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_bandpass_rows_is_scipys_sosfilt_from_the_first_sample_steady_state(dtype):
    """Row by row the same numbers as sosfilt (same recursion, same precision), blocks and odd lengths included."""
    fe = FrontEnd()
    rng = np.random.default_rng(1)
    for rows, n in ((1, 7), (3, 12060), (7, 130)):
        X = rng.standard_normal((rows, n)).astype(dtype)
        X[:, 0] += 3.0                                     # a DC start: the steady state matters
        scale = rng.uniform(1e-3, 1e-2, rows).astype(dtype)
        sos, zi = fe._sos.astype(dtype), fe._zi.astype(dtype)
        xs = X * scale[:, None]
        want, _ = signal.sosfilt(sos, xs, axis=-1, zi=zi[:, None, :] * xs[None, :, 0:1])
        got = X.copy()
        K.bandpass_rows(got, scale, sos, zi)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("m", [0, 1, 3])
def test_adc_kernels_are_digitise_max_value_and_clipped_counts(m):
    """Codes, extremes and clipped counts as FrontEnd.digitise / max_value / clipped_counts give them, clipping
    on both rails included."""
    fe = FrontEnd()
    rng = np.random.default_rng(2)
    n, pre = 11560, 500
    a = rng.normal(0.0, 1e-3, (3, 4))
    ef = rng.standard_normal((4, n))
    noise = (rng.standard_normal((m, pre + n)) * 2e-3).astype(np.float32)
    gains = np.array([150.0, 900.0, 40.0])                 # channel 1 clips at both rails
    v = a @ ef
    v[:m] += noise[:, pre:]
    codes_ref, sat = fe.digitise(v, gains)
    for kernel, args in ((K.adc_frame4, (a, ef)), (K.adc_frame, (a @ ef,))):
        codes = np.empty((3, n), np.int16)
        cmax, cmin, clipped = (np.empty(3, np.int64) for _ in range(3))
        kernel(*args, noise, pre, gains * fe.options.codes_per_volt, fe.options.adc_offset,
               fe.options.adc_full_scale, codes, cmax, cmin, clipped)
        assert np.abs(codes.astype(int) - codes_ref).max() <= 1        # a·ef summed in another order: rounding
        assert np.mean(codes != codes_ref) < 1e-5
        np.testing.assert_array_equal(cmax, codes.max(axis=1))
        np.testing.assert_array_equal(cmin, codes.min(axis=1))
        np.testing.assert_array_equal(clipped, fe.clipped_counts(codes))
    assert sat[1] and clipped[1] > 0 and cmin[1] == 0 and cmax[1] == fe.options.adc_full_scale


def _fleet(cell):
    """Receivers of every kind the fast path distinguishes: quadrant noise (float32 rows), common-mode noise,
    ambient light (float64 rows), no noise, no band-pass, fixed gains, absolute SNR, reflections."""
    traj = lambda i: CircleTrajectory((1.0, 1.0, 0.05 * i), 0.15 + 0.02 * i, 12.0 + i)
    amb = Ambient(dc_w_m2=5.0, flicker_depth=0.3, sun_w_m2=10.0)
    worlds = [{"multipath": False}, {"multipath": False}, {"multipath": False, "noise_model": "sum"},
              {"multipath": False, "noise_model": "thesis"}, {"multipath": False, "ambient": amb},
              {"multipath": False, "noise": False, "ambient": amb}, {"multipath": False, "noise": False},
              {"multipath": False}, {"multipath": False, "snr_db": None}, {"multipath": True}]
    fronts = [None] * 7 + [{"bandpass": False}, {"fixed_gains": (40.0, 100.0, 100.0)}, None]
    out = [SimulatedReceiver(cell, f"rx{i}", traj(i), world=w, frontend=f, seed=11 + i)
           for i, (w, f) in enumerate(zip(worlds, fronts))]
    out.append(SimulatedReceiver(cell, "still", StaticPose([1.2, 0.7, 0.0]), world={"multipath": False}, seed=9))
    return out


def test_fleet_frames_are_the_numpy_backends(monkeypatch):
    """simulate_frames through the compiled kernels gives the frames of the scipy/numpy backend (the code before
    them): codes to a rounding flip, gains (the AGC over 8 frames), clipped counts and SNR exactly."""
    cell = default_cell()
    fast, ref = _fleet(cell), _fleet(cell)
    for k in range(8):
        monkeypatch.setattr(sim_source, "BACKEND", "numba")
        a = simulate_frames([(rx, k) for rx in fast])
        monkeypatch.setattr(sim_source, "BACKEND", "numpy")
        b = simulate_frames([(rx, k) for rx in ref])
        for (ra, ta), (rb, tb) in zip(a, b):
            assert np.abs(ra.samples.astype(int) - rb.samples.astype(int)).max() <= 1
            assert np.mean(ra.samples != rb.samples) < 1e-5
            np.testing.assert_array_equal(ra.gains, rb.gains)
            np.testing.assert_array_equal(ra.clipped_counts(), rb.clipped_counts())
            assert ta.snr_db == tb.snr_db
    # the receivers of one cell share their band-passed emissions (one copy in cache for the fleet)
    assert fast[0]._emission_cache[next(iter(fast[0]._emission_cache))][0] is \
        fast[1]._emission_cache[next(iter(fast[1]._emission_cache))][0]


def test_warm_up_loads_every_kernel():
    assert K.warm_up() >= 0.0
    for fn in (K.bandpass_rows, K.adc_frame4, K.adc_frame):
        assert len(fn.signatures) >= 2          # float32 and float64 noise rows
