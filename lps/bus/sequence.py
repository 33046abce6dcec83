"""Loss accounting from ``header.topic_seq`` that a forged header cannot inflate.

Every publisher numbers its messages per topic (``header.topic_seq``, restarting with a new
``header.epoch``), so a gap between two messages of a (key, source, epoch) stream is a loss. Taken at
face value, one message with ``topic_seq + 10⁹`` adds 10⁹ to the count. A :class:`SequenceTracker`
bounds what a gap may mean:

* **Bound.** Between two messages received ``Δt`` apart on a stream whose publisher has been seen to
  publish at a rate ``r`` (messages per second over the stream's whole life so far: a burst of queued
  messages does not inflate it), at most ``r·Δt`` were published in between; a receiver's queue may
  have dropped up to ``queue_size`` of them on top. The bound is ``queue_size + ⌈2·r·Δt⌉ + 1`` (a factor
  2 for a publisher that speeds up); before the rate is known (the stream's second message) it is
  ``queue_size + 1``.
* **Anomaly.** A gap beyond the bound, or a number going backwards, starts a new epoch of the stream
  (the number is taken as it is from then on) and counts one anomaly, not the gap. The stream's
  previous track is kept: a message that continues either track (within its own bound) goes on with it
  without another count, so one forged message among genuine ones — or a forged numbering interleaved
  with the genuine one — is one anomaly, and the genuine numbering goes on being checked.
* **Local drops.** Messages this process dropped itself (its queue was full) are counted where they
  are dropped (``note_local_drop``); the gap they leave is not counted again as missed.

Pure: no zenoh, no clock of its own (the caller passes ``now_s``).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

__all__ = ["SequenceTracker"]


@dataclass
class _Track:
    first_seq: int
    first_s: float
    last_seq: int
    last_s: float

    def rate_hz(self) -> float | None:
        dt = self.last_s - self.first_s
        n = self.last_seq - self.first_seq
        return n / dt if dt > 0 and n > 0 else None

    def bound(self, now_s: float, queue_size: int) -> int:
        r = self.rate_hz()
        extra = 0 if r is None else math.ceil(2.0 * r * max(0.0, now_s - self.last_s))
        return int(queue_size) + extra + 1


@dataclass
class SequenceTracker:
    """Per-stream sequence checking (module docstring). ``observe`` returns ``(missed, anomaly)``."""

    queue_size: int = 256
    max_streams: int = 4096
    missed: int = 0
    anomalies: int = 0
    local_drops: int = 0

    def __post_init__(self):
        self._streams: dict[tuple, tuple[_Track, _Track | None]] = {}
        self._dropped: dict[str, int] = defaultdict(int)

    def note_local_drop(self, key: str) -> None:
        """This process dropped a message of ``key`` before looking at it (counted here, once)."""
        self._dropped[key] += 1
        self.local_drops += 1

    def observe(self, key: str, source: str, epoch: int, seq: int, now_s: float) -> tuple[int, bool]:
        """Account for message ``seq`` of stream (key, source, epoch) seen at ``now_s``."""
        seq = int(seq)
        local = self._dropped.pop(key, 0)      # drops on this key since its last message: between the two
        sid = (key, source, int(epoch))
        state = self._streams.get(sid)
        if state is None:
            if len(self._streams) >= self.max_streams:   # bounded memory on long runs with many restarts
                self._streams.clear()
            self._streams[sid] = (_Track(seq, now_s, seq, now_s), None)
            return 0, False
        main, old = state
        if 0 <= seq - main.last_seq - 1 <= local:   # the common case: next in order (or the gap is our own drops)
            main.last_seq, main.last_s = seq, now_s
            return 0, False
        for i, tr in enumerate((main, old)):
            if tr is None:
                continue
            gap = seq - tr.last_seq - 1
            remote = max(0, gap - local)
            if gap >= 0 and remote < tr.bound(now_s, self.queue_size):
                tr.last_seq, tr.last_s = seq, now_s
                if i == 1:                      # back on the other track: it becomes the current one
                    self._streams[sid] = (old, main)
                self.missed += remote
                return remote, False
        # beyond the bound or backwards: a new epoch of this stream, one anomaly; keep the old track
        self._streams[sid] = (_Track(seq, now_s, seq, now_s), main)
        self.anomalies += 1
        return 0, True
