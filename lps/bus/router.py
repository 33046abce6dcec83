"""A standalone zenoh router for one host: ``python -m lps.bus.router [--deployment F] [--config FILE] [--listen EP]``.

``lps up`` opens its own router; this one is for hosts that run services with ``lps service``
(systemd: deploy/systemd/lps-router.service). With ``--deployment`` it holds that deployment's
security (mTLS with the host's router certificate, and the access control of every service the
deployment lists, :mod:`lps.security.acl`), exactly as ``lps up`` does; without it, a plain router.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from lps.bus.session import bus_security, open_deployment_router, open_router
from lps.errors import LpsError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.bus.router", description=__doc__.splitlines()[0])
    p.add_argument("--deployment", default=None, help="deployment TOML whose [bus] security and services "
                   "the router enforces")
    p.add_argument("--config", default=None, help="router config (default deploy/zenoh/router.json5)")
    p.add_argument("--listen", default=None, help="endpoint, e.g. tls/127.0.0.1:7447")
    args = p.parse_args(argv)
    try:
        if args.deployment:
            from lps.config import load_deployment
            from lps.config_schema import require_valid
            from lps.security import ensure_credentials

            dep = load_deployment(args.deployment)
            require_valid(dep)
            sec = bus_security(dep)
            listen = [args.listen] if args.listen else (sec.listen or ["tls/127.0.0.1:7447" if sec.enabled
                                                                       else "tcp/127.0.0.1:7447"])
            if sec.enabled:
                ensure_credentials(dep)
            else:
                print("WARNING: bus security is OFF ([bus] security = \"none\")", file=sys.stderr, flush=True)
            session = open_deployment_router(dep, listen, args.config)
        else:
            session = open_router(args.config, listen=[args.listen] if args.listen else None)
    except LpsError as exc:
        print(f"lps router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"zenoh router {session.zid()} running; Ctrl-C to stop", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
