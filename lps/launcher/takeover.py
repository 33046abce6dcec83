"""Replica takeover, measured: two real ``pose`` replicas, one SIGKILLed, the other takes its receivers.

``python -m lps.launcher.takeover [--receivers N] [--rate HZ] [--before S] [--after S] [--json]`` starts a
zenoh router (free loopback port), ``beacon_control`` and two pose replicas ``r0`` / ``r1`` (``lps service
pose``, their own processes; ``[deployment] replicas = { pose = 2 }``), and publishes every receiver's
image points at ``--rate`` Hz from this process (exact projections of the default cell, so every frame has
a fix to give). After ``--before`` seconds it SIGKILLs ``r1`` and keeps publishing for ``--after`` seconds.

It prints, per receiver that ``r1`` served (rendezvous hashing, :mod:`lps.bus.replicas`), the time from
the kill to its first fix by ``r0`` (the takeover: ``r0`` sees ``r1``'s liveliness token go, re-hashes,
subscribes); the frames without any fix — inside the handover window (from 0.5 s before the kill to the
last takeover + 0.2 s) and outside it — and what the replicas themselves counted as dropped (their last
``ServiceStatus``: ``late_dropped`` and ``queue_overflow``). Nothing is lost outside the window but those.

The image points skip the chain (simulator, correlation): the figures are those of the pose stage and the
bus, not of a machine busy with the whole fleet. :func:`run` returns them (``tests/test_replicas.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from lps.config import REPO_ROOT

__all__ = ["run"]


def deployment_text(receivers: list[str], methods=("aoa",)) -> str:
    """The default cell, ``receivers`` on the floor, two pose replicas."""
    default = (REPO_ROOT / "deploy" / "default.toml").read_text()
    cell = default[default.index("[cell]"):default.index("# The simulated receiver")]
    rx = "".join(f'[receivers.{r}]\nposition_m = [{0.8 + 0.05 * i:.2f}, 1.0, 0.0]\n\n' for i, r in enumerate(receivers))
    return (f'[deployment]\nname = "replicas"\nreplicas = {{ pose = 2 }}\n\n'
            f'[bus]\nzenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"\n\n{cell}\n{rx}'
            f'[pose]\nmethods = {json.dumps(list(methods))}\n')


def _alive(session, service: str, instance: str) -> bool:
    from lps.bus import keys

    return any(r.ok is not None for r in session.liveliness().get(keys.alive(service, instance), timeout=0.5))


def run(n_receivers: int = 6, rate_hz: float = 10.0, before_s: float = 4.0, after_s: float = 6.0,
        work_dir: str | Path | None = None, start_timeout_s: float = 120.0) -> dict:
    """Kill one of two pose replicas while they serve ``n_receivers`` receivers at ``rate_hz``; the figures
    (module docstring). Raises RuntimeError when the replicas do not come up."""
    from lps.beacons.cell import CellConfig
    from lps.bus import keys
    from lps.bus.replicas import owner
    from lps.bus.session import free_tcp_port, loopback_endpoint, open_peer, open_router
    from lps.bus.typed import TypedPublisher, decode_sample
    from lps.config import load_deployment
    from lps.conventions import project, rot_z
    from lps.msg import pb

    receivers = [f"rx{i}" for i in range(n_receivers)]
    work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="lps-takeover-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = work / "replicas.toml"
    cfg.write_text(deployment_text(receivers))
    dep = load_deployment(cfg)
    cell = CellConfig.from_dict(dep.table("cell"))
    beacons = cell.beacon_positions_m()
    period_s = 1.0 / rate_hz
    endpoint = loopback_endpoint(free_tcp_port())
    router = open_router(listen=[endpoint])       # a plain router: the secured bus has its own tests
    env = dict(os.environ, LPS_ZENOH_CONNECT=endpoint, LPS_BUS_SECURITY="none", PYTHONUNBUFFERED="1",
               OMP_NUM_THREADS="1")
    logs, procs = {}, {}

    def start(service, instance):
        logs[instance] = open(work / f"{service}-{instance}.log", "wb")
        procs[instance] = subprocess.Popen([sys.executable, "-m", "lps", "service", service, "--config", str(cfg),
                                            "--instance", instance], env=env, cwd=REPO_ROOT, stdout=logs[instance],
                                           stderr=subprocess.STDOUT, start_new_session=True)

    session = open_peer(connect=[endpoint])
    fixes: dict[str, dict[int, tuple[str, float]]] = defaultdict(dict)     # rx -> seq -> (replica, time)
    lock = threading.Lock()

    def on_fix(sample):
        rec = decode_sample(sample, pb.Fix)
        with lock:
            fixes[rec.msg.frame.receiver_id].setdefault(rec.msg.frame.frame_seq, (rec.msg.header.source, time.monotonic()))

    stop = threading.Event()
    sent: dict[str, dict[int, float]] = defaultdict(dict)

    def publish():
        pubs = {rx: TypedPublisher(session, keys.image_points(rx), pb.ImagePoints, "takeover/feeder") for rx in receivers}
        k = 0
        t0 = time.monotonic()
        while not stop.is_set():
            for i, rx in enumerate(receivers):
                pos = np.array([0.8 + 0.05 * i + 0.1 * np.cos(0.3 * k * period_s), 1.0, 0.0])
                uv = project(beacons, pos, rot_z(0.2 * i), 2.6)
                msg = pb.ImagePoints(cell_version=cell.version, model="linear")
                msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = rx, k, time.time_ns()
                msg.intrinsics.h_ap_mm = 2.6
                for b, (x, y) in zip(cell.beacon_ids(), uv):
                    msg.points.add(beacon_id=b, valid=True, x_mm=float(x), y_mm=float(y), cov_xx_mm2=1e-4,
                                   cov_yy_mm2=1e-4)
                pubs[rx].put(msg)
                sent[rx][k] = time.monotonic()
            k += 1
            time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))

    feeder = threading.Thread(target=publish, daemon=True)
    try:
        start("beacon_control", "cell0")
        start("pose", "r0")
        start("pose", "r1")
        deadline = time.monotonic() + start_timeout_s
        while not (_alive(session, "pose", "r0") and _alive(session, "pose", "r1")):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"the pose replicas did not come up (logs in {work})")
            time.sleep(0.2)
        session.declare_subscriber("lps/v1/rx/*/fix/aoa", on_fix)
        statuses: dict[str, list] = {"r0": [], "r1": []}   # r1's last one holds what it dropped before the kill
        for inst in statuses:
            session.declare_subscriber(keys.status("pose", inst),
                                       lambda s, _i=inst: statuses[_i].append(decode_sample(s, pb.ServiceStatus).msg))
        time.sleep(1.0)
        feeder.start()
        time.sleep(before_s)
        expected = {rx: f"pose/{owner(rx, ['r0', 'r1'])}" for rx in receivers}
        with lock:   # before the kill: which replica served each receiver (after the first second of frames)
            first_seq = int(rate_hz)
            served = {rx: sorted({src for s, (src, _t) in fixes[rx].items() if s > first_seq}) for rx in receivers}
        moved = [rx for rx in receivers if expected[rx] == "pose/r1"]
        t_kill = time.monotonic()
        os.kill(procs["r1"].pid, signal.SIGKILL)
        time.sleep(after_s)
        stop.set()
        feeder.join(5)
        time.sleep(2.0)
        dropped = {inst: (int(st[-1].late_dropped) + int(st[-1].error_counts.get("queue_overflow", 0))) if st else 0
                   for inst, st in statuses.items()}
        with lock:
            got = {rx: dict(fixes[rx]) for rx in receivers}
    finally:
        stop.set()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        for fh in logs.values():
            fh.close()
        session.close()
        router.close()
    takeover = {}
    for rx in moved:
        after = [t for src, t in got[rx].values() if src == "pose/r0" and t > t_kill]
        takeover[rx] = (min(after) - t_kill) if after else None
    last_sent = {rx: max(sent[rx].values()) if sent[rx] else 0.0 for rx in receivers}
    lost = {rx: [s for s, t in sent[rx].items() if s not in got[rx] and t < last_sent[rx] - 0.5] for rx in receivers}
    done = [v for v in takeover.values() if v is not None]
    window_end = t_kill + (max(done) if done else after_s)
    outside = {rx: [s for s in lost[rx] if not (t_kill - 0.5 <= sent[rx][s] <= window_end + 0.2)] for rx in receivers}
    n_lost = sum(map(len, lost.values()))
    n_outside = sum(map(len, outside.values()))
    return {"receivers": n_receivers, "rate_hz": rate_hz, "assignment": expected, "served_before_kill": served,
            "moved": moved, "takeover_s": takeover, "takeover_max_s": max(done) if len(done) == len(moved) else None,
            "frames_sent": sum(len(v) for v in sent.values()), "frames_without_fix": n_lost,
            "lost_in_handover_window": n_lost - n_outside, "lost_outside_window": n_outside,
            "dropped_counted_by_replicas": dropped, "work_dir": str(work)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.launcher.takeover", description=__doc__.splitlines()[0])
    p.add_argument("--receivers", type=int, default=6)
    p.add_argument("--rate", type=float, default=10.0, help="image points per second per receiver (default 10)")
    p.add_argument("--before", type=float, default=4.0, help="seconds of traffic before the kill")
    p.add_argument("--after", type=float, default=6.0, help="seconds of traffic after the kill")
    p.add_argument("--work-dir", default=None, help="config and service logs here (default: a temp dir)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.receivers < 2 or a.rate <= 0 or a.before <= 0 or a.after <= 0:
        print("lps takeover: error: --receivers >= 2, --rate/--before/--after > 0", file=sys.stderr)
        return 2
    try:
        r = run(a.receivers, a.rate, a.before, a.after, a.work_dir)
    except RuntimeError as exc:
        print(f"lps takeover: error: {exc}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"{r['receivers']} receivers at {r['rate_hz']:g} Hz, two pose replicas; r1 served {', '.join(r['moved']) or 'none'}"
          " and was SIGKILLed")
    for rx, t in r["takeover_s"].items():
        print(f"  {rx}: first fix by r0 {t:.2f} s after the kill" if t is not None else f"  {rx}: never taken over")
    print(f"  frames without a fix: {r['frames_without_fix']} of {r['frames_sent']} "
          f"({r['lost_in_handover_window']} in the handover window, {r['lost_outside_window']} outside it); "
          f"dropped as late or on queue overflow, counted by the replicas: {r['dropped_counted_by_replicas']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
