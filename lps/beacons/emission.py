"""BPSK emission of the beacons (thesis §3.1.1, Eq. 3.1).

``m_i[n] = c_i[floor(n / (N_c·M))] · s[n]``, n = 0 … N_c·M·L − 1, with M = f_s / f_c samples per
carrier period and N_c carrier periods per chip.

Carrier sampling phase
----------------------
``shape="sine"`` is Eq. 3.1 as written: ``s[n] = sin(2π n / M)``.
``shape="square"`` (what the LEDs emit) is the square wave sampled half a sample late,
``s[n] = sign(sin(2π (n + 1/2) / M))``, i.e. +1 for the first M/2 samples of every period and −1
for the rest. Sampling ``sign(sin(2π n / M))`` itself would put samples on the zero crossings
(n = 0, M/2, ...) and give 0 there; with the half-sample phase no sample of the square carrier
is ever 0 (for odd M the first ceil(M/2) samples are +1). Only the LS guard chips (c = 0) give
zero samples.
"""

from __future__ import annotations

import numpy as np

from lps.errors import ConfigError

__all__ = ["SHAPES", "bpsk_waveform", "carrier", "cell_emission"]

SHAPES = ("square", "sine")


def _positive_int(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 1:
        raise ConfigError(key, f"must be an integer >= 1, got {value!r}")
    return int(value)


def carrier(n_samples: int, samples_per_period: int = 10, shape: str = "square") -> np.ndarray:
    """One carrier ``s[n]``, n = 0 … n_samples − 1 (float64), with the sampling phase above.

    Examples
    --------
    >>> carrier(10).tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
    """
    m = _positive_int(samples_per_period, "samples_per_period")
    n = np.arange(int(n_samples))
    if shape == "square":
        # (n mod M) < M/2  <=>  sin(2π (n + 1/2) / M) > 0 for even M: never on a zero crossing.
        return np.where(2 * (n % m) < m, 1.0, -1.0)
    if shape == "sine":
        return np.sin(2.0 * np.pi * n / m)
    raise ConfigError("shape", f"carrier shape must be one of {', '.join(SHAPES)}, got {shape!r}")


def bpsk_waveform(code, samples_per_period: int = 10, periods_per_chip: int = 1,
                  shape: str = "square") -> np.ndarray:
    """BPSK-modulated unit-amplitude waveform of one code (Eq. 3.1).

    Parameters
    ----------
    code : array_like, (L,)
        Chips in {−1, 0, +1} (LS guard chips 0 emit nothing).
    samples_per_period : int
        M = f_s / f_c (10 in the thesis).
    periods_per_chip : int
        N_c carrier periods per chip (1 in the thesis).
    shape : {"square", "sine"}
        Carrier shape; see the module docstring for the square carrier's sampling phase.

    Returns
    -------
    numpy.ndarray
        float64, length L·N_c·M.

    Examples
    --------
    >>> w = bpsk_waveform([1, -1], samples_per_period=4)
    >>> w.tolist()
    [1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0, 1.0]
    """
    chips = np.asarray(code)
    if chips.ndim != 1 or chips.size == 0:
        raise ConfigError("code", f"must be a non-empty 1-D chip sequence, got shape {chips.shape}")
    if not np.all(np.isin(chips, (-1, 0, 1))):
        raise ConfigError("code", "chips must be -1, 0 or +1")
    m = _positive_int(samples_per_period, "samples_per_period")
    nc = _positive_int(periods_per_chip, "periods_per_chip")
    per_chip = m * nc
    s = carrier(chips.size * per_chip, m, shape)
    # Each chip spans N_c whole carrier periods, so the carrier phase restarts at every chip.
    return np.repeat(chips.astype(np.float64), per_chip) * s


def cell_emission(cell, n_samples: int, start_sample: int = 0) -> np.ndarray:
    """What every beacon of a cell emits, (n_beacons, n_samples) float64, unit amplitude.

    Sample 0 of the sync period is the sync pulse; beacon i starts its waveform
    (``cell.waveforms()[i]``) ``cell.beacons[i].shift_samples`` samples later.

    Parameters
    ----------
    cell : lps.beacons.cell.CellConfig
    n_samples : int
        Samples to produce.
    start_sample : int
        Index, counted from the sync pulse, of the first sample returned (a later window of the
        same emission, e.g. the next frame of a back-to-back stream).

    Notes
    -----
    With ``cell.sync.back_to_back`` false a beacon emits once per sync pulse and is dark
    before its shift and after its waveform. With it true the emission repeats with no idle
    gap, every ``cell.repetition_samples`` samples: L·N_c·M for Kasami (the receiver then sees
    the codes' periodic correlations), and (L + W)·N_c·M for LS, where W guard zeros are appended
    after each repetition so that the neighbouring repetitions stay more than W chips away and
    the aperiodic zero-correlation window still holds. Samples before a beacon's first shift
    are zero in both modes (nothing was emitted before the sync).
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 0:
        raise ConfigError("n_samples", f"must be an integer >= 0, got {n_samples!r}")
    if isinstance(start_sample, bool) or not isinstance(start_sample, (int, np.integer)) or start_sample < 0:
        raise ConfigError("start_sample", f"must be an integer >= 0, got {start_sample!r}")
    waves = cell.waveforms()
    shifts = np.asarray(cell.expected_lags(), dtype=np.int64)
    n_beacons, length = waves.shape
    out = np.zeros((n_beacons, int(n_samples)), dtype=np.float64)
    t = np.arange(int(n_samples), dtype=np.int64) + int(start_sample)
    if cell.sync.back_to_back:
        period = int(cell.repetition_samples)
        padded = np.zeros((n_beacons, period), dtype=np.float64)
        padded[:, :length] = waves
        for i in range(n_beacons):
            local = t - shifts[i]
            on = local >= 0
            out[i, on] = padded[i, local[on] % period]
    else:
        for i in range(n_beacons):
            local = t - shifts[i]
            on = (local >= 0) & (local < length)
            out[i, on] = waves[i, local[on]]
    return out
