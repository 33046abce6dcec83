"""The simulator's cost per receiver frame.

:func:`simulator_costs` (``lps bench``): the default cell, receivers on circles (a new pose every frame: the
geometry is not cached), SNR 10 dB, no multipath, the AGC on. ``simulator_ms``: one receiver's frames one by
one (``SimulatedReceiver.frame``, the channel-domain fast path); ``simulator_batch_ms``: ``simulate_frames``
over a fleet of receivers per call, per receiver frame; ``simulator_reference_ms``: the reference path (four
quadrants through ``OpticalWorld.render`` and ``FrontEnd.acquire``), measured in the same run;
``simulator_multipath_ms``: ``simulator_ms`` with the first reflections on (896 wall patches of 0.25 m).
Medians over frames (batch: over calls), wall clock.

:func:`fleet_costs` (``python -m lps.acquisition.sim_bench``): CPU time (``time.process_time``) per receiver
frame of a deployment's simulated receivers (default ``deploy/fleet.toml``: 20 receivers) in one process, as
the acquisition service computes them (``simulate_frames`` over all of them per sync), and where it goes:

* ``total_ms``: ``simulate_frames`` plus the protobuf encoding of each frame and its truth (``encode_ms``,
  ``RawFrameData.to_proto`` and ``truth_to_proto``, serialised), measured as a whole;
* the pieces, each timed on its own with the same inputs: ``geometry_ms`` (trajectory poses and the
  line-of-sight amplitudes, ``beacon_signals_many``), ``noise_draws_ms`` (the per-frame generators and three
  float32 rows of standard normals per receiver), ``bandpass_ms`` (the band-pass of those rows: the compiled
  kernel, and ``bandpass_scipy_ms``, ``scipy.signal.sosfilt`` as before it), ``adc_ms`` (clean channels, noise,
  gains, ADC codes and the AGC's statistics: the compiled kernel, and ``adc_numpy_ms``, ``A @ BP(E)``,
  ``FrontEnd.digitise`` and ``max_value`` as before it). What the pieces leave of ``total_ms`` is the Python
  around them (per receiver: amplitudes, SNR, AGC update, frame and truth objects).

CPU time, not wall time, so that other processes on the machine inflate it much less (they still do: shared
caches and cores); the minimum over ``repeats`` runs is reported.

:func:`bus_costs` (``--bus [--replicas N] [--duration S]``): the acquisition service itself, alone on a loopback
bus (beacon control, the acquisition processes, one subscriber to every raw frame): frames per second against
the sync's, CPU per receiver frame of the whole processes (encoding, publication, zenoh threads included), and
whether the frames come out in time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["fleet_costs", "simulator_costs"]


def simulator_costs(n_frames: int = 50, n_receivers: int = 20, seed: int = 0) -> dict:
    from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
    from lps.beacons.cell import default_cell
    from lps.world.trajectory import CircleTrajectory

    cell = default_cell()

    def fleet(n, path, multipath=False):
        return [SimulatedReceiver(cell, f"rx{i}", CircleTrajectory((1.0, 1.0, 0.0), 0.2 + 0.01 * i, 10.0 + i),
                                  world={"multipath": multipath}, seed=seed, path=path) for i in range(n)]

    def per_frame(rx):
        rx.frame(0)
        times = []
        for k in range(1, n_frames + 1):
            t = time.perf_counter()
            rx.frame(k)
            times.append(time.perf_counter() - t)
        return float(np.median(times) * 1e3)

    fast, ref = fleet(1, "channels")[0], fleet(1, "quadrants")[0]
    many = fleet(n_receivers, "channels")
    simulate_frames([(rx, 0) for rx in many])
    times = []
    for k in range(1, max(2, n_frames // 5) + 1):
        t = time.perf_counter()
        simulate_frames([(rx, k) for rx in many])
        times.append((time.perf_counter() - t) / n_receivers)
    single, reference = per_frame(fast), per_frame(ref)
    multipath = per_frame(fleet(1, "channels", multipath=True)[0])
    return {"simulator_multipath_ms": multipath,"simulator_ms": single, "simulator_batch_ms": float(np.median(times) * 1e3),
            "simulator_batch_receivers": int(n_receivers), "simulator_reference_ms": reference,
            "simulator_speedup": reference / single}


def _fleet(config: str | Path):
    from lps.acquisition.sim_source import SimulatedReceiver
    from lps.beacons.cell import CellConfig
    from lps.config import load_deployment

    dep = load_deployment(config)
    cell = CellConfig.from_proto(CellConfig.from_dict(dep.table("cell"), source=str(dep.path)).to_proto())  # as fetched
    receivers = dep.table("receivers")
    return [SimulatedReceiver.from_config(receivers[r], cell, receiver_id=r, source=str(dep.path))
            for r in sorted(receivers)]


def fleet_costs(config: str | Path = "deploy/fleet.toml", n_frames: int = 40, repeats: int = 3) -> dict:
    """CPU ms per receiver frame of a deployment's simulated receivers, total and by piece (module docstring)."""
    from scipy import signal

    from lps.acquisition.sim_source import frame_rng, simulate_frames, truth_to_proto
    from lps.world.simulator import beacon_signals_many

    sims = _fleet(config)
    R = len(sims)
    for k in range(3):        # warm: kernels loaded, caches filled, the AGC past its first frames
        simulate_frames([(s, k) for s in sims])
    state = {"k": 3}

    def best(fn) -> float:
        """Minimum over the repeats of the CPU ms per receiver frame of ``fn(k)`` over n_frames frames."""
        out = []
        for _ in range(repeats):
            t = time.process_time()
            for _j in range(n_frames):
                fn(state["k"])
                state["k"] += 1
            out.append((time.process_time() - t) / (n_frames * R) * 1e3)
        return float(min(out))

    enc = []

    def total(k):
        frames = simulate_frames([(s, k) for s in sims])
        t = time.process_time()
        for raw, truth in frames:
            raw.to_proto().SerializeToString()
            truth_to_proto(truth).SerializeToString()
        enc.append(time.process_time() - t)

    res = {"config": str(config), "receivers": R, "frames_per_receiver": n_frames * repeats}
    res["total_ms"] = best(total)
    res["encode_ms"] = float(np.sum(enc) / (len(enc) * R) * 1e3)

    def geometry(k):
        poses = [s.trajectory.pose(s.frame_time_s(k)) for s in sims]
        beacon_signals_many([s.world for s in sims], [p.position_m for p in poses], [p.R for p in poses])

    res["geometry_ms"] = best(geometry)
    pre, n = sims[0].n_preroll, int(sims[0].cell.frame_samples)
    X = np.empty((3 * R, pre + n), np.float32)

    def draws(k):
        for i, s in enumerate(sims):
            frame_rng(s.seed, s.receiver_id, k).standard_normal(dtype=np.float32, out=X[3 * i:3 * i + 3])

    res["noise_draws_ms"] = best(draws)
    fe = sims[0].frontend
    sos32, zi32 = fe._sos.astype(np.float32), fe._zi.astype(np.float32)
    scale = np.full(3 * R, 1e-3, np.float32)

    def scipy_bp(_k):
        Y = X * scale[:, None]
        signal.sosfilt(sos32, Y, axis=-1, zi=zi32[:, None, :] * Y[None, :, 0:1])

    res["bandpass_scipy_ms"] = best(scipy_bp)
    ef, _gram = sims[0]._filtered_emission(sims[0].world, 0, pre, n)
    a = np.random.default_rng(0).normal(0.0, 2e-4, (3, ef.shape[0]))
    gains = np.array([30.0, 120.0, 120.0])

    def numpy_adc(_k):
        for i in range(R):
            v = a @ ef
            v += X[3 * i:3 * i + 3, pre:]
            codes, _sat = fe.digitise(v, gains)
            fe.max_value(codes)

    res["adc_numpy_ms"] = best(numpy_adc)
    try:
        from lps.acquisition import _sim_kernels as K
    except ImportError:       # before the compiled fast path
        return res
    K.warm_up()
    res["bandpass_ms"] = best(lambda _k: K.bandpass_rows(X, scale, sos32, zi32))
    codes = np.empty((3, n), np.int16)
    stats = [np.empty(3, np.int64) for _ in range(3)]
    gcpv = gains * fe.options.codes_per_volt

    def adc(_k):
        for i in range(R):
            K.adc_frame4(a, ef, X[3 * i:3 * i + 3], pre, gcpv, 2000.0, 4000.0, codes, *stats)

    if ef.shape[0] == 4:
        res["adc_ms"] = best(adc)
    return res


