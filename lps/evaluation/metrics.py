"""Error statistics of a Monte Carlo run, in the thesis' terms (Tables 3.2-3.5, the CDFs of §3.3/§4.3).

Per point and rotation, for each of ``x``, ``y``, ``z``, the horizontal ``e2d`` and the Euclidean
``e3d`` (centimetres), with ``d = estimate - truth``:

* ``abs_mean_error_cm`` = |mean(d)| — the tables' "average absolute error" (a bias);
* ``abs_median_error_cm`` = |median(d)|;
* ``std_cm`` = standard deviation of d (``ddof = 1``);
* ``mean_abs_cm`` = mean(|d|);
* ``p90_abs_cm`` = 90th percentile of |d| (where the CDFs are read).

``nees``: the consistency of the fixes' own covariances (:func:`nees`, REFERENCES.md section 7): the median
position NEES ``e^T P^-1 e`` (3 x 3 position block of each fix's covariance; chi-square with 3 dof, median 2.37,
when the covariance is honest), the share inside the 95 % ellipsoid (NEES < 7.81), the share beyond 5 sigma
(NEES > 25) and the count of fixes without a covariance.

For e2d and e3d, d is the error norm itself. Angles ``alpha``, ``beta``, ``gamma`` (degrees, differences
wrapped to (-180, 180]) where the method estimates them (AoA: gamma only). Plus ``fix_rate`` (poses /
trials; "ambiguous" answers carry a pose and count) and ``n`` (poses).

``total``: per-point statistics averaged over the (point, rotation) rows, as the tables' "Total" rows do,
except ``p90_abs_cm`` / ``p90_abs_deg``, pooled over all estimates as the CDFs are. A row without any pose
has ``null`` statistics (never NaN) and is left out of the averages.

Examples
--------
>>> import numpy as np
>>> d = point_stats(np.array([[0.01, 0.0, 0.0, 0, 0, 0], [0.03, 0.0, 0.0, 0, 0, 0]]), np.zeros(6), ("gamma",), 2)
>>> d["x"]["abs_mean_error_cm"], d["x"]["std_cm"], d["fix_rate"], d["n"]
(2.0, 1.4142, 1.0, 2)
"""

from __future__ import annotations

import math

import numpy as np
import scipy.stats

__all__ = ["ANGLES", "COORDS", "NEES_5SIGMA", "NEES_INSIDE_95", "angles_estimated", "compute_metrics", "errors",
           "fix_position_covariance", "nees", "nees_stats", "point_stats", "total_stats"]

COORDS = ("x", "y", "z", "e2d", "e3d")
ANGLES = ("alpha", "beta", "gamma")
_NDIGITS = 4
# Consistency of a position fix (REFERENCES.md section 7; Bar-Shalom et al., Estimation with Applications to
# Tracking and Navigation, section 5.4): for a consistent estimator NEES is chi-square with 3 dof.
NEES_DOF = 3
NEES_INSIDE_95 = float(scipy.stats.chi2.ppf(0.95, NEES_DOF))   # 7.815: inside the 95 % ellipsoid
NEES_5SIGMA = 25.0                                              # beyond 5 sigma: (5 sigma)^2


def angles_estimated(method: str) -> tuple:
    """AoA estimates gamma only (a level receiver); the PnP methods the whole rotation."""
    return ("gamma",) if method == "aoa" else ANGLES


def _r(v: float) -> float:
    return round(float(v), _NDIGITS) if math.isfinite(v) else None


