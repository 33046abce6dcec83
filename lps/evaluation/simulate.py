"""``lps simulate --scenario FILE.toml -o DIR``: run a scenario as a Monte Carlo simulation (thesis §3.3, §4.3).

Writes to DIR:

* ``metrics.json`` — ``{"scenario", "seed", "results": {SERIES: {"total": STATS, "points": [...]}}}``
  (:mod:`lps.evaluation.metrics`); ``run.json`` — command, trials, jobs, wall time;
* ``points_<SERIES>.csv`` — one row per (point, rotation), with the NEES columns (``nees_median``,
  ``inside_95``, ``beyond_5sigma``, ``n_nees``, ``no_cov``; :func:`lps.evaluation.metrics.nees_stats`);
  ``estimates.csv`` — every trial;
* ``cdf.png``, ``ellipses_<SERIES>.png`` (point lists) and ``error_map_<SERIES>_g<γ>.png`` (grids);
* ``run.mcap`` — the cell, the ground truth and every fix as ``lps.v1`` messages (``lps view DIR/run.mcap``).

``kind = "coverage"`` scenarios write ``metrics.json`` with the coverage heights and one PNG per case
(:mod:`lps.qada.coverage`, Fig. 4.6).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from lps.errors import ConfigError

__all__ = ["main", "run_coverage", "write_outputs"]

_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]


_NEES_COLUMNS = ("nees_median", "inside_95", "beyond_5sigma", "n_nees", "no_cov")


def nees_line(nees: dict | None) -> str:
    """One line of a series' consistency figures (:func:`lps.evaluation.metrics.nees_stats`)."""
    if not nees:
        return "NEES: not computed"
    if nees.get("nees_median") is None:
        return f"NEES: no fix with a covariance ({nees.get('no_cov', 0)} without)"
    return (f"NEES median {nees['nees_median']:.2f}, inside 95 % {100 * nees['inside_95']:.1f} %, beyond 5 sigma "
            f"{100 * nees['beyond_5sigma']:.1f} % ({nees['n_nees']} fixes, {nees['no_cov']} without covariance)")


def _safe(name: str) -> str:
    return name.replace("@", "_at_").replace("/", "_")


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}"


