"""The recorder under crashes and floods (services/recorder.py, lps.recording.policy, lps recover): a SIGKILL
loses at most ~flush_s and `lps recover` makes the cut file readable and indexed; a per-message size cap;
one flooding topic does not cost the other topics a message; raw frames at the configured rate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import start_service, stop, wait_alive

from lps.bus import keys
from lps.bus.session import open_peer
from lps.bus.typed import TypedPublisher, decode_sample
from lps.errors import ConfigError
from lps.msg import pb
from lps.recording.policy import FairQueue, RecorderOptions, RecordPolicy

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp_path, **recorder) -> Path:
    lines = [f'dir = "{tmp_path / "out"}"'] + [f"{k} = {json.dumps(v)}" for k, v in recorder.items()]
    cfg = tmp_path / "rec.toml"
    cfg.write_text('[deployment]\nname = "rechard"\nservices = ["recorder"]\n[recorder]\n' + "\n".join(lines) + "\n")
    return cfg


def _messages(path: Path) -> list[tuple[str, object]]:
    """(topic, decoded) of every message, with the *standard* seeking reader (index and summary needed)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        return [(ch.topic, msg) for _, ch, _, msg in reader.iter_decoded_messages(log_time_order=False)]


def _last_status(session, timeout_s=5.0) -> pb.ServiceStatus:
    got = []
    sub = session.declare_subscriber(keys.status("recorder", "main"),
                                     lambda s: got.append(decode_sample(s, pb.ServiceStatus).msg))
    deadline = time.monotonic() + timeout_s
    while len(got) < 2 and time.monotonic() < deadline:     # the second one is after what was sent
        time.sleep(0.05)
    sub.undeclare()
    assert got, "no recorder status"
    return got[-1]


@pytest.fixture
def recorder(router, tmp_path):
    procs = []

    def start(**options):
        proc = start_service("recorder", _config(tmp_path, **options), "main", tmp_path / "rec.log")
        procs.append(proc)
        assert wait_alive(router[0], "lps/v1/alive/recorder/main", proc=proc), (tmp_path / "rec.log").read_text()
        return proc

    yield start
    for p in procs:
        stop(p)


