"""The declared attitude and the level test's limit with the noise estimate (issue 14).

A level method's covariance is a promise conditional on a level receiver, which no test can check at 10 dB:
the receiver's mount is declared (``[receivers.<id>] attitude``, a scenario's ``[receiver] attitude``), and on
a receiver declared "free" aoa / ml-level / track-level answer ``no_fix`` with the reason, in every path. The
level test's limit for image points whose covariances carry the noise-estimate factor is ``m F(m, nu) / f``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom, chi2
from scipy.stats import f as fdist

from lps.config import load_deployment, receiver_attitude
from lps.config_schema import validate_deployment
from lps.conventions import project, rotation_from_euler
from lps.errors import ConfigError
from lps.evaluation.scenario import load_scenario, scenario_from_dict
from lps.msg import pb
from lps.pipeline import PoseStage
from lps.pose import solve, solve_batch
from lps.pose._result import (
    LEVEL_TEST_ALPHA,
    NOT_DECLARED_LEVEL,
    frame_noise_dof,
    level_quantile,
    level_rejected,
    level_test,
)
from lps.pose.batch import solve_level_frames
from lps.pose.tracking import PoseTracker
from lps.pose.uncertainty import noise_estimate_factor

ROOT = Path(__file__).parents[1]
SCN = ROOT / "deploy" / "scenarios"
B = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
T = np.array([0.9, 1.1, 0.3])
LEVEL = ("aoa", "ml-level", "track-level")


# -- the level test's limit with nu ------------------------------------------------------------------------

def test_level_quantile_with_the_noise_estimate():
    # nu unknown / infinite: the chi-square quantile of the known-noise case
    assert level_quantile(4) == pytest.approx(chi2.isf(1e-3, 4))
    assert level_quantile(4, noise_dof=np.inf) == pytest.approx(chi2.isf(1e-3, 4))
    for m, nu in ((2, 30.0), (4, 56.5), (8, 200.0)):
        f = 3 * fdist.ppf(0.95, 3, nu) / chi2.ppf(0.95, 3)
        assert float(noise_estimate_factor(nu)) == pytest.approx(f)
        q = level_quantile(m, noise_dof=nu)
        assert q == pytest.approx(m * fdist.isf(1e-3, m, nu) / f)
        # the cost the pose stage sees, c = chi2_m / (f s) with s ~ chi2_nu / nu: P(c > q) = alpha exactly
        assert fdist.sf(q * f / m, m, nu) == pytest.approx(LEVEL_TEST_ALPHA, rel=1e-6)
        # and the chi-square limit on that cost refused more often than alpha
        assert fdist.sf(chi2.isf(1e-3, m) * f / m, m, nu) > 1.3 * LEVEL_TEST_ALPHA
    c = 0.5 * (level_quantile(4) + level_quantile(4, noise_dof=56.5))     # between the two limits
    assert level_test(c, 4) is not None and level_test(c, 4, noise_dof=56.5) is None
    assert "noise dof 56.5" in level_test(1e3, 4, noise_dof=56.5)


def test_frame_noise_dof():
    used = np.array([True, True, False, True])
    assert frame_noise_dof(None) == np.inf
    assert frame_noise_dof(56.5) == 56.5
    assert frame_noise_dof([60.0, 50.0, 1.0, 70.0], used) == 50.0        # the unused row does not count
    assert frame_noise_dof([60.0, 0.0, 1.0, 70.0], used) == np.inf       # a used row without an estimate


def test_false_alarm_rate_with_an_estimated_noise_scale():
    """Level frames whose stated covariances are an estimate (a shared scale s ~ chi2_nu / nu) times the
    pipeline's factor f: with nu the rejections are Binomial(F, alpha); the chi-square limit refuses more."""
    rng = np.random.default_rng(11)
    F, nu, sigma = 2000, 12.0, 3e-4          # a small nu: the chi-square limit's excess is large (~1e-2)
    R = rotation_from_euler(0.0, 0.0, 0.7)
    P = project(B, T, R, 2.6)[None] + rng.normal(0.0, sigma, (F, len(B), 2))
    s = rng.chisquare(nu, F) / nu
    C = (noise_estimate_factor(nu) * s * sigma**2)[:, None, None, None] * np.eye(2)[None, None]
    C = np.broadcast_to(C, (F, len(B), 2, 2)).copy()
    ml, _ = solve_level_frames(B, P, 2.6, C, [None] * F, aoa=False, noise_dof=np.full(F, nu))
    assert all(r is not None for r in ml)
    rejected = sum(level_rejected(r) for r in ml)
    lo, hi = binom.ppf(0.0005, F, LEVEL_TEST_ALPHA), binom.ppf(0.9995, F, LEVEL_TEST_ALPHA)
    assert lo <= rejected <= hi, rejected
    ml_chi2, _ = solve_level_frames(B, P, 2.6, C, [None] * F, aoa=False)
    assert sum(level_rejected(r) for r in ml_chi2) > hi
    # solve() (one frame) and solve_batch agree with the batched path on the frames it refused
    k = [i for i, r in enumerate(ml) if level_rejected(r)] + [0]
    for i in k[:3]:
        r1 = solve(B, P[i], 2.6, "ml", C[i], constraints={"level": True}, noise_dof=nu)
        assert r1.status == ml[i].status and r1.reason == ml[i].reason
    got = solve_batch(B, P[k[:3]], 2.6, "ml", C[k[:3]], {"level": True}, noise_dof=np.full(len(k[:3]), nu))
    assert [g.reason for g in got] == [ml[i].reason for i in k[:3]]


