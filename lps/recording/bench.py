"""The recorder's cost per message (``lps bench``): :class:`lps.recording.policy.RecorderCore` — size cap,
raw-frame rate, protobuf parse check, loss accounting, MCAP write (zstd, 256 kB chunks, 0.5 s flush) — into
a temporary file, per message kind: a ``Fix`` (a few hundred bytes) and a default-cell ``RawFrame``
(3 × 11560 int16 samples, ~70 kB), recorded whole and at ``raw_frames = "every:10"``. The zenoh side
(one callback and one queue hop per message) is not in it."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["recorder_costs"]


def recorder_costs(n_messages: int = 500, seed: int = 0) -> dict:
    """``{"fix": µs, "raw_frame": µs, "raw_frame_every_10": µs}`` per message (mean over ``n_messages``)."""
    from lps.beacons.cell import default_cell
    from lps.msg import pb
    from lps.recording.policy import RecorderCore, RecordPolicy
    from lps.recording.writer import McapRecorder

    cell = default_cell()
    rng = np.random.default_rng(seed)
    raw = pb.RawFrame(n_channels=3, n_samples=cell.frame_samples, sample_rate_hz=250e3,
                      samples=(2000 + rng.normal(0, 300, (3, cell.frame_samples))).astype(np.int16).tobytes())
    fix = pb.Fix(method="ml-level", status=pb.FIX_OK)
    fix.position_m.x, fix.position_m.y, fix.position_m.z = 1.0, 0.9, 0.0
    fix.covariance.extend(np.eye(6).ravel().tolist())
    cases = {"fix": ("lps/v1/rx/rx0/fix/ml-level", fix, 1), "raw_frame": ("lps/v1/rx/rx0/raw", raw, 1),
             "raw_frame_every_10": ("lps/v1/rx/rx0/raw", raw, 10)}
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, (key, msg, every) in cases.items():
            rec = McapRecorder(path=Path(d) / f"{name}.mcap", chunk_size=256 * 1024, flush_s=0.5)
            core = RecorderCore(rec, RecordPolicy(raw_every=every))
            type_name = msg.DESCRIPTOR.full_name
            payloads = []
            for i in range(n_messages):
                msg.header.topic_seq = i
                payloads.append(msg.SerializeToString())
            core.record(key, type_name, payloads[0], None)       # schema and channel registration
            t = time.perf_counter()
            for p in payloads[1:]:
                core.record(key, type_name, p, None)
            rec.close()                                            # the last chunk counts too
            out[name] = (time.perf_counter() - t) / (n_messages - 1) * 1e6
    return out
