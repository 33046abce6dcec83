"""SMR and IFW analysis of the code families (thesis §3.2, Figs. 3.11-3.12)."""

import numpy as np
import pytest

from lps.beacons import bpsk_waveform
from lps.codes import kasami, ls_codes, ls_family
from lps.correlation.analysis import (
    aperiodic_correlations,
    measured_ifw,
    received_correlation,
    smr,
    smr_curve,
)
from lps.errors import ConfigError


def test_aperiodic_correlations_are_exact():
    rng = np.random.default_rng(1)
    codes = rng.choice([-1, 0, 1], size=(3, 40))
    r = aperiodic_correlations(codes)
    assert r.shape == (3, 3, 79) and r.dtype == np.int64
    for i in range(3):
        for j in range(3):
            # R[i, j, L-1+τ] = Σ_k a_i[k] a_j[k+τ]
            np.testing.assert_array_equal(r[i, j], np.correlate(codes[j], codes[i], mode="full"))


@pytest.mark.parametrize("length, ifw", [(71, 7), (287, 31), (1151, 127)])
def test_measured_ifw_of_ls_sets(length, ifw):
    assert measured_ifw(ls_codes(length)) == ifw


def test_measured_ifw_tracks_the_guard_and_kasami_has_none():
    assert measured_ifw(ls_family(256, guard_zeros=1)) == 1
    assert measured_ifw(ls_family(256, guard_zeros=40)) == 40
    assert measured_ifw(ls_family(64, guard_zeros=127)) == 63     # min(W, N0 - 1)
    assert measured_ifw(kasami(10, 4)) == 0
    # one code alone: only its auto-correlation counts
    assert measured_ifw(ls_codes(287)[:1]) >= 31


def test_received_correlation_single_code_is_the_autocorrelation():
    code = kasami(8, 1)
    lags, r = received_correlation(code, [7])
    w = bpsk_waveform(code[0])
    i = np.searchsorted(lags, 7)
    assert r[i] == pytest.approx(255 * 10)
    full = np.correlate(np.pad(w, (7, 0)), w, mode="full")     # Σ x[n+τ] w[n]
    np.testing.assert_allclose(r, full, atol=1e-8)
    assert lags[0] == -(w.size - 1)


def test_ls1151_smr_matches_fig_3_11():
    codes = ls_codes(1151)
    steps = [0, 3, 5, 10, 12, 15, 20]
    curve = smr_curve(codes, steps)
    assert curve.shape == (7, 4)
    np.testing.assert_allclose(curve[0], 1.0, atol=1e-9)            # all codes at once: sidelobes add up
    assert np.all(curve[1:3] > 0.54)                                  # sub-chip shifts are worse
    assert np.all((curve[3:] >= 0.5 - 1e-9) & (curve[3:] < 0.55))    # SMR ≈ 0.5 for shifts >= 10
    assert smr(codes, [0, 10, 20, 30], code_index=2) == pytest.approx(curve[3, 2])
    # inside the IFW there is (almost) nothing but the main lobe
    assert np.all(smr_curve(codes, steps, window_samples=1270) < 0.01)


def test_kasami_vs_ls_smr_ordering():
    ls = ls_codes(1151)
    k = kasami(10, 4)
    shifts_ls, shifts_k = [0, 10, 20, 30], [0, 5, 10, 15]
    k_whole = [smr(k, shifts_k, code_index=i) for i in range(4)]
    ls_whole = [smr(ls, shifts_ls, code_index=i) for i in range(4)]
    k_ifw = [smr(k, shifts_k, code_index=i, window_samples=1270) for i in range(4)]
    ls_ifw = [smr(ls, shifts_ls, code_index=i, window_samples=1270) for i in range(4)]
    # §3.2: Kasami has the higher SMR inside the IFW, LS the higher one over the whole correlation
    assert max(ls_ifw) < 0.01 < min(k_ifw)
    assert max(k_whole) < 0.2
    assert min(ls_whole) >= 0.5 - 1e-9
    # shorter Kasami codes are worse (Fig. 3.10)
    assert smr(kasami(8, 4), shifts_k) > smr(k, shifts_k)


def test_guard_length_hardly_matters_fig_3_12():
    steps = [10, 12, 15, 20]
    short = smr_curve(ls_family(256, guard_zeros=1), steps)[:, 3]
    full = smr_curve(ls_family(256, guard_zeros=127), steps)[:, 3]
    np.testing.assert_allclose(short, full, atol=0.03)


def test_main_lobe_override_and_sine():
    codes = ls_codes(1151)
    # counting the carrier half-period lobe as a sidelobe: -1/2 of the peak (square carrier)
    assert smr(codes, [0, 10, 20, 30], main_lobe_samples=4, window_samples=9) == pytest.approx(0.5)
    assert 0.5 <= smr(codes, [0, 10, 20, 30], shape="sine") < 0.55


def test_analysis_errors():
    codes = ls_codes(71)
    with pytest.raises(ConfigError, match="shifts_samples"):
        smr(codes, [0, 10])
    with pytest.raises(ConfigError, match="shifts_samples"):
        smr(codes, [0, -1, 2, 3])
    with pytest.raises(ConfigError, match="code_index"):
        smr(codes, [0, 1, 2, 3], code_index=4)
    with pytest.raises(ConfigError, match="codes"):
        measured_ifw(np.array([[1, 2, 1]]))