def write_outputs(result, out_dir: Path, metrics: dict, mcap: bool = True) -> list[Path]:
    """Write the CSV tables, plots and MCAP of a run (module docstring); returns the files written."""
    from lps.evaluation import plots
    from lps.evaluation.metrics import ANGLES, COORDS, angles_estimated, errors
    from lps.evaluation.runner import STATUS_CODES

    scn = result.scenario
    files = []
    status_name = {v: k for k, v in STATUS_CODES.items()}
    # per-point tables
    for series, res in metrics["results"].items():
        path = out_dir / f"points_{_safe(series)}.csv"
        keys = [k for k in COORDS + ANGLES if any(p.get(k) for p in res["points"])]
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            head = ["label", "x_m", "y_m", "z_m", "alpha_deg", "beta_deg", "gamma_deg", "n", "fix_rate"]
            for k in keys:
                u = "deg" if k in ANGLES else "cm"
                head += [f"{k}_{s}_{u}" for s in ("abs_mean_error", "abs_median_error", "std", "mean_abs",
                                                   "p90_abs")]
            head += list(_NEES_COLUMNS)
            w.writerow(head)
            for p in res["points"] + [dict(res["total"], label="total", truth=[None] * 3,
                                          rotation_deg=[None] * 3)]:
                row = [p["label"], *map(_fmt, p["truth"]), *map(_fmt, p["rotation_deg"]), p["n"], _fmt(p["fix_rate"])]
                for k in keys:
                    st = p.get(k) or {}
                    u = "deg" if k in ANGLES else "cm"
                    row += [_fmt(st.get(f"{s}_{u}")) for s in ("abs_mean_error", "abs_median_error", "std",
                                                               "mean_abs", "p90_abs")]
                ne = p.get("nees") or {}
                row += [_fmt(ne.get(c)) for c in _NEES_COLUMNS]
                w.writerow(row)
        files.append(path)
    # raw estimates
    path = out_dir / "estimates.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["series", "label", "alpha_deg", "beta_deg", "gamma_deg", "trial", "status", "x_m", "y_m", "z_m",
                    "alpha_rad", "beta_rad", "gamma_rad", "true_x_m", "true_y_m", "true_z_m", "true_alpha_rad",
                    "true_beta_rad", "true_gamma_rad"])
        for v, var in enumerate(scn.variants):
            for m, method in enumerate(scn.methods):
                series = scn.series(method, var)
                for p, pt in enumerate(scn.points):
                    for r, rot in enumerate(scn.rotations_deg):
                        for k in range(result.trials):
                            e = result.estimates[v, p, r, k, m]
                            w.writerow([series, pt.label, *map(_fmt, rot), k, status_name[int(result.status[v, p, r, k, m])],
                                        *map(_fmt, e), *map(_fmt, result.truth[v, p, r, k])])
    files.append(path)
    # plots
    ok = result.has_pose
    series_err = {}
    for v, var in enumerate(scn.variants):
        for m, method in enumerate(scn.methods):
            sel = ok[..., m][v]                                    # (P, Rr, T)
            e = errors(result.estimates[v, ..., m, :][sel], result.truth[v][sel])
            series_err[scn.series(method, var)] = {k: e[k] for k in COORDS + angles_estimated(method)}
    keys = ["x", "y", "z"] + [a for a in ANGLES if any(a in s for s in series_err.values())]
    path = out_dir / "cdf.png"
    plots.cdf_png(path, series_err, keys, title=f"{scn.name}: CDF of the absolute error ({result.trials} trials "
                                                f"per point and rotation)")
    files.append(path)
    beacons = scn.variants[0].cell.beacon_positions_m()
    if scn.grid_shape is None and len(scn.points) <= 40:
        for v, var in enumerate(scn.variants):
            for m, method in enumerate(scn.methods):
                groups = []
                for p, pt in enumerate(scn.points):
                    for r, rot in enumerate(scn.rotations_deg):
                        sel = ok[v, p, r, :, m]
                        groups.append({"label": pt.label, "truth": pt.position_m[:2],
                                       "xy": result.estimates[v, p, r, sel, m, :2],
                                       "color": _COLORS[r % len(_COLORS)], "series": f"gamma = {rot[2]:g} deg"})
                series = scn.series(method, var)
                path = out_dir / f"ellipses_{_safe(series)}.png"
                plots.ellipses_png(path, groups, beacons, title=f"{scn.name} {series}: estimates and 95 % ellipses")
                files.append(path)
    elif scn.grid_shape is not None and scn.grid_shape[0] > 1 and scn.grid_shape[1] > 1:
        nx, ny = scn.grid_shape
        xs = np.array([scn.points[i].position_m[0] for i in range(nx)])
        ys = np.array([scn.points[j * nx].position_m[1] for j in range(ny)])
        for v, var in enumerate(scn.variants):
            for m, method in enumerate(scn.methods):
                series = scn.series(method, var)
                for r, rot in enumerate(scn.rotations_deg):
                    maps = {}
                    for c in ["x", "y", "z"] + list(angles_estimated(method)):
                        grid = np.full(len(scn.points), np.nan)
                        for p in range(len(scn.points)):
                            sel = ok[v, p, r, :, m]
                            if sel.any():
                                grid[p] = np.mean(np.abs(errors(result.estimates[v, p, r, sel, m],
                                                                result.truth[v, p, r, 0])[c]))
                        maps[c] = grid.reshape(ny, nx)
                    path = out_dir / f"error_map_{_safe(series)}_g{rot[2]:g}.png"
                    plots.error_map_png(path, xs, ys, maps, beacons,
                                        title=f"{scn.name} {series}, rotation {rot} deg: mean absolute errors")
                    files.append(path)
    if mcap:
        files.append(write_mcap(result, out_dir / "run.mcap"))
    return files


def write_mcap(result, path: Path) -> Path:
    """The run as a recording: per variant its cell, then truth and one fix per method for every trial."""
    from lps.bus import keys
    from lps.msg import pb
    from lps.recording.writer import McapRecorder

    scn = result.scenario
    period_ns = 500_000_000
    if path.exists():
        path.unlink()
    with McapRecorder(path=path) as rec:
        for v, var in enumerate(scn.variants):
            rid = var.name or "sim"
            msg = var.cell.to_proto()
            msg.cell_id = rid
            rec.write(keys.cell_config(rid), "lps.v1.CellConfig", msg.SerializeToString(), log_time_ns=1)
        seq: dict[int, int] = {}
        for v, p, r, k, truth_bytes, fix_bytes in result.messages:
            rid = scn.variants[v].name or "sim"
            n = seq.get(v, 0)
            seq[v] = n + 1
            t_ns = (n + 1) * period_ns
            tr = pb.GroundTruth()
            tr.ParseFromString(truth_bytes)
            tr.frame.receiver_id, tr.frame.frame_seq, tr.frame.acq_time_ns = rid, n, t_ns
            rec.write(keys.truth(rid), "lps.v1.GroundTruth", tr.SerializeToString(), log_time_ns=t_ns)
            for method, fb in zip(scn.methods, fix_bytes):
                f = pb.Fix()
                f.ParseFromString(fb)
                f.frame.receiver_id, f.frame.frame_seq, f.frame.acq_time_ns = rid, n, t_ns
                rec.write(keys.fix(rid, method), "lps.v1.Fix", f.SerializeToString(), log_time_ns=t_ns)
    return path


