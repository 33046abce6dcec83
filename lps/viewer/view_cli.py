"""``lps view FILE.mcap``: show a recording in rerun.

The recording is read with :class:`~lps.viewer.mcap_source.McapSource` (the file's own protobuf
schemas) and logged through the same :class:`~lps.viewer.logger.ViewerLogger` and blueprint as the
live viewer service. Outputs, any combination:

* ``--save OUT.rrd``  write a rerun file (``rerun OUT.rrd`` opens it);
* ``--spawn``         a native viewer on this machine;
* ``--web``           a web viewer served on ``--bind`` (127.0.0.1 unless asked) until Ctrl-C.

With none of them: spawn when a display is available, else save ``FILE.rrd`` next to the input.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import uuid
from pathlib import Path

from lps.errors import DecodeError, LpsError, RecordingError


def _has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _room(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(hi > lo for lo, hi in zip(v[:3], v[3:])):
        raise argparse.ArgumentTypeError("expected xmin,ymin,zmin,xmax,ymax,zmax in metres with max > min")
    return (v[:3], v[3:])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lps view", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, help="an MCAP recording (lps record / the recorder service)")
    p.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a rerun .rrd file")
    p.add_argument("--spawn", action="store_true", help="open a native rerun viewer")
    p.add_argument("--web", action="store_true", help="serve a web viewer until Ctrl-C")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address the viewer servers listen on (default 127.0.0.1; 0.0.0.0 = every interface)")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (0 = any free port)")
    p.add_argument("--grpc-port", type=int, default=9876, help="rerun gRPC port (0 = any free port)")
    p.add_argument("--topics", nargs="+", metavar="KEY", help="only these topics")
    p.add_argument("--trace-rate-hz", type=float, default=2.0, help="largest rate of correlation traces shown")
    p.add_argument("--room", type=_room, metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="room box in metres (default: a box around the beacons)")
    p.add_argument("--strict", action="store_true", help="fail on a truncated recording instead of showing its readable part")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.trace_rate_hz > 0:
        raise LpsError(f"--trace-rate-hz must be > 0, got {args.trace_rate_hz}")

    from lps.viewer.mcap_source import McapSource

    source = McapSource(args.file, args.topics, strict=args.strict)  # RecordingError for bad files, before rerun starts

    import rerun as rr

    from lps.viewer import serve_web, spawn_viewer
    from lps.viewer.blueprint import default_blueprint
    from lps.viewer.logger import ViewerLogger

    save = args.save
    if not (save or args.spawn or args.web):
        if _has_display():
            args.spawn = True
        else:
            save = args.file.with_suffix(".rrd")
    if save is not None and save.resolve() == args.file.resolve():
        raise LpsError(f"--save {save} would overwrite the recording")

    rec = rr.RecordingStream("lps", recording_id=uuid.uuid4())
    rec.send_recording_name(args.file.name)
    blueprint = default_blueprint()
    sinks = [rr.FileSink(str(save))] if save is not None else []
    web = None
    try:
        if args.web:
            web = serve_web(rec, args.bind, args.web_port, args.grpc_port, default_blueprint=blueprint, extra_sinks=sinks)
        elif args.spawn:
            spawn_viewer(rec, args.grpc_port, bind=args.bind, default_blueprint=blueprint, extra_sinks=sinks)
        else:
            rec.set_sinks(*sinks, default_blueprint=blueprint)

        logger = ViewerLogger(rec, trace_rate_hz=args.trace_rate_hz, room_m=args.room)
        bad: dict[str, int] = {}
        first_bad = None
        try:
            for topic, log_time_ns, msg in source:
                try:
                    logger.handle(topic, msg, log_time_ns)
                except DecodeError as exc:
                    bad[topic] = bad.get(topic, 0) + 1
                    first_bad = first_bad or f"{topic}: {exc}"
            if len(logger.receivers) > 1:  # one sensor / correlation tab per receiver
                rec.send_blueprint(default_blueprint(logger.receivers))
            rec.flush()
        except RuntimeError as exc:  # rerun reports a lost viewer connection this way
            raise LpsError(f"lost the rerun viewer: {exc}") from None

        summary = source.summary
        shown = sum(logger.counts.values())
        print(f"lps view: {summary.describe()}; {shown} shown", file=sys.stderr)
        if logger.ignored:
            print("lps view: not shown: " + ", ".join(f"{k} x{v}" for k, v in sorted(logger.ignored.items())),
                  file=sys.stderr)
        if bad:
            print(f"lps view: warning: {sum(bad.values())} inconsistent messages skipped, first: {first_bad}",
                  file=sys.stderr)
        if summary.truncated:
            print(f"lps view: warning: {args.file} is truncated or damaged; showing the "
                  f"{summary.messages} messages before the damage", file=sys.stderr)
        if summary.messages == 0:
            raise RecordingError(f"{args.file}: no decodable messages" + (f" ({summary.error})" if summary.error else ""))
        if save is not None:
            print(f"lps view: wrote {save} (open it with: rerun {save})", file=sys.stderr)
        if web is not None:
            print(f"lps view: web viewer at {web.web_url}  (gRPC {web.grpc_url}); Ctrl-C to stop", file=sys.stderr)
            try:
                while web.process is not None and web.process.poll() is None:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
        return 0
    finally:
        if web is not None:
            web.close()
        rec.disconnect()  # closes the file sink: the .rrd footer is written
