"""Security of the bus: credentials (:mod:`.pki`), access control (:mod:`.acl`), ``lps secure``."""

from __future__ import annotations

from pathlib import Path

from lps.errors import ConfigError


def _hosts_of(endpoints: list[str]) -> tuple[str, ...]:
    """Subject alternative names for a router: loopback plus the addresses of its listen endpoints."""
    out = ["localhost", "127.0.0.1"]
    for ep in endpoints:
        addr = ep.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
        if addr and addr not in out and addr not in ("0.0.0.0", "::"):
            out.append(addr)
    return tuple(out)


def ensure_credentials(dep, services: list[tuple[str, str]] | None = None, folder: Path | None = None,
                       extra_hosts: tuple[str, ...] = ()) -> tuple[Path, list[str]]:
    """Create what is missing in the credentials folder for ``dep``: the CA, this host's router,
    one identity per service instance and the operator. Returns the folder and the names created."""
    from lps.bus.session import bus_security
    from lps.security import pki
    from lps.security.acl import OPERATOR

    sec = bus_security(dep)
    folder = Path(folder or sec.credentials)
    created = []
    if pki.ensure_ca(folder):
        created.append("ca")
    names = [sec.router_identity] + [pki.identity_name(s, i) for s, i in (services or dep.services)] + [OPERATOR]
    for name in names:
        hosts = _hosts_of(sec.listen) + tuple(extra_hosts) if name == sec.router_identity else ("localhost", "127.0.0.1")
        try:
            _, new = pki.ensure_identity(folder, name, hosts)
        except OSError as exc:
            raise ConfigError("bus.credentials", f"cannot write credentials in {folder}: {exc}") from None
        if new:
            created.append(name)
    return folder, created
