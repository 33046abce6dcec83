"""``lps secure init [DIR] [--config F] [--host-address A ...]``: create the bus' credentials.

A CA and one certificate per identity (every service instance of the deployment, this host's
router, the operator), ECDSA P-256, files mode 0600 in a folder mode 0700 holding a ``.gitignore``.
Nothing that exists is overwritten. ``lps up`` does the same on its first run, so this is needed
only to prepare a folder elsewhere (another host, systemd) or for a router on a LAN address.
"""

from __future__ import annotations

import argparse

from lps.config import load_deployment


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="lps secure", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    init = sub.add_parser("init", help="create the CA and the certificates the deployment needs")
    init.add_argument("dir", nargs="?", default=None, help="credentials folder (default [bus] credentials, "
                      "$LPS_CREDENTIALS or credentials/)")
    init.add_argument("--config", default=None, help="deployment TOML (default deploy/default.toml)")
    init.add_argument("--host-address", action="append", default=[],
                      help="an address (IP or DNS name) other hosts reach this host's router at (repeatable)")
    args = p.parse_args(argv)
    from pathlib import Path

    from lps.security import ensure_credentials

    dep = load_deployment(args.config)
    folder, created = ensure_credentials(dep, folder=Path(args.dir) if args.dir else None,
                                         extra_hosts=tuple(args.host_address))
    print(f"credentials in {folder}: " + (f"created {', '.join(created)}" if created else "all present"))
    return 0
