"""The figures of a site run, from its MCAP (issue 17, "Show").

``python -m lps.site.report --config deploy/site.toml RUN.mcap [...] [--warmup-s 3] [--json OUT]``

Per receiver: frames (its ground truths after the warm-up), availability of the primary method's fix
(``FIX_OK`` for that frame), median and 95th-percentile 3-D error. Over the site: the CellConfigs and beacons
recorded, the median error **at the boundaries** (truth within ``--boundary-m`` of a wall between two cells,
doors included) against **inside** the cells (farther than that from every such wall), their ratio, and the
fixes that used beacons of two or more cells (counted, and how many receivers had some), and hand-overs (a
change of the cell contributing most of a receiver's used beacons).

**Why fixes are missing** (``missing``): every frame after the warm-up without an ``FIX_OK`` primary fix is
put in the first class that explains it, following the frame down the chain by ``frame_seq``:

* ``correlation: no peaks``: no ``CorrelationPeaks`` recorded (dropped as late, or lost before it);
* ``image_points: dropped`` / ``pose: dropped``: the previous stage's output is there, this one's is not;
* ``pose <STATUS>: <reason>``: the fix was computed and refused (the reason with its numbers as ``#``),
  split by what happened to the beacons the truth says are lit (``GroundTruth.image_points`` valid: the
  beacon's direct light reaches the photodiode, in the field of view or not):
  ``saturated``, ``not in bank`` (the frame's peaks do not hold it), ``not detected: <check>`` (the failed
  detection checks: snr / psr / lag / not positive / MAI), ``<image-point code>`` (outside_fov, ...).

The same split over the lit beacons of *every* frame that reached image points (``visible_unused``)
says how much of the field of view the chain loses, with or without a fix. ``checks`` compares the figures
with the issue's goals (≥ 6 CellConfigs, ≥ 24 beacons, ≥ 10 receivers, availability ≥ 99 % for every
receiver, median 3-D error < 5 cm, boundary / inside ≤ 1.5, some fixes using ≥ 2 cells); ``--check`` makes
the exit status 1 when one fails.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from lps.config import load_deployment
from lps.recording.reader import RecordReader
from lps.site.model import site_from_deployment


def _inner_walls(site) -> np.ndarray:
    x0, y0, x1, y1 = site.bounds_m()
    out = []
    for w in site.walls:
        on_edge = ((abs(w[0] - w[2]) < 1e-9 and (abs(w[0] - x0) < 1e-6 or abs(w[0] - x1) < 1e-6))
                   or (abs(w[1] - w[3]) < 1e-9 and (abs(w[1] - y0) < 1e-6 or abs(w[1] - y1) < 1e-6)))
        if not on_edge:
            out.append(w)
    return np.array(out).reshape(-1, 5)


def _dist_to_segments(p: np.ndarray, walls: np.ndarray) -> float:
    if walls.shape[0] == 0:
        return float("inf")
    a, b = walls[:, 0:2], walls[:, 2:4]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p[None, :2] - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p[None, :2], axis=1)))


_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?")


def _norm(reason: str) -> str:
    """A reason with its numbers as ``#`` (so equal causes count together)."""
    return _NUM.sub("#", reason.strip())[:110]


def _peak_checks(reason: str) -> str:
    """The failed detection checks of a BeaconPeak reason, by name (``snr+psr+lag``, ...)."""
    names = []
    for key, name in (("saturated", "saturated"), ("not positive", "not positive"), ("snr", "snr"), ("psr", "psr"),
                      ("expected", "lag"), ("MAI", "MAI"), ("noise floor", "no noise lags")):
        if key in reason:
            names.append(name)
    return "+".join(names) or _norm(reason)


def _beacon_fate(bid: str, peaks: dict | None, points: dict | None) -> str:
    """What became of one lit beacon in a frame (module docstring)."""
    if peaks is None:
        return "no peaks"
    pk = peaks.get(bid)
    if pk is None:
        return "not in bank"
    if not pk[0]:
        return "saturated" if pk[1] and "saturated" in pk[2] else f"not detected: {_peak_checks(pk[2])}"
    if points is None:
        return "no image points"
    code = points.get(bid)
    if code is None:
        return "no image point"
    return code


