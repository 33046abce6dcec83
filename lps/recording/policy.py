"""What the recorder keeps, and in which order it takes messages in: pure parts of ``services/recorder.py``.

* :class:`RecorderOptions` — the ``[recorder]`` table, checked (``ConfigError`` with the dotted key).
* :class:`RecordPolicy` — per message, before any decoding: raw frames at the configured rate
  (``raw_frames = "all" | "every:N" | "none"``: every Nth message of each receiver's ``.../raw`` topic,
  counted per topic), a size cap (``max_message_kb``; larger messages are refused and counted per topic).
  Everything else is recorded whole.
* :class:`RecorderCore` — the recorder's work per message (policy, parse check, loss accounting, MCAP),
  without zenoh: what the service runs and what ``lps bench`` times.
* :class:`FairQueue` — the recorder's intake: one FIFO per topic, taken round-robin, bounded in total;
  when full, the oldest message of the *longest* queue goes (counted per topic). A topic that floods
  fills its own queue and loses its own messages; the others, each a few messages deep, are not
  touched while the flood is the longest queue.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, defaultdict, deque
from dataclasses import dataclass, field

from lps.bus.sequence import SequenceTracker
from lps.errors import ConfigError
from lps.msg import message_class

__all__ = ["FairQueue", "RecordPolicy", "RecorderCore", "RecorderOptions", "parse_raw_frames"]

RAW_SUFFIX = "/raw"
OPTION_KEYS = ("dir", "prefix", "rotate_mb", "rotate_s", "chunk_kb", "compression", "raw_frames", "max_message_kb",
               "flush_s", "queue_size", "foxglove", "foxglove_trail",
               "foxglove_trail_rate_hz", "foxglove_rate_hz")
COMPRESSIONS = ("zstd", "lz4", "none")


def parse_raw_frames(value, where: str = "recorder.raw_frames", source: str | None = None) -> int:
    """``"all"`` → 1, ``"every:N"`` → N (N ≥ 1), ``"none"`` → 0 (keep every Nth raw frame; 0: none)."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v == "all":
            return 1
        if v == "none":
            return 0
        if v.startswith("every:"):
            try:
                n = int(v.split(":", 1)[1])
            except ValueError:
                n = 0
            if n >= 1:
                return n
    raise ConfigError(where, f'must be "all", "every:N" (N >= 1) or "none", got {value!r}', source)


