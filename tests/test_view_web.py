"""``lps up --view web``: the rerun web viewer served by the viewer service, on loopback only.

One run of the whole deployment (every service its own process) with a temporary copy of
deploy/default.toml whose ``[viewer]`` ports are free ones. The page must be rerun's web viewer
and every listening socket of the ``lps up`` process tree (router, service peers, the viewer's
gRPC server and its ``rerun --serve-web`` child) must be bound to a loopback address.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import tomllib

from lps.bus.session import loopback_endpoint
from lps.viewer import free_port

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TOML = ROOT / "deploy" / "default.toml"
PEER_JSON5 = ROOT / "deploy" / "zenoh" / "peer.json5"
DURATION_S = 90          # an upper bound: the fixture stops lps up with SIGINT once it has looked
START_TIMEOUT_S = 150   # a loaded 2-core machine: imports and seven processes take a while

pytestmark = pytest.mark.slow

TCP_LISTEN = "0A"


# ---------------------------------------------------------------------------------------------
# /proc helpers
# ---------------------------------------------------------------------------------------------


def _proc_addr(hex_addr: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """Address of a /proc/net/tcp{,6} ``local_address`` (32-bit words in host byte order)."""
    raw = bytes.fromhex(hex_addr)
    words = b"".join(int.from_bytes(raw[i:i + 4], sys.byteorder).to_bytes(4, "big") for i in range(0, len(raw), 4))
    return ipaddress.ip_address(words)


def listening_sockets() -> list[tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int, int]]:
    """(address, port, inode) of every TCP socket in LISTEN state in this network namespace."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except FileNotFoundError:   # no IPv6 in this kernel
            continue
        for line in lines:
            f = line.split()
            if f[3] != TCP_LISTEN:
                continue
            addr, port = f[1].split(":")
            out.append((_proc_addr(addr), int(port, 16), int(f[9])))
    return out


def process_tree(root_pid: int) -> set[int]:
    """``root_pid`` and all its descendants (services run in their own sessions, so by parent pid)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may contain spaces and parentheses
        parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, grew = {root_pid}, True
    while grew:
        new = {p for p, pp in parent.items() if pp in tree} - tree
        tree |= new
        grew = bool(new)
    return tree


def socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        fds = list(Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return inodes
    for fd in fds:
        try:
            m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(fd))
        except OSError:
            continue
        if m:
            inodes.add(int(m.group(1)))
    return inodes


def is_loopback(addr) -> bool:
    mapped = getattr(addr, "ipv4_mapped", None)
    return (mapped or addr).is_loopback


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------


def deployment_copy(dest: Path, web_port: int, grpc_port: int) -> Path:
    """deploy/default.toml with an absolute zenoh config path and the given viewer ports."""
    text = DEFAULT_TOML.read_text()
    text, n = re.subn(r'(?m)^zenoh_config\s*=\s*"zenoh/peer\.json5"', f"zenoh_config = {json.dumps(str(PEER_JSON5))}", text)
    assert n == 1, "deploy/default.toml no longer has [bus] zenoh_config = \"zenoh/peer.json5\""
    text = re.sub(r"(?m)^(web_port|grpc_port)\s*=.*\n", "", text)
    text, n = re.subn(r"(?m)^\[viewer\]\s*$", f"[viewer]\nweb_port = {web_port}\ngrpc_port = {grpc_port}", text)
    assert n == 1, "deploy/default.toml has no [viewer] table"
    dest.write_text(text)
    parsed = tomllib.loads(text)
    assert parsed["viewer"]["web_port"] == web_port and parsed["viewer"]["grpc_port"] == grpc_port
    assert Path(parsed["bus"]["zenoh_config"]).is_file()
    return dest


def _answers(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            return True
    except OSError:
        return False


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _kill_strays(web_port: int) -> None:
    """A ``rerun --serve-web`` of this run that outlived it (the bug a test here looks for): end it,
    so that a failing run leaves nothing behind. Returns after looking, whether or not it found one."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if argv and argv[0].endswith(b"rerun") and b"--serve-web" in argv and str(web_port).encode() in argv:
            try:
                os.kill(int(d.name), signal.SIGKILL)
            except OSError:
                pass


def _get(url: str, n_bytes: int | None = None) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=30) as r:
        return r.status, r.headers.get("Content-Type", ""), r.read(n_bytes) if n_bytes else r.read()


