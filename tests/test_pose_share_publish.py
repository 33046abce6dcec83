"""Issue 15: PoseStage.process_many hands each method's fix out as soon as it is final (on_fix): once per
method and frame, the very MethodFix objects it returns, aoa and ml-level of a round first, a receiver's
frames in order; the answers are those without the callback."""

from __future__ import annotations

import numpy as np

from lps.pipeline import PoseStage
from test_pose_share import METHODS, default_cell, frames


def _streams(cell):
    return {f"rx{r}": frames(cell, 6, seed=11 + r, tilt_rad=0.02 * r) for r in range(3)}


def test_on_fix_gives_every_fix_once_in_order_and_the_same_answers():
    cell = default_cell()
    streams = _streams(cell)
    plain = {rx: PoseStage(cell, METHODS) for rx in streams}
    cb = {rx: PoseStage(cell, METHODS) for rx in streams}
    seen = []
    rxs = list(streams)
    for k in range(0, 6, 2):        # batches of two frames per receiver (two rounds)
        items_a = [(plain[rx], streams[rx][j]) for j in (k, k + 1) for rx in rxs]
        items_b = [(cb[rx], streams[rx][j]) for j in (k, k + 1) for rx in rxs]
        got = []
        out_b = PoseStage.process_many(items_b, on_fix=lambda i, mf: got.append((i, mf)))
        out_a = PoseStage.process_many(items_a)
        for fa, fb in zip(out_a, out_b):
            assert [x.fix.SerializeToString() for x in fa] == [x.fix.SerializeToString() for x in fb]
        # every fix exactly once, the returned objects themselves
        assert sorted((i, mf.method) for i, mf in got) == sorted((i, m) for i in range(len(items_b)) for m in METHODS)
        assert all(mf is next(x for x in out_b[i] if x.method == mf.method) for i, mf in got)
        # a frame's fixes all come before the next frame of the same receiver (round 1 before round 2)
        first_round = len(rxs)
        last_of_round1 = max(n for n, (i, _) in enumerate(got) if i < first_round)
        first_of_round2 = min(n for n, (i, _) in enumerate(got) if i >= first_round)
        assert last_of_round1 < first_of_round2
        # within a round, aoa and ml-level of every frame go out before any other method
        r1 = [mf.method for i, mf in got if i < first_round]
        cheap = [n for n, m in enumerate(r1) if m in ("aoa", "ml-level")]
        assert max(cheap) < min(n for n, m in enumerate(r1) if m not in ("aoa", "ml-level"))
        seen += got
    assert len(seen) == 6 * 3 * len(METHODS)


def test_process_on_fix_one_frame():
    cell = default_cell()
    st = PoseStage(cell, METHODS)
    for msg in frames(cell, 4, seed=2):
        got = []
        out = st.process(msg, on_fix=got.append)
        assert [mf.method for mf in got] == ["aoa", "ml-level", "ml", "ippe", "track-level", "track"]   # cheapest first
        assert sorted(id(x) for x in got) == sorted(id(x) for x in out)
        assert [x.method for x in out] == METHODS
        assert all(np.isfinite(x.fix.position_m.x) for x in out)
