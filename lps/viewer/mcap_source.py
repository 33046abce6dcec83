"""Read an MCAP recording as ``(topic, log_time_ns, message)``, decoding protobuf with the schemas
stored in the file itself (``mcap_protobuf.decoder.DecoderFactory``), so no project classes are needed.

The file is read sequentially (``mcap.stream_reader.StreamReader``), in file order, without the
summary section: a recording whose writer died (no footer, a half-written chunk) is read up to its
last complete record and :attr:`McapSource.summary` says where it stopped.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from lps.errors import RecordingError

__all__ = ["MCAP_MAGIC", "McapReadSummary", "McapSource", "iter_mcap"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class McapReadSummary:
    """What a pass over the file found."""

    path: str
    messages: int = 0                                        # decoded and yielded
    undecodable: dict[str, int] = field(default_factory=dict)  # topic -> messages skipped
    topics: dict[str, int] = field(default_factory=dict)       # topic -> messages yielded
    complete: bool = False                                   # footer and closing magic read
    data_complete: bool = False                              # DataEnd reached: no message lost
    error: str | None = None                                 # why reading stopped early

    @property
    def truncated(self) -> bool:
        return not self.complete

    def describe(self) -> str:
        """One line for users."""
        text = f"{self.path}: {self.messages} messages on {len(self.topics)} topics"
        skipped = sum(self.undecodable.values())
        if skipped:
            text += f", {skipped} not decodable ({', '.join(sorted(self.undecodable))})"
        if not self.complete:
            where = "after the data section" if self.data_complete else f"after {self.messages} messages"
            text += f"; file is truncated or damaged {where}: {self.error}"
        return text


class McapSource:
    """Iterate the messages of an MCAP file.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Only these topics.
    strict : bool
        Raise :class:`RecordingError` on a truncated or damaged file instead of stopping quietly
        (the summary says so either way).

    Raises
    ------
    RecordingError
        The file is missing, unreadable or not an MCAP file (checked at construction).

    Examples
    --------
    >>> src = McapSource("recording.mcap")                      # doctest: +SKIP
    >>> for topic, log_time_ns, msg in src: ...                 # doctest: +SKIP
    >>> print(src.summary.describe())                           # doctest: +SKIP
    """

    def __init__(self, path, topics: Iterable[str] | None = None, *, strict: bool = False):
        self.path = Path(path)
        self.topics = None if topics is None else set(topics)
        self.strict = strict
        if not self.path.exists():
            raise RecordingError(f"{self.path}: no such file")
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: not a file")
        try:
            with self.path.open("rb") as f:
                head = f.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read ({exc.strerror or exc})") from None
        if head != MCAP_MAGIC:
            raise RecordingError(f"{self.path}: not an MCAP file (bad magic bytes)")
        self.summary = McapReadSummary(str(self.path))

    def __iter__(self) -> Iterator[tuple[str, int, object]]:
        self.summary = s = McapReadSummary(str(self.path))
        factory = DecoderFactory()
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, object] = {}
        with self.path.open("rb") as f:
            records = StreamReader(f, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    s.complete = True
                    break
                except Exception as exc:  # noqa: BLE001
                    # EndOfFile, InvalidMagic, CRCValidationError, struct.error, a broken zstd/lz4
                    # chunk: the reader cannot go on, everything before this record was delivered.
                    s.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    break
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    item = self._decode(record, channels, schemas, decoders, factory)
                    if item is not None:
                        yield item
                elif isinstance(record, (DataEnd, Footer)):
                    s.data_complete = True
        if not s.complete and self.strict:
            raise RecordingError(s.describe())

    def _decode(self, record: Message, channels, schemas, decoders, factory):
        s = self.summary
        channel = channels.get(record.channel_id)
        topic = channel.topic if channel is not None else f"<channel {record.channel_id}>"
        if self.topics is not None and topic not in self.topics:
            return None
        if channel is None:
            s.undecodable[topic] = s.undecodable.get(topic, 0) + 1
            return None
        if channel.id not in decoders:
            try:
                decoders[channel.id] = factory.decoder_for(channel.message_encoding, schemas.get(channel.schema_id))
            except Exception:  # noqa: BLE001 -- a broken FileDescriptorSet: skip the channel, keep the others
                decoders[channel.id] = None
        decoder = decoders[channel.id]
        if decoder is None:
            s.undecodable[topic] = s.undecodable.get(topic, 0) + 1
            return None
        try:
            msg = decoder(record.data)
        except Exception:  # noqa: BLE001 -- any parse failure is a bad payload
            s.undecodable[topic] = s.undecodable.get(topic, 0) + 1
            return None
        s.messages += 1
        s.topics[topic] = s.topics.get(topic, 0) + 1
        return topic, int(record.log_time), msg


def iter_mcap(path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """``(topic, log_time_ns, message)`` of a complete MCAP file; RecordingError if it is truncated."""
    yield from McapSource(path, topics, strict=True)