@pytest.fixture(scope="module")
def web_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("view_web")
    web_port, grpc_port, bus_port = free_port(), free_port(), free_port()
    while len({web_port, grpc_port, bus_port}) < 3:
        grpc_port, bus_port = free_port(), free_port()
    config = deployment_copy(tmp / "deployment.toml", web_port, grpc_port)
    log_path = tmp / "launcher.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "lps", "up", "--config", str(config), "--duration",
                                 str(DURATION_S), "--view", "web", "--listen", loopback_endpoint(bus_port, tls=True),
                                 "--record", str(tmp / "rec")],   # the MCAP and service logs into tmp
                                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    facts: dict = {"web_port": web_port, "grpc_port": grpc_port, "bus_port": bus_port, "log_path": log_path}
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (_answers(web_port) and _answers(grpc_port)):
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, "web viewer did not come up\n" + log_path.read_text()
            time.sleep(0.5)
        facts["index"] = _get(f"http://127.0.0.1:{web_port}/")
        facts["index_with_url"] = _get(f"http://127.0.0.1:{web_port}/?url=" + urllib.request.quote(
            f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe=""))
        facts["js"] = _get(f"http://127.0.0.1:{web_port}/re_viewer.js", 4096)
        facts["wasm"] = _get(f"http://127.0.0.1:{web_port}/re_viewer_bg.wasm", 8)
        # wait for the whole deployment so that every service's peer is listening too
        deadline = time.monotonic() + START_TIMEOUT_S
        while "acquisition/main up" not in log_path.read_text():
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, "deployment did not come up\n" + log_path.read_text()
            time.sleep(0.5)
        tree = process_tree(proc.pid)
        owner = {inode: pid for pid in tree for inode in socket_inodes(pid)}
        facts["listening"] = [(addr, port, owner.get(inode)) for addr, port, inode in listening_sockets()]
        facts["tree"] = {pid: comm(pid) for pid in tree}
        # kill the viewer service outright: its web-viewer child must go with it, or the restarted
        # service would find the web port taken
        owners = {port: pid for _, port, pid in facts["listening"] if pid is not None}
        viewer_pid, rerun_pid = owners[grpc_port], owners[web_port]
        os.kill(viewer_pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while not _gone(rerun_pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        facts["child_gone"] = _gone(rerun_pid)
        deadline = time.monotonic() + START_TIMEOUT_S
        while "viewer/main restarted" not in log_path.read_text() or not _answers(web_port):
            assert proc.poll() is None, log_path.read_text()
            if time.monotonic() > deadline:
                break
            time.sleep(0.5)
        time.sleep(2.0)   # a restart loop would show up as further restarts
        owner = {inode: pid for pid in process_tree(proc.pid) for inode in socket_inodes(pid)}
        facts["web_owner_after_restart"] = {owner.get(i) for a, p, i in listening_sockets() if p == web_port}
        facts["old_web_owner"] = rerun_pid
        facts["index_after_restart"] = _get(f"http://127.0.0.1:{web_port}/") if _answers(web_port) else None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=90)
        except subprocess.TimeoutExpired:   # the services run in their own sessions: end them too
            for pid in process_tree(proc.pid) - {proc.pid}:
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
            proc.kill()
            proc.wait()
        facts["web_port_after"] = _answers(web_port)
        facts["grpc_port_after"] = _answers(grpc_port)
        _kill_strays(web_port)
    facts["returncode"] = proc.returncode
    facts["log"] = log_path.read_text()
    facts["viewer_log"] = "".join(p.read_text() for p in sorted((tmp / "rec" / "logs").glob("viewer-*.log")))
    return facts


def test_serves_the_rerun_web_viewer(web_run):
    for key in ("index", "index_with_url"):
        status, ctype, body = web_run[key]
        html = body.decode("utf-8", errors="replace")
        assert status == 200 and ctype.startswith("text/html"), (status, ctype)
        assert "<title>Rerun Viewer</title>" in html
        assert '<canvas id="the_canvas_id"' in html and '<script src="re_viewer.js"></script>' in html
    status, ctype, js = web_run["js"]
    assert status == 200 and b"wasm_bindgen" in js
    status, ctype, wasm = web_run["wasm"]
    assert status == 200 and wasm[:4] == b"\x00asm"   # the viewer itself, a WebAssembly module


def test_viewer_announces_its_loopback_url(web_run):
    grpc, web = web_run["grpc_port"], web_run["web_port"]
    url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    assert f"web viewer at {url}" in web_run["viewer_log"], web_run["viewer_log"][-3000:]


def test_viewer_ports_listen_on_loopback_only(web_run):
    tree = web_run["tree"]
    for port, who in ((web_run["web_port"], "rerun"), (web_run["grpc_port"], "python")):
        socks = [(a, pid) for a, p, pid in web_run["listening"] if p == port]
        assert socks, (port, web_run["listening"])
        for addr, pid in socks:
            assert addr == ipaddress.ip_address("127.0.0.1"), (port, str(addr))
            assert pid in tree, (port, pid, tree)   # ours, not a stray process on the same port
        assert any(tree[pid].startswith(who) for _, pid in socks), (port, [tree[pid] for _, pid in socks])


def test_every_listening_socket_of_the_process_tree_is_loopback(web_run):
    ours = [(addr, port, pid) for addr, port, pid in web_run["listening"] if pid is not None]
    # the router, the gRPC server and the web viewer; the services are mTLS clients of the router (the
    # secured bus): they listen nowhere
    assert {web_run["web_port"], web_run["grpc_port"], web_run["bus_port"]} == {p for _, p, _ in ours}, ours
    wide = [(str(addr), port, web_run["tree"][pid]) for addr, port, pid in ours if not is_loopback(addr)]
    assert not wide, f"listening beyond loopback: {wide}"


def test_web_viewer_dies_with_a_killed_viewer_service_which_comes_back(web_run):
    log = web_run["log"]
    assert web_run["child_gone"], "rerun --serve-web outlived its killed viewer service"
    assert log.count("viewer/main restarted") == 1, log[-3000:]   # once, not a restart loop
    assert "is not available" not in log + web_run["viewer_log"], web_run["viewer_log"][-3000:]
    owners = web_run["web_owner_after_restart"]
    assert owners and None not in owners and web_run["old_web_owner"] not in owners, owners
    status, _, body = web_run["index_after_restart"]
    assert status == 200 and b"<title>Rerun Viewer</title>" in body


def test_launcher_stops_cleanly_and_frees_the_ports(web_run):
    assert web_run["returncode"] == 0, web_run["log"][-3000:]
    assert not web_run["web_port_after"], "the rerun web-viewer process outlived lps up"
    assert not web_run["grpc_port_after"]


@pytest.mark.skipif(sys.byteorder != "little", reason="vectors written for a little-endian host")
def test_proc_address_parsing():
    # /proc/net/tcp{,6} print each 32-bit word of the address in host byte order
    assert _proc_addr("0100007F") == ipaddress.ip_address("127.0.0.1")
    assert _proc_addr("00000000") == ipaddress.ip_address("0.0.0.0")
    assert _proc_addr("00000000000000000000000001000000") == ipaddress.ip_address("::1")
    assert is_loopback(_proc_addr("0000000000000000FFFF00000100007F"))        # ::ffff:127.0.0.1
    assert not is_loopback(_proc_addr("0000000000000000FFFF00000101A8C0"))    # ::ffff:192.168.1.1
    assert not is_loopback(_proc_addr("00000000000000000000000000000000"))    # ::


def test_overview_eye_stands_outside_the_room_and_looks_at_its_middle():
    from lps.viewer.blueprint import overview_eye

    beacons = np.array([[1.33, 0.66, 3.40], [1.33, 1.33, 3.40], [0.66, 1.33, 3.40], [0.66, 0.66, 3.40]])
    eye = overview_eye(beacons)
    pos = np.array(eye.position.as_arrow_array().to_pylist()[0])
    target = np.array(eye.look_target.as_arrow_array().to_pylist()[0])
    np.testing.assert_allclose(target, [0.995, 0.995, 1.70], atol=1e-6)   # floor to ceiling, centred
    lo, hi = np.array([0.66, 0.66, 0.0]), beacons.max(axis=0)
    assert np.any(pos < lo) or np.any(pos > hi)                           # outside the beacons' box
    assert pos[2] > target[2]                                             # looking down a little
    # the whole room is in front: every corner at a positive depth along the view direction
    view = (target - pos) / np.linalg.norm(target - pos)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    assert np.all((corners - pos) @ view > 0.5)
