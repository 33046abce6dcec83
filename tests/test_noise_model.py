"""Noise models of the simulator (lps.world.simulator, item 5): "quadrant" (iid), "sum" (common mode) and
"thesis" (common mode referred to the whole received signal).

* "sum": one noise sample on all four quadrants, so v_LR and v_BT of the noise carry nothing and the SNR
  measured on v_sum is still the requested one; absolute noise keeps the v_sum noise power of "quadrant";
* the correlation peaks' sigma_p / cov_p (estimated from the frame's residuals r - p·s, t - p·s) match a
  Monte Carlo of p with the correlated noise within 25 %;
* configuration: WorldOptions, [receivers.<id>] noise_model, scenario [receiver] noise_model lists
  (extra variants "noise-sum"; the default variants' results unchanged).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lps import constants as C
from lps.acquisition.frontend import combine_quadrants
from lps.acquisition.sim_source import SimulatedReceiver
from lps.beacons.cell import default_cell
from lps.conventions import rotation_from_euler
from lps.correlation import CorrelationBank, detect
from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics
from lps.world.simulator import OpticalWorld, WorldOptions
from lps.world.trajectory import StaticPose

INTR = Intrinsics(side_mm=C.LINEAR_APERTURE_SIDE_MM)
PREROLL = 500
SCN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def _noise(world: OpticalWorld, pos, R, seed: int) -> tuple[np.ndarray, float]:
    """(3, n) channel noise [v_sum, v_LR, v_BT] of one frame and the frame's P_sum."""
    n = world.cell.frame_samples
    noisy = world.render(pos, R, n, rng=np.random.default_rng(seed))
    clean = world.render(pos, R, n, noise=False)
    return combine_quadrants(noisy.quadrant_volts - clean.quadrant_volts), noisy.signal_power_v2


@pytest.mark.parametrize("snr_db", [10.0, 0.0])
def test_sum_model_noise_only_on_v_sum_and_snr_kept(snr_db):
    cell = default_cell()
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=snr_db, noise_model="sum")
    pos, R = np.array([1.3, 0.7, 0.0]), rotation_from_euler(0.0, 0.0, 0.4)
    ch, p_sum = _noise(world, pos, R, 3)
    sd = ch.std(axis=1)
    assert sd[0] > 0 and sd[1] < 1e-12 * sd[0] and sd[2] < 1e-12 * sd[0]       # zero noise on LR, BT
    measured_snr = 10 * np.log10(p_sum / np.mean(ch[0] ** 2))
    assert abs(measured_snr - snr_db) < 0.5
    r = world.render(pos, R, cell.frame_samples, rng=np.random.default_rng(3))
    assert r.noise_model == "sum" and r.snr_db == pytest.approx(snr_db)
    # the per-quadrant model at the same SNR: same v_sum noise power, and LR, BT as noisy as v_sum
    q = OpticalWorld(cell, INTR, reflections=False, snr_db=snr_db)
    chq, _ = _noise(q, pos, R, 3)
    assert abs(10 * np.log10(p_sum / np.mean(chq[0] ** 2)) - snr_db) < 0.5
    assert np.allclose(chq.std(axis=1) / chq[0].std(), 1.0, atol=0.05)


@pytest.mark.parametrize("snr_db", [10.0, 0.0])
def test_thesis_model_common_noise_referred_to_the_received_signal(snr_db):
    """One common sample per quadrant with power P_sum / 10^(SNR/10): v_sum carries it 4x (SNR - 12 dB
    there), v_LR and v_BT none; the frame reports the model's own SNR."""
    cell = default_cell()
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=snr_db, noise_model="thesis")
    pos, R = np.array([1.3, 0.7, 0.0]), rotation_from_euler(0.0, 0.0, 0.4)
    ch, p_sum = _noise(world, pos, R, 5)
    assert ch[1].std() < 1e-12 * ch[0].std() and ch[2].std() < 1e-12 * ch[0].std()
    assert 10 * np.log10(p_sum / np.mean((ch[0] / 4) ** 2)) == pytest.approx(snr_db, abs=0.3)   # per quadrant
    assert 10 * np.log10(p_sum / np.mean(ch[0] ** 2)) == pytest.approx(snr_db - 20 * np.log10(4), abs=0.3)
    r = world.render(pos, R, cell.frame_samples, rng=np.random.default_rng(5))
    assert r.noise_model == "thesis" and r.snr_db == pytest.approx(snr_db)
    assert r.sigma_q_v == pytest.approx(np.sqrt(r.signal_power_v2 / 10 ** (snr_db / 10)))


def test_sum_model_absolute_noise_same_v_sum_power():
    cell = default_cell()
    pos, R = np.array([1.0, 1.0, 0.0]), np.eye(3)
    a = OpticalWorld(cell, INTR, reflections=False, snr_db=None, noise_model="sum")
    b = OpticalWorld(cell, INTR, reflections=False, snr_db=None)
    na, _ = _noise(a, pos, R, 1)
    nb, _ = _noise(b, pos, R, 1)
    assert na[0].std() == pytest.approx(nb[0].std(), rel=0.05)
    assert na[1].std() < 1e-12 * na[0].std() and na[2].std() < 1e-12 * na[0].std()


