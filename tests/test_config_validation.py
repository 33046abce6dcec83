"""`lps up` validates the whole deployment before starting anything (lps.config_schema).

Each malformed deployment below (the default one with one mistake) must give exit 2 and exactly one
mistake line naming the dotted key; no recording folder, no process. The first seven were accepted
with exit 0 before (issue 16).
"""

from __future__ import annotations

import re
import subprocess
import sys

import psutil
import pytest

from lps.cli import main as lps_main
from lps.config import DEFAULT_CONFIG, REPO_ROOT, load_deployment
from lps.config_schema import validate_deployment

BASE = DEFAULT_CONFIG.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                          f'zenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"')


@pytest.fixture(autouse=True)
def _credentials(tmp_path, monkeypatch):
    monkeypatch.setenv("LPS_CREDENTIALS", str(tmp_path / "creds"))


def _sub(old, new):
    def f(text):
        assert old in text, old
        return text.replace(old, new, 1)
    return f


def _append(extra):
    return lambda text: text + "\n" + extra + "\n"


def _drop_receivers(text):
    out, skip = [], False
    for line in text.splitlines():
        if line.startswith("["):
            skip = line.startswith("[receivers")
        if not skip:
            out.append(line)
    return "\n".join(out) + "\n"


CASES = [
    ("max_frames<0", _sub('source = "sim"            # "sim"', 'max_frames = -5\nsource = "sim"  #'), "acquisition.max_frames"),
    ("rotate_mb<0", _sub("chunk_kb = 256", "chunk_kb = 256\nrotate_mb = -5"), "recorder.rotate_mb"),
    ("snr -1e308", _sub("snr_db = 10.0", "snr_db = -1e308"), "receivers.rx0.snr_db"),
    ("methods []", _sub('methods = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]\nprimary = "ml-level"',
                        "methods = []"), "pose.methods"),
    ("no receivers", _drop_receivers, "receivers"),
    ("viewer rate<0", _sub("trace_rate_hz = 2.0", "trace_rate_hz = -2"), "viewer.trace_rate_hz"),
    ("chunk_kb<0", _sub("chunk_kb = 256", "chunk_kb = -1"), "recorder.chunk_kb"),
    ("unknown table", _append("[recoder]\nchunk_kb = 1"), "recoder"),
    ("unknown key", _sub("chunk_kb = 256", "chunk_kb = 256\nrotate_mbb = 5"), "recorder.rotate_mbb"),
    ("primary not a method", _sub('primary = "ml-level"', 'primary = "nope"'), "pose.primary"),
    ("unknown method", _sub('methods = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]',
                            'methods = ["aoa", "ml-level", "banana"]'), "pose.methods[2]"),
    ("code length", _sub("code_length = 1151", "code_length = 1000"), "cell.code_length"),
    ("code index", _sub("code_index = 1", "code_index = 99"), "cell.beacons[1].code_index"),
    ("duplicate beacon", _sub('id = "B2"', 'id = "B1"'), "cell.beacons[1].id"),
    ("source", _sub('source = "sim"            # "sim"', 'source = "usb"  #'), "acquisition.source"),
    ("image model", _sub('model = "auto"', 'model = "cubic"'), "image_points.model"),
    ("ratio", _append("[correlation]\nratio = \"max\""), "correlation.ratio"),
    ("web port", _sub("trace_rate_hz = 2.0", "trace_rate_hz = 2.0\nweb_port = 70000"), "viewer.web_port"),
    ("security", _sub("[bus]", '[bus]\nsecurity = "tls"'), "bus.security"),
    ("zenoh config", lambda t: t.replace(str(REPO_ROOT / "deploy" / "zenoh" / "peer.json5"), "nowhere.json5"),
     "bus.zenoh_config"),
    ("compression", _sub("chunk_kb = 256", "chunk_kb = 256\ncompression = \"gzip\""), "recorder.compression"),
    ("receiver key", _sub("snr_db = 10.0", "snr_db = 10.0\nsnr = 3"), "receivers.rx0.snr"),
    ("attitude", _sub("snr_db = 10.0", "snr_db = 10.0\nattitude = \"tilted\""), "receivers.rx0.attitude"),
    ("unknown service", _sub('name = "default"', 'name = "default"\nservices = ["pose/rx0", "teleport/x"]'),
     "deployment.services[1]"),
    ("correlation rate 0", _append("[correlation]\ntrace_rate_hz = 0"), "correlation.trace_rate_hz"),
    ("rotate_s string", _sub("chunk_kb = 256", "chunk_kb = 256\nrotate_s = \"10\""), "recorder.rotate_s"),
    ("privacy bool", _append("[privacy]\npose_leaves_host = \"no\""), "privacy.pose_leaves_host"),
    ("max_frames float", _sub('source = "sim"            # "sim"', 'max_frames = 1.5\nsource = "sim"  #'),
     "acquisition.max_frames"),
    ("nan rate", _sub("trace_rate_hz = 2.0", "trace_rate_hz = nan"), "viewer.trace_rate_hz"),
    ("start wait", _sub('source = "sim"            # "sim"', 'start_wait_s = -1.0\nsource = "sim"  #'),
     "acquisition.start_wait_s"),
]


