"""The one ``njit`` of the package's compiled kernels (:mod:`lps.pose._kernels`, :mod:`lps.acquisition._sim_kernels`)."""

from __future__ import annotations

import numba


def njit(*args, **kw):
    """``numba.njit`` with the on-disk cache where a cache directory can be written, else without: numba
    refuses ``cache=True`` (RuntimeError at decoration) when neither ``__pycache__`` nor the user-wide cache
    (``NUMBA_CACHE_DIR``) is writable; then each process compiles once at its first call."""
    def wrap(fn):
        try:
            return numba.njit(**kw)(fn)
        except RuntimeError:
            return numba.njit(**dict(kw, cache=False))(fn)

    return wrap(args[0]) if args and callable(args[0]) else wrap
