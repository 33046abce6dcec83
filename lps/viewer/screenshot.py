"""Screenshot of a web page (the rerun web viewer) in headless Chromium.

``python -m lps.viewer.screenshot --url URL -o OUT.png`` starts ``chromium --headless=new`` with
software WebGL (ANGLE on SwiftShader), loads ``URL`` and drives it over the DevTools protocol on
a pipe (``--remote-debugging-pipe``: NUL-separated JSON on file descriptors 3 and 4, so no
network port and no websocket library are needed). A plain ``chromium --screenshot`` returns
while the viewer's WebAssembly is still loading; this waits until the page says it is ready
(``--ready-js``, by default: the rerun viewer's canvas is shown), then ``--settle-s`` more seconds
for the data to stream in and render, and captures the page.

Only for producing documentation (docs/viewer-screenshot.png); nothing in the project needs it.

Example::

    lps up --view web &
    python -m lps.viewer.screenshot -o docs/viewer-screenshot.png \\
        --url 'http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy'
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lps.errors import LpsError

#: The rerun web viewer (index.html of rerun 0.41) un-hides its canvas once the app runs.
RERUN_READY_JS = ("(() => { const c = document.getElementById('the_canvas_id');"
                  " return !!c && c.classList.contains('visible'); })()")

CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist", "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio",
)


def find_chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    raise LpsError("no chromium found (Debian: apt-get install chromium)")


class DevToolsPipe:
    """The DevTools protocol over ``--remote-debugging-pipe`` (commands on fd 3, replies on fd 4)."""

    def __init__(self, cmd: list[str], verbose: bool = False):
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def child_fds() -> None:  # in the child between fork and exec (before close_fds)
            # via descriptors above 4 first, in case a pipe end is itself 3 or 4
            r, w = fcntl.fcntl(to_chrome_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_chrome_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        self.proc = subprocess.Popen(cmd + ["--remote-debugging-pipe"], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=None if verbose else subprocess.DEVNULL,
                                     preexec_fn=child_fds, pass_fds=(3, 4))  # noqa: PLW1509 - dup2 only
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._next_id = 0
        self.verbose = verbose
        self.console: list[str] = []
        self._urls: dict[str, str] = {}

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            ready, _, _ = select.select([self._r], [], [], left)
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise LpsError(f"chromium closed the DevTools pipe (exit code {self.proc.poll()})")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def _on_event(self, msg: dict) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            self.console.append(f"console.{p.get('type')}: {text}")
        elif method == "Network.requestWillBeSent":
            self._urls[p.get("requestId")] = p.get("request", {}).get("url", "?")
            return
        elif method == "Network.loadingFailed":
            url = self._urls.get(p.get("requestId"), "?")
            self.console.append(f"network: {url[:200]} failed: {p.get('errorText')} {p.get('blockedReason') or ''}")
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.console.append(f"exception: {d.get('exception', {}).get('description') or d.get('text')}")
        else:
            return
        if self.verbose:
            print(self.console[-1], file=sys.stderr)

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        self._next_id += 1
        msg = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                reply = self._read_message(deadline)
            except TimeoutError:
                raise LpsError(f"chromium did not answer {method} within {timeout_s:.0f} s") from None
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise LpsError(f"DevTools {method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            self._on_event(reply)

    def pump(self, seconds: float) -> None:
        """Handle events for ``seconds`` (console messages)."""
        deadline = time.monotonic() + seconds
        try:
            while True:
                self._on_event(self._read_message(deadline))
        except TimeoutError:
            pass

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=5.0)
        except LpsError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


def screenshot(url: str, out: Path, *, width: int = 1600, height: int = 1000, ready_js: str = RERUN_READY_JS,
               ready_timeout_s: float = 180.0, settle_s: float = 20.0, chromium: str | None = None,
               verbose: bool = False) -> list[str]:
    """Load ``url``, wait for ``ready_js`` to be true and ``settle_s`` more, write a PNG of the page.

    Returns the page's console messages. Raises :class:`~lps.errors.LpsError` when the page
    does not become ready within ``ready_timeout_s``.
    """
    with tempfile.TemporaryDirectory(prefix="lps-chromium-") as profile:
        cmd = [chromium or find_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
               f"--window-size={width},{height}", "about:blank"]
        cdp = DevToolsPipe(cmd, verbose=verbose)
        try:
            pages = [t for t in cdp.call("Target.getTargets", timeout_s=60.0)["targetInfos"] if t["type"] == "page"]
            target = pages[0]["targetId"] if pages else cdp.call("Target.createTarget", {"url": "about:blank"})["targetId"]
            session = cdp.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            cdp.call("Runtime.enable", session=session)
            cdp.call("Page.enable", session=session)
            cdp.call("Network.enable", session=session)
            cdp.call("Emulation.setDeviceMetricsOverride",
                     {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=session)
            cdp.call("Page.navigate", {"url": url}, session=session, timeout_s=60.0)
            deadline = time.monotonic() + ready_timeout_s
            while True:
                r = cdp.call("Runtime.evaluate", {"expression": ready_js, "returnByValue": True}, session=session)
                if r.get("result", {}).get("value") is True:
                    break
                if time.monotonic() > deadline:
                    raise LpsError(f"the page was not ready after {ready_timeout_s:.0f} s: {url}"
                                   + "".join(f"\n  {m}" for m in cdp.console[-10:]))
                cdp.pump(1.0)
            cdp.pump(settle_s)
            png = cdp.call("Page.captureScreenshot", {"format": "png"}, session=session, timeout_s=300.0)["data"]
        finally:
            cdp.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(base64.b64decode(png))
    return cdp.console


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.viewer.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("--url", required=True, help="page to capture (the web viewer URL that lps up --view web prints)")
    p.add_argument("-o", "--output", type=Path, required=True, help="PNG file to write")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--settle-s", type=float, default=20.0, help="seconds between ready and the capture")
    p.add_argument("--ready-timeout-s", type=float, default=180.0, help="longest wait for the page to be ready")
    p.add_argument("--ready-js", default=RERUN_READY_JS, help="JavaScript expression true once the page is ready")
    p.add_argument("--chromium", default=None, help="browser executable (default: chromium on PATH)")
    p.add_argument("-v", "--verbose", action="store_true", help="show chromium's log and the page's console")
    args = p.parse_args(argv)
    try:
        console = screenshot(args.url, args.output, width=args.width, height=args.height, ready_js=args.ready_js,
                             ready_timeout_s=args.ready_timeout_s, settle_s=args.settle_s, chromium=args.chromium,
                             verbose=args.verbose)
    except LpsError as exc:
        print(f"screenshot: {exc}", file=sys.stderr)
        return 1
    errors = [m for m in console if m.startswith(("exception", "console.error", "network"))]
    print(f"wrote {args.output} ({args.output.stat().st_size} bytes); {len(errors)} console errors")
    for m in errors[:10]:
        print(f"  {m}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
