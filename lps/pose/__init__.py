"""Receiver pose from image points (thesis §4.3): the public front door is :func:`solve`.

Methods
-------
``aoa``    angle of arrival, level receiver (alpha = beta = 0), §4.3.1 generalised to any N >= 3.
``epnp``   OpenCV EPnP (N >= 4), polished with OpenCV's LM (see :mod:`lps.pose.pnp`).
``ippe``   OpenCV IPPE (N >= 4, coplanar beacons); both planar solutions are scored.
``rpnp``   RPnP (Li, Xu, Xie 2012), written here (:mod:`lps.pose.rpnp`), N >= 3.
``sqpnp``  OpenCV SQPnP, N >= 3.
``ml``     maximum likelihood (Mahalanobis-weighted reprojection), with covariance (:mod:`lps.pose.ml`).

Covariance: with ``sigma_mm`` every method reports one that is honest about the likelihood
(:mod:`lps.pose.uncertainty`), not only its curvature at the estimate. :func:`solve_batch` solves a stack
of frames at once (:mod:`lps.pose.fast`).

Answers (:class:`PoseResult`): ``ok``; ``ambiguous`` (several distinct poses fit alike and there is no
prior: the best is given, the rest in ``alternatives``; IPPE's planar two-fold ambiguity). "Alike" is the
likelihood-ratio test of :func:`lps.pose._result.choose`: with the image noise known, a second pose whose
Mahalanobis cost is within ``chi2_d(0.95)`` of the best (d = :func:`pose_dof`); without it, the F test of
the reprojection RMS ratio (``ambiguity_limits``); ``no_fix``
(too few points, degenerate geometry, a method that cannot handle the points, or a "solution" that
reprojects worse than ``FIT_FAIL_RATIO`` = 10 % of the image-point spread: the reason says which);
no redundancy (:func:`pose_dof`: 2N equations for as many unknowns, i.e. 3 beacons for a 6-DoF pose)
without a prior is ``no_fix`` too, with the exact roots in ``alternatives``: every P3P root reprojects
exactly (up to 4, often metres apart), so neither the root nor a wrong image point can be told from the
points, and no covariance of one root is honest about the others; a prior (tracking) chooses the root;
``invalid`` (wrong shapes, non-finite values).
Level methods (``aoa``, ``ml`` with ``{"level": True}``; issue 14): the level-receiver model is tested by its
goodness of fit (:func:`lps.pose._result.level_test`): the level fit's minimum Mahalanobis cost over the
used points is chi2 with 2N - d degrees of freedom when the receiver is level; above its
``1 - LEVEL_TEST_ALPHA`` quantile the answer is ``no_fix`` ("not level: chi2 = ... > q (dof ...)") with no
position (:func:`_level_misfit`; the same test in :func:`solve_batch` and
:func:`lps.pose.batch.solve_level_frames`). Without the image noise there is no test. With the noise
estimate's degrees of freedom (``noise_dof``, ``ImagePoint.noise_dof``) the limit is the exact quantile for
image points whose covariances carry the noise-estimate factor, ``m F_{m,nu}(1 - alpha) / f``
(:func:`lps.pose._result.level_quantile`), so that a level receiver is refused at the rate alpha.
No test can detect every tilt (at 10 dB a 2 deg tilt of a narrow field of view moves the image points as a
lateral shift does, within the noise, and the level fix is decimetres off under a centimetre covariance):
a level method's covariance is a promise conditional on the receiver being level, which only the user can
declare. ``attitude`` (:data:`lps.pose._result.ATTITUDES`; deployment ``[receivers.<id>] attitude``, scenario
``[receiver] attitude``): "level" (default, the thesis' receiver) or "free"; on a receiver declared "free"
every level method (``aoa``, ``ml-level``, ``track-level``) answers ``no_fix`` "level method on a receiver not
declared level (attitude = free)" without a position, in :func:`solve`, :func:`solve_batch`,
:func:`lps.pose.batch.solve_level_frames` and the level tracker (:class:`lps.pose.tracking.PoseTracker`).
Mirror minima and visibility (issue 14): with two spare equations only (4 points, 6 unknowns) ``ml`` also
refines from every P3P root of every 3 points (``MIRROR_SPARE``), so a near-truth minimum within the chi2
band shows as an alternative (``ambiguous``); with ``visibility`` (the beacons the image-point gate dropped,
:mod:`lps.pose.visibility`) a candidate those beacons' ratios contradict is dropped, and when that drops the
best ``ml`` searches those mirror minima; when every candidate is contradicted the answer is ``no_fix``;
``ml`` then puts the unsaturated axes of those beacons into its likelihood (:func:`_with_ratio_rows`: the
exact QADA ratio model, :func:`lps.pose.visibility.ratio_rows`) and takes its covariance on them too; with 3
beacons those axes are its redundancy when they give ``RATIO_SPARE`` spare equations (the low ceiling).
Goodness of fit (6-DoF, issue 14): with redundancy and the image noise known, a frame whose minimum
Mahalanobis cost exceeds ``chi2_{2n-d}(1 - 1e-3)`` (:func:`lps.pose.ml.fit_test`, on the augmented equations
in the 3-beacon case) is ``no_fix`` "inconsistent fit": an image point is off its model (a saturated
ratio that passed the gate by noise). A method that needs more points than given answers
``no_fix`` with the reason instead of switching method silently. Pose fields are never NaN.
"""

from __future__ import annotations

import numpy as np

from lps.conventions import euler_from_rotation
from lps.errors import ConfigError, LpsError
from lps.pose._result import (
    AMBIGUITY_RATIO,
    PoseCandidate,
    PoseResult,
    candidate,
    choose,
    frame_noise_dof,
    frames_noise_dof,
    invalid,
    no_fix,
    prior_pose,
    same_pose,
    undeclared_level,
)
from lps.pose.aoa import solve_aoa, solve_aoa_batch
from lps.pose.crb import information_matrices, pose_crb
from lps.pose.ml import check_constraints, fit_test, ml_candidates, ml_covariance
from lps.pose.pnp import MIN_POINTS, solve_epnp, solve_ippe, solve_sqpnp
from lps.pose.rpnp import solve_rpnp
from lps.pose.uncertainty import fix_covariance

