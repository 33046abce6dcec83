"""Recorder: every bus message into MCAP, byte for byte, with its protobuf schema.

Subscribes to ``lps/v1/**``; the message type comes from the zenoh encoding
(``application/protobuf;<name>``). Configuration: the ``[recorder]`` table
(:class:`lps.recording.policy.RecorderOptions`: ``dir``, ``prefix``, ``rotate_mb``, ``rotate_s``,
``chunk_kb``, ``compression``, ``raw_frames``, ``max_message_kb``, ``flush_s``, ``queue_size``,
``foxglove``, ``foxglove_trail``) or ``LPS_RECORD_DIR``; default output ``recordings/``.

Self-describing files (:mod:`lps.recording.meta`): every file starts with the ``lps`` metadata record
(version, git revision, command line, host, start time) and the deployment TOML and the files it names
as attachments. With ``foxglove = true`` (default) the recorder also writes Foxglove channels derived
from what it records (:mod:`lps.recording.foxglove`: receiver frames, the scene, covariances, logs),
so Foxglove and rerun's own MCAP import show the scene; counted as ``foxglove`` (errors: ``foxglove``).

Crash safety and fleets: chunks are written by size and at the latest ``flush_s`` after their first
message (a SIGKILL loses about that much; ``lps recover`` makes the cut file indexed again); raw frames
at the configured rate (``raw_frames``), everything else whole; a message above ``max_message_kb`` is
refused and counted; the intake is one queue per topic taken round-robin
(:class:`lps.recording.policy.FairQueue`), so one flooding topic loses its own messages, not the others'.
Counters in ``ServiceStatus``: ``error_counts`` ``dropped`` and ``oversize`` (and ``dropped:<topic>``,
``oversize:<topic>`` for the worst topics), ``missed`` / ``seq_anomaly`` from the recorded headers
(:mod:`lps.bus.sequence`); gauges ``messages``, ``files``, ``decimated``, ``queue``.
"""

from __future__ import annotations

import os
import time

from lps.bus import keys
from lps.bus.service import _STOP, Service, service_main
from lps.config import REPO_ROOT
from lps.msg import type_from_encoding
from lps.recording.foxglove import FoxgloveDeriver
from lps.recording.meta import METADATA_NAME, deployment_attachments, recording_metadata
from lps.recording.policy import FairQueue, RecorderCore, RecorderOptions, RecordPolicy
from lps.recording.writer import McapRecorder

TOP_TOPICS = 8          # per-topic drop counters reported in ServiceStatus (the worst ones)
_TYPES: dict[str, str | None] = {}   # zenoh encoding -> message type name


def _key_of(item) -> str:
    return "" if item is _STOP else str(item[0].key_expr)


