"""Compiled kernels of the fast pose solver (numba, ``@njit(cache=True)``): the numbers of :mod:`lps.pose.fast`.

The numpy implementation in :mod:`lps.pose.fast` (``backend="numpy"``) is the reference; these kernels compute
the same quantities frame by frame with scalar loops (no temporaries), which is what removes the numpy
overhead on 4-8 point frames (issue 15, item 2). The model (thesis §4.3.2, the aperture's pinhole projection,
:mod:`lps.conventions`):

    (X, Y, Z) = R.T (b_i - t),    e_i = p_i + h (X/Z, Y/Z),    c = sum_i e_i.T W_i e_i

with the increment ``t <- t + dt``, ``R <- R Exp(dw)`` over a basis ``A`` (6 x k) of the allowed increments.
Every array argument that may be shared by all frames has a leading dimension of 1 or F (``b``, ``W``, ``A``),
so a broadcast costs no copy. ``tests/test_pose_kernels.py`` checks the kernels against the reference.

Compilation happens on the first call and is cached in ``__pycache__`` (or ``NUMBA_CACHE_DIR``);
:func:`lps.pose.warm_up` triggers it at a service's start.
"""

from __future__ import annotations

import math

import numpy as np

from lps._numba import njit

Z_MIN = 1e-9


@njit(cache=True, inline="always")
def _row(i, n):
    return i if n > 1 else 0


