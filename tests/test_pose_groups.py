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