__all__ = ["AMBIGUITY_RATIO", "METHODS", "PoseCandidate", "PoseResult", "pose_crb", "solve", "solve_batch", "warm_up"]

METHODS = ("aoa", "epnp", "ippe", "rpnp", "ml", "sqpnp")
COPLANAR_REL_TOL = 1e-6  # smallest / largest singular value of the centred beacons for IPPE
# a pose whose reprojection RMS exceeds this fraction of the image-point spread is a failed solve
FIT_FAIL_RATIO = 0.1
# IPPE works on the beacons' best-fit plane: a layout off it by a few per cent of its size (a beacon
# surveyed 1 cm off a 0.67 m square) is still solved, and the reprojection says how well.
IPPE_PLANARITY_TOL = 0.02
# With known image noise a fit is refused only when its residual is also far beyond the noise.
FIT_FAIL_SIGMAS = 5.0
# ml searches the mirror minima of every P3P root when the points give at most this many spare equations
# (2N - dof): with two, the mirror minimum of a 4-point frame costs only a few chi2 units more (issue 14)
MIRROR_SPARE = 2
# ml on 3 beacons takes the unsaturated axes of gated-out beacons as its redundancy when they give at least
# this many spare equations (issue 14 Build 1): the redundancy the fewest beacons of any other 6-DoF fix give
# (4 points, 2*4 - 6 = 2, MIRROR_SPARE's case), so the 3-beacon path is held to the same standard of evidence
# for choosing among P3P roots. Seen with one (a single axis): the fit was within its noise of a pose 0.8 m off
# under a 15 cm covariance at 10 dB (gen_scenarios --seed 409 index 0, --seed 523 index 1: NEES 41-47).
RATIO_SPARE = 2 * 4 - 6


def _planarity(b: np.ndarray) -> float:
    s = np.linalg.svd(b - b.mean(axis=0), compute_uv=False)
    return float(s[2] / s[0]) if s[0] > 0 else 0.0


def _costs(cands, b, p, h_ap_mm, sigma, W=None) -> list | None:
    """Mahalanobis reprojection costs of candidate poses (None without the image noise, or for a single
    candidate, which has nothing to tie with): what :func:`lps.pose._result.choose` tests ties with.
    ``W``: the points' information matrices when already at hand (else from ``sigma``)."""
    if (sigma is None and W is None) or len(cands) < 2:
        return None
    from lps.pose.fast import batch_cost

    W = information_matrices(sigma, len(b)) if W is None else W
    k = len(cands)
    return list(batch_cost(np.broadcast_to(b, (k,) + b.shape), np.broadcast_to(p, (k,) + p.shape),
                           np.broadcast_to(W, (k,) + W.shape), np.array([c.position_m for c in cands]),
                           np.array([c.R for c in cands]), float(h_ap_mm)))


def pose_dof(method: str, constraints=None) -> int:
    """Unknowns of a method's pose: 6, less 2 for a level receiver (``aoa``, ``{"level": True}``) and 1 for a
    known height (``{"z_m": ...}``). N image points give 2N equations; a fix needs 2N > dof (redundancy)."""
    cons = constraints or {}
    return 6 - 2 * (method == "aoa" or bool(cons.get("level"))) - ("z_m" in cons)


