"""Trust in the fixes of a recording: NEES and error of every method's ``lps.v1.Fix`` against the
``lps.v1.GroundTruth`` in the same MCAP (issue 14).

``python -m lps.evaluation.trust RUN.mcap... [--json OUT.json]`` reads each recording (the ``run.mcap`` of
``lps simulate``, a ``lps up --record`` recording, or the output of ``lps reprocess``), joins every Fix with
the receiver truth of the same frame (its ``FrameRef``: receiver id, frame sequence, acquisition time) and
prints per method (``METHOD@RECEIVER`` when the recording holds several receivers, as the variants of a
scenario): fixes, no-fixes, the median position NEES, the share inside the 95 % ellipsoid, the share beyond
5 sigma, fixes without a covariance and the 90th-percentile 3D error -- and whether the issue's goals hold:

* every fix with a position carries a covariance (issue 14 item 3);
* every method with a covariance: median NEES in [1.0, 4.5], >= 85 % inside the 95 % ellipsoid, <= 2 %
  beyond 5 sigma (:data:`GOALS`);
* at SNR 50 dB (the truth's ``snr_db``), the ``ml`` fixes' p90 3D error below 2 cm.

The NEES is :func:`lps.evaluation.metrics.nees` on the 3 x 3 position block of the Fix covariance. A fix
counts when its status is ``ok`` or ``ambiguous`` (it carries a position). ``availability`` is the share of
frames with a fix.

Too few fixes to judge: a goal tested on a handful of fixes is noise (one fix of NEES 5 "misses" the median
goal). :func:`min_fixes_to_judge` is the smallest n from which on a *consistent* method (NEES iid chi-square
with 3 dof) misses some goal with probability at most ``JUDGE_ALPHA`` = 5 % (binomial laws of the sample
median and of the shares; 20 fixes). A series with fewer fixes is reported "too few fixes to judge", not as a
miss -- unless a fix lies beyond 5 sigma, which a consistent method does with probability 1.5e-5 per fix, so
even one is evidence (and the poor availability is then shown by the ``availability`` column).

The exit status is 0 (the table is a measurement, not a test); ``--strict`` makes it 1 when a goal fails.

Examples
--------
>>> import numpy as np
>>> s = method_stats(np.array([[0.01, 0.0, 0.0]]), np.array([np.eye(3) * 1e-4]), 1, 1)
>>> s["nees_median"], s["fixes"], s["no_fix"]
(1.0, 1, 1)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from lps.evaluation.metrics import fix_position_covariance, nees, nees_stats

__all__ = ["GOALS", "JUDGE_ALPHA", "check_goals", "format_table", "method_stats", "min_fixes_to_judge",
           "miss_probability", "score_recording", "too_few_to_judge"]

# Issue 14, "Show": figures a consistent method reaches (chi-square 3 dof: median 2.37, 95 % inside).
GOALS = {"nees_median_min": 1.0, "nees_median_max": 4.5, "inside_95_min": 0.85, "beyond_5sigma_max": 0.02,
         "ml_p90_cm_at_50db": 2.0}
JUDGE_ALPHA = 0.05   # accepted chance that a consistent method misses a goal by the sample alone (module doc)


def miss_probability(n: int) -> float:
    """Upper bound (union) of the probability that ``n`` fixes of a consistent method (position NEES iid
    chi-square, 3 dof) miss a NEES goal of :data:`GOALS` by chance: sample median below 1.0 or above 4.5
    (at least ``n // 2 + 1`` fixes on one side, the median of :func:`numpy.median`), fewer than 85 % inside
    the 95 % ellipsoid, more than 2 % beyond 5 sigma (binomial laws).

    >>> round(miss_probability(1), 3), round(miss_probability(20), 3)
    (0.461, 0.018)
    """
    from scipy.stats import binom, chi2

    n = int(n)
    if n <= 0:
        return 1.0
    half = n // 2 + 1
    p_lo, p_hi = chi2.cdf(GOALS["nees_median_min"], 3), chi2.sf(GOALS["nees_median_max"], 3)
    med = binom.sf(half - 1, n, p_lo) + binom.sf(half - 1, n, p_hi)
    need = int(np.ceil(GOALS["inside_95_min"] * n - 1e-9))          # fixes inside needed
    inside = binom.cdf(need - 1, n, 0.95) if need > 0 else 0.0
    beyond = binom.sf(int(np.floor(GOALS["beyond_5sigma_max"] * n + 1e-9)), n, chi2.sf(25.0, 3))
    return float(min(med + inside + beyond, 1.0))


_MIN_FIXES: list = []


def min_fixes_to_judge(alpha: float = JUDGE_ALPHA, n_max: int = 400) -> int:
    """Smallest n such that for every n' >= n (checked up to ``n_max``, beyond which the laws only narrow)
    :func:`miss_probability` (n') <= ``alpha``: fewer fixes are too few to judge a method by.

    >>> min_fixes_to_judge()
    20
    """
    if alpha == JUDGE_ALPHA and _MIN_FIXES:
        return _MIN_FIXES[0]
    ok = np.array([miss_probability(n) <= alpha for n in range(1, n_max + 1)])
    bad = np.flatnonzero(~ok)
    n = int(bad[-1] + 2) if bad.size else 1
    if alpha == JUDGE_ALPHA:
        _MIN_FIXES.append(n)
    return n


def method_stats(err_m: np.ndarray, cov_m2: np.ndarray, n_no_fix: int, n_no_cov: int) -> dict:
    """Figures of one method: ``err_m`` (n, 3) position errors of its fixes, ``cov_m2`` (n, 3, 3) their
    covariances (NaN rows: none), ``n_no_fix`` frames without a position, ``n_no_cov`` fixes without a
    covariance not in ``cov_m2``."""
    err_m = np.asarray(err_m, dtype=float).reshape(-1, 3)
    e3d = np.linalg.norm(err_m, axis=1) * 100
    n_frames = int(err_m.shape[0]) + int(n_no_fix)
    out = {"fixes": int(err_m.shape[0]), "no_fix": int(n_no_fix),
           "availability": round(err_m.shape[0] / n_frames, 4) if n_frames else None,
           "e3d_median_cm": round(float(np.median(e3d)), 4) if e3d.size else None,
           "e3d_p90_cm": round(float(np.percentile(e3d, 90)), 4) if e3d.size else None}
    out.update(nees_stats(nees(err_m, cov_m2) if err_m.shape[0] else np.zeros(0), n_no_cov))
    return out


def score_recording(path: str | Path) -> dict:
    """Per series (``METHOD`` or ``METHOD@RECEIVER``): :func:`method_stats` plus ``snr_db`` of its truth."""
    from lps.msg import pb
    from lps.recording.reader import RecordReader

    truth, snr = {}, {}
    fixes = []
    for rec in RecordReader(path).records():
        if rec.type_name == "lps.v1.GroundTruth" and "/rx/" in rec.topic:
            m = rec.decode()
            key = (m.frame.receiver_id, int(m.frame.frame_seq), int(m.frame.acq_time_ns))
            truth[key] = np.array([m.position_m.x, m.position_m.y, m.position_m.z])
            snr[m.frame.receiver_id] = float(m.snr_db)
        elif rec.type_name == "lps.v1.Fix" and "/rx/" in rec.topic:
            fixes.append(rec.decode())
    receivers = sorted({f.frame.receiver_id for f in fixes})
    groups: dict = defaultdict(lambda: {"err": [], "cov": [], "ok": [], "no_fix": 0, "no_cov": 0, "unmatched": 0})
    for f in fixes:
        rid = f.frame.receiver_id
        g = groups[f.method if len(receivers) == 1 else f"{f.method}@{rid}"]
        g["rx"] = rid
        if f.status not in (pb.FIX_OK, pb.FIX_AMBIGUOUS) or not f.HasField("position_m"):
            g["no_fix"] += 1
            continue
        t = truth.get((rid, int(f.frame.frame_seq), int(f.frame.acq_time_ns)))
        if t is None:
            g["unmatched"] += 1
            continue
        g["err"].append(np.array([f.position_m.x, f.position_m.y, f.position_m.z]) - t)
        g["ok"].append(f.status == pb.FIX_OK)
        c = fix_position_covariance(f.covariance)
        g["cov"].append(np.full((3, 3), np.nan) if c is None else c)
    out = {}
    for name, g in sorted(groups.items()):
        s = method_stats(np.array(g["err"]).reshape(-1, 3), np.array(g["cov"]).reshape(-1, 3, 3), g["no_fix"], 0)
        s["unmatched"] = g["unmatched"]
        # ambiguous fixes (several poses fit: P3P roots, the planar twin) carry the best pose, the others in
        # Fix.alternatives and a covariance enclosing them all; their share and the error of the rest
        ok = np.array(g["ok"], dtype=bool)
        e_ok = np.linalg.norm(np.array(g["err"]).reshape(-1, 3)[ok], axis=1) * 100 if ok.any() else np.zeros(0)
        s["ambiguous"] = int((~ok).sum())
        s["e3d_p90_ok_cm"] = round(float(np.percentile(e_ok, 90)), 4) if e_ok.size else None
        s["snr_db"] = snr.get(g.get("rx"))
        out[name] = s
    return out


def too_few_to_judge(s: dict) -> bool:
    """True when the NEES goals of series ``s`` rest on fewer than :func:`min_fixes_to_judge` fixes."""
    return 0 < (s.get("n_nees") or 0) < min_fixes_to_judge()


def check_goals(name: str, s: dict) -> list[str]:
    """The goals (:data:`GOALS`) series ``name`` misses (empty: all met or nothing to judge; a series with
    too few fixes (:func:`too_few_to_judge`) misses only by a fix beyond 5 sigma, module docstring)."""
    miss = []
    if s.get("no_cov"):
        miss.append(f"{s['no_cov']} fix(es) without a covariance")
    if too_few_to_judge(s):
        if s["beyond_5sigma"]:
            miss.append(f"{round(s['beyond_5sigma'] * s['n_nees'])} of {s['n_nees']} fixes beyond 5 sigma")
    elif s.get("n_nees"):
        if not GOALS["nees_median_min"] <= s["nees_median"] <= GOALS["nees_median_max"]:
            miss.append(f"median NEES {s['nees_median']:.2f} outside [{GOALS['nees_median_min']}, "
                        f"{GOALS['nees_median_max']}]")
        if s["inside_95"] < GOALS["inside_95_min"]:
            miss.append(f"{100 * s['inside_95']:.1f} % inside 95 % < {100 * GOALS['inside_95_min']:.0f} %")
        if s["beyond_5sigma"] > GOALS["beyond_5sigma_max"]:
            miss.append(f"{100 * s['beyond_5sigma']:.1f} % beyond 5 sigma > {100 * GOALS['beyond_5sigma_max']:.0f} %")
    method = name.split("@", 1)[0]
    snr = s.get("snr_db")
    if method == "ml" and snr is not None and abs(snr - 50.0) < 0.5 and s.get("e3d_p90_cm") is not None \
            and s["e3d_p90_cm"] >= GOALS["ml_p90_cm_at_50db"]:
        miss.append(f"ml p90 3D {s['e3d_p90_cm']:.2f} cm >= {GOALS['ml_p90_cm_at_50db']} cm at 50 dB")
    return miss


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def format_table(results: dict) -> str:
    """Markdown table of ``{recording name: score_recording(...)}``."""
    L = ["| recording | series | SNR dB | fixes | no fix | availability % | no cov | median NEES | inside 95 % | "
         "beyond 5σ | p90 3D (cm) | ambiguous | p90 3D of ok (cm) | goals |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for rec, series in results.items():
        for name, s in series.items():
            miss = check_goals(name, s)
            verdict = "; ".join(miss) if miss else (
                f"too few fixes to judge ({s['n_nees']} < {min_fixes_to_judge()})" if too_few_to_judge(s) else
                "no fix to judge" if not s["fixes"] else "met")
            av = s.get("availability")
            L.append(f"| {rec} | {name} | {_f(s.get('snr_db'), 'g')} | {s['fixes']} | {s['no_fix']} | "
                     f"{_f(None if av is None else 100 * av, '.1f')} | "
                     f"{s['no_cov']} | {_f(s['nees_median'], '.2f')} | "
                     f"{_f(None if s['inside_95'] is None else 100 * s['inside_95'], '.1f')} | "
                     f"{_f(None if s['beyond_5sigma'] is None else 100 * s['beyond_5sigma'], '.1f')} | "
                     f"{_f(s['e3d_p90_cm'], '.2f')} | {s.get('ambiguous', 0)} | {_f(s.get('e3d_p90_ok_cm'), '.2f')} | "
                     f"{verdict} |")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.evaluation.trust", description=__doc__.split("\n\n")[0])
    p.add_argument("recordings", nargs="+", type=Path, help="MCAP files (e.g. OUT/*/run.mcap)")
    p.add_argument("--json", type=Path, help="also write the figures as JSON")
    p.add_argument("--strict", action="store_true", help="exit 1 when a goal is missed")
    args = p.parse_args(argv)
    results = {}
    for path in args.recordings:
        name = path.parent.name if path.name == "run.mcap" else path.stem
        results[name] = score_recording(path)
    print(format_table(results))
    missed = sum(bool(check_goals(n, s)) for r in results.values() for n, s in r.items())
    judged = sum(1 for r in results.values() for s in r.values() if s.get("n_nees") or s.get("fixes"))
    few = sum(1 for r in results.values() for n, s in r.items() if too_few_to_judge(s) and not check_goals(n, s))
    print(f"\n{judged - missed - few} of {judged} series meet the goals of issue 14"
          + (f"; {few} with too few fixes to judge (< {min_fixes_to_judge()}, see the availability)." if few else "."))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 1 if (args.strict and missed) else 0


if __name__ == "__main__":
    sys.exit(main())
