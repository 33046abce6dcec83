"""Per-frame sharing of the pose work that several methods of one frame repeat (issue 15).

Every method of a frame solves from the same (beacons, image points, covariances): the closed forms that
``ml`` and ``ml-level`` start from, the refinement of those starts, and the likelihood analysis behind the
honest covariance (:mod:`lps.pose.uncertainty`) depend on these and on the constraints only, not on which
method asked. Inside ``with frame_memo():`` (one frame, :class:`lps.pipeline.PoseStage`) they are computed
once and reused; outside it nothing is cached and every call computes afresh. The answers are the same:
a closed form is a deterministic function of its inputs, and a refinement or an analysis is reused only for
the same inputs (keys are the arrays' bytes).

Batching (issue 15). Every :func:`lps.pose.fast.lm_refine` inside a frame memo goes through
:func:`lm_rows`: each row (one start of one frame) is solved once and kept. In *collect* mode
(:func:`collect`, driven by :func:`lps.pose.batch.solve_frames`) a row that is not there yet is queued
and :class:`Deferred` raised: the solver of that method stops there, the queued rows of every method of
every frame waiting are solved in one vectorised call, and the methods are run again — each gets further,
until none defers. The last pass is the ordinary computation with every refinement already at hand, so the
answers are those of the methods run one by one (to the rounding of a different stack shape).
"""

from __future__ import annotations

import contextlib
import contextvars

import numpy as np

__all__ = ["Deferred", "collect", "frame_memo", "key_of", "lm_rows", "lookup", "shared_frame_fix", "store", "use"]

_MEMO: contextvars.ContextVar[dict | None] = contextvars.ContextVar("lps_pose_frame_memo", default=None)
_COLLECT: contextvars.ContextVar[list | None] = contextvars.ContextVar("lps_pose_collect", default=None)


class Deferred(Exception):
    """A refinement this pass needs is queued for the next batch (collect mode); not an error."""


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


@contextlib.contextmanager
def use(m: dict):
    """Make ``m`` (a frame's memo dict) the active frame memo."""
    token = _MEMO.set(m)
    try:
        yield m
    finally:
        _MEMO.reset(token)


@contextlib.contextmanager
def collect(requests: list):
    """Collect mode: :func:`lm_rows` queues missing rows on ``requests`` and raises :class:`Deferred`."""
    token = _COLLECT.set(requests)
    try:
        yield requests
    finally:
        _COLLECT.reset(token)


def collecting() -> bool:
    return _COLLECT.get() is not None


def _row_keys(b, p, W, t, R, A, h, its, tols, newton) -> list[tuple]:
    """One key per row: its points, weights, start, basis (bytes), aperture, budget, tolerance, Newton flag."""
    F = len(p)
    cols = []
    for x in (b, p, W, t, R, A):
        if x.strides[0] == 0:                       # broadcast: every row the same
            cols.append([np.ascontiguousarray(x[0]).tobytes()] * F)
        else:
            raw = np.ascontiguousarray(x).tobytes()
            n = len(raw) // F
            cols.append([raw[i * n:(i + 1) * n] for i in range(F)])
    return [("lm", cb, cp, cw, ct, cr, A.shape[1:], ca, h, int(i_), float(tl), newton)
            for cb, cp, cw, ct, cr, ca, i_, tl in zip(*cols, its.tolist(), tols.tolist())]


def lm_rows(beacons_m, image_points_mm, W, t0, R0, h_ap_mm, basis=None, max_iter=30, tol=1e-10, newton=True):
    """:func:`lps.pose.fast.lm_refine` through the active frame memo, row by row (module doc)."""
    from lps.pose.fast import _broadcast, _lm_refine

    m = _MEMO.get()
    b, p, Wb, t, R = _broadcast(beacons_m, image_points_mm, W, t0, R0)
    p = np.where(np.isfinite(p), p, 0.0)
    F = p.shape[0]
    A = np.broadcast_to(np.eye(6) if basis is None else np.asarray(basis, float),
                        (F, 6, 6 if basis is None else np.asarray(basis).shape[-1]))
    its = np.broadcast_to(np.asarray(max_iter, int), (F,))
    tols = np.broadcast_to(np.asarray(tol, float), (F,))
    h = float(h_ap_mm)
    keys = _row_keys(b, p, Wb, t, R, A, h, its, tols, bool(newton))
    got = [m.get(k) for k in keys]
    miss = [i for i, g in enumerate(got) if g is None]
    if miss:
        col = _COLLECT.get()
        if col is not None:
            for i in miss:
                col.append((m, keys[i], b[i], p[i], Wb[i], t[i], R[i], A[i], h, int(its[i]), float(tols[i]),
                            bool(newton)))
            raise Deferred(f"{len(miss)} refinement rows queued")
        mi = np.array(miss)
        ts, Rs, cs, cv = _lm_refine(b[mi], p[mi], Wb[mi], t[mi], R[mi], h, A[mi], its[mi], tols[mi], newton)
        for j, i in enumerate(miss):
            got[i] = m[keys[i]] = (ts[j], Rs[j], float(cs[j]), bool(cv[j]))
    return (np.array([g[0] for g in got]).reshape(F, 3), np.array([g[1] for g in got]).reshape(F, 3, 3),
            np.array([g[2] for g in got], float), np.array([g[3] for g in got], bool))


