"""Viewer: bus messages and recordings shown in rerun (rerun-sdk 0.41).

* :class:`~lps.viewer.logger.ViewerLogger` — messages to rerun entities (bus-agnostic core).
* :func:`~lps.viewer.blueprint.default_blueprint` — the default layout.
* :class:`~lps.viewer.mcap_source.McapSource` — our MCAP recordings, decoded with their own schemas.
* :func:`serve_web` — headless serving: gRPC server + web viewer, bound to one address (loopback by
  default).

Binding, as found in rerun 0.41: ``rr.serve_grpc()`` and ``rr.serve_web_viewer()`` take no address
and listen on 0.0.0.0. ``rr.GrpcServerSink(bind_ip=..., port=...)`` (a recording sink) does take one,
and the bundled ``rerun`` executable takes ``--bind`` for its web-viewer HTTP server. So
:func:`serve_web` hosts the data in-process with ``GrpcServerSink(bind_ip=bind)`` and runs
``rerun --serve-web --bind <bind> --web-viewer-port <P> <grpc url>`` as a child process that serves
only the web viewer's files (given a URL, it hosts no gRPC server of its own).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Self
from urllib.parse import quote

from lps.errors import LpsError

__all__ = [
    "McapSource",
    "ViewerLogger",
    "WebViewer",
    "default_blueprint",
    "free_port",
    "rerun_executable",
    "serve_web",
    "spawn_viewer",
]

_WILDCARD = {"0.0.0.0", "::", ""}


def __getattr__(name):  # lazy: importing lps.viewer must not import rerun until it is used
    if name == "ViewerLogger":
        from lps.viewer.logger import ViewerLogger
        return ViewerLogger
    if name == "default_blueprint":
        from lps.viewer.blueprint import default_blueprint
        return default_blueprint
    if name == "McapSource":
        from lps.viewer.mcap_source import McapSource
        return McapSource
    raise AttributeError(name)


def rerun_executable() -> str:
    """Path of the ``rerun`` binary shipped with rerun-sdk (``rerun_cli``), else the one on PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun" + (".exe" if sys.platform.startswith("win") else ""))
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise LpsError("the rerun executable was not found (install rerun-sdk)")
    return found


