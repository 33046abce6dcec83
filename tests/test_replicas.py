"""Replicas of a stage share the receivers, and take over a dead replica's receivers.

Rendezvous hashing (lps.bus.replicas) is checked as a function; then (``lps.launcher.takeover``, which
prints the same figures) two real ``pose`` processes on a real zenoh router (free loopback port) serve six
receivers whose image points it publishes
at 10 Hz: each receiver is served by exactly the replica the hash names, one replica is SIGKILLed,
its receivers are served by the other within 3 s, and the frames without a fix are counted: outside
the seconds of the handover, none but those the replicas themselves counted as ``late_dropped`` (or queue
overflow).
"""

from __future__ import annotations


import pytest

from lps.bus.replicas import assignment, owner

RECEIVERS = [f"rx{i}" for i in range(6)]
PERIOD_S = 0.1      # 10 Hz: what two busy cores sustain with the other helpers' load, so losses are the handover's
TAKEOVER_BOUND_S = 3.0


def test_rendezvous_is_deterministic_balanced_and_minimal():
    rxs = [f"rx{i:03d}" for i in range(400)]
    a3 = assignment(rxs, ["r0", "r1", "r2"])
    assert sorted(sum(a3.values(), [])) == sorted(rxs)                   # each receiver exactly once
    assert all(90 <= len(v) <= 180 for v in a3.values())                 # 133 expected; 3.3 sigma bounds
    assert assignment(rxs, ["r2", "r0", "r1"]) == a3                     # order of discovery is irrelevant
    a2 = assignment(rxs, ["r0", "r2"])
    for rx in rxs:   # r1 gone: only r1's receivers move, the others stay where they were
        if owner(rx, ["r0", "r1", "r2"]) != "r1":
            assert owner(rx, ["r0", "r2"]) == owner(rx, ["r0", "r1", "r2"])
    assert sum(len(v) for v in a2.values()) == len(rxs)
    assert owner("rx0", []) is None


@pytest.mark.slow
def test_two_pose_replicas_kill_one_the_other_takes_over(tmp_path):
    """lps.launcher.takeover.run: the real replicas, the real router; the figures it prints, asserted."""
    from lps.launcher.takeover import run

    r = run(n_receivers=len(RECEIVERS), rate_hz=1.0 / PERIOD_S, before_s=4.0, after_s=TAKEOVER_BOUND_S + 3.0,
            work_dir=tmp_path)
    print(r)
    # before the kill: every receiver served by exactly the replica the hash names
    assert all(r["served_before_kill"][rx] == [r["assignment"][rx]] for rx in RECEIVERS), r
    moved = r["moved"]
    assert moved and len(moved) < len(RECEIVERS), "the receivers should be shared by the two replicas"
    assert moved == [rx for rx in RECEIVERS if owner(rx, ["r0", "r1"]) == "r1"]
    assert r["takeover_max_s"] is not None and r["takeover_max_s"] <= TAKEOVER_BOUND_S, r["takeover_s"]
    late = sum(r["dropped_counted_by_replicas"].values())
    # nothing lost outside the handover but what the replicas counted themselves as too late (a loaded machine)
    assert r["lost_outside_window"] <= late, r
    assert r["lost_in_handover_window"] <= len(moved) * (r["takeover_max_s"] + 0.7) / PERIOD_S + late
    assert r["frames_sent"] >= len(RECEIVERS) * (4.0 + TAKEOVER_BOUND_S) / PERIOD_S * 0.8
