"""Random held-out scenarios of the kinds issue 14 names, in the format of ``deploy/scenarios/beyond-*.toml``.

``python deploy/gen_scenarios.py OUTDIR --seed S --count N`` writes ``N`` scenario files drawn from the seed
``S`` (the same seed gives the same files): irregular layouts of 4-8 beacons (minimum spacing 0.5 m) on a
ceiling 2.5-4 m high (a quarter of them at mixed heights, a sloped/stepped ceiling, within 0.6 m), LS-1151
(shift 10) or Kasami-1023 (shift 5; every layout with more than four beacons, as LS-1151 has four codes),
five receiver points under the layout 0-1 m above the floor, tilted up to 15 deg in total (a quarter of the
scenarios level), every scenario at 10 dB and 50 dB. Every scenario lists the level methods ``aoa`` and
``ml-level`` too (the judges may list them on tilted receivers): a scenario's ``[receiver] attitude`` defaults
to "free" when a rotation tilts the receiver (lps.evaluation.scenario), and on a receiver not declared level
those methods answer ``no_fix`` ("level method on a receiver not declared level (attitude = free)", issue 14)
instead of a confident fix of the wrong model; on the level scenarios they solve and are judged.

The draws are uniform over those ranges; nothing in them was chosen after looking at a result. The files
are for judging the chain on scenarios nobody designed it on:
``bash deploy/check-trust.sh OUT OUTDIR/*.toml``.

Examples
--------
>>> import tempfile
>>> from lps.evaluation.scenario import load_scenario
>>> with tempfile.TemporaryDirectory() as d:
...     paths = write_scenarios(d, seed=3, count=2)
...     [load_scenario(p).name == p.stem for p in paths]
[True, True]
>>> import tomllib
>>> tomllib.loads(to_toml(draw_scenario(3, 0))) == draw_scenario(3, 0)
True
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["draw_scenario", "to_toml", "write_scenarios"]

#: Ranges of issue 14, "Show" (the held-out scenarios are "of the same kinds").
N_BEACONS = (4, 8)
CEILING_M = (2.5, 4.0)
RX_HEIGHT_M = (0.0, 1.0)
TILT_MAX_DEG = 15.0
MIN_SPACING_M = 0.5
N_POINTS = 5
METHODS_6DOF = ["ippe", "ml", "epnp", "rpnp", "sqpnp"]
METHODS_LEVEL = ["aoa", "ml-level"]


def _layout(rng: np.random.Generator, n: int, size_xy: np.ndarray) -> np.ndarray:
    """``n`` beacon (x, y) uniform in the room inset by 0.2 m, pairwise at least MIN_SPACING_M apart."""
    for _ in range(10000):
        xy = rng.uniform(0.2, size_xy - 0.2, size=(n, 2))
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(n) * 1e9
        if d.min() >= MIN_SPACING_M:
            return np.round(xy, 2)
    raise RuntimeError(f"could not place {n} beacons {MIN_SPACING_M} m apart in {size_xy} m")


def _inside_hull(p: np.ndarray, xy: np.ndarray) -> bool:
    from scipy.spatial import Delaunay

    return bool(Delaunay(xy).find_simplex(p) >= 0)


def draw_scenario(seed: int, index: int) -> dict:
    """The scenario ``index`` of the series ``seed`` as the toml's dictionary."""
    rng = np.random.default_rng([seed, index])
    n = int(rng.integers(N_BEACONS[0], N_BEACONS[1] + 1))
    family = "kasami" if n > 4 or rng.random() < 0.5 else "ls"
    ceiling = float(np.round(rng.uniform(*CEILING_M), 1))
    mixed = bool(rng.random() < 0.25)
    # a room of 2-3.5 m sides with about 1.3 m^2 per beacon
    size_xy = np.round(np.clip(np.sqrt(1.3 * n) * rng.uniform(0.8, 1.25, 2), 2.0, 3.5), 1)
    xy = _layout(rng, n, size_xy)
    z = np.full(n, ceiling)
    if mixed:
        z = np.round(ceiling - rng.uniform(0.0, 0.6, n), 1)
        z = np.maximum(z, CEILING_M[0])
        mixed = bool(z.min() < z.max())          # all clipped to the lowest ceiling: a flat one after all
    # receivers under the layout (inside the beacons' convex hull)
    pts = []
    while len(pts) < N_POINTS:
        p = rng.uniform(xy.min(0), xy.max(0))
        if _inside_hull(p, xy):
            pts.append([float(np.round(p[0], 2)), float(np.round(p[1], 2)),
                        float(np.round(rng.uniform(*RX_HEIGHT_M), 1))])
    level = bool(rng.random() < 0.25)
    if level:
        alpha, beta = [0.0], [0.0]
        methods = METHODS_LEVEL + ["ippe", "ml"]
    else:
        tilt = rng.uniform(5.0, TILT_MAX_DEG)                # total tilt of the most tilted pose
        phi = rng.uniform(0, 2 * np.pi)
        a, b = tilt * np.cos(phi), tilt * np.sin(phi)
        alpha = [0.0, float(np.round(a, 1))]
        beta = [float(np.round(b, 1))]
        methods = METHODS_LEVEL + list(METHODS_6DOF)     # no_fix on this "free" receiver (module docstring)
    gamma = [float(np.round(rng.uniform(0, 360), 0))]
    tilt_max = max(float(np.hypot(x, y)) for x in alpha for y in beta)
    code = ("kasami", 1023, 5) if family == "kasami" else ("ls", 1151, 10)
    height = f"{z.min():.1f}-{z.max():.1f}m-mixed" if mixed else f"{ceiling:.1f}m"
    name = (f"gen-s{seed}-{index}-{family}{n}-{height}"
            f"{'-level' if level else f'-tilt{tilt_max:.0f}'}")
    desc = (f"Random {'mixed-height ' if mixed else ''}{n}-beacon layout at {z.min():.1f}-{z.max():.1f} m, "
            f"{family.upper() if family == 'ls' else 'Kasami'}-{code[1]} shift {code[2]}, receivers "
            f"{min(p[2] for p in pts):.1f}-{max(p[2] for p in pts):.1f} m high, "
            f"{'level' if level else f'tilted up to {tilt_max:.0f} deg'}, SNR 10/50 dB "
            f"(deploy/gen_scenarios.py --seed {seed}, index {index})")
    room_z = float(max(z.max(), ceiling))
    return {
        "scenario": {"name": name, "description": desc, "kind": "montecarlo", "trials": 10, "seed": 1,
                     "methods": methods, "thesis": ""},
        "cell": {"id": "cell0", "family": code[0], "code_length": code[1], "shift_samples": code[2],
                 "carrier_hz": 25000.0, "sample_rate_hz": 250000.0, "periods_per_chip": 1,
                 "carrier_shape": "square",
                 "sync": {"period_s": 0.5, "burst_s": 0.001, "carrier_hz": 455000.0, "back_to_back": False},
                 "beacons": [{"id": f"B{i + 1}", "position_m": [float(xy[i, 0]), float(xy[i, 1]), float(z[i])],
                              "power_w": 1.5, "beam_angle_deg": 150.0, "light": "ir"} for i in range(n)]},
        "variants": [{"name": "snr10", "snr_db": 10.0}, {"name": "snr50", "snr_db": 50.0}],
        "receiver": {"snr_db": 10.0, "noise_model": "quadrant", "multipath": False, "agc": "settled",
                     "image_model": "auto",
                     "room": {"size_m": [float(size_xy[0]), float(size_xy[1]), room_z], "origin_m": [0.0, 0.0, 0.0]},
                     "intrinsics": {"h_ap_mm": 2.6, "side_mm": 2.75}},
        "points": {"labels": [f"P{i + 1}" for i in range(N_POINTS)], "xyz_m": pts},
        "rotations": {"alpha_deg": alpha, "beta_deg": beta, "gamma_deg": gamma},
    }


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(int(v))


