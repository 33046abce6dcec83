"""Fleet plumbing without processes: stage layouts from [deployment], the shell's latest-frame queue on a
real zenoh session, the fleet deployment file, and the pose shell's quaternion."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np
import pytest

from lps.bus import keys
from lps.bus.service import Service
from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer, open_router
from lps.bus.typed import TypedPublisher
from lps.config import load_deployment, stage_instances
from lps.errors import ConfigError
from lps.msg import pb

ROOT = Path(__file__).resolve().parents[1]


def _dep(tmp_path, deployment: str, extra: str = "") -> object:
    p = tmp_path / "d.toml"
    p.write_text(f"[deployment]\n{deployment}\n[receivers.a]\nposition_m = [1, 1, 0]\n[receivers.b]\n"
                 f"position_m = [1, 1, 0]\n{extra}")
    return load_deployment(p)


def test_stage_layouts(tmp_path):
    d = _dep(tmp_path, 'name = "x"')
    assert [s for s in d.services if s[0] == "pose"] == [("pose", "main")]
    assert ("acquisition", "main") in d.services
    d = _dep(tmp_path, 'replicas = { pose = 3, correlation = 2 }')
    assert stage_instances(d, "pose") == ["r0", "r1", "r2"] and stage_instances(d, "correlation") == ["r0", "r1"]
    assert stage_instances(d, "image_points") == ["main"]
    d = _dep(tmp_path, 'layout = "per-receiver"')
    assert [s for s in d.services if s[0] == "correlation"] == [("correlation", "a"), ("correlation", "b")]
    d = _dep(tmp_path, "", '[acquisition]\nsource = "serial"\nport = "/dev/null"\n')
    assert stage_instances(d, "acquisition") == ["a", "b"] and stage_instances(d, "pose") == ["main"]
    for bad, key in (('layout = "mesh"', "deployment.layout"), ("replicas = { pose = 0 }", "deployment.replicas.pose"),
                     ("replicas = { viewer = 2 }", "deployment.replicas.viewer")):
        with pytest.raises(ConfigError) as e:
            _dep(tmp_path, bad)
        assert key in str(e.value)


def test_fleet_file_has_20_receivers_at_the_emission_rate():
    d = load_deployment(ROOT / "deploy" / "fleet.toml")
    assert len(d.receivers) >= 20
    period = d.table("cell")["sync"]["period_s"]
    assert 0.046 <= period <= 0.050
    assert len({str(d.table("receivers")[r]["trajectory"]) for r in d.receivers}) == len(d.receivers)
    assert [s for s in d.services if s[0] in ("pose", "acquisition")] == [("pose", "main"), ("acquisition", "main")]


@contextlib.contextmanager
def _bus():
    """A loopback router and two peers (a publisher's and the service's), closed afterwards."""
    ep = loopback_endpoint(free_tcp_port())
    router = open_router(listen=[ep])
    s_pub, s_svc = open_peer(connect=[ep]), open_peer(connect=[ep])
    try:
        yield s_pub, s_svc
    finally:
        for s in (s_pub, s_svc, router):
            s.close()


class _Probe(Service):
    name = "probe"

    def setup(self) -> None:
        self.got = []
        self.subscribe("lps/v1/rx/*/peaks", pb.CorrelationPeaks, lambda m, r: self.got.append((r.key, m.frame.frame_seq)),
                       realtime=True)
        self.subscribe("lps/v1/test/cfg", pb.CellConfig, lambda m, r: self.got.append(("cfg", m.version)))


def test_latest_frame_semantics_on_a_real_session(tmp_path):
    """10 frames of one receiver and 2 of another wait while the loop is busy: only the newest
    realtime_depth of each are handled, the others are counted late_dropped (not 'missed'); a
    configuration message is never dropped."""
    with _bus() as (s_pub, s_svc):
        d = _dep(tmp_path, "realtime_depth = 2")
        svc = _Probe(d, "main", session=s_svc)
        svc.setup()
        pa = TypedPublisher(s_pub, keys.peaks("a"), pb.CorrelationPeaks, "test")
        pb_ = TypedPublisher(s_pub, keys.peaks("b"), pb.CorrelationPeaks, "test")
        cfg = TypedPublisher(s_pub, "lps/v1/test/cfg", pb.CellConfig, "test")
        assert pa.wait_for_subscribers(5) and pb_.wait_for_subscribers(5) and cfg.wait_for_subscribers(5)
        cfg.put(pb.CellConfig(version=1))
        for k in range(10):
            m = pb.CorrelationPeaks()
            m.frame.frame_seq = k
            pa.put(m)
        for k in range(2):
            m = pb.CorrelationPeaks()
            m.frame.frame_seq = k
            pb_.put(m)
        deadline = time.monotonic() + 5
        while svc.frames_in < 12 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert svc.frames_in == 12
        items = svc._take(0.1)
        assert svc._dispatch_all(items)
        assert ("cfg", 1) in svc.got
        assert [seq for k, seq in svc.got if k == keys.peaks("a")] == [8, 9]
        assert [seq for k, seq in svc.got if k == keys.peaks("b")] == [0, 1]
        assert svc.late_dropped == 8 and svc.errors.get("missed", 0) == 0
        svc._report_late()


def test_skipped_frames_do_not_fill_the_queue(tmp_path):
    """Far more frames than queue_size arrive while the loop is busy: the ones already skipped by the
    latest-frame rule are forgotten, so nothing live is lost to queue overflow (the configuration message
    that came first included), and exactly the newest realtime_depth frames are handled."""
    with _bus() as (s_pub, s_svc):
        svc = _Probe(_dep(tmp_path, "realtime_depth = 2"), "main", session=s_svc)
        svc.queue_size = 16
        svc.setup()
        pa = TypedPublisher(s_pub, keys.peaks("a"), pb.CorrelationPeaks, "test")
        cfg = TypedPublisher(s_pub, "lps/v1/test/cfg", pb.CellConfig, "test")
        assert pa.wait_for_subscribers(5) and cfg.wait_for_subscribers(5)
        cfg.put(pb.CellConfig(version=1))
        for k in range(100):
            m = pb.CorrelationPeaks()
            m.frame.frame_seq = k
            pa.put(m)
        deadline = time.monotonic() + 5
        while svc.frames_in < 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert svc.frames_in == 100
        assert len(svc._fifo) <= svc.queue_size
        assert svc._dispatch_all(svc._take(0.1))
        deadline = time.monotonic() + 5     # two keys: zenoh may deliver the configuration after the frames
        while ("cfg", 1) not in svc.got and time.monotonic() < deadline:
            assert svc._dispatch_all(svc._take(0.05))
        assert ("cfg", 1) in svc.got
        assert [seq for k, seq in svc.got if k == keys.peaks("a")] == [98, 99]
        assert svc.late_dropped == 98 and svc.errors.get("queue_overflow", 0) == 0


def test_gather_window_takes_a_whole_tick_in_one_wake_up(tmp_path):
    """With ``gather_ms`` a wake-up lingers until every receiver of a tick is waiting: the first tick (its size
    not yet known) waits out the window and learns 2 keys; the next returns as soon as both receivers' frames
    are in, long before the window ends; without a second receiver's frame it gives up at the window."""
    import threading

    with _bus() as (s_pub, s_svc):
        svc = _Probe(_dep(tmp_path, "gather_ms = 100"), "main", session=s_svc)
        svc.setup()
        pubs = {rx: TypedPublisher(s_pub, keys.peaks(rx), pb.CorrelationPeaks, "test") for rx in ("a", "b")}
        assert all(p.wait_for_subscribers(5) for p in pubs.values())

        def tick(seq, rxs, gap_s=0.02):
            for rx in rxs:
                m = pb.CorrelationPeaks()
                m.frame.frame_seq = seq
                pubs[rx].put(m)
                time.sleep(gap_s)

        def timed_take(seq, rxs):
            th = threading.Thread(target=tick, args=(seq, rxs))
            th.start()
            t0 = time.monotonic()
            items = svc._take(5.0)
            dt = time.monotonic() - t0
            th.join()
            return items, dt

        items, dt = timed_take(0, ("a", "b"))
        assert len(items) == 2 and svc._tick_keys == 2
        items, dt = timed_take(1, ("a", "b"))
        assert len(items) == 2 and dt < 0.09       # both in: no need to wait out the 100 ms window
        items, dt = timed_take(2, ("a",))
        assert len(items) == 1 and dt >= 0.09      # b is dark: the window bounds the wait
        with pytest.raises(ConfigError) as e:
            _Probe(_dep(tmp_path, "gather_ms = 500"), "main", session=s_svc)
        assert "gather_ms" in str(e.value)


