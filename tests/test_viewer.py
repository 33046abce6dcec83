"""Viewer core: messages to a rerun recording, read back with rerun's own reader; ``lps view``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import urllib.request
import uuid
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from mcap.writer import Writer
from rerun.chunk import RrdReader

from lps.conventions import rotation_from_euler
from lps.errors import RecordingError
from lps.msg import file_descriptor_set, pb
from lps.viewer.blueprint import default_blueprint
from lps.viewer.logger import (
    ViewerLogger,
    beam_cone_strips,
    covariance_ellipse_points,
    covariance_ellipsoid,
)
from lps.viewer.mcap_source import McapSource

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000
BEACONS = [(1.33, 0.66, 3.40), (1.33, 1.33, 3.40), (0.66, 1.33, 3.40), (0.66, 0.66, 3.40)]
IDS = ["b0", "b1", "b2", "b3"]
N_FRAMES = 10
FRAME_NS = 100_000_000  # 10 Hz acquisition


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------


def test_covariance_ellipsoid_reproduces_covariance():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    half, q = covariance_ellipsoid(cov, n_sigma=2.0)
    from scipy.spatial.transform import Rotation

    V = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(V @ np.diag((half / 2.0) ** 2) @ V.T, cov, atol=1e-10)


def test_covariance_ellipse_is_the_n_sigma_contour():
    cov = np.array([[4.0, 1.2], [1.2, 1.0]])
    c = np.array([0.3, -0.2])
    p = covariance_ellipse_points(c, cov, n_sigma=3.0)
    d = p - c
    m = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m, 9.0, rtol=1e-9)
    assert np.allclose(p[0], p[-1])  # closed


def test_beam_cone_has_the_half_angle():
    bore = np.array([0.2, 0.0, -1.0])
    strips = beam_cone_strips(np.array([1.0, 1.0, 3.0]), bore, math.radians(60.0), slant_m=0.5)
    d = bore / np.linalg.norm(bore)
    for g in strips[1:]:
        v = g[1] - g[0]
        assert math.isclose(np.linalg.norm(v), 0.5, rel_tol=1e-12)
        assert math.isclose(math.degrees(math.acos(v @ d / 0.5)), 60.0, abs_tol=1e-9)


# ---------------------------------------------------------------------------------------------
# Hand-built messages
# ---------------------------------------------------------------------------------------------


def _frame(seq: int) -> pb.FrameRef:
    return pb.FrameRef(receiver_id="rx1", frame_seq=seq, acq_time_ns=T0 + seq * FRAME_NS)


def _set3(v, xyz) -> None:
    v.x, v.y, v.z = (float(a) for a in xyz)


def truth_pose(seq: int):
    return np.array([0.8 + 0.02 * seq, 1.0, 0.6]), np.array([0.0, 0.0, 0.1 * seq])


def make_messages() -> list[tuple[str, object, int]]:
    """(key, message, log_time_ns) of a short simulated run, in publication order."""
    out = []
    cfg = pb.CellConfig(cell_id="c1", family="ls", code_length=1151, version=1)
    for bid, pos in zip(IDS, BEACONS):
        b = cfg.beacons.add(id=bid, beam_angle_deg=120.0)
        _set3(b.position_m, pos)
        _set3(b.boresight, (0, 0, -1))
    out.append(("lps/v1/cell/c1/config", cfg, T0 - 1))
    intr = pb.Intrinsics(h_ap_mm=2.6, side_mm=2.75, lam=1.0, radius_mm=3.9)
    for k in range(N_FRAMES):
        t = T0 + k * FRAME_NS + 5_000_000
        pos, rot = truth_pose(k)
        raw = pb.RawFrame(n_channels=3, n_samples=4, samples=b"\x00" * 24)
        raw.frame.CopyFrom(_frame(k))
        raw.gains.extend([1.0 + 0.1 * k, 2.0, 3.0])
        out.append(("lps/v1/rx/rx1/raw", raw, t))

        gt = pb.GroundTruth(snr_db=10.0)
        gt.frame.CopyFrom(_frame(k))
        _set3(gt.position_m, pos)
        _set3(gt.rotation_rad, rot)
        for i, bid in enumerate(IDS):
            gt.image_points.add(beacon_id=bid, x_mm=0.3 * i - 0.4, y_mm=0.2, valid=True)

        peaks = pb.CorrelationPeaks()
        peaks.frame.CopyFrom(_frame(k))
        for i, bid in enumerate(IDS):
            lost = bid == "b3" and 4 <= k < 7  # b3 disappears for three frames
            peaks.peaks.add(beacon_id=bid, lag_samples=100 + 10 * i, s=2.0, r=0.1, t=-0.1, p_x=0.05, p_y=-0.05,
                            psr_db=20.0 + i, snr_db=15.0 + i, detected=not lost,
                            reason="below threshold" if lost else "")

        n_lags = 64
        tr = pb.CorrelationTraces(first_lag=80, n_lags=n_lags)
        tr.frame.CopyFrom(_frame(k))
        tr.beacon_ids.extend(IDS)
        lag = np.arange(n_lags)
        base = np.exp(-0.5 * ((lag[None, :] - (20 + 10 * np.arange(4)[:, None])) / 2.0) ** 2)
        tr.s, tr.r, tr.t = ((f * base).astype("<f4").tobytes() for f in (2.0, 0.1, -0.1))

        ip = pb.ImagePoints(model="linear")
        ip.frame.CopyFrom(_frame(k))
        ip.intrinsics.CopyFrom(intr)
        for i, bid in enumerate(IDS):
            ip.points.add(beacon_id=bid, x_mm=0.3 * i - 0.39, y_mm=0.21, cov_xx_mm2=1e-4, cov_yy_mm2=2e-4,
                          cov_xy_mm2=2e-5, valid=not (bid == "b3" and 4 <= k < 7))

        fix = pb.Fix(method="aoa", status=pb.FIX_OK, residual_rms_mm=0.01)
        fix.frame.CopyFrom(_frame(k))
        if k == 5:
            fix.status, fix.reason = pb.FIX_NO_FIX, "too few beacons"
        else:
            _set3(fix.position_m, pos + [0.01, 0.0, 0.0])  # 1 cm error along x
            _set3(fix.rotation_rad, rot + [0.0, 0.0, math.radians(2.0)])
            fix.covariance.extend(np.diag([1e-4, 4e-4, 9e-4, 1e-3, 1e-3, 1e-3]).ravel())

        fused = pb.FusedFix(target_id="robot", status=pb.FIX_OK)
        fused.frame.CopyFrom(_frame(k))
        _set3(fused.position_m, pos)
        fused.covariance.extend(np.diag([1e-4, 1e-4, 4e-4]).ravel())
        fused.inputs_used.extend(["ir", "us"])
        us = pb.Fix(method="us", status=pb.FIX_OK, target_id="robot")
        us.frame.CopyFrom(_frame(k))
        _set3(us.position_m, pos + 0.02)
        us.covariance.extend(np.diag([4e-4, 4e-4, 1e-3]).ravel())

        # Truth after the fix on odd frames, before it on even ones: the join must work both ways.
        pair = [("lps/v1/rx/rx1/truth", gt, t), ("lps/v1/rx/rx1/fix/aoa", fix, t + 3)]
        out += pair if k % 2 == 0 else pair[::-1]
        out += [("lps/v1/rx/rx1/peaks", peaks, t + 1), ("lps/v1/rx/rx1/traces", tr, t + 1),
                ("lps/v1/rx/rx1/image_points", ip, t + 2), ("lps/v1/rx/rx1/fix/us", us, t + 3),
                ("lps/v1/fusion/robot/fix", fused, t + 4)]
        st = pb.ServiceStatus(service="pose", instance="0", errors=0 if k < 6 else 2, last_error="core: singular")
        if k >= 6:
            st.error_counts["core"] = 2
        out.append(("lps/v1/status/pose/0", st, t + 6))
    out.append(("lps/v1/events/acquisition/0",
                pb.Event(source="acquisition/0", level=pb.EVENT_WARNING, text="AGC saturated"), T0 + 5 * FRAME_NS))
    return out


EXPECTED = {
    "world/room", "world/beacons", "world/beacons/cones",
    "world/rx/rx1/fix/aoa", "world/rx/rx1/fix/aoa/body", "world/rx/rx1/fix/aoa/covariance",
    "world/rx/rx1/trajectory/aoa", "world/rx/rx1/truth", "world/rx/rx1/trajectory/truth",
    "world/fusion/robot/fused", "world/fusion/robot/fused/covariance", "world/fusion/robot/us",
    "world/fusion/robot/us/covariance", "world/fusion/robot/trajectory",
    "sensor/rx1/photodiode", "sensor/rx1/quadrants", "sensor/rx1/aperture", "sensor/rx1/image_points",
    "sensor/rx1/image_points/uncertainty", "sensor/rx1/truth",
    "correlation/rx1/b0/s", "correlation/rx1/b0/r", "correlation/rx1/b0/t", "correlation/rx1/b0/peak",
    "correlation/rx1/b3/s",
    "metrics/error_position_m/rx1/aoa", "metrics/error_rotation_deg/rx1/aoa", "metrics/fix_rate_hz/rx1/aoa",
    "metrics/residual_rms_mm/rx1/aoa", "metrics/snr_db/rx1/b0", "metrics/psr_db/rx1/b2",
    "metrics/agc_gain/rx1/v_sum", "metrics/agc_gain/rx1/v_BT", "metrics/service_errors/pose/0",
    "log/events", "log/status", "log/rx1/beacons", "log/rx1/fix", "log/config",
}
FRAME_ENTITIES = {"world/rx/rx1/fix/aoa/body", "sensor/rx1/image_points", "correlation/rx1/b0/s",
                  "metrics/error_position_m/rx1/aoa", "metrics/snr_db/rx1/b0", "metrics/agc_gain/rx1/v_sum"}


# ---------------------------------------------------------------------------------------------
# Reading .rrd files back
# ---------------------------------------------------------------------------------------------


class Rrd:
    """Entities of an .rrd file, read with rerun's RrdReader."""

    def __init__(self, path: Path):
        reader = RrdReader(path)
        self.blueprints = reader.blueprints()
        self.chunks: dict[str, list] = {}
        for ch in reader.stream():
            self.chunks.setdefault(ch.entity_path.lstrip("/"), []).append(ch)

    def rows(self, entity: str) -> int:
        return sum(c.num_rows for c in self.chunks.get(entity, []))

    def timelines(self, entity: str) -> set[str]:
        return {t for c in self.chunks.get(entity, []) for t in c.timeline_names}

    def column(self, entity: str, name: str) -> list:
        """Values of a component column, ordered by frame_seq when the entity has it."""
        rows = []
        for c in self.chunks.get(entity, []):
            b = c.to_record_batch()
            col = next((n for n in b.schema.names if n.endswith(name)), None)
            if col is None:
                continue
            seq = b.column("frame_seq").to_pylist() if "frame_seq" in b.schema.names else [0] * b.num_rows
            rows += zip(seq, b.column(col).to_pylist())
        return [v for _, v in sorted(rows, key=lambda r: r[0])]


