"""Loosely Synchronous (LS) codes (thesis §3.2; construction in REFERENCES §1).

Construction
------------
1. Golay complementary pair (c, s) of length N0 (a power of two): from a = b = [1], repeat
   a <- [a, b], b <- [a, -b].
2. Its mate (c~, s~) = (reverse(s), -reverse(c)): the cross-correlation sums of the two pairs are
   zero at every lag.
3. For each base pair and each row h_k of a Sylvester Hadamard matrix of order P:
   C = h_k ⊗ c, S = h_k ⊗ s (blocks ±c concatenated, *not* interleaved).
4. Code = [C, zeros(W), S]: 2P codes of 2·P·N0 + W chips.

Every aperiodic auto-correlation (τ != 0) and every cross-correlation is exactly zero for
|τ| <= min(W, N0 − 1), the interference-free window (IFW). The thesis' codes are P = 2 with
N0 = 16, 64, 256 and W = N0/2 − 1: lengths 71, 287, 1151 and IFW ±7, ±31, ±127.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.linalg

from lps.errors import ConfigError

__all__ = ["LS_TABLE", "golay_pair", "ls_codes", "ls_family", "ls_guard_zeros", "ls_ifw"]

# length -> (N0, P, W): the thesis' three LS families (4 codes each).
LS_TABLE: dict[int, tuple[int, int, int]] = {
    71: (16, 2, 7),
    287: (64, 2, 31),
    1151: (256, 2, 127),
}


def _power_of_two(value, key: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(key, f"must be an integer power of two, got {value!r}")
    v = int(value)
    if v < minimum or v & (v - 1):
        raise ConfigError(key, f"must be a power of two >= {minimum}, got {v}")
    return v


def golay_pair(base_length: int) -> tuple[np.ndarray, np.ndarray]:
    """Golay complementary pair (c, s) of ``base_length`` (a power of two) chips, int8 ±1.

    Their aperiodic auto-correlations sum to 2·N0 at lag 0 and to 0 at every other lag.

    Examples
    --------
    >>> c, s = golay_pair(4)
    >>> c.tolist(), s.tolist()
    ([1, 1, 1, -1], [1, 1, -1, 1])
    """
    n0 = _power_of_two(base_length, "base_length")
    a = np.ones(1, dtype=np.int8)
    b = np.ones(1, dtype=np.int8)
    while a.size < n0:
        a, b = np.concatenate([a, b]), np.concatenate([a, -b])
    return a, b


@cache
def _ls_family(n0: int, p: int, w: int) -> np.ndarray:
    c, s = golay_pair(n0)
    mate = (s[::-1].copy(), -c[::-1])
    h = scipy.linalg.hadamard(p).astype(np.int8)
    guard = np.zeros(w, dtype=np.int8)
    rows = []
    for cb, sb in ((c, s), mate):
        for hk in h:
            rows.append(np.concatenate([np.kron(hk, cb), guard, np.kron(hk, sb)]))
    out = np.array(rows, dtype=np.int8)
    out.setflags(write=False)
    return out


def ls_family(base_length: int, hadamard_order: int = 2, guard_zeros: int | None = None) -> np.ndarray:
    """General LS family, (2P, 2·P·N0 + W) int8 in {−1, 0, +1}.

    Parameters
    ----------
    base_length : int
        N0, length of the Golay pair (power of two).
    hadamard_order : int
        P, order of the Sylvester Hadamard matrix (power of two); the family has 2P codes.
    guard_zeros : int, optional
        W, the zeros between the two halves; default N0/2 − 1 (the thesis' choice). The IFW is
        ``min(W, N0 − 1)`` (Fig. 3.12 varies W from 1 to 127 for N0 = 256).

    Examples
    --------
    >>> ls_family(16).shape
    (4, 71)
    """
    n0 = _power_of_two(base_length, "base_length", minimum=2)
    p = _power_of_two(hadamard_order, "hadamard_order")
    w = n0 // 2 - 1 if guard_zeros is None else guard_zeros
    if isinstance(w, bool) or not isinstance(w, (int, np.integer)) or int(w) < 0:
        raise ConfigError("guard_zeros", f"must be an integer >= 0, got {guard_zeros!r}")
    return _ls_family(n0, p, int(w)).copy()


def _lookup(length) -> tuple[int, int, int]:
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or int(length) not in LS_TABLE:
        raise ConfigError("length", f"LS codes exist for lengths {sorted(LS_TABLE)}, got {length!r}")
    return LS_TABLE[int(length)]


def ls_codes(length: int) -> np.ndarray:
    """The thesis' LS family of ``length`` chips (71, 287 or 1151): (4, length) int8 in {−1, 0, +1}.

    Row order: (c, s) with h_0, (c, s) with h_1, mate with h_0, mate with h_1. The W guard
    zeros sit in the middle (chips 2·N0 … 2·N0 + W − 1).

    Examples
    --------
    >>> codes = ls_codes(1151)
    >>> codes.shape, int((codes == 0).sum(axis=1)[0])
    ((4, 1151), 127)
    """
    n0, p, w = _lookup(length)
    return _ls_family(n0, p, w).copy()


def ls_ifw(length: int) -> int:
    """Interference-free window half-width of the LS family of ``length`` chips: 7, 31 or 127.

    Examples
    --------
    >>> ls_ifw(287)
    31
    """
    n0, _, w = _lookup(length)
    return min(w, n0 - 1)


def ls_guard_zeros(length: int) -> int:
    """W, the number of guard zeros in the middle of the LS code of ``length`` chips."""
    return _lookup(length)[2]
