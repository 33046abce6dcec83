"""lps simulate / lps report: scenarios, Monte Carlo determinism, metrics, and numbers against the thesis."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lps.errors import ConfigError
from lps.evaluation.metrics import compute_metrics, point_stats
from lps.evaluation.report import THESIS, render_report, verdict
from lps.evaluation.runner import run_scenario
from lps.evaluation.scenario import Point, load_scenario, scenario_from_dict
from lps.evaluation.simulate import main as simulate_main

ROOT = Path(__file__).resolve().parents[1]
SCN = ROOT / "deploy" / "scenarios"


def _small(path: Path, points=((1.0, 1.5, 0.0), (2.0, 2.0, 0.0)), rotations=((0.0, 0.0, 5.0),)):
    s = load_scenario(path)
    return dataclasses.replace(s, points=[Point(f"Q{i}", p) for i, p in enumerate(points)],
                               rotations_deg=list(rotations), grid_shape=None)


# --- scenario files ------------------------------------------------------------------------------------
MINE = ["thesis-table-3.2", "thesis-table-3.3", "thesis-table-3.4", "thesis-table-3.5", "thesis-fig-3.10",
        "thesis-fig-3.13", "thesis-fig-3.14", "thesis-fig-4.20", "thesis-fig-4.22", "thesis-fig-4.26",
        "thesis-fig-4.31", "thesis-fig-4.6"]


def test_every_thesis_scenario_loads():
    for f in (SCN / f"{n}.toml" for n in MINE):
        s = load_scenario(f)
        assert s.name == f.stem and s.thesis in THESIS


def test_fig_3_10_variants_are_series():
    s = load_scenario(SCN / "thesis-fig-3.10.toml")
    names = [s.series("aoa", v) for v in s.variants]
    assert names == ["aoa@kasami-255", "aoa@kasami-1023", "aoa@ls-71", "aoa@ls-287", "aoa@ls-1151"]
    assert [v.cell.code_length for v in s.variants] == [255, 1023, 71, 287, 1151]
    assert s.grid_shape == (9, 9) and len(s.points) == 81


@pytest.mark.parametrize("patch, key", [
    ({"points": {"xy_m": [[1.0]]}}, "points.xy_m[0]"),
    ({"scenario": {"methods": ["pnp"]}}, "scenario.methods[0]"),
    ({"scenario": {"trials": 0}}, "scenario.trials"),
    ({"receiver": {"snr": 10}}, "receiver.snr"),
    ({"rotations": {"gamma_deg": "45"}}, "rotations.gamma_deg"),
    ({"variants": [{"name": "x", "cell": {"family": "gold"}}]}, "variants[0].cell.family"),
    ({"estimator": {"beacon_index": 9}}, "estimator.beacon_index"),
    ({"estimator": {"ratio": "mean"}}, "estimator.ratio"),
    ({"receiver": {"noise_model": "loud"}}, "receiver.noise_model[0]"),
    ({"variants": [{"name": "x", "snr_db": "high"}]}, "variants[0].snr_db"),
])
def test_bad_scenario_names_the_key(patch, key):
    base = load_scenario(SCN / "thesis-table-3.5.toml").raw
    data = json.loads(json.dumps(base))
    for table, value in patch.items():
        if isinstance(value, dict):
            data.setdefault(table, {}).update(value)
        else:
            data[table] = value
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(data, source="bad.toml")
    assert exc.value.key == key


def test_bad_scenario_cli_exits_2_with_message(tmp_path):
    text = (SCN / "thesis-table-3.5.toml").read_text().replace("xy_m = [[1.0, 1.5],", "xy_m = [[1.0],")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    p = subprocess.run([sys.executable, "-m", "lps", "simulate", "--scenario", str(bad), "-o", str(tmp_path / "o")],
                       check=False, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2
    assert "points.xy_m[0]" in p.stderr and "expected a list of 2 numbers" in p.stderr
    assert "Traceback" not in p.stderr


# --- metrics -------------------------------------------------------------------------------------------
def test_point_stats_definitions():
    truth = np.array([1.0, 1.0, 0.0, 0.0, 0.0, np.radians(179.0)])
    est = np.tile(truth, (4, 1))
    est[:, 0] += np.array([0.01, 0.03, -0.01, 0.01])          # x errors 1, 3, -1, 1 cm
    est[:, 5] = np.radians([-179.0, -179.0, 179.0, 179.0])   # gamma errors 2, 2, 0, 0 deg (wrapped)
    est = np.vstack([est, np.full(6, np.nan)])                # one trial without a fix
    s = point_stats(est, truth, ("gamma",))
    assert s["n"] == 4 and s["fix_rate"] == 0.8
    assert s["x"]["abs_mean_error_cm"] == pytest.approx(1.0)
    assert s["x"]["abs_median_error_cm"] == pytest.approx(1.0)
    assert s["x"]["mean_abs_cm"] == pytest.approx(1.5)
    assert s["x"]["std_cm"] == pytest.approx(np.std([1, 3, -1, 1], ddof=1), abs=1e-3)
    assert s["gamma"]["abs_mean_error_deg"] == pytest.approx(1.0, abs=1e-6)
    assert s["e2d"]["abs_mean_error_cm"] == pytest.approx(1.5)
    assert "alpha" not in s


def test_verdicts():
    assert verdict(0.5, 0.9) == "within tolerance"
    assert verdict(0.5, 1.3).startswith("differs")
    assert verdict(10.0, 7.0, "<") == "within the bound"
    assert verdict(0.01, 0.2) == "within tolerance"      # closer than the absolute tolerance


# --- runs ----------------------------------------------------------------------------------------------
def test_same_seed_same_metrics_regardless_of_jobs(tmp_path):
    s = _small(SCN / "thesis-table-3.5.toml")
    path = tmp_path / "small.toml"
    text = (SCN / "thesis-table-3.5.toml").read_text()
    text = text.replace('xy_m = [[1.0, 1.5], [1.3, 1.3], [1.5, 1.5], [1.0, 1.0], [1.5, 1.0], [2.0, 2.0]]',
                        'xy_m = [[1.0, 1.5], [2.0, 2.0]]').replace('labels = ["P1", "P2", "P3", "P4", "P5", "P6"]',
                                                                   'labels = ["P1", "P6"]')
    path.write_text(text)
    assert len(load_scenario(path).points) == 2 and s
    outs = []
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}"
        assert simulate_main(["--scenario", str(path), "-o", str(out), "--trials", "26", "--seed", "7",
                              "--jobs", str(jobs), "--quiet"]) == 0
        outs.append(out)
    a, b = ((o / "metrics.json").read_text() for o in outs)
    assert a == b
    m = json.loads(a)
    assert m["scenario"] == "thesis-table-3.5" and m["seed"] == 7
    tot = m["results"]["aoa"]["total"]
    assert tot["n"] > 40 and set(tot) >= {"x", "y", "z", "e2d", "e3d", "gamma", "fix_rate", "n"}
    assert tot["alpha"] is None if "alpha" in tot else True
    for f in ("points_aoa.csv", "estimates.csv", "cdf.png", "ellipses_aoa.png", "run.mcap", "run.json"):
        assert (outs[0] / f).stat().st_size > 0
    # the MCAP holds the cell, the truth and the fixes as lps.v1 messages
    from lps.viewer.mcap_source import McapSource

    topics = {}
    src = McapSource(outs[0] / "run.mcap")
    for topic, _, msg in src:
        topics[topic] = type(msg).__name__
    assert topics.get("lps/v1/rx/sim/truth") == "GroundTruth" and topics.get("lps/v1/rx/sim/fix/aoa") == "Fix"
    assert any(t.startswith("lps/v1/cell/") for t in topics)
    # and lps report renders it
    text = render_report([outs[0]])
    assert "Table 3.5" in text and "lps simulate --scenario" in text


def test_coverage_scenario(tmp_path):
    assert simulate_main(["--scenario", str(SCN / "thesis-fig-4.6.toml"), "-o", str(tmp_path), "--quiet"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    r = m["results"]
    # the larger aperture with the looser criterion always covers at least as high
    for zt in ("1.5", "2", "2.5", "3.4"):
        a, b = r[f"a-7.8mm-centre-ray@z_t={zt}"], r[f"b-2.75mm-inside-disc@z_t={zt}"]
        assert a["min_height_m"] >= b["min_height_m"]
    assert list(tmp_path.glob("coverage_*.png"))


def test_fig_3_10_order_kasami_255_worst_ls_1151_best():
    s = load_scenario(SCN / "thesis-fig-3.10.toml")
    pts = [Point(f"g{i}", (x, y, 0.0)) for i, (x, y) in enumerate([(0.0, 0.0), (1.0, 1.0), (2.0, 0.5), (0.5, 1.5)])]
    s = dataclasses.replace(s, points=pts, grid_shape=None)
    res = run_scenario(s, trials=6, seed=3, jobs=2, progress=False, keep_messages=False)
    tot = {k: v["total"] for k, v in compute_metrics(res)["results"].items()}
    # the thesis' Fig. 3.10 is "the CDF of the absolute position error for the three coordinates"
    score = {k: t["x"]["p90_abs_cm"] + t["y"]["p90_abs_cm"] + t["z"]["p90_abs_cm"] for k, t in tot.items()}
    assert max(score, key=score.get) == "aoa@kasami-255"
    assert min(score, key=score.get) == "aoa@ls-1151"


# --- Tables 3.3 / 3.5 against the thesis (enough trials: slow) ----------------------------------------
@pytest.fixture(scope="module")
def tables_3_3_3_5():
    out = {}
    for name, trials in (("thesis-table-3.5", 150), ("thesis-table-3.3", 40)):
        s = load_scenario(SCN / f"{name}.toml")
        res = run_scenario(s, trials=trials, seed=1, jobs=2, progress=False, keep_messages=False)
        r = compute_metrics(res)["results"]
        out[name] = r["aoa"]["total"]
        out[name + "@noise-thesis"] = r["aoa@noise-thesis"]["total"]
        if "aoa@noise-thesis+ratio-lobe" in r:
            out[name + "@noise-thesis+ratio-lobe"] = r["aoa@noise-thesis+ratio-lobe"]["total"]
    return out


@pytest.mark.slow
def test_table_3_5_bias_and_spread(tables_3_3_3_5):
    tot = tables_3_3_3_5["thesis-table-3.5"]
    th = THESIS["table-3.5"]["total"]
    print("Table 3.5 ours:", {c: (tot[c]["abs_mean_error_cm"], tot[c]["std_cm"]) for c in "xyz"})
    for i, c in enumerate("xyz"):
        assert tot[c]["abs_mean_error_cm"] <= 2 * th[i], c
    for i, c in enumerate("yz"):
        assert 0.5 * th[4 + i] <= tot[c]["std_cm"] <= 2 * th[4 + i], c
    assert tot["fix_rate"] > 0.95


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known deviation: our x spread (~1.3 cm) is ~2.6x the thesis' 0.50 cm while "
                                       "y and z match within 2x; see docs/reproduction.md (noise model)")
def test_table_3_5_x_spread_within_factor_2(tables_3_3_3_5):
    tot = tables_3_3_3_5["thesis-table-3.5"]
    assert 0.25 <= tot["x"]["std_cm"] <= 1.0


@pytest.mark.slow
def test_table_3_3_kasami_within_1_5x_of_ls_with_mai_cancelled(tables_3_3_3_5):
    """The thesis' single-code reading left Kasami-1023's AoA z biased >= 5x LS-1151's (MAI; on main 9.8 vs
    0.8 cm, reproduced with mai="none" in tests/test_mai.py). With the joint reading (the default) Kasami is
    within 1.5x of LS: spreads and p90s directly, |mean| up to its Monte Carlo scatter (std / sqrt(n))."""
    for noise in ("", "@noise-thesis"):
        ka, ls = tables_3_3_3_5["thesis-table-3.3" + noise], tables_3_3_3_5["thesis-table-3.5" + noise]
        print(noise or "quadrant", {c: (ka[c]["abs_mean_error_cm"], ls[c]["abs_mean_error_cm"]) for c in "xyz"})
        for c in "xyz":
            assert ka[c]["std_cm"] <= 1.5 * ls[c]["std_cm"] and ka[c]["p90_abs_cm"] <= 1.5 * ls[c]["p90_abs_cm"], c
            scatter = 2 * ka[c]["std_cm"] / np.sqrt(40)           # the fixture's 40 trials per point
            assert ka[c]["abs_mean_error_cm"] <= 1.5 * ls[c]["abs_mean_error_cm"] + scatter, c


# --- Table 3.5 under the "sum" noise model (noise on v_sum only, lps.world.simulator) -------------------
def _table_3_5_sum(snr_db: float, trials: int) -> dict:
    s = load_scenario(SCN / "thesis-table-3.5.toml")
    raw = json.loads(json.dumps(s.raw))
    raw["receiver"].update(noise_model="sum", snr_db=snr_db)
    s = scenario_from_dict(raw, name="thesis-table-3.5", source="sum-noise")
    res = run_scenario(s, trials=trials, seed=1, jobs=2, progress=False, keep_messages=False)
    return compute_metrics(res)["results"]["aoa"]


@pytest.fixture(scope="module")
def table_3_5_sum_10db():
    return _table_3_5_sum(10.0, 60)


@pytest.mark.slow
def test_table_3_5_sum_noise_spread_pattern(table_3_5_sum_10db):
    """Radial noise: no x/y spread at the centre P4 (thesis: 0.01 cm) while z spreads, and none across the
    symmetry line our P1 (x = 1 m) and P5 (y = 1 m) lie on."""
    pts = {(p["label"], p["rotation_deg"][2]): p for p in table_3_5_sum_10db["points"]}
    for g in (5.0, 45.0):
        p4 = pts[("P4", g)]
        assert p4["x"]["std_cm"] < 0.05 and p4["y"]["std_cm"] < 0.05 and p4["z"]["std_cm"] > 0.5
        assert pts[("P1", g)]["y"]["std_cm"] < 0.05 < pts[("P1", g)]["x"]["std_cm"]      # P1 on x = 1 m
        assert pts[("P5", g)]["x"]["std_cm"] < 0.05 < pts[("P5", g)]["y"]["std_cm"]      # P5 on y = 1 m


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known deviation: with noise on v_sum only at our SNR definition (10 dB) "
                                       "the spreads are 2-4x smaller than the thesis' (x/y/z ~0.25/0.26/1.55 cm vs "
                                       "0.50/0.83/6.20); see docs/reproduction.md")
def test_table_3_5_sum_noise_spreads_within_factor_2(table_3_5_sum_10db):
    tot = table_3_5_sum_10db["total"]
    th = THESIS["table-3.5"]["total"]
    for i, c in enumerate("xyz"):
        assert 0.5 * th[3 + i] <= tot[c]["std_cm"] <= 2 * th[3 + i], c


@pytest.mark.slow
def test_table_3_5_thesis_noise_spreads_within_factor_2(tables_3_3_3_5):
    """Our reading of the thesis' SNR (lps.world.simulator "thesis": common noise whose power is the received
    signal's / 10 dB, i.e. -2 dB on v_sum): std x, y and z within 2x of Table 3.5; the biases of x and y too."""
    tot = tables_3_3_3_5["thesis-table-3.5@noise-thesis"]
    th = THESIS["table-3.5"]["total"]
    print("Table 3.5, thesis noise:", {c: (tot[c]["abs_mean_error_cm"], tot[c]["std_cm"]) for c in "xyz"})
    for i, c in enumerate("xyz"):
        assert 0.5 * th[3 + i] <= tot[c]["std_cm"] <= 2 * th[3 + i], c
    for i, c in enumerate("xy"):
        assert tot[c]["abs_mean_error_cm"] <= 2 * th[i], c


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="borderline: under the thesis noise reading our AoA z is biased ~1.4 cm "
                                        "(bound 2 x 0.77 cm): the single-lag peak ratio of section 4.1 picks the lag of "
                                        "largest |s_i|, noise included (ratio=\"lobe\" fixes it, lps.correlation.peaks). "
                                        "With the single-code reading (mai=\"none\") it was ~2 cm: the LS beacons 1 chip "
                                        "apart also leak their band-passed main lobes into each other, which the joint "
                                        "reading cancels; see docs/reproduction.md")