@dataclass(frozen=True)
class RecorderOptions:
    """The ``[recorder]`` table (docs/configuration.md)."""

    dir: str | None = None
    prefix: str | None = None
    rotate_mb: float | None = None
    rotate_s: float | None = None
    chunk_kb: float = 256.0
    compression: str = "zstd"
    raw_every: int = 1
    max_message_kb: float = 4096.0
    flush_s: float = 0.5
    queue_size: int = 4096
    foxglove: bool = True          # derived Foxglove channels beside ours (lps.recording.foxglove)
    foxglove_trail: int = 60       # positions per method in the foxglove trail point clouds (0: none)
    foxglove_trail_rate_hz: float = 2.0   # trail clouds per second per method (0: one per fix)
    foxglove_rate_hz: float = 0.0  # tf / odom / scene messages per second per method and receiver (0: one per fix)

    @classmethod
    def from_table(cls, t: dict | None, source: str | None = None) -> RecorderOptions:
        t = dict(t or {})
        for key in t:
            if key not in OPTION_KEYS:
                raise ConfigError(f"recorder.{key}", f"unknown key; expected one of {', '.join(OPTION_KEYS)}", source)

        def num(key, default, *, positive=True, integer=False):
            v = t.get(key, default)
            if v is None:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
                raise ConfigError(f"recorder.{key}", f"must be {'an integer' if integer else 'a number'}, got {v!r}",
                                  source)
            if not math.isfinite(v) or (positive and v <= 0):
                raise ConfigError(f"recorder.{key}", f"must be a finite number > 0, got {v!r}", source)
            return v

        for key in ("dir", "prefix"):
            if key in t and not isinstance(t[key], str):
                raise ConfigError(f"recorder.{key}", f"must be a string, got {t[key]!r}", source)
        comp = t.get("compression", "zstd")
        if comp not in COMPRESSIONS:
            raise ConfigError("recorder.compression", f"must be one of {', '.join(COMPRESSIONS)}, got {comp!r}", source)
        raw_every = parse_raw_frames(t.get("raw_frames", "all"), source=source)
        fox = t.get("foxglove", True)
        if not isinstance(fox, bool):
            raise ConfigError("recorder.foxglove", f"must be true or false, got {fox!r}", source)
        trail = t.get("foxglove_trail", 60)
        if isinstance(trail, bool) or not isinstance(trail, int) or not 0 <= trail <= 100_000:
            raise ConfigError("recorder.foxglove_trail", f"must be an integer in [0, 100000], got {trail!r}", source)
        trail_rate = t.get("foxglove_trail_rate_hz", 2.0)
        if isinstance(trail_rate, bool) or not isinstance(trail_rate, (int, float)) or not 0 <= trail_rate < float("inf"):
            raise ConfigError("recorder.foxglove_trail_rate_hz", f"must be a finite number >= 0, got {trail_rate!r}",
                              source)
        pose_rate = t.get("foxglove_rate_hz", 0.0)
        if isinstance(pose_rate, bool) or not isinstance(pose_rate, (int, float)) or not 0 <= pose_rate < float("inf"):
            raise ConfigError("recorder.foxglove_rate_hz", f"must be a finite number >= 0, got {pose_rate!r}", source)
        return cls(foxglove_rate_hz=float(pose_rate), foxglove=fox, foxglove_trail=trail, foxglove_trail_rate_hz=float(trail_rate), dir=t.get("dir"), prefix=t.get("prefix"), rotate_mb=num("rotate_mb", None),
                   rotate_s=num("rotate_s", None), chunk_kb=float(num("chunk_kb", 256.0)), compression=comp,
                   raw_every=raw_every, max_message_kb=float(num("max_message_kb", 4096.0)),
                   flush_s=float(num("flush_s", 0.5)), queue_size=int(num("queue_size", 4096, integer=True)))


@dataclass
class RecordPolicy:
    """Decide per message, from its key and size only (no decoding): keep it or say why not."""

    raw_every: int = 1
    max_message_bytes: int = 4096 * 1024
    decimated: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    oversize: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def __post_init__(self):
        self._raw_seen: dict[str, int] = defaultdict(int)

    def admit(self, key: str, n_bytes: int) -> str | None:
        """None to record; else the reason (``"oversize"``, ``"decimated"``), counted per topic."""
        if n_bytes > self.max_message_bytes:
            self.oversize[key] += 1
            return "oversize"
        if key.endswith(RAW_SUFFIX):
            i = self._raw_seen[key]
            self._raw_seen[key] = i + 1
            if self.raw_every == 0 or i % self.raw_every:
                self.decimated[key] += 1
                return "decimated"
        return None


