"""Deployment configuration files (TOML): loading, and the checks every service shares.

A deployment file has these top-level tables (each service reads its own; see deploy/default.toml):
``deployment``, ``bus``, ``cell``, ``receivers``, ``acquisition``, ``correlation``, ``image_points``,
``pose``, ``recorder``, ``viewer``, ``fusion``, ``ultrasonic``, ``centralized``, ``calibration``.
Unknown tables or keys are errors naming the key: a typo must not silently fall back to a default.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from lps.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO_ROOT / "deploy" / "default.toml"

TOP_LEVEL = {
    "deployment", "bus", "cell", "receivers", "acquisition", "correlation", "image_points", "pose",
    "recorder", "viewer", "fusion", "ultrasonic", "centralized", "calibration", "targets", "beacon_control",
    "privacy", "cells", "walls", "plan", "ros2",
}


@dataclass
class Deployment:
    path: Path
    data: dict[str, Any]
    services: list[tuple[str, str]] = field(default_factory=list)  # (service, instance) in start order

    def table(self, name: str) -> dict[str, Any]:
        value = self.data.get(name, {})
        if not isinstance(value, dict):
            raise ConfigError(name, "must be a table", str(self.path))
        return value

    @property
    def name(self) -> str:
        return str(self.table("deployment").get("name", self.path.stem))

    @property
    def receivers(self) -> list[str]:
        return list(self.table("receivers").keys())

    def resolve(self, value: str | Path) -> Path:
        """A path from the file, relative to the file's folder."""
        p = Path(value)
        return p if p.is_absolute() else (self.path.parent / p).resolve()


