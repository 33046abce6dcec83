"""deploy/systemd: the units parse and verify (systemd-analyze), run unprivileged and hardened.

`systemd-analyze verify` checks that ExecStart's binaries exist: the units are verified on a copy
whose /opt/lps paths point at this checkout and this interpreter. Skipped, with the reason, where
systemd-analyze is not installed (CI does not need it: `apt-get install systemd` provides it).
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "deploy" / "systemd"
SERVICES = ("lps-router.service", "lps@.service")


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string((UNITS / name).read_text())
    return cp


@pytest.mark.parametrize("name", SERVICES)
def test_units_run_unprivileged_and_hardened(name):
    u = _unit(name)
    s = u["Service"]
    assert s["User"] == "lps" and s["Group"] == "lps"
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("CapabilityBoundingSet", ""), ("RestrictSUIDSGID", "yes")):
        assert s.get(key) == value, (name, key)
    assert "network-online.target" in u["Unit"]["Wants"] and "network-online.target" in u["Unit"]["After"]
    assert u["Unit"]["PartOf"] == "lps.target" and u["Install"]["WantedBy"] == "lps.target"
    if name == "lps@.service":
        assert s["SupplementaryGroups"] == "dialout"
        assert "tls/" in s["Environment"] or any("tls/" in line for line in (UNITS / name).read_text().splitlines())


def test_sysusers_puts_lps_in_dialout():
    lines = [ln.split() for ln in (UNITS / "lps.sysusers.conf").read_text().splitlines() if ln and ln[0] != "#"]
    assert ["m", "lps", "dialout"] in lines and any(ln[:2] == ["u", "lps"] for ln in lines)


def _copy_for_verify(tmp: Path) -> list[Path]:
    venv_bin = Path(sys.executable).parent
    out = []
    for f in [*SERVICES, "lps.target"]:
        text = (UNITS / f).read_text().replace("/opt/lps/.venv/bin/", f"{venv_bin}/").replace("/opt/lps", str(ROOT))
        dest = tmp / f
        dest.write_text(text)
        out.append(dest)
    # the template is verified through an instance
    inst = tmp / "lps@correlation:rx0.service"
    inst.write_text((tmp / "lps@.service").read_text())
    return [p for p in out if p.name != "lps@.service"] + [inst]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed "
                    "(apt-get install systemd)")
def test_systemd_analyze_verify(tmp_path):
    files = _copy_for_verify(tmp_path)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, files)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    # without a running systemd (containers) verify still parses every directive; only complaints
    # about the units themselves count
    problems = [ln for ln in (r.stdout + r.stderr).splitlines() if any(str(f.name) in ln for f in files)
                or "Unknown key" in ln or "Failed to parse" in ln or "Invalid" in ln]
    assert not problems, r.stdout + r.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_verify_would_catch_a_broken_unit(tmp_path):
    """Negative control: the same check flags a directive systemd cannot parse."""
    bad = tmp_path / "lps-broken.service"
    bad.write_text(_copy_for_verify(tmp_path)[0].read_text().replace("ProtectSystem=strict", "ProtectSystem=bogus"))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(bad)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert "lps-broken.service" in r.stdout + r.stderr and "ProtectSystem" in (r.stdout + r.stderr) or \
        "Failed to parse" in r.stdout + r.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_security_score(tmp_path):
    """Print the exposure score where the offline analysis works (systemd ≥ 250 with --offline)."""
    files = _copy_for_verify(tmp_path)
    for f in files:
        if f.suffix != ".service":
            continue
        r = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(f)],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
        last = [ln for ln in r.stdout.splitlines() if "Overall exposure level" in ln]
        if r.returncode not in (0, 1) or not last:
            pytest.skip(f"systemd-analyze security --offline unavailable: {r.stderr.strip()[:200]}")
        print(f"{f.name}: {last[-1].strip()}")
        score = float(re.search(r"service:\s*([0-9.]+)", last[-1]).group(1))
        assert score < 5.0, r.stdout
