"""Code families: Kasami and LS correlation properties, test vectors, family lookup."""

import numpy as np
import pytest

from lps.codes import (
    code_family,
    family_ifw,
    family_size,
    golay_pair,
    kasami,
    kasami_bits,
    ls_codes,
    ls_family,
    ls_ifw,
    m_sequence_bits,
)
from lps.errors import ConfigError, LpsError


def _bits(text):
    return np.array([int(ch) for ch in text], dtype=np.uint8)


def _periodic_xcorr(codes):
    """(K, K, N) periodic correlations R_ij(τ) = Σ_k a_i[k] a_j[k + τ], exact integers."""
    f = np.fft.fft(codes.astype(float), axis=1)
    r = np.fft.ifft(np.conj(f)[:, None, :] * f[None, :, :], axis=2).real
    return np.rint(r).astype(np.int64)


def _aperiodic(a, b):
    """Aperiodic correlation Σ_k a[k] b[k + τ] for τ = −(L−1) … L−1 (index L−1 is τ = 0)."""
    return np.correlate(b.astype(np.int64), a.astype(np.int64), mode="full")


# --- Kasami ------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "n, u_start, k0_start",
    [
        (8, "00000001000111000100101110000001", "01001100011001001101000101110000"),
        (10, "00000000010000001001000100000110", "01011010010110011010111111100100"),
    ],
)
def test_kasami_reference_vectors(n, u_start, k0_start):
    bits = kasami_bits(n)
    np.testing.assert_array_equal(m_sequence_bits(n)[:32], _bits(u_start))
    np.testing.assert_array_equal(bits[0, :32], _bits(u_start))      # row 0 is u = K(-1)
    np.testing.assert_array_equal(bits[1, :32], _bits(k0_start))     # row 1 is K(0)
    # ±1 view: 0 -> +1, 1 -> -1
    np.testing.assert_array_equal(kasami(n)[1, :32], 1 - 2 * _bits(k0_start).astype(int))


@pytest.mark.parametrize("n, size", [(8, 16), (10, 32)])
def test_kasami_shape_and_alphabet(n, size):
    k = kasami(n)
    assert k.shape == (size, 2**n - 1) and k.dtype == np.int8
    assert set(np.unique(k)) == {-1, 1}
    assert len({row.tobytes() for row in k}) == size          # all distinct
    assert kasami(n, count=3).shape == (3, 2**n - 1)