def test_table_3_5_thesis_noise_z_bias_within_factor_2(tables_3_3_3_5):
    tot = tables_3_3_3_5["thesis-table-3.5@noise-thesis"]
    assert tot["z"]["abs_mean_error_cm"] <= 2 * THESIS["table-3.5"]["total"][2]


# --- Fig. 4.31: the floor a 1 cm survey error sets without any image noise (lps.evaluation.floors) -------
def test_survey_error_floor_exceeds_fig_4_31_bounds():
    """Noise-free image points of the true layout solved on the surveyed one (one beacon off by sigma = 1 cm
    per axis) already give IPPE p90s well above the thesis' Fig. 4.31 bounds (x, y < 10 cm, z 3 cm,
    alpha, beta < 1.5 deg); ML is no better than ~2x under them. With sigma = 0 the floor is zero (below 1 um)."""
    from lps.constants import TABLE_3_1_BEACONS_M
    from lps.evaluation.floors import survey_error_floor

    grid = [(x, y, 0.0) for x in np.arange(0.0, 2.01, 0.5) for y in np.arange(0.0, 2.01, 0.5)]
    p90 = survey_error_floor(TABLE_3_1_BEACONS_M, grid, [0.0, 120.0, 240.0], sigma_m=0.01, draws=6)
    print("survey-error floor p90 (x, y, z cm; alpha, beta, gamma deg):",
          {m: np.round(v, 2).tolist() for m, v in p90.items()})
    ippe, ml = p90["ippe"], p90["ml"]
    assert ippe[0] > 15 and ippe[1] > 15 and ippe[2] > 4 and ippe[3] > 2.5 and ippe[4] > 2.5
    assert ml[0] > 10 and ml[1] > 10 and ml[3] > 1.5
    zero = survey_error_floor(TABLE_3_1_BEACONS_M, grid[:5], [0.0], sigma_m=0.0, draws=1)
    assert all(np.all(v < 1e-4) for v in zero.values())          # < 1 um and 1e-4 deg


