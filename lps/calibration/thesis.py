"""The thesis' calibration algorithm (§4.4, Algorithm 1, Eqs. 4.57-4.61).

Phase 1 — aperture height (Eq. 4.57)
    ``h = H / (D / d_r + 1)`` for every pair of beacons seen at a point: ``D`` their distance,
    ``d_r`` the distance of their image points, ``H`` the height of the beacons above the receiver
    (the receiver level). ``d_r`` is measured from the ratios with ``λ = 1, c = 0, δ = 0``, i.e. from
    the spot centres, so what Eq. 4.57 measures is the *physical* pin-hole height ``h_ap / λ``: in
    our parametrisation (``h_ap`` held at its reference value, :mod:`lps.calibration.model`) phase 1
    gives the starting ``λ0 = h_ap / h``. (``ThesisOptions(h_ap_from_phase1=True)`` instead sets
    ``h_ap = h`` as the thesis does, and λ then comes out near 1: the positions are the same.)
Phase 2 — optical centre by branch and bound
    Over ``(x_c, y_c)`` in ±1 mm with step 0.1 mm, then ± one step around the best with half the
    step, down to 0.025 mm (three iterations) in the thesis. The objective is the 2D spread of the
    positions the PositioningAlgorithm — the AoA of :mod:`lps.pose` (method ``aoa``) — gives with
    the candidate intrinsics: ``sqrt(mean |(x, y) − (x, y)_true|²)`` over the points and rotations,
    i.e. the standard deviation of the position error about the ground truth. (Its spread about its
    own mean would not determine λ in phase 3: a wrong λ scales every image point, which moves every
    fix by the same height offset.)
Phase 3 — focal-length adjustment λ by branch and bound
    Over ``λ`` in 0.5..2 with step 0.1 down to 0.05 (two iterations) in the thesis, minimising the
    spread of the z error, ``sqrt(mean (z − z_true)²)``.
Phase 4 — aperture misalignment δ by linear least squares (Eqs. 4.58-4.61)
    ``δ = pinv(J) · [r_x; r_y]`` with the residuals ``r = û − f(p, δ)`` of every frame and beacon
    and ``J = ∂f/∂δ = −(l/2)·λ·[p_y, −p_x]`` (Eq. 4.60) at ``δ = 0``.

What we do beyond the thesis (the defaults; ``ThesisOptions.literal()`` is the algorithm as written):

* finer branch and bound: the optical centre to 0.1/32 = 0.003 mm and λ to 0.1/64 = 0.0016 (the
  thesis' 0.025 mm and 0.05 leave up to 12 µm and 2 % of grid error);
* phase 4 iterated (Gauss-Newton on δ, 3 steps) with the exact derivative of the rotated-spot model
  (the thesis' Eq. 4.61 is its first step);
* a second round of phases 2-4 around the first-round values: phase 2 ran with δ = 0, and an image
  rotated by δ about the photodiode centre finds ``Rot(δ)·c`` instead of ``c`` (6 µm at the thesis'
  values); the second round uses the δ of the first.
* by default the positions of phases 2-3 are computed from the run-averaged ratios of each point and
  rotation (``average_runs=True``, 50× fewer AoA solves); ``average_runs=False`` positions every run.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from lps.errors import LpsError
from lps.qada.geometry import Intrinsics

from .joint import CalibrationResult, ResidualModel, SingularDesign, identifiability
from .model import (
    DEFAULT_FREE,
    frame_positions,
    ideal_directions,
    image_model,
    measured_image_points,
    with_params,
)

__all__ = ["ThesisOptions", "branch_and_bound", "calibrate_thesis", "phase1_aperture_height", "phase4_delta"]

_FAIL_M = 10.0   # error counted for a point the candidate intrinsics cannot position


@dataclass(frozen=True)
class ThesisOptions:
    """Settings of Algorithm 1 (module docstring)."""

    centre_bound_mm: float = 1.0
    centre_step_mm: float = 0.1
    centre_tol_mm: float = 0.1 / 32
    lam_bounds: tuple = (0.5, 2.0)
    lam_step: float = 0.1
    lam_tol: float = 0.1 / 64
    delta_iterations: int = 3
    rounds: int = 2
    pose_method: str = "aoa"
    average_runs: bool = True
    h_ap_from_phase1: bool = False
    model: str = "auto"

    @classmethod
    def literal(cls, **kw) -> ThesisOptions:
        """Algorithm 1 as the thesis runs it: 0.025 mm and 0.05 tolerances, one LLS step, one round."""
        base = dict(centre_tol_mm=0.025, lam_tol=0.05, delta_iterations=1, rounds=1)
        base.update(kw)
        return cls(**base)


def branch_and_bound(f, lo, hi, step: float, tol: float):
    """Grid search that narrows to ± one step around the best and halves the step (Algorithm 1, lines 2-13).

    ``f`` maps a parameter vector to the value to minimise; the grid of each iteration spans
    ``lo..hi`` (per dimension) at ``step``; iterations run while ``step >= tol``. Returns
    ``(best, value, evaluations)``.

    Examples
    --------
    >>> best, v, n = branch_and_bound(lambda x: (x[0] - 0.3) ** 2, [-1.0], [1.0], 0.1, 0.025)
    >>> round(float(best[0]), 3), n
    (0.3, 25)
    """
    lo = np.atleast_1d(np.asarray(lo, float))
    hi = np.atleast_1d(np.asarray(hi, float))
    cache: dict = {}
    best, best_v = None, math.inf
    while step >= tol * (1 - 1e-9):
        axes = []
        for a, b in zip(lo, hi):
            n = int(round((b - a) / step))
            axes.append(a + step * np.arange(n + 1))
        for x in itertools.product(*axes):
            key = tuple(np.round(x, 12))
            if key not in cache:
                cache[key] = float(f(np.array(x)))
            if cache[key] < best_v:
                best, best_v = np.array(x), cache[key]
        lo, hi = best - step, best + step
        step /= 2.0
    return best, best_v, len(cache)


def phase1_aperture_height(data, nominal: Intrinsics, model: str = "auto"):
    """Eq. 4.57 over every pair of beacons at every point: ``(h_mm, per-pair values)``.

    The image points are those of the spot centres (``λ = 1, c = 0, δ = 0``), so ``h`` is the
    physical pin-hole height ``h_ap / λ`` (module docstring).
    """
    pm, vm, pos, _, _ = data.group_means()
    plain = with_params(nominal, lam=1.0, x_c_mm=0.0, y_c_mm=0.0, delta_rad=0.0)
    b = data.beacons_m
    hs = []
    for g in range(pm.shape[0]):
        idx = np.flatnonzero(vm[g])
        if len(idx) < 2:
            continue
        u = measured_image_points(pm[g, idx], plain, model)[0]
        for a, c in itertools.combinations(range(len(idx)), 2):
            i, j = idx[a], idx[c]
            d_r = float(np.linalg.norm(u[a] - u[c]))
            D = float(np.linalg.norm(b[i] - b[j])) * 1e3
            H = (0.5 * (b[i, 2] + b[j, 2]) - pos[g, 2]) * 1e3
            if d_r > 1e-9 and H > 0:
                hs.append(H / (D / d_r + 1.0))
    if not hs:
        raise SingularDesign("phase 1 (Eq. 4.57) needs two beacons detected at one point: none was")
    return float(np.mean(hs)), np.array(hs)


def _jac_delta(p, intr: Intrinsics, model: str):
    """``∂f/∂δ`` (N, 2): Eq. 4.60 with the exact rotated-spot derivative (equal to it at δ = 0)."""
    if image_model(intr, model) == "linear":
        d = intr.delta_rad
        M = np.array([[1.0, d], [-d, 1.0]])
        rot = np.column_stack([p[:, 1], -p[:, 0]])
        return -0.5 * intr.side_mm * intr.lam * (math.cos(d) * rot - math.sin(d) * p @ M.T)
    h = 1e-6
    up = measured_image_points(p, with_params(intr, delta_rad=intr.delta_rad + h), model)[0]
    um = measured_image_points(p, with_params(intr, delta_rad=intr.delta_rad - h), model)[0]
    return (up - um) / (2 * h)


def phase4_delta(data, intr: Intrinsics, iterations: int = 1, model: str = "auto") -> float:
    """δ by linear least squares (Eqs. 4.58-4.61), iterated ``iterations`` times from ``intr.delta_rad``.

    With ``intr.delta_rad = 0`` and one iteration this is the thesis' ``δ = pinv(J)·[r_x; r_y]``.
    """
    q = ideal_directions(data.beacons_m, data.position_m, data.R)
    v = data.valid & np.all(np.isfinite(q), axis=2)
    if not v.any():
        raise SingularDesign("phase 4 needs detected beacons with a ground-truth pose: none")
    p = data.p[v]
    u_hat = intr.h_ap_mm * q[v]
    delta = intr.delta_rad
    for _ in range(max(1, int(iterations))):
        cur = with_params(intr, delta_rad=delta)
        r = u_hat - measured_image_points(p, cur, model)[0]        # Eq. 4.58
        J = _jac_delta(p, cur, model)                                # Eq. 4.60
        Jv = np.concatenate([J[:, 0], J[:, 1]])[:, None]
        rv = np.concatenate([r[:, 0], r[:, 1]])
        if not np.all(np.isfinite(Jv)) or float((Jv.T @ Jv).item()) <= 1e-24:
            raise SingularDesign("phase 4: every image point is at the photodiode centre; delta is not determined")
        delta = float(delta + (np.linalg.pinv(Jv) @ rv)[0])          # Eq. 4.61
        delta = float(np.clip(delta, -0.7, 0.7))
    return delta


class _Objective:
    """Position spreads of candidate intrinsics (phases 2-3)."""

    def __init__(self, data, options: ThesisOptions):
        self.opt = options
        if options.average_runs:
            pm, vm, pos, _, n = data.group_means()
            self.p, self.valid, self.truth = pm, vm, pos
        else:
            self.p, self.valid, self.truth = data.p, data.valid, data.position_m
        self.beacons = data.beacons_m
        usable = self.valid.sum(axis=1) >= 3
        if not usable.any():
            raise SingularDesign("phases 2-3 need a point where at least three beacons were detected: none")
        self.p, self.valid, self.truth = self.p[usable], self.valid[usable], self.truth[usable]
        self.evaluations = 0

    def errors(self, intr: Intrinsics) -> np.ndarray:
        self.evaluations += 1
        est = frame_positions(self.beacons, self.p, self.valid, intr, self.opt.pose_method, self.opt.model)
        e = est - self.truth
        return np.where(np.isfinite(e), e, _FAIL_M)

    def spread_xy(self, intr: Intrinsics) -> float:
        e = self.errors(intr)
        return float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))

    def spread_z(self, intr: Intrinsics) -> float:
        e = self.errors(intr)
        return float(np.sqrt(np.mean(e[:, 2] ** 2)))


def _check_level(data, notes: list) -> None:
    tilt = np.degrees(np.abs(data.rotation_rad[:, :2])).max()
    if tilt > 1.0:
        notes.append(f"the receiver is tilted up to {tilt:.1f} deg: Eq. 4.57 and the AoA assume a level receiver")


def calibrate_thesis(data, nominal: Intrinsics, options: ThesisOptions | None = None) -> CalibrationResult:
    """Algorithm 1 (module docstring) on calibration observations.

    Parameters
    ----------
    data : :class:`lps.calibration.data.CalibrationData`
    nominal : nominal intrinsics: ``h_ap_mm`` (the reference height) and ``side_mm`` are kept.
    options : :class:`ThesisOptions` (default: finer than the thesis; ``ThesisOptions.literal()``).

    The standard deviations reported are those of the joint estimator's Jacobian at this solution.
    """
    opt = options or ThesisOptions()
    if opt.rounds < 1:
        raise LpsError(f"ThesisOptions.rounds must be >= 1, got {opt.rounds}")
    notes: list[str] = []
    _check_level(data, notes)
    h1, hs = phase1_aperture_height(data, nominal, opt.model)
    if opt.h_ap_from_phase1:
        base = with_params(nominal, h_ap_mm=h1, lam=1.0, x_c_mm=0.0, y_c_mm=0.0, delta_rad=0.0)
        notes.append(f"h_ap_mm set to the Eq. 4.57 value {h1:.4f} (thesis phase 1)")
    else:
        lam0 = float(np.clip(nominal.h_ap_mm / h1, opt.lam_bounds[0], opt.lam_bounds[1]))
        base = with_params(nominal, lam=lam0, x_c_mm=0.0, y_c_mm=0.0, delta_rad=0.0)
        notes.append(f"phase 1 (Eq. 4.57): pin-hole height {h1:.4f} mm = h_ap/lambda, so lambda0 = "
                     f"{lam0:.4f} at the reference h_ap_mm = {nominal.h_ap_mm!r}")
    obj = _Objective(data, opt)
    cur = base
    evals = {"phase2": 0, "phase3": 0}
    v2 = v3 = math.nan
    for rnd in range(opt.rounds):
        if rnd == 0:
            b = opt.centre_bound_mm
            lo, hi, step = [-b, -b], [b, b], opt.centre_step_mm
            llo, lhi, lstep = opt.lam_bounds[0], opt.lam_bounds[1], opt.lam_step
        else:   # around the previous round, starting at the thesis' last step
            st = opt.centre_step_mm / 4
            lo = [cur.x_c_mm - 4 * st, cur.y_c_mm - 4 * st]
            hi = [cur.x_c_mm + 4 * st, cur.y_c_mm + 4 * st]
            step = st
            lstep = opt.lam_step / 2
            llo, lhi = max(cur.lam - 4 * lstep, 0.05), cur.lam + 4 * lstep
        # phase 2: optical centre
        c, v2, n2 = branch_and_bound(lambda x, cur=cur: obj.spread_xy(with_params(cur, x_c_mm=x[0], y_c_mm=x[1])),
                                     lo, hi, step, opt.centre_tol_mm)
        cur = with_params(cur, x_c_mm=c[0], y_c_mm=c[1])
        # phase 3: lambda
        lam, v3, n3 = branch_and_bound(lambda x, cur=cur: obj.spread_z(with_params(cur, lam=x[0])), [llo], [lhi], lstep,
                                       opt.lam_tol)
        cur = with_params(cur, lam=lam[0])
        # phase 4: delta
        cur = with_params(cur, delta_rad=phase4_delta(data, cur, opt.delta_iterations, opt.model))
        evals["phase2"] += n2
        evals["phase3"] += n3
    # uncertainties and identifiability from the joint model at this solution
    prob = ResidualModel(data, with_params(nominal, h_ap_mm=cur.h_ap_mm), DEFAULT_FREE, opt.model)
    theta = prob.x0(cur)
    prob.set_weights(cur)
    cov, s2, J = prob.covariance(theta)
    ident = identifiability(J, DEFAULT_FREE)
    if ident["null"]:
        raise SingularDesign(f"singular design: the data cannot determine {', '.join(ident['null'][0][0])}")
    std = {f: float(math.sqrt(cov[i, i])) for i, f in enumerate(DEFAULT_FREE)}
    raw = prob.raw_residuals(cur)
    rms = float(np.sqrt(np.mean(np.sum(raw ** 2, axis=1))))
    notes.append(f"image-point residual RMS {rms * 1e3:.2f} um over {prob.n} image points; spreads at the "
                 f"optimum: xy {v2 * 100:.2f} cm, z {v3 * 100:.2f} cm ({'run-averaged' if opt.average_runs else 'per-run'}"
                 " positions)")
    notes.append("std: from the joint estimator's Jacobian at this solution")
    details = {"h_ap_eq457_mm": h1, "h_ap_eq457_std_mm": float(np.std(hs)), "evaluations_phase2": evals["phase2"],
               "evaluations_phase3": evals["phase3"], "spread_xy_m": v2, "spread_z_m": v3, "rounds": opt.rounds,
               "centre_tol_mm": opt.centre_tol_mm, "lam_tol": opt.lam_tol, "pose_method": opt.pose_method}
    return CalibrationResult("thesis", cur, nominal, DEFAULT_FREE, std, rms, data.n_frames, prob.n,
                             notes + data.notes, [], ident["corr"], details)
