"""The service shell's output latency (ServiceStatus gauges latency_p50_ms / latency_p99_ms) against the
exact percentiles of the latencies it was given."""

from pathlib import Path

import numpy as np

from lps.bus.service import Service
from lps.config import Deployment
from lps.msg import pb


class _Pub:
    def __init__(self, cls):
        self.msg_cls = cls

    def put(self, msg):
        return b""


def test_output_latency_percentiles_within_half_a_percent():
    svc = Service(Deployment(Path("x.toml"), {}), "main", session=object())
    assert svc.output_latency_ms() is None
    rng = np.random.default_rng(0)
    lat_ms = np.concatenate([rng.lognormal(np.log(60.0), 0.7, 4000), [0.01, 2e6]])   # below and above the range
    fix, ev = _Pub(pb.Fix), _Pub(pb.Event)
    for d in lat_ms:
        m = pb.Fix()
        m.frame.acq_time_ns = 10**18
        m.header.stamp_ns = 10**18 + int(d * 1e6)
        svc.publish(fix, m)
        svc.publish(ev, pb.Event(text="not a frame output"))
    p50, p99, n = svc.output_latency_ms()
    assert n == lat_ms.size
    for got, want in ((p50, np.percentile(lat_ms, 50)), (p99, np.percentile(lat_ms, 99))):
        assert abs(got / want - 1.0) < 0.005


def test_histogram_is_bounded_and_exact_to_half_a_percent():
    from lps.bus.service import LatencyHistogram

    h = LatencyHistogram()
    assert h.percentiles_ms() is None
    for d_ms in (0.0, 0.05, 3.0, 3.0, 3.0, 1e9):           # below, inside and above the range: counted
        h.add_ns(int(d_ms * 1e6))
    p50, p99, n = h.percentiles_ms()
    assert n == 6 and abs(p50 / 3.0 - 1) < 0.005 and p99 > 1e7
