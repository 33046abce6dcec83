"""MCAP writer for bus traffic: the exact bytes as they travelled, with their protobuf schemas.

Schema encoding ``protobuf`` (a serialized FileDescriptorSet named by the full message name) and
message encoding ``protobuf``, so Foxglove, rerun and the mcap CLI decode the file without this
project. Chunked and compressed (zstd); a chunk is written when it reaches ``chunk_size`` bytes or when
its first message is ``flush_s`` old (time-based, so that a SIGKILL loses at most about ``flush_s`` of a
slow stream), and the file object is flushed after every chunk, so that a file cut by SIGKILL is
readable front to back up to its last complete chunk (``lps recover`` rewrites it indexed). Rotation by
size or age. Every file starts with the same ``metadata`` records and ``attachments`` (the recorder's:
:mod:`lps.recording.meta`), so each file of a rotated recording describes itself.
"""

from __future__ import annotations

import time
from pathlib import Path

import struct

from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from lps.msg import file_descriptor_set, message_class

PROFILE = ""  # no ROS profile: plain protobuf
LIBRARY = "lps-qada"


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # opcode 0x05, record length, channel id, sequence, log time, publish time


class _FastMessageIndex(MessageIndex):
    """``mcap.records.MessageIndex`` written in one ``struct.pack`` (the library writes two ``write8``
    calls per message: ~1 µs per recorded message at every chunk's end, ~12 % of a fleet recorder's loop
    under cProfile). Same bytes: opcode 0x07, record length, channel id, records length, then the
    (log time, offset) pairs, little endian."""

    def write(self, stream) -> None:
        n = len(self.records)
        stream.write(struct.pack(f"<BQHI{2 * n}Q", 0x07, 6 + 16 * n, self.channel_id, 16 * n,
                                 *[v for rec in self.records for v in rec]))


