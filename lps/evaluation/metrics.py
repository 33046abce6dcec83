"""Error statistics of a Monte Carlo run, in the thesis' terms (Tables 3.2-3.5, the CDFs of §3.3/§4.3).

Per point and rotation, for each of ``x``, ``y``, ``z``, the horizontal ``e2d`` and the Euclidean
``e3d`` (centimetres), with ``d = estimate - truth``:

* ``abs_mean_error_cm`` = |mean(d)| — the tables' "average absolute error" (a bias);
* ``abs_median_error_cm`` = |median(d)|;
* ``std_cm`` = standard deviation of d (``ddof = 1``);
* ``mean_abs_cm`` = mean(|d|);
* ``p90_abs_cm`` = 90th percentile of |d| (where the CDFs are read).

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
(2.0, 1.414, 1.0, 2)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ANGLES", "COORDS", "angles_estimated", "compute_metrics", "errors", "point_stats", "total_stats"]

COORDS = ("x", "y", "z", "e2d", "e3d")
ANGLES = ("alpha", "beta", "gamma")
_NDIGITS = 4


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
    ``{"scenario", "seed", "results": {SERIES: {"total": STATS, "points": [...]}}}``."""
    scn = result.scenario
    out = {"scenario": scn.name, "seed": int(result.seed), "results": {}}
    ok = result.has_pose
    for v, variant in enumerate(scn.variants):
        for m, method in enumerate(scn.methods):
            angles = angles_estimated(method)
            rows, pooled = [], {k: [] for k in COORDS + ANGLES}
            for p, pt in enumerate(scn.points):
                for r, rot in enumerate(scn.rotations_deg):
                    est = np.where(ok[v, p, r, :, m, None], result.estimates[v, p, r, :, m], np.nan)
                    truth = result.truth[v, p, r, 0]
                    st = point_stats(est, truth, angles, result.trials)
                    good = np.all(np.isfinite(est), axis=1)
                    e = errors(est[good], truth)
                    for k in pooled:
                        pooled[k].append(e[k])
                    row = {"label": pt.label, "truth": [float(x) for x in pt.position_m],
                           "rotation_deg": [float(a) for a in rot], **st, "_trials": result.trials}
                    rows.append(row)
            pooled = {k: np.concatenate(v_) if v_ else np.zeros(0) for k, v_ in pooled.items()}
            total = total_stats(rows, pooled, angles)
            for row in rows:
                row.pop("_trials")
            out["results"][scn.series(method, variant)] = {"total": total, "points": rows}
    return out
