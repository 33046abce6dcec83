"""Every method of every frame waiting, refined together (issue 15): batched passes over the frame memo.

:func:`solve_frames` runs each frame's methods (closures calling :func:`lps.pose.solve`) in the collect mode
of :mod:`lps.pose.memo`: a method stops at the first Levenberg-Marquardt refinement that is not solved yet
(RPnP's polish, the ML starts, a closed form's ML point, the likelihood profile of the honest covariance)
and queues its rows; the rows queued by all methods of all frames are solved in one vectorised call
(:func:`lps.pose.memo.run_requests`); the methods run again and get further. A frame of the default six
methods needs four such passes (RPnP polish -> ML starts -> profiles -> done), so its eight sequential
refinements become three vectorised ones, and frames of different receivers share them too.

The decisions are the solvers' own (nothing here chooses a start, a candidate or a status): the last pass of
each method is :func:`lps.pose.solve` itself with every refinement already in the memo (a pass that queued
rows is never taken as the answer, even if some handler on the way caught the :class:`~lps.pose.memo.Deferred`). Frames of one
receiver must go in order (a method's prior is its previous fix), so a batch holds at most one frame per
receiver; :meth:`lps.pipeline.PoseStage.process_many` forms the rounds.
"""

from __future__ import annotations

from collections.abc import Callable

from lps.pose import memo

__all__ = ["solve_frames"]

BATCHED = None     # solve_frames' default for ``batched`` (None: by the backend)
MAX_PASSES = 12   # a frame of the six default methods needs 4; the rest is computed directly


def solve_frames(jobs: list[tuple[dict, dict[str, Callable]]], stats: dict | None = None,
                 batched: bool | None = None) -> list[dict]:
    """Run every frame's method closures with their refinements batched (module doc).

    Parameters
    ----------
    jobs : one (memo dict, {method: closure}) per frame; each closure returns its method's result and is
        run with that frame's memo active (:func:`lps.pose.memo.use`), in the order given, from the pass
        given by its attribute ``first_pass`` (default 1: a closure that is costly to start again can wait
        for the refinements every method needs first).
    stats : optional dict that receives ``passes`` and ``rows`` (refinement rows solved in batches).
    batched : run the collect passes (True) or every frame's methods straight through with its memo (False;
        the same results). Default: passes only with the numpy backend (``lps.pose.fast.BACKEND``); with the
        compiled kernels a refinement row costs microseconds and re-running the methods' Python in every
        pass costs more than the batches save (lps bench: default six 18 ms sequential, 28 ms in passes).

    Returns
    -------
    One {method: result} per frame, in the jobs' order.
    """
    batched = BATCHED if batched is None else batched
    if batched is None:
        from lps.pose import fast

        batched = fast.BACKEND == "numpy"
    results = [dict() for _ in jobs]
    todo = [dict(fns) for _, fns in jobs]
    passes = rows = 0
    if not batched:
        todo = [dict(sorted(t.items(), key=lambda kv: getattr(kv[1], "first_pass", 1))) for t in todo]
    # one method of one frame has nothing to share a batch with: it runs straight through (no passes)
    while batched and any(todo) and passes < MAX_PASSES and sum(len(t) for t in todo) > 1:
        passes += 1
        requests: list = []
        progress = False
        with memo.collect(requests):
            for (m, _), left, res in zip(jobs, todo, results):
                with memo.use(m):
                    for name in list(left):
                        if passes < getattr(left[name], "first_pass", 1):
                            continue
                        n0 = len(requests)
                        try:
                            r = left[name]()
                        except memo.Deferred:
                            continue
                        if len(requests) > n0:   # a deferral caught on the way out: not an answer yet
                            continue
                        res[name] = r
                        del left[name]
                        progress = True
        if not requests and not progress:
            break
        rows += memo.run_requests(requests)
    for (m, _), left, res in zip(jobs, todo, results):   # whatever still waits: computed directly
        with memo.use(m):
            for name, fn in left.items():
                res[name] = fn()
    if stats is not None:
        stats["passes"] = stats.get("passes", 0) + passes
        stats["rows"] = stats.get("rows", 0) + rows
    return results