def errors(est: np.ndarray, truth) -> dict[str, np.ndarray]:
    """Signed errors (cm, deg) of estimates (n, 6) against truth (6,) or (n, 6); e2d/e3d are norms."""
    est = np.atleast_2d(np.asarray(est, dtype=float))
    t = np.broadcast_to(np.asarray(truth, dtype=float), est.shape)
    d = est - t
    out = {"x": d[:, 0] * 100, "y": d[:, 1] * 100, "z": d[:, 2] * 100,
           "e2d": np.hypot(d[:, 0], d[:, 1]) * 100, "e3d": np.linalg.norm(d[:, :3], axis=1) * 100}
    ang = np.degrees((d[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
    for i, a in enumerate(ANGLES):
        out[a] = ang[:, i]
    return out


def _stats(d: np.ndarray, unit: str) -> dict | None:
    if d.size == 0:
        return None
    a = np.abs(d)
    return {f"abs_mean_error_{unit}": _r(abs(d.mean())), f"abs_median_error_{unit}": _r(abs(np.median(d))),
            f"std_{unit}": _r(d.std(ddof=1) if d.size > 1 else 0.0), f"mean_abs_{unit}": _r(a.mean()),
            f"p90_abs_{unit}": _r(np.percentile(a, 90))}


def point_stats(est: np.ndarray, truth, angles=ANGLES, trials: int | None = None) -> dict:
    """Statistics (module docstring) of one point's poses ``est`` (n, 6) (rows with NaN are no pose)."""
    est = np.atleast_2d(np.asarray(est, dtype=float))
    ok = np.all(np.isfinite(est), axis=1)
    trials = est.shape[0] if trials is None else int(trials)
    e = errors(est[ok], truth)
    out = {c: _stats(e[c], "cm") for c in COORDS}
    for a in angles:
        out[a] = _stats(e[a], "deg")
    out["fix_rate"] = _r(ok.sum() / trials) if trials else 0.0
    out["n"] = int(ok.sum())
    return out


def total_stats(rows: list[dict], pooled: dict[str, np.ndarray], angles=ANGLES) -> dict:
    """Average of the per-point ``rows`` (p90 pooled from ``pooled`` absolute errors)."""
    out = {}
    for key, unit in [(c, "cm") for c in COORDS] + [(a, "deg") for a in angles]:
        have = [r[key] for r in rows if r.get(key)]
        if not have:
            out[key] = None
            continue
        st = {k: _r(float(np.mean([h[k] for h in have]))) for k in have[0]}
        p = np.abs(pooled[key])
        st[f"p90_abs_{unit}"] = _r(np.percentile(p, 90)) if p.size else None
        out[key] = st
    n = sum(r["n"] for r in rows)
    trials = sum(r["_trials"] for r in rows)
    out["fix_rate"] = _r(n / trials) if trials else 0.0
    out["n"] = int(n)
    return out


def compute_metrics(result) -> dict:
    """``metrics.json`` of a :class:`lps.evaluation.runner.RunResult`:
    ``{"scenario", "seed", "results": {SERIES: {"total": STATS, "points": [...]}}}``.

    With the fixes' covariances (``RunResult.position_cov``) every point and the total also carry
    ``"nees": {"nees_median", "inside_95", "beyond_5sigma", "n_nees", "no_cov"}`` (:func:`nees_stats` of the
    position NEES of the fixes with a pose; the total pools every fix of the series)."""
    scn = result.scenario
    out = {"scenario": scn.name, "seed": int(result.seed), "results": {}}
    ok = result.has_pose
    pcov = getattr(result, "position_cov", None)
    for v, variant in enumerate(scn.variants):
        for m, method in enumerate(scn.methods):
            angles = angles_estimated(method)
            rows, pooled, pooled_nees = [], {k: [] for k in COORDS + ANGLES}, []
            for p, pt in enumerate(scn.points):
                for r, rot in enumerate(scn.rotations_deg):
                    est = np.where(ok[v, p, r, :, m, None], result.estimates[v, p, r, :, m], np.nan)
                    truth = result.truth[v, p, r, 0]
                    st = point_stats(est, truth, angles, result.trials)
                    good = np.all(np.isfinite(est), axis=1)
                    e = errors(est[good], truth)
                    for k in pooled:
                        pooled[k].append(e[k])
                    if pcov is not None:
                        q = nees(est[good, :3] - truth[:3], pcov[v, p, r, good, m])
                        st["nees"] = nees_stats(q)
                        pooled_nees.append(q)
                    row = {"label": pt.label, "truth": [float(x) for x in pt.position_m],
                           "rotation_deg": [float(a) for a in rot], **st, "_trials": result.trials}
                    rows.append(row)
            pooled = {k: np.concatenate(v_) if v_ else np.zeros(0) for k, v_ in pooled.items()}
            total = total_stats(rows, pooled, angles)
            if pcov is not None:   # pooled over every fix of the series, as the p90s are
                total["nees"] = nees_stats(np.concatenate(pooled_nees) if pooled_nees else np.zeros(0))
            for row in rows:
                row.pop("_trials")
            out["results"][scn.series(method, variant)] = {"total": total, "points": rows}
    return out


# --- consistency (NEES) -------------------------------------------------------------------------------
def nees(err_m, cov_m2) -> np.ndarray:
    """Normalised estimation error squared ``e^T P^-1 e`` of position errors (REFERENCES.md section 7).

    Parameters
    ----------
    err_m : (n, k) or (k,) array
        Estimate minus truth (metres).
    cov_m2 : (n, k, k) or (k, k) array
        The estimates' own covariances of the same k components (m^2), e.g. the 3 x 3 position block of a
        ``lps.v1.Fix`` covariance (:func:`fix_position_covariance`).

    Returns
    -------
    (n,) array
        NEES per estimate; NaN where the covariance is missing (non-finite) or not positive definite (a
        covariance that claims no uncertainty in some direction cannot be tested; counted apart by
        :func:`nees_stats`). For a consistent estimator the values are chi-square with k dof (k = 3: median
        2.37, 95 % below 7.81).

    Examples
    --------
    >>> import numpy as np
    >>> P = np.diag([1e-4, 4e-4, 9e-4])          # sigmas 1, 2, 3 cm
    >>> nees(np.array([[0.01, 0.02, 0.03], [0.02, 0.0, 0.0]]), P).round(6).tolist()
    [3.0, 4.0]
    >>> bool(np.isnan(nees(np.zeros(3), np.zeros((3, 3)))[0]))
    True
    """
    e = np.atleast_2d(np.asarray(err_m, dtype=float))
    n, k = e.shape
    P = np.asarray(cov_m2, dtype=float)
    P = np.broadcast_to(P, (n, k, k)) if P.ndim == 2 else P.reshape(n, k, k)
    out = np.full(n, np.nan)
    for i in range(n):
        if not (np.all(np.isfinite(P[i])) and np.all(np.isfinite(e[i]))):
            continue
        S = 0.5 * (P[i] + P[i].T)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            continue
        w = np.linalg.solve(L, e[i])
        out[i] = float(w @ w)
    return out


def fix_position_covariance(values) -> np.ndarray | None:
    """The 3 x 3 position block of a ``lps.v1.Fix`` covariance (36 values, 6 x 6 row-major over x, y, z,
    alpha, beta, gamma; or 9 values, 3 x 3), or None when the fix carries none."""
    v = np.asarray(list(values), dtype=float)
    if v.size == 36:
        return v.reshape(6, 6)[:3, :3].copy()
    if v.size == 9:
        return v.reshape(3, 3).copy()
    return None


def nees_stats(values, n_no_cov: int = 0) -> dict:
    """Consistency figures of a set of fixes: ``nees_median``, ``inside_95`` (share with NEES below the
    chi-square 95 % quantile, 7.81 for 3 dof), ``beyond_5sigma`` (share above 25), ``n_nees`` (fixes with a
    usable covariance), ``no_cov`` (fixes without one: ``n_no_cov`` plus the NaNs of ``values``).

    Examples
    --------
    >>> s = nees_stats([1.0, 2.0, 9.0, 30.0, float("nan")], n_no_cov=2)
    >>> s["nees_median"], s["inside_95"], s["beyond_5sigma"], s["n_nees"], s["no_cov"]
    (5.5, 0.5, 0.25, 4, 3)
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    good = v[np.isfinite(v)]
    out = {"n_nees": int(good.size), "no_cov": int(n_no_cov + (v.size - good.size))}
    if good.size:
        out.update(nees_median=_r(np.median(good)), inside_95=_r(np.mean(good < NEES_INSIDE_95)),
                   beyond_5sigma=_r(np.mean(good > NEES_5SIGMA)))
    else:
        out.update(nees_median=None, inside_95=None, beyond_5sigma=None)
    return out