# -- the declared attitude: the cores ----------------------------------------------------------------------

def _points(tilt_deg=0.0):
    return project(B, T, rotation_from_euler(np.radians(tilt_deg), 0.0, 0.7), 2.6), np.tile(np.eye(2) * 1e-8, (4, 1, 1))


def test_free_receiver_level_methods_no_fix_in_every_core_path():
    p, C = _points()
    for method, cons in (("aoa", None), ("ml", {"level": True})):
        r = solve(B, p, 2.6, method, C, constraints=cons, attitude="free")
        assert r.status == "no_fix" and r.reason == NOT_DECLARED_LEVEL and r.position_m is None
        assert r.covariance is None and not r.used.any()
        assert solve(B, p, 2.6, method, C, constraints=cons, attitude="level").status == "ok"
    assert solve(B, p, 2.6, "ml", C, attitude="free").status == "ok"      # 6-DoF: not a level method
    got = solve_batch(B, p[None].repeat(2, 0), 2.6, "ml", C[None].repeat(2, 0), {"level": True}, attitude="free")
    assert [(r.status, r.reason) for r in got] == [("no_fix", NOT_DECLARED_LEVEL)] * 2
    ml, ao = solve_level_frames(B, p[None], 2.6, C[None], [None], [None], attitude="free")
    assert (ml[0].reason, ao[0].reason) == (NOT_DECLARED_LEVEL, NOT_DECLARED_LEVEL)
    assert ml[0].position_m is None and ao[0].position_m is None
    trk = PoseTracker(2.6, level=True, attitude="free")
    for k in range(3):
        r = trk.update(0.1 * k, B, p, C)
        assert r.status == "no_fix" and r.reason == NOT_DECLARED_LEVEL and not trk.initialised
    assert PoseTracker(2.6, attitude="free").update(0.0, B, p, C).status == "ok"   # the 6-DoF tracker


def test_invalid_attitude_is_a_config_error_naming_the_key():
    p, C = _points()
    with pytest.raises(ConfigError, match="expected one of level, free"):
        solve(B, p, 2.6, "aoa", C, attitude="tilted")
    with pytest.raises(ConfigError) as exc:
        PoseStage(_cell(), ["aoa"], attitude="Level")
    assert exc.value.key == "attitude"


# -- the pose stage (per frame, batched, tracker) -----------------------------------------------------------

def _cell():
    from lps.beacons import default_cell

    return default_cell()


