"""The whole deployment checked before anything starts: every table's keys, types and ranges.

:func:`validate_deployment` returns one line per mistake, each naming the dotted key
(``recorder.rotate_mb: must be > 0, got -5.0``); ``lps up`` prints them all and exits 2 before it
opens the bus, creates a recording folder or starts a process.

Two kinds of rules:

- the declarative :data:`SCHEMA` below (type, range, choices, non-empty lists) for the tables the
  services read with ``lps.config.take`` — the same keys their ``setup`` accepts, with the ranges the
  services assume but did not all check (a negative ``rotate_mb``, ``max_frames``, ``chunk_kb``,
  ``trace_rate_hz``; ``methods = []``);
- the project's own parsers of the structured tables, run up front and their ConfigError reported:
  ``[cell]`` (``CellConfig.from_dict(...).validate()``), each ``[receivers.<id>]`` of a simulated
  deployment (``SimulatedReceiver.from_config``) and its ``attitude`` (``lps.config.receiver_attitude``),
  ``[image_points] intrinsics``, pose method names.

Tables with open key sets (``[fusion]``, ``[ultrasonic]``: filter and system parameters) have their
shell's own keys checked here and the rest left to their parsers at service start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from lps.errors import ConfigError, LpsError

# SNR of the simulated receiver, dB: beyond +100 dB the noise is below the 12-bit ADC's quantisation
# (6.02·12 + 1.76 ≈ 74 dB); below -100 dB no code's processing gain (10·log10(4095 chips · 64
# samples/chip) ≈ 54 dB) brings a peak out of the noise. Outside that range a value is a typo.
SNR_DB_RANGE = (-100.0, 100.0)


@dataclass(frozen=True)
class Field:
    kind: type | tuple[type, ...]
    gt: float | None = None          # value > gt
    ge: float | None = None          # value >= ge
    le: float | None = None          # value <= le
    choices: tuple | None = None
    items: type | None = None        # list item type
    item_choices: tuple | None = None
    nonempty: bool = False
    unique: bool = False


def _port(**kw) -> Field:
    return Field(int, ge=0, le=65535, **kw)


_S = Field(str)
_POS = Field(float, gt=0.0)
_NONNEG = Field(float, ge=0.0)

SCHEMA: dict[str, dict[str, Field]] = {
    "deployment": {"name": _S, "services": Field(list, items=str, nonempty=True, unique=True),
                   "layout": Field(str, choices=("stage", "per-receiver")), "replicas": Field(dict),
                   "realtime_depth": Field(int, ge=1), "gather_ms": Field(float, ge=0.0, le=100.0),
                   "pose_groups": Field(list, nonempty=True)},
    "bus": {"zenoh_config": _S, "security": Field(str, choices=("mtls", "none")), "credentials": _S,
            "host": _S, "listen": Field(list, items=str, nonempty=True), "connect": Field(list, items=str),
            "remote_hosts": Field(list, items=str, unique=True)},
    "privacy": {"pose_leaves_host": Field(bool), "shared_keys": Field(list, items=str)},
    "acquisition": {"source": Field(str, choices=("sim", "serial")), "port": _S, "baudrate": Field(int, gt=0),
                    "start_wait_s": _NONNEG, "max_frames": Field(int, gt=0), "imu": Field(dict)},
    "correlation": {"trace_rate_hz": _POS, "search_halfwidth": Field(int, gt=0), "min_snr_db": Field(float),
                    "min_psr_db": Field(float), "ratio": Field(str), "lobe_halfwidth": Field(int, ge=0),
                    "mai": Field(str, choices=("joint", "none"))},
    "image_points": {"model": Field(str, choices=("auto", "linear", "nonlinear")), "calibration": _S,
                     "intrinsics": Field(dict)},
    "pose": {"methods": Field(list, items=str, nonempty=True, unique=True), "primary": _S, "h_ap_mm": _POS,
             "pose_rate_hz": _NONNEG},
    "recorder": {"dir": _S, "prefix": _S, "rotate_mb": _POS, "rotate_s": _POS, "chunk_kb": Field(float, gt=0.0, le=1 << 20),
                 "compression": Field(str, choices=("zstd", "lz4", "none")), "raw_frames": _S,
                 "max_message_kb": _POS, "flush_s": _POS, "queue_size": Field(int, gt=0),
                 "foxglove": Field(bool), "foxglove_trail": Field(int, ge=0), "foxglove_trail_rate_hz": _NONNEG,
                 "foxglove_rate_hz": _NONNEG},
    "viewer": {"trace_rate_hz": _POS, "web_port": _port(), "grpc_port": _port(),
               "mode": Field(str, choices=("none", "save", "web", "spawn"))},
    "beacon_control": {"mode": Field(str, choices=("sim", "serial")), "controllers": Field(dict), "timeout_s": _POS},
    "centralized": {"receivers": Field(list, items=str, nonempty=True, unique=True),
                    "methods": Field(list, items=str, nonempty=True, unique=True), "primary": _S,
                    "max_wait_s": _POS, "max_sigma_m": _POS},
    "ros2": {"enabled": Field(bool), "domain_id": Field(int, ge=0, le=232), "namespace": _S,
             "methods": Field(list, items=str, nonempty=True, unique=True), "tf": Field(bool), "tf_method": _S,
             "world_frame": _S, "node_name": _S, "depth": Field(int, ge=1),
             "rotation_covariance": Field(str, choices=("fixed_axes", "rpy"))},
}
# tables whose other keys belong to a parser (checked at service start)
OPEN = {
    "fusion": {"receiver": _S, "target": _S, "ir_method": _S, "pair_timeout_s": _POS, "tolerance_ms": _POS},
    "ultrasonic": {"time_base": Field(str, choices=("auto", "acquisition", "own")), "known_z": Field(bool),
                   "max_residual_m": _POS, "latency_s": _NONNEG, "max_catch_up": Field(int, ge=0)},
}
RECEIVER_SERVICES = ("acquisition", "correlation", "image_points", "pose", "ultrasonic")


def _type_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join({"str": "a string", "int": "an integer", "float": "a number", "bool": "true/false",
                        "list": "a list", "dict": "a table"}.get(k.__name__, k.__name__) for k in kinds)


def _is(value, kind) -> bool:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool):
        return bool in kinds
    if float in kinds and isinstance(value, int):
        return True
    return isinstance(value, kinds)


def check_field(key: str, value: Any, f: Field) -> str | None:
    """The mistake in ``value`` for rule ``f`` (a line naming ``key``), or None."""
    if not _is(value, f.kind):
        return f"{key}: expected {_type_name(f.kind)}, got {value!r}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if isinstance(value, float) and not math.isfinite(value):
            return f"{key}: must be finite, got {value!r}"
        if f.gt is not None and not value > f.gt:
            return f"{key}: must be > {f.gt:g}, got {value!r}"
        if f.ge is not None and not value >= f.ge:
            return f"{key}: must be >= {f.ge:g}, got {value!r}"
        if f.le is not None and not value <= f.le:
            return f"{key}: must be <= {f.le:g}, got {value!r}"
    if f.choices is not None and value not in f.choices:
        return f"{key}: expected one of {', '.join(map(str, f.choices))}, got {value!r}"
    if isinstance(value, list):
        if f.nonempty and not value:
            return f"{key}: must not be empty"
        for i, item in enumerate(value):
            if f.items is not None and not _is(item, f.items):
                return f"{key}[{i}]: expected {_type_name(f.items)}, got {item!r}"
            if f.item_choices is not None and item not in f.item_choices:
                return f"{key}[{i}]: expected one of {', '.join(f.item_choices)}, got {item!r}"
        if f.unique and len({repr(v) for v in value}) != len(value):
            return f"{key}: has duplicates {value!r}"
    return None


def check_table(name: str, table: Any, fields: dict[str, Field], open_keys: bool = False) -> list[str]:
    if not isinstance(table, dict):
        return [f"{name}: must be a table, got {table!r}"]
    out = []
    for key in table:
        if key not in fields and not open_keys:
            out.append(f"{name}.{key}: unknown key (allowed: {', '.join(sorted(fields))})")
    for key, f in fields.items():
        if key in table:
            line = check_field(f"{name}.{key}", table[key], f)
            if line:
                out.append(line)
    return out


def _catch(fn) -> list[str]:
    try:
        fn()
    except ConfigError as exc:
        text = str(exc)
        if exc.source and text.startswith(f"{exc.source}: "):
            text = text[len(exc.source) + 2:]
        return [text]
    except LpsError as exc:
        return [str(exc)]
    return []


def validate_deployment(dep) -> list[str]:
    """Every mistake of a loaded deployment, one line each with its dotted key (empty: valid)."""
    from lps.launcher.service_cli import SERVICES

    out: list[str] = []
    data = dep.data
    for name, fields in SCHEMA.items():
        if name in data:
            out += check_table(name, data[name], fields)
    for name, fields in OPEN.items():
        if name in data:
            out += check_table(name, data[name], fields, open_keys=True)
    services = dep.services
    for i, (svc, inst) in enumerate(services):
        if svc not in SERVICES:
            out.append(f"deployment.services[{i}]: unknown service {svc!r} (known: {', '.join(SERVICES)})")
    # the data flow needs what it consumes
    receivers = data.get("receivers")
    needs_rx = [s for s, _ in services if s in RECEIVER_SERVICES]
    implicit = not (isinstance(data.get("deployment"), dict) and "services" in data["deployment"])
    if (needs_rx or implicit) and (not isinstance(receivers, dict) or not receivers):
        which = ", ".join(sorted(set(needs_rx))) or "acquisition, correlation, image_points, pose"
        out.append(f"receivers: at least one [receivers.<id>] table is required (services {which} run per receiver)")
    elif isinstance(receivers, dict):
        from lps.bus.keys import check_id

        for rid in receivers:
            out += _catch(lambda rid=rid: check_id(f"receivers.{rid}", rid))
            rt = receivers[rid]
            if not isinstance(rt, dict):
                out.append(f"receivers.{rid}: must be a table, got {rt!r}")
                continue
            if "attitude" in rt:        # the declared mount (lps.config.receiver_attitude)
                from lps.pose._result import ATTITUDES

                if rt["attitude"] not in ATTITUDES:
                    out.append(f"receivers.{rid}.attitude: expected one of {', '.join(ATTITUDES)} (the receiver's "
                               f"declared mount: level methods need \"level\"), got {rt['attitude']!r}")
            snr = rt.get("snr_db")
            if isinstance(snr, (int, float)) and not isinstance(snr, bool):
                lo, hi = SNR_DB_RANGE
                if not (math.isfinite(snr) and lo <= snr <= hi):
                    out.append(f"receivers.{rid}.snr_db: must be within [{lo:g}, {hi:g}] dB, got {snr!r} "
                               "(lps.config_schema.SNR_DB_RANGE)")
    for i, (svc, inst) in enumerate(services):
        if svc in RECEIVER_SERVICES and svc != "ultrasonic" and isinstance(receivers, dict) and receivers \
                and inst not in receivers and not _is_stage_instance(dep, svc, inst):
            out.append(f"deployment.services[{i}]: {svc}/{inst}: no [receivers.{inst}] table")
    for table, key in (("bus", "zenoh_config"), ("image_points", "calibration")):
        t = data.get(table)
        if isinstance(t, dict) and isinstance(t.get(key), str) and not dep.resolve(t[key]).is_file():
            out.append(f"{table}.{key}: no such file: {dep.resolve(t[key])}")
    # the structured tables, by their own parsers
    cell = None
    if "cells" in data:            # a site (lps.site.model, docs/sites.md): its cells, walls and [plan]
        def _site():
            nonlocal cell
            from lps.site.model import site_from_deployment
            from lps.site.plan import PlanOptions

            PlanOptions.from_dict(data.get("plan"), str(dep.path))
            cell = site_from_deployment(dep).world_cell()
        out += _catch(_site)
    elif "cell" in data or any(s in ("beacon_control", "acquisition", "correlation", "pose") for s, _ in services):
        from lps.beacons.cell import CellConfig

        def _cell():
            nonlocal cell
            cell = CellConfig.from_dict(dep.table("cell"), source=str(dep.path)).validate(source=str(dep.path))
        out += _catch(_cell)
    pose = data.get("pose", {})
    if isinstance(pose, dict) and isinstance(pose.get("methods"), list):
        from lps.pipeline import method_spec

        for i, m in enumerate(pose["methods"]):
            if isinstance(m, str):
                out += [f"pose.methods[{i}]: " + (line.split(": ", 1)[1] if line.startswith("pose.methods:") else line)
                        for line in _catch(lambda m=m: method_spec(m))]
        primary = pose.get("primary")
        if isinstance(primary, str) and pose["methods"] and primary not in pose["methods"]:
            out.append(f"pose.primary: {primary!r} is not one of pose.methods {pose['methods']}")
    cen = data.get("centralized", {})
    if isinstance(cen, dict) and isinstance(cen.get("methods"), list):
        from lps.centralized import METHODS as CEN_METHODS

        for i, m in enumerate(cen["methods"]):
            if m not in CEN_METHODS:
                out.append(f"centralized.methods[{i}]: unknown method {m!r} (known: {', '.join(CEN_METHODS)})")
    ip = data.get("image_points", {})
    if isinstance(ip, dict) and isinstance(ip.get("intrinsics"), dict):
        from lps.qada.geometry import Intrinsics

        out += _catch(lambda: Intrinsics.from_dict(ip["intrinsics"], str(dep.path), where="image_points.intrinsics"))
    if "correlation" in data and isinstance(data["correlation"], dict) and "ratio" in data["correlation"]:
        from lps.correlation.peaks import check_ratio

        out += _catch(lambda: check_ratio(data["correlation"]["ratio"]))
    acq = data.get("acquisition", {})
    simulated = not isinstance(acq, dict) or acq.get("source", "sim") == "sim"
    if cell is not None and simulated and isinstance(receivers, dict):
        from lps.acquisition.sim_source import SimulatedReceiver

        served = [i for s, i in services if s == "acquisition"]
        for rid in [r for r in receivers if r in served or any(_is_stage_instance(dep, "acquisition", i) for i in served)]:
            if isinstance(receivers[rid], dict):
                out += _catch(lambda rid=rid: SimulatedReceiver.from_config(
                    receivers[rid], cell, receiver_id=rid, source=str(dep.path), targets=dep.table("targets")))
    rec = data.get("recorder")
    if isinstance(rec, dict) and "raw_frames" in rec:
        from lps.recording.policy import parse_raw_frames

        out += _catch(lambda: parse_raw_frames(rec["raw_frames"], source=str(dep.path)))
    if isinstance(data.get("deployment"), dict):
        from lps.config import RECEIVER_STAGES, stage_instances

        out += _catch(lambda: [stage_instances(dep, st) for st in RECEIVER_STAGES])
    return list(dict.fromkeys(out))   # one line per mistake, in file order


class DeploymentInvalid(LpsError):
    """A deployment with mistakes: the message holds one line per mistake (dotted key first)."""

    def __init__(self, path, lines: list[str]):
        self.lines = list(lines)
        n = len(lines)
        super().__init__(f"{path}: {n} mistake{'s' if n != 1 else ''}, nothing started:\n"
                         + "\n".join(f"  {line}" for line in lines))


def require_valid(dep) -> None:
    """Raise :class:`DeploymentInvalid` listing every mistake of ``dep``."""
    lines = validate_deployment(dep)
    if lines:
        raise DeploymentInvalid(dep.path, lines)


def _is_stage_instance(dep, service: str, instance: str) -> bool:
    """True for the instance of a stage process serving many receivers (``main``, ``r0``, ...)."""
    from lps.config import RECEIVER_STAGES, stage_instances

    if service not in RECEIVER_STAGES:
        return False
    try:
        return instance in stage_instances(dep, service)
    except Exception:   # a bad [deployment] table is reported on its own key
        return False
