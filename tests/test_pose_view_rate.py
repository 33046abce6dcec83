"""``[pose] pose_rate_hz``: the pose service's foxglove.PoseInFrame decimated by acquisition time."""

from types import SimpleNamespace

from services.pose import PoseService


def _svc(rate_hz: float):
    return SimpleNamespace(pose_period_ns=int(round(1e9 / rate_hz)) if rate_hz else 0, next_pose_ns={})


def test_every_fix_without_a_rate():
    s = _svc(0.0)
    assert all(PoseService._pose_due(s, "rx00", "aoa", t) for t in range(0, 10**9, 48_000_000))


def test_rate_by_acquisition_time_per_receiver_and_method():
    s = _svc(5.0)          # one per 200 ms of acquisition time
    frames = [k * 48_000_000 for k in range(105)]        # 5.04 s of 48 ms frames
    due = [t for t in frames if PoseService._pose_due(s, "rx00", "aoa", t)]
    assert due[0] == 0 and all(b - a >= 200_000_000 for a, b in zip(due, due[1:]))
    assert all(b - a < 200_000_000 + 48_000_000 for a, b in zip(due, due[1:]))   # the first frame past due
    assert len(due) == 21
    # another method, another receiver: their own schedules
    assert PoseService._pose_due(s, "rx00", "ml-level", frames[1])
    assert PoseService._pose_due(s, "rx01", "aoa", frames[1])
    # the same times again (a replay from the start): published again, not held for the old schedule
    assert PoseService._pose_due(s, "rx00", "aoa", 0)
