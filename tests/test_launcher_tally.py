"""The launcher's tally (lps.launcher.up.Tally): fixes scored against the truth that arrives before or after
them, for receivers and for centralized targets (lps/v1/target/<target>/truth)."""

import numpy as np
import pytest

from lps.launcher.up import Tally
from lps.msg import pb


def _truth(seq, xyz, rx="rx0"):
    m = pb.GroundTruth()
    m.frame.receiver_id, m.frame.frame_seq = rx, seq
    m.position_m.x, m.position_m.y, m.position_m.z = xyz
    return m


def _fix(seq, xyz, method, target="", status=pb.FIX_OK, rx="rx0"):
    m = pb.Fix(method=method, target_id=target, status=status)
    m.frame.receiver_id, m.frame.frame_seq = rx, seq
    m.position_m.x, m.position_m.y, m.position_m.z = xyz
    return m


def test_target_fixes_scored_whichever_arrives_first():
    t = Tally()
    t.on_target_fix(_fix(3, (1.0, 1.0, 1.0), "ekf", "T1", rx="centralized"))      # before its truth
    t.on_target_truth("T1", _truth(3, (1.0, 1.0, 1.03)))
    t.on_target_truth("T1", _truth(4, (2.0, 1.0, 1.0)))
    t.on_target_fix(_fix(4, (2.0, 1.04, 1.0), "ekf", "T1", rx="centralized"))      # after it
    t.on_target_fix(_fix(4, (0.0, 0.0, 0.0), "ekf", "T2", rx="centralized"))       # T2 has no truth: counted only
    t.on_target_fix(_fix(5, (0.0, 0.0, 0.0), "lse", "T1", status=pb.FIX_NO_FIX, rx="centralized"))
    assert t.errors_3d["T1:ekf"] == pytest.approx([0.03, 0.04])
    assert t.fixes["T1:ekf"] == 2 and t.fixes["T2:ekf"] == 1 and "T2:ekf" not in t.errors_3d
    assert t.no_fix["T1:lse"] == 1
    # a receiver's truth does not score a target with the same frame number, nor the reverse
    t.on_truth(_truth(4, (9.0, 9.0, 9.0)))
    t.on_fix(_fix(4, (9.0, 9.0, 9.1), "aoa"))
    assert t.errors_3d["aoa"] == pytest.approx([0.1]) and len(t.errors_3d["T1:ekf"]) == 2
    assert np.isfinite(t.errors_3d["aoa"]).all()


def test_empty_nan_and_foreign_fixes_are_not_counted_ok():
    """FixStatus 0 is FIX_STATUS_UNSPECIFIED: an empty Fix is no fix; a NaN position or a fix from a
    publisher that is not the deployment's (or on another receiver's key) is rejected, never scored."""
    from lps.bus import keys

    t = Tally(sources={"pose/rx0"})
    t.on_truth(_truth(1, (1.0, 1.0, 0.0)))
    empty = pb.Fix(method="aoa")
    empty.header.source = "pose/rx0"
    assert empty.status == pb.FIX_STATUS_UNSPECIFIED
    t.on_fix(empty, keys.fix("", "aoa"))
    nan = _fix(1, (float("nan"), 1.0, 0.0), "aoa")
    nan.header.source = "pose/rx0"
    t.on_fix(nan, keys.fix("rx0", "aoa"))
    foreign = _fix(1, (5.0, 5.0, 5.0), "aoa")
    foreign.header.source = "attacker/x"
    t.on_fix(foreign, keys.fix("rx0", "aoa"))
    misrouted = _fix(1, (5.0, 5.0, 5.0), "aoa", rx="rx0")
    misrouted.header.source = "pose/rx0"
    t.on_fix(misrouted, keys.fix("rx1", "aoa"))
    good = _fix(1, (1.0, 1.0, 0.02), "aoa")
    good.header.source = "pose/rx0"
    t.on_fix(good, keys.fix("rx0", "aoa"))
    assert t.no_fix["aoa"] == 1 and t.rejected["aoa"] == 3 and t.fixes["aoa"] == 1
    assert t.errors_3d["aoa"] == pytest.approx([0.02])
