"""Centralized LPS: fixed receivers, LEDs on the target; the least-squares estimator (thesis §5.2, Eqs. 5.3-5.8).

Rays
----
Receiver ``j`` is fixed at ``c_j`` with rotation ``R_j`` (receiver → world, :mod:`lps.conventions`). An
image point ``u = -h_ap (X/Z, Y/Z)`` of LED ``i`` puts the LED on the ray ``b = c_j + λ d_ij``, ``λ > 0``, with
the world direction ``d_ij = R_j @ (-u_x, -u_y, h_ap)`` (:func:`ray_directions`). Everything below is written
in these rays, so receivers on a wall, tilted or rotated about their boresight are handled like level ones.

LSE (Eqs. 5.3-5.7, generalised)
-------------------------------
The thesis writes, for ceiling receivers aligned with the world axes, ``tan κ = tan θ`` (Eqs. 5.3-5.5), i.e. the
LED, the receiver and the image point are collinear in the horizontal plane (Eq. 5.6), which is linear in
``(x_t, y_t)`` and solved as ``(A^T A)^-1 A^T b`` (Eq. 5.7). In ray form Eq. 5.6 is
``(b - c_j) · (d_ij × n) = 0`` with ``n`` the vertical: the LED lies in the plane through the ray that contains
``n``. That holds for any reference axis ``n``; the two coordinates of ``b`` orthogonal to ``n`` (in the basis
``e1, e2`` of :func:`plane_basis`, the world X and Y for ``n = ±Z``) are then the unknowns::

    A_j = [(d_ij × n)·e1, (d_ij × n)·e2],   b_j = c_j · (d_ij × n)            (Eq. 5.7 rows)

For a ceiling receiver the row is ``[-y_r, x_r]``, ``y_j x_r - x_j y_r`` of the thesis up to one common sign per
row (the thesis' image axes are aligned with the world; here a downward-looking receiver has ``Y_r = -Y``, which
flips the sign of ``y_r``: the ray direction absorbs it). ``n`` defaults to the mean boresight of the receivers
(the ceiling's or a wall's normal).

Singularity. ``A^T A`` is singular when every plane (ray, ``n``) is the same plane: the LED is in line with
aligned receivers, whose image points then point the same way (the thesis' Fig. 5.5 discussion). Near it the
solution is very sensitive to noise. :func:`lse_led` propagates the image-point covariances to the solution
(linearised) and refuses a solution whose predicted standard deviation exceeds ``max_sigma_m`` (or whose
``A^T A`` is numerically singular): ``no_fix`` with the reason, never a wild fix.

Coordinate along n (Eq. 5.8)
----------------------------
For every receiver the in-plane distance ``ρ_j = |b⊥ - c_j⊥|`` and the ray give ``β_j = c_j·n + λ_j d_ij·n``
with ``λ_j = (b⊥ - c_j⊥)·d⊥ / |d⊥|²`` (the similar triangles of Fig. 4.15: ``z_j - h_ap ρ_j / |u|`` for a ceiling
receiver). The estimate is the ``ρ_j²``-weighted mean (Eq. 5.8: far receivers see the height best).

Examples
--------
>>> import numpy as np
>>> from lps.conventions import project, rotation_from_euler
>>> rxs = [FixedReceiver("a", (1.9, 2.0, 3.4), rotation_from_euler(np.pi, 0, 0)),
...        FixedReceiver("b", (2.1, 2.1, 3.4), rotation_from_euler(np.pi, 0, 0))]
>>> led = np.array([2.5, 1.2, 0.0])
>>> u = np.stack([project(led[None], r.position_m, r.R, r.intrinsics.h_ap_mm)[0] for r in rxs])
>>> est = lse_led(u, np.ones(2, bool), rxs)
>>> est.status, np.round(est.position_m, 9).tolist()
('ok', [2.5, 1.2, 0.0])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lps.conventions import rotation_from_euler
from lps.errors import ConfigError, LpsError
from lps.qada.geometry import Intrinsics

__all__ = [
    "DEFAULT_SIGMA_MM",
    "FixedReceiver",
    "LedEstimate",
    "Observations",
    "lse",
    "lse_led",
    "observations_from_image_points",
    "plane_basis",
    "ray_directions",
    "reference_axis",
    "triangulate_rays",
]

DEFAULT_SIGMA_MM = 1e-3     # image-point sigma assumed where a measurement carries no covariance


@dataclass(frozen=True)
class FixedReceiver:
    """A QADA receiver at a known, fixed pose (thesis §5.1): aperture centre ``position_m``, ``R`` receiver → world."""

    id: str
    position_m: np.ndarray
    R: np.ndarray
    intrinsics: Intrinsics = field(default_factory=Intrinsics)

    def __post_init__(self) -> None:
        p = np.asarray(self.position_m, dtype=float).reshape(-1)
        R = np.asarray(self.R, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ConfigError(f"receivers.{self.id}.position_m", f"need 3 finite numbers, got {self.position_m!r}")
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ConfigError(f"receivers.{self.id}.rotation", "R must be a proper rotation matrix")
        object.__setattr__(self, "position_m", p)
        object.__setattr__(self, "R", R)

    @property
    def boresight(self) -> np.ndarray:
        return self.R[:, 2]

    @classmethod
    def from_dict(cls, rid: str, d: dict, source: str | None = None) -> FixedReceiver:
        """From a ``[receivers.<rid>]`` table: ``position_m``, ``rotation_deg`` (α, β, γ; a ceiling receiver
        looking down is ``[180, 0, 0]``) or ``rotation_rad``, optional ``[intrinsics]``. Other keys (the
        simulator's) are ignored here."""
        where = f"receivers.{rid}"
        if not isinstance(d, dict) or "position_m" not in d:
            raise ConfigError(f"{where}.position_m", "a fixed receiver needs position_m", source)
        if "rotation_deg" in d and "rotation_rad" in d:
            raise ConfigError(f"{where}.rotation_deg", "give rotation_deg or rotation_rad, not both", source)
        rot = np.radians(np.asarray(d["rotation_deg"], dtype=float)) if "rotation_deg" in d else \
            np.asarray(d.get("rotation_rad", (0.0, 0.0, 0.0)), dtype=float)
        if rot.shape != (3,) or not np.all(np.isfinite(rot)):
            raise ConfigError(f"{where}.rotation_deg", f"need 3 finite angles, got {rot.tolist()}", source)
        intr = Intrinsics.from_dict(d["intrinsics"], source, where=f"{where}.intrinsics") if "intrinsics" in d \
            else Intrinsics()
        return cls(rid, np.asarray(d["position_m"], dtype=float), rotation_from_euler(*rot), intr)


@dataclass
class Observations:
    """Image points of I LEDs on J fixed receivers (one acquisition frame).

    u_mm : (J, I, 2) ideal pin-hole image points (0 where not valid).
    valid : (J, I) bool.
    cov_mm2 : (J, I, 2, 2) image-point covariances (zeros: unknown, ``DEFAULT_SIGMA_MM`` is assumed).
    p : (J, I, 2) the quadrant ratios (Eqs. 4.3-4.4), for the EKF; None when not available.
    led_ids : I LED (beacon) ids; receiver_ids : J receiver ids.
    """

    u_mm: np.ndarray
    valid: np.ndarray
    cov_mm2: np.ndarray
    led_ids: list
    receiver_ids: list
    p: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.u_mm = np.asarray(self.u_mm, dtype=float)
        self.valid = np.asarray(self.valid, dtype=bool) & np.all(np.isfinite(self.u_mm), axis=-1)
        J, I = self.valid.shape
        if self.u_mm.shape != (J, I, 2):
            raise LpsError(f"Observations: u_mm must be ({J}, {I}, 2), got {self.u_mm.shape}")
        self.cov_mm2 = np.zeros((J, I, 2, 2)) if self.cov_mm2 is None else np.asarray(self.cov_mm2, dtype=float)
        if self.cov_mm2.shape != (J, I, 2, 2):
            raise LpsError(f"Observations: cov_mm2 must be ({J}, {I}, 2, 2), got {self.cov_mm2.shape}")
        if len(self.led_ids) != I or len(self.receiver_ids) != J:
            raise LpsError("Observations: led_ids / receiver_ids do not match the arrays")
        self.u_mm = np.where(self.valid[..., None], self.u_mm, 0.0)

    def cov_or_default(self, sigma_mm: float = DEFAULT_SIGMA_MM) -> np.ndarray:
        """(J, I, 2, 2) covariances, ``sigma_mm² I`` where a measurement's covariance is not positive definite."""
        c = np.array(self.cov_mm2)
        det = c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] * c[..., 1, 0]
        bad = ~(np.isfinite(det) & (det > 0) & (c[..., 0, 0] > 0))
        c[bad] = np.eye(2) * sigma_mm**2
        return c

    def subset(self, led_index) -> Observations:
        """The observations of some LEDs only."""
        idx = np.atleast_1d(np.asarray(led_index, dtype=int))
        return Observations(self.u_mm[:, idx], self.valid[:, idx], self.cov_mm2[:, idx],
                            [self.led_ids[i] for i in idx], list(self.receiver_ids),
                            None if self.p is None else self.p[:, idx])


