"""Code analysis of thesis §3.2: sidelobe-to-main-lobe ratio (SMR) and interference-free window (IFW).

These are design-time tools (Figs. 3.9, 3.11, 3.12): they correlate noiseless, unit-amplitude
emissions of a code family, not received frames (that is ``lps.correlation.CorrelationBank``).

Examples
--------
>>> from lps.codes import ls_codes
>>> measured_ifw(ls_codes(71))
7
>>> round(smr(ls_codes(1151), [0, 0, 0, 0]), 3), round(smr(ls_codes(1151), [0, 10, 20, 30]), 3)
(1.0, 0.5)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.fft

from lps.beacons.emission import bpsk_waveform
from lps.errors import ConfigError, LpsError

__all__ = ["aperiodic_correlations", "measured_ifw", "received_correlation", "smr", "smr_curve"]


def _codes_2d(codes) -> np.ndarray:
    arr = np.asarray(codes)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] == 0 or arr.shape[0] == 0:
        raise ConfigError("codes", f"must be a (K, L) chip matrix, got shape {np.shape(codes)}")
    if not np.all(np.isin(arr, (-1, 0, 1))):
        raise ConfigError("codes", "chips must be -1, 0 or +1")
    return arr


def _xcorr_fft(x: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """R[r, k] = Σ_n x[n + τ] refs[r, n] for τ = k − (Lr − 1), k = 0 … Lx + Lr − 2 (full aperiodic).

    ``x`` may be (Lx,) (one received signal) or (R, Lx) (one per reference, pairwise)."""
    lx, lr = x.shape[-1], refs.shape[-1]
    nfft = scipy.fft.next_fast_len(lx + lr - 1, real=True)
    spec = scipy.fft.rfft(x, nfft, axis=-1) * np.conj(scipy.fft.rfft(refs, nfft, axis=-1))
    circ = scipy.fft.irfft(spec, nfft, axis=-1)
    # circular index τ >= 0 at τ, τ < 0 at nfft + τ: put the negative lags first
    return np.concatenate([circ[..., nfft - (lr - 1):], circ[..., :lx]], axis=-1)


def aperiodic_correlations(codes) -> np.ndarray:
    """All aperiodic chip correlations, (K, K, 2L − 1) int64, exact.

    ``R[i, j, L − 1 + τ] = Σ_k codes[i, k] · codes[j, k + τ]`` for τ = −(L − 1) … L − 1.

    Examples
    --------
    >>> aperiodic_correlations([[1, 1, -1]])[0, 0].tolist()
    [-1, 0, 3, 0, -1]
    """
    c = _codes_2d(codes).astype(np.float64)
    k, n = c.shape
    # pairs (i, j): x = code j correlated against reference code i
    r = _xcorr_fft(np.broadcast_to(c[None, :, :], (k, k, n)), c[:, None, :])
    out = np.rint(r).astype(np.int64)
    if np.abs(r - out).max() > 1e-6 * max(1.0, np.abs(r).max()):  # pragma: no cover - FFT sanity
        raise LpsError("aperiodic_correlations: FFT rounding error too large")
    return out


def measured_ifw(codes) -> int:
    """Interference-free window of a code set, measured: the largest W (chips) such that every
    aperiodic auto-correlation at 0 < |τ| <= W and every cross-correlation at |τ| <= W is exactly 0.

    Returns 0 when there is no such window (a non-zero cross-correlation at τ = 0 or any
    non-zero correlation at |τ| = 1), e.g. for Kasami codes. ``L − 1`` means no interference at all.

    Examples
    --------
    >>> from lps.codes import ls_codes, kasami
    >>> measured_ifw(ls_codes(1151)), measured_ifw(kasami(8, 4))
    (127, 0)
    """
    r = aperiodic_correlations(codes)
    k, _, width = r.shape
    n = (width + 1) // 2
    r[np.arange(k), np.arange(k), n - 1] = 0          # the main peaks are not interference
    bad = np.any(r != 0, axis=(0, 1))                  # per lag index
    abs_lags = np.abs(np.arange(width) - (n - 1))
    if not bad.any():
        return n - 1
    return max(int(abs_lags[bad].min()) - 1, 0)


def _waveforms(codes: np.ndarray, m: int, nc: int, shape: str) -> np.ndarray:
    return np.stack([bpsk_waveform(c, m, nc, shape) for c in codes])


def _shifts(shifts_samples, k: int) -> np.ndarray:
    s = np.asarray(shifts_samples)
    if s.shape != (k,) or s.dtype.kind not in "iu" and not np.all(np.mod(s, 1) == 0):
        raise ConfigError("shifts_samples", f"must be {k} integer shifts (one per code), got {np.shape(s)}")
    s = s.astype(np.int64)
    if np.any(s < 0):
        raise ConfigError("shifts_samples", f"must be >= 0, got {s.tolist()}")
    return s


def received_correlation(codes, shifts_samples, samples_per_period: int = 10, periods_per_chip: int = 1,
                         code_index: int = 0, shape: str = "square") -> tuple[np.ndarray, np.ndarray]:
    """Correlation of the noiseless received sum with one code's reference waveform (Fig. 3.9).

    The received signal is ``x[n] = Σ_j m_j[n − shift_j]`` (Eq. 3.1 waveforms, unit amplitude,
    code j emitted ``shifts_samples[j]`` samples after the sync); the result is
    ``R_i(τ) = Σ_n x[n + τ] · m_i[n]`` over every lag where they overlap: code i's
    auto-correlation (peak at τ = shift_i) plus the other codes' cross-correlations.

    Returns
    -------
    lags : (n_lags,) int64 sample lags τ
    r : (n_lags,) float64 R_i(τ)
    """
    c = _codes_2d(codes)
    k = c.shape[0]
    if not isinstance(code_index, (int, np.integer)) or not 0 <= code_index < k:
        raise ConfigError("code_index", f"must be in 0..{k - 1}, got {code_index!r}")
    s = _shifts(shifts_samples, k)
    waves = _waveforms(c, samples_per_period, periods_per_chip, shape)
    length = waves.shape[1]
    x = np.zeros(length + int(s.max()))
    for j in range(k):
        x[s[j]: s[j] + length] += waves[j]
    r = _xcorr_fft(x, waves[code_index][None, :])[0]
    lags = np.arange(r.size, dtype=np.int64) - (length - 1)
    return lags, r


def _smr_from(lags: np.ndarray, r: np.ndarray, peak_lag: int, main_halfwidth: int,
              window_samples: int | None) -> float:
    p = int(np.searchsorted(lags, peak_lag))
    main = r[p]
    if abs(main) < 1e-9:
        raise LpsError("smr: the correlation is 0 at the code's own lag (an all-zero code?)")
    offset = np.abs(lags - peak_lag)
    side = np.abs(r)
    side = np.where(offset <= main_halfwidth, 0.0, side)
    if window_samples is not None:
        side = np.where(offset > window_samples, 0.0, side)
    return float(side.max() / abs(main))


def _halfwidth(main_lobe_samples, m: int, nc: int) -> int:
    if main_lobe_samples is None:
        return int(m) * int(nc) - 1
    if isinstance(main_lobe_samples, bool) or not isinstance(main_lobe_samples, (int, np.integer)) \
            or main_lobe_samples < 0:
        raise ConfigError("main_lobe_samples", f"must be an integer >= 0, got {main_lobe_samples!r}")
    return int(main_lobe_samples)


def smr(codes, shifts_samples, samples_per_period: int = 10, periods_per_chip: int = 1, code_index: int = 0,
        shape: str = "square", window_samples: int | None = None, main_lobe_samples: int | None = None) -> float:
    """Sidelobe-to-main-lobe ratio (SMR) of code ``code_index`` in the received sum (§3.2, Fig. 3.11).

    Definition: with ``R_i(τ)`` from ``received_correlation`` (code i's auto-correlation plus the
    other codes' cross-correlations of the shifted, modulated emissions, over every lag of the full
    correlation), the main lobe is the peak's own chip, |τ − shift_i| <= N_c·M − 1 samples (the
    span over which a chip overlaps itself), and

        SMR = max_{|τ − shift_i| > N_c·M − 1} |R_i(τ)| / |R_i(shift_i)|.

    The carrier oscillation inside the main lobe (with a square carrier the lobe at ±M/2 is
    already −1/2 of the peak, for every code family) is thus not counted as a sidelobe: the SMR
    measures the code's sidelobes and the multiple-access interference.

    ``window_samples`` restricts the sidelobes to |τ − shift_i| <= window_samples (e.g. the IFW in
    samples, the normal operating range); the default is the whole correlation, the thesis' worst
    case. ``main_lobe_samples`` overrides the main-lobe half-width N_c·M − 1.

    Parameters
    ----------
    codes : (K, L) chips
    shifts_samples : (K,) int
        Emission delay of each code, in samples.
    samples_per_period, periods_per_chip, shape
        M, N_c and carrier shape of Eq. 3.1.
    code_index : int
        The code i whose correlation is analysed.

    Notes
    -----
    For LS-1151 the whole-correlation SMR is 1.0 with no shift (the ±N0-chip sidelobes of all
    four codes coincide) and ≈ 0.5 for shift steps >= 10 samples (each code's own ±256-chip
    sidelobe, 512 / 1024), as in Fig. 3.11; inside the IFW it is ≈ 0.
    """
    c = _codes_2d(codes)
    s = _shifts(shifts_samples, c.shape[0])
    lags, r = received_correlation(c, s, samples_per_period, periods_per_chip, code_index, shape)
    return _smr_from(lags, r, int(s[code_index]), _halfwidth(main_lobe_samples, samples_per_period,
                                                             periods_per_chip), window_samples)


def smr_curve(codes, shifts: Sequence[int], samples_per_period: int = 10, periods_per_chip: int = 1,
              shape: str = "square", window_samples: int | None = None,
              main_lobe_samples: int | None = None) -> np.ndarray:
    """SMR against the shift step, for plotting Figs. 3.11–3.12.

    For each step d in ``shifts``, code j is emitted j·d samples after the sync (the thesis'
    scheme) and the SMR of every code is computed (definition in ``smr``).

    Returns
    -------
    numpy.ndarray
        (len(shifts), K) float64: row r, column i is the SMR of code i at step ``shifts[r]``.
    """
    c = _codes_2d(codes)
    k = c.shape[0]
    steps = np.asarray(shifts)
    if steps.ndim != 1 or steps.size == 0:
        raise ConfigError("shifts", "must be a non-empty sequence of shift steps (samples)")
    out = np.empty((steps.size, k))
    half = _halfwidth(main_lobe_samples, samples_per_period, periods_per_chip)
    waves = _waveforms(c, samples_per_period, periods_per_chip, shape)
    length = waves.shape[1]
    for row, d in enumerate(steps):
        s = _shifts(np.arange(k) * d, k)
        x = np.zeros(length + int(s.max()))
        for j in range(k):
            x[s[j]: s[j] + length] += waves[j]
        r = _xcorr_fft(x, waves)                       # all codes against the one received sum
        lags = np.arange(r.shape[1], dtype=np.int64) - (length - 1)
        for i in range(k):
            out[row, i] = _smr_from(lags, r[i], int(s[i]), half, window_samples)
    return out
