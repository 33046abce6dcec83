import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session):
    """Compile the pose kernels once (lps.pose.warm_up) before any test: in a fresh clone it writes numba's
    cache, so that the service subprocesses the tests start load it instead of compiling for seconds."""
    from lps.acquisition.sim_source import warm_up as sim_warm_up
    from lps.pose import warm_up

    warm_up()
    sim_warm_up()      # the simulator's kernels too (lps.acquisition._sim_kernels)


@pytest.fixture
def router():
    """A plain zenoh router (no TLS, no access control) on a free loopback port; yields (session,
    endpoint). Subprocesses reach it through LPS_ZENOH_CONNECT, with LPS_BUS_SECURITY=none (the
    secured bus has its own tests: test_security.py, test_two_hosts.py)."""
    from lps.bus.session import free_tcp_port, loopback_endpoint, open_router

    endpoint = loopback_endpoint(free_tcp_port())
    session = open_router(listen=[endpoint])
    old = {k: os.environ.get(k) for k in ("LPS_ZENOH_CONNECT", "LPS_BUS_SECURITY")}
    os.environ["LPS_ZENOH_CONNECT"] = endpoint
    os.environ["LPS_BUS_SECURITY"] = "none"
    try:
        yield session, endpoint
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        session.close()


def wait_alive(session, key: str, timeout_s: float = 20.0, proc=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return True
        time.sleep(0.05)
    return False


def start_service(name: str, config: Path, instance: str, log_path: Path, env=None) -> subprocess.Popen:
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "lps", "service", name, "--config", str(config),
                             "--instance", instance], stdout=open(log_path, "wb"), stderr=subprocess.STDOUT,
                            env=e, cwd=ROOT)


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