class _FastWriter(Writer):
    """``mcap.writer.Writer`` whose ``add_message`` into a chunk packs the Message record in one
    ``struct.pack`` (the library writes it field by field: ~5.5 µs per message against ~2.3, a fleet's
    recorder writes ~12 a receiver frame). The bytes are the library's exactly (tests/test_recorder.py
    compares whole files); its statistics, chunk bounds and message indexes are kept as it keeps them.
    Without a chunk builder, or when the library's private state is not where mcap 1.6 keeps it, the
    library's own ``add_message`` is used."""

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0):
        cb = getattr(self, "_Writer__chunk_builder", None)
        st = getattr(self, "_Writer__statistics", None)
        if not cb or st is None or not hasattr(cb, "record_writer"):
            return super().add_message(channel_id=channel_id, log_time=log_time, data=data,
                                       publish_time=publish_time, sequence=sequence)
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        idx = cb.message_indices.get(channel_id)
        if not idx:
            idx = cb.message_indices[channel_id] = _FastMessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer
        idx.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(0x05, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        self._Writer__maybe_finalize_chunk()
        return None


class _CountingFile:
    """The output file, counting its ``write`` calls: the chunked MCAP writer writes to it only when a
    chunk (or the file's start or end) is done, so a changed count after a message says a chunk was written,
    without a ``tell()`` per message."""

    __slots__ = ("_fh", "writes")

    def __init__(self, fh):
        self._fh = fh
        self.writes = 0

    def write(self, data) -> int:
        self.writes += 1
        return self._fh.write(data)

    def tell(self) -> int:
        return self._fh.tell()

    def seek(self, *args):
        return self._fh.seek(*args)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __getattr__(self, name):
        return getattr(self._fh, name)


class McapRecorder:
    """Write (topic, message type, payload) records to MCAP files under ``directory``.

    Parameters
    ----------
    directory : folder for the files (created).
    prefix : file name prefix; files are ``<prefix>-<UTC time>[-<n>].mcap``.
    rotate_bytes, rotate_s : start a new file past this size or age (None: never).
    chunk_size : bytes per chunk; smaller loses less on a crash.
    path : write exactly this file instead (no rotation).
    flush_s : write the chunk in progress once its first message is this old (None: by size only);
        :meth:`flush_if_due` does it between messages too.
    metadata : ``{record name: {key: value}}`` written at the start of every file (strings only).
    attachments : ``[(name, media_type, bytes)]`` written at the start of every file.
    """

    def __init__(self, directory: str | Path = "recordings", prefix: str = "lps", *, rotate_bytes: int | None = None,
                 rotate_s: float | None = None, chunk_size: int = 256 * 1024, compression: str = "zstd",
                 path: str | Path | None = None, flush_s: float | None = None,
                 metadata: dict[str, dict[str, str]] | None = None,
                 attachments: list[tuple[str, str, bytes]] | None = None):
        self.directory = Path(directory)
        self.prefix = prefix
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.chunk_size = chunk_size
        self.compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                            "none": CompressionType.NONE}[compression]
        self.fixed_path = Path(path) if path else None
        self.files: list[Path] = []
        self.messages = 0
        self.unknown_types = 0
        self._writer: Writer | None = None
        self._fh = None
        self._opened_at = 0.0
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq = 0
        self.flush_s = flush_s
        self._pending_since: float | None = None   # monotonic time of the oldest message not yet on disk
        self.chunks_by_time = 0
        self.metadata = {name: {str(k): str(v) for k, v in d.items()} for name, d in (metadata or {}).items()}
        self.attachments = list(attachments or [])

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def _open(self) -> None:
        if self.fixed_path is not None:
            path = self.fixed_path
            path.parent.mkdir(parents=True, exist_ok=True)
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = self.directory / f"{self.prefix}-{stamp}.mcap"
            n = 1
            while path.exists():
                path = self.directory / f"{self.prefix}-{stamp}-{n}.mcap"
                n += 1
        self._fh = _CountingFile(open(path, "wb"))
        self._writer = _FastWriter(self._fh, chunk_size=self.chunk_size, compression=self.compression)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        now = time.time_ns()
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, dict(data, file_index=str(len(self.files))))
        for name, media_type, data in self.attachments:
            self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
        if self.metadata or self.attachments:
            self._fh.flush()             # on disk before the first message: a file cut by a crash keeps them
        self._schemas.clear()
        self._channels.clear()
        self._opened_at = time.monotonic()
        self.files.append(path)

    def _maybe_rotate(self) -> None:
        if self.fixed_path is not None or self._writer is None:
            return
        too_big = self.rotate_bytes is not None and self._fh.tell() >= self.rotate_bytes
        too_old = self.rotate_s is not None and time.monotonic() - self._opened_at >= self.rotate_s
        if too_big or too_old:
            self.close()

    def _channel(self, topic: str, type_name: str) -> int | None:
        key = (topic, type_name)
        if key in self._channels:
            return self._channels[key]
        if type_name not in self._schemas:
            if message_class(type_name) is None:
                return None
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="protobuf", data=file_descriptor_set(type_name))
        cid = self._writer.register_channel(topic=topic, message_encoding="protobuf",
                                            schema_id=self._schemas[type_name])
        self._channels[key] = cid
        return cid

    def write(self, topic: str, type_name: str, payload: bytes, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> bool:
        """Record one message; False (and counted) when its type has no known schema."""
        self._maybe_rotate()
        if self._writer is None:
            self._open()
        cid = self._channel(topic, type_name)
        if cid is None:
            self.unknown_types += 1
            return False
        now = time.time_ns()
        before = self._fh.writes
        self._writer.add_message(channel_id=cid, log_time=log_time_ns or now,
                                 publish_time=publish_time_ns or log_time_ns or now, data=payload,
                                 sequence=self._seq & 0xFFFFFFFF)
        self._seq += 1
        self.messages += 1
        if self._fh.writes != before:  # a chunk was written (this message closed it): push it to the OS now
            self._fh.flush()
            self._pending_since = None
            return True
        if self._pending_since is None:
            self._pending_since = time.monotonic()
        self.flush_if_due()
        return True

    def write_message(self, topic: str, msg, log_time_ns: int | None = None,
                      publish_time_ns: int | None = None) -> bool:
        """Record a protobuf message object (serialised here) on ``topic``."""
        return self.write(topic, msg.DESCRIPTOR.full_name, msg.SerializeToString(), log_time_ns, publish_time_ns)

    def flush_if_due(self, now_s: float | None = None) -> bool:
        """Write the chunk in progress if its oldest message waited ``flush_s``; True when it did."""
        if self.flush_s is None or self._writer is None or self._pending_since is None:
            return False
        if (time.monotonic() if now_s is None else now_s) - self._pending_since < self.flush_s:
            return False
        self._writer.flush()            # finishes the chunk and flushes the stream (mcap >= 1.2)
        self._pending_since = None
        self.chunks_by_time += 1
        return True

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._fh.close()
            self._writer = None
            self._fh = None
            self._pending_since = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
