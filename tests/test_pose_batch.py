"""Batched pose (issue 15): the refinements of every method and receiver solved together give the answers
of the methods run one by one (lps.pose.batch, lps.pose.memo collect passes, PoseStage.process_many).

Also the pieces it rests on: lm_refine with per-row budgets and zero basis columns equals the plain call;
the written-out normal equations equal the reference Jacobian's; the vectorised AoA equals solve_aoa.
"""

import numpy as np
import pytest

from lps.beacons.cell import default_cell
from lps.constants import TABLE_3_1_BEACONS_M
from lps.conventions import project, rotation_from_euler
from lps.pipeline import PoseStage
from lps.pose.aoa import solve_aoa, solve_aoa_batch
from lps.pose.fast import _lm_refine, _normal_equations, basis_for, batch_cost, exp_so3, jacobian
from lps.pose.uncertainty import aoa_covariance

F = 2.6
METHODS = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]


def _compare(ra, rb):
    assert ra.status == rb.status
    if not ra.has_pose:
        return 0
    assert np.max(np.abs(ra.position_m - rb.position_m)) <= 1e-9
    assert np.max(np.abs(ra.R - rb.R)) <= 1e-9
    assert (ra.covariance is None) == (rb.covariance is None)
    if ra.covariance is not None:
        assert np.max(np.abs(ra.covariance - rb.covariance)) <= 1e-6 * np.max(np.abs(rb.covariance))
    return 1


@pytest.mark.parametrize("batched", [True, None])   # the collect passes forced, and the backend's default
def test_receivers_batched_equal_one_by_one(batched, monkeypatch):
    from test_pose_memo import _frames, _tilted_cell

    from lps.pose import batch

    monkeypatch.setattr(batch, "BATCHED", batched)

    cells = [default_cell(), _tilted_cell(), default_cell()]
    streams = [_frames(c, 12, seed=10 + i, tilt_rad=0.05 * i) for i, c in enumerate(cells)]
    together = [PoseStage(c, METHODS) for c in cells]
    alone = [PoseStage(c, METHODS) for c in cells]
    n = 0
    for k in range(12):
        # two frames of receiver 0 in one batch (they go in order), one of each other receiver
        if k % 2:
            continue
        items = [(together[0], streams[0][k]), (together[1], streams[1][k]), (together[0], streams[0][k + 1]),
                 (together[2], streams[2][k]), (together[1], streams[1][k + 1]), (together[2], streams[2][k + 1])]
        got = PoseStage.process_many(items)
        want = [alone[0].process(streams[0][k]), alone[1].process(streams[1][k]), alone[0].process(streams[0][k + 1]),
                alone[2].process(streams[2][k]), alone[1].process(streams[1][k + 1]), alone[2].process(streams[2][k + 1])]
        for fa, fb in zip(got, want):
            for a, b in zip(fa, fb):
                assert a.method == b.method
                n += _compare(a.result, b.result)
    assert n >= 0.6 * 12 * 3 * len(METHODS)   # (ippe and the first track frames: fewer)


def test_process_many_returns_a_failing_frame_in_its_place():
    cell = default_cell()
    from test_pose_memo import _frames

    good = _frames(cell, 2, seed=1, tilt_rad=0.0)
    st_bad = PoseStage(cell, ["ml"])
    st_bad.specs["ml"] = ("no-such-method", None)        # solve() refuses an unknown method: it raises
    out = PoseStage.process_many([(PoseStage(cell, METHODS), good[0]), (st_bad, good[1])], errors="return")
    assert isinstance(out[1], Exception) and not isinstance(out[0], Exception)
    assert [mf.method for mf in out[0]] == METHODS
    with pytest.raises(Exception):
        PoseStage.process_many([(st_bad, good[1])])