def test_sigkill_then_recover_loses_at_most_one_second(router, recorder, tmp_path):
    session, endpoint = router
    proc = recorder()                               # defaults: 256 kB chunks, flush_s 0.5
    peer = open_peer(connect=[endpoint])
    pub = TypedPublisher(peer, "lps/v1/rx/rx0/fix/ml", pb.Fix, "test/pub")
    assert pub.wait_for_subscribers(10)
    t_end = time.monotonic() + 4.0
    while time.monotonic() < t_end:                 # 50 Hz of small messages: 256 kB chunks would take minutes
        pub.put(pb.Fix(method="ml", reason="x" * 100))
        time.sleep(0.02)
    t_kill = time.time_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    peer.close()
    cut = next((tmp_path / "out").glob("*.mcap"))
    from mcap.reader import make_reader

    with pytest.raises(Exception):                  # what the standard reader says of a cut file
        with open(cut, "rb") as fh:
            list(make_reader(fh).iter_messages())
    out = tmp_path / "recovered.mcap"
    res = subprocess.run([sys.executable, "-m", "lps", "recover", str(cut), "-o", str(out), "--json"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["truncated"] and info["output"] == str(out)
    msgs = _messages(out)                            # the standard reader, indexed file
    seqs = [m.header.topic_seq for t, m in msgs if t == "lps/v1/rx/rx0/fix/ml"]
    assert seqs == list(range(len(seqs)))            # a prefix of what was sent, nothing skipped
    lost_s = (t_kill - info["last_log_time_ns"]) / 1e9
    print(f"SIGKILL after {pub.seq} messages: {len(seqs)} recovered, last {lost_s:.2f} s before the kill lost")
    assert lost_s <= 1.0
    assert len(seqs) >= pub.seq - 60                 # <= 1 s at 50 Hz (+ what was in flight)
    again = subprocess.run([sys.executable, "-m", "lps", "recover", str(out), "-o", str(tmp_path / "again.mcap"),
                            "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert json.loads(again.stdout)["truncated"] is False  # a complete file goes through unchanged in content


def test_message_size_cap_is_counted(router, recorder, tmp_path):
    session, endpoint = router
    proc = recorder(max_message_kb=64)
    peer = open_peer(connect=[endpoint])
    pub = TypedPublisher(peer, "lps/v1/rx/rx0/fix/ml", pb.Fix, "test/pub")
    assert pub.wait_for_subscribers(10)
    pub.put(pb.Fix(method="ml", reason="small"))
    pub.put(pb.Fix(method="ml", reason="x" * (70 << 20)))   # a 70 MB message
    pub.put(pb.Fix(method="ml", reason="small again"))
    time.sleep(1.5)
    status = _last_status(session)
    peer.close()
    assert status.error_counts["oversize"] == 1
    assert status.error_counts["oversize:lps/v1/rx/rx0/fix/ml"] == 1
    assert stop(proc) == 0
    got = [m.reason for t, m in _messages(next((tmp_path / "out").glob("*.mcap"))) if t.endswith("fix/ml")]
    assert got == ["small", "small again"]


def test_a_flooding_topic_costs_the_others_nothing(router, recorder, tmp_path):
    """10k forged Fixes as fast as they go on one topic, genuine traffic on others: every genuine message
    recorded; what was dropped was the flood's, counted on its topic."""
    session, endpoint = router
    proc = recorder(queue_size=64)
    peer = open_peer(connect=[endpoint])
    flood = TypedPublisher(peer, "lps/v1/rx/evil/fix/ml", pb.Fix, "forger")
    genuine = [TypedPublisher(peer, f"lps/v1/rx/rx{i}/fix/ml", pb.Fix, f"pose/rx{i}") for i in range(3)]
    assert flood.wait_for_subscribers(10) and all(p.wait_for_subscribers(10) for p in genuine)
    n_genuine = 100

    def flooder():
        for _ in range(10_000):
            flood.put(pb.Fix(method="ml", reason="f" * 2000))

    th = threading.Thread(target=flooder)
    th.start()
    for _ in range(n_genuine):
        for p in genuine:
            p.put(pb.Fix(method="ml", reason="genuine"))
        time.sleep(0.01)
    th.join()
    time.sleep(2.0)
    status = _last_status(session)
    peer.close()
    assert stop(proc) == 0
    msgs = _messages(next((tmp_path / "out").glob("*.mcap")))
    counts = {}
    for t, _ in msgs:
        counts[t] = counts.get(t, 0) + 1
    dropped = status.error_counts["dropped"]
    print(f"flood: {counts.get('lps/v1/rx/evil/fix/ml', 0)} of 10000 recorded, {dropped} dropped; "
          f"genuine {[counts.get(f'lps/v1/rx/rx{i}/fix/ml', 0) for i in range(3)]} of {n_genuine} each")
    for i in range(3):
        assert counts.get(f"lps/v1/rx/rx{i}/fix/ml", 0) == n_genuine
    assert counts.get("lps/v1/rx/evil/fix/ml", 0) + dropped == 10_000
    assert status.error_counts["dropped:lps/v1/rx/evil/fix/ml"] == dropped
    assert not any(k.startswith("dropped:") and "evil" not in k for k in status.error_counts)


def test_raw_frames_at_the_configured_rate(router, recorder, tmp_path):
    session, endpoint = router
    proc = recorder(raw_frames="every:3")
    peer = open_peer(connect=[endpoint])
    raws = [TypedPublisher(peer, keys.raw(f"rx{i}"), pb.RawFrame, f"acquisition/rx{i}") for i in range(2)]
    fix = TypedPublisher(peer, "lps/v1/rx/rx0/fix/ml", pb.Fix, "pose/rx0")
    assert all(p.wait_for_subscribers(10) for p in [*raws, fix])
    for k in range(30):
        for p in raws:
            m = pb.RawFrame(n_channels=3, n_samples=4, samples=b"\0" * 24)
            m.frame.frame_seq = k
            p.put(m)
        fix.put(pb.Fix(method="ml"))
        time.sleep(0.005)
    time.sleep(1.0)
    status = _last_status(session)
    peer.close()
    assert stop(proc) == 0
    msgs = _messages(next((tmp_path / "out").glob("*.mcap")))
    for i in range(2):
        assert [m.frame.frame_seq for t, m in msgs if t == keys.raw(f"rx{i}")] == list(range(0, 30, 3))
    assert sum(1 for t, _ in msgs if t.endswith("fix/ml")) == 30
    assert status.gauges["decimated"] == 40
    assert status.error_counts.get("missed", 0) == 0     # decimation is not a loss


def test_recorder_options_and_policy():
    assert RecorderOptions.from_table({}).raw_every == 1
    assert RecorderOptions.from_table({"raw_frames": "every:5"}).raw_every == 5
    assert RecorderOptions.from_table({"raw_frames": "none"}).raw_every == 0
    for bad, key in (({"raw_frames": "every:0"}, "recorder.raw_frames"), ({"raw_frames": 3}, "recorder.raw_frames"),
                     ({"max_message_kb": -1}, "recorder.max_message_kb"), ({"flush_s": 0}, "recorder.flush_s"),
                     ({"chunk_kb": -1}, "recorder.chunk_kb"), ({"rotate_mb": -5}, "recorder.rotate_mb"),
                     ({"queue_size": 1.5}, "recorder.queue_size"), ({"bogus": 1}, "recorder.bogus"),
                     ({"compression": "gz"}, "recorder.compression")):
        with pytest.raises(ConfigError) as exc:
            RecorderOptions.from_table(bad)
        assert exc.value.key == key
    pol = RecordPolicy(raw_every=0, max_message_bytes=10)
    assert pol.admit("lps/v1/rx/a/raw", 5) == "decimated" and pol.admit("lps/v1/rx/a/fix/ml", 5) is None
    assert pol.admit("lps/v1/rx/a/fix/ml", 11) == "oversize"


def test_fair_queue_takes_topics_round_robin_and_drops_from_the_longest():
    q = FairQueue(6, key_of=lambda item: item[0])
    for i in range(5):
        q.put_nowait(("flood", i))
    q.put_nowait(("a", 0))
    q.put_nowait(("b", 0))                           # full: the flood's oldest goes
    assert q.dropped == {"flood": 1}
    out = [q.get_nowait() for _ in range(q.qsize())]
    assert out[:3] == [("flood", 1), ("a", 0), ("b", 0)]
    assert out[3:] == [("flood", 2), ("flood", 3), ("flood", 4)]


def test_recorder_take_serves_a_batch_taking_loop(tmp_path):
    """The recorder's intake also feeds a loop that takes items in batches (Service._take): fair order,
    at most TAKE_MAX per wake-up, and a stop request ends it."""
    from lps.bus.service import _STOP
    from lps.config import load_deployment
    from services.recorder import RecorderService

    class _Key:
        def __init__(self, k):
            self.key_expr = k

    svc = RecorderService(load_deployment(_config(tmp_path)), "main")
    svc._fair = FairQueue(1000, lambda it: "" if it is _STOP else it[0].key_expr)
    for i in range(300):
        svc._fair.put_nowait((_Key("flood"), None, None))
    svc._fair.put_nowait((_Key("genuine"), None, None))
    first = svc._take(0.1)
    assert len(first) == RecorderService.TAKE_MAX and all(len(it) == 3 for it in first)   # (sample, None, None)
    assert [it[0].key_expr for it in first[:2]] == ["flood", "genuine"]     # round-robin: not behind the flood
    svc.stop()
    rest = svc._take(0.1)
    assert rest[-1] is _STOP and len(rest) == 300 + 1 - RecorderService.TAKE_MAX + 1
    # the recorder's loop body: every item to _dispatch in order, the status checked, False at the stop
    seen = []
    svc._dispatch = lambda sample, _c, _h: seen.append(sample.key_expr)
    beats = []
    svc.heartbeat = lambda: beats.append(1)
    assert svc._dispatch_all(first) is True and seen == [it[0].key_expr for it in first]
    assert len(beats) == -(-len(first) // RecorderService.HEARTBEAT_EVERY)
    seen.clear()
    assert svc._dispatch_all(rest) is False and len(seen) == len(rest) - 1


def test_foxglove_pose_rate_limit_keeps_every_fix_status_change_and_trail_point():
    """``foxglove_rate_hz``: at most that many tf/odom/scene per second per receiver and method (by stamp);
    every status change still gives its log line and the ellipsoid deletion, every fix joins the trail,
    and the recording's own Fix messages are untouched (RecorderCore records every one)."""
    import tempfile

    import numpy as np

    from lps.recording.foxglove import FoxgloveDeriver
    from lps.recording.policy import RecorderCore
    from lps.recording.reader import RecordReader
    from lps.recording.writer import McapRecorder

    with pytest.raises(ConfigError, match="recorder.foxglove_rate_hz"):
        RecorderOptions.from_table({"foxglove_rate_hz": -1})
    assert RecorderOptions.from_table({"foxglove_rate_hz": 5}).foxglove_rate_hz == 5.0
    period_ns, rate_hz = 48_000_000, 5.0
    statuses = [pb.FIX_OK] * 30 + [pb.FIX_NO_FIX] * 3 + [pb.FIX_OK] * 10
    with tempfile.TemporaryDirectory() as d:
        rec = McapRecorder(path=Path(d) / "x.mcap")
        fox = FoxgloveDeriver(trail=100, trail_rate_hz=0.0, pose_rate_hz=rate_hz)
        core = RecorderCore(rec, RecordPolicy(), foxglove=fox)
        for i, status in enumerate(statuses):
            fix = pb.Fix(method="aoa", status=status)
            fix.frame.receiver_id, fix.frame.frame_seq, fix.frame.acq_time_ns = "rx0", i, (i + 1) * period_ns
            fix.header.topic_seq = i
            fix.position_m.x, fix.position_m.y = 1.0 + 0.01 * i, 1.0
            fix.covariance.extend(np.eye(6).ravel().tolist())
            assert core.record("lps/v1/rx/rx0/fix/aoa", "lps.v1.Fix", fix.SerializeToString(), None) is None
        rec.close()
        topics = [r.topic for r in RecordReader(Path(d) / "x.mcap").records()]
    # the rule, by stamp: sent when at least 1/rate after the last one sent (no-fix frames send nothing)
    expected, last = 0, None
    for i, status in enumerate(statuses):
        t = (i + 1) * period_ns
        if status == pb.FIX_OK and (last is None or t - last >= 1e9 / rate_hz):
            expected, last = expected + 1, t
    assert topics.count("lps/v1/rx/rx0/fix/aoa") == len(statuses)
    assert topics.count("foxglove/rx/rx0/tf/aoa") == expected == topics.count("foxglove/rx/rx0/odom/aoa")
    assert expected < len(statuses) / 3
    assert topics.count("foxglove/log") == 2                       # lost, then back: both logged
    assert topics.count("foxglove/rx/rx0/scene") == expected + 1   # + the deletion when the fix was lost
    assert topics.count("foxglove/rx/rx0/trail/aoa") == 40         # every fix with a pose: one trail cloud each
    assert fox.skipped == 40 - expected
