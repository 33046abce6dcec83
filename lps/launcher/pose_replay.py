"""Replay a recording's image points through :class:`lps.pipeline.PoseStage` in this process (issue 15):
CPU per frame, and when each method's fix is final within the frame (``on_fix``), with and without the
trackers sharing the frame's ml / ml-level fix (``PoseStage.share_frame_fix``).

``python -m lps.launcher.pose_replay FILE.mcap [--methods aoa,ml-level,...] [--no-share] [--json]``

CPU is ``time.process_time`` of the process (one thread): on a machine shared with other work the figures
are pessimistic, but not the wall clock's. Each receiver's frames go in order through its own stage, one
frame at a time (``PoseStage.process``), after a warm-up of the stage (``PoseStage.warm_up``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np

DEFAULT_METHODS = ["aoa", "ml-level", "ml", "ippe", "track", "track-level"]


def replay(path, methods=None, share: bool = True) -> dict:
    """Figures of one replay: {"frames", "cpu_ms": {p50, p99, mean}, "ready_ms": {method: {p50, p99}}} where
    ``ready_ms`` is the CPU from the frame's start until that method's fix is final."""
    from lps.beacons.cell import CellConfig
    from lps.pipeline import PoseStage
    from lps.recording.reader import RecordReader

    methods = list(methods or DEFAULT_METHODS)
    cell, frames = None, []
    for rec, msg in RecordReader(path).messages():
        if rec.type_name == "lps.v1.CellConfig" and cell is None:
            cell = CellConfig.from_proto(msg)
        elif rec.type_name == "lps.v1.ImagePoints":
            frames.append(msg)
    if cell is None or not frames:
        raise SystemExit(f"{path}: no CellConfig or no ImagePoints recorded")
    old = PoseStage.share_frame_fix
    PoseStage.share_frame_fix = share
    try:
        PoseStage(cell, methods).warm_up()
        stages: dict = {}
        cpu, ready = [], defaultdict(list)
        for msg in frames:
            st = stages.setdefault(msg.frame.receiver_id, PoseStage(cell, methods))
            t0 = time.process_time()
            st.process(msg, on_fix=lambda mf, t0=t0: ready[mf.method].append((time.process_time() - t0) * 1e3))
            cpu.append((time.process_time() - t0) * 1e3)
    finally:
        PoseStage.share_frame_fix = old

    def pct(a):
        a = np.asarray(a, float)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}

    return {"frames": len(frames), "methods": methods, "share": share, "cpu_ms": pct(cpu),
            "ready_ms": {m: pct(ready[m]) for m in methods if ready[m]}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lps.launcher.pose_replay", description=__doc__.split("\n\n")[0])
    p.add_argument("mcap")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--no-share", action="store_true", help="the trackers solve their own frame fix")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = replay(a.mcap, a.methods.split(","), share=not a.no_share)
    if a.json:
        json.dump(r, sys.stdout, indent=1)
        print()
        return 0
    c = r["cpu_ms"]
    print(f"{a.mcap}: {r['frames']} frames, share {r['share']}: CPU per frame p50 {c['p50']:.2f} ms  "
          f"p99 {c['p99']:.2f} ms  mean {c['mean']:.2f} ms")
    for m, q in r["ready_ms"].items():
        print(f"  {m:<12} fix final after p50 {q['p50']:6.2f} ms  p99 {q['p99']:6.2f} ms of the frame's CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
