"""A standalone zenoh router for one host: ``python -m lps.bus.router [--config FILE] [--listen EP]``.

``lps up`` opens its own router; this one is for hosts that run services with ``lps service``
(systemd: deploy/systemd/lps-router.service).
"""

from __future__ import annotations

import argparse
import signal
import threading

from lps.bus.session import open_router


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.bus.router", description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None, help="router config (default deploy/zenoh/router.json5)")
    p.add_argument("--listen", default=None, help="endpoint, e.g. tcp/127.0.0.1:7447")
    args = p.parse_args(argv)
    session = open_router(args.config, listen=[args.listen] if args.listen else None)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"zenoh router {session.zid()} running; Ctrl-C to stop", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
