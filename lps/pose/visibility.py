"""Visibility consistency of a candidate pose (issue 14): what the gated-out beacons still say.

The image-point gate (:mod:`lps.image_points`, ``lps.qada.geometry.in_field_of_view``) drops a detected
beacon whose ratio ``p_i`` may be saturated (``|p_i| + k σ_i >= 1`` on an axis, ``k = gate_k()``), or whose
spot leaves the region where the estimator inverts the ratios. Such a beacon is not silent: its measured
ratios ``(p_x, p_y)`` still have to be those of the spot the candidate pose predicts. The forward model is
the QADA geometry the gate and the simulator use (``lps.qada.geometry.ratios``, Eqs. 4.1-4.4, exact with
the disc's clipping and the saturation at ±1), so

* an *unsaturated axis* of a half-saturated beacon is a measurement (a pose 1.5 m off predicts |u_x| 1.5 mm
  where the ratio reads 0.95 mm: issue 14);
* a *saturated axis* must be predicted saturated too (a pose that puts the spot well inside contradicts it;
  one-sided: a prediction further out than the reading is the plateau's, not a contradiction);
* a beacon the pose puts off the photodiode (no light) contradicts its detection.

The test per axis is ``|p̂ − p| > k₁ σ_tot``, ``σ_tot² = σ_p² + σ̂²``: the ratio's noise and the candidate's
own uncertainty propagated to the predicted ratio (the CRB of the used points at the candidate,
:func:`lps.pose.crb.image_jacobian`, times ``dp/du`` by central differences), so a well-placed but uncertain
candidate is not rejected. ``k₁ = sqrt(χ²₁(1 − alpha))`` with the gate's ``alpha``
(:data:`lps.image_points.GATE_ALPHA`): a correct pose is flagged with probability ~alpha per axis. No tuned
constant. A beacon that was not detected at all is not used (that needs the channel's received power).

Inside the fit (:func:`ratio_rows`, :func:`lps.pose.ml.refine_with_ratios`): an unsaturated axis is also a
measurement of the ``ml`` likelihood, not only a check. Its row is the exact ratio model linearised in the
image point at the current pose (a pseudo image point with rank-1 information ``g gᵀ / σ_p²``,
``g = ∂p_a/∂u``), so the kernels of :mod:`lps.pose.fast` take it unchanged; relinearised until the pose
stops moving, the answer is a stationary point of the exact cost. The saturated axes stay a one-sided check
(:func:`contradictions`), as the plateau's reading is short of 1 by what the model does not have.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

__all__ = ["RatioRows", "Visibility", "contradictions", "from_image_points", "ratio_rows"]


@dataclass(frozen=True)
class Visibility:
    """The gated-out detected beacons of one frame (indices into the full beacon list)."""

    index: np.ndarray        # (K,) int
    p: np.ndarray            # (K, 2) measured ratios
    sigma_p: np.ndarray      # (K, 2) their standard deviations (with the noise-estimate factor)
    saturated: np.ndarray    # (K, 2) bool: the axis may be saturated (|p| + k sigma >= 1), for the reasons
    intr: object             # lps.qada.geometry.Intrinsics
    alpha: float             # the gate's alpha

    @property
    def k1(self) -> float:
        return float(np.sqrt(chi2.ppf(1.0 - self.alpha, 1)))


def from_arrays(index, p, sigma_p, intr, gate_alpha: float | None = None):
    """A :class:`Visibility` (None when no row has finite ratios and positive sigmas)."""
    from lps.image_points import GATE_ALPHA, gate_k

    index = np.asarray(index, int)
    if index.size == 0:
        return None
    p = np.asarray(p, float).reshape(-1, 2)
    s = np.asarray(sigma_p, float).reshape(-1, 2)
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(s) & (s > 0), axis=1)
    if not np.any(ok):
        return None
    alpha = GATE_ALPHA if gate_alpha is None else float(gate_alpha)
    p, s, index = p[ok], s[ok], index[ok]
    return Visibility(index=index, p=p, sigma_p=s, saturated=np.abs(p) + gate_k(alpha) * s >= 1.0, intr=intr,
                      alpha=alpha)


def from_image_points(msg, ids, intr, gate_alpha: float | None = None):
    """:func:`from_arrays` of an ``lps.v1.ImagePoints``: its rows gated ``outside_fov`` that carry the
    ratio sigmas (``sigma_p_x``, ``sigma_p_y``); ``ids`` the cell's beacon ids (the solver's order)."""
    from lps.msg import lps_v1_pb2 as pb

    where = {b: i for i, b in enumerate(ids)}
    rows = [(where[q.beacon_id], q.p_x, q.p_y, q.sigma_p_x, q.sigma_p_y) for q in msg.points
            if not q.valid and q.code == pb.IMAGE_POINT_OUTSIDE_FOV and q.beacon_id in where
            and q.sigma_p_x > 0 and q.sigma_p_y > 0]
    if not rows:
        return None
    a = np.array(rows, float)
    return from_arrays(a[:, 0].astype(int), a[:, 1:3], a[:, 3:5], intr, gate_alpha)


def _ratios(u, intr):
    """Predicted ratios (K, 2) of image points ``u`` and a (K,) bool: the spot lights the photodiode."""
    from lps.qada.geometry import _ratios_and_sum, spot_centre_from_image_point

    s = spot_centre_from_image_point(u, intr)
    p, S = _ratios_and_sum(s, intr.side_mm, intr.radius_mm, intr.delta_rad)
    lit = S > 0.0
    return np.where(lit[:, None], p, 0.0), lit


def contradictions(vis: Visibility | None, beacons_all_m, used, cand, h_ap_mm: float, sigma_used,
                   fixed=(), pose_cov=None) -> list[str]:
    """What the gated-out beacons contradict at the candidate pose ``cand`` (empty: consistent).

    ``used``: (N,) bool of the beacons solved with, ``sigma_used`` their (n, 2, 2) covariances (the CRB at
    the candidate gives its predicted-ratio uncertainty; ``fixed`` pose indices held, e.g. level).
    ``pose_cov``: the candidate's own (6, 6) covariance instead of the CRB (a closed form is not at the ML
    point: :func:`lps.pose.uncertainty.fix_covariance` adds its offset from it).
    """
    if vis is None:
        return []
    from lps.pose.crb import image_jacobian, information_matrices, invert_free

    b_all = np.asarray(beacons_all_m, float)
    t, R = np.asarray(cand.position_m, float), np.asarray(cand.R, float)
    bg = b_all[vis.index]
    q = (bg - t) @ R                                 # receiver frame (lps.conventions.world_to_receiver)
    front = q[:, 2] > 0
    if not np.any(front):
        return []
    u = -h_ap_mm * q[:, :2] / np.where(front, q[:, 2], 1.0)[:, None]
    eps = 1e-4     # mm: central differences of the ratio model (smooth inside, flat where saturated)
    steps = np.array([[0, 0], [eps, 0], [-eps, 0], [0, eps], [0, -eps]])
    pr, lr = _ratios((u[None] + steps[:, None]).reshape(-1, 2), vis.intr)   # one call: (5 K, 2)
    pr = pr.reshape(5, -1, 2)
    p_hat, lit = pr[0], lr.reshape(5, -1)[0]
    dp_du = np.stack([(pr[1] - pr[2]) / (2 * eps), (pr[3] - pr[4]) / (2 * eps)], axis=2)   # (K, 2 ratios, 2 axes)
    var = np.zeros_like(p_hat)
    if pose_cov is not None or sigma_used is not None:
        if pose_cov is not None:
            C = np.asarray(pose_cov, float)
        else:
            bu = b_all[np.asarray(used, bool)]
            W = information_matrices(sigma_used, len(bu))
            Ju = image_jacobian(bu, t, R, h_ap_mm).reshape(len(bu), 2, 6)
            C = invert_free(np.einsum("nai,nab,nbj->ij", Ju, W, Ju), fixed)
        Jp = np.einsum("nab,nbj->naj", dp_du, image_jacobian(bg, t, R, h_ap_mm).reshape(len(bg), 2, 6))
        var = np.einsum("nai,ij,naj->na", Jp, C, Jp)
        var = np.where(np.isfinite(var), np.maximum(var, 0.0), np.inf)
    s_tot = np.sqrt(vis.sigma_p ** 2 + var)
    k1 = vis.k1
    out = []
    for i in np.flatnonzero(front):
        if not lit[i]:
            out.append(f"beacon {vis.index[i]} is detected but the pose puts its spot off the photodiode")
            continue
        for a, axis in enumerate("xy"):
            off = abs(p_hat[i, a] - vis.p[i, a]) > k1 * s_tot[i, a]
            if off and vis.saturated[i, a]:
                # on the plateau the measured ratio falls short of 1 by what lights the dark half (ambient,
                # leakage), which the model does not have: only a spot predicted further inside contradicts
                off = abs(p_hat[i, a]) < abs(vis.p[i, a]) or p_hat[i, a] * vis.p[i, a] < 0
            if off:
                kind = "saturated" if vis.saturated[i, a] else "unsaturated"
                out.append(f"beacon {vis.index[i]} reads p_{axis} = {vis.p[i, a]:.3f} ± {vis.sigma_p[i, a]:.3f} "
                           f"({kind}) but the pose predicts {p_hat[i, a]:.3f}")
    return out


@dataclass(frozen=True)
class RatioRows:
    """The unsaturated axes of the gated-out beacons as extra rows of the ML fit (issue 14), linearised in
    the image point at a pose: row ``j`` is beacon ``index[j]`` with a pseudo image point ``u0`` (2,) and an
    information ``W`` (2, 2) of rank 1 (one axis) or 2, so that ``(u0 - u)ᵀ W (u0 - u)`` is
    ``Σ_a (p_a − p̂_a(u))² / σ_a²`` to first order about the predicted image point; ``cov`` is a covariance
    with that information on the measured directions and :data:`UNMEASURED_VAR_MM2` along an unmeasured one
    (for the solvers that take covariances)."""

    index: np.ndarray     # (k,) beacon indices (into the full list)
    u0: np.ndarray        # (k, 2) mm
    W: np.ndarray         # (k, 2, 2) 1/mm²
    cov: np.ndarray       # (k, 2, 2) mm²


# variance (mm²) given to the unmeasured (saturated) direction of a half-saturated beacon's row in ``cov``:
# the photodiode is a few mm across, so (10 mm)² carries no information there (1e-8 of a ratio's ~1 µm²)
UNMEASURED_VAR_MM2 = 100.0


def _predicted(vis: Visibility, beacons_all_m, t, R, h_ap_mm: float):
    """Predicted image points (K, 2), in-front mask (K,), ratios (K, 2), lit (K,) and dp/du (K, 2, 2) of
    the gated-out beacons at the pose (t, R): the exact ratio model (Eqs. 4.1-4.4) by central differences."""
    bg = np.asarray(beacons_all_m, float)[vis.index]
    q = (bg - np.asarray(t, float)) @ np.asarray(R, float)
    front = q[:, 2] > 0
    u = -h_ap_mm * q[:, :2] / np.where(front, q[:, 2], 1.0)[:, None]
    eps = 1e-4
    steps = np.array([[0, 0], [eps, 0], [-eps, 0], [0, eps], [0, -eps]])
    pr, lr = _ratios((u[None] + steps[:, None]).reshape(-1, 2), vis.intr)
    pr = pr.reshape(5, -1, 2)
    lit = np.all(lr.reshape(5, -1), axis=0)
    dp_du = np.stack([(pr[1] - pr[2]) / (2 * eps), (pr[3] - pr[4]) / (2 * eps)], axis=2)
    return u, front, pr[0], lit, dp_du


def ratio_rows(vis: Visibility | None, beacons_all_m, t, R, h_ap_mm: float) -> RatioRows | None:
    """:class:`RatioRows` of the unsaturated axes of ``vis`` linearised at the pose (t, R), or None.

    An axis is a measurement when its reading is not saturated (``vis.saturated`` false: ``|p| + kσ < 1``,
    the gate's own test) and the pose puts the spot in front, on the photodiode and on the sloped part of
    that axis (``|p̂_a| < 1`` with a slope: on the plateau the reading says nothing more than the check of
    :func:`contradictions`). The model is the exact QADA ratio model the simulator and the gate use
    (``lps.qada.geometry``, Eqs. 4.1-4.4, with the disc's clipping): ``p_a(u) ≈ p̂_a + g_aᵀ (u − û)``,
    ``g_a = ∂p_a/∂u`` at the predicted ``û``, so the row's cost ``(p_a − p_a(u))² / σ_a²`` is
    ``(m_a − g_aᵀ u)² / σ_a²`` with ``m_a = p_a − p̂_a + g_aᵀ û`` — the ML fit of thesis §4.3.2 with these
    readings added to its Mahalanobis sum; relinearised at the new pose (:func:`lps.pose.ml.refine_with_ratios`)
    its fixed point is a stationary point of the exact likelihood.
    """
    if vis is None:
        return None
    u, front, p_hat, lit, G = _predicted(vis, beacons_all_m, t, R, float(h_ap_mm))
    idx, U0, Ws, Cs = [], [], [], []
    for i in range(len(vis.index)):
        if not (front[i] and lit[i]):
            continue
        axes = [a for a in range(2) if not vis.saturated[i, a] and abs(p_hat[i, a]) < 1.0
                and np.linalg.norm(G[i, a]) > 1e-6]
        if not axes:
            continue
        Ga = G[i, axes]                                   # (k_a, 2)
        r = vis.p[i, axes] - p_hat[i, axes]               # (k_a,)
        Wi = Ga.T @ (Ga / vis.sigma_p[i, axes][:, None] ** 2)
        u0 = u[i] + np.linalg.pinv(Ga) @ r                # on the measured directions; û along the rest
        if len(axes) == 2:
            Ci = np.linalg.inv(Wi)
        else:
            n_ = Ga[0] / np.linalg.norm(Ga[0])
            m_ = np.array([-n_[1], n_[0]])
            Ci = (vis.sigma_p[i, axes[0]] ** 2 / (Ga[0] @ Ga[0])) * np.outer(n_, n_) + UNMEASURED_VAR_MM2 * np.outer(m_, m_)
        idx.append(vis.index[i]); U0.append(u0); Ws.append(Wi); Cs.append(0.5 * (Ci + Ci.T))
    if not idx:
        return None
    return RatioRows(index=np.array(idx, int), u0=np.array(U0), W=np.array(Ws), cov=np.array(Cs))
