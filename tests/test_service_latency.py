"""The service shell's output latency (ServiceStatus gauges latency_p50_ms / latency_p99_ms) against the
exact percentiles of the latencies it was given."""

from pathlib import Path

import numpy as np
import pytest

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


def test_stage_shares_split_each_frames_latency_between_the_stages(tmp_path):
    """lps.launcher.latency.stage_shares: per frame, the increments between its consecutive publications add
    up to the fix latency; a stage whose message was not recorded (decimated raw frames) is merged into the
    next; the slowest 1 % of frames show the stage that made them slow."""
    from lps.launcher.latency import analyse
    from lps.recording.writer import McapRecorder

    rng = np.random.default_rng(3)
    f_s, n = 250e3, 11560
    dur_ns = round(n * 1e9 / f_s)
    path = tmp_path / "lat.mcap"
    want = []
    with McapRecorder(path=path) as w:
        for seq in range(400):
            acq = 1_000_000_000 + seq * 50_000_000
            inc = {"acquisition": rng.uniform(1, 4), "correlation": rng.uniform(3, 6),
                   "image_points": rng.uniform(0.5, 2), "pose": rng.uniform(5, 10) + (200.0 if seq % 50 == 7 else 0.0)}
            t = acq + dur_ns
            stamps = {}
            for hop, stage in (("raw", "acquisition"), ("peaks", "correlation"), ("image_points", "image_points"),
                               ("fix", "pose")):
                t += int(inc[stage] * 1e6)
                stamps[hop] = t
            want.append((inc, (t - acq) * 1e-6))
            msgs = [("raw", pb.RawFrame(n_channels=3, n_samples=n, sample_rate_hz=f_s)), ("peaks", pb.CorrelationPeaks()),
                    ("image_points", pb.ImagePoints()), ("fix/aoa", pb.Fix(method="aoa", status=pb.FIX_OK))]
            for hop, m in msgs:
                if hop == "raw" and seq % 10:          # raw frames decimated: merged below
                    continue
                m.frame.receiver_id, m.frame.frame_seq, m.frame.acq_time_ns = "rx0", seq, acq
                m.header.stamp_ns = stamps[hop.split("/")[0]]
                w.write_message(f"lps/v1/rx/rx0/{hop}", m)
            truth = pb.GroundTruth()
            truth.frame.receiver_id, truth.frame.frame_seq, truth.frame.acq_time_ns = "rx0", seq, acq
            w.write_message("lps/v1/rx/rx0/truth", truth)
    sh = analyse(path)["stage_shares"]["aoa"]
    assert sh["n"] == 400
    st = sh["stages"]
    assert st["frame"]["p50_ms"] == pytest.approx(dur_ns * 1e-6)
    assert st["acquisition"]["n"] == 40 and st["acquisition+correlation"]["n"] == 360
    assert 1.0 <= st["acquisition"]["p50_ms"] <= 4.0 and 4.0 <= st["acquisition+correlation"]["p50_ms"] <= 10.0
    assert 3.0 <= st["correlation"]["p50_ms"] <= 6.0
    top = sh["p99_frames"]                      # the 8 frames with +200 ms in pose are the slowest 1 %+
    parts = sum(v for k, v in top.items() if k != "total")
    assert parts == pytest.approx(top["total"], rel=1e-6)
    assert top["pose"] > 200.0 and top["correlation"] < 6.0