def _coverage_case(task) -> tuple[str, dict]:
    """One (case, beacon height) of Fig. 4.6: its PNG and its heights (a worker task of :func:`run_coverage`)."""
    from lps.qada.coverage import coverage_map_png
    from lps.qada.geometry import Intrinsics

    case, zt, b0, cv, out_dir = task
    xs, ys = cv["x_m"], cv["y_m"]
    b = b0.copy()
    b[:, 2] = zt
    intr = Intrinsics(h_ap_mm=case["h_ap_mm"], side_mm=case["side_mm"])
    name = f"{case['name']}@z_t={zt:g}"
    step = float(xs[1] - xs[0]) if len(xs) > 1 else 0.05
    cmap = coverage_map_png(Path(out_dir) / f"coverage_{_safe(name)}.png", b, intr, (xs[0], xs[-1]),
                            (ys[0], ys[-1]), step_m=step,
                            title=f"{name}: l = {case['side_mm']:g} mm, {case['criterion']}",
                            beam_angle_deg=cv["beam_angle_deg"], n_required=cv["n_required"],
                            z_grid_m=np.arange(0.0, zt - 1e-9, cv["z_step_m"]),
                            criterion=case["criterion"])
    h = np.where(cmap.covered, cmap.max_height_m, 0.0)
    return name, {"side_mm": case["side_mm"], "criterion": case["criterion"], "z_t_m": zt,
                  "min_height_m": round(float(h.min()), 4), "mean_height_m": round(float(h.mean()), 4),
                  "max_height_m": round(float(h.max()), 4), "covered_fraction": round(float(cmap.covered.mean()), 4)}