def analyse(paths, config, warmup_s: float = 3.0, boundary_m: float = 0.75) -> dict:
    dep = load_deployment(config)
    site = site_from_deployment(dep)
    primary = dep.table("pose").get("primary") or dep.table("pose").get("methods", ["ml-level"])[0]
    cell_of = site.cell_of()
    inner = _inner_walls(site)
    truth: dict[tuple[str, int], tuple[int, np.ndarray]] = {}
    fixes: dict[tuple[str, int], tuple[int, np.ndarray, list[str]]] = {}
    configs: dict[str, int] = {}
    visible: dict[tuple[str, int], list[str]] = {}
    peaks_of: dict[tuple[str, int], dict] = {}
    points_of: dict[tuple[str, int], dict] = {}
    reason_of: dict[tuple[str, int], str] = {}
    from lps.msg import pb

    code_name = {v: k.replace("IMAGE_POINT_", "").lower() for k, v in pb.ImagePointCode.items()}
    for path in paths:
        for rec, msg in RecordReader(path).messages():
            parts = rec.topic.split("/")
            if rec.type_name == "lps.v1.CellConfig":
                configs[msg.cell_id] = len(msg.beacons)
            elif len(parts) > 4 and parts[2] == "rx":
                rx = parts[3]
                if parts[4] == "truth" and rec.type_name == "lps.v1.GroundTruth":
                    p = msg.position_m
                    truth[(rx, msg.frame.frame_seq)] = (msg.frame.acq_time_ns, np.array([p.x, p.y, p.z]))
                    visible[(rx, msg.frame.frame_seq)] = [q.beacon_id for q in msg.image_points if q.valid]
                elif parts[4] == "peaks" and rec.type_name == "lps.v1.CorrelationPeaks":
                    peaks_of[(rx, msg.frame.frame_seq)] = {q.beacon_id: (bool(q.detected), bool(q.saturated), q.reason)
                                                           for q in msg.peaks}
                elif parts[4] == "image_points" and rec.type_name == "lps.v1.ImagePoints":
                    points_of[(rx, msg.frame.frame_seq)] = {q.beacon_id: ("used" if q.valid else
                                                                          code_name.get(int(q.code), "unknown"))
                                                            for q in msg.points}
                elif parts[4] == "fix" and len(parts) > 5 and parts[5] == primary and rec.type_name == "lps.v1.Fix":
                    p = msg.position_m
                    fixes[(rx, msg.frame.frame_seq)] = (int(msg.status), np.array([p.x, p.y, p.z]),
                                                        list(msg.beacons_used))
                    reason_of[(rx, msg.frame.frame_seq)] = msg.reason

    t0 = min(t for t, _ in truth.values()) if truth else 0
    t_last = max(t for t, _ in truth.values()) if truth else 0
    per_rx: dict = defaultdict(lambda: {"frames": 0, "ok": 0, "errors": [], "multi": 0, "handovers": 0,
                                        "missing": defaultdict(int)})
    missing: dict = defaultdict(int)
    unused: dict = defaultdict(int)
    bnd, ins, multi_total = [], [], 0
    last_cell: dict[str, str] = {}
    for (rx, seq), (t, pos) in sorted(truth.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        if t < t0 + warmup_s * 1e9 or t > t_last - 0.5e9:       # the last half second may be in flight
            continue
        r = per_rx[rx]
        r["frames"] += 1
        key = (rx, seq)
        f = fixes.get(key)
        pk, pt = peaks_of.get(key), points_of.get(key)
        if pt is not None:
            for b in visible.get(key, []):
                fate = _beacon_fate(b, pk, pt)
                if fate != "used":
                    unused[fate] += 1
        if f is None or f[0] != pb.FIX_OK:
            if pk is None:
                why = "correlation: no peaks (dropped late or lost)"
            elif pt is None:
                why = "image_points: dropped"
            elif f is None:
                why = "pose: dropped"
            else:
                fates = defaultdict(int)
                for b in visible.get(key, []):
                    fates[_beacon_fate(b, pk, pt)] += 1
                used = sum(1 for c in pt.values() if c == "used")
                lost = ", ".join(f"{n} {k}" for k, n in sorted(fates.items()) if k != "used") or "none lost"
                why = (f"pose {pb.FixStatus.Name(f[0]).replace('FIX_', '')}: {_norm(reason_of.get(key, ''))} "
                       f"[{used} used; lit beacons lost: {lost}]")
            r["missing"][why] += 1
            missing[why] += 1
            continue
        r["ok"] += 1
        e = float(np.linalg.norm(f[1] - pos))
        r["errors"].append(e)
        (bnd if _dist_to_segments(pos, inner) < boundary_m else ins).append(e)
        cells = [cell_of.get(b, "?") for b in f[2]]
        if len(set(cells)) >= 2:
            r["multi"] += 1
            multi_total += 1
        if cells:
            main = max(set(cells), key=cells.count)
            if rx in last_cell and last_cell[rx] != main:
                r["handovers"] += 1
            last_cell[rx] = main
    out = {"method": primary, "cell_configs": len(configs), "beacons": int(sum(configs.values())),
           "receivers": len(per_rx), "per_receiver": {}, "boundary_m": boundary_m}
    for rx, r in sorted(per_rx.items()):
        e = np.array(r["errors"])
        out["per_receiver"][rx] = {"frames": r["frames"], "available": r["ok"] / r["frames"] if r["frames"] else 0.0,
                                   "median_error_m": float(np.median(e)) if e.size else None,
                                   "p95_error_m": float(np.percentile(e, 95)) if e.size else None,
                                   "multi_cell_fixes": r["multi"], "handovers": r["handovers"],
                                   "missing": dict(r["missing"])}
    alle = np.concatenate([np.array(r["errors"]) for r in per_rx.values()]) if per_rx else np.zeros(0)
    out["median_error_m"] = float(np.median(alle)) if alle.size else None
    out["median_boundary_m"] = float(np.median(bnd)) if bnd else None
    out["median_inside_m"] = float(np.median(ins)) if ins else None
    out["n_boundary"], out["n_inside"] = len(bnd), len(ins)
    out["boundary_over_inside"] = (out["median_boundary_m"] / out["median_inside_m"]
                                   if bnd and ins and out["median_inside_m"] > 0 else None)
    out["multi_cell_fixes"] = multi_total
    out["receivers_with_multi_cell_fixes"] = sum(1 for r in per_rx.values() if r["multi"])
    out["min_availability"] = min((v["available"] for v in out["per_receiver"].values()), default=0.0)
    out["missing"] = dict(sorted(missing.items(), key=lambda kv: -kv[1]))
    out["visible_unused"] = dict(sorted(unused.items(), key=lambda kv: -kv[1]))
    out["checks"] = checks(out)
    return out


def checks(out: dict) -> list[tuple[str, bool, str]]:
    """The issue's "Show" goals against a run's figures: (goal, met, measured)."""
    fmt = (lambda v: "-" if v is None else f"{v * 1e3:.1f} mm")
    ratio = out["boundary_over_inside"]
    below = [rx for rx, r in out["per_receiver"].items() if r["available"] < 0.99]
    return [
        (">= 6 CellConfigs", out["cell_configs"] >= 6, str(out["cell_configs"])),
        (">= 24 beacons", out["beacons"] >= 24, str(out["beacons"])),
        (">= 10 receivers", out["receivers"] >= 10, str(out["receivers"])),
        ("primary fix in >= 99 % of every receiver's frames", not below and out["receivers"] > 0,
         f"min {100 * out['min_availability']:.2f} %" + (f" ({len(below)} below: {', '.join(below)})" if below else "")),
        ("median 3-D error < 5 cm", out["median_error_m"] is not None and out["median_error_m"] < 0.05,
         fmt(out["median_error_m"])),
        ("boundary median within 1.5x of inside", ratio is not None and ratio <= 1.5,
         "-" if ratio is None else f"{ratio:.2f}"),
        ("fixes using beacons of >= 2 cells", out["multi_cell_fixes"] > 0,
         f"{out['multi_cell_fixes']} ({out['receivers_with_multi_cell_fixes']} receivers)"),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lps.site.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("mcap", nargs="+")
    ap.add_argument("--config", required=True)
    ap.add_argument("--warmup-s", type=float, default=3.0)
    ap.add_argument("--boundary-m", type=float, default=0.75)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--check", action="store_true", help="exit 1 when a goal of the issue is not met")
    a = ap.parse_args(argv)
    out = analyse(a.mcap, a.config, a.warmup_s, a.boundary_m)
    print(f"{out['cell_configs']} CellConfigs, {out['beacons']} beacons, {out['receivers']} receivers; primary "
          f"{out['method']} (after {a.warmup_s:g} s warm-up)")
    print("   rx  frames  available  median_mm  p95_mm  multi_cell  handovers")
    for rx, r in out["per_receiver"].items():
        med = "-" if r["median_error_m"] is None else f"{r['median_error_m'] * 1e3:9.1f}"
        p95 = "-" if r["p95_error_m"] is None else f"{r['p95_error_m'] * 1e3:6.1f}"
        print(f"{rx:>5}  {r['frames']:6d}  {100 * r['available']:8.2f}%  {med:>9}  {p95:>6}  {r['multi_cell_fixes']:10d}"
              f"  {r['handovers']:9d}")
    fmt = (lambda v: "-" if v is None else f"{v * 1e3:.1f} mm")
    print(f"availability min {100 * out['min_availability']:.2f} %; median 3-D error {fmt(out['median_error_m'])}; "
          f"boundary (< {a.boundary_m:g} m from a wall between cells, {out['n_boundary']} fixes) "
          f"{fmt(out['median_boundary_m'])} vs inside ({out['n_inside']}) {fmt(out['median_inside_m'])}: ratio "
          + ("-" if out["boundary_over_inside"] is None else f"{out['boundary_over_inside']:.2f}"))
    print(f"fixes using beacons of >= 2 cells: {out['multi_cell_fixes']} (receivers: "
          f"{out['receivers_with_multi_cell_fixes']})")
    n_missing = sum(out["missing"].values())
    print(f"missing primary fixes: {n_missing} of {sum(r['frames'] for r in out['per_receiver'].values())} frames")
    for why, n in out["missing"].items():
        print(f"  {n:5d}  {why}")
    for rx, r in out["per_receiver"].items():
        if r["missing"]:
            print(f"  {rx}: " + "; ".join(f"{n} {k.split(' [')[0]}" for k, n in sorted(r["missing"].items(),
                                                                               key=lambda kv: -kv[1])))
    print("lit beacons not used (frames that reached image points): "
          + (", ".join(f"{k} {n}" for k, n in out["visible_unused"].items()) or "none"))
    failed = 0
    for goal, ok, got in out["checks"]:
        failed += not ok
        print(f"  [{'met' if ok else 'NOT MET'}] {goal}: {got}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1, default=str))
    return 1 if a.check and failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
