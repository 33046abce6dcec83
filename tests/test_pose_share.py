"""Issue 15: the trackers of a PoseStage share the frame's ml / ml-level fix instead of solving it again.

The shared fix must be the one the tracker would have solved: the fixes with and without sharing agree
(the same status, positions within ``POS_TOL_M``), update by update from the same tracker state and over a
whole stage run."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from lps.beacons.cell import CellConfig
from lps.conventions import project, rotation_from_euler
from lps.msg import pb
from lps.pipeline import PoseStage

METHODS = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]
# Two ML solves of one frame from different priors (the tracker's prediction, the ml method's last fix) reach
# the same minimum, each within the refinement's ~1e-9 m of it (a 1e-10 m step tolerance in the flat valley
# of four coplanar beacons; lps.pose.ml.refine_fast), but a damped path can stop on its step tolerance a few
# 1e-9 m short: 5.5e-9 m apart seen (seed 3, the second frame of track, both starts converged), so 1e-8 m
# (refine_fast's bound for two paths to the same minimum)
FIX_TOL_M = 1e-8
SIGMA_MM = 0.01          # the image-point noise of the default deployment (SNR 10 dB: ~0.010-0.011 mm)


def default_cell() -> CellConfig:
    from pathlib import Path

    from lps.config import read_toml

    return CellConfig.from_dict(read_toml(Path(__file__).parents[1] / "deploy" / "realtime-20hz.toml")["cell"])


def frames(cell: CellConfig, n: int, seed: int, tilt_rad: float = 0.0):
    """ImagePoints of a receiver on the default circle (20 Hz), noisy with SIGMA_MM."""
    rng = np.random.default_rng(seed)
    b = cell.beacon_positions_m()
    out = []
    for k in range(n):
        a = 2 * np.pi * 0.05 * k / 60.0
        t = np.array([1.0 + 0.25 * np.cos(a), 1.0 + 0.25 * np.sin(a), 0.0])
        R = rotation_from_euler(tilt_rad, 0.0, a + np.pi / 6)
        p = project(b, t, R, 2.6) + SIGMA_MM * rng.standard_normal((len(b), 2))
        msg = pb.ImagePoints(model="linear")
        msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = "rx0", k, 50_000_000 * (k + 1)
        msg.intrinsics.h_ap_mm = 2.6
        for bid, (x, y) in zip(cell.beacon_ids(), p):
            msg.points.add(beacon_id=bid, x_mm=float(x), y_mm=float(y), cov_xx_mm2=SIGMA_MM**2,
                           cov_yy_mm2=SIGMA_MM**2, valid=True, code=pb.IMAGE_POINT_USED, model="linear")
        out.append(msg)
    return out



def _counting_solve(monkeypatch):
    import lps.pose

    calls = []
    real = lps.pose.solve

    def solve(*a, **k):
        r = real(*a, **k)
        calls.append((r, a, k))
        return r

    monkeypatch.setattr(lps.pose, "solve", solve)
    return calls


def update_tol_m(trk, result) -> float:
    """How far the iterated update's answer may move when its start moves by ~1e-11 m: it stops when the MAP
    cost falls by at most ``1e-12 max(c, 1)`` a step (lps.pose.tracking), i.e. within ``sqrt(1e-12 c)``
    standard deviations of its minimum along the flattest direction; ``c`` is bounded by the chi-square
    99.9 % quantile of the 2n measurements, the standard deviation by the filter's largest position one."""
    from scipy.stats import chi2

    n = int(np.count_nonzero(result.used))
    sd_m = float(np.sqrt(np.max(np.linalg.eigvalsh(trk.ekf.P[:3, :3]))))
    return 1e-9 + np.sqrt(1e-12 * chi2.ppf(0.999, 2 * n)) * sd_m


def fix_tol_m(result) -> float:
    """How far apart two ML solves of one frame from different starts may stop: ``FIX_TOL_M``, or the float64
    limit of locating a minimum in a flat valley when that is larger: a cost known to ``eps c`` places the
    minimum within ``sqrt(2 eps c)`` standard deviations along the flattest direction (each solve; ``c`` bounded
    by the chi-square 99.9 % quantile of the 2n measurements, the standard deviation by the fix's largest
    position one)."""
    from scipy.stats import chi2

    n = int(np.count_nonzero(result.used))
    sd_m = float(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(result.covariance)[:3, :3]))))
    return max(FIX_TOL_M, 2.0 * np.sqrt(2.0 * np.finfo(float).eps * chi2.ppf(0.999, 2 * n)) * sd_m)


def _delta_m(x, y) -> float:
    return float(np.max(np.abs(np.asarray(x.position_m) - np.asarray(y.position_m))))


