"""``lps reprocess FILE.mcap -o OUT.mcap``: re-run the receiver chain offline on a recording.

The recording's cell configuration and raw frames go through the same stages the services run
(:mod:`lps.pipeline`), in frame order, and the results are written to OUT.mcap beside copies of the
inputs (cell configuration, raw frames, truth). Deterministic: headers are stamped from the frame's
acquisition time, not the wall clock, so two runs write identical messages. With ``--methods`` it compares
pose methods on the same frames: each method's fixes are scored against the recording's receiver truth
(:func:`score_fixes`: 3D error and the consistency of each fix's covariance, the position NEES), e.g. ``lps reprocess rec.mcap -o out.mcap --methods aoa ml-level ippe track-level``.

The chain's options (``[correlation]``, ``[image_points]`` with its calibration file, ``[pose]``
methods) come from a deployment: by default the recording's own (embedded by the recorder,
:mod:`lps.recording.meta`; ``--embedded-config`` insists on it), or ``--config FILE``; with
``--no-config``, or for a recording without one, they are inferred from the recording (the methods
recorded, the intrinsics the image points carried) with the defaults otherwise. ``--methods`` and
``--ratio`` override. The output describes itself too (metadata, the deployment used as attachment)
and carries the Foxglove channels (``--no-foxglove``: not).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.errors import RecordingError
from lps.msg import message_class, pb
from lps.pipeline import CorrelationStage, ImagePointStage, PoseStage
from lps.recording.reader import RecordReader
from lps.recording.writer import McapRecorder

COPIED = ("lps.v1.CellConfig", "lps.v1.RawFrame", "lps.v1.GroundTruth", "lps.v1.ImuSamples")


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


def chain_options(dep) -> dict:
    """The options a deployment gives the correlation, image-point and pose stages, read as its
    services read them: ``{"correlation": kwargs, "model": str, "methods": list | None, "h_ap_mm",
    "intrinsics": rx -> Intrinsics | None, "frontend": rx -> table | None, "attitude": rx -> str}``."""
    from lps.config import receiver_attitude, take
    from lps.correlation.peaks import check_ratio
    from lps.qada.geometry import Intrinsics, intrinsics_from_file

    c = dep.table("correlation")
    corr = {"search_halfwidth": take(c, "search_halfwidth", int, None, where="correlation"),
            "ratio": check_ratio(take(c, "ratio", str, "peak", where="correlation")),
            "lobe_halfwidth": take(c, "lobe_halfwidth", int, 2, where="correlation"),
            "mai": take(c, "mai", str, "joint", where="correlation")}
    for k in ("min_snr_db", "min_psr_db"):
        if k in c:
            corr[k] = take(c, k, float, where="correlation")
    ip = dep.table("image_points")
    pose = dep.table("pose")

    def intrinsics(rx: str):
        if "calibration" in ip:
            return intrinsics_from_file(dep.resolve(take(ip, "calibration", str, where="image_points")), rx,
                                        "image_points.calibration")[0]
        if "intrinsics" in ip:
            return Intrinsics.from_dict(take(ip, "intrinsics", dict, where="image_points"), source=str(dep.path))
        return None

    def frontend(rx: str):
        rt = dep.table("receivers").get(rx)
        return rt.get("frontend") if isinstance(rt, dict) else None

    return {"correlation": corr, "model": take(ip, "model", str, "auto", where="image_points"),
            "methods": take(pose, "methods", list, None, where="pose"),
            "h_ap_mm": take(pose, "h_ap_mm", float, None, where="pose"), "intrinsics": intrinsics,
            "frontend": frontend, "attitude": lambda rx: receiver_attitude(dep, rx)}


def reprocess(path: str | Path, out_path: str | Path, methods=None, intrinsics=None, model=None,
              ratio: str | None = None, deployment=None, foxglove: bool = True, metadata=None) -> dict:
    """Run the chain over ``path``; write ``out_path``; return counts and the fixes by (rx, method, seq).

    ``ratio`` is the correlation peaks' ratio reading (lps.correlation.peaks: ``peak`` or ``lobe``); give the
    one the live ``[correlation]`` used (the peaks do not record it) to reproduce its fixes; with a
    ``deployment`` (:class:`lps.config.Deployment`) its ``[correlation]`` gives it, and the other stage
    options (:func:`chain_options`); explicit arguments override it. ``foxglove``: add the Foxglove
    channels (:mod:`lps.recording.foxglove`); ``metadata``: extra ``{key: value}`` for the output's
    ``lps`` metadata record."""
    reader = RecordReader(path)
    cell = None
    frames = []
    intr_msg = {}
    model_by_rx = {}
    recorded_methods = set()
    copies = []
    truth = {}                 # (rx, frame_seq) -> receiver position (simulated recordings)
    imu = defaultdict(list)    # rx -> [(frame_seq, ImuSamples)]: fed to the pose stage up to each frame (track-imu)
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
        elif rec.type_name == "lps.v1.ImuSamples":
            m = rec.decode()
            imu[rec.topic.split("/")[3]].append((int(m.frame.frame_seq), m))
        elif rec.type_name == "lps.v1.GroundTruth" and "/rx/" in rec.topic:
            m = rec.decode()
            truth[(m.frame.receiver_id, int(m.frame.frame_seq))] = np.array(
                [m.position_m.x, m.position_m.y, m.position_m.z])
        if rec.type_name in COPIED:
            copies.append(rec)
    if cell is None:
        raise RecordingError(f"{path}: no lps.v1.CellConfig message: cannot know the codes")
    if not frames:
        raise RecordingError(f"{path}: no raw frames (lps.v1.RawFrame) to reprocess")
    from lps.qada.geometry import Intrinsics

    opts = chain_options(deployment) if deployment is not None else None
    methods = list(methods or (opts and opts["methods"]) or sorted(recorded_methods) or ["ippe", "ml"])
    corr_kw = dict(opts["correlation"]) if opts else {}
    if ratio is not None or not opts:
        corr_kw["ratio"] = ratio or "peak"
    corrs: dict[str, CorrelationStage] = {}
    stages: dict[str, tuple[ImagePointStage, PoseStage]] = {}
    stamp = _Stamper()
    fixes = {}
    decoded = []
    for rec in frames:
        msg = rec.decode()
        decoded.append((msg.frame.receiver_id, msg.frame.frame_seq, msg))
    decoded.sort(key=lambda x: (x[0], x[1]))
    for batches in imu.values():
        batches.sort(key=lambda x: x[0])
    from lps.recording.foxglove import FoxgloveDeriver
    from lps.recording.meta import METADATA_NAME, deployment_attachments, recording_metadata

    md = dict(recording_metadata(deployment), reprocessed_from=str(path), **(metadata or {}))
    atts = deployment_attachments(deployment) if deployment is not None else []
    deriver = FoxgloveDeriver() if foxglove else None

    def write(writer, topic, type_name, payload, t_log, t_pub, msg=None):
        writer.write(topic, type_name, payload, t_log, t_pub)
        if deriver is not None:
            for ftopic, m in deriver.derive(topic, msg if msg is not None else message_class(type_name).FromString(payload),
                                            t_log):
                writer.write_message(ftopic, m, t_log, t_log)

    with McapRecorder(path=out_path, metadata={METADATA_NAME: md}, attachments=atts) as writer:
        for rec in copies:
            write(writer, rec.topic, rec.type_name, rec.payload, rec.log_time_ns, rec.publish_time_ns)
        for rx, seq, msg in decoded:
            if rx not in stages:
                dep_intr = opts["intrinsics"](rx) if opts else None
                intr = intrinsics or dep_intr or (Intrinsics.from_proto(intr_msg[rx]) if rx in intr_msg else Intrinsics())
                mdl = model or (opts["model"] if opts else None) or model_by_rx.get(rx) or "auto"
                stages[rx] = (ImagePointStage(intr, "auto" if mdl not in ("linear", "nonlinear") else mdl),
                              PoseStage(cell, methods, opts["h_ap_mm"] if opts else None,
                                        attitude=opts["attitude"](rx) if opts else "level"))
                corrs[rx] = CorrelationStage(cell, frontend=opts["frontend"](rx) if opts else None, **corr_kw)
            ips, poses = stages[rx]
            corr = corrs[rx]
            t = msg.frame.acq_time_ns
            pending = imu.get(rx)
            while pending and pending[0][0] <= seq:    # the IMU samples up to this frame (its period's batch)
                poses.add_imu(pending.pop(0)[1])
            peaks, _, _ = corr.process(msg)
            write(writer, keys.peaks(rx), "lps.v1.CorrelationPeaks",
                  stamp(keys.peaks(rx), peaks, t).SerializeToString(), t, t, peaks)
            ip = ips.process(peaks)
            write(writer, keys.image_points(rx), "lps.v1.ImagePoints",
                  stamp(keys.image_points(rx), ip, t).SerializeToString(), t, t, ip)
            for mf in poses.process(ip):
                k = keys.fix(rx, mf.method)
                write(writer, k, "lps.v1.Fix", stamp(k, mf.fix, t).SerializeToString(), t, t, mf.fix)
                fixes[(rx, mf.method, seq)] = mf.fix
    return {"frames": len(decoded), "methods": methods, "fixes": fixes, "truncated_input": reader.truncated,
            "summary": score_fixes(fixes, truth, methods)}


def score_fixes(fixes: dict, truth: dict, methods) -> dict:
    """Per method: good fixes, no-fixes and, where the recording holds the truth, 3D error median / p90 (m)
    and the consistency of the fixes' covariances (``nees_median``, ``inside_95``, ``beyond_5sigma``,
    ``n_nees``, ``no_cov``: :func:`lps.evaluation.metrics.nees_stats` of the position NEES)."""
    from lps.evaluation.metrics import fix_position_covariance, nees, nees_stats

    out = {}
    for m in methods:
        good = [(k, f) for k, f in fixes.items() if k[1] == m and f.status in (pb.FIX_OK, pb.FIX_AMBIGUOUS)]
        scored = [(k, f) for k, f in good if (k[0], k[2]) in truth]
        d = np.array([np.array([f.position_m.x, f.position_m.y, f.position_m.z]) - truth[(k[0], k[2])]
                      for k, f in scored]).reshape(-1, 3)
        errs = np.linalg.norm(d, axis=1)
        covs = [fix_position_covariance(f.covariance) for _, f in scored]
        cov = np.array([np.full((3, 3), np.nan) if c is None else c for c in covs]).reshape(-1, 3, 3)
        out[m] = {"fixes": len(good), "no_fix": sum(1 for k in fixes if k[1] == m) - len(good),
                  "scored": int(errs.size),
                  "e3d_median_m": float(np.median(errs)) if errs.size else None,
                  "e3d_p90_m": float(np.percentile(errs, 90)) if errs.size else None,
                  **nees_stats(nees(d, cov) if errs.size else np.zeros(0))}
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="lps reprocess", description=__doc__.splitlines()[0])
    p.add_argument("recording", help="input MCAP")
    p.add_argument("-o", "--output", required=True, help="output MCAP")
    p.add_argument("--methods", nargs="*", default=None, help="pose methods (default: those recorded)")
    p.add_argument("--ratio", choices=("peak", "lobe"), default=None,
                   help="correlation ratio reading (default: the deployment's [correlation] ratio, else peak, thesis 4.1)")
    c = p.add_mutually_exclusive_group()
    c.add_argument("--config", default=None, help="run the chain as this deployment configures it")
    c.add_argument("--embedded-config", action="store_true",
                   help="run the recording's own deployment (the default when it has one; an error when not)")
    c.add_argument("--no-config", action="store_true", help="infer the options from the recording alone")
    p.add_argument("--no-foxglove", action="store_true", help="do not add the Foxglove channels to the output")
    args = p.parse_args(argv)
    if Path(args.output).resolve() == Path(args.recording).resolve():
        raise RecordingError("the output must not overwrite the input")
    dep, source = None, "inferred from the recording"
    if args.config:
        from lps.config import load_deployment

        dep = load_deployment(args.config)
        source = f"deployment {args.config}"
    elif not args.no_config:
        import tempfile

        from lps.config import load_deployment
        from lps.recording.meta import extract_deployment, read_embedded

        if args.embedded_config or read_embedded(args.recording).deployment_toml is not None:
            tmp = tempfile.mkdtemp(prefix="lps-reprocess-")
            dep = load_deployment(extract_deployment(args.recording, tmp))
            source = f"the recording's own deployment {dep.name!r} (extracted to {tmp})"
    print(f"lps reprocess: options from {source}", file=sys.stderr)
    if not Path(args.recording).is_file():
        raise RecordingError(f"no such recording: {args.recording}")
    res = reprocess(args.recording, args.output, methods=args.methods, ratio=args.ratio, deployment=dep,
                    foxglove=not args.no_foxglove, metadata={"reprocess_options": source})
    ok = sum(1 for f in res["fixes"].values() if f.status == pb.FIX_OK)
    print(f"reprocessed {res['frames']} frames with {', '.join(res['methods'])}: {len(res['fixes'])} fixes "
          f"({ok} ok) -> {args.output}" + (" (input was truncated; read up to its last chunk)"
                                           if res["truncated_input"] else ""), file=sys.stderr)
    width = max([8, *(len(m) for m in res["summary"])])
    for m, r in res["summary"].items():
        err = (f"3D error median {r['e3d_median_m'] * 100:.2f} cm  p90 {r['e3d_p90_m'] * 100:.2f} cm"
               if r["scored"] else "no truth in the recording")
        if r["scored"]:
            err += "  " + (f"NEES median {r['nees_median']:.2f}, inside 95 % {100 * r['inside_95']:.1f} %, "
                           f"beyond 5 sigma {100 * r['beyond_5sigma']:.1f} %" if r["n_nees"] else "NEES -")
            err += f", {r['no_cov']} without covariance"
        print(f"  {m:<{width}} fixes {r['fixes']:>5}  no_fix {r['no_fix']:>4}  {err}", file=sys.stderr)
    return 0
