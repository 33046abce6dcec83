"""Process supervision of `lps up` (lps.launcher.up): no orphans on SIGKILL, a heartbeat watchdog that
restarts a hung service, exponential restart backoff, and a SIGTERM that always ends a service."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lps.bus import keys
from lps.bus.typed import TypedPublisher
from lps.launcher.up import Child, Launcher, build_parser
from lps.msg import pb

ROOT = Path(__file__).resolve().parents[1]


def _deployment(tmp_path: Path, services=("recorder", "beacon_control/cell0")) -> Path:
    """The default deployment's cell with only a few services (quick to start on a loaded machine)."""
    text = (ROOT / "deploy" / "default.toml").read_text()
    listed = ", ".join(f'"{s}"' for s in services)
    text = text.replace('[deployment]\nname = "default"', f'[deployment]\nname = "supervision"\nservices = [{listed}]', 1)
    text = text.replace('zenoh_config = "zenoh/peer.json5"', f'zenoh_config = "{ROOT / "deploy" / "zenoh" / "peer.json5"}"')
    cfg = tmp_path / "supervision.toml"
    cfg.write_text(text)
    return cfg


def _gone(pid: int) -> bool:
    """No such process, or a zombie waiting for a reaper (it runs nothing)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _start_up(cfg: Path, tmp_path: Path, *extra: str):
    log = open(tmp_path / "up.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "lps", "up", "--config", str(cfg), "--duration", "120",
                             "--record", str(tmp_path / "rec"), *extra], stdout=log, stderr=subprocess.STDOUT,
                            cwd=ROOT, start_new_session=True)
    return proc, tmp_path / "up.log"


def _wait_for(log: Path, pattern: str, timeout_s: float, count: int = 1, proc=None) -> list[re.Match]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = list(re.finditer(pattern, log.read_text(errors="replace")))
        if len(found) >= count:
            return found
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.2)
    raise AssertionError(f"{pattern!r} x{count} not in {log} within {timeout_s} s:\n{log.read_text(errors='replace')}")


def _up_pids(log: Path) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"(\S+/\S+) (?:up|restarted) \(pid (\d+)\)",
                                                             log.read_text(errors="replace"))}


def _cleanup(proc, pids):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.slow
def test_sigkill_of_lps_up_leaves_no_service_running(tmp_path):
    cfg = _deployment(tmp_path)
    proc, log = _start_up(cfg, tmp_path)
    pids: dict[str, int] = {}
    try:
        _wait_for(log, r"beacon_control/\S+ up \(pid", 90, proc=proc)
        pids = _up_pids(log)
        assert set(pids) == {"recorder/main", "beacon_control/cell0"}, pids
        assert not any(_gone(p) for p in pids.values())
        proc.send_signal(signal.SIGKILL)                  # the launcher only (services have their own sessions)
        proc.wait()
        time.sleep(5.0)
        left = {k: p for k, p in pids.items() if not _gone(p)}
        assert not left, f"orphans 5 s after SIGKILL of lps up: {left}"
        # the recorder was told to stop (SIGTERM as parent-death signal): its file is finished and indexed
        from mcap.reader import make_reader

        files = list((tmp_path / "rec").glob("*.mcap"))
        assert files
        with open(files[0], "rb") as fh:
            assert make_reader(fh).get_summary() is not None
    finally:
        _cleanup(proc, pids.values())


@pytest.mark.slow
def test_hung_service_is_detected_and_restarted(tmp_path):
    """SIGSTOP beacon control (a hang: alive, no status): restarted with a new pid within 10 s."""
    cfg = _deployment(tmp_path)
    proc, log = _start_up(cfg, tmp_path, "--watchdog", "4")
    pids: dict[str, int] = {}
    try:
        _wait_for(log, r"beacon_control/\S+ up \(pid", 90, proc=proc)
        pids = _up_pids(log)
        old = pids["beacon_control/cell0"]
        time.sleep(2.0)                                   # let its heartbeat be seen
        os.kill(old, signal.SIGSTOP)
        t0 = time.monotonic()
        _wait_for(log, r"beacon_control/cell0 restarted \(pid (\d+)\)", 10.0, proc=proc)
        took = time.monotonic() - t0
        new = _up_pids(log)["beacon_control/cell0"]
        assert new != old and not _gone(new) and _gone(old)
        assert "hung; killing and restarting" in log.read_text()
        print(f"hang detected and restarted in {took:.1f} s")
        pids["new"] = new
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        assert "restarted: beacon_control/cell0 x1" in log.read_text()
    finally:
        _cleanup(proc, pids.values())


def test_restart_backoff_is_exponential_with_a_cap(router, tmp_path):
    """A service that exits at once (e.g. a missing file) is restarted after 0.5, 1, 2, 4 ... s, capped."""
    session, _ = router
    cfg = _deployment(tmp_path, services=("recorder",))
    args = build_parser().parse_args(["--config", str(cfg), "--backoff", "0.5", "--backoff-cap", "2"])
    launcher = Launcher(args)
    launcher.session = session
    launcher.event_pub = TypedPublisher(session, keys.events("launcher", "main"), pb.Event, "launcher/main")
    child = Child("failing", "main", [sys.executable, "-c", "import sys; sys.exit(3)"], dict(os.environ), None)
    launcher.children = [child]
    child.start()
    starts = [time.monotonic()]
    pid = child.proc.pid
    t_end = time.monotonic() + 10.0
    while time.monotonic() < t_end:
        launcher.supervise_once()
        if child.proc.pid != pid:
            pid = child.proc.pid
            starts.append(time.monotonic())
        time.sleep(0.02)
    child.proc.wait()
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    lines = [e for e in launcher.events if "exited with code 3" in e]
    print("restarts in 10 s:", len(gaps), "gaps", [round(g, 2) for g in gaps])
    assert 3 <= len(gaps) <= 7, gaps                      # was 11 in 10 s without backoff
    assert all(g >= 0.5 for g in gaps)
    assert gaps[1] > 1.6 * gaps[0] - 0.2                   # doubling (process start time adds to each)
    assert max(gaps) < 2.0 + 1.5                           # capped at 2 s (+ the run of the process)
    assert re.search(r"restart #1 in 0\.5 s \(backoff 0\.5 s doubling per quick failure, cap 2 s\)", lines[0])


def test_sigterm_ends_a_service_whose_handler_is_busy(router, tmp_path):
    """A second SIGTERM ends a service stuck in a long handler at once (a first one after the grace)."""
    code = (
        "import time, sys\n"
        "from lps.bus.service import Service, install_signal_handlers\n"
        "from lps.config import load_deployment\n"
        "svc = Service(load_deployment(sys.argv[1]), 'main')\n"
        "install_signal_handlers(svc, grace_s=30)\n"
        "print('busy', flush=True)\n"
        "t = time.monotonic()\n"
        "while time.monotonic() - t < 60: sum(range(1000))   # a long rebuild in Python\n"
    )
    cfg = _deployment(tmp_path, services=("recorder",))
    p = subprocess.Popen([sys.executable, "-c", code, str(cfg)], stdout=subprocess.PIPE, cwd=ROOT)
    assert p.stdout.readline().strip() == b"busy"
    p.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    assert p.poll() is None                               # first: asks the loop to stop (busy: not yet)
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=5) == 128 + signal.SIGTERM
    assert time.monotonic() - t0 < 2.0
    # and the grace alone ends it too
    code2 = code.replace("grace_s=30", "grace_s=1")
    p = subprocess.Popen([sys.executable, "-c", code2, str(cfg)], stdout=subprocess.PIPE, cwd=ROOT)
    assert p.stdout.readline().strip() == b"busy"
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=10) == 128 + signal.SIGTERM
    assert time.monotonic() - t0 < 5.0