@pytest.mark.parametrize("level", [False, True])
def test_lm_refine_padded_basis_and_row_budgets(level):
    rng = np.random.default_rng(4)
    b = np.array(TABLE_3_1_BEACONS_M)
    n = 12
    R = np.array([rotation_from_euler(*(rng.normal(0, 0.04, 2) * (not level)), rng.uniform(-3, 3)) for _ in range(n)])
    t = np.column_stack([rng.uniform(0.6, 1.4, n), rng.uniform(0.6, 1.4, n), rng.uniform(0, 0.4, n)])
    P = np.array([project(b, t[i], R[i], F) for i in range(n)]) + rng.normal(0, 9e-3, (n, 4, 2))
    W = np.broadcast_to(np.eye(2) / 81e-6, (n, 4, 2, 2))
    T0, R0 = t + rng.normal(0, 0.03, (n, 3)), R
    A = basis_for(level)
    ref = _lm_refine(b, P, W, T0, R0, F, A, 40, 1e-10)
    Ap = np.zeros((n, 6, 6))
    Ap[:, :, :A.shape[1]] = A                               # the same basis, padded with zero columns
    budgets = np.where(np.arange(n) % 2, 40, 3)             # and rows with a budget of their own
    got = _lm_refine(b, P, W, T0, R0, F, Ap, budgets, 1e-10)
    full = budgets == 40
    assert np.max(np.abs(got[0][full] - ref[0][full])) <= 1e-9
    assert np.array_equal(got[3][full], ref[3][full])
    short = _lm_refine(b, P[~full], W[~full], T0[~full], R0[~full], F, A, 3, 1e-10)
    assert np.max(np.abs(got[0][~full] - short[0])) <= 1e-12


def test_normal_equations_equal_the_reference_jacobian():
    rng = np.random.default_rng(1)
    f, n = 6, 5
    b = rng.uniform(-1, 1, (f, n, 3))
    b[..., 2] += 3
    t = rng.normal(0, 0.2, (f, 3))
    R = exp_so3(rng.normal(0, 0.3, (f, 3)))
    p = rng.normal(0, 0.3, (f, n, 2))
    L = rng.normal(size=(f, n, 2, 2))
    W = L @ np.swapaxes(L, -1, -2)
    W[2, 1] = 0.0
    A = np.broadcast_to(basis_for(True), (f, 6, 4)).copy()
    used = np.any(W.reshape(f, n, 4) != 0, axis=-1)
    e, Je, C, _ = jacobian(b, p, t, R, F, W=W)
    J = Je @ A[:, None]
    H = np.einsum("fnai,fnaj->fij", J, W @ J)
    g = np.einsum("fnaj,fna->fj", W @ J, e)
    H2, g2, C2, c2 = _normal_equations(b, p, W, t, R, F, A, True, used)
    for x, y in ((H, H2), (g, g2), (np.swapaxes(A, 1, 2) @ C @ A, C2), (batch_cost(b, p, W, t, R, F), c2)):
        assert np.max(np.abs(x - y)) <= 1e-12 * np.max(np.abs(x))


@pytest.mark.parametrize("geometry", ["default", "tilted"])
def test_aoa_batch_equals_solve_aoa(geometry):
    from test_pose_memo import _tilted_cell

    b = np.array(TABLE_3_1_BEACONS_M) if geometry == "default" else _tilted_cell().beacon_positions_m()
    rng = np.random.default_rng(2)
    Ps, refs = [], []
    for _ in range(20):
        t = np.array([rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0, 0.5)])
        p = project(b, t, rotation_from_euler(0, 0, rng.uniform(-3, 3)), F) + rng.normal(0, 9e-3, (len(b), 2))
        Ps.append(p)
        refs.append(solve_aoa(b, p, F))
    ts, gs = solve_aoa_batch(b, np.array(Ps), F)
    for (t, R, _), tb, gb in zip(refs, ts, gs):
        assert np.max(np.abs(t - tb)) <= 1e-9
        assert abs(np.angle(np.exp(1j * (np.arctan2(R[1, 0], R[0, 0]) - gb)))) <= 1e-9
    S = np.broadcast_to(np.eye(2) * 81e-6, (len(b), 2, 2))
    for p in Ps[:5]:
        loop = aoa_covariance(b, p, F, S, lambda *a: solve_aoa(*a))     # one solve per perturbation
        assert np.allclose(aoa_covariance(b, p, F, S, solve_aoa), loop, rtol=1e-6, atol=1e-6 * np.abs(loop).max())


def test_stage_warm_up_solves_synthetic_frames_and_leaves_the_stage_untouched():
    """PoseStage.warm_up (the pose service's start, off its loop): every default method answers the
    synthetic frames, and the stage it was called on keeps no prior or track from them."""
    from lps.beacons.cell import default_cell
    from lps.pipeline import PoseStage

    methods = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]
    stage = PoseStage(default_cell(), methods)
    made = stage.warm_up(n_frames=2)
    assert len(methods) <= made <= 2 * len(methods)
    assert stage.priors == {} and stage.trackers == {} and stage._last_seq is None
