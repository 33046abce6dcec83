"""Foxglove channels derived by the recorder: decodable with Foxglove's own schemas (no project code),
geometrically right (frames, covariance conversion, ellipsoids, cones), and what rerun's MCAP import turns
into drawable entities."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lps.conventions import rotation_from_euler
from lps.msg import pb
from lps.recording.foxglove import (
    FoxgloveDeriver,
    add_foxglove_channels,
    euler_jacobian_world,
    pose_covariance_rotvec,
    read_point_cloud_xyz,
)
from lps.recording.reader import RecordReader

ROOT = Path(__file__).resolve().parents[1]
# LPS_SAMPLE_MCAP: run these on another recording (e.g. a fresh `lps up --record`)
SAMPLE = Path(os.environ.get("LPS_SAMPLE_MCAP") or ROOT / "recordings" / "sample" / "default-10s.mcap")

DECODE_FOXGLOVE = r"""
import sys, json
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
out = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        if not channel.topic.startswith("foxglove/"):
            continue
        c = out.setdefault(channel.topic, {"schema": schema.name, "n": 0, "frames": []})
        c["n"] += 1
        if schema.name == "foxglove.FrameTransform":
            c["frames"].append([decoded.parent_frame_id, decoded.child_frame_id])
        elif schema.name == "foxglove.Odometry":
            c["cov_len"] = len(decoded.pose_covariance)
        elif schema.name == "foxglove.SceneUpdate" and decoded.entities:
            c["entities"] = sorted({e.id for e in decoded.entities})
assert not any(m.split(".")[0] in ("lps", "services") for m in sys.modules), "imported project"
print(json.dumps(out))
"""


def _fox_sample(tmp_path) -> Path:
    """The shipped sample with Foxglove channels: as recorded when it has them, else added offline
    (the same deriver the recorder runs)."""
    if any(r.topic.startswith("foxglove/") for r in RecordReader(SAMPLE).records()):
        return SAMPLE
    out = tmp_path / "sample-foxglove.mcap"
    add_foxglove_channels(SAMPLE, out)
    return out


def test_foxglove_channels_decode_with_foxglove_schemas_alone(tmp_path):
    path = _fox_sample(tmp_path)
    res = subprocess.run([sys.executable, "-I", "-c", DECODE_FOXGLOVE, str(path)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    methods = {r.topic.rsplit("/", 1)[1] for r in RecordReader(SAMPLE).records() if r.type_name == "lps.v1.Fix"}
    assert len(methods) >= 3
    for m in methods:
        tf = out[f"foxglove/rx/rx0/tf/{m}"]
        assert tf["schema"] == "foxglove.FrameTransform" and tf["n"] >= 10
        assert {tuple(f) for f in tf["frames"]} == {("world", f"rx0/{m}")}
        assert out[f"foxglove/rx/rx0/odom/{m}"]["cov_len"] == 36
        assert out[f"foxglove/rx/rx0/trail/{m}"]["schema"] == "foxglove.PointCloud"
    assert out["foxglove/rx/rx0/tf/truth"]["frames"][0] == ["world", "rx0/truth"]
    scene = out["foxglove/cell/cell0/scene"]
    assert scene["schema"] == "foxglove.SceneUpdate"
    assert "cell0/room" in scene["entities"] and sum(e.startswith("cell0/beacon/") for e in scene["entities"]) == 4
    assert out["foxglove/log"]["schema"] == "foxglove.Log" and out["foxglove/log"]["n"] >= 1
    assert any(e.endswith("/covariance") for e in out["foxglove/rx/rx0/scene"]["entities"])


def test_euler_covariance_to_world_axis_rotations_matches_a_sampled_distribution():
    """T·Σ·Tᵀ against sampling: draw Euler perturbations, map each to the world-axis rotation vector of
    R'·Rᵀ with scipy, and compare covariances (first order: small σ)."""
    rng = np.random.default_rng(3)
    euler = np.array([0.3, -0.2, 2.1])
    L = rng.normal(size=(6, 6)) * np.r_[[1e-2] * 3, [2e-3] * 3][:, None]
    cov = L @ L.T
    d = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    R0 = rotation_from_euler(*euler)
    rv = np.array([Rotation.from_matrix(rotation_from_euler(*(euler + di[3:])) @ R0.T).as_rotvec() for di in d])
    sampled = np.cov(np.c_[d[:, :3], rv].T)
    got = pose_covariance_rotvec(cov, euler)
    sd = np.sqrt(np.outer(np.diag(sampled), np.diag(sampled)))
    # sampling error of a correlation with n = 20000 is ~1/sqrt(n) = 0.007; 5 of those
    assert np.max(np.abs(got - sampled) / sd) < 0.035
    assert np.allclose(euler_jacobian_world(0.0, 0.0, 0.0), np.eye(3))