def observations_from_image_points(messages: dict, receiver_ids, led_ids) -> Observations:
    """Observations from one ``lps.v1.ImagePoints`` message per receiver (``{rx: msg}``; a missing receiver
    counts as seeing nothing)."""
    J, I = len(receiver_ids), len(led_ids)
    index = {b: i for i, b in enumerate(led_ids)}
    u = np.zeros((J, I, 2))
    p = np.zeros((J, I, 2))
    cov = np.zeros((J, I, 2, 2))
    valid = np.zeros((J, I), dtype=bool)
    for j, rid in enumerate(receiver_ids):
        msg = messages.get(rid)
        if msg is None:
            continue
        for ip in msg.points:
            i = index.get(ip.beacon_id)
            if i is None or not ip.valid:
                continue
            u[j, i] = (ip.x_mm, ip.y_mm)
            p[j, i] = (ip.p_x, ip.p_y)
            cov[j, i] = [[ip.cov_xx_mm2, ip.cov_xy_mm2], [ip.cov_xy_mm2, ip.cov_yy_mm2]]
            valid[j, i] = bool(np.all(np.isfinite(u[j, i])) and np.all(np.isfinite(p[j, i])))
    return Observations(u, valid, cov, list(led_ids), list(receiver_ids), p)


@dataclass
class LedEstimate:
    """One LED's position estimate: ``status`` "ok" or "no_fix" (then ``position_m`` is None and ``reason`` says
    why). ``covariance`` (3, 3) m² where propagated; ``receivers_used`` the count of rays."""

    status: str
    position_m: np.ndarray | None = None
    reason: str = ""
    covariance: np.ndarray | None = None
    receivers_used: int = 0
    conditioning: float = float("inf")    # cond(A^T A) of Eq. 5.7 with unit rows


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (``np.cross`` without its per-call overhead)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def ray_directions(u_mm, receivers) -> np.ndarray:
    """(J, ..., 3) unit world directions ``R_j (-u_x, -u_y, h_ap)`` of image points ``u_mm`` (J, ..., 2)."""
    u = np.asarray(u_mm, dtype=float)
    out = np.empty(u.shape[:-1] + (3,))
    for j, rx in enumerate(receivers):
        local = np.concatenate([-u[j], np.full(u[j].shape[:-1] + (1,), rx.intrinsics.h_ap_mm)], axis=-1)
        out[j] = local @ rx.R.T
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def reference_axis(receivers) -> np.ndarray:
    """The mean boresight of the receivers (unit; world Z when they cancel): the ``n`` of the module docstring."""
    s = np.sum([rx.boresight for rx in receivers], axis=0)
    nrm = float(np.linalg.norm(s))
    return s / nrm if nrm > 1e-6 * len(receivers) else np.array([0.0, 0.0, 1.0])


