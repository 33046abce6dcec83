"""Image points from the quadrant ratios (thesis section 4.2): the front door.

``estimate_image_points(p, intr, model="auto")`` picks the linear estimator (Eq. 4.39) for an
aperture with ``l <= r / sqrt(2)`` and the non-linear table search (section 4.2.1) otherwise, and
says per beacon whether the answer is usable. An unusable row never carries NaN: its image point
is (0, 0), its covariance zero, ``valid`` is False and ``reasons`` says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lps.errors import ConfigError, LpsError
from lps.image_points.linear import linear_image_points, linear_spot_centres
from lps.image_points.nonlinear import nonlinear_image_points
from lps.qada.geometry import Intrinsics, lights_all_quadrants, spot_centre_from_image_point

__all__ = ["MODELS", "ImagePointEstimate", "estimate_image_points"]

MODELS = ("auto", "linear", "nonlinear")


@dataclass
class ImagePointEstimate:
    """Image points of N beacons.

    u_mm : (N, 2) image points (``u = -h_ap (X/Z, Y/Z)`` frame), zeros where not valid.
    cov_mm2 : (N, 2, 2) covariances propagated from the ratio covariance (zeros without one).
    valid : (N,) bool.
    reasons : N strings, empty where valid.
    spot_mm : (N, 2) estimated spot centres on the photodiode (zeros where not valid).
    model : the estimator used, "linear" or "nonlinear".
    iterations : (N,) Gauss-Newton iterations (0 for the linear model).
    """

    u_mm: np.ndarray
    cov_mm2: np.ndarray
    valid: np.ndarray
    reasons: list[str]
    spot_mm: np.ndarray
    model: str
    iterations: np.ndarray


def estimate_image_points(p, intr: Intrinsics, model: str = "auto", cov_p=None,
                          tables=None) -> ImagePointEstimate:
    """Image points (mm) from ratios ``p`` (N, 2), with validity per row.

    A row is invalid when its ratios are not finite, when ``|p_x| >= 1`` or ``|p_y| >= 1`` (no
    spot gives more than 1, and 1 means half of the photodiode is dark), when the non-linear solve did not converge, or when the estimated spot
    centre is not where all four quadrants are lit ("all quadrants must be illuminated",
    section 4.2).

    Parameters
    ----------
    p : (N, 2) ratios ``(p_x, p_y)`` (Eqs. 4.3-4.4).
    intr : intrinsics of the receiver.
    model : "auto" (linear when ``intr.is_linear``), "linear" or "nonlinear".
    cov_p : optional (N, 2, 2) ratio covariance.
    tables : optional ``RatioTables`` for the non-linear model (default: the cached ones).

    Examples
    --------
    >>> est = estimate_image_points([[0.2, -0.4], [1.5, 0.0]], Intrinsics())
    >>> est.u_mm.round(4).tolist(), est.valid.tolist()
    ([[-0.275, 0.55], [0.0, 0.0]], [True, False])
    """
    if model not in MODELS:
        raise ConfigError("image_points.model", f"must be one of {', '.join(MODELS)}, got {model!r}")
    p = np.asarray(p, dtype=float)
    if p.ndim == 1 and p.shape[0] == 2:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise LpsError(f"estimate_image_points: expected p of shape (N, 2), got {p.shape}")
    N = p.shape[0]
    if cov_p is not None:
        cov_p = np.asarray(cov_p, dtype=float)
        if cov_p.shape != (N, 2, 2):
            raise LpsError(f"estimate_image_points: cov_p must be ({N}, 2, 2), got {cov_p.shape}")
    used = ("linear" if intr.is_linear else "nonlinear") if model == "auto" else model

    reasons = [""] * N
    valid = np.ones(N, dtype=bool)

    def reject(mask, why):
        for i in np.flatnonzero(mask & valid):
            reasons[i] = why
        valid[mask] = False

    reject(~np.all(np.isfinite(p), axis=1), "ratio is not finite")
    if cov_p is not None:
        reject(~np.all(np.isfinite(cov_p), axis=(1, 2)), "ratio covariance is not finite")
    a = np.abs(np.where(np.isfinite(p), p, 0.0))
    reject(np.any(a > 1.0, axis=1), "|p_x| or |p_y| > 1: no spot gives that")
    # |p_x| = 1 means one half of the photodiode is dark (Eqs. 4.1-4.2)
    reject(np.any(a >= 1.0, axis=1), "|p_x| or |p_y| = 1: a half of the photodiode is dark")

    u = np.zeros((N, 2))
    cov_u = np.zeros((N, 2, 2))
    spot = np.zeros((N, 2))
    iterations = np.zeros(N, dtype=int)
    rows = np.flatnonzero(valid)
    if rows.size:
        cp = None if cov_p is None else cov_p[rows]
        if used == "linear":
            u_r, cov_r = linear_image_points(p[rows], intr, cp)
            s_r = linear_spot_centres(p[rows], intr)
        else:
            u_r, cov_r, conv, it = nonlinear_image_points(p[rows], intr, tables=tables, cov_p=cp)
            s_r = spot_centre_from_image_point(u_r, intr)
            iterations[rows] = it
            bad = np.zeros(N, dtype=bool)
            bad[rows[~conv]] = True
            reject(bad, "non-linear solve did not converge")
        u[rows], cov_u[rows], spot[rows] = u_r, cov_r, s_r
        dark = np.zeros(N, dtype=bool)
        dark[rows] = ~lights_all_quadrants(s_r, intr.side_mm, intr.delta_rad)
        reject(dark, "spot centre is outside the region where all four quadrants are lit")
    u[~valid] = 0.0
    cov_u[~valid] = 0.0
    spot[~valid] = 0.0
    return ImagePointEstimate(u_mm=u, cov_mm2=cov_u, valid=valid, reasons=reasons, spot_mm=spot, model=used,
                              iterations=iterations)