def _msgs(cell, n, tilt_deg=0.0, sigma=0.01, nu=56.5, seed=0):
    rng = np.random.default_rng(seed)
    b = cell.beacon_positions_m()
    out = []
    for k in range(n):
        R = rotation_from_euler(np.radians(tilt_deg), 0.0, 0.5 + 0.01 * k)
        p = project(b, [1.0 + 0.002 * k, 1.0, 0.0], R, 2.6) + sigma * rng.standard_normal((len(b), 2))
        msg = pb.ImagePoints(model="linear")
        msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = "rx0", k, 50_000_000 * (k + 1)
        msg.intrinsics.h_ap_mm = 2.6
        for bid, (x, y) in zip(cell.beacon_ids(), p):
            msg.points.add(beacon_id=bid, x_mm=float(x), y_mm=float(y), cov_xx_mm2=sigma**2, cov_yy_mm2=sigma**2,
                           valid=True, code=pb.IMAGE_POINT_USED, model="linear", noise_dof=nu)
        out.append(msg)
    return out


@pytest.mark.parametrize("level_batch", [True, False])
def test_pose_stage_free_receiver(monkeypatch, level_batch):
    monkeypatch.setattr(PoseStage, "level_batch", level_batch)
    cell = _cell()
    methods = ["aoa", "ml-level", "ml", "track-level", "track"]
    free, level = PoseStage(cell, methods, attitude="free"), PoseStage(cell, methods)
    for msg in _msgs(cell, 4):
        got = {mf.method: mf for mf in free.process(msg)}
        ref = {mf.method: mf for mf in level.process(msg)}
        for m in LEVEL:
            assert got[m].fix.status == pb.FIX_NO_FIX and got[m].fix.reason == NOT_DECLARED_LEVEL, m
            assert not got[m].fix.HasField("position_m") and not got[m].fix.covariance
            assert ref[m].fix.status == pb.FIX_OK, (m, ref[m].fix.reason)
        for m in ("ml", "track"):      # the 6-DoF methods do not depend on the declaration
            assert got[m].fix.status == ref[m].fix.status
            np.testing.assert_allclose([got[m].fix.position_m.x, got[m].fix.position_m.y],
                                       [ref[m].fix.position_m.x, ref[m].fix.position_m.y], atol=1e-6)
    # both stages together (one round of the batched level path holds a level and a free receiver)
    a, b = PoseStage(cell, methods, attitude="free"), PoseStage(cell, methods)
    out = PoseStage.process_many([(a, m) for m in _msgs(cell, 1)] + [(b, m) for m in _msgs(cell, 1)])
    assert all(mf.fix.reason == NOT_DECLARED_LEVEL for mf in out[0] if mf.method in LEVEL)
    assert all(mf.fix.status == pb.FIX_OK for mf in out[1] if mf.method in LEVEL)


def test_pose_stage_carries_noise_dof_to_the_level_test(monkeypatch):
    import lps.pose._result as res

    seen = []
    real = res.level_test

    def spy(cost, dof, alpha=LEVEL_TEST_ALPHA, noise_dof=np.inf):
        seen.append(noise_dof)
        return real(cost, dof, alpha, noise_dof)

    monkeypatch.setattr(res, "level_test", spy)
    cell = _cell()
    for level_batch in (True, False):
        monkeypatch.setattr(PoseStage, "level_batch", level_batch)
        seen.clear()
        PoseStage(cell, ["aoa", "ml-level"]).process(_msgs(cell, 1, nu=56.5)[0])
        assert seen and all(v == 56.5 for v in seen), (level_batch, seen)


def test_image_point_stage_passes_noise_dof():
    from lps.pipeline import ImagePointStage
    from lps.qada.geometry import Intrinsics

    peaks = pb.CorrelationPeaks()
    peaks.peaks.add(beacon_id="B1", p_x=0.05, p_y=-0.02, sigma_p_x=1e-3, sigma_p_y=1e-3, detected=True,
                    noise_dof=56.5)
    peaks.peaks.add(beacon_id="B2", detected=False, noise_dof=56.5, reason="no peak")
    out = ImagePointStage(Intrinsics(side_mm=2.75), "auto").process(peaks)
    assert out.points[0].valid and out.points[0].noise_dof == 56.5
    assert out.points[1].noise_dof == 0.0


# -- the declaration in the scenario and the deployment ------------------------------------------------------

def _scenario(rotations, attitude=None, methods=("aoa", "ml-level", "ml")):
    data = json.loads(json.dumps(load_scenario(SCN / "beyond-ls4-level-3.6m.toml").raw))
    data["scenario"]["methods"] = list(methods)
    data.pop("variants", None)
    data["receiver"]["snr_db"] = 50.0
    data["points"] = {"labels": ["P1"], "xyz_m": [[1.0, 1.0, 0.3]]}
    data["rotations"] = rotations
    if attitude is not None:
        data["receiver"]["attitude"] = attitude
    return scenario_from_dict(data, name="attitude", source="test")