class RecorderService(Service):
    """Record every bus message to MCAP."""

    name = "recorder"
    tick_period_s = 0.1          # time-based chunk flush between messages

    def setup(self) -> None:
        opts = RecorderOptions.from_table(self.deployment.table("recorder"), str(self.deployment.path))
        # Subscribe first: services started beside the recorder (the viewer) publish while the rest is
        # built (git revision, attachments, the foxglove deriver); their first messages wait in the queue.
        self.core = None
        self._early_drops: list[str] = []
        self._fair = FairQueue(opts.queue_size, _key_of, on_drop=self._note_drop)
        self._queue = self._fair          # the loop takes from the fair queue
        # Raw zenoh subscription: the recorder keeps bytes as they are.
        self._subs.append(self.session.declare_subscriber(keys.ALL, self._enqueue_raw))
        directory = os.environ.get("LPS_RECORD_DIR") or opts.dir
        directory = self.deployment.resolve(directory) if directory else REPO_ROOT / "recordings"
        recorder = McapRecorder(
            directory, prefix=opts.prefix or self.deployment.name,
            rotate_bytes=int(opts.rotate_mb * 1e6) if opts.rotate_mb else None, rotate_s=opts.rotate_s,
            chunk_size=int(opts.chunk_kb * 1024), compression=opts.compression, flush_s=opts.flush_s,
            metadata={METADATA_NAME: recording_metadata(self.deployment)},
            attachments=deployment_attachments(self.deployment))
        deriver = FoxgloveDeriver(room_m=self._room(), trail=opts.foxglove_trail,
                                   trail_rate_hz=opts.foxglove_trail_rate_hz,
                                   pose_rate_hz=opts.foxglove_rate_hz) if opts.foxglove else None
        self.core = RecorderCore(recorder, RecordPolicy(opts.raw_every, int(opts.max_message_kb * 1024)),
                                 queue_size=opts.queue_size, foxglove=deriver)
        self.recorder = recorder
        for key in self._early_drops:
            self.core.seq.note_local_drop(key)

    def _note_drop(self, key: str) -> None:
        if self.core is None:
            self._early_drops.append(key)
        else:
            self.core.seq.note_local_drop(key)

    def _room(self):
        """The simulated room (the first receiver's ``room`` table, else the simulator's default) for
        a simulated deployment; None for hardware (the scene then boxes the beacons)."""
        if self.deployment.table("acquisition").get("source", "sim") != "sim":
            return None
        from lps.world.room import Room

        for rt in self.deployment.table("receivers").values():
            if isinstance(rt, dict) and isinstance(rt.get("room"), dict):
                try:
                    room = Room.from_dict(rt["room"])
                except Exception:
                    return None
                return room.low_m, room.high_m
        return Room().low_m, Room().high_m

    def _enqueue_raw(self, sample) -> None:
        self._fair.put_nowait((sample, None, None))

    TAKE_MAX = 256                # items per wake-up of a batch-taking loop (status and ticks stay regular)

    def _take(self, timeout_s: float) -> list:
        """Up to ``TAKE_MAX`` items ``(sample, None, None)`` from the fair queue, in its round-robin order
        (after waiting up to ``timeout_s`` for the first), ``_STOP`` last when the service stops. A loop that
        takes ``self._queue.get`` one at a time gets the same queue through ``self._queue``."""
        out = self._fair.get_many(self.TAKE_MAX, timeout=max(0.0, timeout_s))
        if self._stop.is_set() and not (out and out[-1] is _STOP):
            out.append(_STOP)
        return out

    HEARTBEAT_EVERY = 64          # items between two status checks within one wake-up

    def _dispatch_all(self, items: list) -> bool:
        """The recorder's own loop body over :meth:`_take`'s items (the shell's generic one builds and
        unpacks a five-field item per message and checks the status clock at each: a tenth of the
        recorder's loop at fleet rates); False at ``_STOP``."""
        dispatch = self._dispatch
        for i, item in enumerate(items):
            if item is _STOP:
                return False
            if not i % self.HEARTBEAT_EVERY:
                self.heartbeat()
            dispatch(item[0], None, None)
        return True

    def tick(self, now_s: float) -> None:
        self.recorder.flush_if_due()
        self._update_counters()

    def _update_counters(self) -> None:
        pol, fair = self.core.policy, self._fair
        self.errors["dropped"] = fair.total_dropped
        self.errors["oversize"] = sum(pol.oversize.values())
        for prefix, counts in (("dropped", fair.dropped), ("oversize", pol.oversize)):
            for key, n in sorted(counts.items(), key=lambda kv: -kv[1])[:TOP_TOPICS]:
                self.errors[f"{prefix}:{key}"] = n
        if self.core.seq.missed:
            self.errors["missed"] = self.core.seq.missed
        if self.core.seq.anomalies:
            self.errors["seq_anomaly"] = self.core.seq.anomalies
        if self.core.foxglove is not None:
            self.gauges["foxglove"] = self.core.foxglove.derived
            if self.core.foxglove_errors:
                self.errors["foxglove"] = self.core.foxglove_errors
        self.gauges["decimated"] = sum(pol.decimated.values())
        self.gauges["queue"] = fair.qsize()
        self.gauges["messages"] = self.recorder.messages
        if self.recorder.path is not None:
            self.gauges["files"] = len(self.recorder.files)

    def _dispatch(self, sample, _cls, _handler) -> None:
        self.received += 1
        key = str(sample.key_expr)
        ts = sample.timestamp
        log_ns = None
        if ts is not None:
            try:
                log_ns = int(ts.get_time().timestamp() * 1e9)
            except Exception:
                log_ns = None
        enc = str(sample.encoding)
        type_name = _TYPES.get(enc)
        if type_name is None:
            type_name = type_from_encoding(enc)
            if len(_TYPES) < 1024:          # bounded: made-up encodings cannot grow it
                _TYPES[enc] = type_name
        # the payload as zenoh holds it: the core copies it out only when it records it (not a decimated raw frame)
        why = self.core.record(key, type_name, sample.payload, log_ns)
        if why is None:
            self.published += 1
        elif why in ("decode", "unknown_type"):
            self.count_error("decode", self.core.last_error)
        elif why == "oversize" and self.core.policy.oversize[key] == 1:
            self.event(f"{key}: a message above max_message_kb was refused (counted as oversize:{key})")

    def teardown(self) -> None:
        # drain what is still queued (bounded: a flood must not hold the stop)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                item = self._fair.get_nowait()
            except Exception:
                break
            if item is not _STOP:
                self._dispatch(*item)
        self._update_counters()
        self.recorder.close()
        if self.recorder.files:
            extra = ""
            if self.errors.get("dropped") or self.errors.get("oversize"):
                extra = f" (dropped {self.errors['dropped']}, oversize {self.errors['oversize']})"
            self.event(f"recorded {self.recorder.messages} messages to {self.recorder.path}{extra}")


def main(argv=None) -> int:
    return service_main(RecorderService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
