"""Fix latency and completeness from a recording: did every frame get a fix, and how late?

The latency of a fix is ``Fix.header.stamp_ns − Fix.frame.acq_time_ns``: from the acquisition time
of the frame (the sync pulse that started it) to the fix's publication by the pose stage. A frame
"gets a fix from a method" when the recording holds a ``Fix`` of that method for that
``(receiver, frame_seq)``, whatever its status (``no_fix`` with its reason is an answer too); frames
are the ``RawFrame`` records (when raw frames are decimated in the recording, the ``GroundTruth``
records, one per frame in simulation, are counted instead).

A frame's samples are taken from ``acq_time_ns`` to its end, ``acq_time_ns + n_samples / f_s`` (46 ms
for LS-1151 at 25 kHz chips); neither a board nor the simulator (which holds each frame until then,
services/acquisition.py) can publish it sooner, so the latency from ``acq_time`` is at least the frame's
duration. The figures are given both ways: from ``acq_time`` (the issue's definition, the sync) and
from the frame's end (what processing adds). ``hops`` gives, per topic kind (``raw``, ``peaks``,
``image_points``, ``fix/<method>``), ``header.stamp_ns − acq_time_ns`` of its messages: where along
the chain the time goes; ``stage_shares`` the same per frame, as increments between its consecutive
publications (each stage's bus transport, queue wait and work), and their means over the slowest 1 % of
frames: what makes the p99.

``python -m lps.launcher.latency FILE.mcap [--json]`` prints the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from lps.recording.reader import RecordReader


def percentiles_ms(latencies_ns) -> dict:
    """p50 / p99 / max of latencies in ns, as ms (None when there are none)."""
    a = np.asarray(list(latencies_ns), dtype=float) * 1e-6
    if a.size == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def analyse(path: str | Path, warmup_s: float = 0.0) -> dict:
    """Per-method fix latency and per-receiver completeness of one MCAP recording.

    ``warmup_s``: frames acquired in the first seconds after the first frame are left out of both
    (start-up, e.g. a pose method's first call, is not the steady state being judged).
    """
    frames_raw: dict[str, set[int]] = defaultdict(set)
    frames_truth: dict[str, set[int]] = defaultdict(set)
    acq: dict[tuple[str, int], int] = {}
    fixes: dict[str, dict[str, set[int]]] = defaultdict(lambda: defaultdict(set))
    lat: dict[str, list[tuple[int, int]]] = defaultdict(list)
    hops: dict[str, list[tuple[int, int]]] = defaultdict(list)
    stamps: dict[tuple[str, int], dict[str, int]] = defaultdict(dict)   # (rx, seq) -> hop -> header.stamp_ns
    duration_ns: dict[str, int] = {}        # per receiver: a frame's acquisition window
    for rec, msg in RecordReader(path).messages():
        parts = rec.topic.split("/")
        if len(parts) < 4 or parts[2] != "rx":
            continue
        rx, kind = parts[3], parts[4] if len(parts) > 4 else ""
        if rec.type_name in _HOP_TYPES and msg.frame.acq_time_ns:
            hop = "fix/" + parts[5] if kind == "fix" and len(parts) > 5 else kind
            hops[hop].append((msg.frame.acq_time_ns, msg.header.stamp_ns - msg.frame.acq_time_ns))
            stamps[(rx, msg.frame.frame_seq)][hop] = msg.header.stamp_ns
        if kind == "raw" and rec.type_name == "lps.v1.RawFrame":
            if msg.sample_rate_hz > 0:
                duration_ns.setdefault(rx, round(msg.n_samples * 1e9 / msg.sample_rate_hz))
            frames_raw[rx].add(msg.frame.frame_seq)
            acq[(rx, msg.frame.frame_seq)] = msg.frame.acq_time_ns
        elif kind == "truth" and rec.type_name == "lps.v1.GroundTruth":
            frames_truth[rx].add(msg.frame.frame_seq)
            acq.setdefault((rx, msg.frame.frame_seq), msg.frame.acq_time_ns)
        elif kind == "fix" and rec.type_name == "lps.v1.Fix" and len(parts) > 5 and parts[5] != "us":
            fixes[parts[5]][rx].add(msg.frame.frame_seq)
            lat[parts[5]].append((msg.frame.acq_time_ns, msg.header.stamp_ns - msg.frame.acq_time_ns, rx))
    t_first = min(acq.values()) if acq else 0
    t_cut = t_first + int(warmup_s * 1e9)
    receivers = sorted(set(frames_raw) | set(frames_truth))
    out = {"path": str(path), "warmup_s": warmup_s, "receivers": len(receivers), "methods": {}, "per_receiver": {}}
    t_last = max(acq.values()) if acq else 0
    for rx in receivers:
        seqs = frames_truth[rx] if len(frames_truth[rx]) > len(frames_raw[rx]) else frames_raw[rx]
        seqs = {s for s in seqs if acq.get((rx, s), 0) >= t_cut}
        span_s = (max(acq[(rx, s)] for s in seqs) - min(acq[(rx, s)] for s in seqs)) * 1e-9 if len(seqs) > 1 else 0.0
        out["per_receiver"][rx] = {"frames": len(seqs), "rate_hz": (len(seqs) - 1) / span_s if span_s > 0 else None,
                                   "missing": {m: len(seqs - fixes[m][rx]) for m in sorted(fixes)}}
    for m in sorted(fixes):
        total = sum(r["frames"] for r in out["per_receiver"].values())
        missing = sum(r["missing"][m] for r in out["per_receiver"].values())
        # the last frames may still be in flight when the recording stops: not a miss
        tail = sum(1 for rx in receivers for s in (frames_truth[rx] | frames_raw[rx]) - fixes[m][rx]
                   if acq.get((rx, s), 0) > t_last - int(0.5e9))
        out["methods"][m] = {"frames": total, "with_fix": total - missing, "missing": missing,
                             "missing_in_last_0.5_s": tail,
                             **percentiles_ms(d for t, d, _rx in lat[m] if t >= t_cut),
                             "from_frame_end": percentiles_ms(d - duration_ns.get(r, 0) for t, d, r in lat[m]
                                                              if t >= t_cut)}
    all_lat = [d for m in lat for t, d, _rx in lat[m] if t >= t_cut]
    out["all_methods"] = percentiles_ms(all_lat)
    out["frame_duration_ms"] = {rx: d * 1e-6 for rx, d in sorted(duration_ns.items())}
    out["hops"] = {h: percentiles_ms(d for t, d in v if t >= t_cut) for h, v in sorted(hops.items(), key=_hop_order)}
    out["stage_shares"] = stage_shares(stamps, acq, duration_ns, t_cut, sorted(fixes))
    return out


def stage_shares(stamps: dict, acq: dict, duration_ns: dict, t_cut: int, methods: list[str]) -> dict:
    """Where each frame's fix latency goes, per stage: for every frame with a fix of ``method``, the
    increments between consecutive publications of that frame — ``frame`` (acq_time to the frame's end: the
    samples), ``acquisition`` (the frame's end to its RawFrame: generation or read-out, and the handoff),
    ``correlation`` (RawFrame to CorrelationPeaks), ``image_points``, ``pose`` (ImagePoints to this method's
    Fix); each increment is the next stage's bus transport, queue wait and work. A stage whose message is
    missing (raw frames decimated in the recording) is merged into the next increment.

    Per method: p50 / p99 of each increment over the frames, and ``p99_frames``: the mean increments over
    the frames whose total latency is at or above its 99th percentile (what makes the p99)."""
    order = ["raw", "peaks", "image_points"]
    out = {}
    for m in methods:
        rows = []
        for (rx, seq), st in stamps.items():
            t0 = acq.get((rx, seq))
            fix_t = st.get("fix/" + m)
            if t0 is None or fix_t is None or t0 < t_cut:
                continue
            end = t0 + duration_ns.get(rx, 0)
            row = {"frame": end - t0}
            prev, label = end, "acquisition"
            for hop in order:
                if hop in st:
                    row[label] = st[hop] - prev
                    prev, label = st[hop], _NEXT_STAGE[hop]
                else:                       # not recorded: merged with the next stage ("acquisition+correlation")
                    label = f"{label}+{_NEXT_STAGE[hop]}"
            row[label] = fix_t - prev
            row["total"] = fix_t - t0
            rows.append(row)
        if not rows:
            continue
        stages = list(dict.fromkeys(k for r in rows for k in r if k != "total"))
        tot = np.array([r["total"] for r in rows], dtype=float)
        cut = np.percentile(tot, 99)
        top = [r for r in rows if r["total"] >= cut]
        out[m] = {"n": len(rows), "stages": {s: percentiles_ms(r[s] for r in rows if s in r) for s in stages},
                  "p99_frames": {s: float(np.mean([r.get(s, 0) for r in top])) * 1e-6 for s in [*stages, "total"]}}
    return out


_NEXT_STAGE = {"raw": "correlation", "peaks": "image_points", "image_points": "pose"}


_HOP_TYPES = {"lps.v1.RawFrame", "lps.v1.CorrelationPeaks", "lps.v1.ImagePoints", "lps.v1.Fix"}
_HOP_RANK = {"raw": 0, "peaks": 1, "image_points": 2}


def _hop_order(item) -> tuple:
    return (_HOP_RANK.get(item[0], 3), item[0])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.launcher.latency", description=__doc__.splitlines()[0])
    p.add_argument("mcap", nargs="+")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds of frames left out at the start (default 2)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    for path in a.mcap:
        r = analyse(path, a.warmup)
        if a.json:
            print(json.dumps(r, indent=2))
            continue
        print(f"{path}: {r['receivers']} receivers")
        for m, f in r["methods"].items():
            p50 = f"{f['p50_ms']:.1f}" if f["p50_ms"] is not None else "n/a"
            p99 = f"{f['p99_ms']:.1f}" if f["p99_ms"] is not None else "n/a"
            print(f"  {m:<12} frames {f['frames']:>6}  with fix {f['with_fix']:>6}  missing {f['missing']:>5} "
                  f"(of which in the last 0.5 s {f['missing_in_last_0.5_s']})  latency p50 {p50} ms  p99 {p99} ms"
                  + _fmt_end(f["from_frame_end"]))
        if r["frame_duration_ms"]:
            d = sorted(set(r["frame_duration_ms"].values()))
            print(f"  frame duration {', '.join(f'{x:.1f}' for x in d)} ms (the least latency from acq_time)")
        for h, f in r["hops"].items():
            if f["n"]:
                print(f"  hop {h:<18} published after acq_time: p50 {f['p50_ms']:7.1f} ms  p99 {f['p99_ms']:7.1f} ms"
                      f"  (n={f['n']})")
        for m, sh in r.get("stage_shares", {}).items():
            parts = [f"{s} {f['p50_ms']:.1f}/{f['p99_ms']:.1f}" for s, f in sh["stages"].items() if f["n"]]
            top = sh["p99_frames"]
            print(f"  {m:<12} per stage p50/p99 ms: " + ", ".join(parts))
            print(f"  {'':<12} its slowest 1 % of frames (mean total {top['total']:.1f} ms): "
                  + ", ".join(f"{s} {top[s]:.1f}" for s in sh["stages"]))
    return 0


def _fmt_end(f: dict) -> str:
    if not f["n"]:
        return ""
    return f"  (from the frame's end: p50 {f['p50_ms']:.1f}  p99 {f['p99_ms']:.1f})"


if __name__ == "__main__":
    sys.exit(main())
