"""What the service shell costs per message: CPU of receiving, decoding, checking and republishing.

A relay :class:`~lps.bus.service.Service` (the real shell: zenoh subscriber callback, queue, decode,
``lps.bus.limits``, sequence check, batch dispatch, stamped publish) takes ``CorrelationPeaks`` on
``lps/v1/rx/<rx>/peaks`` for ``receivers`` receivers and republishes each one as ``ImagePoints``,
with no core work in between. Everything runs in this process on a loopback router; the shell's cost
is the CPU of a run with the relay minus that of the same traffic without it (the sink then takes
the source's messages directly), divided by the messages relayed; the loop thread's own CPU
(``time.thread_time``) is the Python share of it, the rest zenoh's threads (receive, callback).

``python -m lps.bus.shell_bench [--messages N] [--receivers R] [--rate HZ]`` prints the figures.
They are CPU times of this process, so other load on the machine inflates them little (wall-clock
latencies, printed too, are inflated by it).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np

from lps.bus import keys
from lps.bus.service import Service
from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer, open_router
from lps.bus.typed import TypedPublisher, decode_sample
from lps.config import Deployment
from lps.msg import pb


def _peaks(rx: str, seq: int) -> pb.CorrelationPeaks:
    m = pb.CorrelationPeaks()
    m.frame.receiver_id, m.frame.frame_seq, m.frame.acq_time_ns = rx, seq, time.time_ns()
    for i in range(4):
        p = m.peaks.add(beacon_id=f"B{i + 1}", detected=True, p_x=0.1 * i, p_y=-0.1 * i)
        p.reason = ""
    return m


class _Relay(Service):
    name = "relay"

    def __init__(self, dep, receivers, session):
        super().__init__(dep, "main", session)
        self.rxs = receivers

    def setup(self) -> None:
        for rx in self.rxs:
            self.subscribe(keys.peaks(rx), pb.CorrelationPeaks, self.on_batch, realtime=True, batch=True)

    def on_batch(self, items) -> None:
        for msg, rec in items:
            rx = rec.key.split("/")[3]
            out = pb.ImagePoints()
            out.frame.CopyFrom(msg.frame)
            for p in msg.peaks:
                out.points.add(beacon_id=p.beacon_id, valid=p.detected, x_mm=p.p_x, y_mm=p.p_y)
            self.publish(self.pub_for(keys.image_points(rx), pb.ImagePoints), out)
            self.frames_out += 1


def run(messages: int = 2000, receivers: int = 4, rate_hz: float = 400.0) -> dict:
    """Both runs (without, then with the relay); the relay's CPU per message and its latency."""
    endpoint = loopback_endpoint(free_tcp_port())
    router = open_router(listen=[endpoint])
    src_s, sink_s, relay_s = (open_peer(connect=[endpoint]) for _ in range(3))
    rxs = [f"rx{i:02d}" for i in range(receivers)]
    src = {rx: TypedPublisher(src_s, keys.peaks(rx), pb.CorrelationPeaks, "bench/src") for rx in rxs}
    dep = Deployment(Path("shell-bench.toml"), {"deployment": {"name": "shell-bench"}})
    out = {"messages": messages, "receivers": receivers, "rate_hz": rate_hz}
    try:
        for relayed in (False, True):
            got: list[int] = []
            done = threading.Event()
            key = "lps/v1/rx/*/image_points" if relayed else "lps/v1/rx/*/peaks"

            def on_sample(s, _got=got, _done=done):
                r = decode_sample(s, None)
                _got.append(r.msg.header.stamp_ns - r.msg.frame.acq_time_ns)
                if len(_got) >= messages:
                    _done.set()

            sink = sink_s.declare_subscriber(key, on_sample)
            relay = None
            if relayed:
                relay = _Relay(dep, rxs, relay_s)
                relay._own_session = False
                loop_cpu = {}

                def loop(_r=relay, _c=loop_cpu):
                    c = time.thread_time()
                    _r.run()
                    _c["s"] = time.thread_time() - c

                th = threading.Thread(target=loop, daemon=True)
                th.start()
                deadline = time.monotonic() + 10
                while not all(p.has_subscribers() for p in src.values()) and time.monotonic() < deadline:
                    time.sleep(0.01)
            else:
                for p in src.values():
                    p.wait_for_subscribers(5.0)
            time.sleep(0.3)
            c0, w0 = time.process_time(), time.perf_counter()
            for k in range(messages):
                rx = rxs[k % receivers]
                src[rx].put(_peaks(rx, k // receivers))
                t_next = w0 + (k + 1) / rate_hz
                dt = t_next - time.perf_counter()
                if dt > 0:
                    time.sleep(dt)
            done.wait(10.0)
            cpu = time.process_time() - c0
            sink.undeclare()
            if relay is not None:
                relay.stop()
                th.join(10)
                out["late_dropped"] = relay.late_dropped
                # the loop thread's own CPU (decode, limits, sequence, handler, stamp, put): the Python share
                out["loop_thread_cpu_ms_per_message"] = loop_cpu.get("s", float("nan")) * 1e3 / messages
            lat = np.asarray(got, dtype=float) * 1e-6
            out["with_relay" if relayed else "direct"] = {
                "received": len(got), "cpu_ms_per_message": cpu * 1e3 / messages,
                "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
                "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None}
        out["shell_cpu_ms_per_message"] = (out["with_relay"]["cpu_ms_per_message"]
                                           - out["direct"]["cpu_ms_per_message"])
    finally:
        for s in (src_s, sink_s, relay_s, router):
            try:
                s.close()
            except Exception:
                pass
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.bus.shell_bench", description=__doc__.splitlines()[0])
    p.add_argument("--messages", type=int, default=2000)
    p.add_argument("--receivers", type=int, default=4)
    p.add_argument("--rate", type=float, default=400.0, help="messages per second from the source")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = run(a.messages, a.receivers, a.rate)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        d, w = r["direct"], r["with_relay"]
        print(f"{r['messages']} messages from {r['receivers']} receivers at {r['rate_hz']:.0f}/s")
        print(f"  direct       received {d['received']}  CPU {d['cpu_ms_per_message']:.3f} ms/message  "
              f"latency p50 {d['latency_p50_ms']:.2f} p99 {d['latency_p99_ms']:.2f} ms")
        print(f"  via a shell  received {w['received']}  CPU {w['cpu_ms_per_message']:.3f} ms/message  "
              f"latency p50 {w['latency_p50_ms']:.2f} p99 {w['latency_p99_ms']:.2f} ms  late_dropped {r['late_dropped']}")
        print(f"  shell: {r['shell_cpu_ms_per_message']:.3f} ms CPU per message relayed, of which the loop thread "
              f"(decode, limits, sequence check, handler, publish) {r['loop_thread_cpu_ms_per_message']:.3f} ms; the rest "
              "is zenoh's receive side")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
