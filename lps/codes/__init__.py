"""Code families for the beacons: small Kasami sets and LS codes (thesis §3.2).

Chips are int8: ±1 for Kasami (0/1 bit b maps to ``(-1) ** b``: 0 -> +1, 1 -> −1), and
{−1, 0, +1} for LS codes (the 0s are the guard between the two complementary halves).

Examples
--------
>>> from lps.codes import code_family
>>> code_family("ls", 1151).shape
(4, 1151)
>>> code_family("kasami", 1023, count=4).shape
(4, 1023)
"""

from __future__ import annotations

import numpy as np

from lps.codes._kasami import PRIMITIVE_TAPS, kasami, kasami_bits, kasami_family_size, m_sequence_bits
from lps.codes._ls import LS_TABLE, golay_pair, ls_codes, ls_family, ls_guard_zeros, ls_ifw
from lps.errors import ConfigError

__all__ = [
    "FAMILIES",
    "code_family",
    "family_ifw",
    "family_lengths",
    "family_size",
    "golay_pair",
    "kasami",
    "kasami_bits",
    "kasami_family_size",
    "ls_codes",
    "ls_family",
    "ls_guard_zeros",
    "ls_ifw",
    "m_sequence_bits",
]

FAMILIES = ("kasami", "ls")


def family_lengths(family: str) -> tuple[int, ...]:
    """Code lengths available for ``family``."""
    fam = _family(family)
    if fam == "ls":
        return tuple(sorted(LS_TABLE))
    return tuple(2**n - 1 for n in sorted(PRIMITIVE_TAPS))


def _family(family) -> str:
    fam = str(family).strip().lower() if isinstance(family, str) else family
    if fam not in FAMILIES:
        raise ConfigError("family", f"unknown code family {family!r}; expected one of {', '.join(FAMILIES)}")
    return fam


def _kasami_bits_for(length) -> int:
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)):
        raise ConfigError("length", f"must be an integer, got {length!r}")
    for n in PRIMITIVE_TAPS:
        if 2**n - 1 == int(length):
            return n
    raise ConfigError("length", f"Kasami codes exist for lengths {list(family_lengths('kasami'))}, got {length}")


def family_size(family: str, length: int) -> int:
    """How many codes the family of ``length`` chips has (LS: 4; Kasami: 2^(n/2))."""
    fam = _family(family)
    if fam == "ls":
        return ls_codes(length).shape[0]
    return kasami_family_size(_kasami_bits_for(length))


def family_ifw(family: str, length: int) -> int | None:
    """Interference-free window half-width in chips (LS), or None for a family without one (Kasami)."""
    fam = _family(family)
    if fam == "ls":
        return ls_ifw(length)
    _kasami_bits_for(length)
    return None


def code_family(family: str, length: int, count: int = 4) -> np.ndarray:
    """The first ``count`` codes of a family, (count, length) int8.

    Parameters
    ----------
    family : {"kasami", "ls"}
    length : int
        Kasami: 2^n − 1 (255, 1023, ...); LS: 71, 287 or 1151.
    count : int
        Number of codes, 1 .. family size.

    Raises
    ------
    ConfigError
        Unknown family, a length the family does not have, or too many codes.
    """
    fam = _family(family)
    if fam == "ls":
        codes = ls_codes(length)
    else:
        codes = kasami(_kasami_bits_for(length))
    size = codes.shape[0]
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 1 <= int(count) <= size:
        raise ConfigError("count", f"the {fam} family of length {length} has {size} codes; got count={count!r}")
    return codes[: int(count)].copy()