def _log_all(path: Path, messages, **kw) -> ViewerLogger:
    rec = rr.RecordingStream("lps-test", recording_id=uuid.uuid4())
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=default_blueprint())
    logger = ViewerLogger(rec, **kw)
    for key, msg, t in messages:
        logger.handle(key, msg, t)
    rec.flush()
    rec.disconnect()
    return logger


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    path = tmp_path_factory.mktemp("viewer") / "direct.rrd"
    logger = _log_all(path, make_messages(), trace_rate_hz=2.0)
    return logger, Rrd(path)


def test_every_entity_has_data(logged):
    _, rrd = logged
    missing = sorted(e for e in EXPECTED if rrd.rows(e) == 0)
    assert not missing, f"entities without data: {missing}"
    assert rrd.blueprints, "the blueprint was not sent with the recording"


def test_timelines(logged):
    _, rrd = logged
    for e in FRAME_ENTITIES:
        assert {"acq_time", "frame_seq", "log_time"} <= rrd.timelines(e), e
    assert rrd.timelines("log/events") == {"log_time"}
    assert rrd.timelines("metrics/service_errors/pose/0") == {"log_time"}
    assert rrd.timelines("world/beacons") == set()  # static


def test_errors_against_truth(logged):
    _, rrd = logged
    err = np.concatenate(rrd.column("metrics/error_position_m/rx1/aoa", "scalars"))
    assert len(err) == N_FRAMES - 1  # frame 5 has no fix; the join works in both arrival orders
    np.testing.assert_allclose(err, 0.01, atol=1e-9)
    rot = np.concatenate(rrd.column("metrics/error_rotation_deg/rx1/aoa", "scalars"))
    np.testing.assert_allclose(rot, 2.0, atol=1e-6)


