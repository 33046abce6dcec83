"""CPU per receiver frame of the correlation and image-point stages on fleet traffic (``lps bench``).

The traffic is ``deploy/fleet.toml``'s: its cell (four beacons, LS-1151, M = 10, frames of 11,560 samples
per channel: a 69 kB ``RawFrame``) and its receivers (the first ``n_receivers``), simulated tick after tick
from frame 0 (the AGC settling included). Each tick's raw frames are serialised as the bus carries them;
the stages then do what their services do at a wake-up that finds the tick's frames waiting:

* ``correlation_ms``: parse each ``RawFrame``, ``CorrelationStage.process_many`` over chunks of
  ``batch`` frames (``services.correlation.CorrelationService.BATCH_FRAMES``), serialise each
  ``CorrelationPeaks``;
* ``image_points_ms``: parse the tick's ``CorrelationPeaks``, one ``ImagePointStage.process_many``,
  serialise each ``ImagePoints``;

CPU time (``time.process_time``: this process, every thread) over all ticks after ``warmup`` ticks,
divided by the receiver frames. ``correlation_parts_ms`` splits the correlation stage (same frames, its
pieces timed one by one in a second pass): ``decode`` (parse + ``RawFrameData.from_proto``),
``correlate`` (the bank, codes to correlations), ``detect`` (peaks, noise, joint MAI, clipping bound),
``encode`` (``CorrelationPeaks`` built and serialised). Figures on a loaded machine are pessimistic.

    python -m lps.correlation.stage_bench [--ticks 40] [--receivers 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

__all__ = ["stage_costs"]


def _traffic(n_ticks: int, n_receivers: int):
    from lps.acquisition.sim_source import SimulatedReceiver, simulate_frames
    from lps.beacons.cell import CellConfig
    from lps.config import REPO_ROOT, load_deployment
    from lps.errors import ConfigError

    dep = load_deployment(REPO_ROOT / "deploy" / "fleet.toml")
    cell = CellConfig.from_dict(dep.table("cell"), source=str(dep.path)).validate()
    rx = dep.table("receivers")
    names = sorted(rx)[:n_receivers]
    if len(names) < n_receivers:
        raise ConfigError("receivers", f"deploy/fleet.toml has {len(names)} receivers, asked for {n_receivers}")
    sims = [SimulatedReceiver.from_config(rx[r], cell, receiver_id=r, source=str(dep.path)) for r in names]
    ticks = [[f.to_proto().SerializeToString() for f, _truth in simulate_frames([(s, k) for s in sims])]
             for k in range(n_ticks)]
    return cell, rx[names[0]].get("frontend"), ticks


def stage_costs(n_ticks: int = 40, n_receivers: int = 20, batch: int = 20, warmup: int = 3) -> dict:
    """CPU ms per receiver frame of the two stages (module docstring); the dict ``lps bench`` merges."""
    from lps.acquisition.frame import RawFrameData
    from lps.msg import pb
    from lps.pipeline import CorrelationStage, ImagePointStage, copy_frame
    from lps.qada.geometry import Intrinsics

    cell, frontend, ticks = _traffic(n_ticks + warmup, n_receivers)
    corr = CorrelationStage(cell, frontend=frontend)
    ips = ImagePointStage(Intrinsics(), "auto")
    ips.warm()

    def correlate(tick):
        msgs = []
        for b in tick:
            m = pb.RawFrame()
            m.ParseFromString(b)
            msgs.append(m)
        out = []
        for i in range(0, len(msgs), batch):
            out += [pk.SerializeToString() for pk, _res, _peaks in corr.process_many(msgs[i:i + batch])]
        return out

    def image_points(peaks):
        msgs = []
        for b in peaks:
            m = pb.CorrelationPeaks()
            m.ParseFromString(b)
            msgs.append(m)
        return [o.SerializeToString() for o in ips.process_many(msgs)]

    for tick in ticks[:warmup]:
        image_points(correlate(tick))
    t_corr = t_ip = 0.0
    n = 0
    for tick in ticks[warmup:]:
        t0 = time.process_time()
        peaks = correlate(tick)
        t1 = time.process_time()
        image_points(peaks)
        t2 = time.process_time()
        t_corr, t_ip, n = t_corr + t1 - t0, t_ip + t2 - t1, n + len(tick)
    parts = _correlation_parts(corr, ticks[warmup:], batch, RawFrameData, pb, copy_frame)
    return {"correlation_ms": t_corr / n * 1e3, "image_points_ms": t_ip / n * 1e3,
            "correlation_parts_ms": {k: v / n * 1e3 for k, v in parts.items()},
            "stage_bench_frames": n, "stage_bench_receivers": int(n_receivers), "stage_bench_batch": int(batch),
            "correlation_method": corr.bank.method, "lags_searched": int(corr.bank.lags.size)}


def _correlation_parts(stage, ticks, batch, RawFrameData, pb, copy_frame) -> dict:
    """Seconds of CPU in each piece of ``CorrelationStage.process_many`` (module docstring)."""
    from lps.correlation.clipping import clip_excess_bound
    from lps.correlation.peaks import detect_many

    ids, lags = stage.cell.beacon_ids(), stage.cell.expected_lags()
    t = {"decode": 0.0, "correlate": 0.0, "detect": 0.0, "encode": 0.0}
    for tick in ticks:
        for i in range(0, len(tick), batch):
            t0 = time.process_time()
            msgs = []
            for b in tick[i:i + batch]:
                m = pb.RawFrame()
                m.ParseFromString(b)
                msgs.append(m)
            frames = [RawFrameData.from_proto(m) for m in msgs]
            t1 = time.process_time()
            results = stage.bank.correlate_codes(
                [f.samples for f in frames], [f.adc_offset for f in frames],
                [np.float32(f.codes_per_volt) * np.asarray(f.gains, dtype=np.float32) for f in frames])
            t2 = time.process_time()
            sats = [f.saturation() for f in frames]
            clips = [clip_excess_bound(f)[0] if s.any() else None for f, s in zip(frames, sats)]
            peaks = detect_many(results, ids, lags, sats, clips, **stage.detect_kwargs)
            t3 = time.process_time()
            for msg, ps in zip(msgs, peaks):
                pk = pb.CorrelationPeaks(cell_version=stage.cell.version)
                copy_frame(pk.frame, msg.frame)
                for p in ps:
                    pk.peaks.append(p.to_proto())
                pk.SerializeToString()
            t4 = time.process_time()
            for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                t[k] += dt
    return t


def _text(r: dict) -> str:
    parts = ", ".join(f"{k} {v:.3f}" for k, v in r["correlation_parts_ms"].items())
    return (f"stage bench: deploy/fleet.toml traffic, {r['stage_bench_receivers']} receivers, "
            f"{r['stage_bench_frames']} receiver frames, correlation in chunks of {r['stage_bench_batch']} "
            f"({r['correlation_method']} path over {r['lags_searched']} lags)\n"
            f"  correlation   {r['correlation_ms']:8.3f} ms CPU per receiver frame  ({parts})\n"
            f"  image points  {r['image_points_ms']:8.3f} ms CPU per receiver frame")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lps.correlation.stage_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=40, help="sync ticks measured (default 40)")
    ap.add_argument("--receivers", type=int, default=20, help="receivers of deploy/fleet.toml (default 20)")
    ap.add_argument("--batch", type=int, default=20, help="frames per correlation pass (default 20, the service's)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    from lps.correlation.bench import _thread_limit

    with _thread_limit()[0]:
        r = stage_costs(a.ticks, a.receivers, a.batch)
    print(json.dumps(r, indent=2) if a.json else _text(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
