"""Per-frame sharing of the pose work that several methods of one frame repeat (issue 15).

Every method of a frame solves from the same (beacons, image points, covariances): the closed forms that
``ml`` and ``ml-level`` start from, the refinement of those starts, and the likelihood analysis behind the
honest covariance (:mod:`lps.pose.uncertainty`) depend on these and on the constraints only, not on which
method asked. Inside ``with frame_memo():`` (one frame, :class:`lps.pipeline.PoseStage`) they are computed
once and reused; outside it nothing is cached and every call computes afresh. The answers are the same:
a closed form is a deterministic function of its inputs, and a refinement or an analysis is reused only for
the same inputs (keys are the arrays' bytes).
"""

from __future__ import annotations

import contextlib
import contextvars

import numpy as np

__all__ = ["frame_memo", "key_of", "lookup", "store"]

_MEMO: contextvars.ContextVar[dict | None] = contextvars.ContextVar("lps_pose_frame_memo", default=None)


@contextlib.contextmanager
def frame_memo():
    """Share closed forms, refinements and likelihood analyses between the methods of one frame."""
    token = _MEMO.set({})
    try:
        yield
    finally:
        _MEMO.reset(token)


def active() -> bool:
    return _MEMO.get() is not None


def key_of(*parts) -> tuple:
    """A hashable key: arrays by dtype, shape and bytes, everything else as is."""
    out = []
    for x in parts:
        if isinstance(x, np.ndarray):
            a = np.ascontiguousarray(x)
            out.append((a.dtype.str, a.shape, a.tobytes()))
        else:
            out.append(x)
    return tuple(out)


_MISSING = object()


def lookup(key):
    """The stored value for ``key`` (``_MISSING`` when none, or no frame memo is active)."""
    m = _MEMO.get()
    if m is None:
        return _MISSING
    return m.get(key, _MISSING)


def store(key, value):
    m = _MEMO.get()
    if m is not None:
        m[key] = value
    return value


def cached(tag: str, fn, *args):
    """``fn(*args)`` memoised within the frame on (tag, args); exceptions are memoised too."""
    if _MEMO.get() is None:
        return fn(*args)
    key = key_of(tag, *args)
    hit = lookup(key)
    if hit is not _MISSING:
        ok, val = hit
        if not ok:
            raise val
        return list(val) if isinstance(val, list) else val
    try:
        val = fn(*args)
    except Exception as exc:
        store(key, (False, exc))
        raise
    store(key, (True, list(val) if isinstance(val, list) else val))
    return val
