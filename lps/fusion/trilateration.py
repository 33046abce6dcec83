"""Spherical trilateration by damped Gauss-Newton (thesis §6.3.1).

The ULPS solves ``||p - b_i|| = r_i`` for the receiver position p from the ranges r_i (ToF times the
speed of sound) to beacons b_i "using the Gauss-Newton algorithm"; with beacons on the ceiling plane
three ranges suffice, and with more the system is solved over-determined. Here:

* Residuals ``f_i(p) = (||p - b_i|| - r_i) / sigma_i`` (weighted when per-range sigmas are given),
  Jacobian rows ``(p - b_i)^T / (||p - b_i|| sigma_i)``.
* Gauss-Newton step ``dp = -(J^T J)^-1 J^T f`` with a step-halving safeguard: a step that does not
  lower the cost is halved (up to 30 times), so the iteration cannot diverge.
* Start: the linear solution of the range-difference equations ``2 (b_i - b_0)^T p = ...`` for the
  directions it determines, then z on the side of the beacon plane given by ``side`` (a ceiling
  plane gives two mirror solutions; the receiver is below it).
* ``known_z``: the height is fixed (a robot on the floor) and only (x, y) is solved (2-D).
* Covariance ``sigma^2 (J^T J)^-1`` at the solution: sigma from ``sigma_m`` if given, else estimated from
  the residual sum of squares over the redundant ranges, ``sigma^2 = RSS / (n - dims)``, floored at the
  range noise model's ``sigma_floor_m`` (the system's own range error budget: quantisation, sync jitter,
  beacon survey -- :meth:`lps.fusion.ultrasonic.UltrasonicSystem.range_sigma_m`; a one- or two-dof
  estimate is often far below the true variance), and ``sigma_floor_m`` alone without redundancy
  (default ``lps.constants.US_RANGE_SIGMA_M``).
* No fix (``position_m is None``) with a reason for fewer than 3 ranges or a degenerate geometry
  (``cond(J) > max_condition``: collinear beacons, or a receiver in the beacons' plane in 3-D).

Examples
--------
>>> import numpy as np
>>> b = np.array([[0.1, 0.1, 3.35], [3.9, 0.1, 3.35], [3.9, 3.9, 3.35], [0.1, 3.9, 3.35]])
>>> p = np.array([1.0, 2.5, 0.15])
>>> fix = trilaterate(b, np.linalg.norm(b - p, axis=1))
>>> fix.status, bool(np.allclose(fix.position_m, p, atol=1e-9))
('ok', True)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lps import constants as K
from lps.errors import ConfigError

__all__ = ["Trilateration", "range_residuals_m", "trilaterate"]


class Trilateration(NamedTuple):
    """Result of :func:`trilaterate`.

    ``status`` is ``"ok"`` or ``"no_fix"``; with ``"no_fix"`` ``position_m`` and ``covariance`` are
    None and ``reason`` says why. ``position_m`` is always (3,) (z = known_z in the 2-D case);
    ``covariance`` is 3x3 (2-D: the z row and column are 0).
    """

    position_m: np.ndarray | None
    covariance: np.ndarray | None
    status: str
    reason: str


def range_residuals_m(beacons_m, ranges_m, position_m) -> np.ndarray:
    """``||p - b_i|| - r_i`` (metres) for each beacon."""
    b = np.asarray(beacons_m, dtype=float)
    return np.linalg.norm(np.asarray(position_m, dtype=float) - b, axis=1) - np.asarray(ranges_m, dtype=float)


def _initial_guess(b, r, known_z, side) -> np.ndarray:
    centroid = b.mean(axis=0)
    # Range differences: 2 (b_i - b_0).p = |b_i|^2 - |b_0|^2 - r_i^2 + r_0^2 (linear in p).
    A = 2.0 * (b[1:] - b[0])
    y = np.sum(b[1:] ** 2, axis=1) - np.sum(b[0] ** 2) - r[1:] ** 2 + r[0] ** 2
    if known_z is not None:
        y = y - A[:, 2] * known_z
        A = A[:, :2]
    sol, *_ = np.linalg.lstsq(A, y, rcond=1e-9)  # minimum-norm: fine for the start only
    p = centroid.copy()
    if known_z is not None:
        p[:2] = sol
        p[2] = known_z
        return p
    # The plane of coplanar beacons leaves z undetermined: take it from the ranges.
    p[:2] = sol[:2]
    sv = np.linalg.svd(A, compute_uv=False)
    if sv.size >= 3 and sv[2] > 1e-6 * sv[0]:
        p[2] = sol[2]
        return p
    dz2 = r**2 - np.sum((p[:2] - b[:, :2]) ** 2, axis=1)
    dz = np.sqrt(np.clip(dz2, 0.0, None)).mean()
    p[2] = centroid[2] - dz if side == "below" else centroid[2] + dz
    if dz == 0.0:  # start off the plane, where the Jacobian has rank 3
        p[2] += -1.0 if side == "below" else 1.0
    return p


def trilaterate(beacons_m, ranges_m, x0=None, known_z=None, sigma_m=None, *, side: str = "below",
                max_iterations: int = 50, tol_m: float = 1e-12, max_condition: float = 1e8,
                sigma_floor_m: float | None = None) -> Trilateration:
    """Receiver position from ranges to beacons by damped Gauss-Newton (§6.3.1).

    Parameters
    ----------
    beacons_m : (N, 3) array
        Beacon positions. Rows whose range is NaN are ignored (beacon not heard).
    ranges_m : (N,) array
        Measured ranges (NaN for missing).
    x0 : (3,) array, optional
        Start; default from the linearised range differences (see module docstring).
    known_z : float, optional
        Fixed receiver height: solve (x, y) only.
    sigma_m : float or (N,) array, optional
        Range standard deviations (weights and covariance scale).
    side : {"below", "above"}
        Which side of the beacon plane to start on when the beacons are coplanar.
    sigma_floor_m : float, optional
        The range noise model's standard deviation: the floor of the residual-based sigma and the sigma
        without redundancy (default ``lps.constants.US_RANGE_SIGMA_M``).

    Returns
    -------
    Trilateration
        ``(position_m, covariance, status, reason)``.

    Raises
    ------
    ConfigError
        Shapes that do not match, negative ranges or sigmas.
    """
    b_all = np.asarray(beacons_m, dtype=float)
    r_all = np.asarray(ranges_m, dtype=float).reshape(-1)
    if b_all.ndim != 2 or b_all.shape[1] != 3 or not np.all(np.isfinite(b_all)):
        raise ConfigError("beacons_m", f"expected a finite (N, 3) array, got shape {b_all.shape}")
    if r_all.shape != (b_all.shape[0],):
        raise ConfigError("ranges_m", f"expected ({b_all.shape[0]},) ranges, got shape {r_all.shape}")
    if np.any(r_all[np.isfinite(r_all)] < 0):
        raise ConfigError("ranges_m", "ranges must be >= 0")
    floor_m = K.US_RANGE_SIGMA_M if sigma_floor_m is None else float(sigma_floor_m)
    if not (np.isfinite(floor_m) and floor_m > 0):
        raise ConfigError("sigma_floor_m", f"must be positive and finite, got {sigma_floor_m!r}")
    if side not in ("below", "above"):
        raise ConfigError("side", f"must be 'below' or 'above', got {side!r}")
    if sigma_m is None:
        s_all = np.ones_like(r_all)
    else:
        s_all = np.broadcast_to(np.asarray(sigma_m, dtype=float), r_all.shape).copy()
        if np.any(~np.isfinite(s_all)) or np.any(s_all <= 0):
            raise ConfigError("sigma_m", f"must be positive and finite, got {sigma_m!r}")
    used = np.isfinite(r_all)
    b, r, s = b_all[used], r_all[used], s_all[used]
    n = b.shape[0]
    if n < 3:
        return Trilateration(None, None, "no_fix", f"{n} range(s) heard; trilateration needs at least 3")
    dims = 2 if known_z is not None else 3
    if known_z is not None and not np.isfinite(known_z):
        raise ConfigError("known_z", f"must be finite, got {known_z!r}")

    p = _initial_guess(b, r, known_z, side) if x0 is None else np.asarray(x0, dtype=float).reshape(3).copy()
    if known_z is not None:
        p[2] = float(known_z)

    def residual(q):
        return (np.linalg.norm(q - b, axis=1) - r) / s

    def jacobian(q):
        d = np.linalg.norm(q - b, axis=1)
        d = np.where(d > 0, d, 1e-12)
        return ((q - b) / (d * s)[:, None])[:, :dims]

    f = residual(p)
    cost = float(f @ f)
    for _ in range(max_iterations):
        J = jacobian(p)
        step, *_ = np.linalg.lstsq(J, -f, rcond=None)
        alpha, improved = 1.0, False
        for _ in range(30):  # damping safeguard: halve until the cost does not increase
            q = p.copy()
            q[:dims] += alpha * step
            fq = residual(q)
            cq = float(fq @ fq)
            if cq <= cost:
                improved = True
                break
            alpha *= 0.5
        if not improved:
            break
        moved = alpha * float(np.linalg.norm(step))
        p, f, cost = q, fq, cq
        if moved < tol_m:
            break

    J = jacobian(p)
    sv = np.linalg.svd(J, compute_uv=False)
    if sv[-1] <= 0 or sv[0] / sv[-1] > max_condition:
        what = "(x, y)" if dims == 2 else "(x, y, z)"
        return Trilateration(None, None, "no_fix",
                             f"degenerate geometry: the {n} beacons do not determine {what} "
                             f"(Jacobian condition {sv[0] / max(sv[-1], 1e-300):.3g})")
    redundancy = n - dims
    if sigma_m is not None:
        scale, how = 1.0, "from sigma_m"
    elif redundancy > 0:
        # floored at the range noise model so a lucky near-zero residual does not claim a perfect fix
        est = cost / redundancy
        scale = max(est, floor_m**2)
        how = (f"from the residuals ({redundancy} redundant range(s), sigma {np.sqrt(est):.3g} m)"
               if est >= floor_m**2 else f"range noise model sigma {floor_m:.3g} m (residual sigma "
                                         f"{np.sqrt(est):.3g} m below it, {redundancy} redundant range(s))")
    else:
        scale, how = floor_m**2, f"range noise model sigma {floor_m:.3g} m (no redundancy)"
    cov_d = scale * np.linalg.inv(J.T @ J)
    cov = np.zeros((3, 3))
    cov[:dims, :dims] = cov_d
    rms = float(np.sqrt(np.mean(range_residuals_m(b, r, p) ** 2)))
    mode = "2-D, known z" if dims == 2 else "3-D"
    return Trilateration(p, cov, "ok", f"{n} ranges, {mode}, residual RMS {rms:.3g} m, covariance {how}")
