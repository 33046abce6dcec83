"""``python -m lps.fusion.evaluate SCENARIO.toml -o DIR``: the robot fusion experiment of thesis §6.3.3
(Figs. 6.22-6.27) from a scenario file, written in the format of ``lps simulate``.

A scenario (``deploy/scenarios/thesis-fig-6.26.toml``, ``thesis-fig-6.27.toml``)::

    [scenario]
    name = "thesis-fig-6.26"
    kind = "robot_fusion"
    seed = 1
    methods = ["ir", "us", "kf"]       # also "kf-thesis": the thesis' filter on the same fixes
    thesis = "fig-6.26"
    [robot]                            # lps.world.robot.thesis_robot
    path = "outer"                     # "outer" (3 m square) or "inner" (2 x 2 m)
    laps = 2
    height_m = 0.0                     # thesis: the receivers lie on the floor
    [ir]                               # the IR input (lps.fusion.experiment)
    source = "chain"                   # "chain" (optical chain) or "model" (statistical stand-in)
    method = "ml-level"                # chain: pose method; also snr_db, multipath, side_mm, h_ap_mm, image_model
    [ultrasonic]                       # lps.fusion.experiment.us_system_from_dict keys, plus
    known_z = false                    # trilaterate at the known height
    max_residual_m = 0.05              # ULPS integrity check (None: absent key -> default 0.05)
    [fusion]                           # lps.fusion.experiment.fusion_config_from_dict: preset + fields
    preset = "cv"
    [expected]                         # optional: the thesis' figures, copied into metrics.json
    p90_kf_cm = 13.0

Output in DIR: ``metrics.json`` ``{"scenario", "seed", "kind", "results": {METHOD: {"total": STATS,
"points": [one per lap]}}}`` with, per ``x``, ``y``, ``z``, ``e2d``, ``e3d``: ``abs_mean_error_cm``,
``abs_median_error_cm``, ``std_cm``, ``mean_abs_cm``, ``p90_abs_cm``, plus ``fix_rate`` and ``n``
(as :mod:`lps.evaluation.metrics`). ``e2d`` is the thesis' metric: the horizontal distance from a fix
to the nearest point of the ground-truth path ([Pé19]); ``e3d = sqrt(e2d^2 + (z - z_path)^2)`` (the
path is level); ``x``, ``y``, ``z`` are signed errors against the robot's position at the fix's
acquisition time. The fused series are planar (the thesis' state is (x, y)): their ``z`` and
``e3d`` are null. ``total`` pools every epoch of the run. Also ``run.json``, ``estimates.csv``
(every epoch), ``cdf.png`` (Figs. 6.26/6.27) and ``xy.png`` (Figs. 6.22/6.23).

Examples
--------
>>> import numpy as np
>>> s = series_stats(np.array([[0.01, 0.0, 0.0], [0.03, 0.0, 0.0]]), np.array([0.01, 0.03]), 2)
>>> s["x"]["abs_mean_error_cm"], s["e2d"]["p90_abs_cm"], s["fix_rate"], s["n"]
(2.0, 2.8, 1.0, 2)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lps.config import read_toml
from lps.errors import ConfigError, LpsError
from lps.fusion.experiment import (
    IR_SOURCES,
    THESIS_APERTURE_SIDE_MM,
    THESIS_RECEIVER_HEIGHT_M,
    ExperimentResult,
    fusion_config_from_dict,
    run_robot_experiment,
    us_system_from_dict,
)
from lps.fusion.kalman import FusionConfig

__all__ = ["KIND", "RobotScenario", "compute_metrics", "load_robot_scenario", "main", "run", "series_stats"]

KIND = "robot_fusion"
SERIES = ("ir", "us", "kf", "kf-thesis")
_TOP = {"scenario", "robot", "ir", "ultrasonic", "fusion", "expected"}
_SCENARIO_KEYS = {"name", "description", "kind", "seed", "methods", "thesis"}
_ROBOT_KEYS = {"path", "laps", "height_m", "speed_m_s"}
_IR_KEYS = {"source", "method", "snr_db", "multipath", "side_mm", "h_ap_mm", "image_model"}
_NDIGITS = 4


@dataclass
class RobotScenario:
    name: str
    source: str
    seed: int
    methods: list
    path: str
    laps: float
    height_m: float
    speed_m_s: float | None
    ir_source: str
    ir_options: dict
    us_table: dict
    us_known_z: bool
    us_max_residual_m: float | None
    fusion: FusionConfig
    description: str = ""
    thesis: str = ""
    expected: dict = field(default_factory=dict)


def _unknown(d: dict, allowed, where: str, source: str) -> None:
    for key in d:
        if key not in allowed:
            raise ConfigError(f"{where}.{key}" if where else key, f"unknown key (allowed: {', '.join(sorted(allowed))})",
                              source)


def load_robot_scenario(path: str | Path) -> RobotScenario:
    """Read and check a ``kind = "robot_fusion"`` scenario (module docstring)."""
    path = Path(path)
    source = str(path)
    data = read_toml(path, "scenario")
    _unknown(data, _TOP, "", source)
    sc = dict(data.get("scenario", {}))
    _unknown(sc, _SCENARIO_KEYS, "scenario", source)
    if sc.get("kind", KIND) != KIND:
        raise ConfigError("scenario.kind", f"expected {KIND!r}, got {sc.get('kind')!r}", source)
    methods = sc.get("methods", ["ir", "us", "kf"])
    if not isinstance(methods, list) or not methods or any(m not in SERIES for m in methods):
        raise ConfigError("scenario.methods", f"expected a list of {SERIES}, got {methods!r}", source)
    seed = sc.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("scenario.seed", f"must be an integer >= 0, got {seed!r}", source)
    robot = dict(data.get("robot", {}))
    _unknown(robot, _ROBOT_KEYS, "robot", source)
    rpath = robot.get("path", "outer")
    if rpath not in ("outer", "inner"):
        raise ConfigError("robot.path", f"must be 'outer' or 'inner', got {rpath!r}", source)
    laps = robot.get("laps", 1)
    if isinstance(laps, bool) or not isinstance(laps, (int, float)) or not laps > 0:
        raise ConfigError("robot.laps", f"must be a positive number, got {laps!r}", source)
    ir = dict(data.get("ir", {}))
    _unknown(ir, _IR_KEYS, "ir", source)
    ir_source = ir.pop("source", "chain")
    if ir_source not in IR_SOURCES:
        raise ConfigError("ir.source", f"must be one of {IR_SOURCES}, got {ir_source!r}", source)
    ir_options: dict = {}
    if ir_source == "chain":
        from lps.qada.geometry import Intrinsics

        side = float(ir.pop("side_mm", THESIS_APERTURE_SIDE_MM))
        h_ap = float(ir.pop("h_ap_mm", 2.6))
        ir_options["intrinsics"] = Intrinsics(h_ap_mm=h_ap, side_mm=side)
        for key in ("method", "snr_db", "multipath", "image_model"):
            if key in ir:
                ir_options[key] = ir.pop(key)
    if ir:
        raise ConfigError(f"ir.{next(iter(ir))}", f"not a key of the {ir_source!r} IR source", source)
    us = dict(data.get("ultrasonic", {}))
    known_z = bool(us.pop("known_z", False))
    max_res = us.pop("max_residual_m", 0.05)
    try:
        us_system_from_dict(us, seed)      # checked here, built per run
        fusion = fusion_config_from_dict(data.get("fusion"))
    except ConfigError as e:
        raise ConfigError(e.key, str(e).split(": ", 1)[-1], source) from None
    expected = data.get("expected", {})
    return RobotScenario(name=str(sc.get("name", path.stem)), source=source, seed=seed, methods=list(methods),
                         path=rpath, laps=float(laps), height_m=float(robot.get("height_m", THESIS_RECEIVER_HEIGHT_M)),
                         speed_m_s=float(robot["speed_m_s"]) if "speed_m_s" in robot else None,
                         ir_source=ir_source, ir_options=ir_options, us_table=us, us_known_z=known_z,
                         us_max_residual_m=None if max_res is None else float(max_res), fusion=fusion,
                         description=str(sc.get("description", "")), thesis=str(sc.get("thesis", "")),
                         expected=dict(expected))


def run(scn: RobotScenario, seed: int | None = None, laps: float | None = None, jobs: int = 1) -> ExperimentResult:
    """Run the experiment of a scenario (every series, even those not in ``methods``)."""
    from lps.world.robot import thesis_robot

    seed = scn.seed if seed is None else int(seed)
    kw = {"height_m": scn.height_m}
    if scn.speed_m_s is not None:
        kw["speed_m_s"] = scn.speed_m_s
    robot = thesis_robot(scn.path, **kw)
    extra = {"kf-thesis": FusionConfig.thesis()} if "kf-thesis" in scn.methods else None
    return run_robot_experiment(scn.path, n_laps=scn.laps if laps is None else laps, seed=seed, robot=robot,
                                us_system=us_system_from_dict(scn.us_table, seed), fusion_config=scn.fusion,
                                us_known_z=scn.us_known_z, us_max_residual_m=scn.us_max_residual_m,
                                ir_source=scn.ir_source, ir_options=scn.ir_options, extra_filters=extra, jobs=jobs)


def _r(v: float):
    return round(float(v), _NDIGITS) if math.isfinite(v) else None


def _stats(d: np.ndarray) -> dict | None:
    if d.size == 0:
        return None
    a = np.abs(d)
    return {"abs_mean_error_cm": _r(abs(d.mean())), "abs_median_error_cm": _r(abs(np.median(d))),
            "std_cm": _r(d.std(ddof=1) if d.size > 1 else 0.0), "mean_abs_cm": _r(a.mean()),
            "p90_abs_cm": _r(np.percentile(a, 90))}


def series_stats(d_xyz_m: np.ndarray, e2d_m: np.ndarray, n_epochs: int) -> dict:
    """STATS of one series: signed errors ``d_xyz_m`` (n, 3) of its fixes (z NaN when not estimated)
    and their path distances ``e2d_m`` (n,), over ``n_epochs`` epochs."""
    d = np.atleast_2d(np.asarray(d_xyz_m, dtype=float)).reshape(-1, 3)
    e2d = np.asarray(e2d_m, dtype=float).reshape(-1)
    has_z = np.isfinite(d[:, 2])
    out = {"x": _stats(d[:, 0] * 100), "y": _stats(d[:, 1] * 100), "z": _stats(d[has_z, 2] * 100),
           "e2d": _stats(e2d * 100), "e3d": _stats(np.hypot(e2d[has_z], d[has_z, 2]) * 100)}
    out["fix_rate"] = _r(e2d.size / n_epochs) if n_epochs else 0.0
    out["n"] = int(e2d.size)
    return out


def compute_metrics(res: ExperimentResult, scn: RobotScenario, seed: int) -> dict:
    """``metrics.json`` (module docstring): per series a pooled total and one entry per lap."""
    robot = res.robot
    lap = np.floor(res.t_s / robot.lap_time_s + 1e-9).astype(int)
    results = {}
    for name in scn.methods:
        xy = res.estimates_m[name]
        z = res.z_m.get(name, np.full(res.n_epochs, np.nan))
        have = np.all(np.isfinite(xy), axis=1)
        d = np.column_stack([xy - res.truth_m[:, :2], z - res.truth_m[:, 2]])
        e2d = np.full(res.n_epochs, np.nan)
        if have.any():
            e2d[have] = robot.nearest_point_distance(xy[have])
        points = []
        for i in np.unique(lap):
            sel = lap == i
            st = series_stats(d[sel & have], e2d[sel & have], int(sel.sum()))
            st.update(label=f"lap {i + 1}", t_start_s=_r(res.t_s[sel][0]), t_end_s=_r(res.t_s[sel][-1]))
            points.append(st)
        results[name] = {"total": series_stats(d[have], e2d[have], res.n_epochs), "points": points}
    out = {"scenario": scn.name, "seed": int(seed), "kind": KIND, "results": results,
           "epochs": res.n_epochs, "ir_source": res.ir_source}
    for name in ("kf", "kf-thesis"):
        if name in res.filters and name in scn.methods:
            f = res.filters[name]
            out.setdefault("filters", {})[name] = {"counters": f["counters"], "resets": f["resets"],
                                                   "reinits": f["reinits"]}
    if res.ir_failures:
        out["ir_failures"] = res.ir_failures
    if scn.expected:
        out["expected"] = scn.expected
    return out


def write_outputs(res: ExperimentResult, scn: RobotScenario, out: Path) -> list[Path]:
    """``estimates.csv``, ``cdf.png`` and ``xy.png``."""
    written = []
    p = out / "estimates.csv"
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "truth_x_m", "truth_y_m", "truth_z_m"]
                   + [f"{n}_{c}" for n in scn.methods for c in ("x_m", "y_m", "z_m")])
        for k in range(res.n_epochs):
            row = [f"{res.t_s[k]:.3f}", *(f"{v:.5f}" for v in res.truth_m[k])]
            for n in scn.methods:
                xy = res.estimates_m[n][k]
                zz = res.z_m.get(n, np.full(res.n_epochs, np.nan))[k]
                row += ["" if not np.isfinite(v) else f"{v:.5f}" for v in (*xy, zz)]
            w.writerow(row)
    written.append(p)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are a convenience
        return written
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for n in scn.methods:
        e = np.sort(res.errors_m[n]) * 100
        if e.size:
            ax.plot(e, np.arange(1, e.size + 1) / e.size, label=f"{n} (p90 {np.percentile(e, 90):.1f} cm)")
    ax.axhline(0.9, color="grey", lw=0.5)
    ax.set_xlabel("horizontal error to the path (cm)")
    ax.set_ylabel("CDF")
    ax.set_title(f"{scn.name}: {scn.path} trajectory")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "cdf.png", dpi=120)
    plt.close(fig)
    written.append(out / "cdf.png")
    fig, ax = plt.subplots(figsize=(5, 5))
    gt = res.robot.path_points()
    ax.plot(np.r_[gt[:, 0], gt[:1, 0]], np.r_[gt[:, 1], gt[:1, 1]], "k-", lw=1, label="GT")
    for n, m in zip(scn.methods, ("x", "+", ".", "1")):
        xy = res.estimates_m[n]
        ax.plot(xy[:, 0], xy[:, 1], m, ms=4, label=n)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "xy.png", dpi=120)
    plt.close(fig)
    written.append(out / "xy.png")
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lps.fusion.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", type=Path, help="a kind = \"robot_fusion\" scenario TOML")
    p.add_argument("-o", "--out", required=True, type=Path, help="output folder")
    p.add_argument("--seed", type=int, help="seed (default: the scenario's)")
    p.add_argument("--laps", type=float, help="laps (default: the scenario's)")
    p.add_argument("--ir-source", choices=IR_SOURCES, help="override the scenario's IR source")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for the optical chain (same results)")
    p.add_argument("--seeds", type=int, nargs="+", help="run each seed (OUT/seed-<s>/) and print, per seed, the p90 "
                                                        "and availability of IR, US and the fusion, and whether "
                                                        "the fused p90 <= the better single system's and its "
                                                        "availability >= each system's")
    return p


def seeds_table(rows: list[tuple[int, dict]]) -> str:
    """Markdown table of ``[(seed, metrics)]``: p90 (cm) and availability of ir, us, kf, and the verdict."""
    L = ["| seed | p90 ir | p90 us | p90 kf | avail ir | avail us | avail kf | kf p90 <= best | kf avail >= each |",
         "|---|---|---|---|---|---|---|---|---|"]
    for seed, m in rows:
        t = {k: m["results"][k]["total"] for k in ("ir", "us", "kf") if k in m["results"]}
        p90 = {k: (v["e2d"] or {}).get("p90_abs_cm", float("inf")) for k, v in t.items()}
        av = {k: v["fix_rate"] for k, v in t.items()}
        ok_p = p90["kf"] <= min(p90["ir"], p90["us"])
        ok_a = av["kf"] >= max(av["ir"], av["us"])
        L.append(f"| {seed} | {p90['ir']:.2f} | {p90['us']:.2f} | {p90['kf']:.2f} | {av['ir']:.3f} | {av['us']:.3f} "
                 f"| {av['kf']:.3f} | {'yes' if ok_p else 'NO'} | {'yes' if ok_a else 'NO'} |")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.seeds:
        rows = []
        for seed in args.seeds:
            sub = [str(args.scenario), "-o", str(args.out / f"seed-{seed}"), "--seed", str(seed)]
            sub += ["--laps", str(args.laps)] if args.laps is not None else []
            sub += ["--ir-source", args.ir_source] if args.ir_source is not None else []
            sub += ["--jobs", str(args.jobs)]
            rc = main(sub)
            if rc:
                return rc
            rows.append((seed, json.loads((args.out / f"seed-{seed}" / "metrics.json").read_text())))
        text = seeds_table(rows)
        (args.out / "seeds.md").write_text(text + "\n")
        print(text)
        return 0
    try:
        scn = load_robot_scenario(args.scenario)
        if args.ir_source is not None and args.ir_source != scn.ir_source:
            scn.ir_source, scn.ir_options = args.ir_source, {}
        if args.seed is not None and args.seed < 0:
            raise ConfigError("--seed", f"must be >= 0, got {args.seed}")
        if args.laps is not None and not args.laps > 0:
            raise ConfigError("--laps", f"must be positive, got {args.laps}")
        if args.jobs < 1:
            raise ConfigError("--jobs", f"must be >= 1, got {args.jobs}")
        seed = scn.seed if args.seed is None else args.seed
        t0 = time.perf_counter()
        res = run(scn, seed=seed, laps=args.laps, jobs=args.jobs)
        metrics = compute_metrics(res, scn, seed)
    except LpsError as exc:
        print(f"lps.fusion.evaluate: error: {exc}", file=sys.stderr)
        return 2
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(res, scn, out)
    wall = time.perf_counter() - t0
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    command = "python -m lps.fusion.evaluate " + " ".join(shlex.quote(a) for a in (argv if argv is not None
                                                                                   else sys.argv[1:]))
    (out / "run.json").write_text(json.dumps({
        "scenario": scn.name, "file": str(args.scenario), "kind": KIND, "thesis": scn.thesis,
        "description": scn.description, "command": command, "seed": seed, "laps": args.laps or scn.laps,
        "epochs": res.n_epochs, "ir_source": res.ir_source, "methods": scn.methods, "jobs": args.jobs,
        "wall_time_s": round(wall, 2)}, indent=1) + "\n")
    print(f"{scn.name}: {res.n_epochs} epochs ({scn.path}, IR from the {res.ir_source}), {wall:.1f} s, "
          f"results in {out}")
    for name, r in metrics["results"].items():
        t = r["total"]
        e = t["e2d"]
        if e is None:
            print(f"  {name:>9}: fix rate {t['fix_rate']:.3f}; no fixes")
            continue
        print(f"  {name:>9}: fix rate {t['fix_rate']:.3f}; e2d median {e['abs_median_error_cm']:.2f} cm, "
              f"mean {e['mean_abs_cm']:.2f} cm, p90 {e['p90_abs_cm']:.2f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
