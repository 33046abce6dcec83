"""Recorder: every bus message into MCAP, byte for byte, with its protobuf schema.

Subscribes to ``lps/v1/**``; the message type comes from the zenoh encoding
(``application/protobuf;<name>``). Configuration: the ``[recorder]`` table (``dir``, ``prefix``,
``rotate_mb``, ``rotate_s``, ``chunk_kb``) or ``LPS_RECORD_DIR``; default output ``recordings/``.
"""

from __future__ import annotations

import os

from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import REPO_ROOT, reject_unknown, take
from lps.msg import message_class, type_from_encoding
from lps.recording.writer import McapRecorder


class RecorderService(Service):
    """Record every bus message to MCAP."""

    name = "recorder"

    def setup(self) -> None:
        t = self.deployment.table("recorder")
        reject_unknown(t, {"dir", "prefix", "rotate_mb", "rotate_s", "chunk_kb", "compression"}, "recorder")
        directory = os.environ.get("LPS_RECORD_DIR") or take(t, "dir", str, None, where="recorder")
        directory = self.deployment.resolve(directory) if directory else REPO_ROOT / "recordings"
        rotate_mb = take(t, "rotate_mb", float, None, where="recorder")
        self.recorder = McapRecorder(
            directory, prefix=take(t, "prefix", str, self.deployment.name, where="recorder"),
            rotate_bytes=int(rotate_mb * 1e6) if rotate_mb else None,
            rotate_s=take(t, "rotate_s", float, None, where="recorder"),
            chunk_size=int(take(t, "chunk_kb", float, 256.0, where="recorder") * 1024),
            compression=take(t, "compression", str, "zstd", where="recorder"))
        # Raw zenoh subscription: the recorder keeps bytes as they are and never decodes them.
        self._subs.append(self.session.declare_subscriber(keys.ALL, self._enqueue_raw))

    def _enqueue_raw(self, sample) -> None:
        try:
            self._queue.put_nowait((sample, None, None))
        except Exception:
            self.errors["queue_overflow"] += 1

    def _dispatch(self, sample, _cls, _handler) -> None:
        self.received += 1
        key = str(sample.key_expr)
        name = type_from_encoding(str(sample.encoding))
        if name is None:
            self.count_error("decode", f"{key}: encoding {str(sample.encoding)!r} names no protobuf type; not recorded")
            return
        ts = sample.timestamp
        log_ns = None
        if ts is not None:
            try:
                log_ns = int(ts.get_time().timestamp() * 1e9)
            except Exception:
                log_ns = None
        payload = sample.payload.to_bytes()
        cls = message_class(name)
        if cls is None:
            self.count_error("decode", f"{key}: unknown message type {name}; not recorded")
            return
        try:  # a payload that does not parse as its declared type would poison the file for every reader
            cls.FromString(payload)
        except Exception as exc:
            self.count_error("decode", f"{key}: {len(payload)} bytes do not decode as {name} ({exc}); not recorded")
            return
        if not self.recorder.write(key, name, payload, log_ns):
            self.count_error("decode", f"{key}: unknown message type {name}; not recorded")
            return
        self.published += 1
        self.gauges["messages"] = self.recorder.messages
        if self.recorder.path is not None:
            self.gauges["files"] = len(self.recorder.files)

    def teardown(self) -> None:
        self.recorder.close()
        if self.recorder.files:
            self.event(f"recorded {self.recorder.messages} messages to {self.recorder.path}")


def main(argv=None) -> int:
    return service_main(RecorderService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
