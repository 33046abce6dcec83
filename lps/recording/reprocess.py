"""``lps reprocess FILE.mcap -o OUT.mcap``: re-run the receiver chain offline on a recording.

The recording's cell configuration and raw frames go through the same stages the services run
(:mod:`lps.pipeline`), in frame order, and the results are written to OUT.mcap beside copies of the
inputs (cell configuration, raw frames, truth). Deterministic: headers are stamped from the frame's
acquisition time, not the wall clock, so two runs write identical messages.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.errors import RecordingError
from lps.msg import pb
from lps.pipeline import CorrelationStage, ImagePointStage, PoseStage
from lps.recording.reader import RecordReader
from lps.recording.writer import McapRecorder

COPIED = ("lps.v1.CellConfig", "lps.v1.RawFrame", "lps.v1.GroundTruth")


class _Stamper:
    """Deterministic headers: topic_seq per key, stamp = acquisition time, epoch 0."""

    def __init__(self):
        self.seq = defaultdict(int)

    def __call__(self, key: str, msg, stamp_ns: int):
        msg.header.topic_seq = self.seq[key]
        msg.header.stamp_ns = stamp_ns
        msg.header.source = "reprocess"
        msg.header.epoch = 0
        self.seq[key] += 1
        return msg


def reprocess(path: str | Path, out_path: str | Path, methods=None, intrinsics=None, model=None,
              ratio: str = "peak") -> dict:
    """Run the chain over ``path``; write ``out_path``; return counts and the fixes by (rx, method, seq).

    ``ratio`` is the correlation peaks' ratio reading (lps.correlation.peaks: ``peak`` or ``lobe``); give the
    one the live ``[correlation]`` used (the peaks do not record it) to reproduce its fixes."""
    reader = RecordReader(path)
    cell = None
    frames = []
    intr_msg = {}
    model_by_rx = {}
    recorded_methods = set()
    copies = []
    for rec in reader.records():
        if rec.type_name == "lps.v1.CellConfig" and cell is None:
            cell = CellConfig.from_proto(rec.decode())
        elif rec.type_name == "lps.v1.RawFrame":
            frames.append(rec)
        elif rec.type_name == "lps.v1.ImagePoints":
            m = rec.decode()
            intr_msg.setdefault(m.frame.receiver_id, m.intrinsics)
            model_by_rx.setdefault(m.frame.receiver_id, m.model)
        elif rec.type_name == "lps.v1.Fix":
            recorded_methods.add(rec.decode().method)
        if rec.type_name in COPIED:
            copies.append(rec)
    if cell is None:
        raise RecordingError(f"{path}: no lps.v1.CellConfig message: cannot know the codes")
    if not frames:
        raise RecordingError(f"{path}: no raw frames (lps.v1.RawFrame) to reprocess")
    from lps.qada.geometry import Intrinsics

    methods = list(methods or sorted(recorded_methods) or ["ippe", "ml"])
    corr = CorrelationStage(cell, ratio=ratio)
    stages: dict[str, tuple[ImagePointStage, PoseStage]] = {}
    stamp = _Stamper()
    fixes = {}
    decoded = []
    for rec in frames:
        msg = rec.decode()
        decoded.append((msg.frame.receiver_id, msg.frame.frame_seq, msg))
    decoded.sort(key=lambda x: (x[0], x[1]))
    with McapRecorder(path=out_path) as writer:
        for rec in copies:
            writer.write(rec.topic, rec.type_name, rec.payload, rec.log_time_ns, rec.publish_time_ns)
        for rx, seq, msg in decoded:
            if rx not in stages:
                intr = intrinsics or (Intrinsics.from_proto(intr_msg[rx]) if rx in intr_msg else Intrinsics())
                mdl = model or model_by_rx.get(rx) or "auto"
                stages[rx] = (ImagePointStage(intr, "auto" if mdl not in ("linear", "nonlinear") else mdl),
                              PoseStage(cell, methods))
            ips, poses = stages[rx]
            t = msg.frame.acq_time_ns
            peaks, _, _ = corr.process(msg)
            writer.write(keys.peaks(rx), "lps.v1.CorrelationPeaks",
                         stamp(keys.peaks(rx), peaks, t).SerializeToString(), t, t)
            ip = ips.process(peaks)
            writer.write(keys.image_points(rx), "lps.v1.ImagePoints",
                         stamp(keys.image_points(rx), ip, t).SerializeToString(), t, t)
            for mf in poses.process(ip):
                k = keys.fix(rx, mf.method)
                writer.write(k, "lps.v1.Fix", stamp(k, mf.fix, t).SerializeToString(), t, t)
                fixes[(rx, mf.method, seq)] = mf.fix
    return {"frames": len(decoded), "methods": methods, "fixes": fixes, "truncated_input": reader.truncated}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="lps reprocess", description=__doc__.splitlines()[0])
    p.add_argument("recording", help="input MCAP")
    p.add_argument("-o", "--output", required=True, help="output MCAP")
    p.add_argument("--methods", nargs="*", default=None, help="pose methods (default: those recorded)")
    p.add_argument("--ratio", choices=("peak", "lobe"), default="peak",
                   help="correlation ratio reading, as the live [correlation] ratio (default: peak, thesis 4.1)")
    args = p.parse_args(argv)
    if Path(args.output).resolve() == Path(args.recording).resolve():
        raise RecordingError("the output must not overwrite the input")
    res = reprocess(args.recording, args.output, methods=args.methods, ratio=args.ratio)
    ok = sum(1 for f in res["fixes"].values() if f.status == pb.FIX_OK)
    print(f"reprocessed {res['frames']} frames with {', '.join(res['methods'])}: {len(res['fixes'])} fixes "
          f"({ok} ok) -> {args.output}" + (" (input was truncated; read up to its last chunk)"
                                           if res["truncated_input"] else ""), file=sys.stderr)
    return 0
