"""The centralized and IR/US fusion deployments run end to end over the bus (`lps up --config ...`)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.mark.parametrize("config, expect", [
    ("centralized.toml", ["T1:lse", "T1:nlse", "T1:ekf", "T2:ekf"]),
    ("fusion.toml", ["fused", "us"]),
])
def test_deployment_publishes_fixes(tmp_path, config, expect):
    res = subprocess.run([sys.executable, "-m", "lps", "up", "--config", str(ROOT / "deploy" / config), "--duration",
                          "12", "--record", str(tmp_path), "--summary-json", str(tmp_path / "s.json")],
                         capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads((tmp_path / "s.json").read_text())
    for m in expect:
        assert s["methods"][m]["fixes"] >= 5, (m, s["methods"])
    assert not s["restarts"]
    if config == "fusion.toml":   # fused fixes are scored against the robot's truth
        assert s["methods"]["fused"]["e3d_median_m"] < 0.15
    if config == "centralized.toml":   # target fixes against lps/v1/target/<target>/truth (30 dB, 3 receivers)
        for m in ("T1:nlse", "T1:ekf", "T2:ekf"):
            assert s["methods"][m]["scored"] >= 5, (m, s["methods"][m])
            assert s["methods"][m]["e3d_median_m"] < 0.06, (m, s["methods"][m])