def take(table: dict[str, Any], key: str, kind, default=None, *, where: str, required: bool = False):
    """Read ``table[key]`` checking its type; ``where`` is the dotted path of the table."""
    if key not in table:
        if required:
            raise ConfigError(f"{where}.{key}", "is required")
        return default
    value = table[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise ConfigError(f"{where}.{key}", f"expected {names}, got {value!r}")
    return value


def reject_unknown(table: dict[str, Any], allowed: set[str] | frozenset[str], where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def read_toml(path: str | Path, key: str = "--config") -> dict[str, Any]:
    """Parse a TOML file; a missing file or bad TOML is a ConfigError (``key`` names the option that gave it)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(key, f"no such file: {path}")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("(file)", f"not valid TOML: {exc}", str(path)) from None


def load_deployment(path: str | Path | None = None) -> Deployment:
    path = Path(path) if path else DEFAULT_CONFIG
    data = read_toml(path)
    unknown = sorted(set(data) - TOP_LEVEL)
    if unknown:
        raise ConfigError(unknown[0], f"unknown table (known: {', '.join(sorted(TOP_LEVEL))})", str(path))
    dep = Deployment(path=path.resolve(), data=data)
    dep.services = _services(dep)
    return dep


def _services(dep: Deployment) -> list[tuple[str, str]]:
    """Start order: recorder and viewer first, then the chain from its end to its source, so that
    every subscriber exists before its publisher starts (nothing lost at start-up). The cell
configuration is a queryable, so beacon control can start before its users."""
    table = dep.table("deployment")
    listed = take(table, "services", list, None, where="deployment")
    if listed is not None:
        out = []
        for i, item in enumerate(listed):
            if not isinstance(item, str) or not item:
                raise ConfigError(f"deployment.services[{i}]", f"expected 'name' or 'name/instance', got {item!r}")
            name, _, inst = item.partition("/")
            out.append((name, inst or "main"))
        return out
    from lps.site.model import beacon_control_instance  # one per site ([[cells]]) or per [cell]

    out = [("recorder", "main"), ("viewer", "main"), ("beacon_control", beacon_control_instance(dep))]
    if take(dep.table("ros2"), "enabled", bool, False, where="ros2"):
        out.append(("ros2_bridge", "main"))   # opt-in (lps.ros2): a sink, started before the chain
    for svc in RECEIVER_STAGES:
        out += [(svc, inst) for inst in stage_instances(dep, svc)]
    return out


RECEIVER_STAGES = ("pose", "image_points", "correlation", "acquisition")   # start order: sinks first
LAYOUTS = ("stage", "per-receiver")


def stage_instances(dep: Deployment, service: str) -> list[str]:
    """Instances of a receiver stage. ``[deployment] layout = "stage"`` (default): ``replicas.<stage>``
    processes (default 1: ``main``; more: ``r0``, ``r1``, …) that share every receiver between them;
    ``"per-receiver"``: one process per receiver, named after it. A serial acquisition source is one
    board per process, so it is always per receiver."""
    table = dep.table("deployment")
    layout = take(table, "layout", str, "stage", where="deployment")
    if layout not in LAYOUTS:
        raise ConfigError("deployment.layout", f"expected one of {', '.join(LAYOUTS)}, got {layout!r}", str(dep.path))
    replicas = take(table, "replicas", dict, {}, where="deployment")
    for k, v in replicas.items():
        if k not in RECEIVER_STAGES:
            raise ConfigError(f"deployment.replicas.{k}", f"not a receiver stage ({', '.join(RECEIVER_STAGES)})",
                              str(dep.path))
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"deployment.replicas.{k}", f"expected a count >= 1, got {v!r}", str(dep.path))
    serial = service == "acquisition" and dep.table("acquisition").get("source", "sim") != "sim"
    if layout == "per-receiver" or serial:
        return list(dep.receivers)
    n = replicas.get(service, 1)
    groups = pose_groups(dep) if service == "pose" else None
    if groups is not None:
        if layout == "per-receiver" or n > 1:
            raise ConfigError("deployment.pose_groups", "pose groups serve every receiver each: not with "
                              "layout = \"per-receiver\" or replicas.pose > 1", str(dep.path))
        return list(groups)
    return ["main"] if n == 1 else [f"r{i}" for i in range(n)]


def pose_groups(dep: Deployment) -> dict[str, list[str]] | None:
    """``[deployment] pose_groups`` (issue 15): the ``[pose] methods`` split over pose processes, as
    {instance: methods} with instances ``g0``, ``g1``, … in the order given; each serves every receiver with
    its own methods. Every method of ``[pose] methods`` in exactly one group. None when not set."""
    groups = take(dep.table("deployment"), "pose_groups", list, None, where="deployment")
    if groups is None:
        return None
    methods = take(dict(dep.table("pose")), "methods", list, ["aoa", "ml-level", "ml"], where="pose")
    seen: dict[str, int] = {}
    for i, g in enumerate(groups):
        if not isinstance(g, list) or not g or not all(isinstance(m, str) for m in g):
            raise ConfigError(f"deployment.pose_groups[{i}]", f"expected a non-empty list of method names, got {g!r}",
                              str(dep.path))
        for m in g:
            if m not in methods:
                raise ConfigError(f"deployment.pose_groups[{i}]", f"{m!r} is not one of pose.methods {methods}",
                                  str(dep.path))
            if m in seen:
                raise ConfigError(f"deployment.pose_groups[{i}]", f"{m!r} is already in group {seen[m]}",
                                  str(dep.path))
            seen[m] = i
    missing = [m for m in methods if m not in seen]
    if missing:
        raise ConfigError("deployment.pose_groups", f"pose.methods {missing} are in no group", str(dep.path))
    return {f"g{i}": list(g) for i, g in enumerate(groups)}


def receiver_attitude(dep: Deployment, rx: str) -> str:
    """``[receivers.<rx>] attitude``: the receiver's declared mount (issue 14; :data:`lps.pose._result.ATTITUDES`),
    ``"level"`` (default: the thesis' receiver, kept level, alpha = beta = 0) or ``"free"`` (it may tilt: the
    level methods ``aoa``, ``ml-level`` and ``track-level`` answer ``no_fix`` on it, their covariances being a
    promise only for a level receiver). A receiver without a table is level. Anything else is a ConfigError
    naming the key."""
    from lps.pose._result import check_attitude

    rt = dep.table("receivers").get(rx)
    if not isinstance(rt, dict) or "attitude" not in rt:
        return "level"
    return check_attitude(rt["attitude"], f"receivers.{rx}.attitude", str(dep.path))