def run_coverage(scn, out_dir: Path, jobs: int = 1) -> dict:
    """Fig. 4.6: maximum receiver height over the floor per case and beacon height.

    The (case, beacon height) maps are independent (pure geometry, no noise): ``jobs`` worker processes share
    them and the results are assembled in the scenario's order, the same for any ``jobs``."""
    cv = scn.coverage
    b0 = scn.variants[0].cell.beacon_positions_m()
    tasks = [(case, zt, b0, cv, str(out_dir)) for case in cv["cases"] for zt in case["z_t_m"]]
    if jobs > 1 and len(tasks) > 1:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=get_context("spawn")) as pool:
            done = list(pool.map(_coverage_case, tasks))
    else:
        done = [_coverage_case(t) for t in tasks]
    return {"scenario": scn.name, "seed": int(scn.seed), "kind": "coverage", "results": dict(done)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lps simulate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", required=True, type=Path, help="scenario TOML (deploy/scenarios/thesis-*.toml)")
    p.add_argument("-o", "--out", required=True, type=Path, help="output folder")
    p.add_argument("--trials", type=int, help="trials per point and rotation (default: the scenario's)")
    p.add_argument("--seed", type=int, help="master seed (default: the scenario's)")
    p.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1), help="worker processes")
    p.add_argument("--no-mcap", action="store_true", help="do not write run.mcap")
    p.add_argument("--grid-step-m", type=float, help="centralized scenarios: grid spacing (default: the scenario's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _scenario_kind(path: Path) -> str | None:
    """The ``[scenario] kind`` of a file, read before the Monte Carlo loader (which knows only its own kinds)."""
    import tomllib

    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return None  # the loader reports it properly
    kind = data.get("scenario", {}).get("kind") if isinstance(data.get("scenario"), dict) else None
    return kind if isinstance(kind, str) else None


def _run_other_kind(kind: str, args, argv=None) -> int:
    """Scenario kinds with their own runners: the centralized LPS (chapter 5) and IR/US fusion (§6.3)."""
    if args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {args.jobs}")
    if args.grid_step_m is not None and kind != "centralized":
        raise ConfigError("--grid-step-m", f"only for kind = \"centralized\" scenarios, not {kind!r}")
    if kind == "centralized":
        from lps.centralized.evaluate import run_scenario as run_centralized

        args.out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        metrics = run_centralized(args.scenario, args.out, trials=args.trials, seed=args.seed,
                                  step_m=args.grid_step_m, progress=not args.quiet, jobs=args.jobs)
        wall = time.perf_counter() - t0
        command = "lps simulate " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
        run = {"scenario": metrics["scenario"], "file": str(args.scenario), "kind": kind,
               "thesis": metrics.get("thesis", ""), "command": command, "trials": metrics["trials"],
               "seed": metrics["seed"], "jobs": args.jobs, "points": metrics["points"],
               "grid_step_m": metrics["grid_step_m"], "wall_time_s": round(wall, 2)}
        (args.out / "run.json").write_text(json.dumps(run, indent=1) + "\n")
        print(f"{metrics['scenario']}: {wall:.1f} s, results in {args.out}")
        for series, res in metrics["results"].items():
            t = res["total"]
            if t.get("x"):
                print(f"  {series:>18}: fix rate {t['fix_rate']:.3f}; p90 x {t['x']['p90_abs_cm'] * 10:.2f} "
                      f"y {t['y']['p90_abs_cm'] * 10:.2f} z {t['z']['p90_abs_cm'] * 10:.2f} mm")
        return 0
    from lps.fusion.evaluate import main as run_fusion

    extra = (["--seed", str(args.seed)] if args.seed is not None else []) + ["--jobs", str(args.jobs)]
    return run_fusion([str(args.scenario), "-o", str(args.out), *extra])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    kind = _scenario_kind(args.scenario)
    if kind in ("centralized", "robot_fusion"):
        return _run_other_kind(kind, args, argv)
    from lps.evaluation.metrics import compute_metrics
    from lps.evaluation.runner import run_scenario
    from lps.evaluation.scenario import load_scenario

    scn = load_scenario(args.scenario)
    if args.trials is not None and args.trials < 1:
        raise ConfigError("--trials", f"must be >= 1, got {args.trials}")
    if args.seed is not None and args.seed < 0:
        raise ConfigError("--seed", f"must be >= 0, got {args.seed}")
    if args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {args.jobs}")
    if args.grid_step_m is not None:
        raise ConfigError("--grid-step-m", "only for kind = \"centralized\" scenarios")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    command = "lps simulate " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    if scn.kind == "coverage":
        metrics = run_coverage(scn, out, jobs=args.jobs)
        trials = 0
        seed = scn.seed
    else:
        result = run_scenario(scn, trials=args.trials, seed=args.seed, jobs=args.jobs, progress=not args.quiet)
        metrics = compute_metrics(result)
        write_outputs(result, out, metrics, mcap=not args.no_mcap)
        trials, seed = result.trials, result.seed
    wall = time.perf_counter() - t0
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    run = {"scenario": scn.name, "file": str(args.scenario), "kind": scn.kind, "thesis": scn.thesis,
           "description": scn.description, "command": command, "trials": trials, "seed": seed, "jobs": args.jobs,
           "methods": scn.methods, "attitude": scn.receiver.attitude,
           "variants": [v.name for v in scn.variants], "points": len(scn.points),
           "rotations": len(scn.rotations_deg), "wall_time_s": round(wall, 2)}
    (out / "run.json").write_text(json.dumps(run, indent=1) + "\n")
    print(f"{scn.name}: {wall:.1f} s, results in {out}")
    for series, res in metrics["results"].items():
        t = res.get("total", res)
        if t.get("x"):
            print(f"  {series:>18}: fix rate {t['fix_rate']:.3f}; |mean| x {t['x']['abs_mean_error_cm']:.2f} "
                  f"y {t['y']['abs_mean_error_cm']:.2f} z {t['z']['abs_mean_error_cm']:.2f} cm; std x "
                  f"{t['x']['std_cm']:.2f} y {t['y']['std_cm']:.2f} z {t['z']['std_cm']:.2f} cm; p90 x "
                  f"{t['x']['p90_abs_cm']:.2f} y {t['y']['p90_abs_cm']:.2f} z {t['z']['p90_abs_cm']:.2f} cm")
            if "nees" in t:
                print(f"  {'':>18}  p90 3D {t['e3d']['p90_abs_cm']:.2f} cm; {nees_line(t['nees'])}")
        elif "min_height_m" in t:
            print(f"  {series:>18}: height min {t['min_height_m']:.2f} mean {t['mean_height_m']:.2f} "
                  f"max {t['max_height_m']:.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
