"""The level-receiver model's goodness-of-fit test (issue 14): aoa, ml-level and track-level on a tilted
receiver give no confident fix (lps.pose._result.level_test), on a level one they keep their fixes."""

import numpy as np
import pytest
from scipy.stats import binom

from lps.conventions import project, rotation_from_euler
from lps.pose import solve
from lps.pose._result import LEVEL_TEST_ALPHA, level_rejected, level_test
from lps.pose.batch import solve_level_frames
from lps.pose.tracking import PoseTracker

B = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
T = np.array([0.9, 1.1, 0.3])
SIGMA = 3e-4     # mm: the image-point noise of a 50 dB frame (order of magnitude)


def frame(tilt_deg, rng, sigma=SIGMA):
    R = rotation_from_euler(np.radians(tilt_deg), 0.0, 0.7)
    p = project(B, T, R, 2.6) + rng.normal(0.0, sigma, (len(B), 2))
    return p, np.tile(np.eye(2) * sigma**2, (len(B), 1, 1))


def test_level_test_quantile_and_no_redundancy():
    assert level_test(18.0, 4) is None                 # chi2_4(0.999) = 18.47
    assert level_test(19.0, 4).startswith("not level: chi2 = 19 > 18.5 (dof 4")
    assert level_test(1e9, 0) is None                  # no spare equation: nothing to test


@pytest.mark.parametrize("tilt, ok", [(0.0, True), (1.7, False), (5.0, False)])
def test_level_methods_on_a_tilted_receiver_at_50_db(tilt, ok):
    rng = np.random.default_rng(3)
    p, C = frame(tilt, rng)
    for method, cons in (("ml", {"level": True}), ("aoa", None)):
        r = solve(B, p, 2.6, method, C, constraints=cons)
        if ok:
            assert r.status == "ok", r.reason
            assert np.linalg.norm(r.position_m - T) < 0.01
        else:
            assert r.status == "no_fix" and r.reason.startswith("not level"), (method, r.status, r.reason)
            assert r.position_m is None and level_rejected(r)
    # the 6-DoF ml is not a level method: it keeps its fix
    r6 = solve(B, p, 2.6, "ml", C)
    assert r6.has_pose


def test_batched_level_path_rejects_as_solve_does():
    rng = np.random.default_rng(4)
    frames = [frame(t, rng) for t in (0.0, 1.7, 0.0, 5.0)]
    P = np.array([f[0] for f in frames])
    C = np.array([f[1] for f in frames])
    ml, ao = solve_level_frames(B, P, 2.6, C, [None] * 4, [None] * 4)
    for k in range(4):
        for got, method, cons in ((ml[k], "ml", {"level": True}), (ao[k], "aoa", None)):
            ref = solve(B, P[k], 2.6, method, C[k], constraints=cons)
            if got is None:      # left to solve()
                continue
            assert got.status == ref.status and got.reason == ref.reason, (k, method, got.reason, ref.reason)
    assert ml[1].status == "no_fix" and ml[1].reason.startswith("not level")
    assert ml[0].status == "ok" and ml[2].status == "ok"


def test_false_alarm_rate_on_a_level_receiver_is_alpha():
    """Level frames with the noise as stated: the rejection count is Binomial(F, alpha)."""
    rng = np.random.default_rng(5)
    F = 1500
    R = rotation_from_euler(0.0, 0.0, 0.7)
    P = project(B, T, R, 2.6)[None] + rng.normal(0.0, SIGMA, (F, len(B), 2))
    C = np.tile(np.eye(2) * SIGMA**2, (F, len(B), 1, 1))
    ml, _ = solve_level_frames(B, P, 2.6, C, [None] * F, aoa=False)
    rejected = sum(1 for r in ml if r is not None and level_rejected(r))
    assert all(r is None or r.status in ("ok", "no_fix") for r in ml)
    # a two-sided 99.9 % band of Binomial(1500, 1e-3): [0, 6]
    assert rejected <= binom.ppf(0.999, F, LEVEL_TEST_ALPHA)
    # and the test has power: the same frames with a 3 deg tilt are all rejected
    Rt = rotation_from_euler(np.radians(3.0), 0.0, 0.7)
    Pt = project(B, T, Rt, 2.6)[None] + rng.normal(0.0, SIGMA, (50, len(B), 2))
    mlt, _ = solve_level_frames(B, Pt, 2.6, C[:50], [None] * 50, aoa=False)
    assert all(r is None or level_rejected(r) for r in mlt), [r.status for r in mlt if r is not None]


def test_track_level_coasts_through_a_rejected_frame():
    rng = np.random.default_rng(6)
    trk = PoseTracker(2.6, level=True)
    for k in range(5):
        p, C = frame(0.0, rng)
        r = trk.update(0.05 * k, B, p, C)
        assert r.status == "ok", r.reason
    x_before = trk.ekf.x.copy()
    p, C = frame(3.0, rng)                     # tilted: the level model is rejected, no update
    frame_fix = solve(B, p, 2.6, "ml", C, constraints={"level": True})
    assert level_rejected(frame_fix)
    r = trk.update(0.25, B, p, C, frame_fix=frame_fix)
    assert r.status == "ok" and "level fix is rejected" in r.reason and "prediction only" in r.reason
    assert not r.used.any()
    # a prediction only: with the tracker's constant-velocity model from a still receiver, about where it was
    assert np.linalg.norm(r.position_m - x_before[:3, 0]) < 0.01
    # a tilted receiver for longer than the coast limit: the track is dropped (no_fix), not held confidently
    for k in range(1, 40):
        p, C = frame(3.0, rng)
        r = trk.update(0.25 + 0.05 * k, B, p, C)
    assert r.status == "no_fix"


def test_solve_batch_level_rejects_as_solve_does():
    from lps.pose import solve_batch

    rng = np.random.default_rng(7)
    frames = [frame(t, rng) for t in (0.0, 2.0, 0.0)]
    P = np.array([f[0] for f in frames])
    C = np.array([f[1] for f in frames])
    got = solve_batch(B, P, 2.6, "ml", C, constraints={"level": True})
    for k in range(3):
        ref = solve(B, P[k], 2.6, "ml", C[k], constraints={"level": True})
        assert got[k].status == ref.status and got[k].reason == ref.reason
    assert [r.status for r in got] == ["ok", "no_fix", "ok"]