def test_kasami_decimation_not_zero():
    # w = K(0) XOR u must be a non-zero sequence of period 2^(n/2) - 1 (the w != 0 pitfall).
    for n in (4, 6, 8, 10, 12):
        bits = kasami_bits(n)
        w = bits[1] ^ bits[0]
        period = 2 ** (n // 2) - 1
        assert w.any()
        np.testing.assert_array_equal(w, np.roll(w, period))


@pytest.mark.parametrize("n", [6, 8, 10])
def test_kasami_three_valued_correlations(n):
    k = kasami(n)
    s = 2 ** (n // 2) + 1
    r = _periodic_xcorr(k)
    big_n = k.shape[1]
    assert np.all(r[np.arange(len(k)), np.arange(len(k)), 0] == big_n)
    mask = np.ones(r.shape, dtype=bool)
    mask[np.arange(len(k)), np.arange(len(k)), 0] = False
    assert set(np.unique(r[mask])) <= {-1, -s, s - 2}
    # The m-sequence alone is two-valued (-1 off the peak).
    assert set(np.unique(r[0, 0, 1:])) == {-1}


def test_kasami_bad_input():
    with pytest.raises(ConfigError, match="n_bits"):
        kasami(9)
    with pytest.raises(ConfigError, match="count"):
        kasami(8, count=17)


# --- LS ----------------------------------------------------------------------------------------

def test_golay_pair_is_complementary():
    c, s = golay_pair(64)
    total = _aperiodic(c, c) + _aperiodic(s, s)
    assert total[63] == 128
    assert np.all(np.delete(total, 63) == 0)


@pytest.mark.parametrize("length, ifw", [(71, 7), (287, 31), (1151, 127)])
def test_ls_interference_free_window(length, ifw):
    codes = ls_codes(length)
    assert codes.shape == (4, length) and codes.dtype == np.int8
    assert ls_ifw(length) == ifw
    n_zeros = (codes == 0).sum(axis=1)
    assert np.all(n_zeros == ifw)                          # W = N0/2 - 1 guard zeros per code
    energy = length - ifw
    zero = length - 1
    window = slice(zero - ifw, zero + ifw + 1)
    for i in range(4):
        for j in range(4):
            r = _aperiodic(codes[i], codes[j])
            inside = r[window].copy()
            if i == j:
                assert inside[ifw] == energy
                inside[ifw] = 0
            assert np.all(inside == 0), (i, j)
            # the window is tight: something is non-zero just outside it, for some pair
    outside = [
        np.abs(_aperiodic(codes[i], codes[j])[[zero - ifw - 1, zero + ifw + 1]]).max()
        for i in range(4) for j in range(4)
    ]
    assert max(outside) > 0


def test_ls_interleaving_pitfall_and_guard_variants():
    # Fig. 3.12: W from 1 to 127 zeros; the IFW is min(W, N0 - 1).
    for w in (1, 31, 127):
        codes = ls_family(256, guard_zeros=w)
        assert codes.shape == (4, 1024 + w)
        r = np.array([[_aperiodic(a, b) for b in codes] for a in codes])
        zero = codes.shape[1] - 1
        r[np.arange(4), np.arange(4), zero] = 0
        assert np.all(r[:, :, zero - w: zero + w + 1] == 0)
    # Our rows are block form h ⊗ c ...
    c, s = golay_pair(256)
    np.testing.assert_array_equal(ls_codes(1151)[1, :512], np.concatenate([c, -c]))
    # ... because interleaving (c ⊗ h) destroys the window.
    h = np.array([[1, 1], [1, -1]])
    mate = (s[::-1], -c[::-1])
    bad = np.array([np.concatenate([np.kron(cb, hk), np.zeros(127, int), np.kron(sb, hk)])
                    for cb, sb in ((c, s), mate) for hk in h])
    zero = bad.shape[1] - 1
    r = np.array([[_aperiodic(a, b)[zero - 127: zero + 128] for b in bad] for a in bad])
    r[np.arange(4), np.arange(4), 127] = 0
    assert np.abs(r).max() > 0


def test_ls_bad_length():
    with pytest.raises(ConfigError, match="71, 287, 1151"):
        ls_codes(1023)


# --- code_family -------------------------------------------------------------------------------

def test_code_family_lookup():
    np.testing.assert_array_equal(code_family("ls", 287), ls_codes(287))
    np.testing.assert_array_equal(code_family("kasami", 255, count=5), kasami(8)[:5])
    assert code_family("KASAMI", 1023).shape == (4, 1023)
    assert family_size("kasami", 1023) == 32 and family_size("ls", 71) == 4
    assert family_ifw("ls", 1151) == 127 and family_ifw("kasami", 255) is None


@pytest.mark.parametrize(
    "family, length, count, key",
    [("gold", 255, 4, "family"), ("kasami", 256, 4, "length"), ("ls", 255, 4, "length"), ("ls", 71, 5, "count"),
     ("ls", 71, 0, "count")],
)
def test_code_family_errors(family, length, count, key):
    with pytest.raises(ConfigError) as info:
        code_family(family, length, count)
    assert info.value.key == key
    assert isinstance(info.value, LpsError)


# --- lps codes -----------------------------------------------------------------------------------

def test_cli_writes_json_file(tmp_path):
    import json

    from lps.codes.cli import main

    out = tmp_path / "ls.json"
    assert main(["--family", "ls", "--length", "287", "-o", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["family"] == "ls" and data["length"] == 287
    np.testing.assert_array_equal(np.array(data["codes"]), ls_codes(287))


def test_cli_stdout_and_count(capsys):
    import json

    from lps.codes.cli import main

    assert main(["--family", "kasami", "--length", "1023", "--count", "6"]) == 0
    data = json.loads(capsys.readouterr().out)
    np.testing.assert_array_equal(np.array(data["codes"]), kasami(10, count=6))


@pytest.mark.parametrize(
    "argv, key",
    [(["--family", "gold", "--length", "255"], "--family"),
     (["--family", "ls", "--length", "1023"], "--length"),
     (["--family", "ls", "--length", "12x"], "--length"),
     (["--family", "kasami", "--length", "255", "--count", "17"], "--count")],
)
def test_cli_errors_are_one_line(argv, key, capsys):
    from lps.cli import main as lps_main

    assert lps_main(["codes", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and key in err and "Traceback" not in err
