"""RPnP: robust non-iterative PnP (Li, Xu, Xie, TPAMI 2012; thesis §4.3.2), written from the paper's outline.

Not in OpenCV. The steps (REFERENCES §5):

1. Rays ``v_i`` (unit vectors in the receiver frame, ``v ∝ (-p_x, -p_y, h_ap)`` for the inverted
   image). The pair of rays with the smallest dot product (widest angle) gives the rotation axis
   ``P_i0 -> P_j0``.
2. Every other point k forms a P3P triangle with the axis pair. With depths ``s_i0``, ``s_j0 = x s_i0``
   and ``s_k = y s_i0``, the law of cosines gives two quadratics in y whose coefficients are
   quadratics in x:

       y² - 2 c_1k y + 1 - D_1k g(x) = 0,    y² - 2 c_2k x y + x² - D_2k g(x) = 0,
       g(x) = 1 + x² - 2 c_12 x,   D_ik = |P_k - P_i|² / |P_j0 - P_i0|²,   c_ab = v_a · v_b.

   Their resultant in y is a quartic ``f_k(x)`` (the P3P polynomial of the triplet).
3. ``F(x) = sum_k f_k(x)²`` (each f_k normalised) is minimised over x: the real roots of the degree-7
   derivative ``F'``; with N = 3 the roots of the single quartic (the up-to-4 P3P solutions).
4. Each x fixes the depths of the axis pair, hence the axis direction in the receiver frame; the
   remaining rotation angle about the axis and the translation follow linearly from all points
   (unknowns cos θ, sin θ, t: two equations per point), then the translation again with θ fixed.
5. Every candidate is refined by Gauss-Newton on the reprojection error, the finishing step of the
   authors' implementation (RPnP's closed form minimises an algebraic cost, so it is not exact on
   noise-free data of some layouts: 3.5 mm / 0.06° on a square before this step). The refinement is
   unweighted (the closed form knows no image noise) and uses :func:`lps.pose.fast.lm_refine`; a candidate
   that does not converge keeps its closed-form pose. ``refine=False`` gives the raw closed form.
6. Every candidate is scored by reprojection; the caller keeps the best (or reports the ambiguity).
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as P

from lps.errors import LpsError
from lps.pose._result import PoseCandidate, candidate

__all__ = ["solve_rpnp"]


def _basis(z: np.ndarray) -> np.ndarray:
    """Right-handed orthonormal basis (columns) whose third axis is ``z`` (cross products written out: the
    same numbers as ``np.cross``, without its per-call overhead)."""
    z0, z1, z2 = (float(v) for v in z)
    # x = a x z with a = e_x (or e_y when z is close to e_x)
    x0, x1, x2 = (0.0, -z2, z1) if abs(z0) < 0.9 else (z2, 0.0, -z0)
    nx = (x0 * x0 + x1 * x1 + x2 * x2) ** 0.5
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    return np.array([[x0, z1 * x2 - z2 * x1, z0],
                     [x1, z2 * x0 - z0 * x2, z1],
                     [x2, z0 * x1 - z1 * x0, z2]])


def _quartic(c12, c1k, c2k, D1, D2) -> np.ndarray:
    """Coefficients (low order first) of the resultant in y of the two triplet quadratics."""
    g = np.array([1.0, -2.0 * c12, 1.0])
    p1 = np.array([-2.0 * c1k])
    q1 = P.polysub([1.0], D1 * g)
    p2 = np.array([0.0, -2.0 * c2k])
    q2 = P.polysub([0.0, 0.0, 1.0], D2 * g)
    dq = P.polysub(q1, q2)
    dp = P.polysub(p1, p2)
    cross = P.polysub(P.polymul(p2, q1), P.polymul(p1, q2))
    f = P.polysub(P.polymul(dq, dq), P.polymul(dp, cross))
    out = np.zeros(5)
    out[: len(f)] = f
    return out


def _real_roots(c: np.ndarray) -> np.ndarray:
    c = np.trim_zeros(c, "b")
    if len(c) < 2:
        return np.zeros(0)
    r = P.polyroots(c)
    keep = np.abs(r.imag) <= 1e-6 * (1.0 + np.abs(r.real))
    x = r.real[keep]
    dc = P.polyder(c)
    for _ in range(3):  # Newton polish of the eigenvalue roots
        d = P.polyval(x, dc)
        ok = np.abs(d) > 1e-300
        x = np.where(ok, x - P.polyval(x, c) / np.where(ok, d, 1.0), x)
    return x


def _pose_for_root(x, i0, j0, v, b, d12, c12):
    s1 = d12 / np.sqrt(1.0 + x * x - 2.0 * c12 * x)
    P1, P2 = s1 * v[i0], x * s1 * v[j0]
    zc = P2 - P1
    zc /= np.linalg.norm(zc)
    zo = (b[j0] - b[i0]) / d12
    Bc, Bo = _basis(zc), _basis(zo)
    mo = 0.5 * (b[i0] + b[j0])
    u = (b - mo) @ Bo  # object points in the axis frame
    m = v[:, :2] / v[:, 2:3]  # normalised image coordinates
    A_ = np.outer(u[:, 0], Bc[:, 0]) + np.outer(u[:, 1], Bc[:, 1])  # rows: coefficient of cos θ
    B_ = np.outer(-u[:, 1], Bc[:, 0]) + np.outer(u[:, 0], Bc[:, 1])  # coefficient of sin θ
    C_ = np.outer(u[:, 2], Bc[:, 2])

    def L(e):  # [e_x - m_x e_z, e_y - m_y e_z] per point, stacked (2N,)
        return np.column_stack([e[:, 0] - m[:, 0] * e[:, 2], e[:, 1] - m[:, 1] * e[:, 2]]).ravel()

    n = len(b)
    T = np.zeros((2 * n, 3))
    T[0::2, 0] = 1.0
    T[1::2, 1] = 1.0
    T[0::2, 2] = -m[:, 0]
    T[1::2, 2] = -m[:, 1]
    M = np.column_stack([L(A_), L(B_), T])
    sol = np.linalg.lstsq(M, -L(C_), rcond=None)[0]
    th = np.arctan2(sol[1], sol[0])
    c, s = np.cos(th), np.sin(th)
    tc = np.linalg.lstsq(T, -L(C_) - c * L(A_) - s * L(B_), rcond=None)[0]
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rc = Bc @ Rz @ Bo.T  # world -> receiver: q = Rc (b - mo) + tc
    R = Rc.T
    t = mo - R @ tc
    return t, R


def _closed_candidates(b, p, h_ap_mm) -> list[PoseCandidate]:
    """The RPnP candidates before the polish (see :func:`solve_rpnp`): the polynomial and the pose per root
    compiled (:func:`lps.pose._kernels.rpnp_polynomial`, ``rpnp_poses``), the roots by numpy's eigenvalues
    and the same Newton polish, unless the backend is "numpy" (:func:`_closed_candidates_numpy`, the
    reference). The coefficients agree to rounding; a symmetric layout's F' has a cluster of roots near
    x = 1 that rounding moves (closed-form poses up to ~2e-5 apart), the polish reaches the same poses
    (best to ~1e-8 m, tests/test_pose_kernels.py)."""
    from lps.pose import fast

    if fast.BACKEND == "numpy":
        return _closed_candidates_numpy(b, p, h_ap_mm)
    n = len(b)
    if n < 3:
        raise LpsError("rpnp: needs at least 3 points")
    kern = fast._compiled()
    b = np.ascontiguousarray(b, dtype=float)
    p = np.ascontiguousarray(p, dtype=float)
    v, i0, j0, c12, d12, c, npoly = kern.rpnp_polynomial(b, p, float(h_ap_mm))
    if npoly < 0:
        raise LpsError("rpnp: degenerate geometry (no P3P polynomial)")
    # the roots with numpy's eigenvalue routine, as the reference (a symmetric layout's F' has a cluster of
    # roots near x = 1 whose members move by ~1e-4 between LAPACK's real and complex routines)
    c = np.trim_zeros(c, "b")
    if len(c) < 2:
        roots = np.zeros(0)
    else:
        r = P.polyroots(c)
        roots = kern.polish_roots(np.ascontiguousarray(r.real[np.abs(r.imag) <= 1e-6 * (1.0 + np.abs(r.real))]), c)
    ts, Rs = kern.rpnp_poses(roots, v, i0, j0, c12, d12, b)
    return _finite_candidates(b, p, h_ap_mm, zip(ts, Rs))


def _finite_candidates(b, p, h_ap_mm, poses) -> list[PoseCandidate]:
    """The finite poses ``(t, R)`` that reproject to finite residuals, as candidates; LpsError if none."""
    cands = []
    for t, R in poses:
        if np.all(np.isfinite(t)) and np.all(np.isfinite(R)):
            c = candidate(b, p, t, R, h_ap_mm, "rpnp")
            if np.isfinite(c.residual_rms_mm):
                cands.append(c)
    if not cands:
        raise LpsError("rpnp: no candidate pose has every beacon in front of the receiver")
    return cands


def _closed_candidates_numpy(b, p, h_ap_mm) -> list[PoseCandidate]:
    """The numpy reference of :func:`_closed_candidates`."""
    n = len(b)
    if n < 3:
        raise LpsError("rpnp: needs at least 3 points")
    v = np.column_stack([-p, np.full(n, float(h_ap_mm))])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    dots = v @ v.T
    np.fill_diagonal(dots, np.inf)
    i0, j0 = np.unravel_index(np.argmin(dots), dots.shape)
    d12 = np.linalg.norm(b[j0] - b[i0])
    c12 = dots[i0, j0]
    others = [k for k in range(n) if k not in (i0, j0)]
    polys = []
    for k in others:
        f = _quartic(c12, v[i0] @ v[k], v[j0] @ v[k],
                     np.sum((b[k] - b[i0]) ** 2) / d12**2, np.sum((b[k] - b[j0]) ** 2) / d12**2)
        nf = np.linalg.norm(f)
        if nf > 0:
            polys.append(f / nf)
    if not polys:
        raise LpsError("rpnp: degenerate geometry (no P3P polynomial)")
    if len(polys) == 1:
        roots = _real_roots(polys[0])
    else:
        dF = np.zeros(8)
        for f in polys:
            dF[:8] += 2.0 * P.polymul(f, P.polyder(f))[:8]
        roots = _real_roots(dF)
    roots = roots[roots > 0]  # depth ratio of the axis pair is positive
    return _finite_candidates(b, p, h_ap_mm, (_pose_for_root(x, i0, j0, v, b, d12, c12) for x in roots))


def solve_rpnp(beacons_m, image_points_mm, h_ap_mm, refine: bool = True) -> list[PoseCandidate]:
    """RPnP candidates, best reprojection first (N >= 3; see module doc).

    Raises :class:`lps.errors.LpsError` when no candidate survives.

    Examples
    --------
    >>> import numpy as np
    >>> from lps.conventions import project, rotation_from_euler
    >>> b = np.array([[0, 0, 2.5], [1, 0, 2.6], [1, 1, 2.4], [0, 1, 2.5], [0.5, 0.2, 2.7]])
    >>> R = rotation_from_euler(0.1, -0.2, 1.0)
    >>> best = solve_rpnp(b, project(b, [0.3, 0.4, 0.1], R, 2.6), 2.6)[0]
    >>> bool(np.allclose(best.position_m, [0.3, 0.4, 0.1], atol=1e-9))
    True
    """
    from lps.pose.memo import cached

    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    n = len(b)
    # the closed form once per frame (lps.pose.memo), also when its polish waits for a batched pass
    cands = cached("rpnp-closed", _closed_candidates, b, p, float(h_ap_mm))
    if refine:
        from lps.pose.fast import lm_refine

        W = np.broadcast_to(np.eye(2), (n, 2, 2))
        ts, Rs, _, conv = lm_refine(b, np.broadcast_to(p, (len(cands), n, 2)), W,
                                    np.array([c.position_m for c in cands]), np.array([c.R for c in cands]),
                                    h_ap_mm, tol=1e-12)
        refined = [candidate(b, p, ts[i], Rs[i], h_ap_mm, "rpnp") if conv[i] else c for i, c in enumerate(cands)]
        cands = [r if np.isfinite(r.residual_rms_mm) and r.residual_rms_mm <= c.residual_rms_mm else c
                 for r, c in zip(refined, cands)]
    return sorted(cands, key=lambda c: c.residual_rms_mm)