def test_pose_quaternion_matches_scipy():
    from scipy.spatial.transform import Rotation

    from services.pose import quaternion_xyzw

    rots = Rotation.random(2000, random_state=7)
    special = Rotation.from_rotvec([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0], [np.pi / 2, 0, 0]])
    for r in [*rots, *special]:
        q = np.array(quaternion_xyzw(r.as_matrix()))
        ref = r.as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12


def test_tally_latency_and_stage_counts():
    from lps.launcher.up import Tally

    t = Tally()
    for k, lat_ms in enumerate((10.0, 20.0, 30.0)):
        f = pb.Fix(method="aoa", status=pb.FIX_OK)
        f.frame.receiver_id, f.frame.frame_seq, f.frame.acq_time_ns = "rx0", k, 1_000_000_000
        f.header.stamp_ns = 1_000_000_000 + int(lat_ms * 1e6)
        t.on_fix(f)
    assert [v * 1e-6 for v in t.latency_ns["aoa"]] == pytest.approx([10.0, 20.0, 30.0])
    for inst, fin, fout, late in (("r0", 100, 90, 10), ("r1", 50, 50, 0)):
        st = pb.ServiceStatus(service="pose", instance=inst, late_dropped=late)
        st.gauges["frames_in"], st.gauges["frames_out"] = fin, fout
        t.on_status(st)
    t.on_status(pb.ServiceStatus(service="viewer", instance="main"))        # not a frame stage: left out
    assert t.stages() == {"pose": {"instances": 2, "frames_in": 150, "frames_out": 140, "late_dropped": 10,
                                   "queue_overflow": 0}}