def test_noise_only_frame_sum_model():
    """No beacon in view (receiver face down): the fallback absolute noise is common mode too."""
    cell = default_cell()
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=10.0, noise_model="sum")
    R = rotation_from_euler(np.pi, 0.0, 0.0)
    r = world.render([1.0, 1.0, 0.0], R, 4000, rng=np.random.default_rng(0))
    assert r.signal_power_v2 == 0.0 and r.sigma_q_v > 0
    ch = combine_quadrants(r.quadrant_volts)
    ch -= ch.mean(axis=1, keepdims=True)      # ambient DC
    assert ch[1].std() < 1e-12 * ch[0].std() and ch[2].std() < 1e-12 * ch[0].std()


def test_noise_model_config():
    assert WorldOptions().noise_model == "quadrant"
    with pytest.raises(ConfigError) as exc:
        WorldOptions.from_dict({"noise_model": "quadrants"})
    assert exc.value.key == "world.noise_model"
    rx = SimulatedReceiver.from_config({"position_m": [1.0, 1.0, 0.0], "noise_model": "sum"}, default_cell())
    assert rx.world.options.noise_model == "sum"
    with pytest.raises(ConfigError) as exc:
        SimulatedReceiver.from_config({"position_m": [1.0, 1.0, 0.0], "noise_model": 1}, default_cell())
    assert exc.value.key == "receivers.rx0.noise_model"


def test_sum_model_ratio_covariance_matches_monte_carlo():
    """sigma_p and cov_p from the frame's residuals: var(p_x) = p_x² σ_s²/s², cov = p_x p_y σ_s²/s²."""
    cell = default_cell()
    pos, rot = [1.6, 0.45, 0.0], [0.0, 0.0, 0.0]         # off centre: |p| large enough to see the noise
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=None)
    q = world.render(np.array(pos), rotation_from_euler(*rot), cell.frame_samples, n_preroll=PREROLL,
                     noise=False).quadrant_volts
    gain = 0.3 / np.max(np.abs(q.sum(axis=0)))
    rx = SimulatedReceiver(cell, "rx0", StaticPose(pos, rot), intrinsics_true=INTR,
                           world={"multipath": False, "snr_db": 10.0, "noise_model": "sum"},
                           frontend={"fixed_gains": (gain, gain, gain)}, seed=11)
    bank = CorrelationBank(cell.waveforms(), cell.frame_samples, expected_lags=cell.expected_lags())
    ids = cell.beacon_ids()
    P, S = [], []
    for k in range(300):                                 # cov ~ σ²: its MC scatter is sqrt(2/n) = 8 %
        raw, _ = rx.frame(k)
        peaks = detect(bank.correlate(raw.volts()), ids, saturated=raw.saturated)
        assert all(pk.detected for pk in peaks), [pk.reason for pk in peaks]
        P.append([[pk.p_x, pk.p_y] for pk in peaks])
        S.append([pk.cov_p for pk in peaks])
    P, S = np.array(P), np.array(S)                      # (trials, 4, 2), (trials, 4, 2, 2)
    pm = P.mean(axis=0)
    assert np.all(np.abs(pm) > 0.05), pm                 # every beacon off the photodiode's axes
    emp = P.std(axis=0, ddof=1)
    pred = np.sqrt(np.mean(np.diagonal(S, axis1=2, axis2=3), axis=0))
    assert np.all(np.abs(pred / emp - 1) < 0.25), (pred, emp)
    # the noise moves p radially: p_x and p_y fully correlated, sigma ratio = |p_x / p_y|
    emp_cov = np.array([np.cov(P[:, b, 0], P[:, b, 1])[0, 1] for b in range(4)])
    pred_cov = S[:, :, 0, 1].mean(axis=0)
    assert np.all(np.abs(pred_cov / emp_cov - 1) < 0.25), (pred_cov, emp_cov)
    assert np.allclose(pred[:, 0] / pred[:, 1], np.abs(pm[:, 0] / pm[:, 1]), rtol=0.1)
    rho = pred_cov / (pred[:, 0] * pred[:, 1])
    assert np.all(np.abs(np.abs(rho) - 1) < 0.05), rho


# --- scenarios -----------------------------------------------------------------------------------------
def _with_models(models, name="thesis-table-3.5"):
    from lps.evaluation.scenario import load_scenario, scenario_from_dict

    raw = json.loads(json.dumps(load_scenario(SCN / f"{name}.toml").raw))
    raw["receiver"]["noise_model"] = models
    raw.get("estimator", {}).pop("ratio", None)         # noise variants only
    return scenario_from_dict(raw, name=name, source="test.toml")


