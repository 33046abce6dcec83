"""Compiled kernels of the pose tracker (numba, :func:`lps._numba.njit`): the hot loops of :mod:`lps.pose.tracking`.

Issue 15: the 6-DoF tracker cost ~20-45 ms of CPU per frame, nearly all of it numpy overhead on tiny arrays
(4-8 beacons, 12 states): the iterated EKF update (~25 Gauss-Newton steps of 8 x 12 matrices per frame), the
maximum-likelihood grid of the process-noise scales (~4800 6 x 6 determinants) and the profile of the
posterior's extent (64 Levenberg-Marquardt problems of 4 unknowns, ~12 vectorised passes). These kernels do
the same arithmetic with scalar loops, so the tracker's numbers are those of its numpy reference
(``PoseTracker.backend = "numpy"``, kept in :mod:`lps.pose.tracking`) to rounding (``tests/test_track_kernels.py``).

The model is the tracker's (thesis §4.3.2, the aperture's pinhole projection, :mod:`lps.conventions`):
``q = R.T (b - t)``, ``p = -h (q_x, q_y) / q_z``, ``R = R_ref Exp(dtheta)``; the image Jacobian is
:func:`lps.pose.tracking.image_jacobian_rotvec`, the rotation's right Jacobian :func:`lps.pose.ml._right_jacobian`.

Symmetric positive definite systems are solved by Cholesky (the numpy reference uses LU, ``np.linalg.solve``):
a matrix that is not positive definite counts as singular here, where LU may still have solved it — only for
matrices that are not covariances (an innovation covariance ``H P H.T + R`` is one).

Every kernel is compiled at its first call and cached (``__pycache__`` or ``NUMBA_CACHE_DIR``);
:func:`warm_up` triggers it (and :meth:`lps.pipeline.PoseStage.warm_up` does, through a tracker's update).
"""

from __future__ import annotations

import math

import numpy as np

from lps._numba import njit

__all__ = ["iekf_solve", "nll_axes", "nll_grid", "gate_nis", "profile_lm", "psd_inverse", "warm_up", "widen_valley_k"]


@njit(cache=True, error_model="numpy")
def _exp_into(w0, w1, w2, out):
    """Rodrigues' formula of one rotation vector into ``out`` (3, 3) (lps.pose.tracking._exp)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        bb = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        bb = (1.0 - math.cos(th)) / th2
    out[0, 0] = 1.0 + bb * (w0 * w0 - th2)
    out[1, 1] = 1.0 + bb * (w1 * w1 - th2)
    out[2, 2] = 1.0 + bb * (w2 * w2 - th2)
    out[0, 1] = -a * w2 + bb * w0 * w1
    out[1, 0] = a * w2 + bb * w0 * w1
    out[0, 2] = a * w1 + bb * w0 * w2
    out[2, 0] = -a * w1 + bb * w0 * w2
    out[1, 2] = -a * w0 + bb * w1 * w2
    out[2, 1] = a * w0 + bb * w1 * w2


@njit(cache=True, error_model="numpy")
def _right_jacobian_into(w0, w1, w2, out):
    """The right Jacobian of SO(3), ``I - a K + b K^2`` (lps.pose.ml._right_jacobian), into ``out``."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    if th < 1e-6:
        a = 0.5
        bb = 1.0 / 6.0
    else:
        a = (1.0 - math.cos(th)) / (th * th)
        bb = (th - math.sin(th)) / (th * th * th)
    out[0, 0] = 1.0 + bb * (w0 * w0 - th2)
    out[1, 1] = 1.0 + bb * (w1 * w1 - th2)
    out[2, 2] = 1.0 + bb * (w2 * w2 - th2)
    out[0, 1] = a * w2 + bb * w0 * w1
    out[1, 0] = -a * w2 + bb * w0 * w1
    out[0, 2] = -a * w1 + bb * w0 * w2
    out[2, 0] = a * w1 + bb * w0 * w2
    out[1, 2] = a * w0 + bb * w1 * w2
    out[2, 1] = -a * w0 + bb * w1 * w2