def to_toml(d: dict) -> str:
    """The scenario dictionary in the layout of ``deploy/scenarios/beyond-*.toml`` (tables, then arrays of
    tables; inline arrays)."""
    out = []

    def table(name, t):
        out.append(f"[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, dict) and k in ("sync", "intrinsics"):
                subs.append((f"{name}.{k}", v))
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                subs.append((f"{name}.{k}", v))
            else:
                out.append(f"{k} = {_value(v)}")
        out.append("")
        for sub, v in subs:
            if isinstance(v, dict):
                table(sub, v)
            else:
                for item in v:
                    out.append(f"[[{sub}]]")
                    out.extend(f"{k} = {_value(x)}" for k, x in item.items())
                    out.append("")

    for k, v in d.items():
        if isinstance(v, list):
            for item in v:
                out.append(f"[[{k}]]")
                out.extend(f"{kk} = {_value(x)}" for kk, x in item.items())
                out.append("")
        else:
            table(k, v)
    return "\n".join(out)


def write_scenarios(outdir: str | Path, seed: int, count: int) -> list[Path]:
    """Write scenarios ``0 .. count-1`` of the series ``seed`` into ``outdir``; return their paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        d = draw_scenario(seed, i)
        p = outdir / f"{d['scenario']['name']}.toml"
        p.write_text(f"# {d['scenario']['description']}\n# Drawn at random, held out: not used to design the "
                     f"chain (issue 14).\n" + to_toml(d))
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("outdir", type=Path)
    ap.add_argument("--seed", type=int, default=1, help="series seed (default 1)")
    ap.add_argument("--count", type=int, default=8, help="scenarios to draw (default 8)")
    args = ap.parse_args(argv)
    for p in write_scenarios(args.outdir, args.seed, args.count):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