def plane_basis(n) -> tuple[np.ndarray, np.ndarray]:
    """An orthonormal basis (e1, e2) of the plane orthogonal to ``n``: the world X, Y for ``n = ±Z``."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    if abs(n[2]) > 0.999999:
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    e1 = np.cross([0.0, 0.0, 1.0], n)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def lse_led(u_mm, valid, receivers, cov_mm2=None, axis=None, max_sigma_m: float = 0.1,
            sigma_mm: float = DEFAULT_SIGMA_MM) -> LedEstimate:
    """One LED from its image points on J receivers: Eq. 5.7 (generalised rows) and Eq. 5.8.

    Parameters
    ----------
    u_mm : (J, 2) image points; valid : (J,) bool.
    receivers : J :class:`FixedReceiver`.
    cov_mm2 : (J, 2, 2) image-point covariances, optional (``sigma_mm`` where missing).
    axis : reference axis ``n`` (default :func:`reference_axis`).
    max_sigma_m : largest predicted in-plane standard deviation accepted (the singularity guard).
    """
    u = np.asarray(u_mm, dtype=float).reshape(-1, 2)
    valid = np.asarray(valid, dtype=bool).reshape(-1) & np.all(np.isfinite(u), axis=1)
    J = len(receivers)
    if u.shape[0] != J or valid.shape[0] != J:
        raise LpsError(f"lse_led: {J} receivers but {u.shape[0]} image points")
    if valid.sum() < 2:
        return LedEstimate("no_fix", reason=f"seen by {int(valid.sum())} receiver(s): triangulation needs two",
                           receivers_used=int(valid.sum()))
    n = reference_axis(receivers) if axis is None else np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    e1, e2 = plane_basis(n)
    E = np.stack([e1, e2])                                     # (2, 3)
    idx = np.flatnonzero(valid)
    Rs = np.stack([receivers[j].R for j in idx])               # (k, 3, 3), vectorised over the receivers
    h = np.array([receivers[j].intrinsics.h_ap_mm for j in idx], dtype=float)
    C = np.stack([np.asarray(receivers[j].position_m, dtype=float) for j in idx])
    uu = u[idx]
    local = np.column_stack([-uu, h])                           # (-u_x, -u_y, h_ap): ray_directions' frame
    d = np.einsum("kij,kj->ki", Rs, local)
    d /= np.linalg.norm(d, axis=1, keepdims=True)              # (k, 3) unit world directions
    w = _cross(d, n[None, :])                                   # d_j × n
    A = w @ E.T                                                 # (k, 2) rows of Eq. 5.7
    b = np.einsum("ki,ki->k", C, w)
    norms = np.linalg.norm(A, axis=1)
    use = norms > 1e-9                                           # a ray along n carries no in-plane information
    if use.sum() < 2:
        return LedEstimate("no_fix", reason="Eq. 5.7 singular: fewer than two rays off the reference axis",
                           receivers_used=int(valid.sum()))
    An = A[use] / norms[use, None]
    sv = np.linalg.svd(An, compute_uv=False)
    cond = float((sv[0] / sv[-1]) ** 2) if sv[-1] > 0 else float("inf")
    if not np.isfinite(cond) or cond > 1e12:
        return LedEstimate("no_fix", reason="Eq. 5.7 singular: the LED is in line with the receivers (their rays "
                                            "and the reference axis are coplanar)", receivers_used=int(valid.sum()),
                           conditioning=cond)
    AtA = A.T @ A
    M = np.linalg.inv(AtA)
    xy = M @ (A.T @ b)                                          # Eq. 5.7
    p_perp = xy @ E                                             # in-plane part of b (3,)
    # linearised covariance of xy from the image-point covariances (module docstring)
    cov = (np.asarray(cov_mm2, dtype=float).reshape(-1, 2, 2)[valid] if cov_mm2 is not None
           else np.zeros((idx.size, 2, 2)))
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
    good = np.all(np.isfinite(cov), axis=(1, 2)) & (cov[:, 0, 0] > 0) & (det > 0)
    cov = np.where(good[:, None, None], cov, np.eye(2) * sigma_mm**2)
    # r_k = (p - c_k)·(d_k × n) = d_k·(n × (p - c_k)); d_k ∝ R_k (-u, h), unnormalised as in A
    q = _cross(np.broadcast_to(n, C.shape), p_perp[None, :] - C)
    g = -np.einsum("ki,kij->kj", q, Rs[:, :, :2]) / np.linalg.norm(local, axis=1)[:, None]   # dr/du
    var = np.einsum("ki,kij,kj->k", g, cov, g)
    S = (A * var[:, None]).T @ A
    cov_xy = M @ S @ M
    sigma_max = float(np.sqrt(max(np.linalg.eigvalsh(cov_xy)[-1], 0.0)))
    if sigma_max > max_sigma_m:
        return LedEstimate("no_fix", reason=f"Eq. 5.7 near-singular: the LED is almost in line with the receivers "
                                            f"(predicted sigma {sigma_max:.3g} m > {max_sigma_m:g} m)",
                           receivers_used=int(valid.sum()), conditioning=cond)
    # Eq. 5.8: the coordinate along n, rho^2-weighted over the receivers
    c_perp = C - np.outer(C @ n, n)
    d_perp = d - np.outer(d @ n, n)
    rel = p_perp[None, :] - c_perp
    rho2 = np.einsum("ki,ki->k", rel, rel)
    dp2 = np.einsum("ki,ki->k", d_perp, d_perp)
    ok = dp2 > 1e-12
    lam = np.where(ok, np.einsum("ki,ki->k", rel, d_perp) / np.where(ok, dp2, 1.0), 0.0)
    beta_j = C @ n + lam * (d @ n)
    wts = np.where(ok, rho2, 0.0)
    if wts.sum() <= 0:
        return LedEstimate("no_fix", reason="Eq. 5.8: no receiver has the LED off its axis",
                           receivers_used=int(valid.sum()), conditioning=cond)
    beta = float(np.sum(wts * beta_j) / wts.sum())
    cov3 = np.zeros((3, 3))
    cov3 += E.T @ cov_xy @ E
    return LedEstimate("ok", p_perp + beta * n, covariance=cov3, receivers_used=int(valid.sum()), conditioning=cond)


def lse(obs: Observations, receivers, axis=None, max_sigma_m: float = 0.1) -> list[LedEstimate]:
    """:func:`lse_led` for every LED of ``obs`` (Eqs. 5.7-5.8 are independent per LED)."""
    return [lse_led(obs.u_mm[:, i], obs.valid[:, i], receivers, obs.cov_mm2[:, i], axis, max_sigma_m)
            for i in range(len(obs.led_ids))]


def triangulate_rays(u_mm, valid, receivers) -> np.ndarray | None:
    """Linear 3D triangulation: least squares over ``(b - c_j) × d_j = 0`` (all three components).

    Unlike Eq. 5.7 it needs only two non-parallel rays (no reference axis), so it is the starting point of the
    NLSE and the EKF. Returns None with fewer than two rays or parallel rays.
    """
    u = np.asarray(u_mm, dtype=float).reshape(-1, 2)
    valid = np.asarray(valid, dtype=bool).reshape(-1) & np.all(np.isfinite(u), axis=1)
    if valid.sum() < 2:
        return None
    rx = [r for r, v in zip(receivers, valid) if v]
    d = ray_directions(u[valid][:, None, :], rx)[:, 0]
    # sum_j (I - d d^T) b = sum_j (I - d d^T) c_j  (closest point to all rays)
    M = np.zeros((3, 3))
    v = np.zeros(3)
    for dj, r in zip(d, rx):
        P = np.eye(3) - np.outer(dj, dj)
        M += P
        v += P @ r.position_m
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        return None
    return np.linalg.solve(M, v)
