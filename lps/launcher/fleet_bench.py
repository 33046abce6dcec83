"""``lps bench --fleet N``: the real multi-process deployment with N receivers, measured.

It writes a deployment from ``deploy/fleet.toml`` with N receivers (the file's, then more on the same
recipe) synchronised at ``--rate`` Hz, runs ``lps up`` on it (real processes, a real zenoh router on
a free loopback port, recording to MCAP) and reports:

* per process: CPU ms per frame (CPU time between two samples of ``/proc/<pid>/stat`` taken in the
  steady state, after ``--warmup`` s, divided by the receiver frames acquired in between; for a stage
  also ``cpu_ms_per_frame_handled``, divided by the frames it handled itself, its status' ``frames_out``)
  and peak RSS (``VmHWM``); the sum over the process tree (launcher and router included);
* per stage: frames in / out / late-dropped and the latency of its frame outputs (from the services'
  ``ServiceStatus``);
* fix latency p50 / p99 per method and completeness, from the MCAP (``lps.launcher.latency``:
  ``Fix.header.stamp_ns − FrameRef.acq_time_ns``, and from the frame's end; per hop in ``hops_ms``);

then the same for the one-process-per-receiver layout (``[deployment] layout = "per-receiver"``) in the
same run, with ``--compare-receivers`` receivers (default N), and the ratios per-receiver / stage of
CPU per frame and of RSS per receiver. Timing figures depend on the machine's load; CPU per frame
much less than latency.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import tomllib

from lps.config import REPO_ROOT
from lps.errors import ConfigError

FLEET = REPO_ROOT / "deploy" / "fleet.toml"


def _receiver_table(i: int) -> str:
    """Receiver i of the fleet recipe (the one deploy/fleet.toml's header states)."""
    a = 2 * math.pi * i / 20
    cx, cy = 1.0 + 0.30 * math.cos(3 * a), 1.0 + 0.30 * math.sin(2 * a)
    r = 0.08 + 0.015 * (i % 11)
    z = 0.0 if i % 2 == 0 else 0.5 + 0.05 * (i % 10)
    cw = "true" if i % 3 == 0 else "false"
    return (f'[receivers.rx{i:02d}]\ntrajectory = {{ kind = "circle", centre_m = [{cx:.3f}, {cy:.3f}, {z:.2f}], '
            f'radius_m = {r:.2f}, period_s = {20.0 + 2.0 * i:.1f}, phase_deg = {(37 * i) % 360}.0, clockwise = {cw} }}\n'
            f'snr_db = 10.0\nseed = {101 + i}\nmultipath = false\n\n[receivers.rx{i:02d}.frontend]\n'
            'agc_ranges = [[3000, 20], [3500, 10], [4000, 0]]\n\n')


def fleet_config(n: int, rate_hz: float, layout: str, methods: list[str] | None, out: Path) -> Path:
    """A deployment file: deploy/fleet.toml's cell and settings, n receivers, the sync at rate_hz."""
    text = FLEET.read_text()
    head = text[:text.index("[receivers.")]
    head = re.sub(r"(?m)^period_s = .*$", f"period_s = {1.0 / rate_hz:.6f}", head, count=1)
    head = re.sub(r'(?m)^layout = .*$', f'layout = "{layout}"', head, count=1)
    head = head.replace('zenoh_config = "zenoh/peer.json5"',
                        f'zenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"')
    if methods:
        head = re.sub(r"(?m)^methods = .*$", "methods = " + json.dumps(methods), head, count=1)
        head = re.sub(r'(?m)^primary = .*$', f'primary = "{methods[-1]}"', head, count=1)
    try:   # a recorder without raw-frame decimation would reject the key: then every raw frame is recorded
        from lps.recording.policy import parse_raw_frames  # noqa: F401
    except ImportError:
        head = re.sub(r"(?m)^raw_frames = .*\n", "", head)
    path = out / f"fleet-{layout}-{n}.toml"
    path.write_text(head + "".join(_receiver_table(i) for i in range(n)))
    tomllib.loads(path.read_text())
    return path


def _children(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for k in map(int, kids):
            out.append(k)
            todo.append(k)
    return out


def _proc(pid: int) -> dict | None:
    """label, CPU seconds and peak RSS (MB) of one process, from /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    args = [c.decode(errors="replace") for c in cmd if c]
    if "service" in args and "--instance" in args:
        label = f"{args[args.index('service') + 1]}/{args[args.index('--instance') + 1]}"
    elif "up" in args:
        label = "launcher+router"
    else:
        label = " ".join(args[:3])
    hwm = re.search(r"VmHWM:\s+(\d+)", status)
    rss = re.search(r"VmRSS:\s+(\d+)", status)
    tick = os.sysconf("SC_CLK_TCK")
    return {"label": label, "cpu_s": (int(stat[11]) + int(stat[12])) / tick,
            "peak_rss_mb": int(hwm.group(1)) / 1024 if hwm else None, "rss_mb": int(rss.group(1)) / 1024 if rss else None}


def _sample(root_pid: int) -> dict[int, dict]:
    out = {}
    for pid in [root_pid, *_children(root_pid)]:
        p = _proc(pid)
        if p is not None:
            out[pid] = p
    return out


def run_layout(n: int, rate_hz: float, layout: str, duration_s: float, warmup_s: float, methods, work: Path,
               start_timeout_s: float) -> dict:
    """One `lps up` of the fleet in one layout, measured (see the module docstring)."""
    from lps.bus import keys
    from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer
    from lps.bus.typed import decode_sample
    from lps.launcher.latency import analyse
    from lps.msg import pb

    cfg = fleet_config(n, rate_hz, layout, methods, work)
    rec = work / f"rec-{layout}-{n}"
    rec.mkdir(parents=True, exist_ok=True)
    endpoint = loopback_endpoint(free_tcp_port())
    summary_path = work / f"summary-{layout}-{n}.json"
    log_path = work / f"up-{layout}-{n}.log"
    run_s = warmup_s + duration_s + 2.0
    # A plain loopback bus, so that this process can watch the statuses without credentials; what mTLS and
    # access control cost is measured by lps.security.bench.
    env = dict(os.environ, LPS_BUS_SECURITY="none")
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "lps", "up", "--config", str(cfg), "--duration", str(run_s),
                                 "--record", str(rec), "--listen", endpoint, "--summary-json", str(summary_path),
                                 "--start-timeout", str(start_timeout_s)], stdout=log, stderr=subprocess.STDOUT,
                                env=env)
    statuses: dict[tuple[str, str], pb.ServiceStatus] = {}
    lock = threading.Lock()

    def on_status(sample):
        try:
            m = decode_sample(sample, pb.ServiceStatus).msg
        except Exception:
            return
        with lock:
            statuses[(m.service, m.instance)] = m

    def acquired() -> int:
        with lock:
            return int(sum(st.gauges.get("frames_out", 0) for (svc, _i), st in statuses.items() if svc == "acquisition"))

    def handled() -> dict[str, float]:
        """Frames each service process has handled so far (its status' ``frames_out``), by label."""
        with lock:
            return {f"{svc}/{inst}": st.gauges.get("frames_out", 0.0) for (svc, inst), st in statuses.items()}

    session = None
    try:
        deadline = time.monotonic() + 60
        while session is None:
            try:
                session = open_peer(connect=[endpoint])
            except Exception:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.5)
        session.declare_subscriber(keys.status("*", "*"), on_status)
        deadline = time.monotonic() + start_timeout_s * 4 + 60
        while acquired() == 0:
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = log_path.read_text(errors="replace").strip().splitlines()[-1:] if log_path.exists() else []
                raise RuntimeError(f"lps up ({layout}) did not start producing frames ({' '.join(tail)}); see {log_path}")
            time.sleep(0.2)
        time.sleep(warmup_s)
        a, fa, ta, oa = _sample(proc.pid), acquired(), time.monotonic(), handled()
        time.sleep(duration_s)
        b, fb, tb, ob = _sample(proc.pid), acquired(), time.monotonic(), handled()
        proc.wait(timeout=run_s + 300)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
        if session is not None:
            session.close()
    frames = max(1, fb - fa)
    per_proc = {}
    for pid, pb_ in b.items():
        pa = a.get(pid)
        cpu = pb_["cpu_s"] - (pa["cpu_s"] if pa else 0.0)
        per_proc[f"{pb_['label']}"] = {"pid": pid, "cpu_ms_per_frame": 1e3 * cpu / frames, "cpu_share": cpu / (tb - ta),
                                       "peak_rss_mb": pb_["peak_rss_mb"]}
        done = ob.get(pb_["label"], 0.0) - oa.get(pb_["label"], 0.0)
        if done > 0:   # per frame the process handled (a stage that drops frames is not cheaper for it)
            per_proc[pb_["label"]]["frames_handled"] = int(done)
            per_proc[pb_["label"]]["cpu_ms_per_frame_handled"] = 1e3 * cpu / done
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    mcaps = sorted(rec.glob("*.mcap"))
    lat = analyse(mcaps[-1], warmup_s=warmup_s + 2.0) if mcaps else {}
    if mcaps and not any(r["frames"] for r in lat.get("methods", {}).values()):
        # a source far behind the clock acquired less than the warm-up's worth of frame time: take every frame
        lat = analyse(mcaps[-1], warmup_s=0.0)
    total_cpu = sum(p["cpu_ms_per_frame"] for p in per_proc.values())
    total_rss = sum(p["peak_rss_mb"] or 0.0 for p in per_proc.values())
    return {
        "layout": layout, "receivers": n, "rate_hz": rate_hz, "processes": len(per_proc),
        "measured_s": tb - ta, "frames_acquired": fb - fa,
        "frames_per_s": (fb - fa) / (tb - ta), "frames_per_s_wanted": n * rate_hz,
        "cpu_ms_per_frame_total": total_cpu, "cpu_cores_used": total_cpu * (fb - fa) / (tb - ta) / 1e3,
        "peak_rss_mb_total": total_rss, "peak_rss_mb_per_receiver": total_rss / n,
        "per_process": per_proc, "stages": summary.get("stages", {}), "latency_live_ms": summary.get("latency_ms", {}),
        "warnings": summary.get("warnings", []),
        "fixes": {m: {k: v for k, v in r.items() if k in ("frames", "with_fix", "missing", "missing_in_last_0.5_s",
                                                         "p50_ms", "p99_ms", "max_ms", "from_frame_end")}
                  for m, r in lat.get("methods", {}).items()},
        "hops_ms": lat.get("hops", {}), "stage_shares": lat.get("stage_shares", {}),
        "frame_duration_ms": lat.get("frame_duration_ms", {}),
        "config": str(cfg), "log": str(log_path), "recording": str(mcaps[-1]) if mcaps else None,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lps bench --fleet", description=__doc__.splitlines()[0])
    p.add_argument("--fleet", type=int, required=True, metavar="N", help="receivers")
    p.add_argument("--rate", type=float, default=1 / 0.048, metavar="HZ", help="sync rate (default 20.83 Hz: 48 ms)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="measured seconds per layout (default 20)")
    p.add_argument("--warmup", type=float, default=5.0, metavar="S", help="seconds before measuring (default 5)")
    p.add_argument("--methods", default=None, help="pose methods, comma separated (default: deploy/fleet.toml's)")
    p.add_argument("--compare-receivers", type=int, default=None, metavar="M",
                   help="receivers of the one-process-per-receiver run (default N; 0: skip it)")
    p.add_argument("--start-timeout", type=float, default=300.0, help="seconds a service may take to come up")
    p.add_argument("--work-dir", default=None, help="keep configs, logs and recordings here (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    return p


def main(argv: list[str]) -> int:
    a = build_parser().parse_args(argv)
    if a.fleet < 1:
        raise ConfigError("--fleet", f"needs at least one receiver, got {a.fleet}")
    if a.rate <= 0 or a.duration <= 0:
        raise ConfigError("--rate/--duration", "must be positive")
    methods = [m.strip() for m in a.methods.split(",") if m.strip()] if a.methods else None
    work = Path(a.work_dir) if a.work_dir else Path(tempfile.mkdtemp(prefix="lps-fleet-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    out = {"fleet": a.fleet, "rate_hz": a.rate, "duration_s": a.duration, "work_dir": str(work),
           "load_average_at_start": os.getloadavg(), "cpu_count": os.cpu_count()}
    out["stage"] = run_layout(a.fleet, a.rate, "stage", a.duration, a.warmup, methods, work, a.start_timeout)
    m = a.fleet if a.compare_receivers is None else a.compare_receivers
    if m > 0:
        try:
            out["per_receiver"] = run_layout(m, a.rate, "per-receiver", a.duration, a.warmup, methods, work,
                                             a.start_timeout)
        except (RuntimeError, subprocess.TimeoutExpired, OSError) as exc:   # e.g. 4N+3 processes did not come up
            out["per_receiver_error"] = f"{m} receivers, one process per receiver: {exc}"
    if "per_receiver" in out:
        s, r = out["stage"], out["per_receiver"]
        out["ratio_per_receiver_over_stage"] = {
            "cpu_ms_per_frame": r["cpu_ms_per_frame_total"] / s["cpu_ms_per_frame_total"],
            "peak_rss_mb_per_receiver": r["peak_rss_mb_per_receiver"] / s["peak_rss_mb_per_receiver"],
            "processes": r["processes"] / s["processes"],
        }
    out["load_average_at_end"] = os.getloadavg()
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        for key in ("stage", "per_receiver"):
            if key not in out:
                continue
            r = out[key]
            print(f"{r['layout']}: {r['receivers']} receivers, {r['processes']} processes, "
                  f"{r['frames_per_s']:.1f} of {r['frames_per_s_wanted']:.1f} frames/s, "
                  f"CPU {r['cpu_ms_per_frame_total']:.1f} ms/frame, RSS {r['peak_rss_mb_total']:.0f} MB")
            for svc, d in r["stages"].items():
                lat = (f", output latency p50 {d['latency_p50_ms']:.1f} ms p99 {d['latency_p99_ms']:.1f} ms"
                       if "latency_p99_ms" in d else "")
                print(f"  stage {svc} x{d['instances']}: frames in {d['frames_in']} out {d['frames_out']} "
                      f"dropped {d['late_dropped'] + d['queue_overflow']}{lat}")
            for mth, f in r["fixes"].items():
                end = f.get("from_frame_end") or {}
                print(f"  {mth}: {f['with_fix']}/{f['frames']} frames with a fix, latency p50 {f['p50_ms']} ms p99 {f['p99_ms']} ms"
                      + (f" (from the frame's end p50 {end['p50_ms']:.1f} p99 {end['p99_ms']:.1f})" if end.get("n") else ""))
        if "ratio_per_receiver_over_stage" in out:
            print("ratio per-receiver / stage:", json.dumps(out["ratio_per_receiver_over_stage"]))
    return 0
