"""Issue 15: ``[deployment] pose_groups`` splits the pose methods over processes (g0, g1, …), each serving
every receiver with its group's methods, each with its own identity and the pose grants of every receiver."""

from __future__ import annotations

from pathlib import Path

import pytest

from lps.config import Deployment, pose_groups, stage_instances
from lps.errors import ConfigError

ROOT = Path(__file__).parents[1]


def _dep(groups, **deployment) -> Deployment:
    from lps.config import read_toml

    data = read_toml(ROOT / "deploy" / "realtime-20hz.toml")
    data["deployment"] = {"name": "t", **deployment}
    if groups is not None:
        data["deployment"]["pose_groups"] = groups
    else:
        data["deployment"].pop("pose_groups", None)
    return Deployment(path=ROOT / "deploy" / "realtime-20hz.toml", data=data)


def test_groups_are_instances_with_their_methods():
    dep = _dep([["aoa", "ml-level", "track-level"], ["ml", "ippe", "track"]])
    assert stage_instances(dep, "pose") == ["g0", "g1"]
    assert pose_groups(dep) == {"g0": ["aoa", "ml-level", "track-level"], "g1": ["ml", "ippe", "track"]}
    assert stage_instances(dep, "image_points") == ["main"]


def test_no_groups_is_the_default():
    dep = _dep(None)
    assert pose_groups(dep) is None
    assert stage_instances(dep, "pose") == ["main"]


@pytest.mark.parametrize("groups,where", [
    ([["aoa", "ml-level", "ml", "ippe"], ["track"]], "no group"),          # track-level left out
    ([["aoa", "ml-level", "ml", "ippe", "track"], ["track", "track-level"]], "already in group 0"),
    ([["aoa", "ml-level", "ml", "ippe", "track", "track-level", "epnp"]], "not one of pose.methods"),
    ([[]], "non-empty list"),
    (["aoa"], "non-empty list"),
])
def test_bad_groups_say_what(groups, where):
    with pytest.raises(ConfigError, match=where):
        stage_instances(_dep(groups), "pose")


def test_groups_and_pose_replicas_exclude_each_other():
    with pytest.raises(ConfigError, match="replicas.pose"):
        stage_instances(_dep([["aoa", "ml-level", "ml", "ippe", "track", "track-level"]], replicas={"pose": 2}),
                        "pose")


def test_each_group_has_its_identity_and_every_receivers_pose_grants():
    from lps.bus import keys
    from lps.config import _services
    from lps.security.acl import service_grants

    dep = _dep([["aoa", "ml-level", "track-level"], ["ml", "ippe", "track"]])
    dep.receivers  # noqa: B018 - the receivers table parses
    services = _services(dep)
    assert ("pose", "g0") in services and ("pose", "g1") in services and ("pose", "main") not in services
    for inst in ("g0", "g1"):
        g = service_grants(dep, "pose", inst)
        for rx in dep.receivers:
            assert keys.image_points(rx) in g.subscribe
            assert f"lps/v1/rx/{rx}/fix/*" in g.publish


def test_two_pose_groups_on_a_secured_bus(tmp_path):
    """``lps up`` with two pose groups (mTLS, one identity each): every frame's fix of every method, each
    method's fixes published by its own group's process only."""
    import os
    import subprocess
    import sys
    from collections import defaultdict

    from lps.recording.reader import RecordReader

    text = (ROOT / "deploy" / "realtime-20hz.toml").read_text().replace(
        'name = "realtime-20hz"\n',
        'name = "groups"\npose_groups = [["aoa", "ml-level", "track-level"], ["ml", "ippe", "track"]]\n', 1)
    # 10 Hz: the test is about the groups' routing and identities; g1 holds track (~45 ms a frame), which a
    # loaded CI machine need not keep up with at 20 Hz
    assert "\nperiod_s = 0.05\n" in text
    text = text.replace("\nperiod_s = 0.05\n", "\nperiod_s = 0.1\n", 1)
    text = text.replace('zenoh_config = "zenoh/peer.json5"', f'zenoh_config = "{ROOT / "deploy" / "zenoh" / "peer.json5"}"')
    cfg = tmp_path / "groups.toml"
    cfg.write_text(text)
    res = subprocess.run([sys.executable, "-m", "lps", "up", "--config", str(cfg), "--duration", "6", "--record",
                          str(tmp_path / "rec"), "--view", "none"], cwd=ROOT, capture_output=True, text=True,
                         timeout=240, env={**os.environ, "LPS_CREDENTIALS": str(tmp_path / "credentials")})
    assert res.returncode == 0, res.stdout + res.stderr
    assert "pose/g0 up" in res.stderr + res.stdout and "pose/g1 up" in res.stderr + res.stdout
    sources, frames = defaultdict(set), defaultdict(set)
    (mcap,) = (tmp_path / "rec").glob("*.mcap")
    for rec, msg in RecordReader(mcap).messages():
        if rec.type_name == "lps.v1.Fix":
            sources[msg.method].add(msg.header.source)
            frames[msg.method].add(msg.frame.frame_seq)
    g = {"aoa": "pose/g0", "ml-level": "pose/g0", "track-level": "pose/g0", "ml": "pose/g1", "ippe": "pose/g1",
         "track": "pose/g1"}
    assert {m: s for m, s in sources.items()} == {m: {s} for m, s in g.items()}
    # both groups solve the frames (6 s at 10 Hz, less start-up); a loaded machine may drop a few late
    # (counted as late_dropped: this test is about the groups' routing and identities, not their speed)
    n = max(len(f) for f in frames.values())
    assert n >= 25
    assert all(len(f) >= 0.9 * n for f in frames.values()), {m: len(f) for m, f in frames.items()}
