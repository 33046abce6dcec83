"""The recorder's cost per message (``lps bench``): :class:`lps.recording.policy.RecorderCore` — size cap,
raw-frame rate, protobuf parse check, loss accounting, MCAP write (zstd, 256 kB chunks, 0.5 s flush) — into
a temporary file, per message kind: a ``Fix`` (a few hundred bytes) and a default-cell ``RawFrame``
(3 × 11560 int16 samples, ~70 kB), recorded whole and at ``raw_frames = "every:10"``. The zenoh side
(one callback and one queue hop per message) is not in it.

:func:`recorder_service_costs` (``python -m lps.recording.bench``) is the whole recorder: the service in its own
process, fed a fleet's traffic over a real router (also its own process), its CPU per receiver frame from
``/proc`` — zenoh's receive, the fair queue, the loop, the policy, the parse check, the loss accounting, the
Foxglove channels, the MCAP writer and the compression."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["recorder_costs"]


def recorder_costs(n_messages: int = 500, seed: int = 0) -> dict:
    """``{"fix": µs, "raw_frame": µs, "raw_frame_every_10": µs}`` per message (mean over ``n_messages``)."""
    from lps.beacons.cell import default_cell
    from lps.msg import pb
    from lps.recording.policy import RecorderCore, RecordPolicy
    from lps.recording.writer import McapRecorder

    cell = default_cell()
    rng = np.random.default_rng(seed)
    raw = pb.RawFrame(n_channels=3, n_samples=cell.frame_samples, sample_rate_hz=250e3,
                      samples=(2000 + rng.normal(0, 300, (3, cell.frame_samples))).astype(np.int16).tobytes())
    fix = pb.Fix(method="ml-level", status=pb.FIX_OK)
    fix.position_m.x, fix.position_m.y, fix.position_m.z = 1.0, 0.9, 0.0
    fix.covariance.extend(np.eye(6).ravel().tolist())
    cases = {"fix": ("lps/v1/rx/rx0/fix/ml-level", fix, 1), "raw_frame": ("lps/v1/rx/rx0/raw", raw, 1),
             "raw_frame_every_10": ("lps/v1/rx/rx0/raw", raw, 10)}
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, (key, msg, every) in cases.items():
            rec = McapRecorder(path=Path(d) / f"{name}.mcap", chunk_size=256 * 1024, flush_s=0.5)
            core = RecorderCore(rec, RecordPolicy(raw_every=every))
            type_name = msg.DESCRIPTOR.full_name
            payloads = []
            for i in range(n_messages):
                msg.header.topic_seq = i
                payloads.append(msg.SerializeToString())
            core.record(key, type_name, payloads[0], None)       # schema and channel registration
            t = time.perf_counter()
            for p in payloads[1:]:
                core.record(key, type_name, p, None)
            rec.close()                                            # the last chunk counts too
            out[name] = (time.perf_counter() - t) / (n_messages - 1) * 1e6
    return out


# ---- the recorder service on fleet traffic (zenoh included) -----------------------------------------

def _fleet_messages(rx: str, seq: int, raw_bytes: bytes, n_samples: int, methods, rng) -> list:
    """One receiver frame's traffic as the recorder sees it on a fleet: the raw frame, the simulator's
    truth, peaks, image points, per method a Fix (with its 6x6 covariance) and the pose service's
    ``foxglove.PoseInFrame``; ``(key, message)`` pairs."""
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    from lps.bus import keys
    from lps.msg import pb

    t = time.time_ns()
    pos = (1.0 + 0.2 * rng.standard_normal(), 1.0 + 0.2 * rng.standard_normal(), 0.0)
    out = []
    raw = pb.RawFrame(n_channels=3, n_samples=n_samples, sample_rate_hz=250e3, samples=raw_bytes)
    truth = pb.GroundTruth()
    truth.position_m.x, truth.position_m.y, truth.position_m.z = pos
    peaks = pb.CorrelationPeaks()
    pts = pb.ImagePoints(model="linear")
    for i in range(4):
        peaks.peaks.add(beacon_id=f"B{i + 1}", detected=True, p_x=0.1 * i, p_y=-0.1 * i, snr_db=20.0)
        pts.points.add(beacon_id=f"B{i + 1}", valid=True, x_mm=0.1 * i, y_mm=-0.1 * i, cov_xx_mm2=1e-4, cov_yy_mm2=1e-4)
    msgs = [(keys.raw(rx), raw), (keys.truth(rx), truth), (keys.peaks(rx), peaks), (keys.image_points(rx), pts)]
    for m in methods:
        fix = pb.Fix(method=m, status=pb.FIX_OK)
        fix.position_m.x, fix.position_m.y, fix.position_m.z = pos
        fix.rotation_rad.z = 0.3
        a = rng.standard_normal((6, 6)) * 0.01
        fix.covariance.extend((a @ a.T + 1e-6 * np.eye(6)).ravel().tolist())
        pif = PoseInFrame(frame_id="world")
        pif.pose.position.x, pif.pose.position.y = pos[0], pos[1]
        pif.pose.orientation.w = 1.0
        msgs += [(keys.fix(rx, m), fix), (keys.pose(rx, m), pif)]
    for _key, msg in msgs:
        if hasattr(msg, "frame"):
            msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = rx, seq, t
        out.append((_key, msg))
    return out


def _proc_cpu_s(pid: int) -> float:
    import os

    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")


def recorder_service_costs(receivers: int = 20, rate_hz: float = 1 / 0.048, duration_s: float = 10.0,
                           warmup_s: float = 3.0, raw_frames: str = "every:10", compression: str = "zstd",
                           foxglove: bool = True, foxglove_rate_hz: float | None = None,
                           methods=("aoa", "ml-level"), extra: str = "", raw: bool = True) -> dict:
    """The real recorder service (``lps service recorder``, its own process) and a standalone zenoh router
    (``python -m lps.bus.router``, its own process) on fleet traffic published from this process:
    ``receivers`` x ``rate_hz`` receiver frames per second, each the messages of :func:`_fleet_messages`.
    Returns CPU ms per receiver frame of the recorder and of the router (``/proc/<pid>/stat`` over the
    steady ``duration_s`` after ``warmup_s``), of this publisher, and the recorder's counters from its
    last ``ServiceStatus`` (dropped, messages, decimated). ``raw=False``: the traffic without its raw frames
    (what receiving them costs the recorder, decimated or not)."""
    import os
    import subprocess
    import sys
    import threading

    from lps.beacons.cell import default_cell
    from lps.bus import keys
    from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer
    from lps.bus.typed import TypedPublisher, decode_sample
    from lps.config import REPO_ROOT
    from lps.msg import pb

    rng = np.random.default_rng(0)
    n_samples = default_cell().frame_samples
    # distinct raw frames (more than a chunk holds): the same bytes again would compress to nothing
    pool = [(2000 + rng.normal(0, 300, (3, n_samples))).astype(np.int16).tobytes() for _ in range(64)]
    raw_bytes = pool[0]
    rxs = [f"rx{i:02d}" for i in range(receivers)]
    endpoint = loopback_endpoint(free_tcp_port())
    env = dict(os.environ, LPS_ZENOH_CONNECT=endpoint, LPS_BUS_SECURITY="none", PYTHONUNBUFFERED="1")
    out: dict = {"receivers": receivers, "rate_hz": rate_hz, "raw_frames": raw_frames if raw else "not published", "compression": compression,
                 "foxglove": foxglove, "foxglove_rate_hz": foxglove_rate_hz, "methods": list(methods)}
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "recbench.toml"
        rec_table = (f'[recorder]\nchunk_kb = 1024\nraw_frames = "{raw_frames}"\ncompression = "{compression}"\n'
                     f'foxglove = {"true" if foxglove else "false"}\n'
                     + (f"foxglove_rate_hz = {foxglove_rate_hz}\n" if foxglove_rate_hz is not None else "") + extra)
        cfg.write_text(f'[deployment]\nname = "recbench"\n\n[bus]\nzenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"\n\n'
                       + rec_table)
        env["LPS_RECORD_DIR"] = str(Path(d) / "rec")
        router = subprocess.Popen([sys.executable, "-m", "lps.bus.router", "--listen", endpoint], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        recorder = None
        session = None
        try:
            deadline = time.monotonic() + 30
            while session is None:
                try:
                    session = open_peer(connect=[endpoint])
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            statuses: list = []
            session.declare_subscriber(keys.status("recorder", "main"),
                                       lambda s: statuses.append(decode_sample(s, pb.ServiceStatus).msg))
            prof = os.environ.get("LPS_RECBENCH_PROFILE")     # a path: cProfile the recorder's loop into it
            recorder = subprocess.Popen([sys.executable, *(["-m", "cProfile", "-o", prof] if prof else []),
                                         "-m", "lps", "service", "recorder", "--config", str(cfg),
                                         "--instance", "main"], env=env, stdout=subprocess.DEVNULL,
                                        stderr=open(Path(d) / "recorder.log", "wb"))
            while not statuses:
                if recorder.poll() is not None or time.monotonic() > deadline + 60:
                    raise RuntimeError("the recorder did not come up: " + (Path(d) / "recorder.log").read_text()[-2000:])
                time.sleep(0.1)
            frames = [[(k, m) for k, m in _fleet_messages(rx, 0, raw_bytes, n_samples, methods, rng)
                       if raw or not k.endswith("/raw")] for rx in rxs]
            pubs = {key: TypedPublisher(session, key, type(msg), "bench/fleet") for fr in frames for key, msg in fr}
            for p in pubs.values():
                p.wait_for_subscribers(5.0)
            stop = threading.Event()
            sent = [0]

            def publish():
                t0 = time.perf_counter()
                k = 0
                while not stop.is_set():
                    for j, fr in enumerate(frames):
                        for key, msg in fr:
                            if hasattr(msg, "frame"):
                                msg.frame.frame_seq, msg.frame.acq_time_ns = k, time.time_ns()
                            if key.endswith("/raw"):
                                msg.samples = pool[(k + 7 * j) % len(pool)]
                            pubs[key].put(msg)
                        sent[0] += 1
                    k += 1
                    dt = t0 + k / rate_hz - time.perf_counter()
                    if dt > 0:
                        time.sleep(dt)

            th = threading.Thread(target=publish, daemon=True)
            th.start()
            time.sleep(warmup_s)
            r0, q0, c0, f0, w0 = (_proc_cpu_s(recorder.pid), _proc_cpu_s(router.pid), time.process_time(), sent[0],
                                  time.monotonic())
            time.sleep(duration_s)
            r1, q1, c1, f1, w1 = (_proc_cpu_s(recorder.pid), _proc_cpu_s(router.pid), time.process_time(), sent[0],
                                  time.monotonic())
            stop.set()
            th.join(10)
            n = max(1, f1 - f0)
            time.sleep(1.5)
            out["recording_mb"] = sum(f.stat().st_size for f in (Path(d) / "rec").glob("*.mcap")) / 1e6
            out.update(frames=n, frames_per_s=n / (w1 - w0), frames_per_s_wanted=receivers * rate_hz,
                       recorder_cpu_ms_per_frame=(r1 - r0) * 1e3 / n, router_cpu_ms_per_frame=(q1 - q0) * 1e3 / n,
                       publisher_cpu_ms_per_frame=(c1 - c0) * 1e3 / n)
            if statuses:
                st = statuses[-1]
                out["recorder_status"] = {"received": st.received, "recorded": st.published,
                                          "dropped": int(st.error_counts.get("dropped", 0)),
                                          "missed": int(st.error_counts.get("missed", 0)),
                                          "decimated": st.gauges.get("decimated", 0.0),
                                          "messages": st.gauges.get("messages", 0.0),
                                          "foxglove": st.gauges.get("foxglove", 0.0)}
        finally:
            if session is not None:
                session.close()
            for p in (recorder, router):
                if p is not None and p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(15)
                    except subprocess.TimeoutExpired:
                        p.kill()
    return out


def main(argv=None) -> int:
    """``python -m lps.recording.bench [--receivers N] [--duration S] [--compression C] [--no-foxglove]``."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m lps.recording.bench",
                                description="The recorder's CPU per receiver frame on fleet traffic")
    p.add_argument("--receivers", type=int, default=20)
    p.add_argument("--rate", type=float, default=1 / 0.048)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--raw-frames", default="every:10")
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    p.add_argument("--no-foxglove", action="store_true")
    p.add_argument("--foxglove-rate", type=float, default=None, help="[recorder] foxglove_rate_hz")
    p.add_argument("--no-raw", action="store_true", help="publish no raw frames (what receiving them costs)")
    p.add_argument("--core", action="store_true", help="also the per-message core costs (no zenoh)")
    a = p.parse_args(argv)
    r = recorder_service_costs(a.receivers, a.rate, a.duration, a.warmup, a.raw_frames, a.compression,
                               not a.no_foxglove, a.foxglove_rate, raw=not a.no_raw)
    if a.core:
        r["core_us_per_message"] = recorder_costs()
    print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
