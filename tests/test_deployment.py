"""The main job end to end: `lps up` with every service its own process on a real zenoh bus.

One deployment run (module fixture) is examined from several sides: the summary's error against
the simulator's truth, the MCAP decoded without this project, per-topic sequence numbers, a
service killed and restarted, malformed payloads on every subscribed topic, and the rerun file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from lps.bus import keys
from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer
from lps.bus.typed import decode_sample
from lps.msg import pb

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 45

pytestmark = pytest.mark.slow

DECODE_WITHOUT_PROJECT = r"""
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
out = {"schemas": {}, "seqs": {}, "count": {}, "after": {}}
t_kill = int(sys.argv[2])
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
        out["schemas"][channel.topic] = [schema.encoding, schema.name, channel.message_encoding]
        out["count"][channel.topic] = out["count"].get(channel.topic, 0) + 1
        if message.log_time > t_kill:
            out["after"][channel.topic] = out["after"].get(channel.topic, 0) + 1
        h = getattr(msg, "header", None)
        if h is not None and h.source and not h.source.startswith("test"):
            out["seqs"].setdefault(f"{channel.topic}|{h.source}|{h.epoch}", []).append(h.topic_seq)
assert not [m for m in sys.modules if m.split(".")[0] in ("lps", "services")], "imported the project"
print(json.dumps(out))
"""


def _status(session, service: str, instance: str, timeout_s: float = 5.0) -> pb.ServiceStatus | None:
    got = []
    sub = session.declare_subscriber(keys.status(service, instance), lambda s: got.append(decode_sample(s, pb.ServiceStatus).msg))
    deadline = time.monotonic() + timeout_s
    while not got and time.monotonic() < deadline:
        time.sleep(0.05)
    sub.undeclare()
    return got[-1] if got else None


def _alive(session, service: str, instance: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(keys.alive(service, instance), timeout=0.5))


def _malformed(session) -> list[tuple[str, bytes, str]]:
    """(key, payload, encoding) triples: garbage, a valid message of the wrong type, absurd sizes."""
    enc = lambda name: "application/protobuf;" + name
    absurd = pb.RawFrame(n_channels=3, n_samples=1 << 30, sample_rate_hz=250e3, samples=b"\x00" * 64)
    absurd.gains.extend([1.0, 1.0, 1.0])
    absurd.frame.receiver_id = "rx0"
    wrong_rows = pb.RawFrame(n_channels=2, n_samples=4, sample_rate_hz=250e3, samples=b"\x00" * 16)
    nan_peaks = pb.CorrelationPeaks()
    nan_peaks.peaks.add(beacon_id="B1", p_x=float("nan"), p_y=0.1, detected=True)
    nan_ip = pb.ImagePoints()
    nan_ip.points.add(beacon_id="B1", x_mm=float("nan"), y_mm=0.0, valid=True)
    bad_cell = pb.CellConfig(cell_id="cell0", family="ls", code_length=1151, version=99)
    out = []
    for key, name in ((keys.raw("rx0"), "lps.v1.RawFrame"), (keys.peaks("rx0"), "lps.v1.CorrelationPeaks"),
                      (keys.image_points("rx0"), "lps.v1.ImagePoints"), (keys.cell_config("cell0"), "lps.v1.CellConfig")):
        out.append((key, b"\xff\xfe garbage \x00\x01" * 7, enc(name)))
        out.append((key, pb.Fix(method="ml").SerializeToString(), enc("lps.v1.Fix")))
        out.append((key, b"\x00" * 1024, "text/plain"))
    out += [(keys.raw("rx0"), absurd.SerializeToString(), enc("lps.v1.RawFrame")),
            (keys.raw("rx0"), wrong_rows.SerializeToString(), enc("lps.v1.RawFrame")),
            (keys.peaks("rx0"), nan_peaks.SerializeToString(), enc("lps.v1.CorrelationPeaks")),
            (keys.image_points("rx0"), nan_ip.SerializeToString(), enc("lps.v1.ImagePoints")),
            (keys.cell_config("cell0"), bad_cell.SerializeToString(), enc("lps.v1.CellConfig"))]
    return out


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("up")
    endpoint = loopback_endpoint(free_tcp_port(), tls=True)   # the bus is secured by default
    creds = out_dir / "credentials"                            # lps up creates them on its first run
    log = open(out_dir / "launcher.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "lps", "up", "--duration", str(DURATION_S), "--record",
                             str(out_dir), "--view", "save", "--listen", endpoint, "--summary-json",
                             str(out_dir / "summary.json")], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "LPS_CREDENTIALS": str(creds)})
    facts: dict = {"dir": out_dir, "endpoint": endpoint}
    session = None
    try:
        deadline = time.monotonic() + 30
        while session is None and time.monotonic() < deadline:
            try:
                session = open_peer(connect=[endpoint], identity="operator.main", credentials=creds)
            except Exception:
                time.sleep(0.5)
        # one process per stage (instance "main") serving the receiver (issue 15: no longer one per receiver)
        services = [("recorder", "main"), ("viewer", "main"), ("beacon_control", "cell0"), ("pose", "main"),
                    ("image_points", "main"), ("correlation", "main"), ("acquisition", "main")]
        deadline = time.monotonic() + 120
        while not all(_alive(session, *s) for s in services):
            assert time.monotonic() < deadline, (out_dir / "launcher.log").read_text()
            assert proc.poll() is None, (out_dir / "launcher.log").read_text()
            time.sleep(0.5)
        fixes = []
        session.declare_subscriber("lps/v1/rx/rx0/fix/*", lambda s: fixes.append((time.monotonic(), decode_sample(s, pb.Fix).msg)))
        time.sleep(4.0)
        # 1. malformed payloads on every subscribed topic
        before = {s: _status(session, s, "main") for s in ("correlation", "image_points", "pose")}
        for key, payload, encoding in _malformed(session):
            session.put(key, payload, encoding=zenoh.Encoding(encoding))
            time.sleep(0.02)
        t_bad = time.monotonic()
        time.sleep(3.0)
        facts["errors_before"] = {s: dict(m.error_counts) for s, m in before.items()}
        facts["errors_after"] = {s: dict(_status(session, s, "main").error_counts) for s in before}
        facts["fixes_after_bad"] = sum(1 for t, _ in fixes if t > t_bad)
        # 2. kill one service
        st = _status(session, "pose", "main")
        facts["killed_pid"] = st.pid
        facts["t_kill_ns"] = time.time_ns()
        t_kill = time.monotonic()
        os.kill(st.pid, signal.SIGKILL)
        while _alive(session, "pose", "main") and time.monotonic() - t_kill < 5:
            time.sleep(0.05)
        while not _alive(session, "pose", "main") and time.monotonic() - t_kill < 30:
            time.sleep(0.05)
        facts["back_after_s"] = time.monotonic() - t_kill
        new = _status(session, "pose", "main")
        facts["new_pid"] = new.pid if new else None
        time.sleep(3.0)
        facts["fixes_after_kill"] = sum(1 for t, _ in fixes if t > t_kill + facts["back_after_s"])
        session.close()
        session = None
        proc.wait(timeout=DURATION_S + 120)
        facts["returncode"] = proc.returncode
        facts["log"] = (out_dir / "launcher.log").read_text()
        facts["summary"] = json.loads((out_dir / "summary.json").read_text())
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
    return facts


def test_main_job_runs_every_service_and_meets_the_error_goal(deployment):
    s = deployment["summary"]
    assert deployment["returncode"] == 0, deployment["log"]
    assert s["n_processes"] >= 6
    level = s["methods"]["ml-level"]
    assert level["fixes"] >= 30
    assert level["e3d_median_m"] < 0.05, s   # thesis' robot case: level receiver
    assert s["methods"]["aoa"]["e3d_median_m"] < 0.05, s
    assert s["recordings"] and s["rrd"]
    assert all(Path(p).parent == deployment["dir"] for p in s["recordings"])


def test_mcap_decodes_without_the_project_and_nothing_was_lost(deployment):
    mcap = deployment["summary"]["recordings"][0]
    res = subprocess.run([sys.executable, "-I", "-c", DECODE_WITHOUT_PROJECT, mcap, str(deployment["t_kill_ns"])],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    for topic, (schema_enc, name, msg_enc) in out["schemas"].items():
        assert schema_enc == "protobuf" and msg_enc == "protobuf" and name, topic
    assert out["schemas"]["lps/v1/rx/rx0/truth"][1] == "lps.v1.GroundTruth"
    assert out["schemas"]["lps/v1/rx/rx0/fix/ml-level"][1] == "lps.v1.Fix"
    assert out["schemas"]["lps/v1/rx/rx0/pose/ml-level"][1] == "foxglove.PoseInFrame"
    assert out["count"]["lps/v1/rx/rx0/raw"] >= 40
    for key, seqs in out["seqs"].items():
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] == 0, key
    # the recorder kept recording while the pose service was down and after
    assert out["after"].get("lps/v1/rx/rx0/raw", 0) >= 10
    assert out["after"].get("lps/v1/rx/rx0/fix/ml-level", 0) >= 5
    # the malformed payloads that do not parse as their declared type were not recorded
    assert "lps/v1/rx/rx0/raw" in out["schemas"]


def test_a_killed_service_is_restarted_and_reported(deployment):
    assert deployment["new_pid"] and deployment["new_pid"] != deployment["killed_pid"]
    assert deployment["back_after_s"] < 15.0
    assert deployment["fixes_after_kill"] > 0
    log = deployment["log"]
    assert f"service pose/main (pid {deployment['killed_pid']}) exited with code -9; restarting" in log
    restarted = [ln for ln in log.splitlines() if "pose/main restarted" in ln]
    assert restarted
    assert deployment["summary"]["restarts"] == {"pose/main": 1}


def test_launcher_respawns_within_two_seconds(deployment):
    # the launcher notices and respawns within its 0.1 s poll; the service's own start-up
    # (imports, session, cell query) comes on top and is measured in back_after_s
    log = deployment["log"].splitlines()
    t = [ln.split("]")[0].split()[-1] for ln in log if "exited with code -9" in ln or "pose/main restarted" in ln]
    h = [int(x[:2]) * 3600 + int(x[3:5]) * 60 + int(x[6:8]) for x in t]
    assert len(h) == 2 and h[1] - h[0] <= 2


def test_malformed_payloads_are_counted_and_processing_goes_on(deployment):
    before, after = deployment["errors_before"], deployment["errors_after"]
    for svc in ("correlation", "image_points", "pose"):
        n0 = sum(before[svc].values())
        n1 = sum(after[svc].values())
        assert n1 - n0 >= 4, (svc, before[svc], after[svc])   # garbage, wrong type, wrong encoding, bad content
        assert after[svc].get("decode", 0) > before[svc].get("decode", 0)
    assert deployment["fixes_after_bad"] >= 4


def test_rerun_file_has_the_scene(deployment):
    from test_viewer import Rrd

    rrd = Rrd(Path(deployment["summary"]["rrd"][0]))
    for entity in ("world/beacons", "world/rx/rx0/truth", "world/rx/rx0/fix/ml-level", "sensor/rx0/photodiode",
                   "sensor/rx0/image_points", "correlation/rx0/B1/s", "metrics/agc_gain/rx0/v_sum",
                   "metrics/snr_db/rx0/B1", "metrics/error_position_m/rx0/ml-level", "log/events"):
        assert rrd.rows(entity) > 0, (entity, sorted(rrd.chunks)[:80])
    errs = np.array([v for row in rrd.column("metrics/error_position_m/rx0/ml-level", "scalars") for v in (row or [])], dtype=float)
    assert errs.size > 10 and np.median(errs) < 0.05
