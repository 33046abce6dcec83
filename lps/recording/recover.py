"""``lps recover FILE.mcap [-o OUT.mcap]``: rewrite a damaged recording into a readable, indexed one.

A recording cut by a crash (SIGKILL, power loss) has no summary and no footer, so seeking readers
(``mcap.reader.make_reader`` on a file, Foxglove, ``mcap info``) refuse it (``RecordLengthLimitExceeded``:
they read garbage where the footer should be). Its data section is fine up to the last complete chunk.
This reads it front to back with mcap's non-seeking reader, stops at the first damaged record, and
writes every message before it — same topics, schemas (their stored data, byte for byte), channel
metadata, log and publish times, sequence numbers and payloads — into a new file with chunk and
message indexes, statistics and summary. The input is never modified.

Output default: ``FILE.recovered.mcap`` beside the input. Prints what was recovered (messages, time span,
whether the input was cut and where).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from lps.errors import RecordingError

__all__ = ["RecoverResult", "main", "recover"]

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RecoverResult:
    input: str
    output: str
    messages: int
    channels: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    truncated: bool
    error: str
    input_bytes: int
    output_bytes: int


def recover(path: str | Path, out: str | Path | None = None, *, chunk_size: int = 1024 * 1024) -> RecoverResult:
    """Rewrite ``path`` (possibly cut) into ``out``; returns what was recovered."""
    src = Path(path)
    if not src.is_file():
        raise RecordingError(f"no such recording: {src}")
    with open(src, "rb") as fh:
        if fh.read(8) != MAGIC:
            raise RecordingError(f"{src} is not an MCAP file (bad magic)")
    dst = Path(out) if out else src.with_name(src.stem + ".recovered.mcap")
    if dst.resolve() == src.resolve():
        raise RecordingError("the output must differ from the input (the input is never modified)")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n, first, last, truncated, error = 0, None, None, False, ""
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        header_written = False
        it = NonSeekingReader(fin, validate_crcs=True).iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                break
            except Exception as exc:   # the cut (or damaged) tail: everything before it is kept
                truncated, error = True, f"{type(exc).__name__}: {exc}"
                break
            if not header_written:
                writer.start(profile="", library="lps-qada recover")
                header_written = True
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    topic=channel.topic, message_encoding=channel.message_encoding,
                    schema_id=schemas.get(schema.id, 0) if schema is not None else 0,
                    metadata=dict(channel.metadata or {}))
            writer.add_message(channel_id=channels[channel.id], log_time=message.log_time, data=message.data,
                               publish_time=message.publish_time, sequence=message.sequence)
            n += 1
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
        if not header_written:
            writer.start(profile="", library="lps-qada recover")
        writer.finish()
    return RecoverResult(str(src), str(dst), n, len(channels), first, last, truncated, error,
                         src.stat().st_size, dst.stat().st_size)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lps recover", description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    ap.add_argument("file", help="the damaged MCAP file")
    ap.add_argument("-o", "--output", default=None, help="output file (default FILE.recovered.mcap)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    r = recover(args.file, args.output)
    if args.json:
        print(json.dumps(asdict(r), indent=2))
        return 0
    span = ((r.last_log_time_ns - r.first_log_time_ns) / 1e9) if r.messages else 0.0
    state = f"cut ({r.error})" if r.truncated else "complete"
    print(f"lps recover: {r.messages} messages on {r.channels} channels, {span:.2f} s of log time, from "
          f"{r.input} ({r.input_bytes} bytes, {state}) into {r.output} ({r.output_bytes} bytes, indexed)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
