"""The ultrasonic and fusion services as real processes on the bus: the fusion service's gate
rejects wild IR and US fixes injected by the test and counts them in its status gauges; the
ultrasonic service publishes US fixes (and truth) on its own time base, or locked onto the optical
acquisition's frames (the same frame_seq and acq_time_ns)."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
from conftest import start_service, stop, wait_alive

from lps.bus import keys
from lps.bus.typed import TypedPublisher, decode_sample
from lps.msg import pb

ROOT = Path(__file__).resolve().parents[1]
PEER = ROOT / "deploy" / "zenoh" / "peer.json5"


def _deployment(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "dep.toml"
    p.write_text(f'[deployment]\nname = "test"\n\n[bus]\nzenoh_config = "{PEER}"\n\n' + body)
    return p


def _collect(session, key, cls, into):
    return session.declare_subscriber(key, lambda s: into.append(decode_sample(s, cls).msg))


def _wait(cond, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _fix(method, k, t_ns, xy, z=0.0, ok=True):
    m = pb.Fix(method=method, status=pb.FIX_OK if ok else pb.FIX_NO_FIX)
    m.frame.receiver_id, m.frame.frame_seq, m.frame.acq_time_ns = "rx0", k, t_ns
    if ok:
        m.position_m.x, m.position_m.y, m.position_m.z = float(xy[0]), float(xy[1]), z
    return m


def test_fusion_service_rejects_and_counts_wild_fixes(router, tmp_path):
    session, _ = router
    cfg = _deployment(tmp_path, """
[receivers.rx0]
position_m = [1.0, 1.0, 0.0]

[fusion]
ir_method = "ml-level"
preset = "thesis"
pair_timeout_s = 0.5
""")
    fused, statuses, events = [], [], []
    subs = [_collect(session, keys.fused("rx0"), pb.FusedFix, fused),
            _collect(session, keys.status("fusion", "rx0"), pb.ServiceStatus, statuses),
            _collect(session, keys.events("fusion", "rx0"), pb.Event, events)]
    ir_pub = TypedPublisher(session, keys.fix("rx0", "ml-level"), pb.Fix, "test/ir")
    us_pub = TypedPublisher(session, keys.us_fix("rx0"), pb.Fix, "test/us")
    proc = start_service("fusion", cfg, "rx0", tmp_path / "fusion.log")
    wild = {6: "ir", 10: "us", 15: "ir", 19: "us"}
    n = 24
    try:
        assert wait_alive(session, timeout_s=60, key=keys.alive("fusion", "rx0"), proc=proc), (tmp_path / "fusion.log").read_text()
        assert ir_pub.wait_for_subscribers(10) and us_pub.wait_for_subscribers(10)
        rng = np.random.default_rng(4)
        t0 = 1_700_000_000_000_000_000
        for k in range(n):
            truth = np.array([0.5 + 0.15 * 0.5 * k, 1.0])
            ir = truth + rng.normal(0, 0.02, 2)
            us = truth + rng.normal(0, 0.01, 2)
            if wild.get(k) == "ir":
                ir = ir + [1.5, -1.0]
            if wild.get(k) == "us":
                us = us + [-0.8, 1.2]
            t_ns = t0 + k * 500_000_000
            us_pub.put(_fix("us", k, t_ns, us))
            ir_pub.put(_fix("ml-level", k, t_ns, ir, ok=(k != 3)))  # frame 3: the IR chain had no fix
            time.sleep(0.02)
        # both wild in one epoch: the thesis' fallback resets to the mean of the last four solutions
        assert _wait(lambda: len(fused) >= n), (tmp_path / "fusion.log").read_text()
        last4 = np.mean([[m.position_m.x, m.position_m.y] for m in sorted(fused, key=lambda m: m.frame.frame_seq)[-4:]],
                        axis=0)
        us_pub.put(_fix("us", n, t0 + n * 500_000_000, [-1.0, 0.0]))
        ir_pub.put(_fix("ml-level", n, t0 + n * 500_000_000, [3.5, 3.0]))
        # a late IR fix for an epoch already fused is dropped
        ir_pub.put(_fix("ml-level", 2, t0 + 2 * 500_000_000, [0.6, 1.0]))
        assert _wait(lambda: len(fused) >= n + 1), (tmp_path / "fusion.log").read_text()
        assert _wait(lambda: statuses and statuses[-1].gauges["epochs"] >= n + 1 and statuses[-1].gauges["late"] >= 1)
    finally:
        stop(proc)
        for s in subs:
            s.undeclare()
    by_seq = {m.frame.frame_seq: m for m in fused}
    assert sorted(by_seq) == list(range(n + 1))
    reset = by_seq.pop(n)
    assert sorted(reset.inputs_rejected) == ["ir", "us"] and "mean of the last 4" in reset.reason
    assert np.allclose([reset.position_m.x, reset.position_m.y], last4, atol=1e-9)
    for k, name in wild.items():
        m = by_seq[k]
        assert list(m.inputs_rejected) == [name] and m.status == pb.FIX_OK, (k, m)
        assert list(m.inputs_used) == [n for n in ("ir", "us") if n != name]
    assert list(by_seq[3].inputs_used) == ["us"]                     # IR missing that epoch
    for k, m in by_seq.items():
        truth = np.array([0.5 + 0.15 * 0.5 * k, 1.0])
        assert np.hypot(m.position_m.x - truth[0], m.position_m.y - truth[1]) < 0.1
        assert len(m.covariance) == 9 and m.covariance[0] > 0
        assert m.frame.acq_time_ns == 1_700_000_000_000_000_000 + k * 500_000_000
    g = statuses[-1].gauges
    assert g["ir_rejected"] == 3 and g["us_rejected"] == 3
    assert g["ir_missing"] == 1 and g["us_missing"] == 0
    assert g["ir_accepted"] == n - 3 and g["us_accepted"] == n - 2
    assert g["late"] == 1 and g["resets"] == 1 and g["unpaired"] == 0
    rejected = [e for e in events if "as an outlier" in e.text]
    assert len(rejected) == 5 and all(e.level == pb.EVENT_WARNING for e in rejected)
    assert any("filter reset" in e.text for e in events)


def test_ultrasonic_service_on_its_own_time_base_publishes_fixes_and_truth(router, tmp_path):
    session, _ = router
    cfg = _deployment(tmp_path, """
