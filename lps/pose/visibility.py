"""Visibility consistency of a candidate pose (issue 14): what the gated-out beacons still say.

The image-point gate (:mod:`lps.image_points`, ``lps.qada.geometry.in_field_of_view``) drops a detected
beacon whose ratio ``p_i`` may be saturated (``|p_i| + k σ_i >= 1`` on an axis, ``k = gate_k()``). Such a
beacon is not silent:

* a *saturated axis* says the spot is near or beyond that edge of the linear region: a candidate pose that
  predicts the ratio firmly inside, ``|p̂_i| < 1 − k σ_i − k₁ σ_tot`` (where the measured ratio would have
  passed the gate but for a ``k₁ σ`` draw), contradicts it;
* an *unsaturated axis* of a half-saturated beacon is a measurement: the spot still straddles that
  divider, so Eq. 4.23 / 4.39 holds on it (``p = M⁻¹ (u − c)``, ``M = linear_matrix``); a candidate whose
  predicted ratio differs by more than ``k₁ σ_tot`` contradicts it.

``σ_tot² = σ_p² + σ̂²``: the ratio's noise and the candidate's own uncertainty propagated to the predicted
ratio (the CRB of the used points at the candidate, :func:`lps.pose.crb.fisher_information`), so a
well-placed but uncertain candidate is not rejected. ``k₁ = sqrt(χ²₁(1 − alpha))`` with the gate's
``alpha`` (:data:`lps.image_points.GATE_ALPHA`): a correct pose is flagged with probability ~alpha per
axis. No tuned constant. Only for the linear model (its map from ratio to image point is affine); with a
non-linear fallback the gate's region is the lit one and no axis is tested (``from_arrays`` returns None).
A beacon that was not detected at all is not used here (that needs the channel's received power).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

__all__ = ["Visibility", "contradictions", "from_image_points"]


@dataclass(frozen=True)
class Visibility:
    """The gated-out detected beacons of one frame (indices into the full beacon list)."""

    index: np.ndarray        # (K,) int
    p: np.ndarray            # (K, 2) measured ratios
    sigma_p: np.ndarray      # (K, 2) their standard deviations (with the noise-estimate factor)
    saturated: np.ndarray    # (K, 2) bool: the axis may be saturated (|p| + k sigma >= 1)
    M_inv: np.ndarray        # (2, 2) inverse of du/dp (Eq. 4.39)
    centre_mm: np.ndarray    # (2,) optical centre c
    k_gate: float            # the gate's k (lps.image_points.gate_k)
    alpha: float             # the gate's alpha

    @property
    def k1(self) -> float:
        return float(np.sqrt(chi2.ppf(1.0 - self.alpha, 1)))


def from_arrays(index, p, sigma_p, intr, model: str = "linear", gate_alpha: float | None = None):
    """A :class:`Visibility` (or None when nothing is gated, or the model is not linear)."""
    from lps.image_points import GATE_ALPHA, gate_k, nonlinear_fallback
    from lps.image_points.linear import linear_matrix

    index = np.asarray(index, int)
    if index.size == 0 or nonlinear_fallback(intr, model):
        return None
    p = np.asarray(p, float).reshape(-1, 2)
    s = np.asarray(sigma_p, float).reshape(-1, 2)
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(s) & (s > 0), axis=1)
    if not np.any(ok):
        return None
    alpha = GATE_ALPHA if gate_alpha is None else float(gate_alpha)
    k = gate_k(alpha)
    p, s, index = p[ok], s[ok], index[ok]
    return Visibility(index=index, p=p, sigma_p=s, saturated=np.abs(p) + k * s >= 1.0,
                      M_inv=np.linalg.inv(linear_matrix(intr)), centre_mm=np.array([intr.x_c_mm, intr.y_c_mm]),
                      k_gate=k, alpha=alpha)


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
    return from_arrays(a[:, 0].astype(int), a[:, 1:3], a[:, 3:5], intr, msg.model or "linear", gate_alpha)


def contradictions(vis: Visibility | None, beacons_all_m, used, cand, h_ap_mm: float, sigma_used,
                   fixed=()) -> list[str]:
    """What the gated-out beacons contradict at the candidate pose ``cand`` (empty: consistent).

    ``used``: (N,) bool of the beacons solved with, ``sigma_used`` their (n, 2, 2) covariances (the CRB at
    the candidate gives its predicted-ratio uncertainty; ``fixed`` pose indices held, e.g. level).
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
    p_hat = (u - vis.centre_mm) @ vis.M_inv.T
    var = np.zeros_like(p_hat)
    if sigma_used is not None:
        bu = b_all[np.asarray(used, bool)]
        W = information_matrices(sigma_used, len(bu))
        Ju = image_jacobian(bu, t, R, h_ap_mm).reshape(len(bu), 2, 6)
        C = invert_free(np.einsum("nai,nab,nbj->ij", Ju, W, Ju), fixed)
        Jg = image_jacobian(bg, t, R, h_ap_mm).reshape(len(bg), 2, 6)
        Jp = np.einsum("ab,nbj->naj", vis.M_inv, Jg)
        var = np.einsum("nai,ij,naj->na", Jp, C, Jp)
        var = np.where(np.isfinite(var), np.maximum(var, 0.0), np.inf)
    s_tot = np.sqrt(vis.sigma_p ** 2 + var)
    k1, k = vis.k1, vis.k_gate
    out = []
    for i in np.flatnonzero(front):
        for a, axis in enumerate("xy"):
            if vis.saturated[i, a]:
                if abs(p_hat[i, a]) + k1 * s_tot[i, a] < 1.0 - k * vis.sigma_p[i, a]:
                    out.append(f"beacon {vis.index[i]} reads p_{axis} = {vis.p[i, a]:.3f} (saturated) but the pose "
                               f"predicts {p_hat[i, a]:.3f}, inside the gate")
            elif abs(p_hat[i, a] - vis.p[i, a]) > k1 * s_tot[i, a]:
                out.append(f"beacon {vis.index[i]} reads p_{axis} = {vis.p[i, a]:.3f} ± {vis.sigma_p[i, a]:.3f} "
                           f"(unsaturated) but the pose predicts {p_hat[i, a]:.3f}")
    return out