def run_requests(requests: list) -> int:
    """Solve queued rows (from any frames' memos) in one :func:`lps.pose.fast.lm_refine` call; returns the
    number of rows solved. Rows of different sizes share the stack: fewer beacons are padded with zero-weight
    points, smaller bases with zero columns (lps.pose.fast), grouped by the Newton flag."""
    from lps.pose.fast import _lm_refine

    uniq: dict = {}
    for r in requests:
        uniq.setdefault((id(r[0]), r[1]), r)
    rows = list(uniq.values())
    if not rows:
        return 0
    for newton in (True, False):
        grp = [r for r in rows if r[11] is newton]
        if not grp:
            continue
        for h in sorted({r[8] for r in grp}):
            g = [r for r in grp if r[8] == h]
            F, N = len(g), max(len(r[2]) for r in g)
            b = np.zeros((F, N, 3))
            p = np.zeros((F, N, 2))
            W = np.zeros((F, N, 2, 2))
            A = np.zeros((F, 6, 6))
            for i, r in enumerate(g):
                n = len(r[2])
                b[i, :n], p[i, :n], W[i, :n] = r[2], r[3], r[4]
                b[i, n:] = r[2][0]
                A[i, :, :r[7].shape[1]] = r[7]
            ts, Rs, cs, cv = _lm_refine(b, p, W, np.array([r[5] for r in g]), np.array([r[6] for r in g]), h, A,
                                        np.array([r[9] for r in g]), np.array([r[10] for r in g]), newton)
            for i, r in enumerate(g):
                r[0][r[1]] = (ts[i], Rs[i], float(cs[i]), bool(cv[i]))
    return len(rows)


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
    except Deferred:
        raise                       # not an answer: the next pass computes it
    except Exception as exc:
        store(key, (False, exc))
        raise
    store(key, (True, list(val) if isinstance(val, list) else val))
    return val


# A method's final result within a frame memo, by method name (PoseStage stores it for the trackers, below)
RESULT_TAG = "method-result"


def store_result(method: str, result):
    """Keep ``method``'s final result in the active frame memo (not in collect mode: a pass there may queue
    rows and return a provisional value); returns it."""
    if _MEMO.get() is not None and _COLLECT.get() is None:
        store((RESULT_TAG, method), result)
    return result


def result_of(method: str):
    """``method``'s final result stored this frame (:func:`store_result`), or None."""
    hit = lookup((RESULT_TAG, method))
    return None if hit is _MISSING else hit


def shared_frame_fix(result, prior):
    """``result`` (another method's ML fix of this frame, same points, noise and constraints) when it is the
    one ``lps.pose.solve(..., method="ml", prior=prior)`` gives, else None (issue 15: the tracker's update
    then solves it itself).

    The two solves differ only in the prior: one more start (refined to a minimum the closed-form starts
    reach too, ~1e-10 m apart) and the tie-break of :func:`lps.pose._result.choose`, which picks the tied
    candidate whose rotation is closest to the prior. So the fix is shared when it is ``ok`` with a
    covariance and either no tie was broken or its pose is the closest to ``prior`` of it and every
    alternative (a superset of the tied ones); an ``ambiguous`` fix (no prior) is not shared: a prior
    would have broken its tie.
    """
    from lps.pose._result import prior_pose, rotation_distance_rad

    if result is None or result.status != "ok" or result.covariance is None or result.R is None:
        return None
    if result.alternatives and "fit equally well" in (result.reason or ""):
        pp = prior_pose(prior)
        if pp is None:
            return None
        d = rotation_distance_rad(result.R, pp[1])
        if any(rotation_distance_rad(c.R, pp[1]) < d for c in result.alternatives):
            return None
    return result
