"""`lps simulate` runs every scenario kind with one command: Monte Carlo, coverage, centralized, fusion."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lps.evaluation.simulate import _scenario_kind

SCN = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def test_every_scenario_file_names_a_runnable_kind():
    kinds = {f.stem: _scenario_kind(f) for f in SCN.glob("*.toml")}
    assert kinds and all(k in (None, "montecarlo", "coverage", "centralized", "robot_fusion", "calibration")
                         for k in kinds.values()), kinds
    assert kinds["thesis-fig-5.8"] == "centralized" and kinds["thesis-fig-6.26"] == "robot_fusion"


@pytest.mark.slow
def test_simulate_dispatches_a_fusion_scenario(tmp_path):
    res = subprocess.run([sys.executable, "-m", "lps", "simulate", "--scenario", str(SCN / "thesis-fig-6.27.toml"),
                          "-o", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert {"ir", "us", "kf"} <= set(m["results"])
