"""The fleet's pose path (issue 15): ``aoa`` and ``ml-level`` of every frame waiting solved together
(lps.pose.batch.solve_level_frames through PoseStage.process_many).

* batched over the receivers of a round, and one frame at a time, give the same fixes and covariances
  (1e-6 m, 1e-9 relative): a frame's answer does not depend on the frames it is batched with;
* the vectorised path gives lps.pose.solve's answers frame by frame (``PoseStage.level_batch = False``, the
  reference): same status, reason, alternatives and beacons, positions to 1e-8 m, covariances to 1e-6
  relative (the ML starts differ — AoA and the prior here, every closed form in solve() — so the minimum is
  the same to the refinement's 1e-10 m step tolerance, and the profile traced from it with its 1e-8 tolerance
  differs by that much);
* frames the batch does not take (three beacons, beacons at different heights, a tilted receiver) go
  through lps.pose.solve and get its answers and reasons.
"""

import dataclasses

import numpy as np
import pytest

from lps.beacons.cell import default_cell
from lps.conventions import project, rotation_from_euler
from lps.msg import pb
from lps.pipeline import PoseStage

F = 2.6
SIG = 0.009            # mm: the fleet's image-point noise at 10 dB (ImagePoints.cov_xx_mm2 ~ 8e-5 mm^2)
METHODS = ["aoa", "ml-level"]


def _stream(cell, rx: str, n: int, seed: int, tilt_rad: float = 0.0, drop_every: int = 0):
    """n frames of one receiver moving on a circle (level unless tilt_rad), image points with seeded noise."""
    rng = np.random.default_rng(seed)
    b = cell.beacon_positions_m()
    c = rng.uniform(0.7, 1.3, 2)
    z = rng.choice([0.0, 0.5 + 0.4 * rng.random()])
    out = []
    for k in range(n):
        a = 2 * np.pi * k / 400 + seed
        t = np.array([c[0] + 0.15 * np.cos(a), c[1] + 0.15 * np.sin(a), z])
        R = rotation_from_euler(tilt_rad * np.sin(k / 5), tilt_rad * np.cos(k / 7), a + np.pi / 2)
        sig = SIG * (0.8 + 0.4 * rng.random(len(b)))
        rho = 0.2 * rng.uniform(-1, 1, len(b))
        cov = np.stack([np.stack([sig ** 2, rho * sig ** 2], -1), np.stack([rho * sig ** 2, sig ** 2], -1)], -2)
        p = project(b, t, R, F) + np.einsum("nab,nb->na", np.linalg.cholesky(cov), rng.standard_normal((len(b), 2)))
        m = pb.ImagePoints(model="linear")
        m.frame.receiver_id, m.frame.frame_seq, m.frame.acq_time_ns = rx, k, int(0.048e9 * k)
        m.intrinsics.h_ap_mm = F
        for i, (bid, (x, y)) in enumerate(zip(cell.beacon_ids(), p)):
            if drop_every and k % drop_every == 1 and i == 2:
                m.points.add(beacon_id=bid, valid=False, code=pb.IMAGE_POINT_OUTSIDE_FOV)
                continue
            m.points.add(beacon_id=bid, valid=True, x_mm=x, y_mm=y, cov_xx_mm2=cov[i, 0, 0],
                         cov_xy_mm2=cov[i, 0, 1], cov_yy_mm2=cov[i, 1, 1], code=pb.IMAGE_POINT_USED)
        out.append(m)
    return out


def _fleet(cell, n_rx: int, n: int, seed: int = 0):
    streams = {}
    for r in range(n_rx):
        tilt = 0.02 if r % 7 == 3 else 0.0           # a receiver that is not quite level
        drop = 4 if r % 5 == 2 else 0                 # one that sees three beacons now and then
        streams[f"rx{r:02d}"] = _stream(cell, f"rx{r:02d}", n, seed + 17 * r, tilt, drop)
    return streams


def _run(cell, streams, batched: bool, fast: bool):
    old = PoseStage.level_batch
    PoseStage.level_batch = fast
    try:
        stages = {rx: PoseStage(cell, METHODS) for rx in streams}
        n = len(next(iter(streams.values())))
        out = {rx: [] for rx in streams}
        for k in range(n):
            if batched:   # a round: every receiver's frame k
                got = PoseStage.process_many([(stages[rx], s[k]) for rx, s in streams.items()])
                for rx, mfs in zip(streams, got):
                    out[rx].append(mfs)
            else:
                for rx, s in streams.items():
                    out[rx].append(stages[rx].process(s[k]))
        return out
    finally:
        PoseStage.level_batch = old