def _cell_msg():
    return next(m for r, m in RecordReader(SAMPLE).messages() if r.type_name == "lps.v1.CellConfig")


def test_scene_cones_point_along_the_boresight_and_beacons_sit_where_configured():
    cell = _cell_msg()
    out = dict(FoxgloveDeriver().derive("lps/v1/cell/cell0/config", cell, 1))
    scene = out["foxglove/cell/cell0/scene"]
    for b in cell.beacons:
        ent = next(e for e in scene.entities if e.id == f"cell0/beacon/{b.id}")
        s, c = ent.spheres[0].pose.position, ent.cylinders[0]
        assert (s.x, s.y, s.z) == pytest.approx((b.position_m.x, b.position_m.y, b.position_m.z))
        q = c.pose.orientation
        apex_dir = Rotation.from_quat([q.x, q.y, q.z, q.w]).apply([0, 0, 1])   # local +z: towards the apex
        centre = np.array([c.pose.position.x, c.pose.position.y, c.pose.position.z])
        apex = centre + apex_dir * c.size.z / 2
        assert np.allclose(apex, [b.position_m.x, b.position_m.y, b.position_m.z], atol=1e-9)
        bore = np.array([b.boresight.x, b.boresight.y, b.boresight.z]) if b.HasField("boresight") else [0, 0, -1]
        assert np.allclose(-apex_dir, bore / np.linalg.norm(bore), atol=1e-9)
        half = math.atan2(c.size.x / 2, c.size.z)
        assert math.degrees(2 * half) == pytest.approx(b.beam_angle_deg)
        assert c.top_scale == 0.0 and c.bottom_scale == 1.0
    pts = read_point_cloud_xyz(out["foxglove/cell/cell0/beacons"])
    assert np.allclose(pts, [[b.position_m.x, b.position_m.y, b.position_m.z] for b in cell.beacons], atol=1e-6)


def test_fix_ellipsoid_is_the_95_percent_region_and_a_lost_fix_clears_it():
    fix = next(m for r, m in RecordReader(SAMPLE).messages() if r.type_name == "lps.v1.Fix" and m.status == pb.FIX_OK
               and len(m.covariance) == 36)
    d = FoxgloveDeriver()
    out = dict(d.derive(f"lps/v1/rx/rx0/fix/{fix.method}", fix, 1))
    sph = out["foxglove/rx/rx0/scene"].entities[0].spheres[0]
    q = sph.pose.orientation
    V = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    half = np.array([sph.size.x, sph.size.y, sph.size.z]) / 2
    C = np.asarray(fix.covariance).reshape(6, 6)[:3, :3]
    # the ellipsoid {V diag(half) u : |u| = 1} is {x : xᵀ C⁻¹ x = chi2_3(0.95)}: its axes' Mahalanobis radius
    from scipy.stats import chi2

    for k in range(3):
        x = V[:, k] * half[k]
        assert float(x @ np.linalg.solve(C, x)) == pytest.approx(chi2.ppf(0.95, 3), rel=1e-6)
    tf = out[f"foxglove/rx/rx0/tf/{fix.method}"]
    assert (tf.translation.x, tf.translation.y, tf.translation.z) == pytest.approx(
        (fix.position_m.x, fix.position_m.y, fix.position_m.z))
    lost = pb.Fix()
    lost.CopyFrom(fix)
    lost.status = pb.FIX_NO_FIX
    lost.reason = "fewer than 3 beacons"
    out2 = d.derive(f"lps/v1/rx/rx0/fix/{fix.method}", lost, 2)
    topics = [t for t, _ in out2]
    assert f"foxglove/rx/rx0/tf/{fix.method}" not in topics          # no frame for a fix that is not one
    dele = next(m for t, m in out2 if t == "foxglove/rx/rx0/scene")
    assert dele.deletions[0].id.endswith(f"{fix.method}/covariance")
    log = next(m for t, m in out2 if t == "foxglove/log")
    assert "no_fix" in log.message and "fewer than 3 beacons" in log.message


def test_add_foxglove_channels_is_idempotent(tmp_path):
    once = _fox_sample(tmp_path)
    twice = tmp_path / "twice.mcap"
    res = add_foxglove_channels(once, twice)
    assert res["derived"] == 0
    a = [(r.topic, r.payload) for r in RecordReader(once).records()]
    b = [(r.topic, r.payload) for r in RecordReader(twice).records()]
    assert a == b


@pytest.mark.skipif(shutil.which("rerun") is None and not (Path(sys.executable).parent / "rerun").exists(),
                    reason="no rerun CLI")