def bus_costs(config: str | Path = "deploy/fleet.toml", duration_s: float = 15.0, replicas: int = 1,
              settle_s: float = 3.0) -> dict:
    """The acquisition service alone on a bus (``--bus``): a loopback zenoh router (no security), beacon control,
    ``replicas`` acquisition processes with the deployment's receivers and a subscriber to every raw frame.
    After ``settle_s`` s, over ``duration_s`` s: receiver frames per second delivered (against the sync's),
    CPU ms per receiver frame of the acquisition processes (``/proc/<pid>/stat``, zenoh's threads included)
    and how long after its window's end each receiver's last frames arrived (a simulator in time publishes at
    the end; one behind the sync falls further behind every second)."""
    import os
    import re
    import subprocess
    import tempfile

    from lps.bus import keys
    from lps.bus.session import free_tcp_port, loopback_endpoint, open_router
    from lps.bus.typed import decode_sample
    from lps.config import REPO_ROOT, load_deployment
    from lps.msg import pb

    dep = load_deployment(config)
    rxs = sorted(dep.receivers)
    period_s = _fleet(config)[0].frame_period_s
    work = Path(tempfile.mkdtemp(prefix="lps-sim-bus-"))
    text = Path(config).read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                            f'zenoh_config = "{REPO_ROOT / "deploy" / "zenoh" / "peer.json5"}"')
    text = re.sub(r"(?m)^replicas = .*$", f"replicas = {{ acquisition = {int(replicas)} }}", text, count=1)
    cfg = work / "deployment.toml"
    cfg.write_text(text)
    endpoint = loopback_endpoint(free_tcp_port())
    router = open_router(listen=[endpoint])
    env = dict(os.environ, LPS_ZENOH_CONNECT=endpoint, LPS_BUS_SECURITY="none")
    got: dict[str, list] = {rx: [] for rx in rxs}

    def on_raw(sample):
        m = decode_sample(sample, pb.RawFrame).msg
        got[m.frame.receiver_id].append((m.frame.acq_time_ns + round(m.n_samples * 1e9 / m.sample_rate_hz),
                                         time.time_ns()))

    def start(service, instance):
        return subprocess.Popen([sys.executable, "-m", "lps", "service", service, "--config", str(cfg),
                                 "--instance", instance], env=env, cwd=REPO_ROOT,
                                stdout=open(work / f"{service}-{instance}.log", "wb"), stderr=subprocess.STDOUT)

    def alive(service, instance, proc, timeout_s=120.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if any(r.ok is not None for r in router.liveliness().get(keys.alive(service, instance), timeout=0.5)):
                return True
            time.sleep(0.2)
        raise RuntimeError(f"{service}/{instance} did not come up: see {work / f'{service}-{instance}.log'}")

    def cpu_s(pid):
        st = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")

    subs = [router.declare_subscriber(keys.raw(rx), on_raw) for rx in rxs]
    procs = []
    try:
        procs.append(start("beacon_control", str(dep.table("cell").get("id", "cell0"))))
        alive("beacon_control", str(dep.table("cell").get("id", "cell0")), procs[0])
        insts = ["main"] if replicas == 1 else [f"r{i}" for i in range(int(replicas))]
        acqs = [start("acquisition", i) for i in insts]
        procs += acqs
        for i, p in zip(insts, acqs):
            alive("acquisition", i, p)
        time.sleep(settle_s)
        n0, c0, t0 = sum(map(len, got.values())), sum(cpu_s(p.pid) for p in acqs), time.monotonic()
        time.sleep(duration_s)
        n1, c1, t1 = sum(map(len, got.values())), sum(cpu_s(p.pid) for p in acqs), time.monotonic()
        late = [(r - end) * 1e-6 for v in got.values() for end, r in v[-5:]]
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for s_ in subs:
            s_.undeclare()
        router.close()
    frames = n1 - n0
    return {"config": str(config), "receivers": len(rxs), "acquisition_processes": int(replicas),
            "measured_s": t1 - t0, "load_average": os.getloadavg()[0],
            "frames_per_s": frames / (t1 - t0), "frames_per_s_wanted": len(rxs) / period_s,
            "cpu_ms_per_frame": 1e3 * (c1 - c0) / max(frames, 1), "cpu_cores": (c1 - c0) / (t1 - t0),
            "last_frames_after_end_ms": [float(min(late)), float(max(late))], "work_dir": str(work)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.acquisition.sim_bench",
                                description="CPU ms per receiver frame of a deployment's simulated receivers")
    p.add_argument("--config", default="deploy/fleet.toml", help="deployment TOML (default deploy/fleet.toml)")
    p.add_argument("--frames", type=int, default=40, help="frames per receiver per repeat (default 40)")
    p.add_argument("--repeats", type=int, default=3, help="repeats; the minimum is reported (default 3)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--bus", action="store_true", help="the acquisition service alone on a loopback bus (bus_costs)")
    p.add_argument("--duration", type=float, default=15.0, help="--bus: measured seconds (default 15)")
    p.add_argument("--replicas", type=int, default=1, help="--bus: acquisition processes (default 1)")
    args = p.parse_args(argv)
    if args.bus:
        res = bus_costs(args.config, args.duration, args.replicas)
        if args.json:
            print(json.dumps(res, indent=1))
        else:
            lo, hi = res["last_frames_after_end_ms"]
            print(f"{res['config']}: acquisition x{res['acquisition_processes']} alone on a bus, {res['measured_s']:.0f} s, "
                  f"load {res['load_average']:.1f}: {res['frames_per_s']:.0f} receiver frames/s (the sync: "
                  f"{res['frames_per_s_wanted']:.0f}), CPU {res['cpu_ms_per_frame']:.3f} ms per receiver frame "
                  f"({res['cpu_cores']:.2f} cores), last frames {lo:.0f}..{hi:.0f} ms after their window's end")
        return 0
    res = fleet_costs(args.config, args.frames, args.repeats)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{res['config']}: {res['receivers']} receivers, CPU ms per receiver frame (min of {args.repeats} runs)")
    for key in ("total_ms", "encode_ms", "geometry_ms", "noise_draws_ms", "bandpass_ms", "bandpass_scipy_ms",
                "adc_ms", "adc_numpy_ms"):
        if key in res:
            print(f"  {key:18s} {res[key]:7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