def test_scenario_attitude_default_and_override():
    assert _scenario({"gamma_deg": [10.0, 200.0]}).receiver.attitude == "level"
    assert _scenario({"alpha_deg": [0.0, 5.0]}).receiver.attitude == "free"
    assert _scenario({"beta_deg": [-3.0]}).receiver.attitude == "free"
    assert _scenario({"alpha_deg": [5.0]}, attitude="level").receiver.attitude == "level"
    assert _scenario({"gamma_deg": [10.0]}, attitude="free").receiver.attitude == "free"
    with pytest.raises(ConfigError) as exc:
        _scenario({"gamma_deg": [10.0]}, attitude="tilted")
    assert exc.value.key == "receiver.attitude"


def test_tilted_scenario_level_methods_no_fix_with_the_reason():
    from lps.evaluation.runner import run_scenario

    res = run_scenario(_scenario({"alpha_deg": [4.0], "gamma_deg": [10.0]}), trials=2, seed=1, jobs=1,
                       progress=False)
    fixes = _fixes(res)
    for m in ("aoa", "ml-level"):
        assert fixes[m] and all(f.status == pb.FIX_NO_FIX and f.reason == NOT_DECLARED_LEVEL
                                and not f.HasField("position_m") for f in fixes[m]), m
    assert any(f.status in (pb.FIX_OK, pb.FIX_AMBIGUOUS) for f in fixes["ml"])
    # declared level on the tilted mount (the user's word): the level methods solve, and at 50 dB the level
    # test refuses the 4 deg tilt ("not level"), not the declaration
    res = run_scenario(_scenario({"alpha_deg": [4.0], "gamma_deg": [10.0]}, attitude="level"), trials=2, seed=1,
                       jobs=1, progress=False)
    fixes = _fixes(res)
    for m in ("aoa", "ml-level"):
        assert all(f.reason != NOT_DECLARED_LEVEL for f in fixes[m])
        assert all(f.reason.startswith("not level") for f in fixes[m]), [f.reason for f in fixes[m]]


def _fixes(result) -> dict:
    """The Fix messages of a run, by method (lps.evaluation.simulate.write_mcap's payloads)."""
    out: dict = {m: [] for m in result.scenario.methods}
    for *_, fix_bytes in result.messages:
        for m, fb in zip(result.scenario.methods, fix_bytes):
            out[m].append(pb.Fix.FromString(fb))
    return out


def test_deployment_attitude(tmp_path):
    from lps.config import DEFAULT_CONFIG, REPO_ROOT

    assert receiver_attitude(load_deployment(), "rx0") == "level"          # the default deployment: unchanged
    text = DEFAULT_CONFIG.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                              f'zenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"')
    for value, ok in (('"free"', True), ('"level"', True), ('"tilted"', False), ("1", False)):
        cfg = tmp_path / "d.toml"
        cfg.write_text(text.replace("snr_db = 10.0", f"snr_db = 10.0\nattitude = {value}", 1))
        dep = load_deployment(cfg)
        lines = validate_deployment(dep)
        if ok:
            assert lines == [] and receiver_attitude(dep, "rx0") == json.loads(value)
        else:
            assert len(lines) == 1 and lines[0].startswith("receivers.rx0.attitude: expected one of level, free")
            with pytest.raises(ConfigError) as exc:
                receiver_attitude(dep, "rx0")
            assert exc.value.key == "receivers.rx0.attitude"


def test_level_primary_on_a_free_receiver_is_warned():
    """A level primary method on a receiver declared free answers no_fix on every frame: the pose service says so."""
    from services.pose import level_primary_on_free

    why = level_primary_on_free("track-level", {"rx1": "free", "rx0": "level", "rx2": "free"})
    assert why is not None and "rx1, rx2" in why and "track-level" in why
    assert level_primary_on_free("aoa", {"rx0": "level"}) is None
    assert level_primary_on_free("ippe", {"rx0": "free"}) is None
    assert level_primary_on_free(None, {"rx0": "free"}) is None