def test_rerun_mcap_import_draws_beacons_fixes_and_frames(tmp_path):
    """rerun's own MCAP importer (``rerun mcap convert``) makes Points3D of the beacons and of each method's
    trail, and Transform3D of each receiver frame."""
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    path = _fox_sample(tmp_path)
    rrd = tmp_path / "import.rrd"
    res = subprocess.run([rerun, "mcap", "convert", str(path), "-o", str(rrd)], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    printed = subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=300).stdout
    columns: dict[str, set] = {}
    for line in printed.splitlines():
        if " - /" in line and "data columns:" in line:
            entity = line.split(" - ", 1)[1].split(" ", 1)[0]
            cols = line.split("data columns: [", 1)[1].rstrip("]").split()
            columns.setdefault(entity, set()).update(cols)
    assert "Points3D:positions" in columns["/foxglove/cell/cell0/beacons"]
    assert "Points3D:colors" in columns["/foxglove/cell/cell0/beacons"]
    assert "Points3D:positions" in columns["/foxglove/rx/rx0/trail/ml-level"]
    assert "Transform3D:child_frame" in columns["/foxglove/rx/rx0/tf/ml-level"]
    assert "TextLog:text" in columns["/foxglove/log"]


def test_shipped_foxglove_layout_names_channels_the_default_deployment_records(tmp_path):
    layout = json.loads((ROOT / "deploy" / "foxglove" / "lps.json").read_text())
    panels = layout["configById"]
    recorded = {r.topic for r in RecordReader(_fox_sample(tmp_path)).records()}
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert set(three_d["topics"]) <= recorded, set(three_d["topics"]) - recorded
    assert next(v for k, v in panels.items() if k.startswith("RosOut!"))["topicToRender"] in recorded
    for k, v in panels.items():
        if k.startswith("Plot!"):
            for p in v["paths"]:
                assert p["value"].split('"')[1] in recorded, p["value"]

    def ids(node):
        return [node] if isinstance(node, str) else ids(node["first"]) + ids(node["second"])

    assert sorted(ids(layout["layout"])) == sorted(panels)


def test_recorder_foxglove_options_are_checked():
    from lps.errors import ConfigError
    from lps.recording.policy import RecorderOptions

    assert RecorderOptions.from_table({}).foxglove is True and RecorderOptions.from_table({}).foxglove_trail == 60
    assert RecorderOptions.from_table({"foxglove": False, "foxglove_trail": 0}).foxglove is False
    for bad, key in (({"foxglove": "yes"}, "recorder.foxglove"), ({"foxglove_trail": -1}, "recorder.foxglove_trail"),
                     ({"foxglove_trail": 2.5}, "recorder.foxglove_trail")):
        with pytest.raises(ConfigError, match=key):
            RecorderOptions.from_table(bad)


def test_a_centralized_target_fix_gets_the_target_frame():
    fix = next(m for r, m in RecordReader(SAMPLE).messages() if r.type_name == "lps.v1.Fix" and m.status == pb.FIX_OK)
    f = pb.Fix()
    f.CopyFrom(fix)
    f.target_id, f.method = "robot", "ml"
    out = dict(FoxgloveDeriver().derive("lps/v1/target/robot/fix/ml", f, 1))
    assert out["foxglove/target/robot/tf/ml"].child_frame_id == "robot/ml"
    assert "foxglove/target/robot/odom/ml" in out and not any(t.startswith("foxglove/rx/") for t in out)


def test_trail_clouds_are_rate_limited_by_stamp_but_keep_every_fix():
    """A trail cloud re-sends the whole trail: at most trail_rate_hz of them per method (by stamp), each
    holding every fix so far; 0 sends one per fix."""
    from lps.msg import lps_v1_pb2 as pb
    from lps.recording.foxglove import FoxgloveDeriver, read_point_cloud_xyz

    def fixes(n, dt_ns):
        for k in range(n):
            f = pb.Fix(method="ml-level", status=pb.FIX_OK)
            f.frame.receiver_id, f.frame.frame_seq = "rx0", k
            f.header.stamp_ns = 1_000_000_000 + k * dt_ns
            f.position_m.x, f.position_m.y, f.position_m.z = 0.01 * k, 0.0, 0.0
            yield f

    def trails(deriver):
        out = []
        for f in fixes(20, 50_000_000):          # 20 Hz for 1 s
            out += [m for t, m in deriver.derive("lps/v1/rx/rx0/fix/ml-level", f, f.header.stamp_ns)
                    if t == "foxglove/rx/rx0/trail/ml-level"]
        return out

    limited = trails(FoxgloveDeriver(trail=60, trail_rate_hz=2.0))
    assert len(limited) == 2                     # stamps 1.00 s and 1.50 s
    assert len(read_point_cloud_xyz(limited[-1])) == 11
    every = trails(FoxgloveDeriver(trail=60, trail_rate_hz=0.0))
    assert len(every) == 20 and len(read_point_cloud_xyz(every[-1])) == 20
