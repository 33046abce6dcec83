"""The robot experiment of thesis §6.3.3 with the optical chain as its IR input, the robot
trajectory kind of the deployment files, and the scenario runner ``python -m lps.fusion.evaluate``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lps import constants as K
from lps.errors import ConfigError
from lps.fusion.evaluate import compute_metrics, load_robot_scenario, run
from lps.fusion.evaluate import main as evaluate_main
from lps.fusion.experiment import (
    OpticalChainIr,
    fusion_config_from_dict,
    run_robot_experiment,
    scenario2_cell,
    us_system_from_dict,
)
from lps.qada.coverage import received
from lps.qada.geometry import Intrinsics
from lps.world.robot import thesis_robot
from lps.world.trajectory import trajectory_from_dict

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "deploy" / "scenarios"


# --- the robot trajectory kind ----------------------------------------------------------------------
def test_robot_trajectory_kind_builds_the_thesis_robot():
    tr = trajectory_from_dict({"kind": "robot", "path": "outer", "height_m": 0.0})
    ref = thesis_robot("outer", height_m=0.0)
    for t in (0.0, 13.3, 47.0, 80.0):
        assert np.allclose(tr.position_m(t), ref.position_m(t)) and np.allclose(tr.R(t), ref.R(t))
    assert tr.position_m(10.0).tolist() == [2.0, 0.5, 0.0]                   # 1.5 m along the first side
    slow = trajectory_from_dict({"kind": "robot", "path": "inner", "speed_m_s": 0.05, "room_size_m": [6, 6, 3]})
    assert np.allclose(slow.position_m(20.0)[:2], [3.0, 2.0])               # 2 m square centred at (3, 3)
    with pytest.raises(ConfigError, match="trajectory.lap"):
        trajectory_from_dict({"kind": "robot", "lap": 2})
    with pytest.raises(ConfigError, match="path"):
        trajectory_from_dict({"kind": "robot", "path": "diagonal"})


# --- the scene ----------------------------------------------------------------------------------------
def test_scenario2_cell_and_the_coverage_of_the_two_apertures():
    cell = scenario2_cell()
    b = cell.beacon_positions_m()
    assert np.allclose(b.mean(axis=0), [2.0, 2.0, 3.4]) and np.allclose(np.ptp(b[:, :2], axis=0), 1.25)
    assert cell.code_length == 1151 and [x.shift_samples for x in cell.beacons] == [0, 10, 20, 30]
    # Why the chain uses scenario no. 2's 3.9 mm aperture: with 2.75 mm no point of the outer path
    # has three beacons lighting all four quadrants; with 3.9 mm every point of both paths has four.
    for path in ("outer", "inner"):
        r = thesis_robot(path, height_m=0.0)
        pts = r.position_m(np.arange(0.0, r.lap_time_s, 0.5))
        n39 = received(b, pts, Intrinsics(side_mm=3.9)).sum(axis=1)
        n275 = received(b, pts, Intrinsics(side_mm=2.75)).sum(axis=1)
        assert np.all(n39 == 4)
        assert np.all(n275 < 3) if path == "outer" else np.all(n275 == 4)


# --- the optical chain as the IR input -----------------------------------------------------------------
def test_optical_chain_ir_follows_the_robot():
    robot = thesis_robot("inner", height_m=0.0)
    chain = OpticalChainIr(robot, seed=3)
    errs = []
    for k in range(10, 16):           # after the AGC has settled
        t = 0.5 * k
        fix = chain(t, robot.position_m(t))
        if fix is not None:
            errs.append(np.linalg.norm(fix[:2] - robot.position_m(t)[:2]))
    assert len(errs) >= 4 and max(errs) < 0.08
    with pytest.raises(ConfigError, match="frame time"):
        chain(0.25, robot.position_m(0.25))
    with pytest.raises(ConfigError, match="robot"):
        chain(8.0, robot.position_m(8.0) + [0.1, 0.0, 0.0])


def test_experiment_with_the_chain_fuses_and_beats_availability():
    r = run_robot_experiment("inner", seed=2, duration_s=12.0, ir_source="chain")
    assert r.ir_source == "chain" and r.n_epochs == 24
    assert r.fix_rate["kf"] >= max(r.fix_rate["ir"], r.fix_rate["us"])
    assert np.percentile(r.errors_m["kf"], 90) < K.FUSION_THESIS_P90_INNER_M
    # every epoch without an IR fix is explained
    assert sum(r.ir_failures.values()) == round((1 - r.fix_rate["ir"]) * r.n_epochs)
    with pytest.raises(ConfigError, match="ir_source"):
        run_robot_experiment("inner", ir_source="camera", duration_s=1.0)


def test_configuration_tables():
    c = fusion_config_from_dict({"preset": "cv", "r_m2": {"ir": 4e-4, "us": 9e-4}, "gate": "both"})
    assert c.motion_model == "constant_velocity" and c.r_m2 == {"ir": 4e-4, "us": 9e-4} and c.gate == "both"
    assert fusion_config_from_dict(None).r_joint_m2 == {"ir": 1e-4, "us": 1e-6}       # the thesis' filter
    with pytest.raises(ConfigError, match="fusion.gain"):
        fusion_config_from_dict({"gain": 2})
    with pytest.raises(ConfigError, match="fusion.gate"):
        fusion_config_from_dict({"gate": "sometimes"})
    us = us_system_from_dict({"snr_db": 15, "blockage_probability": 0.1}, seed=3)
    assert us.snr_db == 15 and us.blockage_probability == 0.1 and us.beacons_m.shape == (4, 3)
    with pytest.raises(ConfigError, match="ultrasonic.colour"):
        us_system_from_dict({"colour": 1})


# --- the scenario runner -----------------------------------------------------------------------------
@pytest.mark.parametrize("name,path,bound", [("thesis-fig-6.26", "outer", 13.0), ("thesis-fig-6.27", "inner", 7.0)])
def test_scenario_files_load(name, path, bound):
    scn = load_robot_scenario(SCENARIOS / f"{name}.toml")
    assert scn.name == name and scn.path == path and scn.ir_source == "chain" and scn.height_m == 0.0
    assert scn.methods[:3] == ["ir", "us", "kf"] and scn.expected["p90_kf_cm"] == bound
    assert scn.ir_options["method"] == "ml-level" and scn.ir_options["intrinsics"].side_mm == 3.9


def test_evaluate_writes_metrics_in_the_evaluation_format(tmp_path):
    src = (SCENARIOS / "thesis-fig-6.27.toml").read_text().replace('source = "chain"', 'source = "model"')
    for key in ("method", "snr_db", "multipath", "side_mm", "h_ap_mm"):
        src = "\n".join(line for line in src.splitlines() if not line.startswith(f"{key} ="))
    scn_file = tmp_path / "model.toml"
    scn_file.write_text(src)
    out = tmp_path / "out"
    assert evaluate_main([str(scn_file), "-o", str(out), "--laps", "1.2"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "thesis-fig-6.27" and m["seed"] == 1 and set(m["results"]) == {"ir", "us", "kf",
                                                                                          "kf-thesis"}
    for name, res in m["results"].items():
        t = res["total"]
        assert len(res["points"]) == 2 and res["points"][0]["label"] == "lap 1"
        assert t["n"] == sum(p["n"] for p in res["points"]) and 0 < t["fix_rate"] <= 1
        for c in ("x", "y", "e2d"):
            assert set(t[c]) == {"abs_mean_error_cm", "abs_median_error_cm", "std_cm", "mean_abs_cm", "p90_abs_cm"}
        if name.startswith("kf"):
            assert t["z"] is None and t["e3d"] is None         # the filter is planar
        else:
            assert t["e3d"]["p90_abs_cm"] >= t["e2d"]["p90_abs_cm"]
    assert (out / "cdf.png").exists() and (out / "estimates.csv").exists() and (out / "run.json").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace('path = "inner"', 'path = "inner"\nwheels = 3'))
    assert evaluate_main([str(bad), "-o", str(out)]) == 2


# --- Figs. 6.26 / 6.27 with the optical chain (whole laps: slow) ----------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name,bound_m", [("thesis-fig-6.27", K.FUSION_THESIS_P90_INNER_M),
                                          ("thesis-fig-6.26", K.FUSION_THESIS_P90_OUTER_M)])
def test_figs_6_26_6_27_with_the_optical_chain(name, bound_m):
    scn = load_robot_scenario(SCENARIOS / f"{name}.toml")
    res = run(scn, laps=1)
    m = compute_metrics(res, scn, scn.seed)["results"]
    p90 = {k: m[k]["total"]["e2d"]["p90_abs_cm"] / 100 for k in ("ir", "us", "kf")}
    rate = {k: m[k]["total"]["fix_rate"] for k in ("ir", "us", "kf")}
    assert p90["kf"] < bound_m
    assert p90["kf"] <= min(p90["ir"], p90["us"]) * 1.05       # at (or within 5 % of) the better system
    # availability at least each single system's (issue 14): the IR chain no longer loses the frames where a
    # few ADC codes clip (lps.correlation.clipping), so it can be 100 % itself and the fused rate equal to it
    assert rate["kf"] >= max(rate["ir"], rate["us"]) and rate["kf"] > min(rate["ir"], rate["us"])