def test_fix_rate_and_gains(logged):
    _, rrd = logged
    rate = np.concatenate(rrd.column("metrics/fix_rate_hz/rx1/aoa", "scalars"))
    assert rate[0] == 0.0
    np.testing.assert_allclose(rate[2:5], 10.0)  # one good fix per 100 ms frame
    gains = np.concatenate(rrd.column("metrics/agc_gain/rx1/v_sum", "scalars"))
    np.testing.assert_allclose(gains, 1.0 + 0.1 * np.arange(N_FRAMES))


def test_traces_are_decimated(logged):
    _, rrd = logged
    # 10 frames at 10 Hz shown at 2 Hz: frames 0 and 5.
    assert rrd.rows("correlation/rx1/b0/s") == 2
    assert rrd.rows("correlation/rx1/b0/peak") == 2
    assert rrd.rows("metrics/snr_db/rx1/b0") == N_FRAMES


def test_trajectories_are_decimated_and_bounded(logged, tmp_path):
    _, rrd = logged
    # Re-logged at most at 2 Hz: at frames 1 and 6 (frame 5 has no aoa fix).
    assert [len(s[0]) for s in rrd.column("world/rx/rx1/trajectory/aoa", "strips")] == [2, 6]
    assert [len(s[0]) for s in rrd.column("world/rx/rx1/trajectory/truth", "strips")] == [2, 7]
    path = tmp_path / "bounded.rrd"
    _log_all(path, [m for m in make_messages() if m[0].endswith("/truth")], trajectory_len=3,
             trajectory_rate_hz=0.0)
    strips = Rrd(path).column("world/rx/rx1/trajectory/truth", "strips")
    assert [len(s[0]) for s in strips] == [2] + [3] * (N_FRAMES - 2)
    np.testing.assert_allclose(strips[-1][0], [truth_pose(k)[0] for k in range(N_FRAMES - 3, N_FRAMES)], atol=1e-6)