@njit(cache=True)
def exp_so3_into(w0, w1, w2, out):
    """Rodrigues' formula (:func:`lps.pose.fast.exp_so3`) of one rotation vector into ``out`` (3, 3)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    if th < 1e-6:
        a = 1.0 - th2 / 6.0
        bb = 0.5 - th2 / 24.0
    else:
        a = math.sin(th) / th
        bb = (1.0 - math.cos(th)) / (th * th)
    # K = [[0, -w2, w1], [w2, 0, -w0], [-w1, w0, 0]]; K @ K = w w.T - th2 I
    out[0, 0] = 1.0 + bb * (w0 * w0 - th2)
    out[1, 1] = 1.0 + bb * (w1 * w1 - th2)
    out[2, 2] = 1.0 + bb * (w2 * w2 - th2)
    out[0, 1] = -a * w2 + bb * w0 * w1
    out[1, 0] = a * w2 + bb * w0 * w1
    out[0, 2] = a * w1 + bb * w0 * w2
    out[2, 0] = -a * w1 + bb * w0 * w2
    out[1, 2] = -a * w0 + bb * w1 * w2
    out[2, 1] = a * w0 + bb * w1 * w2


@njit(cache=True)
def exp_so3_batch(w):
    """(F, 3) rotation vectors -> (F, 3, 3) rotations."""
    F = w.shape[0]
    out = np.empty((F, 3, 3))
    for f in range(F):
        exp_so3_into(w[f, 0], w[f, 1], w[f, 2], out[f])
    return out


@njit(cache=True)
def _cost1(b, p, W, t, R, h, used):
    """Cost of one frame (inf where a weighted beacon is behind the receiver); b (N, 3), W (N, 2, 2)."""
    c = 0.0
    ok = True
    for i in range(p.shape[0]):
        d0, d1, d2 = b[i, 0] - t[0], b[i, 1] - t[1], b[i, 2] - t[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        front = Z > Z_MIN
        if not front and used[i]:
            ok = False
        iz = 1.0 / (Z if front else Z_MIN)
        e0 = p[i, 0] + h * X * iz
        e1 = p[i, 1] + h * Y * iz
        c += e0 * (W[i, 0, 0] * e0 + W[i, 0, 1] * e1) + e1 * (W[i, 1, 0] * e0 + W[i, 1, 1] * e1)
    return c if ok else np.inf


@njit(cache=True)
def used_mask(W):
    """(F, N) True where a point carries weight."""
    F, N = W.shape[0], W.shape[1]
    out = np.zeros((F, N), np.bool_)
    for f in range(F):
        for i in range(N):
            out[f, i] = W[f, i, 0, 0] != 0 or W[f, i, 0, 1] != 0 or W[f, i, 1, 0] != 0 or W[f, i, 1, 1] != 0
    return out


@njit(cache=True)
def cost_batch(b, p, W, t, R, h):
    """:func:`lps.pose.fast.batch_cost`: (F,) costs; b (1|F, N, 3), p (F, N, 2), W (1|F, N, 2, 2)."""
    F = t.shape[0]
    used = used_mask(W)
    out = np.empty(F)
    for f in range(F):
        out[f] = _cost1(b[_row(f, b.shape[0])], p[_row(f, p.shape[0])], W[_row(f, W.shape[0])], t[f], R[f], h, used[_row(f, W.shape[0])])
    return out


@njit(cache=True)
def _normal1(b, p, W, t, R, h, A, newton, H, g, Cc, J0, J1, C6):
    """Gauss-Newton H = J.T W J (k, k), g = J.T W e (k) and the residual curvature A.T C A (k, k) of one frame
    (:func:`lps.pose.fast._normal_equations`, written out per point). J0, J1 (6,), C6 (6, 6) are scratch."""
    k = A.shape[1]
    H[:, :] = 0.0
    g[:] = 0.0
    if newton:
        C6[:, :] = 0.0
    vs0 = vs1 = vs2 = 0.0
    qv = np.zeros((3, 3))
    JA0 = np.empty(k)
    JA1 = np.empty(k)
    Sv = np.empty(6)
    r2 = np.empty(6)
    # the increments' rows the basis uses: a zero row adds exact zeros to J A and to A.T C A (skipped)
    act = np.zeros(6, np.bool_)
    for m in range(6):
        for a in range(k):
            if A[m, a] != 0.0:
                act[m] = True
    for i in range(p.shape[0]):
        d0, d1, d2 = b[i, 0] - t[0], b[i, 1] - t[1], b[i, 2] - t[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        iz = 1.0 / (Z if Z > Z_MIN else Z_MIN)   # noqa: FURB136 (a NaN Z takes Z_MIN, as np.where)
        u, v = X * iz, Y * iz
        gz = h * iz
        e0, e1 = p[i, 0] + h * u, p[i, 1] + h * v
        W00, W01, W10, W11 = W[i, 0, 0], W[i, 0, 1], W[i, 1, 0], W[i, 1, 1]
        we0, we1 = W00 * e0 + W01 * e1, W10 * e0 + W11 * e1
        for c in range(3):
            J0[c] = -gz * (R[c, 0] - u * R[c, 2])
            J1[c] = -gz * (R[c, 1] - v * R[c, 2])
        J0[3], J0[4], J0[5] = gz * u * Y, -gz * (Z + u * X), gz * Y
        J1[3], J1[4], J1[5] = gz * (Z + v * Y), -gz * v * X, -gz * X
        for a in range(k):
            s0 = 0.0
            s1 = 0.0
            for m in range(6):
                am = A[m, a]
                if am != 0.0:
                    s0 += J0[m] * am
                    s1 += J1[m] * am
            JA0[a] = s0
            JA1[a] = s1
        for a in range(k):
            wj0 = W00 * JA0[a] + W01 * JA1[a]
            wj1 = W10 * JA0[a] + W11 * JA1[a]
            g[a] += wj0 * e0 + wj1 * e1
            for c in range(k):
                H[c, a] += JA0[c] * wj0 + JA1[c] * wj1
        if newton:
            wa0, wa1 = we0 * iz * iz, we1 * iz * iz
            m0, m1 = -h * wa0, -h * wa1
            m2h = h * (wa0 * X + wa1 * Y) * iz
            # r2 = (-R[:, 2], -Y, X, 0); Sv as in the reference; C += Sv r2.T + r2 Sv.T
            r2_0, r2_1, r2_2, r2_3, r2_4 = -R[0, 2], -R[1, 2], -R[2, 2], -Y, X
            Sv0 = -(m0 * R[0, 0] + m1 * R[0, 1] + m2h * R[0, 2])
            Sv1 = -(m0 * R[1, 0] + m1 * R[1, 1] + m2h * R[1, 2])
            Sv2 = -(m0 * R[2, 0] + m1 * R[2, 1] + m2h * R[2, 2])
            Sv3 = m1 * Z - m2h * Y
            Sv4 = -m0 * Z + m2h * X
            Sv5 = m0 * Y - m1 * X
            Sv[0], Sv[1], Sv[2], Sv[3], Sv[4], Sv[5] = Sv0, Sv1, Sv2, Sv3, Sv4, Sv5
            r2[0], r2[1], r2[2], r2[3], r2[4], r2[5] = r2_0, r2_1, r2_2, r2_3, r2_4, 0.0
            for a in range(6):
                if act[a]:
                    for c in range(6):
                        if act[c]:
                            C6[a, c] += Sv[a] * r2[c] + r2[a] * Sv[c]
            vq0, vq1 = we0 * gz, we1 * gz
            vq2 = -(we0 * u + we1 * v) * gz
            vs0 += vq0
            vs1 += vq1
            vs2 += vq2
            qv[0, 0] += X * vq0
            qv[0, 1] += X * vq1
            qv[0, 2] += X * vq2
            qv[1, 0] += Y * vq0
            qv[1, 1] += Y * vq1
            qv[1, 2] += Y * vq2
            qv[2, 0] += Z * vq0
            qv[2, 1] += Z * vq1
            qv[2, 2] += Z * vq2
    if not newton:
        return
    # tw[r] = R[r, :] x vs (rows), C[:3, 3:] += tw, C[3:, :3] += tw.T
    for r in range(3):
        a0, a1, a2 = R[r, 0], R[r, 1], R[r, 2]
        c0 = a1 * vs2 - a2 * vs1
        c1 = a2 * vs0 - a0 * vs2
        c2 = a0 * vs1 - a1 * vs0
        C6[r, 3] += c0
        C6[r, 4] += c1
        C6[r, 5] += c2
        C6[3, r] += c0
        C6[4, r] += c1
        C6[5, r] += c2
    tr = qv[0, 0] + qv[1, 1] + qv[2, 2]
    for r in range(3):
        for c in range(3):
            w = 0.5 * (qv[r, c] + qv[c, r])
            if r == c:
                w -= tr
            C6[3 + r, 3 + c] += w
    # Cc = A.T C6 A
    for a in range(k):
        for c in range(k):
            s = 0.0
            for m in range(6):
                am = A[m, a]
                if am != 0.0:
                    for n in range(6):
                        s += am * C6[m, n] * A[n, c]
            Cc[a, c] = s


@njit(cache=True)
def _chol_pd(M, shift):
    """True if ``M - shift I`` is positive definite (Cholesky succeeds), i.e. its smallest eigenvalue > shift."""
    k = M.shape[0]
    L = np.zeros((k, k))
    for j in range(k):
        s = M[j, j] - shift
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not (s > 0.0):
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, k):
            s = M[i, j]
            for m in range(j):
                s -= L[i, m] * L[j, m]
            L[i, j] = s / L[j, j]
    return True


@njit(cache=True)
def _solve(M, rhs, out):
    """``out = M^-1 rhs`` by LU with partial pivoting; False if a pivot is exactly zero (singular)."""
    k = M.shape[0]
    A = M.copy()
    x = rhs.copy()
    for j in range(k):
        piv = j
        best = abs(A[j, j])
        for i in range(j + 1, k):
            if abs(A[i, j]) > best:
                best = abs(A[i, j])
                piv = i
        if A[piv, j] == 0.0:
            return False
        if piv != j:
            for c in range(k):
                tmp = A[j, c]
                A[j, c] = A[piv, c]
                A[piv, c] = tmp
            tmp = x[j]
            x[j] = x[piv]
            x[piv] = tmp
        for i in range(j + 1, k):
            f = A[i, j] / A[j, j]
            if f != 0.0:
                for c in range(j, k):
                    A[i, c] -= f * A[j, c]
                x[i] -= f * x[j]
    for j in range(k - 1, -1, -1):
        s = x[j]
        for c in range(j + 1, k):
            s -= A[j, c] * out[c]
        out[j] = s / A[j, j]
    return True


@njit(cache=True)
def _lstsq(M, rhs, out):
    """Minimum-norm least squares (numpy's ``lstsq(rcond=None)``: singular values <= eps * k * s_max dropped)."""
    k = M.shape[0]
    U, s, Vt = np.linalg.svd(M)
    cut = np.finfo(np.float64).eps * k * s[0]
    out[:] = 0.0
    for j in range(k):
        if s[j] > cut:
            c = 0.0
            for i in range(k):
                c += U[i, j] * rhs[i]
            c /= s[j]
            for i in range(k):
                out[i] += Vt[j, i] * c
    return out


@njit(cache=True)
def lm_batch(b, p, W, t, R, h, A, budget, tols, newton):
    """Levenberg-Marquardt of every frame (:func:`lps.pose.fast._lm_refine`, the same decisions per frame).

    b (1|F, N, 3), p (1|F, N, 2), W (1|F, N, 2, 2), A (1|F, 6, k), budget (F,) int, tols (F,); t (F, 3) and
    R (F, 3, 3) are the starts and are overwritten with the result. Returns (cost (F,), converged (F,)).
    """
    F = t.shape[0]
    k = A.shape[2]
    used = used_mask(W)
    cost = np.empty(F)
    conv = np.zeros(F, np.bool_)
    H = np.empty((k, k))
    g = np.empty(k)
    Cc = np.empty((k, k))
    Hn = np.empty((k, k))
    Hd = np.empty((k, k))
    da = np.empty(k)
    d = np.empty(6)
    J0 = np.empty(6)
    J1 = np.empty(6)
    C6 = np.empty((6, 6))
    dR = np.empty((3, 3))
    Rn = np.empty((3, 3))
    tn = np.empty(3)
    nl = np.empty(k, np.bool_)
    for f in range(F):
        bf = b[_row(f, b.shape[0])]
        Wf = W[_row(f, W.shape[0])]
        uf = used[_row(f, W.shape[0])]
        Af = A[_row(f, A.shape[0])]
        pf = p[_row(f, p.shape[0])]
        tf = t[f]
        Rf = R[f]
        for a in range(k):
            z = True
            for m in range(6):
                if Af[m, a] != 0.0:
                    z = False
            nl[a] = z
        c = _cost1(bf, pf, Wf, tf, Rf, h, uf)
        cost[f] = c
        if not np.isfinite(c):
            continue
        lam = 1e-3
        for it in range(budget[f]):
            _normal1(bf, pf, Wf, tf, Rf, h, Af, newton, H, g, Cc, J0, J1, C6)
            if newton:
                sc = 0.0
                for a in range(k):
                    if abs(H[a, a]) > sc or np.isnan(H[a, a]):
                        sc = abs(H[a, a])
                for a in range(k):
                    for cc in range(k):
                        Hn[a, cc] = H[a, cc] + Cc[a, cc]
                        Hd[a, cc] = Hn[a, cc]
                    if nl[a]:
                        Hd[a, a] += sc
                if _chol_pd(Hd, 1e-12 * sc):
                    for a in range(k):
                        for cc in range(k):
                            H[a, cc] = Hn[a, cc]
            Dm = -np.inf
            for a in range(k):
                if not nl[a] and (H[a, a] > Dm or np.isnan(H[a, a])):
                    Dm = H[a, a]
            for a in range(k):
                for cc in range(k):
                    Hd[a, cc] = H[a, cc]
                D = H[a, a]
                fl = 1e-12 * Dm
                Hd[a, a] += lam * (D if D >= fl or np.isnan(D) else fl)
                if nl[a]:
                    Hd[a, a] += Dm
            for a in range(k):
                g[a] = -g[a]
            if not _solve(Hd, g, da):
                _lstsq(Hd, g, da)
            step = 0.0
            for m in range(6):
                s = 0.0
                for a in range(k):
                    s += Af[m, a] * da[a]
                d[m] = s
                if np.isnan(s) or np.isnan(step):
                    step = np.nan
                elif abs(s) > step:
                    step = abs(s)
            for m in range(3):
                tn[m] = tf[m] + d[m]
            exp_so3_into(d[3], d[4], d[5], dR)
            for r in range(3):
                for cc in range(3):
                    Rn[r, cc] = Rf[r, 0] * dR[0, cc] + Rf[r, 1] * dR[1, cc] + Rf[r, 2] * dR[2, cc]
            c_new = _cost1(bf, pf, Wf, tn, Rn, h, uf)
            if np.isfinite(c_new) and c_new <= cost[f]:
                tf[:] = tn
                Rf[:, :] = Rn
                cost[f] = c_new
                lam = max(lam / 10.0, 1e-12)
            else:
                lam *= 10.0
            if step <= tols[f] or lam > 1e12:
                conv[f] = lam <= 1e12
                break
    return cost, conv


@njit(cache=True)
def information_batch(b, W, t, R, h, A):
    """Gauss-Newton information ``A.T J.T W J A`` (F, k, k) at poses t (F, 3), R (F, 3, 3)
    (:func:`lps.pose.fast.information`); b (1|F, N, 3), W (1|F, N, 2, 2), A (1|F, 6, k)."""
    F = t.shape[0]
    N = W.shape[1]
    k = A.shape[2]
    out = np.empty((F, k, k))
    g = np.empty(k)
    Cc = np.empty((k, k))
    J0 = np.empty(6)
    J1 = np.empty(6)
    C6 = np.empty((6, 6))
    p0 = np.zeros((N, 2))
    for f in range(F):
        _normal1(b[_row(f, b.shape[0])], p0, W[_row(f, W.shape[0])], t[f], R[f], h, A[_row(f, A.shape[0])],
                 False, out[f], g, Cc, J0, J1, C6)
    return out


@njit(cache=True)
def reprojection_rms(b, p, t, R, h):
    """:func:`lps.pose._result.reprojection_rms_mm`: RMS Euclidean reprojection error (mm) of one pose; inf if
    a beacon is behind the receiver (Z <= 0) or projects to a non-finite point; NaN image points give NaN."""
    n = b.shape[0]
    s = 0.0
    for i in range(n):
        d0, d1, d2 = b[i, 0] - t[0], b[i, 1] - t[1], b[i, 2] - t[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not Z > 0.0:
            return np.inf
        u = -h * X / Z
        v = -h * Y / Z
        if not (np.isfinite(u) and np.isfinite(v)):
            return np.inf
        e0, e1 = u - p[i, 0], v - p[i, 1]
        s += e0 * e0 + e1 * e1
    return math.sqrt(s / n) if n else np.nan


# ---- RPnP closed form (lps.pose.rpnp._closed_candidates, the numpy reference) ----

@njit(cache=True)
def _polyval(c, x):
    """Horner, coefficients low order first (``numpy.polynomial.polynomial.polyval``)."""
    r = c[c.shape[0] - 1]
    for i in range(c.shape[0] - 2, -1, -1):
        r = c[i] + r * x
    return r


@njit(cache=True)
def _polymul(a, b):
    out = np.zeros(a.shape[0] + b.shape[0] - 1)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i + j] += a[i] * b[j]
    return out


@njit(cache=True)
def _basis3(z0, z1, z2):
    if abs(z0) < 0.9:
        x0, x1, x2 = 0.0, -z2, z1
    else:
        x0, x1, x2 = z2, 0.0, -z0
    nx = (x0 * x0 + x1 * x1 + x2 * x2) ** 0.5
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    B = np.empty((3, 3))
    B[0, 0], B[0, 1], B[0, 2] = x0, z1 * x2 - z2 * x1, z0
    B[1, 0], B[1, 1], B[1, 2] = x1, z2 * x0 - z0 * x2, z1
    B[2, 0], B[2, 1], B[2, 2] = x2, z0 * x1 - z1 * x0, z2
    return B


@njit(cache=True)
def _rpnp_pose(x, i0, j0, v, b, d12, c12, t_out, R_out):
    n = b.shape[0]
    s1 = d12 / math.sqrt(1.0 + x * x - 2.0 * c12 * x)
    zc = x * s1 * v[j0] - s1 * v[i0]
    zc = zc / math.sqrt(zc[0] * zc[0] + zc[1] * zc[1] + zc[2] * zc[2])
    zo = (b[j0] - b[i0]) / d12
    Bc = _basis3(zc[0], zc[1], zc[2])
    Bo = _basis3(zo[0], zo[1], zo[2])
    mo = 0.5 * (b[i0] + b[j0])
    u = (b - mo) @ Bo
    M = np.zeros((2 * n, 5))
    LC = np.empty(2 * n)
    LA = np.empty(2 * n)
    LB = np.empty(2 * n)
    for i in range(n):
        mx, my = v[i, 0] / v[i, 2], v[i, 1] / v[i, 2]
        a = u[i, 0] * Bc[:, 0] + u[i, 1] * Bc[:, 1]
        bb = -u[i, 1] * Bc[:, 0] + u[i, 0] * Bc[:, 1]
        cc = u[i, 2] * Bc[:, 2]
        LA[2 * i], LA[2 * i + 1] = a[0] - mx * a[2], a[1] - my * a[2]
        LB[2 * i], LB[2 * i + 1] = bb[0] - mx * bb[2], bb[1] - my * bb[2]
        LC[2 * i], LC[2 * i + 1] = cc[0] - mx * cc[2], cc[1] - my * cc[2]
        M[2 * i, 2], M[2 * i + 1, 3] = 1.0, 1.0
        M[2 * i, 4], M[2 * i + 1, 4] = -mx, -my
    M[:, 0] = LA
    M[:, 1] = LB
    eps = 2.220446049250313e-16
    sol = np.linalg.lstsq(M, -LC, rcond=eps * 2 * n)[0]
    th = math.atan2(sol[1], sol[0])
    c, s = math.cos(th), math.sin(th)
    T = M[:, 2:].copy()
    tc = np.linalg.lstsq(T, -LC - c * LA - s * LB, rcond=eps * 2 * n)[0]
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rc = Bc @ Rz @ Bo.T
    R = Rc.T.copy()
    R_out[:, :] = R
    t_out[:] = mo - R @ tc


@njit(cache=True)
def rpnp_polynomial(b, p, h):
    """RPnP's rays, axis pair and polynomial (lps.pose.rpnp._closed_candidates): ``(v, i0, j0, c12, d12, c,
    npoly)`` with ``c`` the quartic (one triplet) or the degree-7 F' (low order first); npoly = -1 when no
    triplet gives a polynomial (degenerate geometry)."""
    n = b.shape[0]
    v = np.empty((n, 3))
    for i in range(n):
        v[i, 0], v[i, 1], v[i, 2] = -p[i, 0], -p[i, 1], h
        nv = math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2)
        v[i] /= nv
    best = np.inf
    i0 = j0 = 0
    for i in range(n):
        for j in range(n):
            if i != j:
                dd = v[i, 0] * v[j, 0] + v[i, 1] * v[j, 1] + v[i, 2] * v[j, 2]
                if dd < best:
                    best, i0, j0 = dd, i, j
    c12 = best
    db = b[j0] - b[i0]
    d12 = math.sqrt(db[0] ** 2 + db[1] ** 2 + db[2] ** 2)
    dF = np.zeros(8)
    single = np.zeros(5)
    npoly = 0
    for k in range(n):
        if k == i0 or k == j0:
            continue
        c1k = v[i0, 0] * v[k, 0] + v[i0, 1] * v[k, 1] + v[i0, 2] * v[k, 2]
        c2k = v[j0, 0] * v[k, 0] + v[j0, 1] * v[k, 1] + v[j0, 2] * v[k, 2]
        D1 = np.sum((b[k] - b[i0]) ** 2) / d12 ** 2
        D2 = np.sum((b[k] - b[j0]) ** 2) / d12 ** 2
        g = np.array([1.0, -2.0 * c12, 1.0])
        q1 = np.array([1.0 - D1 * g[0], -(D1 * g[1]), -(D1 * g[2])])
        q2 = np.array([-(D2 * g[0]), -(D2 * g[1]), 1.0 - D2 * g[2]])
        p1 = np.array([-2.0 * c1k])
        p2 = np.array([0.0, -2.0 * c2k])
        dq = q1 - q2
        dp = np.array([p1[0] - p2[0], -p2[1]])
        a1 = _polymul(p2, q1)
        a2 = _polymul(p1, q2)
        cross = a1.copy()
        cross[:3] -= a2
        f = _polymul(dq, dq) - _polymul(dp, cross)
        nf = math.sqrt(np.sum(f * f))
        if nf > 0:
            f = f / nf
            npoly += 1
            single[:] = f
            df = np.empty(4)
            for i in range(1, 5):
                df[i - 1] = i * f[i]
            dF += 2.0 * _polymul(f, df)[:8]
    if npoly == 0:
        return v, i0, j0, c12, d12, dF, -1
    return v, i0, j0, c12, d12, (single if npoly == 1 else dF), npoly


@njit(cache=True)
def rpnp_poses(roots, v, i0, j0, c12, d12, b):
    """The poses t (K, 3), R (K, 3, 3) of the positive roots (rpnp._pose_for_root)."""
    K = 0
    for x in roots:
        if x > 0:
            K += 1
    ts = np.empty((K, 3))
    Rs = np.empty((K, 3, 3))
    k = 0
    for x in roots:
        if x > 0:
            _rpnp_pose(x, i0, j0, v, b, d12, c12, ts[k], Rs[k])
            k += 1
    return ts, Rs


@njit(cache=True)
def polish_roots(x, c):
    """Three Newton steps on the roots ``x`` of ``c`` (low order first): rpnp._real_roots' polish, the same
    arithmetic (Horner as ``polyval``, the derivative as ``polyder``)."""
    n = c.shape[0]
    dc = np.empty(n - 1)
    for i in range(1, n):
        dc[i - 1] = i * c[i]
    x = x.copy()
    for _ in range(3):
        for k in range(x.shape[0]):
            dv = _polyval(dc, x[k])
            if abs(dv) > 1e-300:
                x[k] = x[k] - _polyval(c, x[k]) / dv
    return x