@pytest.mark.parametrize("tracker,tilt_rad,level_batch", [("track", 0.05, True), ("track-level", 0.0, False),
                                                         ("track-level", 0.0, True)])
def test_update_with_the_shared_fix_is_the_update_without(monkeypatch, tracker, tilt_rad, level_batch):
    """From the same tracker state, the update fed the frame's ml / ml-level fix (one ML solve fewer) uses
    the fix it would have solved (positions within ``FIX_TOL_M``) and gives the update that solves
    it itself: the same status, positions within ``update_tol_m`` (the iterated update's own convergence).
    ``level_batch``: ml-level from lps.pose.batch.solve_level_frames, which gives lps.pose.solve's answers
    to 1e-8 m (tests/test_pose_fleet.py): the shared fix is then within that of the tracker's own."""
    from lps.pipeline import FRAME_FIX_OF

    monkeypatch.setattr(PoseStage, "level_batch", level_batch)
    batch_tol_m = 1e-8 if level_batch and tracker == "track-level" else 0.0
    cell = default_cell()
    stage = PoseStage(cell, METHODS)
    partner = FRAME_FIX_OF[tracker][0]
    calls = _counting_solve(monkeypatch)
    shared = n = 0
    for msg in frames(cell, 30, seed=3, tilt_rad=tilt_rad):
        before = copy.deepcopy(stage.trackers.get(tracker))
        fixes = {f.method: f.result for f in stage.process(msg)}
        if before is None or not before.initialised:
            continue
        job = stage._begin(msg)
        args = (msg.frame.acq_time_ns * 1e-9, job["beacons"], job["pts"], job["cov"])
        del calls[:]
        own = copy.deepcopy(before).update(*args)
        own_solves = list(calls)
        del calls[:]
        trk = copy.deepcopy(before)
        with_fix = trk.update(*args, frame_fix=fixes[partner])
        n += 1
        assert own.status == with_fix.status == fixes[tracker].status
        # the stage shared exactly as this update did
        assert np.array_equal(with_fix.position_m, fixes[tracker].position_m)
        if len(calls) < len(own_solves):          # shared: one ML solve fewer
            shared += 1
            own_fix = own_solves[0][0]         # the update's own frame fix (prior: the prediction)
            assert _delta_m(own_fix, fixes[partner]) <= max(batch_tol_m, fix_tol_m(own_fix))
            scale = float(np.max(np.abs(own_fix.covariance)))
            assert np.max(np.abs(own_fix.covariance - fixes[partner].covariance)) <= 1e-6 * scale   # the level batch's bound
            assert _delta_m(own, with_fix) <= update_tol_m(trk, own) + batch_tol_m
        else:                                     # not shareable (a tie the prior breaks): the same solve
            assert _delta_m(own, with_fix) == 0.0
    assert n >= 25 and shared >= 0.6 * n, (n, shared)


def test_stage_with_and_without_sharing(monkeypatch):
    """A whole run of the default six methods: with sharing the methods that are not trackers give the same
    bytes, the trackers the same statuses and beacons, positions within the update's convergence
    accumulated over the run (sqrt(2e-12 n) of the widest standard deviation), covariances within 1e-4 relative."""
    cell = default_cell()
    msgs = frames(cell, 40, seed=5, tilt_rad=0.03)
    runs = {}
    for share in (True, False):
        monkeypatch.setattr(PoseStage, "share_frame_fix", share)
        stage = PoseStage(cell, METHODS)
        runs[share] = [stage.process(m) for m in msgs]
    n_ok = 0
    for a, b in zip(runs[True], runs[False]):
        for x, y in zip(a, b):
            assert x.method == y.method and x.fix.status == y.fix.status, (x.method, x.fix.reason, y.fix.reason)
            assert list(x.fix.beacons_used) == list(y.fix.beacons_used)
            if x.method not in ("track", "track-level"):
                assert x.fix.SerializeToString() == y.fix.SerializeToString()
            elif x.result.has_pose:
                n_ok += 1
                # the update stops when the MAP cost falls by <= 1e-12: its minimum is then known to
                # sqrt(2e-12) sd along the widest axis per update, sqrt(40) updates of it at most 8.9e-6 sd
                sd_max_m = float(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(y.result.covariance)[:3, :3]))))
                assert _delta_m(x.result, y.result) <= np.sqrt(2e-12 * len(msgs)) * sd_max_m
                ca, cb = np.asarray(x.result.covariance), np.asarray(y.result.covariance)
                assert np.max(np.abs(ca - cb)) <= 1e-4 * np.max(np.abs(cb))
    assert n_ok >= 70