def test_scenario_noise_model_list_adds_variants():
    s = _with_models(["quadrant", "sum"], "thesis-fig-3.13")
    n = len(s.variants) // 2
    assert [v.noise_model for v in s.variants] == [None] * n + ["sum"] * n
    assert [v.name for v in s.variants[n:]] == [f"{v.name}+noise-sum" for v in s.variants[:n]]
    s = _with_models(["quadrant", "sum"])
    assert [s.series("aoa", v) for v in s.variants] == ["aoa", "aoa@noise-sum"]
    assert s.receiver.noise_model == "quadrant"
    assert _with_models("sum").receiver.noise_model == "sum" and len(_with_models("sum").variants) == 1
    for bad, key in ((["sum", "sum"], "receiver.noise_model"), (["quadrant", "common"], "receiver.noise_model[1]"),
                     ([], "receiver.noise_model")):
        with pytest.raises(ConfigError) as exc:
            _with_models(bad)
        assert exc.value.key == key


def test_scenario_variant_sets_its_own_noise():
    from lps.evaluation.scenario import load_scenario, scenario_from_dict

    s = load_scenario(SCN / "thesis-fig-4.26-snr.toml")
    assert [(v.name, v.noise_model, v.snr_db) for v in s.variants] == [
        ("sum-16dB", "sum", 16.0), ("sum-20dB", "sum", 20.0), ("sum-24dB", "sum", 24.0)]
    raw = json.loads(json.dumps(s.raw))
    raw["receiver"]["noise_model"] = ["quadrant", "thesis"]       # variants with their own noise are not copied
    assert len(scenario_from_dict(raw, name="x", source="t.toml").variants) == 3
    for field, value, key in (("noise_model", "loud", "variants[1].noise_model"),
                              ("snr_db", "high", "variants[1].snr_db")):
        bad = json.loads(json.dumps(s.raw))
        bad["variants"][1][field] = value
        with pytest.raises(ConfigError) as exc:
            scenario_from_dict(bad, name="x", source="t.toml")
        assert exc.value.key == key


def test_scenario_noise_variant_runs_and_default_unchanged():
    from lps.evaluation.metrics import compute_metrics
    from lps.evaluation.runner import run_scenario
    from lps.evaluation.scenario import Point

    def small(s):
        return dataclasses.replace(s, points=[Point("Q", (1.0, 1.0, 0.0))], rotations_deg=[(0.0, 0.0, 5.0)],
                                   grid_shape=None)

    both = run_scenario(small(_with_models(["quadrant", "sum"])), trials=6, seed=2, jobs=1, progress=False,
                        keep_messages=False)
    one = run_scenario(small(_with_models("quadrant")), trials=6, seed=2, jobs=1, progress=False,
                       keep_messages=False)
    assert np.array_equal(both.estimates[0], one.estimates[0], equal_nan=True)
    r = compute_metrics(both)["results"]
    assert set(r) == {"aoa", "aoa@noise-sum"}
    # at the centre the sum model moves the image points radially: no x/y spread, z spread kept
    tq, ts = r["aoa"]["total"], r["aoa@noise-sum"]["total"]
    assert ts["x"]["std_cm"] < 0.1 * tq["x"]["std_cm"] and ts["y"]["std_cm"] < 0.1 * tq["y"]["std_cm"]
    assert ts["z"]["std_cm"] > 0.3


def test_ratio_list_copies_variants_on_the_same_frames():
    """[estimator] ratio = ["peak", "lobe"]: every variant again as "...+ratio-lobe", seeded like its base, so
    both readings see the same frames: without noise they agree; with it only the estimator differs."""
    from lps.evaluation.metrics import compute_metrics
    from lps.evaluation.runner import run_scenario
    from lps.evaluation.scenario import Point, load_scenario

    s = load_scenario(SCN / "thesis-table-3.5.toml")
    assert [(v.name, v.ratio, v.seed_of) for v in s.variants] == [
        ("", None, None), ("noise-thesis", None, None), ("ratio-lobe", "lobe", 0),
        ("noise-thesis+ratio-lobe", "lobe", 1)]
    s = dataclasses.replace(s, points=[Point("Q", (1.3, 1.3, 0.0))], rotations_deg=[(0.0, 0.0, 5.0)],
                            grid_shape=None)
    res = run_scenario(s, trials=12, seed=2, jobs=1, progress=False, keep_messages=False)
    r = compute_metrics(res)["results"]
    assert r["aoa@noise-thesis"]["total"]["n"] == r["aoa@noise-thesis+ratio-lobe"]["total"]["n"] == 12
    z = res.estimates[:, 0, 0, :, 0, 2]                          # (variant, trial) AoA z
    assert np.allclose(res.truth[0], res.truth[2]) and np.allclose(res.truth[1], res.truth[3])
    # same frames: per trial the two readings move together (different frames would be uncorrelated)
    for base, copy in ((0, 2), (1, 3)):
        assert np.corrcoef(z[base], z[copy])[0, 1] > 0.8, (base, z[base], z[copy])
