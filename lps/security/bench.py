"""What the secured bus costs: round-trip latency and CPU of mTLS clients through the router's ACL
against plain TCP (clients through the router, and the former peer-to-peer links).

``python -m lps.security.bench [--n N] [--json]``: a router and two sessions in this process, on
loopback; A puts on ``ping``, B echoes on ``pong``, A times the round trip. Payloads: a Fix-sized
message (200 B) and a raw frame (3 × 11,510 int16 = 69 kB). CPU is this process' user + system
time per round trip (router and both ends included).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from lps.bus.session import free_tcp_port, loopback_endpoint, open_router, secure_client

SIZES = {"fix 200 B": 200, "raw frame 69 kB": 3 * 11510 * 2}


def _acl() -> dict:
    rule = {"id": "all", "messages": ["put", "declare_subscriber"], "flows": ["ingress", "egress"],
            "permission": "allow", "key_exprs": ["bench/**"]}
    return {"enabled": True, "default_permission": "deny", "rules": [rule],
            "subjects": [{"id": "a", "cert_common_names": ["bench.a", "bench.b"]}],
            "policies": [{"rules": ["all"], "subjects": ["a"]}]}


def _plain(mode: str, connect: str, listen: bool) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"] if listen else []))
    return c


def _round_trips(a: zenoh.Session, b: zenoh.Session, size: int, n: int) -> tuple[np.ndarray, float]:
    got = threading.Event()
    b.declare_subscriber("bench/ping", lambda s: b.put("bench/pong", s.payload))
    a.declare_subscriber("bench/pong", lambda s: got.set())
    payload = os.urandom(size)
    time.sleep(0.5)
    for _ in range(20):                       # warm-up (routes, TLS sessions)
        got.clear()
        a.put("bench/ping", payload)
        got.wait(2.0)
    out = []
    c0 = time.process_time()
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        a.put("bench/ping", payload)
        if not got.wait(2.0):
            raise RuntimeError("no echo within 2 s")
        out.append(time.perf_counter() - t0)
    return np.array(out), (time.process_time() - c0) / n


def run(n: int = 300) -> dict:
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        from lps.security import pki

        creds = Path(tmp)
        pki.ensure_ca(creds)
        for name in ("router.bench", "bench.a", "bench.b"):
            pki.ensure_identity(creds, name)
        for label in ("tcp peers (direct links)", "tcp clients via router", "mtls clients via router + ACL"):
            for size_label, size in SIZES.items():
                port = free_tcp_port()
                if label.startswith("mtls"):
                    ep = loopback_endpoint(port, tls=True)
                    router = open_router(listen=[ep], identity="router.bench", credentials=creds, acl=_acl())
                    a = zenoh.open(secure_client(_plain("client", ep, False), "bench.a", creds))
                    b = zenoh.open(secure_client(_plain("client", ep, False), "bench.b", creds))
                else:
                    ep = loopback_endpoint(port)
                    router = open_router(listen=[ep])
                    peers = label.startswith("tcp peers")
                    a = zenoh.open(_plain("peer" if peers else "client", ep, peers))
                    b = zenoh.open(_plain("peer" if peers else "client", ep, peers))
                try:
                    rtt, cpu = _round_trips(a, b, size, n)
                finally:
                    for s in (a, b, router):
                        s.close()
                results[f"{label} | {size_label}"] = {
                    "rtt_median_us": float(np.median(rtt) * 1e6), "rtt_p99_us": float(np.percentile(rtt, 99) * 1e6),
                    "cpu_per_round_trip_us": cpu * 1e6}
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.security.bench", description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    res = run(args.n)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:<55} RTT median {v['rtt_median_us']:8.0f} µs  p99 {v['rtt_p99_us']:8.0f} µs  "
                  f"CPU {v['cpu_per_round_trip_us']:6.0f} µs/round trip")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
