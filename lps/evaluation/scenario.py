"""Scenario files for ``lps simulate`` (thesis §3.3, §4.3): loading and validation.

A scenario is a TOML file (see ``deploy/scenarios/thesis-*.toml``)::

    [scenario]
    name = "thesis-table-3.5"         # default: the file's stem
    description = "..."
    kind = "montecarlo"               # or "coverage" (Fig. 4.6, lps.qada.coverage)
    trials = 100                      # per point and rotation (``--trials`` overrides)
    seed = 1                          # (``--seed`` overrides)
    methods = ["aoa"]                 # lps.pose.METHODS and lps.pipeline.METHOD_VARIANTS (ml-level)
    thesis = "table-3.5"              # key of the thesis' numbers in lps.evaluation.report

    [cell]                            # exactly the [cell] table of deploy/default.toml
    ...
    [[variants]]                      # optional: each variant overrides [cell] fields; its results
    name = "kasami-255"               # appear as METHOD@NAME (e.g. "aoa@kasami-255")
    cell = { family = "kasami", code_length = 255, shift_samples = 5 }
    # a variant may also fix its own noise: snr_db = 20.0, noise_model = "sum" (then the
    # [receiver] noise_model list does not copy it)

    [receiver]                        # the simulated receiver and the estimator
    snr_db = 10.0                     # lps.world.simulator definition (SNR of v_sum per sample)
    noise_model = "quadrant"          # lps.world.simulator: "quadrant" (iid per quadrant), "sum" (noise
                                      # on v_sum only) or "thesis" (common noise referred to the whole
                                      # received signal: our reading of the thesis' SNR). A list, e.g.
                                      # ["quadrant", "sum"], runs every variant under each model: the first
                                      # keeps the variant's name, the others add a copy named
                                      # "<variant>+noise-<model>" ("noise-<model>" without variants), so the
                                      # series read "aoa" and "aoa@noise-sum" side by side
    multipath = false                 # first reflections of the room's walls
    agc = "settled"                   # "settled": gains fixed where the AGC settles (per point);
                                      # "run": the AGC runs frame after frame (trials not independent)
    image_model = "auto"              # lps.image_points model: auto | linear | nonlinear
    attitude = "level"                # the receiver's declared mount (lps.pose._result.ATTITUDES): "level"
                                      # or "free"; on "free" the level methods (aoa, ml-level, track-level)
                                      # answer no_fix. Default: "level" when every rotation has
                                      # alpha = beta = 0, else "free" (the scenario describes the mount)
    room = { size_m = [4.0, 4.0, 3.4], origin_m = [-1.0, -1.0, 0.0] }
    [receiver.intrinsics]             # the true receiver (lps.qada.geometry.Intrinsics fields)
    h_ap_mm = 2.6
    side_mm = 7.8
    [receiver.assumed_intrinsics]     # optional: what the estimator assumes (default: the true ones)
    [receiver.frontend]               # optional lps.acquisition.frontend.FrontEndOptions fields

    [points]                          # either a list ...
    z_m = 0.0
    labels = ["P1", "P2"]
    xy_m = [[1.0, 1.5], [1.3, 1.3]]   # or xyz_m = [[x, y, z], ...]
    [points.grid]                     # ... or a grid (labels "x=..,y=..")
    x_m = [0.0, 2.0, 0.25]            # start, stop (inclusive), step
    y_m = [0.0, 2.0, 0.25]

    [rotations]                       # every combination of the lists (degrees)
    gamma_deg = [5.0, 45.0]
    alpha_deg = [0.0]
    beta_deg = [0.0]

    [estimator]                       # optional
    beacon_sigma_m = 0.01             # Gaussian error on one beacon position known to the estimator
    beacon_index = 0                  # (drawn afresh in every trial)
    ratio = "peak"                    # correlation ratios at the peak lag (thesis) or "lobe" (least squares
                                      # over the main lobe, lps.correlation.peaks); a list, e.g.
                                      # ["peak", "lobe"], copies every variant as "<variant>+ratio-lobe"
    mai = "joint"                     # multiple-access interference cancelled (lps.correlation.peaks) or
                                      # "none" (the thesis' single-code reading); a list copies as "+mai-none"

    [coverage]                        # kind = "coverage" only (lps.qada.coverage.max_receiver_height)
    cases = [{ name = "a", side_mm = 7.8, criterion = "centre_ray" }, ...]
    x_m = [0.0, 2.0, 0.05]
    y_m = [0.0, 2.0, 0.05]
    beam_angle_deg = 150.0
    n_required = 4

Every mistake raises :class:`lps.errors.ConfigError` with the dotted key and what was expected.

Examples
--------
>>> s = scenario_from_dict({"cell": _example_cell(), "points": {"xy_m": [[1.0, 1.0]]}}, name="demo")
>>> s.name, len(s.points), s.rotations_deg, s.methods
('demo', 1, [(0.0, 0.0, 0.0)], ['aoa'])
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from lps.beacons.cell import CellConfig
from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics

__all__ = ["KINDS", "NOISE_PREFIX", "Point", "ReceiverSpec", "Scenario", "Variant", "load_scenario", "scenario_from_dict"]

KINDS = ("montecarlo", "coverage")
AGC_MODES = ("settled", "run")
NOISE_PREFIX = "noise-"           # variant names of the extra noise models: "noise-sum", "ls-1151+noise-sum"
_TOP = {"scenario", "cell", "variants", "receiver", "points", "rotations", "estimator", "coverage"}
_SCENARIO_KEYS = {"name", "description", "kind", "trials", "seed", "methods", "thesis"}
_RECEIVER_KEYS = {"snr_db", "noise_model", "multipath", "agc", "image_model", "room", "intrinsics",
                  "assumed_intrinsics", "frontend", "patch_size_m", "attitude"}
_COVERAGE_KEYS = {"cases", "x_m", "y_m", "beam_angle_deg", "n_required", "z_step_m"}
_CASE_KEYS = {"name", "side_mm", "h_ap_mm", "criterion", "z_t_m"}


@dataclass(frozen=True)
class Point:
    label: str
    position_m: tuple   # (x, y, z)


@dataclass
class Variant:
    """One cell configuration of the scenario (name "" when the scenario has no variants)."""

    name: str
    cell: CellConfig
    cell_table: dict
    noise_model: str | None = None    # lps.world.simulator noise model; None: the receiver's first one
    snr_db: float | None = None       # None: the receiver's snr_db
    ratio: str | None = None          # lps.correlation.peaks ratio reading; None: the scenario's
    mai: str | None = None            # lps.correlation.peaks MAI reading; None: the scenario's
    seed_of: int | None = None        # index of the variant whose seeds (frames) it reuses; None: its own


@dataclass
class ReceiverSpec:
    snr_db: float | None = 10.0
    noise_model: str = "quadrant"     # the first of [receiver] noise_model (module docstring)
    multipath: bool = False
    agc: str = "settled"
    image_model: str = "auto"
    room: dict | None = None
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    assumed_intrinsics: Intrinsics | None = None
    frontend: dict = field(default_factory=dict)
    patch_size_m: float | None = None
    attitude: str = "level"           # the declared mount ([receiver] attitude; default from the rotations)

    @property
    def estimator_intrinsics(self) -> Intrinsics:
        return self.assumed_intrinsics or self.intrinsics


@dataclass
class Scenario:
    name: str
    source: str
    kind: str
    description: str
    trials: int
    seed: int
    methods: list
    thesis: str
    variants: list
    receiver: ReceiverSpec
    points: list
    grid_shape: tuple | None          # (nx, ny) when the points are a full grid, x fastest
    rotations_deg: list               # [(alpha, beta, gamma)]
    beacon_sigma_m: float = 0.0
    beacon_index: int = 0
    coverage: dict | None = None
    raw: dict = field(default_factory=dict)
    ratio: str = "peak"               # lps.correlation.peaks ratio reading ([estimator] ratio)
    mai: str = "joint"                # lps.correlation.peaks MAI reading ([estimator] mai)

    def series(self, method: str, variant: Variant) -> str:
        """Result key of a method on a variant: ``aoa`` or ``aoa@kasami-255``."""
        return f"{method}@{variant.name}" if variant.name else method

    @property
    def n_tasks_trials(self) -> int:
        return len(self.variants) * len(self.points) * len(self.rotations_deg) * self.trials


def _err(key: str, msg: str, source: str | None):
    return ConfigError(key, msg, source)


def _table(d: dict, key: str, source, required=False) -> dict:
    v = d.get(key)
    if v is None:
        if required:
            raise _err(key, "missing table", source)
        return {}
    if not isinstance(v, dict):
        raise _err(key, f"expected a table, got {type(v).__name__} {v!r}", source)
    return v


def _unknown(d: dict, allowed: set, where: str, source) -> None:
    bad = sorted(set(d) - allowed)
    if bad:
        key = f"{where}.{bad[0]}" if where else bad[0]
        raise _err(key, f"unknown key (expected one of: {', '.join(sorted(allowed))})", source)


def _num(v, key, source, *, positive=False, integer=False, minimum=None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(key, f"expected a finite number, got {v!r}", source)
    if integer and (not isinstance(v, int)):
        raise _err(key, f"expected an integer, got {v!r}", source)
    if positive and v <= 0:
        raise _err(key, f"expected a number > 0, got {v!r}", source)
    if minimum is not None and v < minimum:
        raise _err(key, f"expected a number >= {minimum}, got {v!r}", source)
    return v


def _num_list(v, key, source, length=None, min_len=1) -> list:
    if not isinstance(v, list) or len(v) < min_len or (length is not None and len(v) != length):
        want = f"a list of {length} numbers" if length else f"a list of at least {min_len} number(s)"
        raise _err(key, f"expected {want}, got {v!r}", source)
    return [float(_num(x, f"{key}[{i}]", source)) for i, x in enumerate(v)]


def _range(v, key, source) -> np.ndarray:
    a, b, step = _num_list(v, key, source, length=3)
    if step <= 0 or b < a:
        raise _err(key, f"expected [start, stop, step] with stop >= start and step > 0, got {v!r}", source)
    n = int(math.floor((b - a) / step + 1e-9)) + 1
    return np.round(a + step * np.arange(n), 9)


def _bool(v, key, source) -> bool:
    if not isinstance(v, bool):
        raise _err(key, f"expected true or false, got {v!r}", source)
    return v


def _str(v, key, source, choices=None) -> str:
    if not isinstance(v, str) or not v:
        raise _err(key, f"expected a non-empty string, got {v!r}", source)
    if choices is not None and v not in choices:
        raise _err(key, f"expected one of {', '.join(choices)}, got {v!r}", source)
    return v


def _choice_list(v, key, source, choices, index_single: bool = True) -> list:
    """One of ``choices`` or a non-empty list of distinct ones, as a list; errors name ``key`` (``key[i]``
    for an element; a single value is ``key[0]`` unless ``index_single`` is False)."""
    items = [v] if isinstance(v, str) else v
    if not isinstance(items, list) or not items:
        raise _err(key, f"expected one of {', '.join(choices)} or a list of them, got {v!r}", source)
    for i, x in enumerate(items):
        _str(x, f"{key}[{i}]" if index_single or len(items) > 1 else key, source, choices)
    if len(set(items)) != len(items):
        raise _err(key, f"values must be unique, got {items!r}", source)
    return items


def _cell(table: dict, key: str, source) -> CellConfig:
    try:
        return CellConfig.from_dict(table)
    except ConfigError as exc:
        # CellConfig keys are "cell.x": rename to where the table came from
        k = exc.key if key == "cell" else exc.key.replace("cell", key, 1)
        raise _err(k, str(exc).split(": ", 1)[-1] if ": " in str(exc) else str(exc), source) from None


def _intrinsics(d, key, source) -> Intrinsics:
    if not isinstance(d, dict):
        raise _err(key, f"expected a table of Intrinsics fields, got {d!r}", source)
    try:
        return Intrinsics.from_dict(d, source, where=key)
    except TypeError as exc:
        raise _err(key, str(exc), source) from None


def _points(d: dict, source) -> tuple[list, tuple | None]:
    _unknown(d, {"z_m", "labels", "xy_m", "xyz_m", "grid"}, "points", source)
    z = float(_num(d.get("z_m", 0.0), "points.z_m", source))
    given = [k for k in ("xy_m", "xyz_m", "grid") if k in d]
    if len(given) != 1:
        raise _err("points", "expected exactly one of xy_m, xyz_m or a [points.grid] table"
                             f" (got {', '.join(given) or 'none'})", source)
    grid_shape = None
    if "grid" in d:
        g = _table(d, "grid", source)
        _unknown(g, {"x_m", "y_m"}, "points.grid", source)
        for k in ("x_m", "y_m"):
            if k not in g:
                raise _err(f"points.grid.{k}", "missing: expected [start, stop, step] in metres", source)
        xs, ys = _range(g["x_m"], "points.grid.x_m", source), _range(g["y_m"], "points.grid.y_m", source)
        pos = [(float(x), float(y), z) for y in ys for x in xs]
        labels = [f"x={x:g},y={y:g}" for (x, y, _) in pos]
        grid_shape = (len(xs), len(ys))
        if "labels" in d:
            raise _err("points.labels", "a grid names its points itself; remove labels", source)
    else:
        key = given[0]
        raw = d[key]
        if not isinstance(raw, list) or not raw:
            raise _err(f"points.{key}", "expected a non-empty list of points", source)
        n = 2 if key == "xy_m" else 3
        pos = []
        for i, p in enumerate(raw):
            v = _num_list(p, f"points.{key}[{i}]", source, length=n)
            pos.append((v[0], v[1], z) if n == 2 else tuple(v))
        labels = d.get("labels", [f"P{i + 1}" for i in range(len(pos))])
        if not isinstance(labels, list) or len(labels) != len(pos) or not all(isinstance(s, str) and s
                                                                              for s in labels):
            raise _err("points.labels", f"expected {len(pos)} non-empty strings (one per point), got {labels!r}",
                       source)
        if len(set(labels)) != len(labels):
            raise _err("points.labels", "labels must be unique", source)
    return [Point(lab, p) for lab, p in zip(labels, pos)], grid_shape


def _rotations(d: dict, source) -> list:
    _unknown(d, {"alpha_deg", "beta_deg", "gamma_deg"}, "rotations", source)
    lists = [_num_list(d.get(k, [0.0]), f"rotations.{k}", source) for k in ("alpha_deg", "beta_deg", "gamma_deg")]
    return [tuple(r) for r in itertools.product(*lists)]


def scenario_from_dict(data: dict, name: str | None = None, source: str | None = None) -> Scenario:
    """Validate a parsed scenario document (module docstring)."""
    from lps.image_points import MODELS
    from lps.pipeline import METHOD_VARIANTS
    from lps.pose import METHODS

    METHODS = (*METHODS, *METHOD_VARIANTS)     # constrained variants too (ml-level: alpha = beta = 0)

    if not isinstance(data, dict):
        raise _err("(file)", "expected a TOML document", source)
    _unknown(data, _TOP, "", source)
    sc = _table(data, "scenario", source)
    _unknown(sc, _SCENARIO_KEYS, "scenario", source)
    name = _str(sc.get("name", name or "scenario"), "scenario.name", source)
    kind = _str(sc.get("kind", "montecarlo"), "scenario.kind", source, KINDS)
    description = sc.get("description", "")
    if not isinstance(description, str):
        raise _err("scenario.description", f"expected a string, got {description!r}", source)
    trials = int(_num(sc.get("trials", 20), "scenario.trials", source, integer=True, minimum=1))
    seed = int(_num(sc.get("seed", 1), "scenario.seed", source, integer=True, minimum=0))
    methods = sc.get("methods", ["aoa"])
    if not isinstance(methods, list) or not methods:
        raise _err("scenario.methods", f"expected a non-empty list of methods ({', '.join(METHODS)}), "
                                       f"got {methods!r}", source)
    for i, m in enumerate(methods):
        _str(m, f"scenario.methods[{i}]", source, METHODS)
    if len(set(methods)) != len(methods):
        raise _err("scenario.methods", "methods must be unique", source)
    thesis = sc.get("thesis", "")
    if not isinstance(thesis, str):
        raise _err("scenario.thesis", f"expected a string, got {thesis!r}", source)

    if "cell" not in data:
        raise _err("cell", "missing table: copy the [cell] table of deploy/default.toml", source)
    cell_table = _table(data, "cell", source)
    variants = []
    raw_variants = data.get("variants")
    if raw_variants is None:
        variants.append(Variant("", _cell(cell_table, "cell", source), cell_table))
    else:
        if not isinstance(raw_variants, list) or not raw_variants:
            raise _err("variants", "expected a non-empty array of [[variants]] tables", source)
        for i, v in enumerate(raw_variants):
            where = f"variants[{i}]"
            if not isinstance(v, dict):
                raise _err(where, f"expected a table, got {v!r}", source)
            _unknown(v, {"name", "cell", "snr_db", "noise_model"}, where, source)
            vname = _str(v.get("name"), f"{where}.name", source)
            if any(c in vname for c in "/*$ @") or vname in [x.name for x in variants]:
                raise _err(f"{where}.name", f"must be unique and free of '/ * $ @' and spaces, got {vname!r}",
                           source)
            over = _table(v, "cell", source) if "cell" in v else {}
            if not isinstance(over, dict):
                raise _err(f"{where}.cell", "expected a table of [cell] fields", source)
            t = copy.deepcopy(cell_table)
            t.update(over)
            from lps.world.simulator import NOISE_MODELS

            v_model = (_str(v["noise_model"], f"{where}.noise_model", source, NOISE_MODELS)
                       if "noise_model" in v else None)
            v_snr = float(_num(v["snr_db"], f"{where}.snr_db", source)) if "snr_db" in v else None
            variants.append(Variant(vname, _cell(t, f"{where}.cell", source), t, v_model, v_snr))

    rc = _table(data, "receiver", source)
    _unknown(rc, _RECEIVER_KEYS, "receiver", source)
    snr = rc.get("snr_db", 10.0)
    if isinstance(snr, str) and snr == "absolute":
        snr = None
    elif snr is not None:
        snr = float(_num(snr, "receiver.snr_db", source))
    from lps.world.simulator import NOISE_MODELS

    models = _choice_list(rc.get("noise_model", "quadrant"), "receiver.noise_model", source, NOISE_MODELS)
    base = [v for v in variants if v.noise_model is None and v.snr_db is None]
    for m in models[1:]:        # every cell variant again under each further noise model (appended:
        for v in base:          # the first model's variants keep their indices, hence their seeds)
            variants.append(Variant(f"{v.name}+{NOISE_PREFIX}{m}" if v.name else f"{NOISE_PREFIX}{m}",
                                    v.cell, v.cell_table, m))
    if len({v.name for v in variants}) != len(variants):
        raise _err("receiver.noise_model", "a [[variants]] name collides with a noise-model variant name "
                                           f"({', '.join(v.name for v in variants)})", source)
    intr = _intrinsics(rc.get("intrinsics", {}), "receiver.intrinsics", source)
    assumed = (_intrinsics(rc["assumed_intrinsics"], "receiver.assumed_intrinsics", source)
               if "assumed_intrinsics" in rc else None)
    room = rc.get("room")
    if room is not None:
        from lps.world.room import Room

        if not isinstance(room, dict):
            raise _err("receiver.room", f"expected a table, got {room!r}", source)
        Room.from_dict(room, "receiver.room", source)
    frontend = rc.get("frontend", {})
    if not isinstance(frontend, dict):
        raise _err("receiver.frontend", f"expected a table, got {frontend!r}", source)
    from lps.acquisition.frontend import FrontEndOptions

    FrontEndOptions.from_dict(frontend, "receiver.frontend", source)
    attitude = None
    if "attitude" in rc:
        from lps.pose._result import check_attitude

        attitude = check_attitude(rc["attitude"], "receiver.attitude", source)
    patch = rc.get("patch_size_m")
    if patch is not None:
        patch = float(_num(patch, "receiver.patch_size_m", source, positive=True))
    receiver = ReceiverSpec(
        snr_db=snr,
        noise_model=models[0],
        multipath=_bool(rc.get("multipath", False), "receiver.multipath", source),
        agc=_str(rc.get("agc", "settled"), "receiver.agc", source, AGC_MODES),
        image_model=_str(rc.get("image_model", "auto"), "receiver.image_model", source, MODELS),
        room=room, intrinsics=intr, assumed_intrinsics=assumed, frontend=frontend, patch_size_m=patch)

    est = _table(data, "estimator", source)
    _unknown(est, {"beacon_sigma_m", "beacon_index", "ratio", "mai"}, "estimator", source)
    from lps.correlation.peaks import RATIOS

    ratios = _choice_list(est.get("ratio", "peak"), "estimator.ratio", source, RATIOS, index_single=False)
    ratio = ratios[0]
    base = list(variants)
    for r in ratios[1:]:        # every variant again with the other ratio reading, on the same frames
        for i, v in enumerate(base):
            variants.append(dataclasses.replace(v, name=f"{v.name}+ratio-{r}" if v.name else f"ratio-{r}",
                                                ratio=r, seed_of=i))
    if len({v.name for v in variants}) != len(variants):
        raise _err("estimator.ratio", "a variant name collides with a ratio variant name", source)
    from lps.correlation.peaks import MAI

    mais = _choice_list(est.get("mai", "joint"), "estimator.mai", source, MAI, index_single=False)
    base = list(variants)
    for m in mais[1:]:          # every variant again with the other MAI reading, on the same frames
        for i, v in enumerate(base):
            variants.append(dataclasses.replace(v, name=f"{v.name}+mai-{m}" if v.name else f"mai-{m}", mai=m,
                                                seed_of=i if v.seed_of is None else v.seed_of))
    if len({v.name for v in variants}) != len(variants):
        raise _err("estimator.mai", "a variant name collides with an MAI variant name", source)
    sigma = float(_num(est.get("beacon_sigma_m", 0.0), "estimator.beacon_sigma_m", source, minimum=0.0))
    n_b = len(variants[0].cell.beacons)
    b_idx = int(_num(est.get("beacon_index", 0), "estimator.beacon_index", source, integer=True, minimum=0))
    if b_idx >= n_b:
        raise _err("estimator.beacon_index", f"expected 0..{n_b - 1} (the cell has {n_b} beacons), got {b_idx}",
                   source)

    coverage = None
    if kind == "coverage":
        points, grid_shape, rotations = [], None, [(0.0, 0.0, 0.0)]
        cv = _table(data, "coverage", source, required=True)
        _unknown(cv, _COVERAGE_KEYS, "coverage", source)
        from lps.qada.coverage import CRITERIA

        cases = cv.get("cases")
        if not isinstance(cases, list) or not cases:
            raise _err("coverage.cases", "expected a non-empty array of {name, side_mm, criterion} tables", source)
        out_cases = []
        for i, c in enumerate(cases):
            where = f"coverage.cases[{i}]"
            if not isinstance(c, dict):
                raise _err(where, f"expected a table, got {c!r}", source)
            _unknown(c, _CASE_KEYS, where, source)
            out_cases.append({
                "name": _str(c.get("name", f"case{i}"), f"{where}.name", source),
                "side_mm": float(_num(c.get("side_mm", intr.side_mm), f"{where}.side_mm", source, positive=True)),
                "h_ap_mm": float(_num(c.get("h_ap_mm", intr.h_ap_mm), f"{where}.h_ap_mm", source, positive=True)),
                "criterion": _str(c.get("criterion", "all_quadrants"), f"{where}.criterion", source, CRITERIA),
                "z_t_m": _num_list(c.get("z_t_m", [float(variants[0].cell.beacon_positions_m()[0, 2])]),
                                   f"{where}.z_t_m", source)})
        coverage = {
            "cases": out_cases,
            "x_m": _range(cv.get("x_m", [0.0, 2.0, 0.05]), "coverage.x_m", source),
            "y_m": _range(cv.get("y_m", [0.0, 2.0, 0.05]), "coverage.y_m", source),
            "beam_angle_deg": float(_num(cv.get("beam_angle_deg", 150.0), "coverage.beam_angle_deg", source,
                                         positive=True)),
            "n_required": int(_num(cv.get("n_required", 4), "coverage.n_required", source, integer=True,
                                   minimum=1)),
            "z_step_m": float(_num(cv.get("z_step_m", 0.01), "coverage.z_step_m", source, positive=True)),
        }
    else:
        if "points" not in data:
            raise _err("points", "missing table: give [points] xy_m = [[x, y], ...] or a [points.grid]", source)
        points, grid_shape = _points(_table(data, "points", source), source)
        rotations = _rotations(_table(data, "rotations", source), source)
        top = min(float(v.cell.beacon_positions_m()[:, 2].min()) for v in variants)
        for i, p in enumerate(points):
            if p.position_m[2] >= top:
                raise _err("points", f"point {p.label} at z = {p.position_m[2]} m is not below the beacons "
                                     f"(lowest at {top} m)", source)
    if attitude is None:     # the mount the scenario describes: level when no rotation tilts the receiver
        attitude = "level" if all(a == 0.0 and b_ == 0.0 for a, b_, _ in rotations) else "free"
    receiver.attitude = attitude
    return Scenario(name=name, source=source or "", kind=kind, description=description, trials=trials, seed=seed,
                    methods=list(methods), thesis=thesis, variants=variants, receiver=receiver, points=points,
                    grid_shape=grid_shape, rotations_deg=rotations, beacon_sigma_m=sigma, beacon_index=b_idx, ratio=ratio,
                    mai=mais[0],
                    coverage=coverage, raw=data)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; ConfigError names the key that is wrong."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError("--scenario", f"no such file: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("(file)", f"not valid TOML: {exc}", str(p)) from None
    return scenario_from_dict(data, name=p.stem, source=str(p))


def _example_cell() -> dict[str, Any]:
    """The deploy/default.toml cell (for doctests)."""
    from lps.beacons import default_cell

    return default_cell().to_dict()
