"""Open zenoh sessions from the config files in ``deploy/zenoh``.

Defaults are loopback only with multicast scouting off. Two environment variables override the
endpoints without editing files (the launcher uses them to give each deployment its own port):
``LPS_ZENOH_CONNECT`` (comma-separated endpoints a peer connects to) and ``LPS_ZENOH_LISTEN``
(endpoints a router listens on).

Security (on by default, ``[bus] security = "mtls"``): a service opens a zenoh *client* session
(never a peer: every message passes the router, which holds the access control of
:mod:`lps.security.acl`) over TLS with its own certificate (:mod:`lps.security.pki`), the
identity ``<service>.<instance>``; :func:`open_service_session` does it from the deployment. The
credentials folder is ``$LPS_CREDENTIALS``, else ``[bus] credentials``, else ``credentials/`` at
the repository root. ``[bus] security = "none"`` (or ``LPS_BUS_SECURITY=none`` in the environment, as
the tests' plain router sets) keeps the open, peer-to-peer bus.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from lps.errors import ConfigError

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy"
PEER_CONFIG = DEPLOY_DIR / "zenoh" / "peer.json5"
ROUTER_CONFIG = DEPLOY_DIR / "zenoh" / "router.json5"


ZENOH_DEFAULT_SHM_POOL = 16 << 20     # zenoh 1.x: transport/shared_memory/transport_optimization/pool_size
SHM_POOL_BYTES = 8 << 20              # ours, unless the zenoh config file sets its own (see _shm_pool)


def _shm_pool(cfg: zenoh.Config, where: Path) -> zenoh.Config:
    """The shared-memory pool of the session's transport optimisation, smaller than zenoh's default.

    Zenoh puts every message above 3 kB (our raw frames, ~70 kB) into a shared-memory pool of the
    publishing session, 16 MiB by default; every process that receives them maps that pool, and as the
    pool cycles its pages count in each one's RSS: the router, correlation and recorder held ~65 MB of
    /dev/shm each in the 20-receiver fleet (issue 15: ~240 MB of its 1.6 GB summed RSS). 8 MiB holds
    ~120 raw frames, six sync ticks of 20 receivers; a message that finds the pool full goes over the
    link as an ordinary copy (zenoh's fallback), so nothing is lost, but that copy costs ~3x the CPU: with
    4 MiB (three ticks) a sink lagging a few ticks behind (the recorder runs nicer than the stages) kept
    the pool full, and two 30 s fleet runs took 59-68 s of CPU with 1051-1109 frames dropped by pose (the
    acquisition once 1.25 s behind), against 62 s and 332 with 8 MiB (peak RSS 1431 MB; 16 MiB: 1557). A config file that sets its own
    ``pool_size`` keeps it; ``LPS_ZENOH_SHM_POOL_MB`` overrides (0: no shared memory at all)."""
    env = os.environ.get("LPS_ZENOH_SHM_POOL_MB")
    try:
        size = SHM_POOL_BYTES if env is None else int(float(env) * (1 << 20))
    except ValueError:
        raise ConfigError("LPS_ZENOH_SHM_POOL_MB", f"must be a number of MiB, got {env!r}") from None
    try:
        current = json.loads(cfg.get_json("transport/shared_memory/transport_optimization/pool_size"))
    except (zenoh.ZError, ValueError):    # a zenoh without shared memory: nothing to size
        return cfg
    if env is None and current != ZENOH_DEFAULT_SHM_POOL:
        return cfg             # the file chose its own
    try:
        if size <= 0:
            cfg.insert_json5("transport/shared_memory/enabled", "false")
        else:
            cfg.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(size))
    except zenoh.ZError as exc:
        raise ConfigError("bus.zenoh_config", f"cannot size the shared-memory pool of {where}: {exc}") from exc
    return cfg


def _load(path: Path) -> zenoh.Config:
    try:
        cfg = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise ConfigError("bus.zenoh_config", f"cannot load zenoh config {path}: {exc}") from exc
    return _shm_pool(cfg, path)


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


SECURITY_MODES = ("mtls", "none")
DEFAULT_CREDENTIALS = DEPLOY_DIR.parent / "credentials"


@dataclass
class BusSecurity:
    """What ``[bus]`` and ``[privacy]`` say about authentication and access control."""

    mode: str = "mtls"
    credentials: Path = DEFAULT_CREDENTIALS
    host: str = "main"                                   # this host's router identity: router.<host>
    remote_hosts: list[str] = field(default_factory=list)   # other hosts' routers (ACL subjects)
    connect: list[str] = field(default_factory=list)        # endpoints of other hosts' routers
    listen: list[str] = field(default_factory=list)         # this router's endpoints (default: a free port)
    pose_leaves_host: bool = True
    shared_keys: list[str] = field(default_factory=list)

    @property
    def enabled(self) -> bool:
        return self.mode != "none"

    @property
    def router_identity(self) -> str:
        return f"router.{self.host}"


def bus_security(dep) -> BusSecurity:
    """Read ``[bus]`` and ``[privacy]`` of a deployment (types and choices are checked up front by
    :mod:`lps.config_schema`; this reads them)."""
    from lps.security.acl import PRIVATE_DEFAULT_SHARED

    bus = dep.table("bus")
    privacy = dep.table("privacy")
    env = os.environ.get("LPS_CREDENTIALS")
    cred = Path(env) if env else (dep.resolve(bus["credentials"]) if "credentials" in bus else DEFAULT_CREDENTIALS)
    mode = os.environ.get("LPS_BUS_SECURITY") or str(bus.get("security", "mtls"))   # env: test harnesses
    if mode not in SECURITY_MODES:
        raise ConfigError("bus.security", f"expected one of {', '.join(SECURITY_MODES)}, got {mode!r}")
    return BusSecurity(mode=mode, credentials=cred, host=str(bus.get("host", "main")),
                       remote_hosts=list(bus.get("remote_hosts", [])), connect=list(bus.get("connect", [])),
                       listen=list(bus.get("listen", [])),
                       pose_leaves_host=bool(privacy.get("pose_leaves_host", True)),
                       shared_keys=list(privacy.get("shared_keys", PRIVATE_DEFAULT_SHARED)))


def _tls_block(identity: str, credentials: Path, side: str | tuple[str, ...]) -> dict:
    from lps.security.pki import paths

    ident = paths(Path(credentials), identity)
    for f in (ident.ca, ident.cert, ident.key):
        if not f.is_file():
            raise ConfigError("bus.credentials", f"no {f.name} in {credentials} for identity {identity!r} "
                              f"(run `lps secure init {credentials}`, or `lps up`, which creates them)")
    out = {"root_ca_certificate": str(ident.ca), "enable_mtls": True}
    for sd in (side,) if isinstance(side, str) else side:
        out[f"{sd}_private_key"] = str(ident.key)
        out[f"{sd}_certificate"] = str(ident.cert)
    return out


def secure_client(cfg: zenoh.Config, identity: str, credentials: str | Path | None = None) -> zenoh.Config:
    """Turn a session config into a TLS *client* authenticated as ``identity`` (no listening, no
    gossip: everything it sends and receives passes the router's access control)."""
    cfg.insert_json5("mode", json.dumps("client"))
    try:   # a client holding a certificate never talks plain TCP: tcp/H:P becomes tls/H:P
        eps = json.loads(cfg.get_json("connect/endpoints"))
    except Exception:
        eps = []
    if isinstance(eps, list) and any(isinstance(e, str) and e.startswith("tcp/") for e in eps):
        cfg.insert_json5("connect/endpoints", json.dumps(["tls/" + e[4:] if e.startswith("tcp/") else e for e in eps]))
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/link/tls", json.dumps(_tls_block(identity, Path(credentials or DEFAULT_CREDENTIALS),
                                                                 "connect")))
    return cfg


