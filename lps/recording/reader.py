"""Read our MCAP recordings back: raw records (exact bytes) or decoded messages.

Reading goes front to back (no summary needed), so a file cut by a crash is read up to its last
complete chunk; ``RecordReader.truncated`` then says so instead of raising.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import NonSeekingReader

from lps.errors import RecordingError
from lps.msg import message_class


@dataclass
class Record:
    topic: str
    type_name: str          # full protobuf message name (the schema name)
    payload: bytes
    log_time_ns: int
    publish_time_ns: int

    def decode(self):
        cls = message_class(self.type_name)
        if cls is None:
            raise RecordingError(f"{self.topic}: no class for message type {self.type_name}")
        msg = cls()
        msg.ParseFromString(self.payload)
        return msg


class RecordReader:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError(f"no such recording: {self.path}")
        with open(self.path, "rb") as fh:
            magic = fh.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise RecordingError(f"{self.path} is not an MCAP file (bad magic {magic!r})")
        self.truncated = False
        self.error = ""

    def records(self, topics: set[str] | None = None) -> Iterator[Record]:
        with open(self.path, "rb") as fh:
            reader = NonSeekingReader(fh)
            it = reader.iter_messages(log_time_order=False)
            while True:
                try:
                    schema, channel, message = next(it)
                except StopIteration:
                    return
                except Exception as exc:  # cut file: stop at the last complete record
                    self.truncated = True
                    self.error = f"{type(exc).__name__}: {exc}"
                    return
                if topics is not None and channel.topic not in topics:
                    continue
                if schema is None or schema.encoding != "protobuf":
                    continue
                yield Record(channel.topic, schema.name, bytes(message.data), message.log_time,
                             message.publish_time)

    def messages(self, topics: set[str] | None = None):
        for rec in self.records(topics):
            yield rec, rec.decode()
