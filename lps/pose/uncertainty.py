"""Honest position covariances: the likelihood's real extent, not only its curvature at the estimate.

Why the linearised covariance is overconfident
----------------------------------------------
Four beacons 3.4 m above a receiver span an ~11° field of view: tilting the receiver by delta moves every
image point almost as a lateral move of 3.4 delta m does, and only the small perspective differences tell
them apart. At SNR 10 dB the Cramér-Rao bound of the 6-DoF pose is tens of centimetres (the alpha-y and
beta-x trade-offs), and over that extent the likelihood is far from Gaussian: a curved, flat-bottomed
valley. Its curvature at the maximum-likelihood estimate (the Laplace/CRB covariance
``inv(G.T W G)``) is systematically larger than the valley's real width — in the default deployment the
6-DoF ``ml`` position had a median NEES of 13 (consistent: 2.37), 30 % beyond 5 sigma — even though the
optimiser finds the global minimum (the cost at the truth is never below it). A second source is the
planar two-fold ambiguity: a second local minimum within the noise is a region the single Gaussian ignores.

What is reported instead
------------------------
The likelihood-ratio (Wilks) region, whose coverage holds far better than the Wald (curvature) one under
non-linearity: ``{t : Lambda(t) = min_R c(t, R) - c_min <= chi2_k(q)}`` (``c`` the Mahalanobis
reprojection cost, ``k`` the free position coordinates). :func:`profile_position_covariance` traces the
profile ``Lambda`` along rays from the estimate — 2k axis rays and the 2^k diagonals of the Laplace
ellipsoid's whitened frame, at fixed multiples of its radii — with the rotation optimised at every point
(:func:`lps.pose.fast.lm_refine`, rotation-only basis, all rays in one batch). The rays span
the two widest Laplace directions (the valley floor); the remaining position direction and the rotation
are optimised at every point, so the traced path follows the valley where it curves (for an ~11° field of
view it is nearly a sphere about the beacons: a receiver displaced sideways and tilted back toward them
sees almost the same image, and sits lower). On every ray it finds the point where ``Lambda`` reaches the
chi-square 95 % quantile by interpolating ``sqrt(Lambda)`` (linear in the radius for a Gaussian
likelihood); along the optimised direction the Laplace radius is kept. The covariance is the scatter
``S_L`` of these boundary points at level ``L`` (``(m/n) Σ_u x_u x_uᵀ / L`` over the n rays spanning the m
wide directions, plus the Laplace points of the stiff one), equal to the Laplace covariance when the
likelihood is Gaussian: then nothing changes. By the ray design (``Σ u uᵀ = (n/m) I``) the boundary points'
weighted mean of ``x_uᵀ S_L⁻¹ x_u / L`` is exactly 1: ``S_L`` is the ellipsoid with the traced region's
mean squared radius (in the valley's plane, the region's area ``½∮r² dθ``). The reported covariance is
``κ S_95`` with ``κ = max(1, tr(S_95⁻¹ S_5σ) / k)``: where the valley flattens beyond the 95 % region
(heavier tails than the Gaussian), the 5-sigma region's mean extent sets the scale, so that neither level
is promised tighter than the likelihood traces it. Every other local minimum of the cost whose likelihood
ratio is within the 95 % (else the 5-sigma) level is then put inside the ellipsoid of that level (a
second basin is not part of the valley's moments).

Why not enclose every boundary point (the rule until session 8): the largest ratio ``x_uᵀ S⁻¹ x_u / L``
of 8 rays is >= their mean 1 whenever the region is not exactly an ellipse, so a smallest enclosing factor
widens every mildly curved valley: on deploy/scenarios/beyond-ls4-irregular.toml at 10 dB (240 frames,
158 ``ml`` fixes, image points consistent: 2-D NEES median 1.50, chi2_2 1.39) its factor had median 1.47
and the fixes' median NEES was 1.63 (Laplace 2.66 with 1.3 % beyond 5 sigma; ``S_95`` alone 2.31, 91 %
inside; this rule 1.90, 93 %, 0 beyond 5 sigma, factor median 1.21); held-out generated scenarios at
10 dB had medians 0.85-0.99. ``S_95`` alone was too tight in the narrow-field 6-DoF case (the default
geometry's tests/test_pose_uncertainty: 1.7 % beyond 5 sigma, 88 % inside; with ``κ``: 0 %, 92 %).
Beyond the largest traced radius the profile is extrapolated as quadratic (conservative for a flattening
valley).

Nothing here is tuned: the levels are chi-square quantiles, the ray radii are multiples of the Laplace
radii, and the result reduces to the Laplace covariance for a Gaussian likelihood.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.stats import chi2, norm

from lps.pose.fast import lm_refine

__all__ = ["LEVEL_95", "LEVEL_5SIGMA", "enclose_alternatives", "noise_estimate_factor", "profile_position_covariance",
           "ray_design"]

# two-sided 5 sigma tail probability (5.7e-7), as a chi-square quantile per dimension
_P5 = 2.0 * norm.sf(5.0)
LEVEL_95 = {k: float(chi2.ppf(0.95, k)) for k in (1, 2, 3)}
LEVEL_5SIGMA = {k: float(chi2.isf(_P5, k)) for k in (1, 2, 3)}
# profile radii, in units of the Laplace radius along each ray (a Gaussian reaches chi2 level L at sqrt(L))
RAY_RADII = (1.0, 2.0, 3.0, 4.5, 6.5, 9.0, 13.0, 19.0)
# (the 95 % level of chi2_k is reached at sqrt(7.81) = 2.8 Laplace radii for k = 3; a flat valley further out)


def noise_estimate_factor(nu, k: int = 3, level: float = 0.95) -> np.ndarray:
    """Inflation of a covariance computed from an *estimated* noise covariance with ``nu`` degrees of freedom
    (``BeaconPeak.noise_dof``), so that its ``level`` ellipsoid keeps its coverage.

    The frame's noise covariance is one estimate shared by every beacon, so to first order the fix
    covariance is the true one times ``s ~ χ²_ν / ν``; the NEES against it is then ``k·F(k, ν)``-distributed
    (Hotelling), not ``χ²_k``, and the factor that puts the ``level`` quantile back is
    ``k·F⁻¹_{k,ν}(level) / χ²⁻¹_k(level)`` (1.052 for ν = 67, k = 3 at 95 %; 1.0 for ν → ∞). ``nu <= 0``
    (unknown) or not finite gives 1.

    >>> noise_estimate_factor([0.0, 67.0, 1e9]).round(3).tolist()
    [1.0, 1.052, 1.0]
    """
    # scipy.special's functions behind f.ppf and chi2.ppf (the same bits, without scipy.stats' ~0.1 ms of
    # argument handling per call: the image-point stage calls this once per batch)
    from scipy.special import fdtri, gammaincinv

    nu = np.asarray(nu, dtype=float)
    out = np.ones(nu.shape)
    ok = np.isfinite(nu) & (nu > 0.0)
    if ok.any():
        uniq, inv = np.unique(nu[ok], return_inverse=True)
        out[ok] = (k * fdtri(k, uniq, level) / (2.0 * gammaincinv(k / 2.0, level)))[inv]
    return out


def ray_design(k: int) -> np.ndarray:
    """Unit directions (n, k): the 2k axes and the 2^k diagonals; ``sum u u.T = (n / k) I``."""
    axes = [s * np.eye(k)[i] for i in range(k) for s in (1.0, -1.0)]
    diag = [np.array(c) / np.sqrt(k) for c in itertools.product((1.0, -1.0), repeat=k)] if k > 1 else []
    return np.array(axes + diag)


def _crossing(rho: np.ndarray, dc: np.ndarray, level: float) -> np.ndarray:
    """Radius (per ray) where the profile reaches ``level``; rho (m,), dc (rays, m) increasing in rho."""
    s = np.sqrt(np.maximum.accumulate(np.maximum(dc, 0.0), axis=1))
    s = np.concatenate([np.zeros((s.shape[0], 1)), s], axis=1)
    r = np.concatenate([[0.0], rho])
    target = np.sqrt(level)
    out = np.empty(s.shape[0])
    for j in range(s.shape[0]):
        i = int(np.searchsorted(s[j], target))
        if i >= len(r):   # not reached: extrapolate the last point as a quadratic profile (conservative)
            out[j] = r[-1] * target / max(s[j, -1], 1e-12)
        else:
            s0, s1 = s[j, i - 1], s[j, i]
            out[j] = r[i - 1] + (r[i] - r[i - 1]) * (target - s0) / max(s1 - s0, 1e-300)
    return out


def profile_position_covariance(beacons_m, image_points_mm, W, position_m, R, h_ap_mm: float, P_tt,
                                c_min: float, free=(0, 1, 2), rot_basis=None, extra=()):
    """Position covariance (3, 3) covering the likelihood-ratio regions (module doc).

    Parameters
    ----------
    beacons_m, image_points_mm, W : the used points (N, 3), (N, 2) and their information (N, 2, 2).
    position_m, R : the maximum-likelihood estimate; ``c_min`` its cost.
    P_tt : (3, 3) Laplace position covariance at the estimate.
    free : indices of the free position coordinates (a known height leaves (0, 1)).
    rot_basis : (6, m) rotation increments allowed in the profile (default all three; a level receiver: yaw).
    extra : further (position_m, delta_cost) local minima to enclose (the planar twin).

    Returns
    -------
    (3, 3) covariance (zero rows/columns for fixed coordinates) and a dict of diagnostics
    (``inflation``: the enclosing factor, ``open``: rays whose 95 % level was not reached).
    """
    plan = _profile_plan(position_m, P_tt, free, rot_basis)
    n = plan["T"].shape[0]
    t_opt, _, c, _ = lm_refine(beacons_m, np.broadcast_to(image_points_mm, (n,) + np.shape(image_points_mm)),
                               W, plan["T"], np.broadcast_to(R, (n, 3, 3)), h_ap_mm, basis=plan["basis"],
                               max_iter=10, tol=1e-8)
    return _profile_finish(plan, t_opt, c, c_min, extra)


def _profile_plan(position_m, P_tt, free=(0, 1, 2), rot_basis=None) -> dict:
    """The ray points (n, 3) and the increment basis of the profile of one estimate."""
    free = list(free)
    k = len(free)
    t_hat = np.asarray(position_m, float)
    P = np.asarray(P_tt, float)[np.ix_(free, free)]
    lam, V = np.linalg.eigh(0.5 * (P + P.T))
    lam = np.maximum(lam, 0.0)
    # the valley: the (up to) two widest Laplace directions are traced, the rest is optimised along
    m = min(2, k)
    Vw, lw = V[:, k - m:], lam[k - m:]
    Vs, ls = V[:, :k - m], lam[:k - m]
    U = ray_design(m)
    rho = np.asarray(RAY_RADII)
    steps = (U * np.sqrt(lw)) @ Vw.T                                    # (rays, k): Laplace radius per ray
    X = rho[None, :, None] * steps[:, None, :]
    n_r, n_p = X.shape[:2]
    T = np.repeat(t_hat[None], n_r * n_p, axis=0)
    T[:, free] += X.reshape(-1, k)
    if rot_basis is None:
        rot_basis = np.eye(6)[:, 3:]
    rot_basis = np.asarray(rot_basis, float)
    Bs = np.zeros((6, k - m))
    Bs[free, :] = Vs
    basis = np.concatenate([Bs, rot_basis], axis=1)
    return dict(free=free, k=k, m=m, t_hat=t_hat, Vs=Vs, ls=ls, U=U, rho=rho, n_r=n_r, n_p=n_p, T=T,
                basis=basis)


def _profile_finish(plan: dict, t_opt, c, c_min: float, extra=(), enclose: bool = False):
    """The traced profile's covariance (module doc): ``κ S_95``. ``enclose=True``: ``κ`` is instead the
    smallest factor putting every traced 95 % boundary point inside (the rule of a fix until session 8),
    which the 6-DoF tracker's posterior keeps (:meth:`lps.pose.tracking.PoseTracker`): with the moments
    rule its 20 Hz posterior was overconfident (default deployment at a 50 ms sync: 81 % of fixes inside
    the 95 % ellipsoid, 1.5 % beyond 5 sigma; with this one 6 of 6 methods met)."""
    free, k, m, t_hat, Vs, ls, U, rho, n_r, n_p = (plan[x] for x in ("free", "k", "m", "t_hat", "Vs", "ls", "U",
                                                                    "rho", "n_r", "n_p"))
    dc = (c - c_min).reshape(n_r, n_p)
    dc = np.where(np.isfinite(dc), dc, np.inf)
    path = (t_opt[:, free] - t_hat[free]).reshape(n_r, n_p, k)
    path = np.concatenate([np.zeros((n_r, 1, k)), path], axis=1)
    r_all = np.concatenate([[0.0], rho])
    l95, l5 = LEVEL_95[k], LEVEL_5SIGMA[k]

    def boundary(level):
        r = _crossing(rho, dc, level)
        pts = np.empty((n_r, k))
        for j in range(n_r):
            i = int(np.searchsorted(r_all, r[j]))
            if i >= len(r_all):   # beyond the traced path: continue its last segment
                i = len(r_all) - 1
            f = (r[j] - r_all[i - 1]) / (r_all[i] - r_all[i - 1])
            pts[j] = path[j, i - 1] + f * (path[j, i] - path[j, i - 1])
        sp = [s * np.sqrt(level * ls[i]) * Vs[:, i] for i in range(k - m) for s in (1.0, -1.0)]
        return pts, np.array(sp).reshape(-1, k)

    def scatter(level):     # normalised so that a Gaussian likelihood gives back P exactly
        B, Sp = boundary(level)
        S = (m / len(U)) * (B.T @ B) / level + (0.5 * (Sp.T @ Sp) / level if len(Sp) else 0.0)
        return 0.5 * (S + S.T)

    S = scatter(l95)
    Si = np.linalg.inv(S)
    if enclose:
        kappa = 1.0
        for pts in boundary(l95):
            if len(pts):
                kappa = max(kappa, float(np.max(np.einsum("ui,ij,uj->u", pts, Si, pts))) / l95)
    else:   # the 5-sigma region's mean extent where the valley flattens beyond the 95 % one (module doc)
        kappa = max(1.0, float(np.trace(Si @ scatter(l5))) / k)
    for t_alt, dcost in extra:
        if dcost <= l5:
            x = (np.asarray(t_alt, float) - t_hat)[free]
            lev = l95 if dcost <= l95 else l5
            kappa = max(kappa, float(x @ Si @ x) / lev)
    C = np.zeros((3, 3))
    C[np.ix_(free, free)] = kappa * S
    return C, {"inflation": kappa, "open": int(np.sum(dc[:, -1] < l95))}




def profile_batch(beacons_m, image_points_mm, W, positions_m, Rs, h_ap_mm: float, P_tts, c_mins, free=(0, 1, 2),
                  rot_basis=None, extras=None):
    """:func:`profile_position_covariance` for F estimates at once (one :func:`lps.pose.fast.lm_refine`).

    ``beacons_m`` (N, 3); ``image_points_mm`` (F, N, 2) and ``W`` (F, N, 2, 2) (zero weight: missing point).
    """
    F = len(positions_m)
    plans = [_profile_plan(positions_m[f], P_tts[f], free, rot_basis) for f in range(F)]
    n = plans[0]["T"].shape[0]
    T = np.concatenate([pl["T"] for pl in plans])
    A = np.concatenate([np.broadcast_to(pl["basis"], (n,) + pl["basis"].shape) for pl in plans])
    Pp = np.repeat(np.asarray(image_points_mm, float), n, axis=0)
    Wp = np.repeat(np.asarray(W, float), n, axis=0)
    R0 = np.repeat(np.asarray(Rs, float), n, axis=0)
    t_opt, _, c, _ = lm_refine(beacons_m, Pp, Wp, T, R0, h_ap_mm, basis=A, max_iter=10, tol=1e-8)
    extras = extras or [()] * F
    return [_profile_finish(plans[f], t_opt[f * n:(f + 1) * n], c[f * n:(f + 1) * n], c_mins[f], extras[f])
            for f in range(F)]


def enclose_alternatives(C_tt, position_m, extra, free=(0, 1, 2)):
    """Smallest enlargement of ``C_tt`` whose ellipsoids contain the plausible other minima (module doc)."""
    free = list(free)
    k = len(free)
    Ci = np.linalg.pinv(C_tt[np.ix_(free, free)])
    kappa = 1.0
    for t_alt, dcost in extra:
        if dcost <= LEVEL_5SIGMA[k]:
            x = (np.asarray(t_alt, float) - np.asarray(position_m, float))[free]
            lev = LEVEL_95[k] if dcost <= LEVEL_95[k] else LEVEL_5SIGMA[k]
            kappa = max(kappa, float(x @ Ci @ x) / lev)
    return kappa * np.asarray(C_tt, float)


def with_position_block(C6: np.ndarray, C_tt_new: np.ndarray, free=(0, 1, 2)) -> np.ndarray:
    """The 6x6 covariance with its position block replaced by ``C_tt_new``, kept positive semi-definite.

    ``C' = T C T.T`` with ``T = blockdiag(M, I)``, ``M = C_new^(1/2) C_tt^(-1/2)`` on the free coordinates: the
    position-rotation correlations are carried along (a wider position valley is the same valley).
    """
    free = list(free)
    C6 = np.asarray(C6, float)
    A = C6[np.ix_(free, free)]
    Bn = np.asarray(C_tt_new, float)[np.ix_(free, free)]
    La = np.linalg.cholesky(0.5 * (A + A.T))
    Lb = np.linalg.cholesky(0.5 * (Bn + Bn.T))
    M = Lb @ np.linalg.inv(La)
    T = np.eye(6)
    T[np.ix_(free, free)] = M
    out = T @ C6 @ T.T
    return 0.5 * (out + out.T)


def aoa_covariance(beacons_m, image_points_mm, h_ap_mm: float, sigma_p, solver) -> np.ndarray:
    """Covariance (6, 6) of the AoA pose by propagating the image-point covariances through its LSE.

    The AoA estimate (thesis §4.3.1, Eqs. 4.42-4.56) is a smooth function ``theta = g(p)`` of the 2N image
    coordinates; its first-order covariance is ``J Sigma_p J.T`` with ``J = dg/dp`` (central differences,
    step 1e-6 of the image-point spread) and ``Sigma_p`` block-diagonal from the image points' own 2 x 2
    covariances. alpha and beta are zero by the model (zero rows and columns).
    """
    p = np.asarray(image_points_mm, float)
    n = len(p)
    Sp = np.asarray(sigma_p, float)
    spread = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    eps = 1e-6 * max(spread, 1e-6)

    from lps.pose.aoa import solve_aoa, solve_aoa_batch

    if solver is solve_aoa:   # all 4N perturbed solves in one vectorised call (the same numbers)
        D = np.concatenate([np.eye(2 * n), -np.eye(2 * n)]) * eps
        t_, g_ = solve_aoa_batch(beacons_m, p[None] + D.reshape(-1, n, 2), h_ap_mm)
        G = np.column_stack([t_, g_])
        up, dn = G[:2 * n], G[2 * n:]
    else:
        def g(pp):
            t, R, _ = solver(beacons_m, pp, h_ap_mm)
            return np.array([t[0], t[1], t[2], np.arctan2(R[1, 0], R[0, 0])])

        up = np.array([g(p + e.reshape(n, 2)) for e in np.eye(2 * n) * eps])
        dn = np.array([g(p - e.reshape(n, 2)) for e in np.eye(2 * n) * eps])
    diff = up - dn
    diff[:, 3] = np.arctan2(np.sin(diff[:, 3]), np.cos(diff[:, 3]))
    J = (diff / (2 * eps)).T
    Sig = np.zeros((2 * n, 2 * n))
    for i in range(n):
        Sig[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Sp[i]
    C4 = J @ Sig @ J.T
    C = np.zeros((6, 6))
    idx = [0, 1, 2, 5]
    C[np.ix_(idx, idx)] = 0.5 * (C4 + C4.T)
    return C


def _ml_minima(b, p, h_ap_mm, sigma_mm, constraints, t_loc, R_loc, W):
    """The frame's maximum-likelihood minimum and its other distinct minima (position, cost) for a closed form.

    The closed form's refinement reaches *a* local minimum; the likelihood's global one may lie in another
    basin (at 10 dB a planar twin or a tilt-flip basin can win). The starts are the ``ml`` method's own
    (every applicable closed form, :func:`lps.pose._closed_form`) plus the closed form's local minimum; the
    lowest Mahalanobis cost is the ML point. Returns ``(t, R, [(t_other, R_other, cost), ...])``.
    """
    from lps.errors import LpsError
    from lps.pose import IPPE_PLANARITY_TOL, _closed_form, _planarity
    from lps.pose._result import candidate, same_pose
    from lps.pose.fast import batch_cost

    n = len(b)
    cands = [candidate(b, p, t_loc, R_loc, h_ap_mm, "local")]
    try:
        cands += _closed_form("ml", b, p, h_ap_mm, n, _planarity(b) <= IPPE_PLANARITY_TOL, sigma_mm, None,
                              constraints)[0]
    except LpsError:
        pass
    T = np.array([c.position_m for c in cands])
    Rs = np.array([c.R for c in cands])
    cost = batch_cost(np.broadcast_to(b, (len(cands),) + b.shape), np.broadcast_to(p, (len(cands),) + p.shape),
                      np.broadcast_to(W, (len(cands),) + W.shape), T, Rs, h_ap_mm)
    order = [i for i in np.argsort(cost) if np.isfinite(cost[i])]
    uniq = []
    for i in order:
        if not any(same_pose(cands[i], cands[j], 1e-6 * max(1.0, np.linalg.norm(cands[j].position_m)), 1e-6)
                   for j in uniq):
            uniq.append(i)
    if not uniq:
        return t_loc, R_loc, []
    g = uniq[0]
    return cands[g].position_m, cands[g].R, [(cands[i].position_m, cands[i].R, float(cost[i])) for i in uniq[1:]]


def fix_covariance(method: str, beacons_m, image_points_mm, h_ap_mm: float, best, others, sigma_mm,
                   constraints=None, search: bool = True):
    """The reported (6, 6) covariance of a fix over (x, y, z, alpha, beta, gamma), or None.

    ``ml`` (any constraints): the Laplace covariance (CRB at the estimate, :func:`lps.pose.ml.ml_covariance`)
    with its position block replaced by :func:`profile_position_covariance`, which also encloses the other
    local minima (IPPE's planar twin, P3P roots) that the likelihood does not exclude. Closed forms (IPPE,
    EPnP, SQPnP, RPnP): the same analysis at the frame's maximum-likelihood pose (the lowest minimum over
    the closed form's own refinement and every start ``ml`` uses, :func:`_ml_minima`; ``search=False``
    keeps the closed form's own minimum, for a prior-chosen root without redundancy), enclosing the other
    minima as for ``ml``, plus ``d d.T`` for their known offset ``d`` from it (their error is the ML error
    plus ``d``: a closed form that landed in a basin the likelihood rejects is not reported as if its
    basin held the truth). AoA: the
    image-point covariances propagated through its LSE (:func:`aoa_covariance`), taken at least as wide as
    the level-receiver likelihood analysis (plus AoA's offset from its ML point): a covariance must be
    honest about the likelihood, and the linear propagation alone is not where that is curved.
    """
    from lps.pose.aoa import solve_aoa
    from lps.pose.crb import information_matrices
    from lps.pose.fast import basis_for, batch_cost, lm_refine
    from lps.pose.ml import check_constraints, fixed_indices
    from lps.pose._result import candidate
    from lps.conventions import rot_z
    from lps.errors import LpsError

    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    n = len(b)
    cons = check_constraints(constraints)
    level = bool(cons.get("level")) or method == "aoa"
    zfix = "z_m" in cons
    fixed = tuple(sorted(set(fixed_indices(cons)) | ({3, 4} if level else set())))
    W = information_matrices(sigma_mm, n)
    t0 = np.asarray(best.position_m, float)
    R0 = np.asarray(best.R, float)
    if method == "ml":
        t_ml, R_ml = t0, R0
    else:
        if level:
            R0 = rot_z(float(np.arctan2(R0[1, 0], R0[0, 0])))
        t_, R_, _, conv = lm_refine(b, p, W, t0[None], R0[None], h_ap_mm, basis=basis_for(level, zfix))
        if not conv[0]:   # a slow valley: carry on from where the budget ended before giving up
            t_, R_, _, conv = lm_refine(b, p, W, t_, R_, h_ap_mm, basis=basis_for(level, zfix), max_iter=200)
            if not conv[0]:
                return None
        t_ml, R_ml = t_[0], R_[0]
        if search:
            t_ml, R_ml, minima = _ml_minima(b, p, h_ap_mm, sigma_mm, dict(cons, level=True) if level else cons,
                                            t_ml, R_ml, W)
            others = list(others or []) + [candidate(b, p, t_, R_, h_ap_mm, "ml") for t_, R_, _ in minima]
    free = [0, 1] if zfix else [0, 1, 2]
    rot_basis = np.eye(6)[:, 5:] if level else np.eye(6)[:, 3:]
    try:
        t_ml, R_ml, c_min, C6, plan, t_opt, c_prof = _likelihood_analysis(b, p, W, t_ml, R_ml, h_ap_mm, sigma_mm,
                                                                          fixed, free, rot_basis)
    except (LpsError, np.linalg.LinAlgError):
        return None
    extra = []
    for c in others or []:
        ca = float(batch_cost(b[None], p[None], W[None], np.asarray(c.position_m)[None],
                              np.asarray(c.R)[None], h_ap_mm)[0])
        if np.isfinite(ca):
            extra.append((c.position_m, max(ca - c_min, 0.0)))
    try:
        Cp, _ = _profile_finish(plan, t_opt, c_prof, c_min, extra)
        C = with_position_block(C6, Cp, free)
    except np.linalg.LinAlgError:
        return None
    d = t0 - t_ml
    C[:3, :3] += np.outer(d, d)
    if method == "aoa":
        try:
            Ca = aoa_covariance(b, p, h_ap_mm, np.linalg.inv(W), solve_aoa)
        except LpsError:
            return None
        # the wider of the two along every direction: C_a + the part of C that C_a does not cover
        C = _cover(Ca, C)
    if not np.all(np.isfinite(C)):
        return None
    return 0.5 * (C + C.T)



def _likelihood_analysis(b, p, W, t_ml, R_ml, h_ap_mm, sigma_mm, fixed, free, rot_basis):
    """The ML point's cost, Laplace covariance and traced profile (what :func:`fix_covariance` needs).

    Depends on the frame's points, their information and the constraints only; within a frame memo
    (:mod:`lps.pose.memo`) the analysis of a minimum already analysed for another method is reused: the
    same minimum is recognised by its position within 1e-3 of the smallest Laplace standard deviation and
    its rotation within 1e-6 rad (distinct minima lie several standard deviations apart; methods reaching
    the same one differ by the refinement's convergence, ~1e-10). Returns
    (t_ml, R_ml, c_min, C6, plan, t_opt, c) with the analysed minimum's t_ml, R_ml.
    """
    from lps.pose import memo
    from lps.pose._result import rotation_distance_rad
    from lps.pose.crb import fisher_information, invert_free
    from lps.pose.fast import batch_cost

    key = (memo.key_of("analysis", b, p, W, float(h_ap_mm), tuple(fixed), tuple(free), rot_basis)
           if memo.active() else None)
    entries = memo.lookup(key) if key is not None else memo._MISSING
    if entries is not memo._MISSING:
        for e in entries:
            C6 = e[3]
            sd = float(np.sqrt(max(np.min(np.diag(C6)[free]), 0.0)))
            if (np.max(np.abs(e[0] - t_ml)) <= 1e-3 * sd
                    and rotation_distance_rad(e[1], R_ml) <= 1e-6):
                return e
    c_min = float(batch_cost(b[None], p[None], W[None], t_ml[None], R_ml[None], h_ap_mm)[0])
    C6 = invert_free(fisher_information(b, t_ml, R_ml, h_ap_mm, sigma_mm), fixed)
    if key is not None and memo.collecting():
        # batched passes (lps.pose.memo): the same minimum queued by another method this frame is analysed
        # once — its profile, not a second one (the same point exactly queues the same rows anyway)
        pkey = ("pending",) + key
        pend = memo.lookup(pkey)
        pend = [] if pend is memo._MISSING else pend
        queued = False
        for t_o, R_o, sd, c_o, C6_o in pend:
            same = np.array_equal(t_o, t_ml) and np.array_equal(R_o, R_ml)
            queued |= same
            if not same and np.max(np.abs(t_o - t_ml)) <= 1e-3 * sd and rotation_distance_rad(R_o, R_ml) <= 1e-6:
                # analyse the queued one (its rows, once solved, complete it here: it is what the method
                # that queued it finds in the memo afterwards, as when the methods run one by one)
                t_ml, R_ml, c_min, C6 = t_o, R_o, c_o, C6_o
                queued = True
                break
        if not queued:
            memo.store(pkey, pend + [(np.array(t_ml, float), np.array(R_ml, float),
                                      float(np.sqrt(max(np.min(np.diag(C6)[free]), 0.0))), c_min, C6)])
    plan = _profile_plan(t_ml, C6[:3, :3], free, rot_basis)
    n = plan["T"].shape[0]
    t_opt, _, c, _ = lm_refine(b, np.broadcast_to(p, (n,) + np.shape(p)), W, plan["T"],
                               np.broadcast_to(R_ml, (n, 3, 3)), h_ap_mm, basis=plan["basis"], max_iter=10,
                               tol=1e-8)
    e = (np.array(t_ml, float), np.array(R_ml, float), c_min, C6, plan, t_opt, c)
    if key is not None:
        memo.store(key, (entries if entries is not memo._MISSING else []) + [e])
    return e

def _cover(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A covariance at least as wide as both A and B in every direction (on B's support): A + (B - A)_+."""
    D = B - A
    w, V = np.linalg.eigh(0.5 * (D + D.T))
    return A + (V * np.maximum(w, 0.0)) @ V.T



def ml_covariances_batch(beacons_m, image_points_mm, h_ap_mm: float, sigma_mm, used, bests, others,
                         constraints=None):
    """:func:`fix_covariance` of method ``ml`` for F frames of one receiver, the profiles in one batch.

    ``image_points_mm`` (F, N, 2), ``sigma_mm`` (F, N, 2, 2), ``used`` (F, N) bool, ``bests``/``others`` the
    chosen candidates per frame. Returns a list of (6, 6) covariances (None where it cannot be given).
    """
    from lps.errors import LpsError
    from lps.pose.crb import fisher_information, information_matrices, invert_free
    from lps.pose.fast import batch_cost
    from lps.pose.ml import check_constraints, fixed_indices

    b = np.asarray(beacons_m, float)
    used = np.asarray(used, bool)
    P = np.where(used[..., None], np.asarray(image_points_mm, float), 0.0)
    F, N = P.shape[:2]
    cons = check_constraints(constraints)
    level, zfix = bool(cons.get("level")), "z_m" in cons
    fixed = fixed_indices(cons)
    free = [0, 1] if zfix else [0, 1, 2]
    rot_basis = np.eye(6)[:, 5:] if level else np.eye(6)[:, 3:]
    W = np.zeros((F, N, 2, 2))
    out: list = [None] * F
    rows, C6s, cmins, extras = [], [], [], []
    for f in range(F):
        u = used[f]
        sf = np.asarray(sigma_mm[f], float)[u]
        try:
            W[f, u] = information_matrices(sf, int(u.sum()))
            C6 = invert_free(fisher_information(b[u], bests[f].position_m, bests[f].R, h_ap_mm, sf), fixed)
        except LpsError:
            continue
        cm = float(batch_cost(b[None], P[f][None], W[f][None], bests[f].position_m[None], bests[f].R[None],
                              h_ap_mm)[0])
        ex = []
        for c in others[f] or []:
            ca = float(batch_cost(b[None], P[f][None], W[f][None], np.asarray(c.position_m)[None],
                                  np.asarray(c.R)[None], h_ap_mm)[0])
            if np.isfinite(ca):
                ex.append((c.position_m, max(ca - cm, 0.0)))
        rows.append(f)
        C6s.append(C6)
        cmins.append(cm)
        extras.append(ex)
    if not rows:
        return out
    try:
        res = profile_batch(b, P[rows], W[rows], [bests[f].position_m for f in rows], [bests[f].R for f in rows],
                            h_ap_mm, [C[:3, :3] for C in C6s], cmins, free=free, rot_basis=rot_basis,
                            extras=extras)
    except np.linalg.LinAlgError:
        return out
    for f, C6, (Cp, _) in zip(rows, C6s, res):
        try:
            C = with_position_block(C6, Cp, free)
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(C)):
            out[f] = C
    return out


# ---------------------------------------------------------------------------------------------------------
# The same analysis for a stack of frames (issue 15: the pose service's batches). Each function is its
# one-frame counterpart's arithmetic vectorised over a leading frame axis (the same numbers to rounding;
# tests/test_pose_fleet.py); nothing is decided differently.

def profile_plans_batch(positions_m, P_tts, free=(0, 1, 2), rot_basis=None) -> dict:
    """:func:`_profile_plan` of F estimates: the same keys, each with a leading frame axis (``T`` is
    (F * n, 3), frame-major) except the shared ``free``, ``k``, ``m``, ``U``, ``rho``, ``n_r``, ``n_p``."""
    free = list(free)
    k = len(free)
    t_hat = np.asarray(positions_m, float).reshape(-1, 3)
    F = len(t_hat)
    P = np.asarray(P_tts, float)[:, free][:, :, free]
    lam, V = np.linalg.eigh(0.5 * (P + np.swapaxes(P, 1, 2)))
    lam = np.maximum(lam, 0.0)
    m = min(2, k)
    Vw, lw = V[:, :, k - m:], lam[:, k - m:]
    Vs, ls = V[:, :, :k - m], lam[:, :k - m]
    U = ray_design(m)
    rho = np.asarray(RAY_RADII)
    steps = (U[None] * np.sqrt(lw)[:, None, :]) @ np.swapaxes(Vw, 1, 2)          # (F, rays, k)
    X = rho[None, None, :, None] * steps[:, :, None, :]
    n_r, n_p = X.shape[1:3]
    T = np.repeat(t_hat[:, None], n_r * n_p, axis=1)
    T[:, :, free] += X.reshape(F, -1, k)
    rot_basis = np.eye(6)[:, 3:] if rot_basis is None else np.asarray(rot_basis, float)
    Bs = np.zeros((F, 6, k - m))
    Bs[:, free, :] = Vs
    basis = np.concatenate([Bs, np.broadcast_to(rot_basis, (F,) + rot_basis.shape)], axis=2)
    return dict(free=free, k=k, m=m, t_hat=t_hat, Vs=Vs, ls=ls, U=U, rho=rho, n_r=n_r, n_p=n_p,
                T=T.reshape(-1, 3), basis=basis)


def profile_finish_batch(plan: dict, t_opt, c, c_min, extras=None):
    """:func:`_profile_finish` of the F frames of :func:`profile_plans_batch`: ``t_opt`` (F * n, 3), ``c``
    (F * n,), ``c_min`` (F,), ``extras`` one list of (position_m, delta_cost) per frame. Returns the (F, 3, 3)
    position covariances."""
    free, k, m, t_hat, Vs, ls, U, rho, n_r, n_p = (plan[x] for x in ("free", "k", "m", "t_hat", "Vs", "ls", "U",
                                                                    "rho", "n_r", "n_p"))
    F = len(t_hat)
    dc = (np.asarray(c, float).reshape(F, -1) - np.asarray(c_min, float)[:, None]).reshape(F, n_r, n_p)
    dc = np.where(np.isfinite(dc), dc, np.inf)
    path = (np.asarray(t_opt, float).reshape(F, n_r * n_p, 3)[:, :, free] - t_hat[:, None, free]).reshape(F, n_r, n_p, k)
    path = np.concatenate([np.zeros((F, n_r, 1, k)), path], axis=2)
    r_all = np.concatenate([[0.0], rho])
    l95, l5 = LEVEL_95[k], LEVEL_5SIGMA[k]
    # _crossing, every frame and ray at once (searchsorted on a non-decreasing row: the count below)
    s = np.sqrt(np.maximum.accumulate(np.maximum(dc, 0.0), axis=2))
    s = np.concatenate([np.zeros((F, n_r, 1)), s], axis=2)

    def scatter(level):     # _profile_finish's scatter(level), every frame at once
        target = np.sqrt(level)
        i = np.sum(s < target, axis=2)
        reached = i < len(r_all)
        ic = np.minimum(i, len(r_all) - 1)
        s0 = np.take_along_axis(s, (ic - 1)[..., None], axis=2)[..., 0]
        s1 = np.take_along_axis(s, ic[..., None], axis=2)[..., 0]
        r_in = r_all[ic - 1] + (r_all[ic] - r_all[ic - 1]) * (target - s0) / np.maximum(s1 - s0, 1e-300)
        r_out = r_all[-1] * target / np.maximum(s[..., -1], 1e-12)
        r = np.where(reached, r_in, r_out)                                             # (F, n_r)
        # boundary(): the traced path at those radii
        j = np.minimum(np.sum(r_all < r[..., None], axis=2), len(r_all) - 1)
        fr = (r - r_all[j - 1]) / (r_all[j] - r_all[j - 1])
        p0 = np.take_along_axis(path, (j - 1)[..., None, None], axis=2)[:, :, 0]
        p1 = np.take_along_axis(path, j[..., None, None], axis=2)[:, :, 0]
        B = p0 + fr[..., None] * (p1 - p0)                                             # (F, n_r, k)
        sp = [sg * np.sqrt(level * ls[:, q])[:, None] * Vs[:, :, q] for q in range(k - m) for sg in (1.0, -1.0)]
        Sp = np.stack(sp, axis=1) if sp else np.zeros((F, 0, k))
        S = (m / len(U)) * (np.swapaxes(B, 1, 2) @ B) / level
        if Sp.shape[1]:
            S = S + 0.5 * (np.swapaxes(Sp, 1, 2) @ Sp) / level
        return 0.5 * (S + np.swapaxes(S, 1, 2))

    S = scatter(l95)
    Si = np.linalg.inv(S)
    kappa = np.maximum(1.0, np.trace(Si @ scatter(l5), axis1=1, axis2=2) / k)   # _profile_finish
    for f, ex in enumerate(extras or ()):
        for t_alt, dcost in ex:
            if dcost <= l5:
                x = (np.asarray(t_alt, float) - t_hat[f])[free]
                lev = l95 if dcost <= l95 else l5
                kappa[f] = max(kappa[f], float(x @ Si[f] @ x) / lev)
    C = np.zeros((F, 3, 3))
    C[:, np.array(free)[:, None], np.array(free)[None, :]] = kappa[:, None, None] * S
    return C


def with_position_blocks(C6, C_tt_new, free=(0, 1, 2)) -> np.ndarray:
    """:func:`with_position_block` of a stack (F, 6, 6) and (F, 3, 3); raises ``LinAlgError`` if any fails."""
    free = list(free)
    C6 = np.asarray(C6, float)
    ix = (slice(None), np.array(free)[:, None], np.array(free)[None, :])
    A = C6[ix]
    Bn = np.asarray(C_tt_new, float)[ix]
    La = np.linalg.cholesky(0.5 * (A + np.swapaxes(A, 1, 2)))
    Lb = np.linalg.cholesky(0.5 * (Bn + np.swapaxes(Bn, 1, 2)))
    M = Lb @ np.linalg.inv(La)
    T = np.tile(np.eye(6), (len(C6), 1, 1))
    T[ix] = M
    out = T @ C6 @ np.swapaxes(T, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def aoa_covariances_batch(beacons_m, image_points_mm, h_ap_mm: float, sigma_p) -> np.ndarray:
    """:func:`aoa_covariance` (solver :func:`lps.pose.aoa.solve_aoa`) of F frames of the same used beacons:
    ``image_points_mm`` (F, n, 2), ``sigma_p`` (F, n, 2, 2); every frame's 4n perturbed solves in one
    :func:`lps.pose.aoa.solve_aoa_batch` call. Returns (F, 6, 6); raises ``LpsError`` as it does."""
    from lps.pose.aoa import solve_aoa_batch

    sets, eps = aoa_perturbed_sets(image_points_mm)
    t_, g_ = solve_aoa_batch(beacons_m, sets, h_ap_mm)
    return aoa_covariances_from(t_, g_, eps, sigma_p)


def aoa_perturbed_sets(image_points_mm):
    """The 4n image-point sets per frame (F * 4n, n, 2) that :func:`aoa_covariance` solves (central differences,
    step ``eps`` (F,) = 1e-6 of the spread), and ``eps``."""
    P = np.asarray(image_points_mm, float)
    F, n = P.shape[:2]
    spread = np.sqrt(np.mean(np.sum((P - P.mean(axis=1, keepdims=True)) ** 2, axis=2), axis=1))
    eps = 1e-6 * np.maximum(spread, 1e-6)
    D = np.concatenate([np.eye(2 * n), -np.eye(2 * n)])[None] * eps[:, None, None]   # (F, 4n, 2n)
    return (P[:, None] + D.reshape(F, 4 * n, n, 2)).reshape(-1, n, 2), eps


def aoa_covariances_from(t_, g_, eps, sigma_p) -> np.ndarray:
    """:func:`aoa_covariance` (F, 6, 6) from the AoA solutions (t (F * 4n, 3), gamma (F * 4n,)) of
    :func:`aoa_perturbed_sets`."""
    Sp = np.asarray(sigma_p, float)
    F, n = Sp.shape[:2]
    G = np.concatenate([t_, g_[:, None]], axis=1).reshape(F, 4 * n, 4)
    diff = G[:, :2 * n] - G[:, 2 * n:]
    diff[..., 3] = np.arctan2(np.sin(diff[..., 3]), np.cos(diff[..., 3]))
    J = np.swapaxes(diff / (2 * eps)[:, None, None], 1, 2)                              # (F, 4, 2n)
    Sig = np.zeros((F, 2 * n, 2 * n))
    for i in range(n):
        Sig[:, 2 * i:2 * i + 2, 2 * i:2 * i + 2] = Sp[:, i]
    C4 = J @ Sig @ np.swapaxes(J, 1, 2)
    C = np.zeros((F, 6, 6))
    idx = np.array([0, 1, 2, 5])
    C[:, idx[:, None], idx[None, :]] = 0.5 * (C4 + np.swapaxes(C4, 1, 2))
    return C


def cover_batch(A, B) -> np.ndarray:
    """:func:`_cover` of stacks (F, 6, 6)."""
    D = B - A
    w, V = np.linalg.eigh(0.5 * (D + np.swapaxes(D, 1, 2)))
    return A + (V * np.maximum(w, 0.0)[:, None, :]) @ np.swapaxes(V, 1, 2)