def open_peer(path: str | Path | None = None, connect: list[str] | None = None, identity: str | None = None,
              credentials: str | Path | None = None) -> zenoh.Session:
    """A session that connects to the router. With ``identity``: an mTLS client holding that
    identity's certificate from ``credentials`` (default ``$LPS_CREDENTIALS`` or ``credentials/``)."""
    cfg = peer_config(path, connect)
    if identity is not None:
        secure_client(cfg, identity, credentials or os.environ.get("LPS_CREDENTIALS"))
    return zenoh.open(cfg)


def open_router(path: str | Path | None = None, listen: list[str] | None = None, *, identity: str | None = None,
                credentials: str | Path | None = None, acl: dict | None = None,
                connect: list[str] | None = None) -> zenoh.Session:
    """A router session. With ``identity``: its TLS listener (and its links to other routers) use
    that certificate and require the other side's (mTLS); ``acl`` is its ``access_control``."""
    cfg = router_config(path, listen)
    if identity is not None:
        cred = Path(credentials or os.environ.get("LPS_CREDENTIALS") or DEFAULT_CREDENTIALS)
        cfg.insert_json5("transport/link/tls", json.dumps(_tls_block(identity, cred, ("listen", "connect"))))
    if acl is not None:
        cfg.insert_json5("access_control", json.dumps(acl))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(cfg)


def open_service_session(dep, service: str, instance: str) -> zenoh.Session:
    """The session of one service process, with its own identity when the bus is secured."""
    bus = dep.table("bus")
    zc = dep.resolve(bus["zenoh_config"]) if bus.get("zenoh_config") else None
    sec = bus_security(dep)
    if not sec.enabled:
        import logging

        logging.getLogger("lps.bus").warning("%s/%s: bus security is off ([bus] security = \"none\"): no "
                                             "authentication, no access control", service, instance)
        return open_peer(zc)
    from lps.security.pki import identity_name

    return open_peer(zc, identity=identity_name(service, instance), credentials=sec.credentials)


def open_deployment_router(dep, listen: list[str], path: str | Path | None = None,
                           services: list[tuple[str, str]] | None = None) -> zenoh.Session:
    """The router ``lps up`` (or ``python -m lps.bus.router --config DEPLOYMENT``) opens for a
    deployment: with security on, mTLS on every link and the deployment's access control."""
    sec = bus_security(dep)
    if not sec.enabled:
        return open_router(path, listen=listen, connect=sec.connect or None)
    for ep in [*listen, *sec.connect]:
        if not ep.startswith("tls/"):
            raise ConfigError("bus.listen" if ep in listen else "bus.connect",
                              f"{ep!r}: the bus is secured (mTLS), endpoints must be tls/HOST:PORT "
                              "(or set [bus] security = \"none\")")
    from lps.security.acl import build_acl

    acl = build_acl(dep, services, remote_hosts=sec.remote_hosts, pose_leaves_host=sec.pose_leaves_host,
                    shared_keys=sec.shared_keys)
    return open_router(path, listen=listen, identity=sec.router_identity, credentials=sec.credentials, acl=acl,
                       connect=sec.connect or None)


def free_tcp_port() -> int:
    """A free loopback TCP port (for tests and for deployments that pick their own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int, tls: bool = False) -> str:
    return f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
