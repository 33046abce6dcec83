"""Small Kasami sets (thesis §3.2; construction in REFERENCES §1).

Binary view and ±1 view
-----------------------
The sequences are built over GF(2) (0/1, XOR) and returned as ±1 chips with the mapping
``0 -> +1``, ``1 -> -1`` (``chip = (-1) ** bit``), under which XOR becomes the product. The
published test vectors are in the 0/1 view; ``kasami_bits`` returns that view.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from lps.errors import ConfigError

__all__ = ["PRIMITIVE_TAPS", "kasami", "kasami_bits", "kasami_family_size", "m_sequence_bits"]

# Lower terms i of a primitive polynomial x^n + sum x^i: the LFSR recursion is
# u[k + n] = XOR over i of u[k + i]. n = 8 and n = 10 are the thesis' 255- and 1023-chip codes.
PRIMITIVE_TAPS: dict[int, tuple[int, ...]] = {
    4: (0, 1),              # x^4 + x + 1
    6: (0, 1),              # x^6 + x + 1
    8: (0, 2, 3, 4),        # x^8 + x^4 + x^3 + x^2 + 1
    10: (0, 3),             # x^10 + x^3 + 1
    12: (0, 1, 4, 6),       # x^12 + x^6 + x^4 + x + 1
}


def _check_n(n_bits: int) -> int:
    if isinstance(n_bits, bool) or not isinstance(n_bits, (int, np.integer)):
        raise ConfigError("n_bits", f"must be an integer, got {n_bits!r}")
    n = int(n_bits)
    if n not in PRIMITIVE_TAPS:
        lengths = ", ".join(f"{2**k - 1} (n={k})" for k in sorted(PRIMITIVE_TAPS))
        raise ConfigError("n_bits", f"small Kasami sets need an even n with a known primitive polynomial; "
                                    f"got n={n}; available lengths: {lengths}")
    return n


@cache
def _m_sequence(n: int) -> np.ndarray:
    taps = PRIMITIVE_TAPS[n]
    period = 2**n - 1
    u = np.zeros(period + n, dtype=np.uint8)
    u[n - 1] = 1  # seed u[0..n-1] = 0...01, the phase of the REFERENCES test vectors
    for k in range(period):
        bit = 0
        for i in taps:
            bit ^= u[k + i]
        u[k + n] = bit
    # Every non-zero n-bit state must occur once per period, else the polynomial is not primitive.
    weights = 1 << np.arange(n, dtype=np.int64)
    windows = np.lib.stride_tricks.sliding_window_view(u[: period + n - 1], n)[:period] @ weights
    if np.unique(windows).size != period:
        raise AssertionError(f"taps {taps} do not give an m-sequence of degree {n}")
    u = u[:period]
    u.setflags(write=False)
    return u


def m_sequence_bits(n_bits: int) -> np.ndarray:
    """The m-sequence u (0/1, uint8, length 2^n − 1) of the tabulated primitive polynomial.

    Examples
    --------
    >>> "".join(map(str, m_sequence_bits(8)[:16]))
    '0000000100011100'
    """
    return _m_sequence(_check_n(n_bits)).copy()


@cache
def _kasami_bits(n: int) -> np.ndarray:
    u = _m_sequence(n)
    period = u.size
    q = 2 ** (n // 2) + 1
    idx = np.arange(period)
    # w = u decimated by q. For some phases of u the decimation is identically 0 (the family
    # would collapse onto u); step the starting phase until w != 0.
    for start in range(period):
        w = u[(start + idx * q) % period]
        if w.any():
            break
    else:  # pragma: no cover - impossible for an m-sequence
        raise AssertionError("decimated sequence is identically zero for every phase")
    rows = [u]
    for m in range(2 ** (n // 2) - 1):
        rows.append(u ^ np.roll(w, -m))  # K(m)[k] = u[k] XOR w[k + m]
    out = np.array(rows, dtype=np.uint8)
    out.setflags(write=False)
    return out


def kasami_family_size(n_bits: int) -> int:
    """Number of sequences in the small Kasami set of degree n: 2^(n/2)."""
    return 2 ** (_check_n(n_bits) // 2)


def kasami_bits(n_bits: int, count: int | None = None) -> np.ndarray:
    """Small Kasami set in the 0/1 view, (K, 2^n − 1) uint8.

    Row 0 is K(−1) = u (the m-sequence); row m + 1 is K(m) = u XOR shift(w, m),
    ``shift(w, m)[k] = w[(k + m) mod N]``, m = 0 … 2^(n/2) − 2.
    """
    n = _check_n(n_bits)
    full = _kasami_bits(n)
    return full[: _check_count(count, full.shape[0], "count")].copy()


def _check_count(count, size: int, key: str) -> int:
    if count is None:
        return size
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 1 <= int(count) <= size:
        raise ConfigError(key, f"must be an integer in 1..{size} (the family size), got {count!r}")
    return int(count)


def kasami(n_bits: int, count: int | None = None) -> np.ndarray:
    """Small Kasami set as ±1 chips, (K, 2^n − 1) int8 (thesis §3.2).

    Parameters
    ----------
    n_bits : int
        Degree n of the primitive polynomial (even): 8 gives 255-chip codes, 10 gives 1023.
    count : int, optional
        Number of codes K (the first K of the family); default all 2^(n/2).

    Returns
    -------
    numpy.ndarray
        int8 ±1 with ``chip = (-1) ** bit`` (0 -> +1, 1 -> −1). Row 0 is the m-sequence u,
        row m + 1 is K(m) (see ``kasami_bits``). Periodic off-peak auto and all cross
        correlations take only the values {−1, −s, s − 2}, s = 2^(n/2) + 1.

    Examples
    --------
    >>> k = kasami(8)
    >>> k.shape, k.dtype.name
    ((16, 255), 'int8')
    """
    bits = kasami_bits(n_bits, count)
    return (1 - 2 * bits.astype(np.int8)).astype(np.int8)
