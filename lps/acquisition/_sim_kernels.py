"""Compiled kernels of the simulator's channel-domain fast path (numba, ``@njit(cache=True)``; issue 15).

:mod:`lps.acquisition.sim_source` ("Fast path") computes a frame as ``A·BP(E) + BP(w)``, then the gains, the
12-bit ADC and the AGC's statistics. What numpy did in several passes with temporaries is here in two kernels:

* :func:`bandpass_rows` — the receiver band-pass (:meth:`lps.acquisition.frontend.FrontEnd.filter`) of many
  noise rows at once, each from the steady state of its first sample: ``scipy.signal.sosfilt``'s direct form II
  transposed, the same operations in the same order and precision (float32 rows in float32), but stepping
  every row at each sample (blocks of samples transposed in cache), so the rows' recursions run side by side
  instead of one row's 4-section chain at a time;
* :func:`adc_frame4` (four beacons; :func:`adc_frame` from ``a @ ef`` for any number) — one receiver's frame from its channel amplitudes ``a`` (3, K), the band-passed unit
  emissions ``ef`` (K, n) and its band-passed noise rows: ``code = clip(rint(g·c_V·v + offset), 0, full)``
  (:meth:`FrontEnd.digitise`) with the per-channel extreme codes and clipped-sample counts the AGC needs
  (:meth:`FrontEnd.max_value`, :meth:`FrontEnd.clipped_counts`), in one pass.

``tests/test_sim_fleet_kernels.py`` checks them against scipy and the front end's numpy methods.
"""

from __future__ import annotations

import numpy as np

from lps._numba import njit

_BLOCK = 64     # samples per transposed block: 64 x rows x 4 B stays in L1 for up to ~100 rows


@njit(cache=True)
def bandpass_rows(X, scale, sos, zi):
    """Scale and band-pass every row of ``X`` (M, L) in place.

    Row r becomes ``sosfilt(sos, scale[r]·X[r], zi=zi·scale[r]·X[r, 0])``: the product ``scale[r]·X[r, t]``
    and the filter are computed in ``X``'s dtype (``scale``, ``sos`` (S, 6) with ``a0 = 1`` and the unit-step
    steady state ``zi`` (S, 2) of :func:`scipy.signal.sosfilt_zi` in that dtype too), with scipy's
    expressions ``y = b0·x + z0``, ``z0 = b1·x − a1·y + z1``, ``z1 = b2·x − a2·y``.
    """
    M, L = X.shape
    S = sos.shape[0]
    z0 = np.empty((S, M), X.dtype)
    z1 = np.empty((S, M), X.dtype)
    for r in range(M):
        x0 = X[r, 0] * scale[r]
        for s in range(S):
            z0[s, r] = zi[s, 0] * x0
            z1[s, r] = zi[s, 1] * x0
    buf = np.empty((_BLOCK, M), X.dtype)
    for t0 in range(0, L, _BLOCK):
        nb = min(_BLOCK, L - t0)
        for r in range(M):
            sc = scale[r]
            for j in range(nb):
                buf[j, r] = X[r, t0 + j] * sc
        for j in range(nb):
            for s in range(S):
                b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
                for r in range(M):
                    xc = buf[j, r]
                    y = b0 * xc + z0[s, r]
                    z0[s, r] = b1 * xc - a1 * y + z1[s, r]
                    z1[s, r] = b2 * xc - a2 * y
                    buf[j, r] = y
        for r in range(M):
            for j in range(nb):
                X[r, t0 + j] = buf[j, r]


@njit(cache=True, inline="always")
def _digitise_row(codes, c, g, adc_offset, full_scale, code_max, code_min, clipped):
    n = codes.shape[1]
    hi = codes[c, 0]
    lo = codes[c, 0]
    for t in range(n):
        q = codes[c, t]
        hi = max(hi, q)
        lo = min(lo, q)
    nclip = 0
    for t in range(n):
        q = codes[c, t]
        nclip += (q <= 0) | (q >= full_scale)
    code_max[c] = hi
    code_min[c] = lo
    clipped[c] = nclip


