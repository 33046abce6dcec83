"""Shared pieces of the two calibration methods: the observation model and positioning with candidates.

Observation model (thesis Eqs. 4.39, 4.58)
------------------------------------------
For frame f and beacon i the *ideal* image point follows from the ground-truth pose,
``û = project(b_i, t_f, R_f, h_ap)`` (:func:`lps.conventions.project`), and the *measured* one from
the ratios with candidate intrinsics, ``u(p; θ)`` = :func:`lps.image_points.linear.linear_image_points`
(``u = -(l/2)·cos δ·λ·[[1, δ], [-δ, 1]]·p + c``; the thesis' Eq. 4.59 without the exact ``cos δ`` of
a rotated spot, see :mod:`lps.qada.geometry`) or the non-linear estimator of §4.2.1 for a large
aperture. The residual of Eq. 4.58 is ``r = û − u(p; θ)``.

What the data can determine
---------------------------
Positions depend on the image points only through ``u / h_ap`` (every pose solver scales them by
``1 / h_ap``), and ``u`` is ``λ`` times a function of ``p`` plus ``c``. Hence:

* ``(h_ap, λ, c) → (k·h_ap, k·λ, k·c)`` changes nothing: **λ and h_ap are not separately
  identifiable**. We keep ``h_ap`` at its reference (nominal) value and estimate ``λ`` (the thesis'
  own definition: ``λ`` relates the expected focal length ``h_ap`` to the actual one, §4.2.2).
* In the linear model ``l`` and ``λ`` only appear as the product ``l·λ``: **l is not identifiable**
  with λ free (it is, weakly, with the non-linear model of a large aperture).

The joint estimator measures residuals in direction space rescaled to millimetres at the reference
height, ``r·h_ref / h_ap``, so that the first degeneracy is exact and its identifiability check sees it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from lps.conventions import world_to_receiver
from lps.errors import LpsError
from lps.image_points.linear import linear_image_points
from lps.qada.geometry import Intrinsics

__all__ = [
    "DEFAULT_FREE",
    "PARAMS",
    "frame_positions",
    "ideal_directions",
    "image_model",
    "measured_image_points",
    "positioning_errors",
    "with_params",
]

#: Intrinsic parameters a calibration may estimate (``lps.qada.geometry.Intrinsics`` fields).
PARAMS = ("x_c_mm", "y_c_mm", "lam", "delta_rad", "side_mm", "h_ap_mm")
#: Estimated by default: the identifiable set (module docstring).
DEFAULT_FREE = ("x_c_mm", "y_c_mm", "lam", "delta_rad")


def with_params(intr: Intrinsics, **values) -> Intrinsics:
    """A copy of ``intr`` with some fields replaced (validated by ``Intrinsics``)."""
    return replace(intr, **{k: float(v) for k, v in values.items()})


def image_model(intr: Intrinsics, model: str = "auto") -> str:
    if model not in ("auto", "linear", "nonlinear"):
        raise LpsError(f"image-point model must be auto, linear or nonlinear, got {model!r}")
    return ("linear" if intr.is_linear else "nonlinear") if model == "auto" else model


def measured_image_points(p, intr: Intrinsics, model: str = "auto", cov_p=None):
    """Image points (N, 2) mm (and covariances) from ratios ``p`` (N, 2) with candidate intrinsics.

    Linear: Eq. 4.39 through :func:`lps.image_points.linear.linear_image_points`; non-linear: §4.2.1
    (rows that do not converge are NaN).
    """
    p = np.asarray(p, dtype=float)
    if image_model(intr, model) == "linear":
        return linear_image_points(p, intr, cov_p)
    from lps.image_points.nonlinear import nonlinear_image_points

    u, cov, conv, _ = nonlinear_image_points(p, intr, cov_p=cov_p)
    u = np.where(conv[:, None], u, np.nan)
    return u, cov


def ideal_directions(beacons_m, position_m, R) -> np.ndarray:
    """``-(X/Z, Y/Z)`` (F, K, 2) of every beacon in every ground-truth pose; ``û = h_ap ·`` this.

    Beacons behind the receiver (Z <= 0) are NaN.
    """
    b = np.asarray(beacons_m, dtype=float)
    out = np.full((len(position_m), len(b), 2), np.nan)
    for f, (t, Rf) in enumerate(zip(position_m, R)):
        q = world_to_receiver(b, t, Rf)
        ok = q[:, 2] > 0
        out[f, ok] = -q[ok, :2] / q[ok, 2:3]
    return out


def frame_positions(beacons_m, p, valid, intr: Intrinsics, method: str = "aoa", model: str = "auto",
                    cov_p=None) -> np.ndarray:
    """Receiver positions (F, 3) from ratios ``p`` (F, K, 2) with intrinsics ``intr``; NaN rows = no fix.

    ``method`` is an ``lps.pose`` method name (``aoa`` is the thesis' PositioningAlgorithm) or a
    variant such as ``ml-level`` (:func:`lps.pipeline.method_spec`).
    """
    from lps.pipeline import method_spec
    from lps.pose import solve

    solver, constraints = method_spec(method)
    F, K = p.shape[:2]
    flat_valid = np.asarray(valid, bool).reshape(-1)
    u = np.full((F * K, 2), np.nan)
    if flat_valid.any():
        cp = None if cov_p is None else np.nan_to_num(cov_p.reshape(-1, 2, 2)[flat_valid])
        u[flat_valid] = measured_image_points(p.reshape(-1, 2)[flat_valid], intr, model, cp)[0]
    u = u.reshape(F, K, 2)
    out = np.full((F, 3), np.nan)
    if method == "aoa":   # the same AoA without solve()'s per-call checks: the calibration calls it 10^4 times
        from lps.pose.aoa import solve_aoa

        b = np.asarray(beacons_m, float)
        ok = np.all(np.isfinite(u), axis=2)
        for f in range(F):
            if ok[f].sum() < 3:
                continue
            try:
                out[f] = solve_aoa(b[ok[f]], u[f, ok[f]], intr.h_ap_mm)[0]
            except LpsError:
                pass
        return out
    for f in range(F):
        sigma = 1e-2 if solver == "ml" else None
        res = solve(beacons_m, u[f], intr.h_ap_mm, method=solver, sigma_mm=sigma, constraints=constraints)
        if res.status in ("ok", "ambiguous") and res.position_m is not None:
            out[f] = res.position_m
    return out


def positioning_errors(est_m, truth_m) -> dict:
    """Error statistics (cm) of position estimates (F, 3) against the truth (F, 3).

    Returns mean absolute, median absolute and standard deviation of the x, y, z errors, the median
    and 90th percentile of the 3D error, and how many frames had no fix (left out of the statistics).
    """
    est_m = np.asarray(est_m, float)
    truth_m = np.asarray(truth_m, float)
    ok = np.all(np.isfinite(est_m), axis=1)
    e = (est_m[ok] - truth_m[ok]) * 100.0
    out = {"n": int(ok.sum()), "no_fix": int((~ok).sum())}
    if not ok.any():
        return out
    for i, ax in enumerate("xyz"):
        out[f"mean_abs_{ax}_cm"] = float(np.mean(np.abs(e[:, i])))
        out[f"median_abs_{ax}_cm"] = float(np.median(np.abs(e[:, i])))
        out[f"std_{ax}_cm"] = float(np.std(e[:, i]))
    d3 = np.linalg.norm(e, axis=1)
    out["p50_3d_cm"] = float(np.percentile(d3, 50))
    out["p90_3d_cm"] = float(np.percentile(d3, 90))
    out["p90_2d_cm"] = float(np.percentile(np.linalg.norm(e[:, :2], axis=1), 90))
    return out