@njit(cache=True, error_model="numpy")
def _rot(R_ref, w0, w1, w2, E, out):
    """``out = R_ref Exp(w)``; E (3, 3) scratch."""
    _exp_into(w0, w1, w2, E)
    for i in range(3):
        for j in range(3):
            out[i, j] = R_ref[i, 0] * E[0, j] + R_ref[i, 1] * E[1, j] + R_ref[i, 2] * E[2, j]


@njit(cache=True, error_model="numpy")
def _cholesky(S, L):
    """Lower Cholesky factor of the symmetric S (n, n) into L; False when S is not positive definite."""
    n = S.shape[0]
    for j in range(n):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True, error_model="numpy")
def _chol_solve_vec(L, b, out):
    """Solve ``L L.T x = b`` for one vector b (n,)."""
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]


# -- the iterated EKF update (lps.pose.tracking.PoseTracker._iterated_update) ------------------------------

@njit(cache=True, error_model="numpy")
def _map_cost(bi, z, Wz, Pi, x_pred, x, R_ref, h, E, R, r, dx):
    """MAP cost ``r.T Wz r + dx.T Pi dx`` at the state x (12,); inf when a beacon is behind the receiver."""
    n = bi.shape[0]
    _rot(R_ref, x[6], x[7], x[8], E, R)
    for i in range(n):
        d0, d1, d2 = bi[i, 0] - x[0], bi[i, 1] - x[1], bi[i, 2] - x[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not Z > 0.0:
            return np.inf
        r[2 * i] = z[2 * i] + h * X / Z
        r[2 * i + 1] = z[2 * i + 1] + h * Y / Z
    c = 0.0
    m = 2 * n
    for i in range(m):
        s = 0.0
        for j in range(m):
            s += Wz[i, j] * r[j]
        c += r[i] * s
    for i in range(12):
        dx[i] = x[i] - x_pred[i]
    for i in range(12):
        s = 0.0
        for j in range(12):
            s += Pi[i, j] * dx[j]
        c += dx[i] * s
    if not math.isfinite(c):
        return np.inf
    return c


@njit(cache=True, error_model="numpy")
def _linearise(bi, P, Rz, x, R_ref, h, E, R, Jr, hz, H, HP, S, L, K, col, tmp):
    """Predicted image points hz (2n,), measurement Jacobian H (2n, 12) and gain K (12, 2n) at x; False when
    the innovation covariance ``H P H.T + Rz`` is singular (not positive definite)."""
    n = bi.shape[0]
    m = 2 * n
    _rot(R_ref, x[6], x[7], x[8], E, R)
    _right_jacobian_into(x[6], x[7], x[8], Jr)
    for i in range(m):
        for j in range(12):
            H[i, j] = 0.0
    for i in range(n):
        d0, d1, d2 = bi[i, 0] - x[0], bi[i, 1] - x[1], bi[i, 2] - x[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        hz[2 * i] = -h * X / Z
        hz[2 * i + 1] = -h * Y / Z
        g = -h / Z
        # dp/dq = g [[1, 0, -X/Z], [0, 1, -Y/Z]];  dq/dt = -R.T;  dq/dtheta = [q]x
        u, v = X / Z, Y / Z
        for c in range(3):
            H[2 * i, c] = -g * (R[c, 0] - u * R[c, 2])
            H[2 * i + 1, c] = -g * (R[c, 1] - v * R[c, 2])
        # G_rot rows: [q]x = [[0, -Z, Y], [Z, 0, -X], [-Y, X, 0]]
        a0, a1, a2 = g * (0.0 - u * (-Y)), g * (-Z - u * X), g * (Y - 0.0)
        b0, b1, b2 = g * (Z - v * (-Y)), g * (0.0 - v * X), g * (-X - 0.0)
        for c in range(3):
            H[2 * i, 6 + c] = a0 * Jr[0, c] + a1 * Jr[1, c] + a2 * Jr[2, c]
            H[2 * i + 1, 6 + c] = b0 * Jr[0, c] + b1 * Jr[1, c] + b2 * Jr[2, c]
    for i in range(m):
        for j in range(12):
            s = 0.0
            for k in range(12):
                s += H[i, k] * P[k, j]
            HP[i, j] = s
    for i in range(m):
        for j in range(m):
            s = Rz[i, j]
            for k in range(12):
                s += HP[i, k] * H[j, k]
            S[i, j] = s
    for i in range(m):             # symmetric by construction up to rounding: use the lower triangle
        for j in range(i + 1, m):
            S[i, j] = S[j, i]
    if not _cholesky(S, L):
        return False
    for j in range(12):            # K = solve(S, H P).T, column by column of H P
        for i in range(m):
            col[i] = HP[i, j]
        _chol_solve_vec(L, col, tmp)
        for i in range(m):
            K[j, i] = tmp[i]
    return True


@njit(cache=True, error_model="numpy")
def iekf_solve(bi, z, Wz, Rz, P, Pi, x_pred, x0, R_ref, h, max_iter):
    """The iterated EKF update from one start x0 (12,): Gauss-Newton on the MAP cost, each step halved until
    the cost does not rise (lps.pose.tracking.PoseTracker._iterated_update, the same steps and stops).

    Returns (status, x, c, H, K): status 0 converged (H, K linearised at x), 1 the start's cost is not finite
    (no solution from it), 2 the innovation covariance is singular.
    """
    n = bi.shape[0]
    m = 2 * n
    E = np.empty((3, 3))
    R = np.empty((3, 3))
    Jr = np.empty((3, 3))
    r = np.empty(m)
    dx = np.empty(12)
    hz = np.empty(m)
    H = np.zeros((m, 12))
    HP = np.empty((m, 12))
    S = np.empty((m, m))
    L = np.empty((m, m))
    K = np.zeros((12, m))
    col = np.empty(m)
    tmp = np.empty(m)
    inn = np.empty(m)
    step = np.empty(12)
    xt = np.empty(12)
    x = x0.copy()
    c = _map_cost(bi, z, Wz, Pi, x_pred, x, R_ref, h, E, R, r, dx)
    if not math.isfinite(c):
        return 1, x, c, H, K
    for _ in range(max_iter):
        if not _linearise(bi, P, Rz, x, R_ref, h, E, R, Jr, hz, H, HP, S, L, K, col, tmp):
            return 2, x, c, H, K
        # step = x_pred + K (z - h - H (x_pred - x)) - x
        for i in range(m):
            s = z[i] - hz[i]
            for k in range(12):
                s -= H[i, k] * (x_pred[k] - x[k])
            inn[i] = s
        for k in range(12):
            s = x_pred[k] - x[k]
            for i in range(m):
                s += K[k, i] * inn[i]
            step[k] = s
        a = 1.0
        c_new = np.inf
        while a > 1e-6:
            for k in range(12):
                xt[k] = x[k] + a * step[k]
            c_new = _map_cost(bi, z, Wz, Pi, x_pred, xt, R_ref, h, E, R, r, dx)
            if c_new <= c:
                break
            a *= 0.5
        if a <= 1e-6:
            break
        big = 0.0
        for k in range(12):
            big = max(big, abs(a * step[k]))
            x[k] = x[k] + a * step[k]
        c_prev = c
        c = c_new
        if big < 1e-12 or c_prev - c <= 1e-12 * max(c, 1.0):
            break
    if not _linearise(bi, P, Rz, x, R_ref, h, E, R, Jr, hz, H, HP, S, L, K, col, tmp):
        return 2, x, c, H, K
    return 0, x, c, H, K


# -- the process-noise scales (lps.pose.tracking.PoseTracker._process_scale) ------------------------------

@njit(cache=True, error_model="numpy")
def nll_grid(A, Bs, d, log_lams):
    """``logdet S + d.T S^-1 d`` with ``S = A + sum_j exp(log_lams[g, j]) Bs[j]`` at every grid row g
    (-2 log-likelihood less a constant); inf where S is not positive definite or the value not finite."""
    G, mB = log_lams.shape
    k = A.shape[0]
    out = np.empty(G)
    S = np.empty((k, k))
    L = np.empty((k, k))
    y = np.empty(k)
    lam = np.empty(mB)
    for g in range(G):
        for j in range(mB):
            lam[j] = math.exp(log_lams[g, j])
        for i in range(k):
            for jj in range(i + 1):
                s = A[i, jj]
                for j in range(mB):
                    s += lam[j] * Bs[j, i, jj]
                S[i, jj] = s
                S[jj, i] = s
        if not _cholesky(S, L):
            out[g] = np.inf
            continue
        logdet = 0.0
        q = 0.0
        for i in range(k):
            s = d[i]
            for kk in range(i):
                s -= L[i, kk] * y[kk]
            y[i] = s / L[i, i]
            q += y[i] * y[i]
            logdet += 2.0 * math.log(L[i, i])
        v = logdet + q
        out[g] = v if math.isfinite(v) else np.inf
    return out


@njit(cache=True, error_model="numpy")
def nll_axes(A, B0, B1, B2, d, ax0, ax1, ax2):
    """:func:`nll_grid` on the product grid of the axes (log-scales of B0, B1, B2): (n0, n1, n2) values, the
    order of ``np.meshgrid(ax0, ax1, ax2, indexing="ij")``.

    The same determinants and quadratic forms, factorised once per (ax1, ax2) pair: with the rows that B0
    touches (``s``) ordered last, ``S = [[C11, C12], [C21, C22 + l0 B0_ss]]`` (``C = A + l1 B1 + l2 B2``), the
    Cholesky factor's leading block ``L11``, ``L21 = C21 L11^-T`` and ``y1 = L11^-1 d_1`` do not depend on
    ``l0``; each ``l0`` then costs one Cholesky of the Schur complement ``C22 - L21 L21.T + l0 B0_ss``
    (s x s: the position block, 3 x 3): ``logdet S = logdet C11 + logdet(Schur)``, ``d.T S^-1 d = |y1|^2 +
    |L22^-1 (d_s - L21 y1)|^2``. S is positive definite exactly when both factorisations succeed.
    """
    k = A.shape[0]
    on = np.zeros(k, np.bool_)
    for i in range(k):
        for j in range(k):
            if B0[i, j] != 0.0:
                on[i] = True
                on[j] = True
    ns = 0
    for i in range(k):
        if on[i]:
            ns += 1
    nr = k - ns
    perm = np.empty(k, np.int64)
    a = 0
    for i in range(k):
        if not on[i]:
            perm[a] = i
            a += 1
    for i in range(k):
        if on[i]:
            perm[a] = i
            a += 1
    Ap = np.empty((k, k))
    B0p = np.empty((k, k))
    B1p = np.empty((k, k))
    B2p = np.empty((k, k))
    dp = np.empty(k)
    for i in range(k):
        dp[i] = d[perm[i]]
        for j in range(k):
            Ap[i, j] = A[perm[i], perm[j]]
            B0p[i, j] = B0[perm[i], perm[j]]
            B1p[i, j] = B1[perm[i], perm[j]]
            B2p[i, j] = B2[perm[i], perm[j]]
    n0, n1, n2 = ax0.shape[0], ax1.shape[0], ax2.shape[0]
    out = np.empty((n0, n1, n2))
    C = np.empty((k, k))
    L11 = np.empty((nr, nr))
    L21 = np.empty((ns, nr))
    M = np.empty((ns, ns))
    T = np.empty((ns, ns))
    L22 = np.empty((ns, ns))
    D = np.empty(ns)
    y1 = np.empty(nr)
    e = np.empty(ns)
    y2 = np.empty(ns)
    lam0 = np.empty(n0)
    for i0 in range(n0):
        lam0[i0] = math.exp(ax0[i0])
    for i1 in range(n1):
        l1 = math.exp(ax1[i1])
        for i2 in range(n2):
            l2 = math.exp(ax2[i2])
            for i in range(k):
                for j in range(i + 1):
                    v = Ap[i, j] + l1 * B1p[i, j] + l2 * B2p[i, j]
                    C[i, j] = v
                    C[j, i] = v
            for i in range(nr):
                for j in range(nr):
                    L11[i, j] = C[i, j]
            if not _cholesky(L11, L11):          # (in place: each entry is read before it is written)
                for i0 in range(n0):
                    out[i0, i1, i2] = np.inf
                continue
            base = 0.0
            for i in range(nr):
                base += 2.0 * math.log(L11[i, i])
                s = dp[i]
                for kk in range(i):
                    s -= L11[i, kk] * y1[kk]
                y1[i] = s / L11[i, i]
                base += y1[i] * y1[i]
            for r in range(ns):            # L21 = C21 L11^-T, row by row (forward substitution)
                for j in range(nr):
                    s = C[nr + r, j]
                    for kk in range(j):
                        s -= L21[r, kk] * L11[j, kk]
                    L21[r, j] = s / L11[j, j]
            for r in range(ns):
                s = dp[nr + r]
                for kk in range(nr):
                    s -= L21[r, kk] * y1[kk]
                e[r] = s
                for c in range(r + 1):
                    v = C[nr + r, nr + c]
                    for kk in range(nr):
                        v -= L21[r, kk] * L21[c, kk]
                    M[r, c] = v
                    M[c, r] = v
            for i0 in range(n0):
                # the Schur complement's L D L.T (no square roots; one logarithm of the pivots' product)
                l0 = lam0[i0]
                for r in range(ns):
                    for c in range(r + 1):
                        T[r, c] = M[r, c] + l0 * B0p[nr + r, nr + c]
                pd = True
                det = 1.0
                q = 0.0
                for j in range(ns):
                    dj = T[j, j]
                    for kk in range(j):
                        dj -= L22[j, kk] * L22[j, kk] * D[kk]
                    if not dj > 0.0:
                        pd = False
                        break
                    D[j] = dj
                    det *= dj
                    for i in range(j + 1, ns):
                        s = T[i, j]
                        for kk in range(j):
                            s -= L22[i, kk] * L22[j, kk] * D[kk]
                        L22[i, j] = s / dj
                    s = e[j]
                    for kk in range(j):
                        s -= L22[j, kk] * y2[kk]
                    y2[j] = s
                    q += s * s / dj
                if not pd:
                    out[i0, i1, i2] = np.inf
                    continue
                v = base + math.log(det) + q
                out[i0, i1, i2] = v if math.isfinite(v) else np.inf
    return out


# -- the gate (lps.pose.tracking.PoseTracker.update) ----------------------------------------------------

@njit(cache=True, error_model="numpy")
def gate_nis(b, p, Rm, t, R, h, Pp, dpose):
    """Normalised innovation squared (n,) of every point linearised about the start (t, R): ``nu.T S^-1 nu``
    with ``S = G Pp G.T + Rm_i``, ``nu = p_i - (z_i + G dpose)`` (``G`` :func:`image_jacobian_rotvec`, ``Pp``
    the pose block (6, 6) of the prior, ``dpose`` the prior's pose minus the start's); inf for a beacon behind
    the receiver or a singular S."""
    n = b.shape[0]
    out = np.full(n, np.inf)
    G = np.empty((2, 6))
    GP = np.empty((2, 6))
    for i in range(n):
        d0, d1, d2 = b[i, 0] - t[0], b[i, 1] - t[1], b[i, 2] - t[2]
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not Z > 0.0:
            continue
        g = -h / Z
        u, v = X / Z, Y / Z
        for c in range(3):
            G[0, c] = -g * (R[c, 0] - u * R[c, 2])
            G[1, c] = -g * (R[c, 1] - v * R[c, 2])
        G[0, 3], G[0, 4], G[0, 5] = g * (u * Y), g * (-Z - u * X), g * Y
        G[1, 3], G[1, 4], G[1, 5] = g * (Z + v * Y), g * (-v * X), g * (-X)
        for a in range(2):
            for j in range(6):
                s = 0.0
                for k in range(6):
                    s += G[a, k] * Pp[k, j]
                GP[a, j] = s
        s00 = Rm[i, 0, 0]
        s01 = Rm[i, 0, 1]
        s10 = Rm[i, 1, 0]
        s11 = Rm[i, 1, 1]
        for k in range(6):
            s00 += GP[0, k] * G[0, k]
            s01 += GP[0, k] * G[1, k]
            s10 += GP[1, k] * G[0, k]
            s11 += GP[1, k] * G[1, k]
        n0 = p[i, 0] + h * u
        n1 = p[i, 1] + h * v
        for k in range(6):
            n0 -= G[0, k] * dpose[k]
            n1 -= G[1, k] * dpose[k]
        det = s00 * s11 - s01 * s10
        if det == 0.0 or not math.isfinite(det):
            continue
        out[i] = (n0 * (s11 * n0 - s01 * n1) + n1 * (-s10 * n0 + s00 * n1)) / det
    return out


# -- the posterior's extent (lps.pose.tracking.PoseTracker._posterior_extent) -----------------------------

@njit(cache=True, error_model="numpy")
def _profile_point(T0, Vs, b, z, Lw, Lp, LJd, tp, thp, R_ref, h, u, want, E, R, Jr, JE, Ev, A, g):
    """MAP cost of one profile point at its parameters u (kv + 3,); with the Gauss-Newton normal matrix A and
    gradient half g of the whitened residuals when ``want`` (JE, Ev scratch)."""
    kv = Vs.shape[1]
    npar = kv + 3
    N = b.shape[0]
    t0 = T0[0] + 0.0
    t1 = T0[1] + 0.0
    t2 = T0[2] + 0.0
    for a in range(kv):
        t0 += Vs[0, a] * u[a]
        t1 += Vs[1, a] * u[a]
        t2 += Vs[2, a] * u[a]
    w0, w1, w2 = u[kv], u[kv + 1], u[kv + 2]
    _rot(R_ref, w0, w1, w2, E, R)
    if want:
        _right_jacobian_into(w0, w1, w2, Jr)
    ok = True
    for i in range(N):
        d0, d1, d2 = b[i, 0] - t0, b[i, 1] - t1, b[i, 2] - t2
        X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not Z > 0.0:
            ok = False
        r0 = z[i, 0] + h * X / Z
        r1 = z[i, 1] + h * Y / Z
        Ev[2 * i] = Lw[i, 0, 0] * r0 + Lw[i, 0, 1] * r1
        Ev[2 * i + 1] = Lw[i, 1, 0] * r0 + Lw[i, 1, 1] * r1
        if want:
            g_ = -h / Z
            uu, vv = X / Z, Y / Z
            # G (2, 6) of image_jacobian_rotvec; Jh = [G[:, :3] Vs, G[:, 3:] Jr]
            G00, G01, G02 = (-g_ * (R[0, 0] - uu * R[0, 2]), -g_ * (R[1, 0] - uu * R[1, 2]),
                             -g_ * (R[2, 0] - uu * R[2, 2]))
            G10, G11, G12 = (-g_ * (R[0, 1] - vv * R[0, 2]), -g_ * (R[1, 1] - vv * R[1, 2]),
                             -g_ * (R[2, 1] - vv * R[2, 2]))
            G03, G04, G05 = g_ * (uu * Y), g_ * (-Z - uu * X), g_ * Y
            G13, G14, G15 = g_ * (Z + vv * Y), g_ * (-vv * X), g_ * (-X)
            for a in range(npar):
                if a < kv:
                    j0 = G00 * Vs[0, a] + G01 * Vs[1, a] + G02 * Vs[2, a]
                    j1 = G10 * Vs[0, a] + G11 * Vs[1, a] + G12 * Vs[2, a]
                else:
                    c = a - kv
                    j0 = G03 * Jr[0, c] + G04 * Jr[1, c] + G05 * Jr[2, c]
                    j1 = G13 * Jr[0, c] + G14 * Jr[1, c] + G15 * Jr[2, c]
                JE[2 * i, a] = -(Lw[i, 0, 0] * j0 + Lw[i, 0, 1] * j1)
                JE[2 * i + 1, a] = -(Lw[i, 1, 0] * j0 + Lw[i, 1, 1] * j1)
    dd0, dd1, dd2 = t0 - tp[0], t1 - tp[1], t2 - tp[2]
    dd3, dd4, dd5 = w0 - thp[0], w1 - thp[1], w2 - thp[2]
    for i in range(6):
        s = (Lp[i, 0] * dd0 + Lp[i, 1] * dd1 + Lp[i, 2] * dd2 + Lp[i, 3] * dd3 + Lp[i, 4] * dd4
             + Lp[i, 5] * dd5)
        Ev[2 * N + i] = s
        if want:
            for a in range(npar):
                JE[2 * N + i, a] = LJd[i, a]
    c = 0.0
    for i in range(2 * N + 6):
        c += Ev[i] * Ev[i]
    if not (ok and math.isfinite(c)):
        c = np.inf
    if want:
        for a in range(npar):
            for bb in range(a + 1):
                s = 0.0
                for i in range(2 * N + 6):
                    s += JE[i, a] * JE[i, bb]
                A[a, bb] = s
                A[bb, a] = s
            s = 0.0
            for i in range(2 * N + 6):
                s += JE[i, a] * Ev[i]
            g[a] = -s
    return c


@njit(cache=True, error_model="numpy")
def profile_lm(T0, Vs, b, z, Lw, Lp, LJd, tp, thp, R_ref, h, u0, max_iter, cost_tol):
    """The posterior profile's Levenberg-Marquardt, every point in lock step as the numpy reference (one
    damping per point, the same accept / reject rule, the joint stops): returns (u, c) of the points."""
    npt, npar = u0.shape
    N = b.shape[0]
    u = u0.copy()
    c = np.empty(npt)
    A = np.empty((npt, npar, npar))
    g = np.empty((npt, npar))
    E = np.empty((3, 3))
    R = np.empty((3, 3))
    Jr = np.empty((3, 3))
    JE = np.empty((2 * N + 6, npar))
    Ev = np.empty(2 * N + 6)
    for n in range(npt):
        c[n] = _profile_point(T0[n], Vs, b, z, Lw, Lp, LJd, tp, thp, R_ref, h, u[n], True, E, R, Jr, JE, Ev,
                              A[n], g[n])
    mu = np.full(npt, 1e-3)
    M = np.empty((npar, npar))
    L = np.empty((npar, npar))
    step = np.empty((npt, npar))
    c_new = np.empty(npt)
    ok = np.zeros(npt, np.bool_)
    ut = np.empty(npar)
    dummyA = np.empty((npar, npar))
    dummyg = np.empty(npar)
    for _ in range(max_iter):
        for n in range(npt):
            for i in range(npar):
                for j in range(npar):
                    M[i, j] = A[n, i, j]
                M[i, i] += mu[n] * max(A[n, i, i], 1e-30)
            if _cholesky(M, L):
                _chol_solve_vec(L, g[n], step[n])
            else:
                for i in range(npar):
                    step[n, i] = np.nan
            for i in range(npar):
                ut[i] = u[n, i] + step[n, i]
            c_new[n] = _profile_point(T0[n], Vs, b, z, Lw, Lp, LJd, tp, thp, R_ref, h, ut, False, E, R, Jr,
                                      JE, Ev, dummyA, dummyg)
            ok[n] = c_new[n] < c[n]
        if not ok.any() and np.all(mu > 1e6):
            break
        gmax = -np.inf
        for n in range(npt):
            if ok[n]:
                gmax = max(gmax, c[n] - c_new[n])
                for i in range(npar):
                    u[n, i] += step[n, i]
                mu[n] *= 0.3
                c[n] = _profile_point(T0[n], Vs, b, z, Lw, Lp, LJd, tp, thp, R_ref, h, u[n], True, E, R, Jr, JE,
                                      Ev, A[n], g[n])
            else:
                gmax = max(gmax, 0.0)
                mu[n] *= 10.0
        if gmax < cost_tol:
            break
    return u, c


# -- covariance algebra (lps.pose.tracking) ---------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def psd_inverse(P):
    """The pseudo-inverse of a covariance whose zero rows and columns are exact (a level tracker's held tilt):
    the inverse of its positive definite block on the other rows, zeros elsewhere; (P^+, ok). ``ok`` is False
    when that block is not positive definite (the caller then takes numpy's ``pinv``). Equal to
    ``np.linalg.pinv(P, hermitian=True)`` to rounding for a block of condition below 1e15 (pinv's cut-off)."""
    n = P.shape[0]
    idx = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        if P[i, i] != 0.0:
            idx[k] = i
            k += 1
    S = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            S[i, j] = 0.5 * (P[idx[i], idx[j]] + P[idx[j], idx[i]])
    L = np.empty((k, k))
    out = np.zeros((n, n))
    if not _cholesky(S, L):
        return out, False
    e = np.zeros(k)
    col = np.empty(k)
    for j in range(k):
        e[:] = 0.0
        e[j] = 1.0
        _chol_solve_vec(L, e, col)
        for i in range(k):
            out[idx[i], idx[j]] = col[i]
    for i in range(n):              # exactly symmetric, as pinv(hermitian=True) is to rounding
        for j in range(i):
            v = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = v
            out[j, i] = v
    return out, True


@njit(cache=True, error_model="numpy")
def widen_valley_k(P, C_new, pos, rot):
    """:func:`lps.pose.tracking.widen_valley` (the same algebra); (P', ok), ok False when the position block
    of P or C_new is not positive definite (numpy's Cholesky raises there)."""
    n = P.shape[0]
    k = pos.shape[0]
    kr = rot.shape[0]
    A = np.empty((k, k))
    Bn = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            A[i, j] = 0.5 * (P[pos[i], pos[j]] + P[pos[j], pos[i]])
            Bn[i, j] = 0.5 * (C_new[i, j] + C_new[j, i])
    La = np.empty((k, k))
    Lb = np.empty((k, k))
    out = np.empty((n, n))
    if not (_cholesky(A, La) and _cholesky(Bn, Lb)):
        return out, False
    # M = Lb La^-1: solve M La = Lb row by row (La lower triangular)
    M = np.zeros((k, k))
    for r in range(k):
        for j in range(k - 1, -1, -1):
            s = Lb[r, j]
            for c in range(j + 1, k):
                s -= M[r, c] * La[c, j]
            M[r, j] = s / La[j, j]
    # K = (A^-1 P[pos, rot]).T  (kr, k)
    Kt = np.empty((k, kr))
    col = np.empty(k)
    tmp = np.empty(k)
    for j in range(kr):
        for i in range(k):
            col[i] = P[pos[i], rot[j]]
        _chol_solve_vec(La, col, tmp)
        for i in range(k):
            Kt[i, j] = tmp[i]
    T = np.zeros((n, n))
    for i in range(n):
        T[i, i] = 1.0
    for i in range(k):
        for j in range(k):
            T[pos[i], pos[j]] = M[i, j]
    for i in range(kr):                 # T[rot, pos] = K (M - I)
        for j in range(k):
            s = 0.0
            for c in range(k):
                s += Kt[c, i] * (M[c, j] - (1.0 if c == j else 0.0))
            T[rot[i], pos[j]] = s
    TP = np.zeros((n, n))
    for i in range(n):
        for c in range(n):
            t = T[i, c]
            if t != 0.0:
                for j in range(n):
                    TP[i, j] += t * P[c, j]
    for i in range(n):                  # T P T.T, symmetric: the lower triangle mirrored
        for j in range(i + 1):
            s = 0.0
            for c in range(n):
                s += TP[i, c] * T[j, c]
            out[i, j] = s
            out[j, i] = s
    return out, True


def warm_up() -> None:
    """Compile (or load from the cache) the tracker's kernels with the argument types the tracker uses."""
    b = np.array([[0.3, 0.3, 3.0], [-0.3, 0.3, 3.0], [-0.3, -0.3, 3.0], [0.3, -0.3, 3.0]])
    n = len(b)
    z = np.zeros(2 * n)
    Wz = np.eye(2 * n) * 1e6
    P = np.eye(12) * 1e-2
    x = np.zeros(12)
    iekf_solve(b, z, Wz, np.eye(2 * n) * 1e-6, P, np.eye(12) * 1e2, x, x.copy(), np.eye(3), 2.6, 3)
    nll_grid(np.eye(6), np.stack([np.eye(6)] * 3), np.ones(6), np.zeros((2, 3)))
    ax = np.zeros(2)
    nll_axes(np.eye(6), np.diag([1.0, 1, 1, 0, 0, 0]), np.diag([0.0, 0, 0, 1, 1, 1]), np.eye(6), np.ones(6), ax, ax, ax)
    Rm = np.broadcast_to(np.eye(2) * 1e-6, (n, 2, 2)).copy()
    gate_nis(b, np.zeros((n, 2)), Rm, np.zeros(3), np.eye(3), 2.6, np.eye(6) * 1e-2, np.zeros(6))
    psd_inverse(np.diag([1.0, 1.0, 0.0]))
    for n in (12, 6):
        widen_valley_k(np.eye(n), np.eye(3), np.arange(3), np.arange(n - 3, n))
    Vs = np.array([[0.0], [0.0], [1.0]])
    profile_lm(np.zeros((2, 3)), Vs, b, np.zeros((n, 2)), np.broadcast_to(np.eye(2) * 1e3, (n, 2, 2)).copy(),
               np.eye(6), np.zeros((6, 4)), np.zeros(3), np.zeros(3), np.eye(3), 2.6, np.zeros((2, 4)), 2, 1e-4)