@pytest.mark.slow
def test_table_3_5_thesis_noise_lobe_ratio_removes_the_z_bias(tables_3_3_3_5):
    """The scenario's [estimator] ratio = ["peak", "lobe"] (lps.correlation.peaks), on the same frames: under
    the thesis noise reading the lobe ratio removes the AoA z bias of the single-lag peak ratio (|mean| within
    2x of Table 3.5's 0.77 cm, less than half the peak one) and leaves the spreads."""
    lobe = tables_3_3_3_5["thesis-table-3.5@noise-thesis+ratio-lobe"]
    peak = tables_3_3_3_5["thesis-table-3.5@noise-thesis"]
    print("thesis noise, z |mean| peak / lobe:", peak["z"]["abs_mean_error_cm"], lobe["z"]["abs_mean_error_cm"])
    assert lobe["z"]["abs_mean_error_cm"] <= min(2 * THESIS["table-3.5"]["total"][2],
                                                  0.5 * peak["z"]["abs_mean_error_cm"])
    for c in "xyz":
        assert lobe[c]["std_cm"] == pytest.approx(peak[c]["std_cm"], rel=0.1), c


@pytest.mark.slow
def test_fig_4_26_numbers_reached_at_20_db_common_mode():
    """deploy/scenarios/thesis-fig-4.26-snr.toml, variant sum-20dB: IPPE's p90s at or below the thesis' section
    4.3.2 numbers (x, y < 10 cm, z 3 cm, alpha, beta < 1.5 deg, gamma 0.2 deg) and ML below IPPE - the noise level
    those numbers need (the Table 3.5 reading, noise_model "thesis", is -2 dB on the same scale)."""
    s = load_scenario(SCN / "thesis-fig-4.26-snr.toml")
    s = dataclasses.replace(s, variants=[v for v in s.variants if v.name == "sum-20dB"])
    res = run_scenario(s, trials=2, seed=1, jobs=2, progress=False, keep_messages=False)
    r = compute_metrics(res)["results"]
    ippe, ml = r["ippe@sum-20dB"]["total"], r["ml@sum-20dB"]["total"]
    p90 = {c: ippe[c].get("p90_abs_cm", ippe[c].get("p90_abs_deg")) for c in ("x", "y", "z", "alpha", "beta", "gamma")}
    print("IPPE p90 at 20 dB common mode:", p90)
    assert p90["x"] < 10 and p90["y"] < 10 and p90["z"] < 3
    assert p90["alpha"] < 1.5 and p90["beta"] < 1.5 and p90["gamma"] < 0.2
    assert ml["e2d"]["p90_abs_cm"] < ippe["e2d"]["p90_abs_cm"] and ml["z"]["p90_abs_cm"] < ippe["z"]["p90_abs_cm"]


def test_monte_carlo_trials_do_not_share_a_track():
    """Each trial is an independent frame: the trackers are cleared before it (lps.evaluation.runner), so
    ``track`` answers every trial from its own frame -- its initialisation, that frame's ``ml`` fix. A track
    carried across trials would average them and differ from ``ml`` from the second trial on."""
    s = dataclasses.replace(_small(SCN / "beyond-ls4-tilted-4.0m.toml", points=((1.4, 1.4, 0.0),),
                                   rotations=((0.0, 0.0, 300.0),)), methods=["ml", "track"])
    s = dataclasses.replace(s, variants=s.variants[:1])
    res = run_scenario(s, trials=4, seed=3, jobs=1, progress=False, keep_messages=False)
    ok = res.has_pose[0, 0, 0]
    assert ok.all()
    np.testing.assert_allclose(res.estimates[0, 0, 0, :, 1, :3], res.estimates[0, 0, 0, :, 0, :3], atol=1e-6)
    assert np.ptp(res.estimates[0, 0, 0, :, 0, 0]) > 1e-5      # the trials differ (noise), so the test can fail
