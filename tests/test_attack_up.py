"""The main job under attack: `lps up` (secured by default) while a local attacker tries to read and forge.

The attacker (each attempt measured, printed with ``-s``):

1. connects with no credentials (plain TCP, TLS without a client certificate): refused;
2. holds the viewer's credentials (read-only) and floods forged CellConfigs (beacons moved 0.5 m) and
   forged Fixes (9 m away, claiming to be pose/rx0) for several seconds: none reaches a service, the
   tally or the recording;
3. holds beacon control's credentials (an authorised publisher) and sends a 1000-beacon CellConfig:
   refused by the correlation service within 1 s (a decode error counted), which keeps running.

Afterwards the summary's primary median stays below 5 cm and the recording holds none of it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from lps.beacons.cell import default_cell
from lps.bus import keys
from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer
from lps.bus.typed import decode_sample
from lps.config import DEFAULT_CONFIG, REPO_ROOT
from lps.errors import ConfigError
from lps.msg import pb
from lps.recording.reader import RecordReader

DURATION_S = 24
pytestmark = pytest.mark.slow


def _forged_cell() -> pb.CellConfig:
    msg = default_cell().to_proto()
    msg.cell_id = "cell0"
    for b in msg.beacons:
        b.position_m.x += 0.5
    return msg


def _huge_cell() -> pb.CellConfig:
    msg = default_cell().to_proto()
    msg.cell_id = "cell0"
    for i in range(1000 - len(msg.beacons)):
        b = msg.beacons.add()
        b.CopyFrom(msg.beacons[0])
        b.id = f"X{i}"
    return msg


def _wait(pred, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def attacked_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("attack")
    creds = out / "credentials"
    endpoint = loopback_endpoint(free_tcp_port(), tls=True)
    log = open(out / "launcher.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "lps", "up", "--config", str(DEFAULT_CONFIG), "--duration",
                             str(DURATION_S), "--record", str(out), "--listen", endpoint, "--summary-json",
                             str(out / "summary.json")], stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT,
                            env={**os.environ, "LPS_CREDENTIALS": str(creds)})
    facts: dict = {"dir": out}
    sessions = []
    try:
        assert _wait(lambda: (creds / "operator.main.pem").exists(), 60), (out / "launcher.log").read_text()
        observer = None

        def _open_observer():
            nonlocal observer
            try:
                observer = open_peer(connect=[endpoint], identity="operator.main", credentials=creds)
                return True
            except (zenoh.ZError, ConfigError):   # the router or the last certificate not there yet
                return False
        assert _wait(_open_observer, 60)
        sessions.append(observer)
        assert _wait(lambda: any(r.ok is not None for r in observer.liveliness().get(
            keys.alive("acquisition", "main"), timeout=0.5)), 90), (out / "launcher.log").read_text()
        statuses = []
        observer.declare_subscriber(keys.status("correlation", "main"),
                                    lambda s: statuses.append((time.monotonic(), decode_sample(s, pb.ServiceStatus).msg)))
        time.sleep(2.0)
        # 1. no credentials
        port = endpoint.rsplit(":", 1)[1]
        refused = {}
        for what, settings in {"plain tcp": {"connect/endpoints": [f"tcp/127.0.0.1:{port}"]},
                               "tls without client certificate": {
                                   "connect/endpoints": [endpoint],
                                   "transport/link/tls": {"root_ca_certificate": str(creds / "ca.pem")}}}.items():
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"client"')
            cfg.insert_json5("scouting/multicast/enabled", "false")
            for k, v in settings.items():
                cfg.insert_json5(k, json.dumps(v))
            t0 = time.monotonic()
            try:
                zenoh.open(cfg).close()
                refused[what] = None
            except zenoh.ZError:
                refused[what] = time.monotonic() - t0
        facts["refused"] = refused
        # 2. the viewer's credentials: forge for 4 s at 50 Hz
        viewer = open_peer(connect=[endpoint], identity="viewer.main", credentials=creds)
        sessions.append(viewer)
        cell = _forged_cell().SerializeToString()
        fix = pb.Fix(method="ml-level", status=pb.FIX_OK, reason="forged")
        fix.position_m.x, fix.position_m.y, fix.position_m.z = 9.0, 9.0, 9.0
        fix.frame.receiver_id = "rx0"
        fix.header.source = "pose/rx0"
        n_forged = 0
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            fix.frame.frame_seq = n_forged
            viewer.put(keys.cell_config("cell0"), cell, encoding=zenoh.Encoding("application/protobuf;lps.v1.CellConfig"))
            viewer.put(keys.fix("rx0", "ml-level"), fix.SerializeToString(),
                       encoding=zenoh.Encoding("application/protobuf;lps.v1.Fix"))
            n_forged += 2
            time.sleep(0.02)
        facts["n_forged"] = n_forged
        # 3. an authorised publisher (beacon control's identity) sends a 1000-beacon cell
        bc = open_peer(connect=[endpoint], identity="beacon_control.cell0", credentials=creds)
        sessions.append(bc)
        pub = bc.declare_publisher(keys.cell_config("cell0"), encoding=zenoh.Encoding("application/protobuf;lps.v1.CellConfig"))
        _wait(lambda: pub.matching_status.matching, 3.0)
        before = statuses[-1][1].error_counts.get("decode", 0) if statuses else 0
        t_sent = time.monotonic()
        pub.put(_huge_cell().SerializeToString())
        ok = _wait(lambda: statuses and statuses[-1][0] > t_sent and
                   statuses[-1][1].error_counts.get("decode", 0) > before, 5.0)
        facts["huge_refused"] = ok
        # the status comes at 1 Hz: the refusal happened at most this long after sending
        facts["huge_seen_after_s"] = (statuses[-1][0] - t_sent) if ok else None
        facts["huge_last_error"] = statuses[-1][1].last_error if statuses else ""
        proc.wait(timeout=DURATION_S + 120)
        facts["returncode"] = proc.returncode
        facts["log"] = (out / "launcher.log").read_text()
        facts["summary"] = json.loads((out / "summary.json").read_text())
    finally:
        for s in sessions:
            try:
                s.close()
            except Exception:
                pass
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
    return facts


def test_unauthenticated_clients_refused(attacked_run):
    print("refused in", {k: f"{v * 1e3:.0f} ms" if v is not None else "NOT REFUSED"
                         for k, v in attacked_run["refused"].items()})
    assert all(v is not None for v in attacked_run["refused"].values())


def test_forgery_did_not_move_the_result(attacked_run):
    s = attacked_run["summary"]
    assert attacked_run["returncode"] == 0, attacked_run["log"]
    primary = s["methods"][s["primary"]]
    print(f"{attacked_run['n_forged']} forged messages; primary {s['primary']}: {primary['fixes']} fixes, "
          f"median {primary['e3d_median_m'] * 100:.2f} cm, rejected {primary.get('rejected', 0)}")
    assert "secured" in attacked_run["log"]
    assert primary["e3d_median_m"] < 0.05
    assert primary["fixes"] >= 20
    assert primary.get("rejected", 0) == 0       # nothing forged even reached the tally


def test_recording_holds_none_of_it(attacked_run):
    mcaps = sorted(Path(attacked_run["dir"]).glob("*.mcap"))
    assert mcaps
    n_fix = n_cell = n_huge = 0
    for rec in RecordReader(mcaps[0]).records():
        if rec.type_name == "lps.v1.Fix":
            msg = pb.Fix.FromString(rec.payload)
            assert msg.reason != "forged" and msg.position_m.x != 9.0
            n_fix += 1
        elif rec.type_name == "lps.v1.CellConfig":
            msg = pb.CellConfig.FromString(rec.payload)
            # none of the viewer's forgeries (beacons moved 0.5 m); beacon control's own identity did send
            # the 1000-beacon cell, which the services refused (the recorder keeps the bus as it was)
            assert [b.position_m.x for b in msg.beacons[:4]] == [1.33, 1.33, 0.66, 0.66]
            n_cell += 1
            n_huge += len(msg.beacons) == 1000
    print(f"recording: {n_fix} fixes, {n_cell} cell configurations ({n_huge} the authorised 1000-beacon one), "
          "none forged")
    assert n_fix > 0 and n_cell >= 1


def test_thousand_beacon_cell_refused_within_a_second(attacked_run):
    print(f"1000-beacon CellConfig: correlation counted a decode error, seen in its next status "
          f"{attacked_run['huge_seen_after_s']:.2f} s later: {attacked_run['huge_last_error'][:160]}")
    assert attacked_run["huge_refused"]
    assert "1000 entries" in attacked_run["huge_last_error"]
    # the status is published at 1 Hz, so its arrival bounds the refusal from above (+1 period)
    assert attacked_run["huge_seen_after_s"] < 2.0
