"""BPSK emission (Eq. 3.1) and the cell's emission schedule."""

import dataclasses

import numpy as np
import pytest

from lps.beacons import SyncConfig, bpsk_waveform, carrier, cell_emission, default_cell
from lps.beacons.cell import CellConfig
from lps.codes import code_family, ls_codes
from lps.errors import ConfigError


@pytest.mark.parametrize("m, nc", [(10, 1), (10, 2), (4, 3), (7, 1)])
def test_square_waveform_is_code_times_carrier(m, nc):
    code = code_family("kasami", 255, 1)[0]
    w = bpsk_waveform(code, samples_per_period=m, periods_per_chip=nc)
    assert w.dtype == np.float64 and w.shape == (255 * m * nc,)
    assert np.all(np.abs(w) == 1.0)                       # never sampled on a zero crossing
    per_chip = w.reshape(255, m * nc)
    s = carrier(m * nc, m)
    np.testing.assert_array_equal(per_chip, code[:, None] * s[None, :])
    # square carrier: first ceil(M/2) samples of each period +1, the rest -1; zero mean for even M
    assert s[: (m + 1) // 2].min() == 1 and s[(m + 1) // 2: m].max() == -1
    if m % 2 == 0:
        assert s.sum() == 0


def test_sine_waveform_is_eq_3_1():
    code = np.array([1, -1, -1, 1, 0, 1])
    m, nc = 10, 2
    w = bpsk_waveform(code, m, nc, shape="sine")
    n = np.arange(code.size * m * nc)
    expected = code[n // (nc * m)] * np.sin(2 * np.pi * n / m)
    np.testing.assert_allclose(w, expected, atol=1e-12)


def test_ls_guard_stays_zero():
    code = ls_codes(71)[2]
    w = bpsk_waveform(code)
    zero_chips = np.flatnonzero(code == 0)
    assert np.all(w.reshape(71, 10)[zero_chips] == 0)
    assert np.count_nonzero(w == 0) == 10 * zero_chips.size


def test_bad_waveform_input():
    with pytest.raises(ConfigError, match="shape"):
        bpsk_waveform([1, -1], shape="triangle")
    with pytest.raises(ConfigError, match="code"):
        bpsk_waveform([1, 2])
    with pytest.raises(ConfigError, match="samples_per_period"):
        bpsk_waveform([1, -1], samples_per_period=0)


def test_single_emission_is_shifted_waveform():
    cell = default_cell()
    n = cell.frame_samples
    out = cell_emission(cell, n)
    waves = cell.waveforms()
    assert out.shape == (4, n)
    for i, shift in enumerate(cell.expected_lags()):
        np.testing.assert_array_equal(out[i, shift: shift + cell.emission_samples], waves[i])
        assert not out[i, :shift].any() and not out[i, shift + cell.emission_samples:].any()
    # a later window of the same emission
    np.testing.assert_array_equal(cell_emission(cell, 100, start_sample=500), out[:, 500:600])


def _aperiodic_at(received, reference, lags):
    return np.array([np.dot(received[lag: lag + reference.size], reference) for lag in lags])


def test_back_to_back_ls_keeps_the_window():
    cell = default_cell()
    cell.sync = SyncConfig(back_to_back=True)
    period = cell.repetition_samples
    assert period == (1151 + 127) * 10
    start = 3 * period + 77                      # a window well inside the continuous stream
    out = cell_emission(cell, 2 * period, start_sample=start)
    np.testing.assert_array_equal(out[:, :period], out[:, period:])
    rx = out.sum(axis=0)
    waves = cell.waveforms()
    energy = float((waves[0] ** 2).sum())
    for i, shift in enumerate(cell.expected_lags()):
        lag0 = (shift - start) % period
        lags = lag0 + np.arange(-cell.ifw_samples + 40, cell.ifw_samples - 40)  # stay inside the IFW
        r = _aperiodic_at(rx, waves[i], lags)
        centre = cell.ifw_samples - 40
        assert r[centre] == pytest.approx(energy, abs=1e-9)
        # only code i's own carrier/chip structure near the peak: other codes add nothing,
        # and the neighbouring repetitions are outside the window
        own = _aperiodic_at(np.pad(waves[i], (period, period)), waves[i], period + lags - lag0)
        np.testing.assert_allclose(r, own, atol=1e-9)


def test_back_to_back_kasami_is_periodic():
    base = default_cell()
    beacons = [dataclasses.replace(b, shift_samples=5 * i) for i, b in enumerate(base.beacons)]
    cell = CellConfig("k", "kasami", 255, beacons, sync=SyncConfig(back_to_back=True)).validate()
    period = cell.repetition_samples
    assert period == 2550
    out = cell_emission(cell, 3 * period)
    assert not out[3, :15].any()                               # nothing before its first shift
    np.testing.assert_array_equal(out[:, 100: 100 + period], out[:, 100 + period: 100 + 2 * period])


def test_cell_emission_bad_samples():
    with pytest.raises(ConfigError, match="n_samples"):
        cell_emission(default_cell(), -1)
