"""Maximum-likelihood pose: Mahalanobis-weighted reprojection least squares (thesis §4.3.2, iterative PnP).

Minimises ``sum_i r_i.T inv(Sigma_i) r_i`` with ``r_i = p_i - project(b_i; t, R)`` over the 6-DoF pose
(``scipy.optimize.least_squares``, Levenberg-Marquardt; rotation as a rotation vector about the start,
so there is no gimbal lock in the search). Started from every closed-form candidate (both IPPE solutions
for coplanar beacons, EPnP, SQPnP, the RPnP roots, AoA for a level receiver, the prior): the refined
candidates are scored like the closed-form ones (:func:`lps.pose._result.choose`), so the planar and P3P
ambiguities stay explicit.

Covariance: ``inv(G.T W G)`` with ``G`` the image Jacobian over (x, y, z, alpha, beta, gamma) at the
estimate (:func:`lps.pose.crb.image_jacobian`), i.e. the CRB evaluated at the estimate. Without
``sigma_mm`` the weights are 1 and the covariance is scaled by the residual variance
``SSR / (2N - n_free)`` (None when there are no spare equations).

Constraints (``constraints`` dict): ``{"level": True}`` fixes alpha = beta = 0 (4-DoF: x, y, z, gamma);
``{"z_m": h}`` fixes the height. Fixed parameters have zero covariance rows and columns.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from lps.conventions import euler_from_rotation, rot_z
from lps.errors import ConfigError, LpsError
from lps.pose._result import PoseCandidate, candidate, same_pose
from lps.pose.crb import _drot, fisher_information, information_matrices, invert_free

__all__ = ["check_constraints", "ml_candidates", "ml_covariance", "refine", "refine_fast", "refine_with_ratios"]


def check_constraints(constraints) -> dict:
    """Validated constraints: keys ``level`` (bool) and ``z_m`` (finite float)."""
    if constraints is None:
        return {}
    if not isinstance(constraints, dict):
        raise ConfigError("constraints", f"must be a dict, got {type(constraints).__name__}")
    unknown = set(constraints) - {"level", "z_m"}
    if unknown:
        raise ConfigError("constraints", f"unknown keys {sorted(unknown)} (known: level, z_m)")
    out = {}
    if constraints.get("level"):
        out["level"] = True
    if constraints.get("z_m") is not None:
        z = float(constraints["z_m"])
        if not np.isfinite(z):
            raise ConfigError("constraints.z_m", "must be finite")
        out["z_m"] = z
    return out


def fixed_indices(constraints: dict) -> tuple[int, ...]:
    fx = []
    if "z_m" in constraints:
        fx.append(2)
    if constraints.get("level"):
        fx += [3, 4]
    return tuple(fx)


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (cheap: called for every residual evaluation)."""
    th = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    th = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    return np.eye(3) - ((1.0 - np.cos(th)) / th**2) * K + ((th - np.sin(th)) / th**3) * (K @ K)


def _whitener(W: np.ndarray) -> np.ndarray:
    """L_i with L_i.T L_i = W_i, so that |L_i r_i|^2 = r_i.T W_i r_i (a rank-1 W_i, one measured axis of a
    half-saturated beacon, :func:`refine_with_ratios`: from its eigen-decomposition)."""
    try:
        return np.swapaxes(np.linalg.cholesky(W), 1, 2)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(W)
        return np.sqrt(np.maximum(lam, 0.0))[..., :, None] * np.swapaxes(V, 1, 2)