def free_port(bind: str = "127.0.0.1") -> int:
    """A TCP port free on ``bind`` right now (the OS picks it)."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def _check_port_free(bind: str, port: int, what: str) -> None:
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as the servers themselves do (Rust's std sets it): a port with only TIME_WAIT connections
        # left, e.g. after a restart, is free; one with a listener still is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
        except OSError as exc:
            raise LpsError(f"{what} port {port} on {bind or '*'} is not available ({exc.strerror or exc})") from None


def _wait_listening(host: str, port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _die_with_parent():
    """A ``preexec_fn`` for children that must not outlive this process, or None where unsupported.

    The web-viewer child holds its port: if the viewer service is killed (SIGKILL, no teardown), an
    orphaned ``rerun --serve-web`` would keep it and every restart of the service would fail on
    "port not available". Linux's ``PR_SET_PDEATHSIG`` sends the child SIGTERM when the thread that
    started it ends (here the main thread of the service / ``lps view``). ``prctl`` is looked up
    here, in the parent, so the forked child only makes the call.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import signal

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    parent = os.getpid()
    pr_set_pdeathsig, sigterm = 1, int(signal.SIGTERM)

    def preexec() -> None:
        prctl(pr_set_pdeathsig, sigterm, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the call took effect
            os._exit(1)

    return preexec


def _connect_host(bind: str) -> str:
    """The host a client uses to reach a server bound on ``bind``."""
    if bind in _WILDCARD:
        return socket.getfqdn()
    return f"[{bind}]" if ":" in bind else bind


def _probe_host(bind: str) -> str:
    if bind in _WILDCARD:
        return "127.0.0.1"
    return bind


@dataclass
class WebViewer:
    """A running headless viewer: ``grpc_url`` for native viewers, ``web_url`` for browsers."""

    grpc_url: str
    web_url: str
    bind: str
    grpc_port: int
    web_port: int
    process: subprocess.Popen | None

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the web-viewer process (the gRPC server stops with the recording or its sinks)."""
        p, self.process = self.process, None
        if p is None or p.poll() is not None:
            return
        p.terminate()
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout_s)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve_web(recording, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876, *,
              default_blueprint=None, extra_sinks=(), server_memory_limit: str = "1GiB",
              newest_first: bool = False, timeout_s: float = 15.0) -> WebViewer:
    """Serve ``recording`` to web viewers over gRPC, both servers listening on ``bind`` only.

    The recording's sinks are replaced by ``extra_sinks`` (for example ``rr.FileSink``) plus a
    ``rr.GrpcServerSink(bind_ip=bind, port=grpc_port)`` that buffers up to ``server_memory_limit``
    for late viewers. A ``rerun --serve-web --bind <bind>`` child process serves the web viewer at
    ``http://<bind>:<web_port>``. A port of 0 picks a free one. Keep the process (and ``recording``)
    alive while viewers are connected; call :meth:`WebViewer.close` at the end.

    Raises
    ------
    LpsError
        A port is taken, or the web viewer did not start.
    """
    import rerun as rr

    bind = str(bind)
    grpc_port = int(grpc_port) or free_port(_probe_host(bind))
    web_port = int(web_port) or free_port(_probe_host(bind))
    if grpc_port == web_port:
        raise LpsError(f"the gRPC and web ports must differ (both {grpc_port})")
    _check_port_free(bind, grpc_port, "gRPC")
    _check_port_free(bind, web_port, "web viewer")
    host = _connect_host(bind)
    origins = [f"http://{host}:{web_port}", f"http://127.0.0.1:{web_port}", f"http://localhost:{web_port}"]
    sink = rr.GrpcServerSink(bind_ip=bind or "0.0.0.0", port=grpc_port, server_memory_limit=server_memory_limit,
                             newest_first=newest_first, cors_allow_origin=origins)
    recording.set_sinks(*extra_sinks, sink, default_blueprint=default_blueprint)
    # GrpcServerSink only logs when it cannot listen: check that it does.
    if not _wait_listening(_probe_host(bind), grpc_port, timeout_s):
        raise LpsError(f"the rerun gRPC server did not start on {bind}:{grpc_port}")
    grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
    env = dict(os.environ, RERUN_APP_ONLY="true")  # a helper process: no analytics opt-in prompt
    # The child's log goes to a temporary file (a pipe nobody reads would fill up or break).
    with tempfile.TemporaryFile() as log:  # the child keeps its own descriptor after we close ours
        proc = subprocess.Popen(
            [rerun_executable(), "--serve-web", "--bind", bind or "0.0.0.0", "--web-viewer-port", str(web_port), grpc_url],
            stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
            preexec_fn=_die_with_parent())  # noqa: PLW1509 - only a prctl call, looked up before the fork
        if not _wait_listening(_probe_host(bind), web_port, timeout_s, proc):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.seek(0)
            lines = log.read().decode(errors="replace").strip().splitlines()
            raise LpsError(f"the rerun web viewer did not start on {bind}:{web_port}"
                           + (f": {lines[-1]}" if lines else ""))
    web_url = f"http://{host}:{web_port}/?url={quote(grpc_url, safe='')}"
    return WebViewer(grpc_url, web_url, bind, grpc_port, web_port, proc)


def spawn_viewer(recording, port: int = 9876, *, bind: str = "127.0.0.1", default_blueprint=None,
                 extra_sinks=(), timeout_s: float = 15.0) -> subprocess.Popen:
    """Start a native rerun viewer listening on ``bind:port`` only and stream ``recording`` to it.

    ``rr.spawn()`` starts the viewer without ``--bind`` (so it listens on 0.0.0.0); this runs the
    same executable with ``--bind``. The viewer outlives this process.
    """
    import rerun as rr

    port = int(port) or free_port(_probe_host(bind))
    _check_port_free(bind, port, "viewer")
    env = dict(os.environ, RERUN_APP_ONLY="true")
    proc = subprocess.Popen([rerun_executable(), "--bind", bind, "--port", str(port), "--expect-data-soon"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env, start_new_session=True)
    if not _wait_listening(_probe_host(bind), port, timeout_s, proc):
        raise LpsError(f"the rerun viewer did not start on {bind}:{port} (is there a display?)")
    recording.set_sinks(*extra_sinks, rr.GrpcSink(f"rerun+http://{_probe_host(bind)}:{port}/proxy"),
                        default_blueprint=default_blueprint)
    return proc