def _compare(a, b, pos_m: float, cov_rel: float) -> dict:
    counts = {"ok": 0, "no_fix": 0}
    for rx in a:
        for fa, fb in zip(a[rx], b[rx]):
            for x, y in zip(fa, fb):
                assert x.method == y.method
                assert x.fix.status == y.fix.status, (rx, x.method, x.fix.reason, y.fix.reason)
                assert x.fix.reason == y.fix.reason
                assert list(x.fix.beacons_used) == list(y.fix.beacons_used)
                assert len(x.fix.alternatives) == len(y.fix.alternatives)
                counts["ok" if x.fix.status == pb.FIX_OK else "no_fix"] += 1
                if not x.result.has_pose:
                    continue
                assert np.max(np.abs(x.result.position_m - y.result.position_m)) <= pos_m
                assert np.max(np.abs(x.result.R - y.result.R)) <= pos_m
                ca, cb = np.array(x.fix.covariance), np.array(y.fix.covariance)
                assert ca.shape == cb.shape
                if len(ca):
                    assert np.all(np.isfinite(ca))
                    assert np.max(np.abs(ca - cb)) <= cov_rel * np.max(np.abs(cb))
    return counts


@pytest.fixture(scope="module")
def fleet():
    cell = default_cell()
    return cell, _fleet(cell, 20, 6)


def test_batched_equals_one_frame(fleet):
    cell, streams = fleet
    together = _run(cell, streams, batched=True, fast=True)
    alone = _run(cell, streams, batched=False, fast=True)
    counts = _compare(together, alone, 1e-6, 1e-9)
    assert counts["ok"] >= 200      # the batch path was exercised on most frames


def test_batched_gives_solve_answers(fleet):
    cell, streams = fleet
    fast = _run(cell, streams, batched=True, fast=True)
    ref = _run(cell, streams, batched=True, fast=False)
    _compare(fast, ref, 1e-8, 1e-6)


def test_frames_left_to_solve():
    """Beacons at different heights (AoA may need its fixed-point iteration: solve()), five beacons with one
    missing now and then, a tilted receiver: the same answers as the reference."""
    cell = default_cell()
    b0 = cell.beacons[0]
    pos = np.array([[1.40, 0.55, 3.45], [1.25, 1.42, 3.30], [0.52, 1.21, 3.52], [0.71, 0.60, 3.38], [1.02, 0.98, 3.60]])
    cell = dataclasses.replace(cell, beacons=[dataclasses.replace(b0, id=f"t{i}", position_m=p, code_index=i)
                                              for i, p in enumerate(pos)])
    streams = {f"rx{r}": _stream(cell, f"rx{r}", 5, 40 + r, 0.03 * (r % 2), 3 if r == 1 else 0) for r in range(4)}
    fast = _run(cell, streams, batched=True, fast=True)
    ref = _run(cell, streams, batched=True, fast=False)
    counts = _compare(fast, ref, 1e-8, 1e-6)
    assert counts["ok"] > 0


def test_a_failing_batch_falls_back_counted(fleet, monkeypatch):
    """The vectorised solve raising: with errors="return" (the service) the frames are solved one by one by
    lps.pose.solve (the reference answers) and the failure is counted; with errors="raise" it propagates."""
    from lps.pose import batch

    cell, streams = fleet
    sub = {rx: s[:2] for rx, s in list(streams.items())[:3]}
    ref = _run(cell, sub, batched=True, fast=False)

    def boom(*a, **k):
        raise RuntimeError("vectorised solve failed")

    monkeypatch.setattr(batch, "solve_level_frames", boom)
    stages = {rx: PoseStage(cell, METHODS) for rx in sub}
    with pytest.raises(RuntimeError, match="vectorised solve failed"):
        PoseStage.process_many([(stages[rx], s[0]) for rx, s in sub.items()])
    stages = {rx: PoseStage(cell, METHODS) for rx in sub}
    n0 = PoseStage.level_batch_failures
    got = {rx: [] for rx in sub}
    for k in range(2):
        for rx, mfs in zip(sub, PoseStage.process_many([(stages[rx], s[k]) for rx, s in sub.items()], errors="return")):
            got[rx].append(mfs)
    assert PoseStage.level_batch_failures == n0 + 2
    _compare(got, ref, 0.0, 0.0)


def test_tracker_rotation_vector_is_scipys():
    """lps.pose.tracking._log (the tracker's rotation vectors without a scipy object per call) gives scipy's
    ``Rotation.from_matrix(R).as_rotvec()`` on tiny, ordinary and near-pi rotations."""
    from scipy.spatial.transform import Rotation

    from lps.pose.tracking import _log

    rng = np.random.default_rng(5)
    for k in range(3000):
        v = rng.normal(size=3)
        if k % 3 == 0:
            v *= 10 ** rng.uniform(-9, -2) / np.linalg.norm(v)
        elif k % 3 == 1:
            v *= (np.pi - 10 ** rng.uniform(-8, -1)) / np.linalg.norm(v)
        R = Rotation.from_rotvec(v).as_matrix()
        assert np.max(np.abs(_log(R) - Rotation.from_matrix(R).as_rotvec())) <= 1e-15