def _mistake_lines(err: str) -> list[str]:
    lines = [ln.strip() for ln in err.strip().splitlines() if ln.strip()]
    if lines and "mistake" in lines[0] and "nothing started" in lines[0]:
        return lines[1:]
    return [re.sub(r"^lps up: error: (\S+: )?", "", ln) for ln in lines]


def test_at_least_23_cases():
    assert len(CASES) >= 23


@pytest.mark.parametrize("case, edit, key", CASES, ids=[c[0] for c in CASES])
def test_malformed_deployment_exit_2_one_line(case, edit, key, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(edit(BASE))
    rec = tmp_path / "rec"
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    rc = lps_main(["up", "--config", str(cfg), "--record", str(rec), "--duration", "5"])
    err = capsys.readouterr().err
    lines = _mistake_lines(err)
    print(f"{case}: exit {rc}: {lines}")
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(key + ":") or f" {key}:" in lines[0] or lines[0].startswith(key + " "), err
    assert not rec.exists()                                  # nothing created
    assert {p.pid for p in psutil.Process().children(recursive=True)} == before   # nothing started


def test_real_exit_code(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(CASES[1][1](CASES[0][1](BASE)))
    r = subprocess.run([sys.executable, "-m", "lps", "up", "--config", str(cfg), "--record", str(tmp_path / "rec")],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = _mistake_lines(r.stderr)
    assert [ln.split(":")[0] for ln in lines] == ["acquisition.max_frames", "recorder.rotate_mb"], r.stderr
    assert not (tmp_path / "rec").exists()


def test_shipped_deployments_are_valid():
    files = [DEFAULT_CONFIG, *sorted((REPO_ROOT / "deploy").glob("*.toml")),
             *sorted((REPO_ROOT / "deploy" / "two-hosts").glob("*.toml"))]
    for f in files:
        assert validate_deployment(load_deployment(f)) == [], f


def test_schema_keys_match_what_the_services_accept():
    """The up-front schema and each service's own `reject_unknown` list name the same keys (a key
    added to a service must be added to lps/config_schema.py too)."""
    from lps.config_schema import SCHEMA

    pattern = re.compile(r'reject_unknown\(\s*\w+,\s*\{([^}]*)\},\s*"(\w+)"', re.S)
    found = {}
    for f in sorted((REPO_ROOT / "services").glob("*.py")):
        for keys_src, table in pattern.findall(f.read_text()):
            found[table] = {k.strip().strip('"') for k in keys_src.split(",") if k.strip()}
    assert found, "no reject_unknown calls found in services/"
    for table, service_keys in found.items():
        assert table in SCHEMA, table
        assert set(SCHEMA[table]) == service_keys, (table, set(SCHEMA[table]) ^ service_keys)
