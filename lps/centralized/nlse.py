"""Non-linear least squares with the LED-to-LED distances (thesis §5.2, Eq. 5.9).

All LEDs of a target are estimated together. The residuals are

* the angle-of-arrival equations in ray form: for every LED ``i`` seen by receiver ``j`` the reprojection
  error ``(û_ij(b_i) - u_ij) / σ_ij`` (mm over mm), ``û = -h_ap (X/Z, Y/Z)`` with ``(X, Y, Z) = R_j^T (b_i - c_j)``;
  the thesis' Eq. 5.6 constrains the same rays (through their horizontal projection), this is its 3D,
  any-receiver-pose form;
* the geometry of the emitters, Eq. 5.9: ``(|b_i - b_k| - d_ik) / σ_d`` for every pair with a known distance.

Solved with Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``) as the thesis does; its stop
rule (mean residual change below 1e-4, at most 20 iterations) maps to ``max_nfev``/tolerances. The starting
point is the per-LED LSE (Eqs. 5.7-5.8) where it exists, else the 3D ray triangulation, else the centroid of the
others (or ``x0``).

Examples
--------
>>> import numpy as np
>>> from lps.conventions import project, rotation_from_euler
>>> from lps.centralized.lse import FixedReceiver, Observations
>>> R = rotation_from_euler(np.pi, 0, 0)
>>> rxs = [FixedReceiver("a", (1.9, 2.0, 3.4), R), FixedReceiver("b", (2.1, 2.0, 3.4), R)]
>>> leds = np.array([[1.0, 2.0, 0.0], [1.1, 2.0, 0.0]])   # both in line with the receivers: LSE is singular
>>> u = np.stack([project(leds, r.position_m, r.R, 2.6) for r in rxs])
>>> obs = Observations(u, np.ones((2, 2), bool), None, ["L1", "L2"], ["a", "b"])
>>> res = nlse(obs, rxs, distances_m={(0, 1): 0.1}, x0=leds + 0.05)
>>> res.status, bool(np.allclose(res.positions_m, leds, atol=1e-6))
('ok', True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from lps.centralized.lse import Observations, lse, triangulate_rays
from lps.errors import LpsError

__all__ = ["MultiLedResult", "initial_positions", "layout_distances", "nlse"]


@dataclass
class MultiLedResult:
    """Positions of every LED of a target. ``led_ok`` (I,) says which LEDs are determined (seen by a receiver or
    tied to the others by Eq. 5.9); ``positions_m`` (I, 3) holds zeros elsewhere. ``status`` "ok" when at least one
    LED is, else "no_fix" with ``reason``."""

    status: str
    positions_m: np.ndarray
    led_ok: np.ndarray
    reason: str = ""
    iterations: int = 0
    residual_rms: float = 0.0
    covariance: np.ndarray | None = None    # (3I, 3I) m², linearised


def layout_distances(layout_m) -> dict:
    """``{(i, k): |p_i - p_k|}`` for every pair of a body-frame LED layout (N, 3): the ``d_ik`` of Eq. 5.9."""
    p = np.asarray(layout_m, dtype=float).reshape(-1, 3)
    return {(i, k): float(np.linalg.norm(p[i] - p[k])) for i in range(len(p)) for k in range(i + 1, len(p))}


def initial_positions(obs: Observations, receivers, lse_results=None) -> tuple[np.ndarray, np.ndarray]:
    """(I, 3) starting positions and (I,) bool "has one": LSE, else ray triangulation."""
    I = len(obs.led_ids)
    x0 = np.zeros((I, 3))
    have = np.zeros(I, dtype=bool)
    res = lse_results if lse_results is not None else lse(obs, receivers)
    for i in range(I):
        if res[i].status == "ok":
            x0[i], have[i] = res[i].position_m, True
        else:
            t = triangulate_rays(obs.u_mm[:, i], obs.valid[:, i], receivers)
            if t is not None:
                x0[i], have[i] = t, True
    return x0, have


def _reprojection(b: np.ndarray, rx) -> tuple[np.ndarray, np.ndarray]:
    """Image points (K, 2) of points b (K, 3) and their Jacobians (K, 2, 3)."""
    q = (b - rx.position_m) @ rx.R                       # R^T (b - c)
    h = rx.intrinsics.h_ap_mm
    z = np.maximum(q[:, 2], 1e-6 * np.linalg.norm(q, axis=1) + 1e-12)
    u = -h * q[:, :2] / z[:, None]
    Jq = np.zeros((q.shape[0], 2, 3))
    Jq[:, 0, 0] = -h / z
    Jq[:, 1, 1] = -h / z
    Jq[:, :, 2] = h * q[:, :2] / z[:, None] ** 2
    return u, Jq @ rx.R.T


def nlse(obs: Observations, receivers, distances_m: dict | None = None, x0=None, sigma_d_m: float = 1e-3,
         max_iter: int = 20, tol: float = 1e-4) -> MultiLedResult:
    """Eq. 5.9 NLSE over all LEDs of ``obs`` (module docstring).

    Parameters
    ----------
    distances_m : ``{(i, k): d_ik}`` known LED-to-LED distances (:func:`layout_distances`), indices into
        ``obs.led_ids``.
    x0 : (I, 3) starting positions (default :func:`initial_positions`).
    sigma_d_m : standard deviation of the distance equations (how well the layout is known).
    max_iter, tol : the thesis' stop rule: at most ``max_iter`` iterations (Jacobian evaluations) and a relative
        cost change below ``tol``.
    """
    I = len(obs.led_ids)
    J = len(receivers)
    if obs.valid.shape != (J, I):
        raise LpsError(f"nlse: observations are {obs.valid.shape}, receivers {J}")
    dist = {k: float(v) for k, v in (distances_m or {}).items()}
    if x0 is None:
        x0, have = initial_positions(obs, receivers)
    else:
        x0 = np.asarray(x0, dtype=float).reshape(I, 3).copy()
        have = np.ones(I, dtype=bool)
    seen = obs.valid.any(axis=0)
    # LEDs tied by Eq. 5.9 to a seen LED are determined too (a chain of distances)
    tied = seen.copy()
    for _ in range(I):
        for (i, k) in dist:
            if tied[i] or tied[k]:
                tied[i] = tied[k] = tied[i] or tied[k]
    rays_per_led = obs.valid.sum(axis=0)
    if not np.any(rays_per_led >= 1) or obs.valid.sum() * 2 + len(dist) < 3 * int(tied.sum()):
        return MultiLedResult("no_fix", np.zeros((I, 3)), np.zeros(I, bool),
                              reason=f"too few measurements: {int(obs.valid.sum())} image points and {len(dist)} "
                                     f"distances for {int(tied.sum())} LEDs")
    if not have[tied].any():
        return MultiLedResult("no_fix", np.zeros((I, 3)), np.zeros(I, bool),
                              reason="no starting point: no LED is seen by two receivers")
    centre = x0[have].mean(axis=0)
    x0[~have] = centre
    idx = np.flatnonzero(tied)
    pos = {i: n for n, i in enumerate(idx)}
    cov = obs.cov_or_default()
    # whitening of the image points: L^-1 with C = L L^T
    W = np.zeros((J, I, 2, 2))
    for j in range(J):
        for i in range(I):
            if obs.valid[j, i]:
                W[j, i] = np.linalg.inv(np.linalg.cholesky(cov[j, i]))
    pairs = [(i, k, d) for (i, k), d in dist.items() if tied[i] and tied[k]]

    def unpack(x):
        b = x0.copy()
        b[idx] = x.reshape(-1, 3)
        return b

    def fun_jac(x):
        b = unpack(x)
        res, rows = [], []
        for j, rx in enumerate(receivers):
            vi = np.flatnonzero(obs.valid[j] & tied)
            if vi.size == 0:
                continue
            u, Ju = _reprojection(b[vi], rx)
            for n, i in enumerate(vi):
                res.append(W[j, i] @ (u[n] - obs.u_mm[j, i]))
                row = np.zeros((2, 3 * len(idx)))
                row[:, 3 * pos[i]:3 * pos[i] + 3] = W[j, i] @ Ju[n]
                rows.append(row)
        for i, k, d in pairs:
            diff = b[i] - b[k]
            nrm = max(float(np.linalg.norm(diff)), 1e-12)
            res.append(np.array([(nrm - d) / sigma_d_m]))
            row = np.zeros((1, 3 * len(idx)))
            row[0, 3 * pos[i]:3 * pos[i] + 3] = diff / nrm / sigma_d_m
            row[0, 3 * pos[k]:3 * pos[k] + 3] = -diff / nrm / sigma_d_m
            rows.append(row)
        return np.concatenate(res), np.concatenate(rows)

    cache: dict = {}

    def f(x):
        r, Jm = fun_jac(x)
        cache["J"] = (x.copy(), Jm)
        return r

    def jac(x):
        c = cache.get("J")
        if c is not None and np.array_equal(c[0], x):
            return c[1]
        return fun_jac(x)[1]

    x_init = x0[idx].ravel()
    n_res = f(x_init).size
    method = "lm" if n_res >= x_init.size else "trf"
    sol = least_squares(f, x_init, jac=jac, method=method, xtol=1e-10, ftol=tol * 1e-2,
                        max_nfev=max(2, max_iter) * (x_init.size + 1))
    b = unpack(sol.x)
    Jm = jac(sol.x)
    covx = None
    try:
        covx_t = np.linalg.inv(Jm.T @ Jm)
        covx = np.zeros((3 * I, 3 * I))
        full = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in idx])
        covx[np.ix_(full, full)] = covx_t
    except np.linalg.LinAlgError:
        covx = None
    if not np.all(np.isfinite(b)):
        return MultiLedResult("no_fix", np.zeros((I, 3)), np.zeros(I, bool), reason="NLSE diverged")
    ok = tied.copy()
    out = np.where(ok[:, None], b, 0.0)
    return MultiLedResult("ok", out, ok, iterations=int(sol.njev or sol.nfev),
                          residual_rms=float(np.sqrt(np.mean(sol.fun**2))), covariance=covx)