def _degeneracy(b: np.ndarray, p: np.ndarray, h_ap_mm: float, idx: np.ndarray) -> str | None:
    """Reason why the used points cannot give a pose, or None."""
    n = len(b)
    scale = max(1.0, float(np.max(np.abs(b))))
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(b[i] - b[j]) <= 1e-9 * scale:
                return f"beacons {idx[i]} and {idx[j]} are at the same position"
            if np.linalg.norm(p[i] - p[j]) <= 1e-12 * max(1.0, float(np.max(np.abs(p)))):
                return f"beacons {idx[i]} and {idx[j]} have the same image point"
    s = np.linalg.svd(b - b.mean(axis=0), compute_uv=False)
    if s[1] <= 1e-9 * s[0]:
        return "the used beacons are collinear"
    rays = np.column_stack([-p, np.full(n, h_ap_mm)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    sr = np.linalg.svd(rays, compute_uv=False)
    if sr[2] <= 1e-9 * sr[0]:
        return "the image points are collinear (the receiver lies in the beacons' plane)"
    return None


def _degenerate_frames(b: np.ndarray, P: np.ndarray, h_ap_mm: float) -> np.ndarray:
    """:func:`_degeneracy` of many frames of the same used beacons ``b`` (n, 3), image points (F, n, 2):
    True where it would give a reason (the same tests, vectorised over frames)."""
    F, n = P.shape[:2]
    i, j = np.triu_indices(n, 1)
    scale = max(1.0, float(np.max(np.abs(b))))
    if np.any(np.linalg.norm(b[i] - b[j], axis=1) <= 1e-9 * scale):
        return np.ones(F, bool)
    s = np.linalg.svd(b - b.mean(axis=0), compute_uv=False)
    if s[1] <= 1e-9 * s[0]:
        return np.ones(F, bool)
    pscale = np.maximum(1.0, np.max(np.abs(P), axis=(1, 2)))
    bad = np.any(np.linalg.norm(P[:, i] - P[:, j], axis=2) <= 1e-12 * pscale[:, None], axis=1)
    rays = np.concatenate([-P, np.full((F, n, 1), h_ap_mm)], axis=2)
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    sr = np.linalg.svd(rays, compute_uv=False)
    return bad | (sr[:, 2] <= 1e-9 * sr[:, 0])


def _valid_noise(sig: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Frames whose used (2, 2) covariances pass :func:`lps.pose.crb.information_matrices`' tests (F,)."""
    a, b_, c_, d = sig[..., 0, 0], sig[..., 0, 1], sig[..., 1, 0], sig[..., 1, 1]
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(sig).all(axis=(2, 3)) & (np.abs(b_ - c_) <= 1e-9 * np.abs(c_))
              & (a > 0) & (d > 0) & (a * d - c_ * c_ > 0))
    return np.all(ok | ~masks, axis=1)


def _as_array(x, name, n_cols=None):
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not numeric: {exc}") from None
    if n_cols is not None and (a.ndim != 2 or a.shape[1] != n_cols or a.shape[0] == 0):
        raise ValueError(f"{name} must have shape (N, {n_cols}), got {a.shape}")
    return a


def _closed_form(method, b, p, f, n, planar, sigma_used, prior, constraints):
    """Candidates (and a note) for one method, on the used points only."""
    from lps.pose.memo import cached

    if method == "aoa":
        t, R, note = cached("aoa", solve_aoa, b, p, f)
        return [candidate(b, p, t, R, f, "aoa")], note
    if method == "rpnp":
        return cached("rpnp", solve_rpnp, b, p, f), ""
    if method == "sqpnp":
        c = cached("sqpnp", solve_sqpnp, b, p, f)
        if n == 3:  # SQPnP returns one P3P root: add RPnP's so the ambiguity (or the prior) shows
            c += cached("rpnp", solve_rpnp, b, p, f)
        return c, ""
    if method == "epnp":
        return cached("epnp", solve_epnp, b, p, f), ""
    if method == "ippe":
        return cached("ippe", solve_ippe, b, p, f), ""
    # ml: every closed form that applies is a start
    cons = check_constraints(constraints)
    starts: list[PoseCandidate] = []
    for tag, fn, ok in (("ippe", solve_ippe, planar and n >= 4), ("epnp", solve_epnp, n >= 4),
                        ("sqpnp", solve_sqpnp, True), ("rpnp", solve_rpnp, True)):
        if ok:
            try:
                starts += cached(tag, fn, b, p, f)[:4]
            except LpsError:
                pass
    if cons.get("level") or n == 3:
        try:
            t, R, _ = cached("aoa", solve_aoa, b, p, f)
            starts.append(candidate(b, p, t, R, f, "aoa"))
        except LpsError:
            pass
    pp = prior_pose(prior)
    if pp is not None:
        starts.append(candidate(b, p, pp[0], pp[1], f, "prior"))
    starts = sorted([s for s in starts if np.isfinite(s.residual_rms_mm)], key=lambda c: c.residual_rms_mm)
    if not starts:
        raise LpsError("ml: no closed-form solution to start from")
    return ml_candidates(b, p, f, starts[:8], sigma_used, cons), ""


def _mirror_minima(b, p, f, planar, sigma_used, constraints, cands) -> list:
    """ML minima refined from every P3P root (RPnP) of every 3 of the points and from IPPE's two planar
    poses: the mirror minima the usual starts (the best closed forms) miss. Returns the refined candidates
    that differ from ``cands`` (issue 14: the near-truth minimum a confidently wrong fix hid)."""
    from itertools import combinations

    from lps.pose.memo import cached
    from lps.pose.ml import refine_fast

    n = len(b)
    starts = []
    for sub in combinations(range(n), 3):
        s = list(sub)
        try:
            starts += [candidate(b, p, c.position_m, c.R, f, "mirror") for c in cached("rpnp", solve_rpnp, b[s], p[s], f)]
        except LpsError:
            pass
    if planar and n >= 4:
        try:
            starts += [candidate(b, p, c.position_m, c.R, f, "mirror") for c in cached("ippe", solve_ippe, b, p, f)]
        except LpsError:
            pass
    distinct = []
    for s in sorted((s for s in starts if np.isfinite(s.residual_rms_mm)), key=lambda c: c.residual_rms_mm):
        if not any(same_pose(s, d, 1e-2, 1e-2) for d in distinct + list(cands)):
            distinct.append(s)
    if not distinct:
        return []
    W = None if sigma_used is None else information_matrices(sigma_used, n)
    out = []
    for c in refine_fast(b, p, f, distinct, W, check_constraints(constraints)):
        if np.isfinite(c.residual_rms_mm) and not any(same_pose(c, d, 1e-6, 1e-6) for d in list(cands) + out):
            out.append(c)
    return out


def _visible_choice(method, vis, b_all, used, b, p, f, planar, sigma_used, prior, constraints, cands, chosen,
                    mirrored=False):
    """Drop the candidates the gated-out beacons contradict (:mod:`lps.pose.visibility`); when the best is
    one of them, ``ml`` refines again from every P3P root of every 3 of the used points and IPPE's two planar
    poses (the mirror minima a confidently wrong fix hides: issue 14) and chooses among the consistent
    ones (``mirrored``: ``cands`` hold those minima already). Returns ``choose``'s tuple, or
    ``(None, [], "", reason)`` when no consistent pose is found."""
    from lps.pose.ml import fixed_indices
    from lps.pose.visibility import contradictions

    best, others, status, reason = chosen
    fixed = fixed_indices(check_constraints(constraints)) if method == "ml" else ((3, 4) if method == "aoa" else ())

    seen: dict = {}

    def bad(c):
        if id(c) not in seen:
            try:
                # a closed form: its own covariance (its offset from the ML point included), not the CRB
                cov = None if method == "ml" or sigma_used is None else fix_covariance(
                    method, b, p, f, c, [], sigma_used, constraints, search=False)
                if cov is not None and not np.all(np.isfinite(cov)):
                    cov = None
                seen[id(c)] = (c, contradictions(vis, b_all, used, c, f, sigma_used, fixed, cov))
            except LpsError:        # an unobservable candidate: no prediction to test
                seen[id(c)] = (c, [])
        return seen[id(c)][1]

    why = bad(best)
    if not why:
        kept = [o for o in others if not bad(o)]
        if len(kept) == len(others):
            return chosen
        return best, kept, ("ok" if status == "ambiguous" and not kept else status), reason
    pool = [c for c in cands if not bad(c)]
    if method == "ml" and not mirrored:
        pool += [c for c in _mirror_minima(b, p, f, planar, sigma_used, constraints, cands) if not bad(c)]
    note = f"visibility: the best-fitting pose is dropped ({why[0]})"
    if not pool:
        return None, [], "", f"{method}: every pose found contradicts the gated-out beacons ({why[0]})"
    best, others, status, reason = choose(pool, prior, costs=_costs(pool, b, p, f, sigma_used),
                                          dof=pose_dof(method, constraints), n_points=len(b))
    return best, others, status, "; ".join(x for x in (reason, note) if x)


def _level_misfit(method, b, p, f, sigma_used, constraints, cands, noise_dof=None) -> str | None:
    """:func:`lps.pose._result.level_test` of a level method's frame (issue 14): the reason the level-receiver
    model is rejected, or None. The statistic is the level model's minimum Mahalanobis cost over the used
    points: ``ml`` (level): the lowest of its refined candidates; ``aoa`` (the thesis' LSE, not itself a
    minimum of that cost: its cost at the closed form exceeds the minimum by the LSE's inefficiency) the
    level likelihood's minimum as its covariance takes it (AoA refined to its local minimum, and the ``ml``
    starts: :func:`lps.pose.uncertainty._ml_minima`). dof = 2n - :func:`pose_dof` (4 unknowns, 3 with a known
    height): the same test for both, the model is what is tested, not the estimator. ``noise_dof``: the
    used points' noise-estimate degrees of freedom (:func:`lps.pose._result.frame_noise_dof`; inf: known)."""
    from lps.conventions import rot_z
    from lps.pose._result import level_test
    from lps.pose.fast import basis_for, batch_cost, lm_refine

    n = len(b)
    dof = 2 * n - pose_dof(method, constraints)
    if dof <= 0:
        return None
    W = information_matrices(sigma_used, n)
    if method == "aoa":
        from lps.pose.uncertainty import _ml_minima

        c0 = cands[0]
        R0 = rot_z(float(np.arctan2(c0.R[1, 0], c0.R[0, 0])))
        basis = basis_for(True, False)
        t_, R_, _, conv = lm_refine(b, p, W, np.asarray(c0.position_m, float)[None], R0[None], f, basis=basis)
        if not conv[0]:
            t_, R_, _, conv = lm_refine(b, p, W, t_, R_, f, basis=basis, max_iter=200)
        t_ml, R_ml, _ = _ml_minima(b, p, f, sigma_used, {"level": True}, t_[0], R_[0], W)
        T, Rs = np.asarray(t_ml, float)[None], np.asarray(R_ml, float)[None]
    else:
        T, Rs = np.array([c.position_m for c in cands]), np.array([c.R for c in cands])
    k = len(T)
    cost = batch_cost(np.broadcast_to(b, (k,) + b.shape), np.broadcast_to(p, (k,) + p.shape),
                      np.broadcast_to(W, (k,) + W.shape), T, Rs, float(f))
    cost = cost[np.isfinite(cost)]
    return level_test(float(np.min(cost)), dof, noise_dof=noise_dof) if len(cost) else None


def _with_ratio_rows(vis, b_all, used, b, p, f, sigma_used, prior, constraints, chosen):
    """``ml`` with the unsaturated axes of the gated-out beacons inside the fit (issue 14): the chosen pose
    and its alternatives refined with those readings as rows of the likelihood
    (:func:`lps.pose.ml.refine_with_ratios`), chosen again on the whole cost. Returns ``choose``'s tuple and
    the augmented ``(beacons, points, covariances)`` the covariance is taken on (None, and ``chosen``
    unchanged, when no axis applies or the refined best contradicts a saturated axis)."""
    from lps.pose.ml import fixed_indices, refine_with_ratios
    from lps.pose.visibility import contradictions

    best, others, status, reason = chosen
    n = len(b)
    W = information_matrices(sigma_used, n)
    got = [refine_with_ratios(b, p, f, c, W, vis, b_all, constraints) for c in [best] + list(others)]
    if got[0][1] is None:
        return (*chosen, None)
    pool, costs, rows_of = [], [], {}
    for c, rows in got:
        if rows is None:
            continue
        ba, pa, Wa = np.vstack([b, b_all[rows.index]]), np.vstack([p, rows.u0]), np.concatenate([W, rows.W])
        costs.append(float(_costs([c, c], ba, pa, f, None, Wa)[0]))
        pool.append(c)
        rows_of[id(c)] = rows
    nb, no, ns, nr = choose(pool, prior, costs=costs, dof=pose_dof("ml", constraints), n_points=n)
    fixed = fixed_indices(check_constraints(constraints))
    if nb is None:
        return (*chosen, None)
    try:
        if contradictions(vis, b_all, used, nb, f, sigma_used, fixed):
            return (*chosen, None)
    except LpsError:        # unobservable from the used points alone: no prediction to test (as _visible_choice)
        pass
    rows = rows_of[id(nb)]
    cov = np.concatenate([np.linalg.inv(W), rows.cov])
    note = f"ratio rows: {len(rows.index)} gated-out beacon(s) in the fit"
    aug = (np.vstack([b, b_all[rows.index]]), np.vstack([p, rows.u0]), cov,
           2 * n + int(sum(np.linalg.matrix_rank(w) for w in rows.W)))     # equations: points and axes
    return nb, no, ns, "; ".join(x for x in (nr, note) if x), aug


def solve(beacons_m, image_points_mm, h_ap_mm, method: str = "ippe", sigma_mm=None, prior=None,
          constraints=None, visibility=None, attitude: str = "level", noise_dof=None) -> PoseResult:
    """Pose of the receiver from the image points of known beacons (thesis §4.3).

    Parameters
    ----------
    beacons_m : (N, 3) beacon positions (m, world frame).
    image_points_mm : (N, 2) image points (mm); a NaN row means "not detected".
    h_ap_mm : aperture height (mm).
    method : one of ``METHODS`` (module doc).
    sigma_mm : image noise: scalar, (N,) standard deviations or (N, 2, 2) covariances (mm²); rows of
        undetected beacons are ignored. Weights ``ml`` and gives its covariance.
    prior : a previous :class:`PoseResult` / candidate or ``(position_m, R)``: among candidates that fit
        equally well (IPPE's two planar solutions, P3P roots), the one with the rotation closest to it wins.
    constraints : ``ml`` only: ``{"level": True}`` (alpha = beta = 0) and/or ``{"z_m": height}``.
    visibility : optional :class:`lps.pose.visibility.Visibility` of the beacons the image-point gate dropped
        (indices into ``beacons_m``): candidates they contradict are dropped (:func:`_visible_choice`).
    attitude : the receiver's declared attitude, "level" (default) or "free"
        (:data:`lps.pose._result.ATTITUDES`): on a "free" receiver a level method (``aoa``, ``{"level": True}``)
        answers ``no_fix`` (:data:`lps.pose._result.NOT_DECLARED_LEVEL`) without solving.
    noise_dof : degrees of freedom of the noise estimate behind ``sigma_mm`` (``ImagePoint.noise_dof``): a
        scalar or one per beacon (0: unknown); the level test's limit for image points whose covariances
        carry the noise-estimate factor (:func:`lps.pose._result.level_test`). None: the noise is known.

    Returns
    -------
    PoseResult

    Examples
    --------
    >>> import numpy as np
    >>> from lps.conventions import project, rotation_from_euler
    >>> b = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
    >>> R = rotation_from_euler(0.1, 0.05, 2.0)
    >>> p = project(b, [0.5, 0.8, 0.0], R, 2.6)
    >>> r = solve(b, p, 2.6, method="ml", sigma_mm=1e-3)
    >>> r.status, np.round(r.position_m, 6).tolist()
    ('ok', [0.5, 0.8, 0.0])
    >>> p[1:3] = np.nan
    >>> solve(b, p, 2.6).reason
    'fewer than 3 beacons detected (2 of 4)'
    """
    if method not in METHODS:
        raise ConfigError("method", f"unknown pose method {method!r}; choose one of {', '.join(METHODS)}")
    try:
        b_all = _as_array(beacons_m, "beacons_m", 3)
        p_all = _as_array(image_points_mm, "image_points_mm", 2)
    except ValueError as exc:
        return invalid(str(exc), method=method)
    N = b_all.shape[0]
    if p_all.shape[0] != N:
        return invalid(f"{N} beacons but {p_all.shape[0]} image points", N, method)
    if not np.all(np.isfinite(b_all)):
        return invalid("beacon positions must be finite", N, method)
    try:
        f = float(h_ap_mm)
    except (TypeError, ValueError):
        return invalid(f"h_ap_mm must be a number, got {h_ap_mm!r}", N, method)
    if not (np.isfinite(f) and f > 0):
        return invalid(f"h_ap_mm must be finite and > 0, got {h_ap_mm!r}", N, method)
    nan = np.isnan(p_all)
    if np.any(nan[:, 0] != nan[:, 1]):
        return invalid(f"image point rows {np.flatnonzero(nan[:, 0] != nan[:, 1]).tolist()} have one NaN "
                       "coordinate (a missing point is a row of two NaN)", N, method)
    if np.any(np.isinf(p_all)):
        return invalid("image points must be finite (NaN rows mark missing points)", N, method)
    used = ~nan[:, 0]
    idx = np.flatnonzero(used)
    n = len(idx)
    sigma_used = None
    if sigma_mm is not None:
        s = np.asarray(sigma_mm, dtype=float) if not isinstance(sigma_mm, (str, bytes)) else None
        if s is None:
            return invalid("sigma_mm must be numeric", N, method)
        if s.shape in ((N,), (N, 2, 2)):
            s = s[used]
        try:
            information_matrices(s, n)
        except ConfigError as exc:
            return invalid(str(exc), N, method)
        sigma_used = s
    try:
        check_constraints(constraints)
    except ConfigError as exc:
        return invalid(str(exc), N, method)
    if constraints and method != "ml":
        return invalid("constraints are supported by method 'ml' only", N, method)
    refused = undeclared_level(attitude, method, constraints, used)   # issue 14: a level method needs the
    if refused is not None:                                          # receiver declared level
        return refused
    if n < 3:
        return no_fix(f"fewer than 3 beacons detected ({n} of {N})", used, method)
    b, p = b_all[used], p_all[used]
    from lps.pose.memo import cached

    why = cached("degeneracy", _degeneracy, b, p, f, idx)   # once per frame, not per method and pass
    if why:
        return no_fix(why, used, method)
    planarity = cached("planarity", _planarity, b)
    planar = planarity <= IPPE_PLANARITY_TOL
    need = MIN_POINTS.get(method, 3)
    if n < need:
        return no_fix(f"{method} needs at least {need} points in OpenCV ({n} detected); "
                      "use rpnp, sqpnp, aoa or ml", used, method)
    if method == "ippe" and not planar:
        return no_fix(f"ippe needs coplanar beacons (planarity {planarity:.2g} > {IPPE_PLANARITY_TOL:g}); "
                      "use epnp, rpnp, sqpnp or ml", used, method)
    try:
        cands, note = _closed_form(method, b, p, f, n, planar, sigma_used, prior, constraints)
    except LpsError as exc:
        return no_fix(str(exc), used, method)
    best, others, status, reason = choose(cands, prior, costs=_costs(cands, b, p, f, sigma_used),
                                          dof=pose_dof(method, constraints), n_points=n)
    # two spare equations only (4 points for 6 unknowns): where the P3P / planar mirror minimum hides (issue
    # 14), refine from every mirror root too, so a near-truth minimum within the chi2 band shows (ambiguous)
    mirrored = (method == "ml" and best is not None and 0 < 2 * n - pose_dof(method, constraints) <= MIRROR_SPARE
                and sigma_used is not None)
    if mirrored:
        extra = _mirror_minima(b, p, f, planar, sigma_used, constraints, cands)
        if extra:
            cands = cands + extra
            best, others, status, reason = choose(cands, prior, costs=_costs(cands, b, p, f, sigma_used),
                                                  dof=pose_dof(method, constraints), n_points=n)
    if best is not None and sigma_used is not None and (method == "aoa" or check_constraints(constraints).get("level")):
        why_not = _level_misfit(method, b, p, f, sigma_used, constraints, cands,   # issue 14: a tilted receiver
                                frame_noise_dof(noise_dof, used))
        if why_not:
            return no_fix(why_not, used, method)
    elif best is not None and sigma_used is not None:   # 6-DoF: the pose model's goodness of fit (issue 14)
        why_not = fit_test(b, p, f, sigma_used, [best] + list(others), constraints)
        if why_not:
            return no_fix(why_not, used, method)
    if visibility is not None and best is not None:
        best, others, status, reason = _visible_choice(method, visibility, b_all, used, b, p, f, planar, sigma_used,
                                                       prior, constraints, cands, (best, others, status, reason),
                                                       mirrored)
    aug = None
    if method == "ml" and visibility is not None and best is not None and sigma_used is not None:
        best, others, status, reason, aug = _with_ratio_rows(visibility, b_all, used, b, p, f, sigma_used, prior,
                                                             constraints, (best, others, status, reason))
    if best is None:
        return no_fix(reason, used, method)
    exact = 2 * n <= pose_dof(method, constraints)   # no redundancy: every root fits the points exactly
    if exact and aug is not None and aug[3] - pose_dof(method, constraints) >= RATIO_SPARE:
        # the unsaturated axes of gated-out beacons give the redundancy (issue 14 Build 1: where the model can
        # still place a beacon, use it): the roots no longer fit alike, and the fit is tested on them all
        why_not = fit_test(aug[0], aug[1], f, aug[2], [best], constraints, n_equations=aug[3])
        if why_not:
            return no_fix(why_not, used, method)
        exact = False
    if exact and prior is None:
        return PoseResult("no_fix", reason=(
            f"{n} beacons for {pose_dof(method, constraints)} unknowns: no redundancy (every P3P root fits "
            f"exactly, {1 + len(others)} found, and no residual can check the fit); give a prior (tracking) or "
            "a constraint (level, known height), or see more beacons"), used=used, method=method,
            alternatives=[best] + others)
    if not (np.all(np.isfinite(best.position_m)) and np.all(np.isfinite(best.R))
            and np.isfinite(best.residual_rms_mm)):
        return no_fix(f"{method} gave a non-finite pose", used, method)
    spread = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    limit = FIT_FAIL_RATIO * spread
    if sigma_used is not None:  # noisy image points reproject with about their own noise: allow for it
        info = information_matrices(sigma_used, n)
        sigma_rms = float(np.sqrt(np.mean(np.trace(np.linalg.inv(info), axis1=1, axis2=2) / 2)))
        limit = max(limit, FIT_FAIL_SIGMAS * sigma_rms)
    if best.residual_rms_mm > limit:
        hint = " (AoA assumes a level receiver)" if method == "aoa" else ""
        return no_fix(f"{method} failed: the best pose reprojects with RMS {best.residual_rms_mm:.3g} mm, "
                      f"more than {FIT_FAIL_RATIO:g} of the image-point spread ({spread:.3g} mm){hint}",
                      used, method)
    cov = None
    if sigma_used is not None:  # every method: an honest covariance (lps.pose.uncertainty)
        # with no redundancy the prior, not the likelihood, chose among the exact roots: the covariance is
        # the chosen root's (the others fit as well, enclosing them would say the prior told nothing)
        bc, pc, sc = (b, p, sigma_used) if aug is None else aug[:3]
        try:
            cov = fix_covariance(method, bc, pc, f, best, [] if exact else others, sc, constraints,
                                 search=not exact)
        except LpsError:
            if aug is None:
                raise
            cov = None      # reported without a covariance rather than with one the rows do not support
    elif method == "ml":        # unknown noise: scaled by the residual variance
        cov = ml_covariance(b, p, f, best, sigma_used, constraints)
    if cov is not None and not np.all(np.isfinite(cov)):
        cov = None
    reason = "; ".join(x for x in (reason, note) if x)
    return PoseResult(status=status, position_m=best.position_m, R=best.R, rotation_rad=best.rotation_rad,
                      covariance=cov, reason=reason, used=used, residual_rms_mm=best.residual_rms_mm,
                      method=method, alternatives=others)


def solve_batch(beacons_m, image_points_mm, h_ap_mm, method: str = "ml", sigma_mm=None, constraints=None,
                priors=None, covariance: str = "honest", attitude: str = "level", noise_dof=None) -> list[PoseResult]:
    """:func:`solve` for a stack of frames (F, N, 2) of one receiver geometry, refined in one batch.

    ``method``: "ml" (with ``constraints`` as in :func:`solve`, e.g. ``{"level": True}`` for ``ml-level``);
    any other method is solved frame by frame. Starts: AoA for a level receiver, else IPPE's two solutions
    (coplanar beacons) or EPnP and SQPnP, plus the frame's prior; every start of every frame is refined by
    one call of :func:`lps.pose.fast.lm_refine` (a start the 40-iteration budget leaves unconverged is carried
    on, as in :func:`lps.pose.ml.refine_fast`). The screening (degeneracy, noise validity, the refusal limit),
    the AoA starts and the "laplace" covariance are vectorised over the frames. Frames the batch cannot take
    (fewer than 4 points, invalid noise, degenerate geometry, a start that fails) go through :func:`solve`.
    The answers are :func:`solve`'s
    (same minimum to ~1e-9 m, tests/test_pose_fast.py). ``covariance``: "honest" (as :func:`solve`) or
    "laplace" (the CRB at the estimate only, for timing or when the caller does its own analysis).
    ``attitude``, ``noise_dof`` (one per frame, or (F, N) per point): as :func:`solve`.
    """
    from lps.conventions import rot_z
    from lps.pose.crb import image_jacobians, invert_free_batch
    from lps.pose.fast import basis_for, lm_refine
    from lps.pose.ml import fixed_indices

    P = np.asarray(image_points_mm, float)
    F, N = P.shape[:2]
    b = np.asarray(beacons_m, float)
    priors = list(priors) if priors is not None else [None] * F
    nus = frames_noise_dof(noise_dof, F)
    if F and undeclared_level(attitude, method, constraints) is not None:     # a receiver not declared level
        return [undeclared_level(attitude, method, constraints, np.zeros(N, dtype=bool)) for _ in range(F)]
    sig = None if sigma_mm is None else np.broadcast_to(np.asarray(sigma_mm, float),
                                                         (F,) + np.shape(sigma_mm)[-3:] if np.ndim(sigma_mm) >= 3
                                                         else (F,) + np.shape(sigma_mm))
    if method != "ml" or sig is None or sig.shape[1:] != (N, 2, 2):
        return [solve(b, P[f], h_ap_mm, method, None if sig is None else sig[f], priors[f], constraints,
                      attitude=attitude, noise_dof=nus[f]) for f in range(F)]
    cons = check_constraints(constraints)
    level, zfix = cons.get("level", False), cons.get("z_m")
    out: list[PoseResult | None] = [None] * F
    planar = _planarity(b) <= IPPE_PLANARITY_TOL
    h = float(h_ap_mm)
    masks = ~np.isnan(P[:, :, 0])
    # frames the batch takes: >= 4 points, whole NaN rows, valid noise and a non-degenerate geometry; the
    # others go through solve(), which words why (the same tests, vectorised over the frames of one mask)
    take = (masks.sum(axis=1) >= 4) & np.all(np.isnan(P[:, :, 1]) == ~masks, axis=1)
    take &= _valid_noise(sig, masks)
    Wall = np.zeros((F, N, 2, 2))
    for mask in np.unique(masks[take], axis=0):
        fr = np.flatnonzero(take & np.all(masks == mask, axis=1))
        take[fr[_degenerate_frames(b[mask], P[fr][:, mask], h)]] = False
    fr = np.flatnonzero(take)
    Winv = np.linalg.inv(np.where(masks[fr][..., None, None], sig[fr], np.eye(2)))   # as solve() does
    Wall[fr] = np.where(masks[fr][..., None, None], Winv, 0.0)
    starts_of: dict[int, list] = {}
    if level:   # AoA of every frame of one mask at once (lps.pose.aoa.solve_aoa_batch)
        for mask in np.unique(masks[take], axis=0):
            fm = np.flatnonzero(take & np.all(masks == mask, axis=1))
            try:
                tt, gg = solve_aoa_batch(b[mask], P[fm][:, mask], h)
            except LpsError:   # one frame AoA cannot solve: frame by frame (that one goes to solve())
                tt, gg = [], []
                for f in fm:
                    try:
                        t_, R_, _ = solve_aoa(b[mask], P[f, mask], h)
                        tt.append(t_)
                        gg.append(np.arctan2(R_[1, 0], R_[0, 0]))
                    except LpsError:
                        tt.append(None)
                        gg.append(None)
            for f, t_, g_ in zip(fm, tt, gg):
                if t_ is not None:
                    starts_of[int(f)] = [(t_, rot_z(g_))]
    owner, T0, R0 = [], [], []
    for f in np.flatnonzero(take):
        used = masks[f]
        if level:
            starts = starts_of.get(int(f))
            if starts is None:
                continue
        else:
            bu, pu = b[used], P[f, used]
            try:
                if planar:
                    starts = [(c.position_m, c.R) for c in solve_ippe(bu, pu, h_ap_mm)[:2]]
                else:
                    starts = [(c.position_m, c.R)
                              for c in solve_epnp(bu, pu, h_ap_mm)[:1] + solve_sqpnp(bu, pu, h_ap_mm)[:1]]
            except LpsError:
                continue
        pp = prior_pose(priors[f])
        if pp is not None:
            starts.append(pp)
        for t, R in starts:
            t = np.array(t, float)
            if zfix is not None:
                t[2] = zfix
            owner.append(f)
            T0.append(t)
            R0.append(rot_z(euler_from_rotation(R)[2]) if level else np.asarray(R, float))
    Ps = np.where(masks[:, :, None], P, 0.0)
    if owner:
        owner = np.array(owner)
        ts, Rs, _, conv = lm_refine(b, Ps[owner], Wall[owner], np.array(T0), np.array(R0), h_ap_mm,
                                    basis=basis_for(level, zfix is not None), max_iter=40)
        slow = np.flatnonzero(~conv)
        if len(slow):   # a slow valley: carried on from where the budget ended, as ml_candidates does
            ts2, Rs2, _, conv2 = lm_refine(b, Ps[owner[slow]], Wall[owner[slow]], ts[slow], Rs[slow], h_ap_mm,
                                           basis=basis_for(level, zfix is not None), max_iter=200)
            ts, Rs, conv = ts.copy(), Rs.copy(), conv.copy()
            ts[slow], Rs[slow], conv[slow] = ts2, Rs2, conv2
        done = []   # (frame, used, best, others, status, reason)
        # the refusal test of solve(), vectorised: RMS of the image noise and spread of the points per frame
        tr = np.where(masks, (sig[..., 0, 0] + sig[..., 1, 1]) / 2, 0.0)
        nu = masks.sum(axis=1)
        sigma_rms = np.sqrt(tr.sum(axis=1) / np.maximum(nu, 1))
        mu = Ps.sum(axis=1) / np.maximum(nu, 1)[:, None]
        spread = np.sqrt(np.where(masks, np.sum((Ps - mu[:, None]) ** 2, axis=2), 0.0).sum(axis=1) / np.maximum(nu, 1))
        limit = np.maximum(FIT_FAIL_RATIO * spread, FIT_FAIL_SIGMAS * sigma_rms)
        bounds = np.flatnonzero(np.diff(owner)) + 1
        for k in np.split(np.arange(len(owner)), bounds):
            f = int(owner[k[0]])
            if not np.all(conv[k]):
                continue
            used = masks[f]
            bu, pu = b[used], P[f, used]
            cands = [candidate(bu, pu, ts[i], Rs[i], h_ap_mm, "ml") for i in k]
            best, others, status, reason = choose(cands, priors[f], costs=_costs(cands, bu, pu, h_ap_mm, None,
                                                                                         Wall[f][used]),
                                                  dof=pose_dof("ml", constraints), n_points=len(bu))
            if best is None:
                continue
            if best.residual_rms_mm > limit[f]:
                continue   # solve() words the refusal
            if level:      # the level model's goodness of fit, as solve() (_level_misfit): its lowest minimum
                from lps.pose._result import level_test
                from lps.pose.fast import batch_cost

                kk = len(cands)
                cst = batch_cost(np.broadcast_to(bu, (kk,) + bu.shape), np.broadcast_to(pu, (kk,) + pu.shape),
                                 np.broadcast_to(Wall[f][used], (kk,) + Wall[f][used].shape),
                                 np.array([c.position_m for c in cands]), np.array([c.R for c in cands]), h)
                cst = cst[np.isfinite(cst)]
                why_not = (level_test(float(np.min(cst)), 2 * len(bu) - pose_dof("ml", constraints),
                                      noise_dof=frame_noise_dof(nus[f], used)) if len(cst) else None)
                if why_not:
                    out[f] = no_fix(why_not, used, "ml")
                    continue
            else:          # 6-DoF: the goodness of fit, as solve() (lps.pose.ml.fit_test)
                from lps.pose.ml import fit_test

                why_not = fit_test(bu, pu, h, sig[f][used], [best] + list(others), constraints)
                if why_not:
                    out[f] = no_fix(why_not, used, "ml")
                    continue
            done.append((f, used, best, others, status, reason))
        if covariance == "laplace":
            covs = []
            if done:   # the CRB at the estimates (crb.fisher_information, invert_free), vectorised
                fr = [d[0] for d in done]
                with np.errstate(divide="ignore", invalid="ignore"):
                    G = image_jacobians(b, [d[2].position_m for d in done], [d[2].R for d in done], h)
                G = np.where(masks[fr][:, :, None, None], G, 0.0)
                covs = invert_free_batch(np.einsum("fnai,fnab,fnbj->fij", G, Wall[fr], G), fixed_indices(cons))
        else:
            from lps.pose.uncertainty import ml_covariances_batch

            fr = [d[0] for d in done]
            covs = ml_covariances_batch(b, P[fr], h_ap_mm, sig[fr], np.array([d[1] for d in done]).reshape(len(fr), N),
                                        [d[2] for d in done], [d[3] for d in done], constraints) if done else []
        for (f, used, best, others, status, reason), cov in zip(done, covs):
            out[f] = PoseResult(status=status, position_m=best.position_m, R=best.R,
                                rotation_rad=best.rotation_rad, covariance=cov, reason=reason, used=used,
                                residual_rms_mm=best.residual_rms_mm, method="ml", alternatives=others)
    return [r if r is not None else solve(b, P[f], h_ap_mm, "ml", sig[f], priors[f], constraints,
                                          attitude=attitude, noise_dof=nus[f])
            for f, r in enumerate(out)]


def warm_up(background: bool = False, on_done=None) -> float | None:
    """Compile (or load from the cache) the pose kernels (:mod:`lps.pose._kernels`, and the trackers'
    :mod:`lps.pose._track_kernels`) now; returns seconds taken.

    numba compiles a kernel at its first call (~15 s for all of them on this machine, idle), caching the
    machine code in ``__pycache__`` (or ``NUMBA_CACHE_DIR``) so that later processes only load it (~0.25 s).
    A pose service calls this at start so that its first real frame does not pay the compilation. Every
    kernel is called once with the argument types the solvers use. ``background=True``: in a daemon thread
    (a service comes up and answers at once; a frame that arrives meanwhile waits for the kernels), calling
    ``on_done(seconds)`` when finished; returns None.
    """
    import time

    if background:
        import threading

        def run():
            s = warm_up()
            if on_done is not None:
                on_done(s)

        threading.Thread(target=run, name="lps-pose-warm-up", daemon=True).start()
        return None

    from lps.pose import _kernels

    t0 = time.perf_counter()
    b = np.array([[[0.3, 0.3, 3.0], [-0.3, 0.3, 3.0], [-0.3, -0.3, 3.0], [0.3, -0.3, 3.0]]])
    p = np.zeros((1, 4, 2))
    W = np.broadcast_to(np.eye(2), (1, 4, 2, 2)).copy()
    t = np.zeros((1, 3))
    R = np.eye(3)[None].copy()
    A = np.eye(6)[None].copy()
    for newton in (True, False):
        _kernels.lm_batch(b, p, W, t.copy(), R.copy(), 2.6, A, np.array([2], np.int64), np.array([1e-10]), newton)
    _kernels.cost_batch(b, p, W, t, R, 2.6)
    _kernels.information_batch(b, W, t, R, 2.6, A)
    _kernels.exp_so3_batch(t)
    _kernels.reprojection_rms(b[0], p[0], t[0], R[0], 2.6)
    v, i0, j0, c12, d12, c, _ = _kernels.rpnp_polynomial(b[0], np.array([[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1],
                                                                         [0.1, -0.12]]), 2.6)
    _kernels.rpnp_poses(_kernels.polish_roots(np.array([1.0]), c), v, i0, j0, c12, d12, b[0])
    from lps.pose import _track_kernels      # the trackers' (track, track-level)

    _track_kernels.warm_up()
    return time.perf_counter() - t0