def test_covariance_ellipsoid_in_receiver_frame(logged):
    _, rrd = logged
    half = rrd.column("world/rx/rx1/fix/aoa/covariance", "half_sizes")[0][0]
    assert sorted(np.round(half, 9)) == pytest.approx([0.01, 0.02, 0.03])
    pose = rrd.column("world/rx/rx1/fix/aoa", "mat3x3")
    _, rot = truth_pose(0)
    R = rotation_from_euler(*(rot + [0.0, 0.0, math.radians(2.0)]))
    M = np.array(pose[0][0]).reshape(3, 3).T  # rerun stores mat3x3 column-major
    assert not np.allclose(R, R.T)
    np.testing.assert_allclose(M, R, atol=1e-6)


def _texts(rrd, entity: str) -> list[str]:
    return [t for row in rrd.column(entity, "text") for t in row]


def test_text_log(logged):
    _, rrd = logged
    beacons = " | ".join(_texts(rrd, "log/rx1/beacons"))
    assert "b3 not detected (below threshold)" in beacons and "b3 detected again" in beacons
    assert rrd.rows("log/rx1/beacons") == 2
    fix = " | ".join(_texts(rrd, "log/rx1/fix"))
    assert "FIX_NO_FIX (too few beacons)" in fix and "FIX_OK" in fix
    status = " | ".join(_texts(rrd, "log/status"))
    assert "errors 0 -> 2" in status and "core=2" in status and rrd.rows("log/status") == 1
    assert "AGC saturated" in _texts(rrd, "log/events")[0]


def test_image_points_and_truth(logged):
    _, rrd = logged
    pts = rrd.column("sensor/rx1/image_points", "positions")
    assert [len(p) for p in pts] == [4, 4, 4, 4, 3, 3, 3, 4, 4, 4]  # b3 invalid in frames 4-6
    np.testing.assert_allclose(np.array(pts[0]), [[0.3 * i - 0.39, 0.21] for i in range(4)], atol=1e-6)
    assert len(rrd.column("sensor/rx1/truth", "positions")[0]) == 4


def test_unknown_types_are_ignored_not_errors():
    rec = rr.RecordingStream("lps-test", recording_id=uuid.uuid4())
    logger = ViewerLogger(rec)
    assert logger.handle("lps/v1/rx/rx1/calibration_x", pb.Header(), T0) is False
    assert logger.ignored == {"lps.v1.Header": 1}


def test_bad_traces_raise_decode_error():
    from lps.errors import DecodeError

    rec = rr.RecordingStream("lps-test", recording_id=uuid.uuid4())
    tr = pb.CorrelationTraces(n_lags=10, s=b"\x00" * 8)
    tr.beacon_ids.append("b0")
    with pytest.raises(DecodeError, match="40"):
        ViewerLogger(rec).handle("lps/v1/rx/rx1/traces", tr, T0)


