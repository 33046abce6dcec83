"""Open zenoh sessions from the config files in ``deploy/zenoh``.

Defaults are loopback only with multicast scouting off. Two environment variables override the
endpoints without editing files (the launcher uses them to give each deployment its own port):
``LPS_ZENOH_CONNECT`` (comma-separated endpoints a peer connects to) and ``LPS_ZENOH_LISTEN``
(endpoints a router listens on).
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import zenoh

from lps.errors import ConfigError

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy"
PEER_CONFIG = DEPLOY_DIR / "zenoh" / "peer.json5"
ROUTER_CONFIG = DEPLOY_DIR / "zenoh" / "router.json5"


def _load(path: Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise ConfigError("bus.zenoh_config", f"cannot load zenoh config {path}: {exc}") from exc


def _endpoints(value: str) -> list[str]:
    eps = [e.strip() for e in value.split(",") if e.strip()]
    for e in eps:
        if "/" not in e:
            raise ConfigError("LPS_ZENOH_*", f"{e!r} is not a zenoh endpoint like tcp/127.0.0.1:7447")
    return eps


def peer_config(path: str | Path | None = None, connect: list[str] | None = None) -> zenoh.Config:
    cfg = _load(Path(path) if path else PEER_CONFIG)
    env = os.environ.get("LPS_ZENOH_CONNECT")
    eps = connect or (_endpoints(env) if env else None)
    if eps:
        cfg.insert_json5("connect/endpoints", json.dumps(eps))
    return cfg


def router_config(path: str | Path | None = None, listen: list[str] | None = None) -> zenoh.Config:
    cfg = _load(Path(path) if path else ROUTER_CONFIG)
    env = os.environ.get("LPS_ZENOH_LISTEN")
    eps = listen or (_endpoints(env) if env else None)
    if eps:
        cfg.insert_json5("listen/endpoints", json.dumps(eps))
    return cfg


def open_peer(path: str | Path | None = None, connect: list[str] | None = None) -> zenoh.Session:
    return zenoh.open(peer_config(path, connect))


def open_router(path: str | Path | None = None, listen: list[str] | None = None) -> zenoh.Session:
    return zenoh.open(router_config(path, listen))


def free_tcp_port() -> int:
    """A free loopback TCP port (for tests and for deployments that pick their own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"
