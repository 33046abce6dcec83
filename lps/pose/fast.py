"""Fast maximum-likelihood pose: vectorised Levenberg-Marquardt with analytic Jacobians (thesis §4.3.2).

Minimises, for every frame f of a stack at once, the Mahalanobis reprojection cost

    c_f(t, R) = sum_i e_fi.T W_fi e_fi,    e_fi = p_fi - p_hat_i(t, R),    p_hat = -h_ap (X/Z, Y/Z),
    (X, Y, Z) = R.T (b_i - t)                                                     (lps.conventions)

over the pose increment ``delta = (dt, dw)``: ``t <- t + dt``, ``R <- R Exp(dw)`` (a rotation-vector
increment in the receiver frame, so there is no gimbal lock). The Jacobian is analytic:
``de/dq = h_ap / Z [[1, 0, -X/Z], [0, 1, -Y/Z]]``, ``dq/dt = -R.T``, ``dq/dw = [q]x``.

Constraints and profiles are a basis of the allowed increments, ``delta = A a`` (``A``: 6 x k): a level
receiver (alpha = beta = 0, ``R = Rz(gamma)``) allows ``dw`` about body z only, a known height drops ``dt_z``,
and a profile (:mod:`lps.pose.uncertainty`) keeps a position subspace fixed.

Each frame keeps its own damping ``lambda`` (accepted step: lambda / 10, rejected: x 10 and the step is
retried next iteration) and stops when its step is below ``tol`` (1e-10 m / rad by default); the budget is
``max_iter`` iterations (a start in the right basin converges quadratically in 4-8). Missing beacons are
rows with zero weight (``W = 0``) — so frames with different beacon counts share one stack.

The answers equal those of the reference solver :func:`lps.pose.ml.refine` (``scipy.optimize.least_squares``
to 1e-15) to ~1e-9 m (tests/test_pose_fast.py); it costs tens of microseconds per frame when batched.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["BASIS_6DOF", "basis_for", "batch_cost", "exp_so3", "lm_refine"]

BASIS_6DOF = np.eye(6)
# "numba": the compiled kernels (lps.pose._kernels); "numpy": the reference implementation (the same answers,
# tests/test_pose_kernels.py); the environment variable LPS_POSE_BACKEND chooses at start
BACKEND = os.environ.get("LPS_POSE_BACKEND", "numba")
if BACKEND not in ("numba", "numpy"):
    from lps.errors import ConfigError

    raise ConfigError("LPS_POSE_BACKEND", f"expected 'numba' or 'numpy', got {BACKEND!r}")
_Z_MIN = 1e-9


_KERNELS = None


def _compiled():
    """:mod:`lps.pose._kernels`, imported on first use (numba is not loaded by ``import lps.pose``)."""
    global _KERNELS
    if _KERNELS is None:
        from lps.pose import _kernels

        _KERNELS = _kernels
    return _KERNELS


def basis_for(level: bool = False, z_fixed: bool = False) -> np.ndarray:
    """(6, k) basis of the allowed increments (dt_x, dt_y, dt_z, dw_x, dw_y, dw_z)."""
    keep = [0, 1] + ([] if z_fixed else [2]) + ([5] if level else [3, 4, 5])
    return np.eye(6)[:, keep]


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a stack of rotation vectors (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, float)
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _residuals(b, p, t, R, h):
    """q (F, N, 3), e (F, N, 2) and the front mask (F, N) for poses t (F, 3), R (F, 3, 3)."""
    q = np.einsum("fnk,fkj->fnj", b - t[:, None, :], R)  # rows R.T (b - t)
    Z = q[..., 2]
    front = Z > _Z_MIN
    Zs = np.where(front, Z, _Z_MIN)
    e = p + h * q[..., :2] / Zs[..., None]
    return q, Zs, e, front


def batch_cost(b, p, W, t, R, h, backend: str | None = None):
    """Cost (F,) of poses t (F, 3), R (F, 3, 3); inf where a weighted beacon is behind the receiver."""
    if (backend or BACKEND) == "numpy":
        return _batch_cost_numpy(b, p, W, t, R, h)
    _kernels = _compiled()
    p = np.asarray(p, float)
    F, N = p.shape[:2]
    return _kernels.cost_batch(_writable(_lead(b, F, (N, 3))), _writable(p), _writable(_lead(W, F, (N, 2, 2))),
                               _writable(np.broadcast_to(np.asarray(t, float), (F, 3))),
                               _writable(np.broadcast_to(np.asarray(R, float), (F, 3, 3))), float(h))


def _writable(x) -> np.ndarray:
    """``x`` C-contiguous and writeable: numba compiles a kernel once per argument layout *and* read-only
    flag, so read-only inputs (memoised arrays, broadcast views) would compile four more ``cost_batch``
    variants mid-run (~7 s of a pose service's CPU on its first frames), which ``lps.pose.warm_up`` does not."""
    x = np.ascontiguousarray(x, dtype=float)
    return x if x.flags.writeable else x.copy()


def _batch_cost_numpy(b, p, W, t, R, h):
    """The numpy reference of :func:`batch_cost`."""
    _, _, e, front = _residuals(b, p, t, R, h)
    c = np.einsum("fna,fnab,fnb->f", e, W, e)
    used = np.any(W.reshape(W.shape[:2] + (4,)) != 0, axis=-1)
    return np.where(np.all(front | ~used, axis=1), c, np.inf)


def _cost(b, p, W, t, R, h, used):
    """:func:`batch_cost` with the weighted-point mask given (the same numbers, fewer operations)."""
    q = (b - t[:, None, :]) @ R
    Z = q[..., 2]
    front = Z > _Z_MIN
    iz = 1.0 / np.where(front, Z, _Z_MIN)
    e0, e1 = p[..., 0] + h * q[..., 0] * iz, p[..., 1] + h * q[..., 1] * iz
    c = np.sum(e0 * (W[..., 0, 0] * e0 + W[..., 0, 1] * e1) + e1 * (W[..., 1, 0] * e0 + W[..., 1, 1] * e1), axis=1)
    return np.where(np.all(front | ~used, axis=1), c, np.inf)


def jacobian(b, p, t, R, h, We=None, W=None):
    """Residuals e (F, N, 2) and their Jacobian de/d(dt, dw) (F, N, 2, 6) at (t, R).

    With ``We`` (F, N, 2) = W e given, also the residual-curvature term of the Hessian (F, 6, 6),
    ``sum_i sum_a We_ia d2e_ia`` in the local chart ``q(dt, w) = Exp(-w) (q0 - R.T dt)``, with
    ``d2e_a = Jq.T d2e_a/dq2 Jq + sum_m de_a/dq_m d2q_m`` (tests/test_pose_fast.py checks it).
    With ``W`` (F, N, 2, 2) given instead, ``We = W e`` is formed here (one pass, the same numbers) and
    (e, J, C, We) is returned.
    """
    q, Z, e, _ = _residuals(b, p, t, R, h)
    ret_we = W is not None
    if ret_we:
        We = np.einsum("fnab,fnb->fna", W, e)
    F, N = q.shape[:2]
    X, Y = q[..., 0], q[..., 1]
    dedq = np.zeros((F, N, 2, 3))
    g = h / Z
    dedq[..., 0, 0] = g
    dedq[..., 1, 1] = g
    dedq[..., 0, 2] = -g * X / Z
    dedq[..., 1, 2] = -g * Y / Z
    dq = np.zeros((F, N, 3, 6))
    dq[..., :3] = -np.swapaxes(R, 1, 2)[:, None]
    # [q]x = [[0, -Z, Y], [Z, 0, -X], [-Y, X, 0]]
    dq[..., 0, 4], dq[..., 0, 5] = -Z, Y
    dq[..., 1, 3], dq[..., 1, 5] = Z, -X
    dq[..., 2, 3], dq[..., 2, 4] = -Y, X
    J = dedq @ dq
    if We is None:
        return e, J
    C = _curvature(q, Z, X, Y, We, dedq, dq, R, h)
    return (e, J, C, We) if ret_we else (e, J, C)


def _curvature(q, Z, X, Y, We, dedq, dq, R, h):
    """The residual-curvature term of :func:`jacobian` (F, 6, 6)."""
    F, N = q.shape[:2]
    # d2/dq2 of e_a = h q_a / Z, contracted with We: only the (a, Z) and (Z, Z) entries
    wa = We / Z[..., None] ** 2                                   # (F, N, 2)
    M = np.zeros((F, N, 3, 3))
    M[..., 0, 2] = M[..., 2, 0] = -h * wa[..., 0]
    M[..., 1, 2] = M[..., 2, 1] = -h * wa[..., 1]
    M[..., 2, 2] = 2.0 * h * (wa[..., 0] * X + wa[..., 1] * Y) / Z
    C = np.sum(np.swapaxes(dq, 2, 3) @ M @ dq, axis=1)
    # second derivatives of q contracted with v = We . de/dq: t-w block v . (e_j x R.T e_k),
    # w-w block v . sym(e_i x (e_j x q)) = sym(q v.T) - (q . v) I ... written out below
    v = np.einsum("fna,fnam->fnm", We, dedq)                      # (F, N, 3)
    vs = np.sum(v, axis=1)                                        # (F, 3)
    # v . (e_j x r_k) = e_j . (r_k x v): with r_k = R.T e_k, sum over points first
    a, w = R, vs[:, None, :]                                      # (F, k, j) = r_k x v, written out
    tw = np.stack([a[..., 1] * w[..., 2] - a[..., 2] * w[..., 1], a[..., 2] * w[..., 0] - a[..., 0] * w[..., 2],
                   a[..., 0] * w[..., 1] - a[..., 1] * w[..., 0]], axis=-1)
    # v . (e_i x (e_j x q)) = v . (e_j (e_i . q) - q (e_i . e_j)) = v_j q_i - (v . q) delta_ij
    qv = np.einsum("fni,fnj->fij", q, v)                          # sum_n q_i v_j
    ww = qv - np.einsum("fii->f", qv)[:, None, None] * np.eye(3)
    ww = 0.5 * (ww + np.swapaxes(ww, 1, 2))
    C[:, :3, 3:] += tw
    C[:, 3:, :3] += np.swapaxes(tw, 1, 2)
    C[:, 3:, 3:] += ww
    return C


def _normal_equations(b, p, W, t, R, h, A, newton: bool, used):
    """Gauss-Newton ``H = J.T W J``, gradient ``g = J.T W e`` and the residual-curvature term ``A.T C A`` over
    the basis ``A`` (F, 6, k), written out per point (the same quantities as :func:`jacobian`, which is the
    reference: tests/test_pose_fast.py), plus the cost at (t, R); (H, g, Cc or None, cost)."""
    q = (b - t[:, None, :]) @ R                                   # rows R.T (b - t)
    X, Y, Z = q[..., 0], q[..., 1], q[..., 2]
    front = Z > _Z_MIN
    iz = 1.0 / np.where(front, Z, _Z_MIN)
    u, v = X * iz, Y * iz
    gz = h * iz
    e0, e1 = p[..., 0] + h * u, p[..., 1] + h * v
    W00, W01, W10, W11 = W[..., 0, 0], W[..., 0, 1], W[..., 1, 0], W[..., 1, 1]
    we0, we1 = W00 * e0 + W01 * e1, W10 * e0 + W11 * e1
    cost = np.sum(e0 * we0 + e1 * we1, axis=1)
    cost = np.where(np.all(front | ~used, axis=1), cost, np.inf)
    # de/d(dt, dw) (F, N, 6) per image axis: translation -gz (R[:, a] - u_a R[:, 2]), rotation from [q]x
    Rc0, Rc1, Rc2 = R[:, None, :, 0], R[:, None, :, 1], R[:, None, :, 2]
    F, N = X.shape
    J0 = np.empty((F, N, 6))
    J1 = np.empty((F, N, 6))
    J0[..., :3] = -gz[..., None] * (Rc0 - u[..., None] * Rc2)
    J1[..., :3] = -gz[..., None] * (Rc1 - v[..., None] * Rc2)
    J0[..., 3], J0[..., 4], J0[..., 5] = gz * u * Y, -gz * (Z + u * X), gz * Y
    J1[..., 3], J1[..., 4], J1[..., 5] = gz * (Z + v * Y), -gz * v * X, -gz * X
    J0 = J0 @ A                                                   # (F, N, k)
    J1 = J1 @ A
    WJ0, WJ1 = W00[..., None] * J0 + W01[..., None] * J1, W10[..., None] * J0 + W11[..., None] * J1
    J2 = np.concatenate([J0, J1], axis=1)
    H = np.swapaxes(J2, 1, 2) @ np.concatenate([WJ0, WJ1], axis=1)
    g = np.einsum("fnk,fn->fk", WJ0, e0) + np.einsum("fnk,fn->fk", WJ1, e1)
    if not newton:
        return H, g, None, cost
    # residual curvature (lps.pose.fast.jacobian's _curvature), sum_n dq.T M dq with M of e_a = h q_a / Z
    # contracted with W e: M = m0 (e0 e2' + e2 e0') + m1 (e1 e2' + e2 e1') + m2 e2 e2'; the dq rows r_i are
    # (-R[:, i], [q]x row i), so the sum is S.T r2 + r2.T S with S = m0 r0 + m1 r1 + m2 r2 / 2
    wa0, wa1 = we0 * iz * iz, we1 * iz * iz
    m0, m1 = -h * wa0, -h * wa1
    m2h = h * (wa0 * X + wa1 * Y) * iz                            # m2 / 2
    r2 = np.empty((F, N, 6))
    r2[..., :3] = -Rc2
    r2[..., 3], r2[..., 4], r2[..., 5] = -Y, X, 0.0
    Sv = np.empty((F, N, 6))
    Sv[..., :3] = -(m0[..., None] * Rc0 + m1[..., None] * Rc1 + m2h[..., None] * Rc2)
    Sv[..., 3] = m1 * Z - m2h * Y
    Sv[..., 4] = -m0 * Z + m2h * X
    Sv[..., 5] = m0 * Y - m1 * X
    S2 = np.swapaxes(Sv, 1, 2) @ r2                               # (F, 6, 6)
    C = S2 + np.swapaxes(S2, 1, 2)
    # second derivatives of q contracted with vq = W e . de/dq (as in _curvature)
    vq0, vq1 = we0 * gz, we1 * gz
    vq2 = -(we0 * u + we1 * v) * gz
    vs = np.stack([vq0.sum(axis=1), vq1.sum(axis=1), vq2.sum(axis=1)], axis=-1)   # (F, 3)
    a, w = R, vs[:, None, :]
    tw = np.stack([a[..., 1] * w[..., 2] - a[..., 2] * w[..., 1], a[..., 2] * w[..., 0] - a[..., 0] * w[..., 2],
                   a[..., 0] * w[..., 1] - a[..., 1] * w[..., 0]], axis=-1)
    qv = np.swapaxes(q, 1, 2) @ np.stack([vq0, vq1, vq2], axis=-1)
    ww = qv - (qv[:, 0, 0] + qv[:, 1, 1] + qv[:, 2, 2])[:, None, None] * np.eye(3)
    ww = 0.5 * (ww + np.swapaxes(ww, 1, 2))
    C[:, :3, 3:] += tw
    C[:, 3:, :3] += np.swapaxes(tw, 1, 2)
    C[:, 3:, 3:] += ww
    return H, g, np.swapaxes(A, 1, 2) @ C @ A, cost


def _broadcast(b, p, W, t0, R0):
    p = np.asarray(p, float)
    if p.ndim == 2:
        p = p[None]
    F, N = p.shape[:2]
    b = np.broadcast_to(np.asarray(b, float), (F, N, 3))
    W = np.broadcast_to(np.asarray(W, float), (F, N, 2, 2))
    t0 = np.broadcast_to(np.asarray(t0, float), (F, 3)).copy()
    R0 = np.broadcast_to(np.asarray(R0, float), (F, 3, 3)).copy()
    return b, p, W, t0, R0


def lm_refine(beacons_m, image_points_mm, W, t0, R0, h_ap_mm: float, basis=None, max_iter: int = 30,
              tol: float = 1e-10, newton: bool = True):
    """Levenberg-Marquardt of a stack of frames (module doc).

    Parameters
    ----------
    beacons_m : (N, 3) or (F, N, 3).
    image_points_mm : (F, N, 2) (or (N, 2)); rows with zero weight are ignored (put 0, not NaN, there).
    W : (F, N, 2, 2) or (N, 2, 2) inverse image-point covariances (mm^-2); zero for missing points.
    t0, R0 : (F, 3), (F, 3, 3) starting poses.
    basis : (6, k) or (F, 6, k) basis of the allowed increments (:func:`basis_for`); default 6-DoF. A
        column of zeros is an increment that is not allowed (so bases of different sizes share a stack).
    max_iter, tol : iteration budget and step tolerance (m, rad); scalars or one per frame (F,).

    Returns
    -------
    t (F, 3), R (F, 3, 3), cost (F,), converged (F,) bool.

    Within a frame memo (:mod:`lps.pose.memo`) every frame row is solved once per frame: a row already
    solved (same points, weights, start, basis, budget) is reused, and in the memo's collect mode the
    missing rows are queued for one batch over every method and receiver (:func:`lps.pose.memo.lm_rows`).
    A row's answer does not depend on the other rows of its stack.
    """
    from lps.pose import memo

    if memo.active():
        return memo.lm_rows(beacons_m, image_points_mm, W, t0, R0, h_ap_mm, basis, max_iter, tol, newton)
    return _lm_refine(beacons_m, image_points_mm, W, t0, R0, h_ap_mm, basis, max_iter, tol, newton)


def _lm_refine(beacons_m, image_points_mm, W, t0, R0, h_ap_mm: float, basis=None, max_iter=30, tol=1e-10,
               newton: bool = True, backend: str | None = None):
    """:func:`lm_refine` itself (no memo); ``backend`` "numba" (compiled, :mod:`lps.pose._kernels`, default
    :data:`BACKEND`) or "numpy" (the reference, the same decisions frame by frame)."""
    if (backend or BACKEND) == "numpy":
        return _lm_refine_numpy(beacons_m, image_points_mm, W, t0, R0, h_ap_mm, basis, max_iter, tol, newton)
    _kernels = _compiled()
    p = np.asarray(image_points_mm, float)
    if p.ndim == 2:
        p = p[None]
    F, N = p.shape[:2]
    p = _lead(p, F, (N, 2))
    if not np.isfinite(p).all():
        p = np.where(np.isfinite(p), p, 0.0)
    b = _lead(beacons_m, F, (N, 3))
    W = _lead(W, F, (N, 2, 2))
    t = np.empty((F, 3))
    t[:] = t0
    R = np.empty((F, 3, 3))
    R[:] = R0
    A = _lead(BASIS_6DOF if basis is None else basis, F, None)
    budget = np.empty(F, np.int64)
    budget[:] = max_iter
    tols = np.empty(F)
    tols[:] = tol
    cost, conv = _kernels.lm_batch(b, p, W, t, R, float(h_ap_mm), A, budget, tols, bool(newton))
    return t, R, cost, conv


def _lead(x, F: int, tail):
    """``x`` as a C-contiguous float array with a leading frame dimension of 1 or F (no broadcast copy)."""
    x = np.asarray(x, float)
    if x.ndim == (2 if tail is None else len(tail)):
        x = x[None]
    elif x.shape[0] not in (1, F):
        raise ValueError(f"leading dimension {x.shape[0]} is neither 1 nor {F}")
    elif F > 1 and x.strides[0] == 0:
        x = x[:1]   # a broadcast stack: one row serves every frame
    return x if x.flags.c_contiguous else np.ascontiguousarray(x)


def _lm_refine_numpy(beacons_m, image_points_mm, W, t0, R0, h_ap_mm: float, basis=None, max_iter=30, tol=1e-10,
                     newton: bool = True):
    """The numpy reference of :func:`_lm_refine` (vectorised over frames)."""
    b, p, W, t, R = _broadcast(beacons_m, image_points_mm, W, t0, R0)
    p = np.where(np.isfinite(p), p, 0.0)
    F = p.shape[0]
    A = np.broadcast_to(BASIS_6DOF if basis is None else np.asarray(basis, float),
                        (F, 6, (6 if basis is None else np.asarray(basis).shape[-1])))
    k = A.shape[2]
    h = float(h_ap_mm)
    budget = np.broadcast_to(np.asarray(max_iter, int), (F,))
    tols = np.broadcast_to(np.asarray(tol, float), (F,))
    null = ~np.any(A != 0, axis=1)                # (F, k) columns that allow no increment
    has_null = bool(np.any(null))
    used = np.any(W.reshape(W.shape[:2] + (4,)) != 0, axis=-1)
    cost = _cost(b, p, W, t, R, h, used)
    lam = np.full(F, 1e-3)
    done = ~np.isfinite(cost)
    conv = np.zeros(F, bool)
    eye = np.eye(k)
    for it in range(int(np.max(budget)) if F else 0):
        done |= budget <= it
        act = np.flatnonzero(~done)
        if len(act) == 0:
            break
        ba, pa, Wa, ta, Ra, Aa = b[act], p[act], W[act], t[act], R[act], A[act]
        H, g, Cc, _ = _normal_equations(ba, pa, Wa, ta, Ra, h, Aa, newton, used[act])
        if has_null:
            nl = null[act]
        if newton:
            # add the residual-curvature term where the Hessian stays positive definite (the flat
            # tilt/position valley makes plain Gauss-Newton converge only linearly there)
            Hn = H + Cc
            sc = np.max(np.abs(np.einsum("fii->fi", H)), axis=1)
            # a disallowed increment (zero column) is decoupled: a unit of the scale there changes no
            # eigenvalue that decides (the others are at most the largest diagonal element)
            Hc = Hn + (nl * sc[:, None])[:, :, None] * eye if has_null else Hn
            pd = np.linalg.eigvalsh(Hc)[:, 0] > 1e-12 * sc
            H = np.where(pd[:, None, None], Hn, H)
        D = np.einsum("fii->fi", H)
        if has_null:
            Dm = np.max(np.where(nl, -np.inf, D), axis=1, keepdims=True)
            Hd = (H + (lam[act, None] * np.maximum(D, 1e-12 * Dm))[:, :, None] * eye
                  + (nl * Dm)[:, :, None] * eye)
        else:
            Hd = H + (lam[act, None] * np.maximum(D, 1e-12 * np.max(D, axis=1, keepdims=True)))[:, :, None] * eye
        try:
            da = -np.linalg.solve(Hd, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            da = -np.stack([np.linalg.lstsq(M, v, rcond=None)[0] for M, v in zip(Hd, g)])
        d = np.einsum("fij,fj->fi", Aa, da)
        t_new = ta + d[:, :3]
        R_new = Ra @ exp_so3(d[:, 3:])
        c_new = _cost(ba, pa, Wa, t_new, R_new, h, used[act])
        better = np.isfinite(c_new) & (c_new <= cost[act])
        ia = act[better]
        t[ia], R[ia], cost[ia] = t_new[better], R_new[better], c_new[better]
        lam[ia] = np.maximum(lam[ia] / 10.0, 1e-12)
        lam[act[~better]] *= 10.0
        step = np.max(np.abs(d), axis=1)
        small = step <= tols[act]
        fin = better & small
        # a rejected step that is already below tolerance: the minimum is reached to round-off
        fin |= ~better & small
        fin |= lam[act] > 1e12
        conv[act[fin & (lam[act] <= 1e12)]] = True
        done[act[fin]] = True
    return t, R, cost, conv


def information(beacons_m, W, t, R, h_ap_mm: float, basis=None) -> np.ndarray:
    """Gauss-Newton information ``J.T W J`` over the increments (F, k, k) at poses t (F, 3), R (F, 3, 3)."""
    t = np.atleast_2d(np.asarray(t, float))
    F = t.shape[0]
    R = np.broadcast_to(np.asarray(R, float), (F, 3, 3))
    W = np.asarray(W, float)
    N = W.shape[-3]
    b = np.broadcast_to(np.asarray(beacons_m, float), (F, N, 3))
    W = np.broadcast_to(W, (F, N, 2, 2))
    _, Je = jacobian(b, np.zeros((F, N, 2)), t, R, float(h_ap_mm))
    if basis is not None:
        Je = Je @ np.broadcast_to(np.asarray(basis, float), (F, 6, np.asarray(basis).shape[-1]))[:, None]
    return np.einsum("fnai,fnab,fnbj->fij", Je, W, Je)