def refine(beacons_m, image_points_mm, h_ap_mm, start: PoseCandidate, W=None, constraints=None,
           ) -> PoseCandidate:
    """Levenberg-Marquardt refinement of one starting pose (see module doc). ``W``: (N, 2, 2) information."""
    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    n = len(b)
    cons = check_constraints(constraints)
    L = _whitener(np.broadcast_to(np.eye(2), (n, 2, 2)) if W is None else W)
    t0 = np.asarray(start.position_m, float).copy()
    R0 = np.asarray(start.R, float)
    level = cons.get("level", False)
    zfix = cons.get("z_m")
    if zfix is not None:
        t0[2] = zfix

    def unpack(u):
        k = 2 if zfix is not None else 3
        t = np.array([u[0], u[1], zfix if zfix is not None else u[2]])
        if level:
            return t, rot_z(u[k])
        return t, R0 @ _rotvec_matrix(u[k:k + 3])

    u0 = list(t0[:2]) + ([] if zfix is not None else [t0[2]])
    u0 += [euler_from_rotation(R0)[2]] if level else [0.0, 0.0, 0.0]
    u0 = np.array(u0, float)

    def resid(u):
        t, R = unpack(u)
        q = (b - t) @ R
        Z = np.where(q[:, 2] > 1e-9, q[:, 2], 1e-9)  # beacons behind: huge residual, no NaN
        e = p + h_ap_mm * q[:, :2] / Z[:, None]
        return np.einsum("nab,nb->na", L, e).ravel()

    def jac(u):
        t, R = unpack(u)
        d = b - t
        q = d @ R
        Z = np.where(q[:, 2] > 1e-9, q[:, 2], 1e-9)
        de_dq = np.zeros((n, 2, 3))  # e = p + f q_xy / q_z
        de_dq[:, 0, 0] = de_dq[:, 1, 1] = h_ap_mm / Z
        de_dq[:, :, 2] = -h_ap_mm * q[:, :2] / (Z * Z)[:, None]
        cols = [-R.T[None, :, :]]  # d q / d t
        k = 2 if zfix is not None else 3
        if zfix is not None:
            cols = [-R.T[None, :, :2]]
        if level:
            cols.append((d @ _drot(u[k], "z"))[:, :, None])  # rows dRz.T (b - t)
        else:
            # R = R0 Exp(w): dq = [q]x Jr(w) dw with Jr the right Jacobian of SO(3)
            qx = np.zeros((n, 3, 3))
            qx[:, 0, 1], qx[:, 0, 2], qx[:, 1, 2] = -q[:, 2], q[:, 1], -q[:, 0]
            qx -= np.swapaxes(qx, 1, 2)
            cols.append(qx @ _right_jacobian(u[k:k + 3]))
        dq = np.concatenate([np.broadcast_to(c, (n, 3, c.shape[2])) for c in cols], axis=2)
        return np.einsum("nab,nbc,ncj->naj", L, de_dq, dq).reshape(2 * n, -1)

    method = "lm" if 2 * n >= len(u0) else "trf"
    sol = least_squares(resid, u0, jac=jac, method=method, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    t, R = unpack(sol.x)
    return candidate(b, p, t, R, h_ap_mm, "ml")


def ml_covariance(beacons_m, image_points_mm, h_ap_mm, cand: PoseCandidate, sigma_mm, constraints):
    """Covariance (6, 6) of the ML estimate, or None when it cannot be given (see module doc)."""
    fixed = fixed_indices(check_constraints(constraints))
    n = len(beacons_m)
    try:
        if sigma_mm is not None:
            return invert_free(fisher_information(beacons_m, cand.position_m, cand.R, h_ap_mm, sigma_mm), fixed)
        dof = 2 * n - (6 - len(fixed))
        if dof <= 0:
            return None
        s2 = n * cand.residual_rms_mm**2 / dof
        C = invert_free(fisher_information(beacons_m, cand.position_m, cand.R, h_ap_mm, 1.0), fixed)
        return C * s2
    except LpsError:
        return None


START_RATIO = 100.0  # starts reprojecting this much worse than the best start are not refined


def ml_candidates(beacons_m, image_points_mm, h_ap_mm, starts: list[PoseCandidate], sigma_mm=None,
                  constraints=None, max_starts: int = 4) -> list[PoseCandidate]:
    """Refine the distinct plausible starts (at most ``max_starts`` of them, best reprojection first, within
    ``START_RATIO`` of the best; a prior is always refined). Returns the refined candidates."""
    W = None if sigma_mm is None else information_matrices(sigma_mm, len(beacons_m))
    starts = sorted(starts, key=lambda c: c.residual_rms_mm)
    limit = START_RATIO * starts[0].residual_rms_mm + 1e-9 if starts else 0.0
    distinct: list[PoseCandidate] = []
    for s in starts:
        if s.method == "prior" or (s.residual_rms_mm <= limit and len(distinct) < max_starts):
            # starts this close fall into the same basin: refine one of them
            if not any(same_pose(s, d, 1e-2, 1e-2) for d in distinct):
                distinct.append(s)
    return [c for c in refine_fast(beacons_m, image_points_mm, h_ap_mm, distinct, W, constraints)
            if np.isfinite(c.residual_rms_mm)]


def _constrained_starts(cands, level: bool, zfix) -> tuple[np.ndarray, np.ndarray]:
    """The candidates' positions (k, 3) and rotations (k, 3, 3) put on the constraints' manifold: z held at
    ``z_m``, a level receiver's rotation reduced to its yaw (R = R_z(gamma), alpha = beta = 0)."""
    t = np.array([c.position_m for c in cands], float)
    R = np.array([c.R for c in cands], float)
    if zfix is not None:
        t[:, 2] = zfix
    if level:
        R = np.array([rot_z(euler_from_rotation(Ri)[2]) for Ri in R])
    return t, R


def refine_fast(beacons_m, image_points_mm, h_ap_mm, starts: list[PoseCandidate], W=None, constraints=None,
                max_iter: int = 40) -> list[PoseCandidate]:
    """All starts refined at once by :func:`lps.pose.fast.lm_refine` (same minimum as :func:`refine`, the
    scipy reference, to ~1e-9 m); a start that does not converge in the budget is finished by :func:`refine`."""
    from lps.pose.fast import basis_for, lm_refine

    if not starts:
        return []
    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    n = len(b)
    cons = check_constraints(constraints)
    level, zfix = cons.get("level", False), cons.get("z_m")
    Wm = np.broadcast_to(np.eye(2), (n, 2, 2)) if W is None else np.asarray(W, float)
    t0, R0 = _constrained_starts(starts, level, zfix)
    if 2 * n < (6 - 2 * level - (zfix is not None)):
        return [refine(b, p, h_ap_mm, s, W, constraints) for s in starts]
    from lps.pose import memo

    # within a frame memo (lps.pose.memo) a start already refined on this frame by another method is reused
    keys = [memo.key_of("refine", b, p, np.asarray(Wm), float(h_ap_mm), bool(level), zfix, t0[i], R0[i],
                        int(max_iter)) for i in range(len(starts))] if memo.active() else [None] * len(starts)
    out = [memo.lookup(k) if k is not None else memo._MISSING for k in keys]
    todo = [i for i, o in enumerate(out) if o is memo._MISSING]
    if todo:
        basis = basis_for(level, zfix is not None)
        ts, Rs, _, conv = lm_refine(b, np.broadcast_to(p, (len(todo), n, 2)), Wm, t0[todo], R0[todo], h_ap_mm,
                                    basis=basis, max_iter=max_iter)
        slow = np.flatnonzero(~conv)
        if len(slow):   # a slow valley: carry on from where the budget ended (as fix_covariance does); the
            # scipy reference only for what still does not converge (it reaches the same minimum, ~1e-8 m)
            ts2, Rs2, _, conv2 = lm_refine(b, np.broadcast_to(p, (len(slow), n, 2)), Wm, ts[slow], Rs[slow],
                                           h_ap_mm, basis=basis, max_iter=5 * max_iter)
            ts, Rs, conv = ts.copy(), Rs.copy(), conv.copy()
            ts[slow], Rs[slow], conv[slow] = ts2, Rs2, conv2
        for j, i in enumerate(todo):
            c = (candidate(b, p, ts[j], Rs[j], h_ap_mm, "ml") if conv[j]
                 else refine(b, p, h_ap_mm, starts[i], W, constraints))
            out[i] = c if keys[i] is None else memo.store(keys[i], c)
    return out


def refine_with_ratios(beacons_m, image_points_mm, h_ap_mm, start: PoseCandidate, W, vis, beacons_all_m,
                       constraints=None, max_outer: int = 6, tol_m: float = 1e-9):
    """``start`` refined with the unsaturated axes of the gated-out beacons as extra rows of the likelihood
    (issue 14; :func:`lps.pose.visibility.ratio_rows`): the ML cost of thesis §4.3.2 plus
    ``Σ_a (p_a − p_a(t, R))² / σ_a²`` over those readings, the exact QADA ratio model relinearised in the
    image point at each new pose (Gauss-Newton on the model, LM on the pose: :func:`refine_fast`) until the
    pose moves less than ``tol_m`` (a fixed point is a stationary point of the exact cost, the row and its
    slope being exact there). Returns ``(candidate, rows)`` (``rows`` None when no axis applies, and then
    ``start`` unchanged); the candidate's ``residual_rms_mm`` is over the used points only."""
    from lps.pose.visibility import ratio_rows

    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    b_all = np.asarray(beacons_all_m, float)
    W = np.asarray(W, float)
    cons = check_constraints(constraints)
    cur, rows = start, None
    for _ in range(max_outer):
        r = ratio_rows(vis, b_all, cur.position_m, cur.R, h_ap_mm)
        if r is None:
            break
        rows = r
        ba, pa, Wa = np.vstack([b, b_all[r.index]]), np.vstack([p, r.u0]), np.concatenate([W, r.W])
        try:
            got = refine_fast(ba, pa, h_ap_mm, [cur], Wa, cons)[0]
        except (LpsError, np.linalg.LinAlgError):
            return start, None
        if not np.isfinite(got.residual_rms_mm):
            return start, None
        moved = float(np.max(np.abs(np.asarray(got.position_m) - np.asarray(cur.position_m))))
        cur = candidate(b, p, got.position_m, got.R, h_ap_mm, "ml")
        if moved <= tol_m:
            break
    if rows is None:
        return start, None
    final = ratio_rows(vis, b_all, cur.position_m, cur.R, h_ap_mm)
    return cur, final if final is not None else rows


# probability that a right model and right image noise fail :func:`fit_test` (as the level test's alpha,
# lps.pose._result.LEVEL_TEST_ALPHA): one frame in a thousand refused
FIT_TEST_ALPHA = 1e-3


def _fit_quantile(dof: int, alpha: float) -> float:
    from scipy.stats import chi2

    key = (int(dof), float(alpha))
    q = _FIT_Q.get(key)
    if q is None:
        q = _FIT_Q[key] = float(chi2.isf(alpha, int(dof)))
    return q


_FIT_Q: dict = {}


def fit_test(beacons_m, image_points_mm, h_ap_mm, sigma_mm, cands, constraints=None,
             alpha: float = FIT_TEST_ALPHA, n_equations: int | None = None) -> str | None:
    """The goodness of fit of the pose model to the used image points (issue 14): ``None`` when it holds,
    else the reason a fix must not be given.

    The statistic is the frame's minimum Mahalanobis reprojection cost ``c_min = Σ e_iᵀ W_i e_i`` (the ML
    cost of thesis §4.3.2 with the points' own covariances) over the minima refined from ``cands`` (a
    method's candidates: the ML minima themselves for ``ml``, the basins a closed form lies in otherwise —
    the model is tested, not the estimator). With every image point what the pinhole model and its
    covariance say, ``c_min ~ χ²_m``, ``m = 2n − d`` (d the pose's unknowns, 6 less the constraints'), so
    ``c_min > χ²_m(1 − alpha)`` refuses a right frame with probability ``alpha``. One image point off its
    model by many sigma — a saturated ratio that passed the field-of-view gate by a noise excursion (the
    gate's own false-pass rate, Φ(−k) per axis, lps.image_points): its spot placed at the edge of the
    linear region while it lies beyond, 22 σ off at 50 dB in deploy/gen_scenarios.py --seed 523 index 7 —
    leaves a residual the pose cannot absorb once there is redundancy; without this test that frame's
    ``ml`` and ``ippe`` fixes were 1-2 cm off under 1 mm covariances (NEES 100-145). No redundancy
    (``m <= 0``) leaves nothing to test: ``None``. ``n_equations``: the equations when some rows measure one
    axis only (the ratio rows of gated-out beacons, :func:`lps.pose.visibility.ratio_rows`), else ``2n``.

    >>> import numpy as np
    >>> from lps.conventions import project, rotation_from_euler
    >>> b = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4], [1.0, 1.0, 3.4]])
    >>> R = rotation_from_euler(0.1, 0.05, 2.0)
    >>> p = project(b, [0.5, 0.8, 0.0], R, 2.6)
    >>> c = [candidate(b, p, np.array([0.5, 0.8, 0.0]), R, 2.6, "ml")]
    >>> fit_test(b, p, 2.6, 1e-3, c) is None
    True
    >>> p[0, 0] += 0.02                      # one point 20 sigma off
    >>> fit_test(b, p, 2.6, 1e-3, c).split(":")[0]
    'inconsistent fit'
    """
    from lps.pose.fast import basis_for, batch_cost, lm_refine

    if sigma_mm is None or not cands:
        return None
    b = np.asarray(beacons_m, float)
    p = np.asarray(image_points_mm, float)
    n = len(b)
    cons = check_constraints(constraints)
    level, zfix = bool(cons.get("level", False)), cons.get("z_m")
    dof = (2 * n if n_equations is None else int(n_equations)) - (6 - 2 * level - (zfix is not None))
    if dof <= 0:
        return None
    W = information_matrices(sigma_mm, n)
    T, Rs = _constrained_starts(cands, level, zfix)
    k = len(T)
    ts, Rr, _, conv = lm_refine(b, np.broadcast_to(p, (k, n, 2)), W, T, Rs, float(h_ap_mm),
                                basis=basis_for(level, zfix is not None), max_iter=40)
    # a start the budget leaves unconverged still bounds the minimum from above: the lowest cost found
    cost = batch_cost(np.broadcast_to(b, (2 * k,) + b.shape), np.broadcast_to(p, (2 * k, n, 2)),
                      np.broadcast_to(W, (2 * k,) + W.shape), np.concatenate([T, ts]), np.concatenate([Rs, Rr]),
                      float(h_ap_mm))
    cost = cost[np.isfinite(cost)]
    if not len(cost):
        return None
    c_min = float(np.min(cost))
    q = _fit_quantile(dof, float(alpha))
    if c_min <= q:
        return None
    return (f"inconsistent fit: chi2 = {c_min:.3g} > {q:.3g} (dof {dof}, alpha {alpha:g}): the image points do not "
            "fit one pose within their covariances (an image point off its model, e.g. a saturated ratio that "
            "passed the field-of-view gate)")