class FairQueue:
    """Per-key FIFOs taken round-robin, at most ``capacity`` items in all (module docstring).

    The interface the service loop uses of ``queue.Queue``: ``put_nowait``, ``get(timeout)``,
    ``get_nowait``, ``qsize``, ``empty``; ``put_nowait`` never blocks and never raises (an overflow
    drops the oldest item of the longest queue and counts it in ``dropped[key]``).
    """

    def __init__(self, capacity: int, key_of, on_drop=None):
        if int(capacity) < 1:
            raise ConfigError("recorder.queue_size", f"must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._key_of = key_of
        self._queues: OrderedDict[str, deque] = OrderedDict()
        self._n = 0
        self._cv = threading.Condition()
        self.dropped: dict[str, int] = defaultdict(int)
        self._on_drop = on_drop          # on_drop(key): e.g. the loss accounting's local drops

    def put_nowait(self, item) -> None:
        key = self._key_of(item)
        with self._cv:
            if self._n >= self.capacity:
                victim = max(self._queues, key=lambda k: len(self._queues[k]))
                self._queues[victim].popleft()
                self.dropped[victim] += 1
                if self._on_drop is not None:
                    self._on_drop(victim)
                self._n -= 1
                if not self._queues[victim]:
                    del self._queues[victim]
            q = self._queues.get(key)
            if q is None:
                q = self._queues[key] = deque()
            q.append(item)
            self._n += 1
            self._cv.notify()

    put = put_nowait

    def _pop(self):
        key, q = next(iter(self._queues.items()))
        item = q.popleft()
        self._n -= 1
        if q:
            self._queues.move_to_end(key)     # round-robin: this key waits for every other one
        else:
            del self._queues[key]
        return item

    def get(self, block: bool = True, timeout: float | None = None):
        import queue

        with self._cv:
            if not self._n:
                if not block:
                    raise queue.Empty
                deadline = None if timeout is None else time.monotonic() + timeout
                while not self._n:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        raise queue.Empty
                    self._cv.wait(left)
            return self._pop()

    def get_nowait(self):
        return self.get(block=False)

    def get_many(self, max_items: int, timeout: float | None = None) -> list:
        """Up to ``max_items`` items in ``get``'s round-robin order, under one lock (after waiting up to
        ``timeout`` for the first; [] when none came): the same items a loop of ``get`` /
        ``get_nowait`` would take, without a lock round per item."""
        with self._cv:
            if not self._n:
                deadline = None if timeout is None else time.monotonic() + timeout
                while not self._n:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return []
                    self._cv.wait(left)
            out = []
            while self._n and len(out) < max_items:
                out.append(self._pop())
            return out

    def qsize(self) -> int:
        return self._n

    def empty(self) -> bool:
        return self._n == 0

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())


_HAS_HEADER: dict = {}     # message class -> has a lps.v1.Header


class RecorderCore:
    """The recorder's work per message, without zenoh (also what ``lps bench`` times).

    ``record(key, type_name, payload, log_ns)`` -> None when recorded, else the reason
    (``"decimated"``, ``"oversize"``, ``"decode"``, ``"unknown_type"``).
    """

    def __init__(self, recorder, policy: RecordPolicy, queue_size: int = 256, foxglove=None):
        self.recorder = recorder
        self.policy = policy
        self.seq = SequenceTracker(queue_size=queue_size)
        self.last_error = ""
        self.foxglove = foxglove          # a lps.recording.foxglove.FoxgloveDeriver, or None
        self.foxglove_errors = 0

    def record(self, key: str, type_name: str | None, payload, log_ns: int | None) -> str | None:
        """``payload``: the bytes, or a zenoh ``ZBytes`` (copied out only when it is recorded: the policy
        decides from its length, so a decimated raw frame is never copied)."""
        why = self.policy.admit(key, len(payload))
        if why is not None:         # not a loss on the way: the gap it leaves is ours
            self.seq.note_local_drop(key)
            return why
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            payload = payload.to_bytes()
        cls = message_class(type_name) if type_name else None
        if cls is None:
            self.last_error = f"{key}: encoding names no known protobuf type ({type_name!r}); not recorded"
            return "unknown_type"
        try:  # a payload that does not parse as its declared type would poison the file for every reader
            msg = cls.FromString(payload)
        except Exception as exc:
            self.last_error = f"{key}: {len(payload)} bytes do not decode as {type_name} ({exc}); not recorded"
            return "decode"
        has = _HAS_HEADER.get(cls)
        if has is None:
            has = _HAS_HEADER[cls] = "header" in cls.DESCRIPTOR.fields_by_name
        if has:
            h = msg.header
            self.seq.observe(key, h.source, h.epoch, h.topic_seq, time.monotonic())
        if not self.recorder.write(key, type_name, payload, log_ns):
            self.last_error = f"{key}: unknown message type {type_name}; not recorded"
            return "unknown_type"
        if self.foxglove is not None:
            try:
                derived = self.foxglove.derive(key, msg, log_ns or time.time_ns())
            except Exception as exc:    # a view for other tools must never cost the recording itself
                self.foxglove_errors += 1
                self.last_error = f"{key}: foxglove channels not derived: {type(exc).__name__}: {exc}"
                derived = ()
            for topic, m in derived:
                self.recorder.write_message(topic, m, log_ns)
        return None