def test_image_points_of_many_frames_in_one_call_are_the_frames_one_by_one():
    """``ImagePointStage.process_many`` (the image-points service's batch over every receiver waiting) gives,
    byte for byte, the messages of ``process`` frame by frame: detected, undetected, saturated, out of range."""
    from lps.pipeline import ImagePointStage
    from lps.qada.geometry import Intrinsics

    rng = np.random.default_rng(3)
    msgs = []
    for f in range(25):
        m = pb.CorrelationPeaks(cell_version=2)
        m.frame.receiver_id, m.frame.frame_seq = f"rx{f % 5}", f
        for b in range(4):
            px, py = rng.uniform(-1.1, 1.1, 2)
            pk = m.peaks.add(beacon_id=f"B{b}", p_x=px, p_y=py, detected=bool(rng.random() > 0.15),
                             sigma_p_x=abs(rng.normal(0, 0.01)), sigma_p_y=abs(rng.normal(0, 0.01)), cov_p_xy=1e-6)
            if rng.random() < 0.05:
                pk.saturated, pk.detected, pk.reason = True, False, "channel v_sum saturated"
        msgs.append(m)
    msgs.append(pb.CorrelationPeaks())          # no peaks at all
    for model in ("auto", "linear"):
        stage = ImagePointStage(Intrinsics(), model)
        one = [stage.process(m).SerializeToString() for m in msgs]
        assert [o.SerializeToString() for o in stage.process_many(msgs)] == one
        assert stage.process_many([]) == []
    codes = {ip.code for m in msgs for ip in stage.process(m).points}
    assert {pb.IMAGE_POINT_USED, pb.IMAGE_POINT_NOT_DETECTED} <= codes and len(codes) >= 3


def test_correlation_of_many_frames_in_one_pass_is_the_frames_one_by_one():
    """``CorrelationBank.correlate_many`` / ``CorrelationStage.process_many`` (the correlation service's batch of
    a sync tick) give the very numbers of frame-by-frame correlation, peaks byte for byte."""
    from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
    from lps.beacons.cell import default_cell
    from lps.pipeline import CorrelationStage
    from lps.world.trajectory import CircleTrajectory

    cell = default_cell()
    sims = [SimulatedReceiver(cell, f"rx{i}", CircleTrajectory((1.0, 1.0, 0.2 * (i % 2)), 0.1 + 0.05 * i, 10.0 + i),
                              world={"multipath": False}, seed=i) for i in range(5)]
    stage = CorrelationStage(cell)
    batches = [[f.to_proto() for f, _t in simulate_frames([(s, k) for s in sims])] for k in range(2)]
    one = [stage.process(m) for b in batches for m in b]
    many = [r for b in batches for r in stage.process_many(b)]
    assert stage.bank.method == "direct"
    assert [a[0].SerializeToString() for a in one] == [b[0].SerializeToString() for b in many]
    assert all(np.array_equal(a[1].corr, b[1].corr) for a, b in zip(one, many))
    assert sum(p.detected for a in one for p in a[2]) >= 30


def test_sources_run_less_nice_than_stages_and_sinks():
    """The simulated hardware keeps the sync clock when the CPU is short: the stages skip frames instead."""
    from lps.launcher.up import SINKS, SOURCES, service_nice

    assert all(service_nice(s) == 0 for s in SOURCES)
    assert 0 < service_nice("correlation") == service_nice("pose") < min(service_nice(s) for s in SINKS)
