"""Receiver calibration (thesis §4.4, §6.2.2): Algorithm 1, the joint estimator, lps calibrate."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lps.calibration import (
    SingularDesign,
    ThesisOptions,
    calibrate_joint,
    calibrate_thesis,
    load_calibration_data,
    read_ground_truth_csv,
)
from lps.calibration.cli import main as calibrate_main
from lps.calibration.model import frame_positions, positioning_errors
from lps.calibration.simulate import (
    load_calibration_scenario,
    run_experiment,
    simulate_scenario,
    synthetic_data,
)
from lps.calibration.thesis import _jac_delta, branch_and_bound, phase1_aperture_height
from lps.errors import ConfigError, LpsError, RecordingError
from lps.qada.geometry import Intrinsics

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "deploy" / "scenarios" / "thesis-sec-6.2.2.toml"
TRUE = Intrinsics(h_ap_mm=2.55, side_mm=2.75, x_c_mm=0.055, y_c_mm=-0.035, lam=1.25, delta_rad=0.1)
NOMINAL = Intrinsics(h_ap_mm=2.55, side_mm=2.75)


def _close(intr: Intrinsics):
    assert abs(intr.x_c_mm - TRUE.x_c_mm) < 0.005, intr
    assert abs(intr.y_c_mm - TRUE.y_c_mm) < 0.005, intr
    assert abs(intr.lam / TRUE.lam - 1) < 0.02, intr
    assert abs(intr.delta_rad - TRUE.delta_rad) < 0.01, intr


# --- the §6.2.2 experiment, simulated end to end (10 runs per point and rotation) -----------------

@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal")
    scn = load_calibration_scenario(SCENARIO)
    rec = simulate_scenario(scn, out, runs=10)
    res = run_experiment(scn, out, rec)
    return scn, out, rec, res


def test_scenario_is_the_thesis_experiment():
    scn = load_calibration_scenario(SCENARIO)
    assert scn.true_intrinsics == TRUE
    assert scn.nominal_intrinsics == NOMINAL
    assert [g for _, _, g in scn.rotations_deg] == [0.0, 120.0, 210.0, 300.0]
    assert len(scn.points) == 3 and scn.runs == 50 and scn.snr_db == 10.0
    assert scn.cell.code_length == 1151 and np.allclose(scn.cell.beacon_positions_m()[:, 2], 3.4)


def test_scenario_loads_with_the_evaluation_loader():
    scenario = pytest.importorskip("lps.evaluation.scenario")
    s = scenario.load_scenario(SCENARIO)
    assert s.receiver.intrinsics == TRUE and s.receiver.estimator_intrinsics == NOMINAL


def test_both_methods_recover_the_injected_intrinsics(experiment):
    _, _, rec, res = experiment
    assert rec["frames"] == 3 * 4 * 10
    assert res["data"].valid.all()              # the held AGC gains never clip
    _close(res["thesis"].intrinsics)
    _close(res["joint"].intrinsics)
    # the joint estimate lies within 4 of its own standard deviations of the truth
    for k in ("x_c_mm", "y_c_mm", "lam", "delta_rad"):
        assert abs(getattr(res["joint"].intrinsics, k) - getattr(TRUE, k)) < 4 * res["joint"].std[k], k


def test_positioning_before_and_after(experiment):
    st = experiment[3]["stats"]
    assert st["nominal"]["mean_abs_z_cm"] > 50              # uncalibrated: the z error of Fig. 6.13 (~1 m)
    for k in ("thesis", "joint"):
        assert st[k]["mean_abs_z_cm"] < 0.2 * st["nominal"]["mean_abs_z_cm"]
        assert st[k]["mean_abs_x_cm"] + st[k]["mean_abs_y_cm"] < 0.5 * (
            st["nominal"]["mean_abs_x_cm"] + st["nominal"]["mean_abs_y_cm"])
    j, t = st["joint"], st["true"]
    for ax in "xyz":
        assert abs(j[f"mean_abs_{ax}_cm"] - t[f"mean_abs_{ax}_cm"]) < 0.25 + 0.05 * t[f"mean_abs_{ax}_cm"], ax
    assert j["no_fix"] == t["no_fix"] == 0
    report = experiment[3]["report"]
    assert "joint calibration" in report and "true intrinsics" in report


def test_output_loads_in_the_image_points_service(experiment):
    image_points = pytest.importorskip("services.image_points")
    out = experiment[1]
    for name in ("thesis", "joint"):
        intr, method = image_points.load_calibration(out / f"{name}.toml", "rx0")
        assert method == name
        assert intr == experiment[3][name].intrinsics


def test_cli_with_csv_and_segments_ground_truth(experiment, tmp_path):
    _, out, rec, res = experiment
    calib = tmp_path / "c.toml"
    assert calibrate_main([str(rec["mcap"]), "--ground-truth", str(rec["ground_truth"]), "--nominal",
                           str(out / "nominal.toml"), "-o", str(calib)]) == 0
    import tomllib

    d = tomllib.loads(calib.read_text())
    assert d["method"] == "joint"
    assert d["receivers"]["rx0"]["intrinsics"]["lam"] == pytest.approx(res["joint"].intrinsics.lam, abs=1e-9)
    assert set(d["receivers"]["rx0"]["std"]) == {"x_c_mm", "y_c_mm", "lam", "delta_rad"}
    # the same poses as labelled segments of frame numbers: the same answer
    seg = tmp_path / "seg.csv"
    lines = ["label,seq_from,seq_to,x_m,y_m,z_m,gamma_deg"]
    data = res["data"]
    for g, lb in enumerate(data.group_labels):
        seqs = data.frame_seq[data.group == g]
        x, y, z = data.position_m[data.group == g][0]
        gam = np.degrees(data.rotation_rad[data.group == g][0, 2])
        lines.append(f"G{g},{seqs.min()},{seqs.max()},{x},{y},{z},{gam}")
    seg.write_text("\n".join(lines) + "\n")
    d2 = load_calibration_data([rec["mcap"]], seg)
    r2 = calibrate_joint(d2, NOMINAL)
    assert r2.intrinsics.x_c_mm == pytest.approx(res["joint"].intrinsics.x_c_mm, abs=1e-9)


def test_peaks_only_recording_is_used_and_empty_recording_is_refused(experiment, tmp_path):
    from lps.bus import keys
    from lps.pipeline import CorrelationStage
    from lps.recording.reader import RecordReader
    from lps.recording.writer import McapRecorder

    src = experiment[2]["mcap"]
    peaks_path, empty_path = tmp_path / "peaks.mcap", tmp_path / "empty.mcap"
    stage = None
    with McapRecorder(path=peaks_path) as w, McapRecorder(path=empty_path) as e:
        for rec, msg in RecordReader(src).messages():
            if rec.type_name == "lps.v1.CellConfig":
                from lps.beacons.cell import CellConfig

                stage = CorrelationStage(CellConfig.from_proto(msg))
                w.write(rec.topic, rec.type_name, rec.payload, rec.log_time_ns)
                e.write(rec.topic, rec.type_name, rec.payload, rec.log_time_ns)
            elif rec.type_name == "lps.v1.RawFrame" and msg.frame.frame_seq < 40:
                pk, _, _ = stage.process(msg)
                w.write(keys.peaks("rx0"), "lps.v1.CorrelationPeaks", pk.SerializeToString(), rec.log_time_ns)
            elif rec.type_name == "lps.v1.GroundTruth":
                w.write(rec.topic, rec.type_name, rec.payload, rec.log_time_ns)
    d = load_calibration_data([peaks_path], "recording")
    assert d.n_frames == 40 and d.valid.all()
    with pytest.raises(RecordingError, match="no raw frames"):
        load_calibration_data([empty_path], "recording")


def test_ground_truth_matching_no_frame_exits_2(experiment, tmp_path):
    rec = experiment[2]
    gt = tmp_path / "late.csv"
    gt.write_text("t_ns,x_m,y_m,z_m,gamma_deg\n999000000000000,1.0,1.0,0.0,0.0\n")
    cp = subprocess.run([sys.executable, "-m", "lps", "calibrate", str(rec["mcap"]), "--ground-truth", str(gt),
                         "-o", str(tmp_path / "x.toml")], capture_output=True, text=True, cwd=ROOT)
    assert cp.returncode == 2, cp.stderr
    assert "matches no recorded frame" in cp.stderr and "Traceback" not in cp.stderr
    assert not (tmp_path / "x.toml").exists()


# --- fast checks on synthetic observations (no signals) -------------------------------------------

def test_noise_free_synthetic_recovery_is_exact():
    data = synthetic_data(TRUE, sigma_p=0.0)
    j = calibrate_joint(data, NOMINAL)
    for k in ("x_c_mm", "y_c_mm", "lam", "delta_rad"):
        assert getattr(j.intrinsics, k) == pytest.approx(getattr(TRUE, k), abs=1e-9)
    assert j.residual_rms_mm < 1e-9
    small = synthetic_data(TRUE, sigma_p=0.0, points=((1.33, 1.0), (1.1, 1.1)), gammas_deg=(0.0, 210.0))
    t = calibrate_thesis(small, NOMINAL)
    _close(t.intrinsics)
    assert abs(t.intrinsics.x_c_mm - TRUE.x_c_mm) < 0.002 and abs(t.intrinsics.delta_rad - 0.1) < 1e-3


def test_literal_algorithm_1():
    data = synthetic_data(TRUE, sigma_p=0.002, runs=3, seed=4, points=((1.33, 1.0), (1.1, 1.1)),
                          gammas_deg=(0.0, 120.0))
    t = calibrate_thesis(data, NOMINAL, ThesisOptions.literal())
    # the thesis' grids: 0.025 mm and 0.05 final steps, one LLS step at delta = 0
    assert abs(t.intrinsics.x_c_mm - TRUE.x_c_mm) <= 0.0125 + 0.007
    assert abs(t.intrinsics.lam - TRUE.lam) <= 0.05
    assert abs(t.intrinsics.delta_rad - TRUE.delta_rad) < 0.01
    assert t.details["rounds"] == 1


def test_branch_and_bound_iterations_as_the_thesis():
    calls = []
    best, _, n = branch_and_bound(lambda x: (calls.append(1), (x[0] - 0.055) ** 2 + (x[1] + 0.035) ** 2)[1],
                                  [-1, -1], [1, 1], 0.1, 0.025)
    assert n == len(calls) == 21 * 21 + 2 * (25 - 9)          # three iterations: 0.1, 0.05, 0.025 mm
    assert np.allclose(best, [0.05, -0.025])                  # the nearest point of the 0.025 mm grid
    _, _, n = branch_and_bound(lambda x: (x[0] - 1.25) ** 2, [0.5], [2.0], 0.1, 0.05)
    assert n == 16 + 2                                         # two iterations: 0.1 and 0.05


def test_phase1_is_the_pinhole_height_and_eq_4_60_jacobian():
    data = synthetic_data(TRUE, sigma_p=0.0)
    h, hs = phase1_aperture_height(data, NOMINAL)
    assert h == pytest.approx(TRUE.h_ap_mm / TRUE.lam, rel=2e-3)     # Eq. 4.57 measures h_ap / lambda
    p = np.array([[0.1, -0.2], [0.3, 0.05]])
    intr = Intrinsics(side_mm=2.75, lam=1.25)
    J = _jac_delta(p, intr, "linear")
    assert np.allclose(J, -2.75 / 2 * 1.25 * np.column_stack([p[:, 1], -p[:, 0]]))     # Eq. 4.60


def test_unidentifiable_parameters_are_reported():
    data = synthetic_data(TRUE, sigma_p=0.003, runs=2, seed=1)
    r = calibrate_joint(data, NOMINAL, free=("x_c_mm", "y_c_mm", "lam", "delta_rad", "side_mm", "h_ap_mm"))
    assert set(r.unidentifiable) == {"side_mm", "h_ap_mm"}
    assert r.intrinsics.side_mm == NOMINAL.side_mm and r.intrinsics.h_ap_mm == NOMINAL.h_ap_mm
    assert any("l*lambda" in n for n in r.notes) and any("h_ap/lambda" in n for n in r.notes)
    _close(r.intrinsics)
    text = r.to_toml("rx0")
    assert 'unidentifiable = ["h_ap_mm", "side_mm"]' in text or 'unidentifiable = ["side_mm", "h_ap_mm"]' in text


def test_singular_design_is_refused():
    data = synthetic_data(TRUE, sigma_p=0.0, points=((1.1, 1.1),), gammas_deg=(0.0,))
    data.p[:, 1:] = np.nan                         # one point, one rotation and only one beacon seen
    with pytest.raises(SingularDesign, match="singular design"):
        calibrate_joint(data, NOMINAL)
    with pytest.raises(SingularDesign):
        calibrate_thesis(data, NOMINAL)
    # one point and one rotation with four beacons is determined (8 equations, 4 unknowns): noted, not refused
    one = synthetic_data(TRUE, sigma_p=0.0, points=((1.1, 1.1),), gammas_deg=(0.0,))
    r = calibrate_joint(one, NOMINAL)
    assert any("single point and rotation" in n for n in r.notes)


def test_positions_with_true_intrinsics_are_exact():
    data = synthetic_data(TRUE, sigma_p=0.0)
    est = frame_positions(data.beacons_m, data.p, data.valid, TRUE, "aoa")
    s = positioning_errors(est, data.position_m)
    assert s["p90_3d_cm"] < 1e-6 and s["no_fix"] == 0


@pytest.mark.parametrize("text, match", [
    ("t_ns,x_m,y_m,gamma_deg\n1,0,0,0\n", "missing column"),
    ("t_ns,x_m,y_m,z_m,gamma_deg\n1,0,abc,0,0\n", "row 2, column y_m: expected a number"),
    ("t_ns,x_m,y_m,z_m,gamma_deg\n1.5,0,0,0,0\n", "row 2, column t_ns: expected an integer"),
    ("x_m,y_m,z_m,gamma_deg\n0,0,0,0\n", "t_ns column"),
    ("label,seq_from,seq_to,x_m,y_m,z_m,gamma_deg\nA,5,2,0,0,0,0\n", "row 2, column seq_to"),
    ("t_ns,x_m,y_m,z_m,gamma_deg\n", "no ground-truth rows"),
])
def test_malformed_csv(tmp_path, text, match):
    f = tmp_path / "gt.csv"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_ground_truth_csv(f)


def test_cli_errors_are_lps_errors(tmp_path):
    with pytest.raises(RecordingError, match="no such recording"):
        calibrate_main([str(tmp_path / "none.mcap"), "--ground-truth", "recording", "-o", str(tmp_path / "o.toml")])
    with pytest.raises(ConfigError, match="--free"):
        calibrate_main([str(tmp_path / "none.mcap"), "--ground-truth", "recording", "--free", "x_c_mm,foo",
                        "-o", str(tmp_path / "o.toml")])
    with pytest.raises(LpsError):
        calibrate_main([str(tmp_path / "none.mcap"), "--ground-truth", str(tmp_path / "gt.csv"),
                        "-o", str(tmp_path / "o.toml")])