@njit(cache=True)
def adc_frame4(a, ef, noise, offset, gcpv, adc_offset, full_scale, codes, code_max, code_min, clipped):
    """One frame's ADC codes and AGC statistics, four beacons (module docstring).

    Channel c, sample t: ``v = ((a[c, 0]·ef[0, t] + a[c, 1]·ef[1, t]) + a[c, 2]·ef[2, t]) + a[c, 3]·ef[3, t]``,
    plus ``noise[c, offset + t]`` for the first ``noise.shape[0]`` channels (0: none, 1: v_sum only, 3: all);
    ``code = clip(rint(gcpv[c]·v + adc_offset), 0, full_scale)`` into ``codes`` (3, n) int16. Writes the largest
    and smallest code per channel into ``code_max``, ``code_min`` (3,) and the number of codes at 0 or
    ``full_scale`` into ``clipped`` (3,).
    """
    C, n = codes.shape
    m = noise.shape[0]
    for c in range(C):
        g = gcpv[c]
        a0, a1, a2, a3 = a[c, 0], a[c, 1], a[c, 2], a[c, 3]
        if c < m:
            for t in range(n):
                v = (((a0 * ef[0, t] + a1 * ef[1, t]) + a2 * ef[2, t]) + a3 * ef[3, t]) + np.float64(noise[c, offset + t])
                codes[c, t] = np.int16(min(max(np.rint(g * v + adc_offset), 0.0), full_scale))
        else:
            for t in range(n):
                v = ((a0 * ef[0, t] + a1 * ef[1, t]) + a2 * ef[2, t]) + a3 * ef[3, t]
                codes[c, t] = np.int16(min(max(np.rint(g * v + adc_offset), 0.0), full_scale))
        _digitise_row(codes, c, g, adc_offset, full_scale, code_max, code_min, clipped)


@njit(cache=True)
def adc_frame(clean, noise, offset, gcpv, adc_offset, full_scale, codes, code_max, code_min, clipped):
    """:func:`adc_frame4` from the clean channels ``clean`` (3, n) (``a @ ef``, any number of beacons)."""
    C, n = codes.shape
    m = noise.shape[0]
    for c in range(C):
        g = gcpv[c]
        if c < m:
            for t in range(n):
                v = clean[c, t] + np.float64(noise[c, offset + t])
                codes[c, t] = np.int16(min(max(np.rint(g * v + adc_offset), 0.0), full_scale))
        else:
            for t in range(n):
                codes[c, t] = np.int16(min(max(np.rint(g * clean[c, t] + adc_offset), 0.0), full_scale))
        _digitise_row(codes, c, g, adc_offset, full_scale, code_max, code_min, clipped)


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel with the argument types the simulator uses; returns
    the seconds taken. The acquisition service calls it before its first frame, so that the first frames do
    not pay the compilation (a few seconds) behind the sync."""
    import time

    t0 = time.perf_counter()
    n, L = 8, 10
    codes = np.empty((3, n), np.int16)
    stats = [np.empty(3, np.int64) for _ in range(3)]
    a, ef, gcpv = np.zeros((3, 4)), np.zeros((4, n)), np.ones(3)
    sos = np.array([[1.0, 0.0, -1.0, 1.0, 0.1, 0.2]])
    for dtype in (np.float32, np.float64):
        X = np.zeros((3, L), dtype)
        bandpass_rows(X, np.ones(3, dtype), sos.astype(dtype), np.zeros((1, 2), dtype))
        adc_frame4(a, ef, X, 2, gcpv, 2000.0, 4000.0, codes, *stats)
        adc_frame(np.zeros((3, n)), X, 2, gcpv, 2000.0, 4000.0, codes, *stats)
    return time.perf_counter() - t0