[receivers.rx0]
trajectory = { kind = "robot", path = "inner", height_m = 0.0 }

[ultrasonic]
time_base = "own"
seed = 2
""")
    fixes, truths, statuses = [], [], []
    subs = [_collect(session, keys.us_fix("rx0"), pb.Fix, fixes),
            _collect(session, keys.truth("rx0"), pb.GroundTruth, truths),
            _collect(session, keys.status("ultrasonic", "rx0"), pb.ServiceStatus, statuses)]
    proc = start_service("ultrasonic", cfg, "rx0", tmp_path / "us.log")
    try:
        assert wait_alive(session, timeout_s=60, key=keys.alive("ultrasonic", "rx0"), proc=proc), (tmp_path / "us.log").read_text()
        assert _wait(lambda: len(fixes) >= 6 and len(truths) >= 6), (tmp_path / "us.log").read_text()
    finally:
        stop(proc)
        for s in subs:
            s.undeclare()
    seqs = [m.frame.frame_seq for m in fixes]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    dt = [(b.frame.acq_time_ns - a.frame.acq_time_ns) for a, b in itertools.pairwise(fixes)]
    assert all(d == 500_000_000 for d in dt)                              # the 0.5 s sync period
    by_seq = {t.frame.frame_seq: t for t in truths}
    ok = [m for m in fixes if m.status == pb.FIX_OK]
    assert len(ok) >= 4 and all(m.method == "us" and len(m.covariance) == 36 for m in ok)
    for m in ok:
        t = by_seq[m.frame.frame_seq]
        assert t.frame.acq_time_ns == m.frame.acq_time_ns
        assert np.hypot(m.position_m.x - t.position_m.x, m.position_m.y - t.position_m.y) < 0.1
    assert abs(truths[0].position_m.x - 1.0) < 0.2 and truths[0].position_m.z == 0.0   # the inner path's start
    assert statuses and statuses[-1].gauges["own_time_base"] == 1.0


def test_ultrasonic_service_locks_onto_the_acquisition_frames(router, tmp_path):
    session, _ = router
    cfg = _deployment(tmp_path, """
[receivers.rx0]
trajectory = { kind = "robot", path = "outer", height_m = 0.0 }

[ultrasonic]
time_base = "acquisition"
""")
    fixes, events = [], []
    subs = [_collect(session, keys.us_fix("rx0"), pb.Fix, fixes),
            _collect(session, keys.events("ultrasonic", "rx0"), pb.Event, events)]
    truth_pub = TypedPublisher(session, keys.truth("rx0"), pb.GroundTruth, "test/acquisition")
    proc = start_service("ultrasonic", cfg, "rx0", tmp_path / "us.log")
    # The "acquisition" started 7 frames ago; its frame k is at start + k * 0.5 s.
    start = time.time_ns() - 7 * 500_000_000 - 100_000_000
    try:
        assert wait_alive(session, timeout_s=60, key=keys.alive("ultrasonic", "rx0"), proc=proc), (tmp_path / "us.log").read_text()
        assert truth_pub.wait_for_subscribers(10)
        time.sleep(1.0)
        assert not fixes                                  # nothing before it knows the time base
        k_now = (time.time_ns() - start) // 500_000_000
        t = pb.GroundTruth()
        t.frame.receiver_id, t.frame.frame_seq, t.frame.acq_time_ns = "rx0", k_now, start + k_now * 500_000_000
        truth_pub.put(t)
        assert _wait(lambda: len(fixes) >= 4), (tmp_path / "us.log").read_text()
    finally:
        stop(proc)
        for s in subs:
            s.undeclare()
    assert fixes[0].frame.frame_seq == k_now
    for m in fixes:
        assert m.frame.acq_time_ns == start + m.frame.frame_seq * 500_000_000    # the acquisition's instants
    assert any("locked to the acquisition" in e.text for e in events)