# ---------------------------------------------------------------------------------------------------------
# The level-receiver pair of the fleet (``aoa`` and ``ml-level``) for every frame waiting, vectorised.

LEVEL_METHODS = ("aoa", "ml-level")


def solve_level_frames(beacons_m, image_points_mm, h_ap_mm: float, sigma_mm, priors_ml, priors_aoa=None,
                       aoa: bool = True, visibility=None, attitude: str = "level", noise_dof=None) -> tuple[list, list]:
    """``ml-level`` (and ``aoa``) of F frames of one cell, as :func:`lps.pose.solve` gives them, vectorised.

    What :func:`lps.pose.solve` does for ``method="ml", constraints={"level": True}`` and for ``"aoa"`` with
    the image noise known, with the frames of every receiver waiting stacked: the screening (degeneracy,
    noise validity, the refusal limit), the AoA closed form (:func:`lps.pose.aoa.solve_aoa_batch`), every
    Levenberg-Marquardt refinement (the ML starts: AoA and the prior, as :func:`lps.pose.solve_batch`; AoA's
    own minimum), the candidate choice (:func:`lps.pose._result.choose`, per frame), the level model's
    goodness-of-fit test (:func:`lps.pose._result.level_test`: ``no_fix`` "not level", issue 14) and the honest
    covariances (:mod:`lps.pose.uncertainty`: the Laplace covariance, the profile traced in one batch, the
    enclosure of the other minima, AoA's propagated covariance and its cover), each step over the stack.
    AoA's likelihood analysis is ``ml-level``'s when AoA's ML point is that minimum (the frame memo's
    rule, :func:`lps.pose.uncertainty._likelihood_analysis`). The ML starts are AoA and the prior (as
    :func:`lps.pose.solve_batch`), where :func:`lps.pose.solve` also refines IPPE/EPnP/SQPnP/RPnP's
    level projections: they reach the same minimum on the fleet's frames (tests/test_pose_fleet.py
    compares every recorded frame's fixes, to 1e-8 m).

    Parameters
    ----------
    beacons_m : (N, 3); image_points_mm : (F, N, 2), NaN rows missing; sigma_mm : (F, N, 2, 2).
    priors_ml, priors_aoa : one prior (a previous result or None) per frame for each method.
    aoa : also solve ``aoa``.
    visibility : one :class:`lps.pose.visibility.Visibility` (or None) per frame, the beacons the image-point
        gate dropped: a frame with one is left to :func:`lps.pose.solve`, which tests the candidates against
        them and puts their unsaturated axes into the ``ml`` fit (issue 14; not vectorised: a few frames).
    attitude : the receiver's declared attitude (:func:`lps.pose.solve`): "free" answers every frame ``no_fix``
        (:data:`lps.pose._result.NOT_DECLARED_LEVEL`), both methods.
    noise_dof : the noise estimate's degrees of freedom, one per frame or (F, N) per point (0: unknown), for
        the level test's limit (:func:`lps.pose._result.level_test`); None: the noise is known.

    Returns
    -------
    (ml_results, aoa_results): one :class:`lps.pose.PoseResult` per frame, or None where the frame is left to
    :func:`lps.pose.solve` (fewer than 4 points, invalid noise, degenerate geometry, a refusal, a start that
    fails: solve() words the reason); ``aoa_results`` is all None when ``aoa`` is False.
    """
    import math

    import numpy as np

    from lps.conventions import euler_from_rotation, rot_z
    from lps.errors import LpsError
    from lps.pose import (FIT_FAIL_RATIO, FIT_FAIL_SIGMAS, PoseResult, _degenerate_frames, _valid_noise,
                          pose_dof)
    from lps.pose._result import (candidate, choose, frame_noise_dof, frames_noise_dof, level_test, no_fix,
                                  prior_pose, rotation_distance_rad, same_pose, undeclared_level)
    from lps.pose.aoa import solve_aoa_batch
    from lps.pose.crb import image_jacobians, invert_free_batch
    from lps.pose.fast import _lm_refine, basis_for, batch_cost
    from lps.pose import uncertainty as unc

    b = np.asarray(beacons_m, float)
    P = np.asarray(image_points_mm, float)
    F, N = P.shape[:2]
    h = float(h_ap_mm)
    sig = np.asarray(sigma_mm, float)
    priors_aoa = priors_aoa if priors_aoa is not None else [None] * F
    if undeclared_level(attitude, "aoa") is not None:      # issue 14: a receiver not declared level
        return ([undeclared_level(attitude, "ml", {"level": True}, np.zeros(N, bool)) for _ in range(F)],
                [undeclared_level(attitude, "aoa", None, np.zeros(N, bool)) if aoa else None for _ in range(F)])
    ndof = frames_noise_dof(noise_dof, F)
    out_ml: list = [None] * F
    out_aoa: list = [None] * F
    masks = ~np.isnan(P[:, :, 0])
    take = (masks.sum(axis=1) >= 4) & np.all(np.isnan(P[:, :, 1]) == ~masks, axis=1) & np.all(np.isfinite(b))
    take &= _valid_noise(sig, masks) & np.all(np.isfinite(np.where(masks[..., None], P, 0.0)), axis=(1, 2))
    if visibility is not None:
        take &= np.array([v is None for v in visibility], bool)
    groups = []
    by_mask: dict = {}
    for f in np.flatnonzero(take).tolist():     # the frames by their detected beacons (np.unique, without its sort)
        by_mask.setdefault(masks[f].tobytes(), []).append(f)
    for fl in by_mask.values():
        fr = np.array(fl)
        mask = masks[fr[0]]
        bad = _degenerate_frames(b[mask], P[fr][:, mask], h)
        take[fr[bad]] = False
        if (~bad).any():
            groups.append((mask, fr[~bad]))
    if not groups:
        return out_ml, out_aoa
    equal_heights = np.ptp(b[:, 2]) <= 1e-12 * max(1.0, float(np.max(np.abs(b[:, 2]))))
    # the information matrices as lps.pose.crb.information_matrices writes them (2 x 2 inverses)
    a_, b_, c_, d_ = sig[..., 0, 0], sig[..., 0, 1], sig[..., 1, 0], sig[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        det = a_ * d_ - b_ * c_
        Winv = np.stack([np.stack([d_ / det, -b_ / det], -1), np.stack([-c_ / det, a_ / det], -1)], -2)
    W = np.where(masks[..., None, None], Winv, 0.0)
    Ps = np.where(masks[..., None], P, 0.0)
    basis = basis_for(True, False)
    dof = pose_dof("ml", {"level": True})
    # the refusal limit of solve(), per frame (the same for aoa: both with the noise known)
    nu = masks.sum(axis=1)
    with np.errstate(invalid="ignore"):
        tr = np.where(masks, (sig[..., 0, 0] + sig[..., 1, 1]) / 2, 0.0)
    sigma_rms = np.sqrt(tr.sum(axis=1) / np.maximum(nu, 1))
    mu = Ps.sum(axis=1) / np.maximum(nu, 1)[:, None]
    spread = np.sqrt(np.where(masks, np.sum((Ps - mu[:, None]) ** 2, axis=2), 0.0).sum(axis=1) / np.maximum(nu, 1))
    limit = np.maximum(FIT_FAIL_RATIO * spread, FIT_FAIL_SIGMAS * sigma_rms)

    # AoA of every frame (per mask) and the rows to refine: ML from AoA (budget 40) and from the prior, and
    # AoA's own minimum (fix_covariance: budget 30)
    t_aoa = np.zeros((F, 3))
    g_aoa = np.full(F, np.nan)
    Ca_all = np.full((F, 6, 6), np.nan)      # AoA's propagated covariance (aoa_covariance), when asked
    for mask, fr in groups:
        if aoa and equal_heights:   # the frames' AoA and the 4n perturbed solves of their covariances in one call
            try:
                sets, eps = unc.aoa_perturbed_sets(P[fr][:, mask])
                ta, ga = solve_aoa_batch(b[mask], np.concatenate([P[fr][:, mask], sets]), h)
                t_aoa[fr], g_aoa[fr] = ta[:len(fr)], ga[:len(fr)]
                Ca_all[fr] = unc.aoa_covariances_from(ta[len(fr):], ga[len(fr):], eps,
                                                      np.linalg.inv(Winv[fr][:, mask]))
                continue
            except LpsError:
                pass      # a frame AoA cannot solve: as below, and its covariance frame by frame
        try:
            # (a stack of one frame takes other numpy code paths, ~1e-15 apart: padded to two, a frame's
            # start, and so its answer, does not depend on how many frames it was batched with)
            Pf = P[fr][:, mask] if len(fr) > 1 else np.repeat(P[fr][:, mask], 2, axis=0)
            ta, ga = solve_aoa_batch(b[mask], Pf, h)
            t_aoa[fr], g_aoa[fr] = ta[:len(fr)], ga[:len(fr)]
        except LpsError:
            for f in fr:
                try:
                    ta, ga = solve_aoa_batch(b[mask], np.repeat(P[f, mask][None], 2, axis=0), h)
                    t_aoa[f], g_aoa[f] = ta[0], ga[0]
                except LpsError:
                    take[f] = False
    frames = [int(f) for _, fr in groups for f in fr if take[f]]
    row_f, row_kind, T0, R0, budget = [], [], [], [], []
    for f in frames:
        Ra = rot_z(g_aoa[f])
        starts = [("aoa", t_aoa[f], rot_z(euler_from_rotation(Ra)[2]), 40)]
        pp = prior_pose(priors_ml[f])
        if pp is not None:
            starts.append(("prior", pp[0], rot_z(euler_from_rotation(pp[1])[2]), 40))
        if aoa:
            starts.append(("local", t_aoa[f], rot_z(float(np.arctan2(Ra[1, 0], Ra[0, 0]))), 30))
        for kind, t0, r0, it in starts:
            row_f.append(f)
            row_kind.append(kind)
            T0.append(t0)
            R0.append(r0)
            budget.append(it)
    row_f = np.array(row_f)
    ts, Rs, _, conv = _lm_refine(b, Ps[row_f], W[row_f], np.array(T0, float), np.array(R0, float), h, basis,
                                 np.array(budget), 1e-10)
    slow = np.flatnonzero(~conv)
    if len(slow):   # carried on from where the budget ended (refine_fast: 5 x 40; fix_covariance: 200)
        ts2, Rs2, _, conv2 = _lm_refine(b, Ps[row_f[slow]], W[row_f[slow]], ts[slow], Rs[slow], h, basis, 200, 1e-10)
        ts, Rs, conv = ts.copy(), Rs.copy(), conv.copy()
        ts[slow], Rs[slow], conv[slow] = ts2, Rs2, conv2
    rcost = batch_cost(b, Ps[row_f], W[row_f], ts, Rs, h)
    rows_of: dict[int, dict] = {}
    for i, (f, kind) in enumerate(zip(row_f.tolist(), row_kind)):
        rows_of.setdefault(f, {})[kind] = i

    # ml-level: the candidates, the choice and the refusal, per frame (solve() and choose() as they are)
    done = []          # (frame, used, best, others, status, reason)
    for f in frames:
        rk = rows_of[f]
        ml_rows = [rk[k] for k in ("aoa", "prior") if k in rk]
        if not all(conv[i] for i in ml_rows):
            continue    # refine_fast's scipy fallback: solve() does it
        used = masks[f]
        bu, pu = b[used], P[f, used]
        cands = [candidate(bu, pu, ts[i], Rs[i], h, "ml") for i in ml_rows]
        if len(cands) == 2 and same_pose(cands[0], cands[1], 1e-6 * max(1.0, np.linalg.norm(cands[0].position_m)),
                                          1e-6):
            # the prior's start reached AoA's minimum: AoA's stands for it (whichever ended 1e-15 lower would
            # make the fix depend on the previous frame's bits: replay and any worker count must agree)
            cands, ml_rows = cands[:1], ml_rows[:1]
        cands = [c for c in cands if np.isfinite(c.residual_rms_mm)]
        if not cands:
            continue
        costs = None
        if len(cands) >= 2:
            costs = [rcost[i] for i, c in zip(ml_rows, cands)] if len(cands) == len(ml_rows) else None
            if costs is None:
                continue
        best, others, status, reason = choose(cands, priors_ml[f], costs=costs, dof=dof, n_points=int(used.sum()))
        if best is None or best.residual_rms_mm > limit[f]:
            continue
        if not (np.isfinite(best.position_m).all() and np.isfinite(best.R).all()):
            continue
        # the level model's goodness of fit (issue 14; lps.pose._level_misfit): its lowest minimum's cost
        cst = [float(rcost[i]) for i in ml_rows if np.isfinite(rcost[i])]
        why_not = level_test(min(cst), 2 * int(used.sum()) - dof, noise_dof=frame_noise_dof(ndof[f], used)) if cst else None
        if why_not:
            out_ml[f] = no_fix(why_not, used, "ml")
            continue
        done.append((f, used, best, others, status, reason))
    if not done:
        return out_ml, out_aoa

    free = [0, 1, 2]
    rot_basis = np.eye(6)[:, 5:]
    fixed = (3, 4)

    def analyses(fr, t_ml, R_ml):
        """_likelihood_analysis of frames fr at (t_ml, R_ml): (c_min, C6 list, plan, t_opt, c) or None rows."""
        c_min = batch_cost(b, Ps[fr], W[fr], t_ml, R_ml, h)
        with np.errstate(divide="ignore", invalid="ignore"):
            G = image_jacobians(b, t_ml, R_ml, h)
        G = np.where(masks[fr][:, :, None, None], G, 0.0)
        C6s = invert_free_batch(np.einsum("fnai,fnab,fnbj->fij", G, W[fr], G), fixed)
        ok = np.array([C is not None and np.isfinite(C).all() for C in C6s]) & np.isfinite(c_min)
        C6 = np.array([C if o else np.eye(6) for C, o in zip(C6s, ok)])
        plan = unc.profile_plans_batch(t_ml, C6[:, :3, :3], free, rot_basis)
        n = plan["n_r"] * plan["n_p"]
        A = np.repeat(plan["basis"], n, axis=0)
        t_opt, _, c, _ = _lm_refine(b, np.repeat(Ps[fr], n, axis=0), np.repeat(W[fr], n, axis=0), plan["T"],
                                    np.repeat(R_ml, n, axis=0), h, A, 10, 1e-8)
        return ok, c_min, C6, plan, t_opt, c

    def finish(ok, c_min, C6, plan, t_opt, c, extras):
        """Position block from the profile, carried into the 6 x 6 (None rows where it fails)."""
        out = [None] * len(c_min)
        try:
            Cp = unc.profile_finish_batch(plan, t_opt, c, c_min, extras)
            Cs = unc.with_position_blocks(C6, Cp, free)
        except np.linalg.LinAlgError:          # one frame's failure: each frame alone
            Cs = []
            n = plan["n_r"] * plan["n_p"]
            for j in range(len(c_min)):
                sub = {k: (v[j:j + 1] if k in ("t_hat", "Vs", "ls", "basis") else v) for k, v in plan.items()}
                try:
                    Cp = unc.profile_finish_batch(sub, t_opt[j * n:(j + 1) * n], c[j * n:(j + 1) * n],
                                                  c_min[j:j + 1], [extras[j]])
                    Cs.append(unc.with_position_blocks(C6[j:j + 1], Cp, free)[0])
                except np.linalg.LinAlgError:
                    Cs.append(None)
        for j in range(len(c_min)):
            if ok[j] and Cs[j] is not None and np.isfinite(Cs[j]).all():
                out[j] = Cs[j]
        return out

    fr_ml = np.array([d[0] for d in done])
    T_ml = np.array([d[2].position_m for d in done])
    R_ml = np.array([d[2].R for d in done])
    ok, c_min, C6, plan, t_opt, c = analyses(fr_ml, T_ml, R_ml)
    extras = []
    for j, (f, used, best, others, _, _) in enumerate(done):
        ex = []
        if others:
            ca = batch_cost(b, Ps[[f] * len(others)], W[[f] * len(others)], np.array([o.position_m for o in others]),
                            np.array([o.R for o in others]), h)
            ex = [(o.position_m, max(float(x) - c_min[j], 0.0)) for o, x in zip(others, ca) if np.isfinite(x)]
        extras.append(ex)
    covs = finish(ok, c_min, C6, plan, t_opt, c, extras)
    for j, ((f, used, best, others, status, reason), cov) in enumerate(zip(done, covs)):
        out_ml[f] = PoseResult(status=status, position_m=best.position_m, R=best.R, rotation_rad=best.rotation_rad,
                               covariance=cov, reason=reason, used=used, residual_rms_mm=best.residual_rms_mm,
                               method="ml", alternatives=others)
    if not aoa:
        return out_ml, out_aoa

    # aoa: its candidate and choice, the refusal; fix_covariance("aoa") with ml-level's analysis when AoA's ML
    # point is that minimum
    j_of = {int(f): j for j, f in enumerate(fr_ml)}
    a_done = []        # (frame, used, best, status, reason, t_ml, R_ml, minima, j_or_None)
    for f in fr_ml.tolist():
        j = j_of[f]
        if not ok[j]:
            continue
        if not equal_heights:
            continue      # solve_aoa may have used its linear fallback (and its note): solve() says so
        used = masks[f]
        bu, pu = b[used], P[f, used]
        Ra = rot_z(g_aoa[f])
        # choose() of one candidate: that one, "ok", no reason (a prior has no tie to break)
        best, status, reason = candidate(bu, pu, t_aoa[f], Ra, h, "aoa"), "ok", ""
        if not np.isfinite(best.residual_rms_mm) or best.residual_rms_mm > limit[f]:
            continue
        if not (np.isfinite(best.position_m).all() and np.isfinite(best.R).all()):
            continue
        rk = rows_of[f]
        if not conv[rk["local"]]:
            continue
        # _ml_minima: the local minimum and ml-level's refinement from the closed form, lowest cost first
        mc = [(ts[rk["local"]], Rs[rk["local"]], rcost[rk["local"]], "local"), (ts[rk["aoa"]], Rs[rk["aoa"]],
                                                                                rcost[rk["aoa"]], "ml")]
        mc = [m_ for m_ in mc if np.isfinite(m_[2])]
        mc.sort(key=lambda m_: m_[2])
        uniq = []
        for m_ in mc:     # same_pose() of the minima, lowest cost first
            if not any(math.sqrt(float((m_[0] - u_[0]) @ (m_[0] - u_[0]))) <= 1e-6 * max(1.0, np.linalg.norm(u_[0]))
                       and rotation_distance_rad(m_[1], u_[1]) <= 1e-6 for u_ in uniq):
                uniq.append(m_)
        if not uniq:
            continue
        why_not = level_test(float(uniq[0][2]), 2 * int(used.sum()) - dof,    # issue 14, as for ml-level
                             noise_dof=frame_noise_dof(ndof[f], used))
        if why_not:
            out_aoa[f] = no_fix(why_not, used, "aoa")
            continue
        t_m, R_m = uniq[0][0], uniq[0][1]
        minima = [candidate(bu, pu, u_[0], u_[1], h, "ml") for u_ in uniq[1:]]
        # the memo's rule: the same minimum as ml-level's analysed one
        sd = float(np.sqrt(max(np.min(np.diag(C6[j])[free]), 0.0)))
        same = (np.max(np.abs(T_ml[j] - t_m)) <= 1e-3 * sd and rotation_distance_rad(R_ml[j], R_m) <= 1e-6)
        a_done.append((f, used, best, status, reason, t_m, R_m, others + minima, j if same else None))
    if not a_done:
        return out_ml, out_aoa
    new = [k for k, d in enumerate(a_done) if d[8] is None]
    if new:   # a different minimum: its own analysis (rare)
        nfr = np.array([a_done[k][0] for k in new])
        n_ok, n_cmin, n_C6, n_plan, n_topt, n_c = analyses(nfr, np.array([a_done[k][5] for k in new]),
                                                           np.array([a_done[k][6] for k in new]))
    # gather the analyses: ml-level's rows or the new ones
    sel_ok, sel_cmin, sel_C6, sel_topt, sel_c = [], [], [], [], []
    n = plan["n_r"] * plan["n_p"]
    keys = ("t_hat", "Vs", "ls", "basis")
    stacks = {k: [] for k in keys}
    for k, d in enumerate(a_done):
        if d[8] is not None:
            j, src = d[8], (ok, c_min, C6, plan, t_opt, c)
        else:
            j, src = new.index(k), (n_ok, n_cmin, n_C6, n_plan, n_topt, n_c)
        o_, cm_, C6_, pl_, to_, c__ = src
        sel_ok.append(o_[j])
        sel_cmin.append(cm_[j])
        sel_C6.append(C6_[j])
        sel_topt.append(to_[j * n:(j + 1) * n])
        sel_c.append(c__[j * n:(j + 1) * n])
        for kk in keys:
            stacks[kk].append(pl_[kk][j])
    a_plan = dict(plan, **{kk: np.array(v) for kk, v in stacks.items()})
    a_cmin = np.array(sel_cmin)
    a_C6 = np.array(sel_C6)
    a_tml = a_plan["t_hat"]
    afr = [d[0] for d in a_done]
    a_extras = []
    for k, d in enumerate(a_done):
        f, others = d[0], d[7]
        ex = []
        if others:
            ca = batch_cost(b, Ps[[f] * len(others)], W[[f] * len(others)], np.array([o.position_m for o in others]),
                            np.array([o.R for o in others]), h)
            ex = [(o.position_m, max(float(x) - a_cmin[k], 0.0)) for o, x in zip(others, ca) if np.isfinite(x)]
        a_extras.append(ex)
    # ml-level's analysis with nothing else to enclose for either: its covariance is the same computation
    reuse = [d[8] is not None and not a_extras[k] and not extras[d[8]] for k, d in enumerate(a_done)]
    a_covs = [covs[d[8]] if r else None for d, r in zip(a_done, reuse)]
    rest = [k for k, r in enumerate(reuse) if not r]
    if rest:
        sub = dict(a_plan, **{kk: a_plan[kk][rest] for kk in keys})
        got = finish(np.array(sel_ok)[rest], a_cmin[rest], a_C6[rest], sub,
                     np.concatenate([sel_topt[k] for k in rest]), np.concatenate([sel_c[k] for k in rest]),
                     [a_extras[k] for k in rest])
        for k, cv in zip(rest, got):
            a_covs[k] = cv
    # + d d.T for AoA's offset from the ML point, AoA's propagated covariance, the cover
    C = np.array([x if x is not None else np.eye(6) for x in a_covs])
    dd = np.array([d[2].position_m for d in a_done]) - a_tml
    C[:, :3, :3] += dd[:, :, None] * dd[:, None, :]
    afr_arr = np.array(afr)
    Ca = Ca_all[afr_arr]
    for mask, _ in groups:
        ks = np.flatnonzero(np.all(masks[afr_arr] == mask, axis=1) & np.isnan(Ca[:, 0, 0]))
        if not len(ks):
            continue
        fk = afr_arr[ks]
        Sp = np.linalg.inv(Winv[fk][:, mask])
        try:
            Ca[ks] = unc.aoa_covariances_batch(b[mask], P[fk][:, mask], h, Sp)
        except LpsError:
            for q, (kk, f) in enumerate(zip(ks, fk)):
                try:
                    Ca[kk] = unc.aoa_covariances_batch(b[mask], P[f, mask][None], h, Sp[q][None])[0]
                except LpsError:
                    pass
    Cc = unc.cover_batch(np.where(np.isfinite(Ca), Ca, 0.0), C)
    for k, d in enumerate(a_done):
        f, used, best, status, reason = d[:5]
        cov = None
        if a_covs[k] is not None and np.isfinite(Ca[k]).all() and np.isfinite(Cc[k]).all():
            cov = 0.5 * (Cc[k] + Cc[k].T)
        out_aoa[f] = PoseResult(status=status, position_m=best.position_m, R=best.R, rotation_rad=best.rotation_rad,
                                covariance=cov, reason=reason, used=used, residual_rms_mm=best.residual_rms_mm,
                                method="aoa", alternatives=[])
    return out_ml, out_aoa