# ---------------------------------------------------------------------------------------------
# MCAP recordings and `lps view`
# ---------------------------------------------------------------------------------------------


def write_mcap(path: Path, messages, chunk_size: int = 4096) -> None:
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start(profile="", library="lps-test")
        schemas, channels = {}, {}
        for key, msg, t in messages:
            name = msg.DESCRIPTOR.full_name
            if name not in schemas:
                schemas[name] = w.register_schema(name=name, encoding="protobuf", data=file_descriptor_set(name))
            if key not in channels:
                channels[key] = w.register_channel(topic=key, message_encoding="protobuf", schema_id=schemas[name])
            w.add_message(channels[key], log_time=t, data=msg.SerializeToString(), publish_time=t)
        w.finish()


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    write_mcap(path, make_messages())
    return path


def run_view(*args, env=None):
    env = dict(os.environ if env is None else env)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    env["RERUN"] = "on"
    return subprocess.run([sys.executable, "-m", "lps", "view", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120, check=False)


def test_mcap_source_decodes_with_the_files_schemas(mcap_file):
    src = McapSource(mcap_file)
    items = list(src)
    assert len(items) == len(make_messages()) and src.summary.complete and not src.summary.undecodable
    _, _, msg = next(i for i in items if i[0] == "lps/v1/rx/rx1/fix/aoa")
    assert msg.DESCRIPTOR.full_name == "lps.v1.Fix" and not isinstance(msg, pb.Fix)  # a dynamic class
    assert msg.frame.receiver_id == "rx1"


def test_lps_view_save(mcap_file, tmp_path):
    out = tmp_path / "view.rrd"
    res = run_view(mcap_file, "--save", out)
    assert res.returncode == 0, res.stderr
    rrd = Rrd(out)
    missing = sorted(e for e in EXPECTED if rrd.rows(e) == 0)
    assert not missing, f"entities without data: {missing}\n{res.stderr}"
    assert rrd.blueprints
    np.testing.assert_allclose(np.concatenate(rrd.column("metrics/error_position_m/rx1/aoa", "scalars")), 0.01)
    # rerun's own checker: every archetype and component in the file is well formed.
    from lps.viewer import rerun_executable

    env = dict(os.environ, RERUN_APP_ONLY="true")
    check = subprocess.run([rerun_executable(), "rrd", "verify", str(out)], capture_output=True, text=True,
                           timeout=120, check=False, env=env)
    assert check.returncode == 0, check.stdout + check.stderr


def view_in_process(capsys, monkeypatch, *args):
    """``lps view`` through the real dispatcher, in this process (a subprocess costs seconds)."""
    from lps.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code = main(["view", *map(str, args)])
    return code, capsys.readouterr().err


def test_lps_view_default_saves_next_to_input_without_display(mcap_file, tmp_path, capsys, monkeypatch):
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(mcap_file.read_bytes())
    code, err = view_in_process(capsys, monkeypatch, copy)
    assert code == 0, err
    assert (tmp_path / "copy.rrd").stat().st_size > 0 and "wrote" in err
    assert Rrd(tmp_path / "copy.rrd").rows("world/rx/rx1/fix/aoa/body") == N_FRAMES


def test_truncated_mcap_reads_what_is_readable(mcap_file, tmp_path, capsys, monkeypatch):
    data = mcap_file.read_bytes()
    cut = tmp_path / "cut.mcap"
    # Footer: opcode, length, summary_start (u64), summary_offset_start (u64), crc (u32); then magic.
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    assert 0 < summary_start < len(data)
    cut.write_bytes(data[: summary_start // 2])  # in the middle of the data section
    src = McapSource(cut)
    items = list(src)
    assert 0 < len(items) < len(make_messages())
    assert src.summary.truncated and src.summary.error
    with pytest.raises(RecordingError, match="truncated"):
        list(McapSource(cut, strict=True))

    out = tmp_path / "cut.rrd"
    code, err = view_in_process(capsys, monkeypatch, cut, "--save", out)
    assert code == 0, err
    assert "truncated" in err and f"{len(items)} messages" in err
    assert Rrd(out).rows("world/beacons") == 1

    code, err = view_in_process(capsys, monkeypatch, cut, "--save", out, "--strict")
    assert code == 2 and "truncated" in err and err.strip().splitlines()[-1].startswith("lps view: error:")


@pytest.mark.parametrize("content, expected", [(None, "no such file"), (b"hello, not an mcap\n", "not an MCAP"),
                                               (b"\x89MCAP0\r\n", "no decodable messages")])
def test_bad_inputs_give_one_clear_line(tmp_path, capsys, monkeypatch, content, expected):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    code, err = view_in_process(capsys, monkeypatch, path, "--save", tmp_path / "bad.rrd")
    assert code == 2
    assert expected in err
    assert err.strip().splitlines()[-1].startswith("lps view: error:")


# ---------------------------------------------------------------------------------------------
# Headless web serving
# ---------------------------------------------------------------------------------------------


def test_serve_web_binds_loopback_only():
    psutil = pytest.importorskip("psutil")
    from lps.viewer import free_port, serve_web

    rec = rr.RecordingStream("lps-test", recording_id=uuid.uuid4())
    grpc_port, web_port = free_port(), free_port()
    web = serve_web(rec, "127.0.0.1", web_port=web_port, grpc_port=grpc_port, default_blueprint=default_blueprint())
    try:
        ViewerLogger(rec).handle(*make_messages()[0])
        page = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10).read()
        assert b"<html" in page.lower()
        listening = {}
        for proc in (psutil.Process(), psutil.Process(web.process.pid)):
            for c in proc.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN:
                    listening[c.laddr.port] = c.laddr.ip
        assert listening.get(grpc_port) == "127.0.0.1" and listening.get(web_port) == "127.0.0.1", listening
        assert web.grpc_url == f"rerun+http://127.0.0.1:{grpc_port}/proxy" and str(grpc_port) in web.web_url
    finally:
        web.close()
        rec.disconnect()
    assert web.process is None


def test_centralized_targets_have_their_own_entities(tmp_path):
    """lps/v1/target/<t>/... (centralized LPS): each target's fixes and truth under world/target/<t>, the error
    against its own truth; two targets solved by the same method do not share an entity."""
    msgs = []
    for seq in range(3):
        for tid, x in (("T1", 1.0), ("T2", 2.0)):
            truth = pb.GroundTruth()
            truth.frame.receiver_id, truth.frame.frame_seq, truth.frame.acq_time_ns = "rxA", seq, 1_000 + seq
            truth.position_m.x, truth.position_m.y, truth.position_m.z = x, 0.5, 1.0
            msgs.append((f"lps/v1/target/{tid}/truth", truth, 10 + seq))
            fix = pb.Fix(method="ekf", target_id=tid, status=pb.FIX_OK)
            fix.frame.receiver_id, fix.frame.frame_seq, fix.frame.acq_time_ns = "centralized", seq, 1_000 + seq
            fix.position_m.x, fix.position_m.y, fix.position_m.z = x + 0.02, 0.5, 1.0
            msgs.append((f"lps/v1/target/{tid}/fix/ekf", fix, 11 + seq))
    path = tmp_path / "t.rrd"
    _log_all(path, msgs)
    rrd = Rrd(path)
    for tid in ("T1", "T2"):
        assert rrd.rows(f"world/target/{tid}/fix/ekf") > 0 and rrd.rows(f"world/target/{tid}/truth") > 0
        errs = np.concatenate(rrd.column(f"metrics/error_position_m/{tid}/ekf", "scalars"))
        np.testing.assert_allclose(errs, 0.02, atol=1e-9)
    assert not any(e.startswith("world/rx/") for e in rrd.chunks)


def test_leds_on_targets_ride_on_their_truth_not_in_world_beacons(tmp_path):
    """A CellConfig whose beacons carry target_id (centralized): those LEDs are logged in the target's body
    frame under world/target/<t>/truth/leds; world/beacons holds only the fixed beacons."""
    cfg = pb.CellConfig(cell_id="c", family="ls", code_length=1151, version=1)
    for bid, pos, tid in (("F1", (1.0, 1.0, 3.4), ""), ("T1-L1", (0.05, 0.0, 0.0), "T1"),
                          ("T1-L2", (-0.05, 0.0, 0.0), "T1")):
        b = cfg.beacons.add(id=bid, target_id=tid)
        b.position_m.x, b.position_m.y, b.position_m.z = pos
    path = tmp_path / "leds.rrd"
    _log_all(path, [("lps/v1/cell/c/config", cfg, 1)])
    rrd = Rrd(path)
    assert rrd.rows("world/target/T1/truth/leds") > 0
    pos = np.concatenate(rrd.column("world/beacons", "positions"))
    assert np.allclose(pos, [[1.0, 1.0, 3.4]])
