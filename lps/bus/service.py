"""The one service shell: a plain event loop around a pure core.

A service subclass declares, in :meth:`Service.setup`, what it subscribes to (with the expected
message type and a handler), what it publishes, its queryables and an optional periodic ``tick``.
The shell does everything else: the zenoh session, the liveliness token (health), decoding with
clear errors, per-kind error counters, loss detection from ``topic_seq`` gaps, a 1 Hz
``ServiceStatus``, ``Event`` messages for status changes, and a clean stop on SIGINT/SIGTERM.

Handlers run one at a time on the main thread (zenoh callbacks only enqueue), so cores need no
locks. A handler that raises never stops the service: the error is logged, counted and published.

Queueing (bounded latency). The loop takes every waiting sample at once (one wake-up, one lock, for
the whole backlog) and decodes each once. A **real-time** subscription (``realtime=True``: raw frames,
peaks, image points) keeps at most ``[deployment] realtime_depth`` samples (default 2) waiting per key,
i.e. per receiver: when a newer frame of a receiver arrives and that many are already waiting, the
oldest is dropped and counted (``ServiceStatus.late_dropped``, and an ``Event`` at the first drop and
then at most every 5 s): a stage that falls behind skips frames instead of queueing them for seconds.
Other subscriptions (configuration, commands) are never dropped below ``queue_size``. A ``batch``
handler gets every decoded message of one wake-up in one call (``handler(list[(msg, received)])``),
so a core can vectorise across the frames and receivers that were waiting.

Receivers. A stage process serves many receivers (:meth:`Service.serve_receivers`): the one whose id
is its instance (one process per receiver), or, for a replica instance (``main``, ``r0``, ``r1``, …),
those that rendezvous hashing over the live replicas of the stage gives it (:mod:`lps.bus.replicas`).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections import defaultdict, deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh
from google.protobuf.message import Message

from lps.bus import keys
from lps.bus.sequence import SequenceTracker
from lps.bus.session import open_service_session
from lps.bus.typed import Received, TypedPublisher, decode_sample
from lps.config import Deployment, load_deployment, take
from lps.errors import DecodeError, LpsError
from lps.msg import encoding_of, pb

log = logging.getLogger("lps.service")

Handler = Callable[[Message, Received], None]

_STOP = object()
_CALL = object()          # a control item: call handler() on the loop
_STAGE_OUTPUTS = {pb.RawFrame, pb.CorrelationPeaks, pb.ImagePoints, pb.Fix}   # frame outputs whose latency is kept
_LAT_MIN_MS = 0.1                        # output latency histogram: log bins from 0.1 ms ...
_LAT_BINS_PER_E = 1.0 / math.log(1.005)  # ... 0.5 % wide ...
_LAT_NBINS = int(math.log(1e8 / _LAT_MIN_MS) * _LAT_BINS_PER_E) + 1   # ... up to 10^5 s (3 700 bins)
class LatencyHistogram:
    """Latencies in 0.5 % wide log bins from 0.1 ms to 10⁵ s: constant memory, O(1) per value, p50 / p99
    within 0.25 % (a bin's centre)."""

    def __init__(self):
        self.counts = np.zeros(_LAT_NBINS, dtype=np.int64)

    def add_ns(self, d_ns: int) -> None:
        d_ms = d_ns * 1e-6
        i = int(math.log(d_ms / _LAT_MIN_MS) * _LAT_BINS_PER_E) if d_ms > _LAT_MIN_MS else 0
        self.counts[min(i, _LAT_NBINS - 1)] += 1

    def percentiles_ms(self) -> tuple[float, float, int] | None:
        """(p50, p99, count), None when empty."""
        n = int(self.counts.sum())
        if n == 0:
            return None
        c = np.cumsum(self.counts)

        def centre(q):
            return _LAT_MIN_MS * math.exp((float(np.searchsorted(c, q * n)) + 0.5) / _LAT_BINS_PER_E)

        return centre(0.5), centre(0.99), n


_HAS_HEADER: dict = {}    # message class -> has a lps.v1.Header (looked up once per class)
EVENT_EVERY_S = 5.0       # at most one "falling behind" Event per this many seconds


class _QueueView:
    """``put_nowait((sample, msg_cls, handler))`` onto the loop, for a subclass that declares its own zenoh
    subscriber (the recorder); the loop hands the item to ``Service._dispatch``."""

    def __init__(self, service: "Service"):
        self._svc = service

    def put_nowait(self, item) -> None:
        svc = self._svc
        with svc._cv:
            if len(svc._fifo) >= svc.queue_size:
                raise queue.Full
            svc._fifo.append([item[0], item[1], item[2], True, False])
            svc._cv.notify()


class Service:
    """Base class of every service process. Subclasses set ``name`` and override ``setup``."""

    name = "service"
    tick_period_s: float | None = None   # call tick() this often, when set
    status_period_s = 1.0
    queue_size = 256                      # samples waiting for the loop; older ones are dropped first

    def __init__(self, deployment: Deployment, instance: str = "main", session: zenoh.Session | None = None):
        self.deployment = deployment
        self.instance = keys.check_id("instance", instance)
        self.source = f"{self.name}/{self.instance}"
        self.session = session
        self._own_session = session is None
        self._cv = threading.Condition(threading.Lock())
        self._fifo: deque = deque()                 # items [sample, msg_cls, handler, live, batch]
        self._waiting: dict[str, deque] = {}        # real-time key -> its waiting items, oldest first
        self.realtime_depth = take(deployment.table("deployment"), "realtime_depth", int, 2, where="deployment")
        if self.realtime_depth < 1:
            from lps.errors import ConfigError

            raise ConfigError("deployment.realtime_depth", f"must be at least 1, got {self.realtime_depth}")
        self.gather_s = take(deployment.table("deployment"), "gather_ms", float, 0.0, where="deployment") / 1e3
        if not 0.0 <= self.gather_s <= 0.1:
            from lps.errors import ConfigError

            raise ConfigError("deployment.gather_ms", f"must be within 0-100 ms, got {self.gather_s * 1e3:g}")
        self._tick_keys = 0     # the most real-time keys one gathered wake-up has held (a sync tick's receivers)
        self.late_dropped = 0
        self._late_reported = 0
        self._late_reported_at = -1e9
        self._late_by_key: dict[str, int] = defaultdict(int)
        self.frames_in = 0      # real-time samples received (taken or dropped)
        self.frames_out = 0     # frames fully processed (set by the service)
        self.batches = 0
        self._lat_hist = LatencyHistogram()        # output latency (output_latency_ms)
        self._transport_hist = LatencyHistogram()  # real-time inputs: publisher's stamp -> arrival here
        self._wait_hist = LatencyHistogram()       # real-time inputs: arrival -> handler start (the queue)
        self.assigned: list[str] = []
        self._replicas = None
        self._pubs: dict[str, TypedPublisher] = {}
        self._queue = _QueueView(self)
        self._local_drops: dict[str, int] = defaultdict(int)
        self._subs: list = []
        self._queryables: list = []
        self._publishers: list[TypedPublisher] = []
        self._stop = threading.Event()
        self.started = time.monotonic()
        self.received = 0
        self.published = 0
        self.errors: dict[str, int] = defaultdict(int)
        self.last_error = ""
        self.gauges: dict[str, float] = {}
        self._seq = SequenceTracker(queue_size=self.queue_size)
        self._status_pub: TypedPublisher | None = None
        self._event_pub: TypedPublisher | None = None
        self._token = None

    # ---- what subclasses use -------------------------------------------------------------------
    @classmethod
    def default_instance(cls, deployment: Deployment) -> str:
        """Instance id when ``--instance`` is not given (receiver services: the first receiver)."""
        return "main"

    def setup(self) -> None:
        """Declare subscriptions, publishers and queryables. Override."""

    def tick(self, now_s: float) -> None:
        """Periodic work (e.g. producing frames). Override when ``tick_period_s`` is set."""

    def teardown(self) -> None:
        """Release resources (files, devices). Override when needed."""

    def subscribe(self, key: str, msg_cls: type[Message] | None, handler, *, realtime: bool = False,
                  batch: bool = False):
        """Call ``handler(msg, received)`` on the loop for each message on ``key`` of type ``msg_cls``
        (``None``: any registered type); returns the subscriber (``unsubscribe`` takes it back).

        ``realtime``: at most ``realtime_depth`` samples wait per key, older ones are dropped and
        counted as ``late_dropped``. ``batch``: ``handler(list[(msg, received)])`` once per wake-up
        with every message of this subscription that was waiting, in arrival order.
        """

        def on_sample(sample: zenoh.Sample, _cls=msg_cls, _h=handler, _rt=realtime, _b=batch) -> None:
            item = [sample, _cls, _h, True, _b, time.time_ns() if _rt else 0]   # [5]: arrival of a real-time sample
            with self._cv:
                if _rt:
                    self.frames_in += 1
                    k = str(sample.key_expr)
                    w = self._waiting.get(k)
                    if w is None:
                        w = self._waiting[k] = deque()
                    w.append(item)
                    while len(w) > self.realtime_depth:   # latest-frame semantics: skip the oldest
                        w.popleft()[3] = False
                        self.late_dropped += 1
                        self._late_by_key[k] += 1
                        self._note_local_drop(k)
                self._fifo.append(item)
                if len(self._fifo) > self.queue_size:    # first forget the frames already skipped (dead items)
                    self._fifo = deque(it for it in self._fifo if it[3])
                if len(self._fifo) > self.queue_size:    # keep the newest: drop the oldest waiting sample
                    old = self._fifo.popleft()
                    if old[3] and old[0] is not _CALL and old[0] is not _STOP:
                        old[3] = False
                        self.errors["queue_overflow"] += 1
                        self._note_local_drop(str(old[0].key_expr))
                    elif not old[3]:
                        pass
                    else:                                 # never lose a control item
                        self._fifo.appendleft(old)
                self._cv.notify()

        sub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        return sub

    def _note_local_drop(self, key: str) -> None:
        """A sample of ``key`` this process dropped itself (its topic_seq gap is not a loss on the bus)."""
        seq = getattr(self, "_seq", None)
        if seq is not None and hasattr(seq, "note_local_drop"):
            seq.note_local_drop(key)
        else:
            self._local_drops[key] += 1

    def unsubscribe(self, sub) -> None:
        try:
            self._subs.remove(sub)
        except ValueError:
            pass
        try:
            sub.undeclare()
        except Exception:
            pass

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn()`` on the loop (from any thread), in order with the samples."""
        with self._cv:
            self._fifo.append([_CALL, None, fn, True, False])
            self._cv.notify()

    def pub_for(self, key: str, msg_cls: type[Message]) -> TypedPublisher:
        """The publisher of ``key`` (declared at first use, then kept: topic_seq stays contiguous)."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.publisher(key, msg_cls)
        return pub

    # ---- receivers served by this process --------------------------------------------------------
    def serve_receivers(self, assign: Callable[[str], None], release: Callable[[str], None],
                        every: bool = False) -> None:
        """Serve receivers: ``assign(rx)`` when this process takes one (subscribe, build its state),
        ``release(rx)`` when it hands one over. An instance named after a receiver serves that one
        receiver; any other instance is a replica of the stage and serves the receivers of the
        deployment that rendezvous hashing over the live replicas gives it, following the replicas'
        liveliness tokens (lps.bus.replicas). ``every``: serve every receiver (a pose group,
        ``[deployment] pose_groups``: its methods of every receiver)."""
        self._assign, self._release = assign, release
        receivers = self.deployment.receivers
        if every:
            self._set_assigned(list(receivers))
            return
        if self.instance in receivers or not receivers:
            self._set_assigned([self.instance] if self.instance in receivers else [])
            return
        from lps.bus.replicas import ReplicaSet

        rx_ids = set(receivers)
        self._replicas = ReplicaSet(self.session, self.name, self.instance,
                                    lambda live: self.call_soon(lambda: self._reassign(live)),
                                    exclude=lambda inst: inst in rx_ids)
        self._reassign(self._replicas.live)

    def _reassign(self, live) -> None:
        from lps.bus.replicas import owner

        live = self._replicas.live if self._replicas is not None else live   # the newest view
        mine = [rx for rx in self.deployment.receivers if owner(rx, live) == self.instance]
        if mine != self.assigned:
            gone = [rx for rx in self.assigned if rx not in mine]
            new = [rx for rx in mine if rx not in self.assigned]
            self._set_assigned(mine)
            self.event(f"replicas {sorted(live)}: serving {len(mine)} receivers"
                       + (f", took {', '.join(new)}" if new else "") + (f", handed over {', '.join(gone)}" if gone else ""))

    def _set_assigned(self, mine: list[str]) -> None:
        for rx in [r for r in self.assigned if r not in mine]:
            self._release(rx)
        for rx in [r for r in mine if r not in self.assigned]:
            self._assign(rx)
        self.assigned = list(mine)
        self.gauges["receivers"] = float(len(mine))

    def publisher(self, key: str, msg_cls: type[Message]) -> TypedPublisher:
        pub = TypedPublisher(self.session, key, msg_cls, self.source)
        self._publishers.append(pub)
        return pub

    def publish(self, pub: TypedPublisher, msg: Message) -> None:
        pub.put(msg)
        self.published += 1
        if pub.msg_cls in _STAGE_OUTPUTS:       # a stage's frame output: its latency since acquisition
            d = msg.header.stamp_ns - msg.frame.acq_time_ns
            if msg.frame.acq_time_ns and d >= 0:
                self._lat_hist.add_ns(d)

    def output_latency_ms(self) -> tuple[float, float, int] | None:
        """p50, p99 (ms) and count of this process' frame outputs' latency (``header.stamp_ns −
        frame.acq_time_ns`` of its RawFrame / CorrelationPeaks / ImagePoints / Fix messages) over the run,
        from a histogram of 0.5 % wide bins from 0.1 ms to 10⁵ s (a bin's centre is within 0.25 % of any
        latency in it); None before the first."""
        return self._lat_hist.percentiles_ms()

    def queryable(self, key: str, answer: Callable[[zenoh.Query], Message | None]):
        """Answer queries on ``key`` with the message ``answer(query)`` returns (None: no reply)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                msg = answer(query)
                if msg is not None:
                    query.reply(query.key_expr, msg.SerializeToString(), encoding=zenoh.Encoding(encoding_of(msg)))
            except Exception as exc:  # a bad query must not kill the queryable
                self.count_error("query", f"{key}: {exc}")

        q = self.session.declare_queryable(key, on_query)
        self._queryables.append(q)
        return q

    def request(self, key: str, msg_cls: type[Message], timeout_s: float = 5.0, retry_s: float = 0.2) -> Message | None:
        """Ask a queryable for one message, retrying until ``timeout_s``; None if nobody answered."""
        deadline = time.monotonic() + timeout_s
        while not self._stop.is_set():
            for reply in self.session.get(key, timeout=min(2.0, max(0.1, deadline - time.monotonic()))):
                if reply.ok is None:
                    continue
                try:
                    return decode_sample(reply.ok, msg_cls).msg
                except DecodeError as exc:
                    self.count_error("decode", str(exc))
            if time.monotonic() >= deadline:
                return None
            time.sleep(retry_s)
        return None

    def event(self, text: str, level: int = pb.EVENT_INFO) -> None:
        """A status change worth a line in the viewer's log (and this process' log)."""
        log.log({pb.EVENT_INFO: logging.INFO, pb.EVENT_WARNING: logging.WARNING}.get(level, logging.ERROR),
                "%s: %s", self.source, text)
        if self._event_pub is not None:
            msg = pb.Event(source=self.source, level=level, text=text)
            try:
                self._event_pub.put(msg)
            except Exception:
                pass

    def count_error(self, kind: str, text: str) -> None:
        self.errors[kind] += 1
        self.last_error = f"{kind}: {text}"
        log.warning("%s: %s error: %s", self.source, kind, text)

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._fifo.append([_STOP, None, None, True, False])
            self._cv.notify()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ---- the loop ------------------------------------------------------------------------------
    def _take(self, timeout_s: float) -> list:
        """Every waiting item (after waiting up to ``timeout_s`` for the first)."""
        with self._cv:
            if not self._fifo:
                self._cv.wait(timeout_s)
            if self.gather_s > 0.0 and any(w for w in self._waiting.values()):   # real-time inputs only
                self._gather()
            items = list(self._fifo)
            self._fifo.clear()
            for w in self._waiting.values():
                w.clear()
        return items

    def _gather(self) -> None:
        """Linger (lock held by the caller, released while waiting) up to ``gather_s`` after the first item,
        until every real-time key of a sync tick is waiting: the receivers' frames of one sync come as a
        burst, and one wake-up for the whole burst lets a batch core vectorise over all of them (a stage's
        fixed cost per call is paid once per tick instead of once per frame). The tick's size is learnt: the
        most distinct keys one gathered wake-up has held. Control items end the wait at once."""
        end = time.monotonic() + self.gather_s
        while True:
            waiting = sum(1 for w in self._waiting.values() if w)
            if self._tick_keys and waiting >= self._tick_keys:
                break
            if any(it[0] is _STOP or it[0] is _CALL for it in self._fifo):
                break
            rest = end - time.monotonic()
            if rest <= 0.0:
                break
            self._cv.wait(rest)
        self._tick_keys = max(self._tick_keys, sum(1 for w in self._waiting.values() if w))

    def _decode(self, sample: zenoh.Sample, msg_cls) -> Received | None:
        self.received += 1
        try:
            rec = decode_sample(sample, msg_cls)
        except DecodeError as exc:
            self.count_error("decode", str(exc))
            return None
        self._check_sequence(rec)
        return rec

    def _guarded(self, what: str, fn, *args) -> None:
        try:
            fn(*args)
        except LpsError as exc:
            self.count_error("invalid", f"{what}: {exc}")
        except Exception as exc:  # a core bug: log it fully, count it, keep serving
            self.count_error("core", f"{what}: {type(exc).__name__}: {exc}")
            log.error("%s: handler failed on %s\n%s", self.source, what, traceback.format_exc())

    def _dispatch(self, sample: zenoh.Sample, msg_cls, handler: Handler) -> None:
        rec = self._decode(sample, msg_cls)
        if rec is not None:
            self._guarded(rec.key, handler, rec.msg, rec)

    def _dispatch_all(self, items: list) -> bool:
        """Handle one wake-up's items in arrival order; batch handlers once, at their first item's
        place. Returns False when a stop item was among them."""
        batches: dict = {}
        order: list = []
        arrivals: dict = {}
        for item in items:
            sample, msg_cls, handler, live, batch = item[:5]
            if sample is _STOP:
                return False
            if not live:
                continue
            self.heartbeat()
            if sample is _CALL:
                self._guarded("call", handler)
            elif batch:
                rec = self._decode(sample, msg_cls)
                if rec is None:
                    continue
                if handler not in batches:
                    batches[handler] = []
                    arrivals[handler] = []
                    order.append(handler)
                batches[handler].append((rec.msg, rec))
                if len(item) > 5 and item[5]:
                    self._note_transport(rec, item[5])
                    arrivals[handler].append(item[5])
            else:
                if len(item) > 5 and item[5]:
                    rec = self._decode(sample, msg_cls)
                    if rec is not None:
                        self._note_transport(rec, item[5])
                        self._wait_hist.add_ns(max(0, time.time_ns() - item[5]))
                        self._guarded(rec.key, handler, rec.msg, rec)
                else:
                    self._dispatch(sample, msg_cls, handler)
        for handler in order:
            now = time.time_ns()
            for t in arrivals[handler]:
                self._wait_hist.add_ns(max(0, now - t))
            self._guarded(f"batch of {len(batches[handler])}", handler, batches[handler])
        if order:
            self.batches += 1
        return True

    def _note_transport(self, rec: Received, arrival_ns: int) -> None:
        """Publisher's stamp -> arrival in this process (the bus' share of a hop) of a real-time input."""
        h = getattr(rec.msg, "header", None)
        if h is not None and h.stamp_ns and arrival_ns >= h.stamp_ns:
            self._transport_hist.add_ns(arrival_ns - h.stamp_ns)

    def _report_late(self) -> None:
        """An Event when frames were dropped for lateness (the first time, then every 5 s at most)."""
        now = time.monotonic()
        if self.late_dropped > self._late_reported and now - self._late_reported_at >= EVENT_EVERY_S:
            with self._cv:
                worst = sorted(self._late_by_key.items(), key=lambda kv: -kv[1])[:3]
            n = self.late_dropped - self._late_reported
            self.event(f"falling behind: dropped {n} late frames (total {self.late_dropped}; most on "
                       + ", ".join(f"{k} x{v}" for k, v in worst) + ")", pb.EVENT_WARNING)
            self._late_reported, self._late_reported_at = self.late_dropped, now

    def _check_sequence(self, rec: Received) -> None:
        """Losses from ``topic_seq`` gaps, bounded (lps.bus.sequence): a jump beyond the bound is one
        ``seq_anomaly``, not a loss; what this process dropped itself is ``queue_overflow`` only."""
        has = _HAS_HEADER.get(type(rec.msg))
        if has is None:
            has = _HAS_HEADER[type(rec.msg)] = "header" in rec.msg.DESCRIPTOR.fields_by_name
        if not has:
            return
        h = rec.msg.header
        missed, anomaly = self._seq.observe(rec.key, h.source, h.epoch, h.topic_seq, time.monotonic())
        if missed:
            self.errors["missed"] += missed
        if anomaly:
            self.errors["seq_anomaly"] += 1

    def heartbeat(self) -> None:
        """Publish the status when it is due: the loop does between wake-ups; a handler working through a
        long batch calls it between items, so a watchdog on the status never takes it for hung."""
        now = time.monotonic()
        if now >= getattr(self, "_next_status", 0.0) and self._status_pub is not None:
            self._publish_status()
            self._next_status = now + self.status_period_s

    def _publish_status(self) -> None:
        msg = pb.ServiceStatus(service=self.name, instance=self.instance, pid=os.getpid(),
                               uptime_s=time.monotonic() - self.started, received=self.received,
                               published=self.published, errors=sum(self.errors.values()),
                               last_error=self.last_error, late_dropped=self.late_dropped)
        self.gauges.update(frames_in=self.frames_in, frames_out=self.frames_out, batches=self.batches)
        lat = self.output_latency_ms()
        if lat is not None:
            self.gauges.update(latency_p50_ms=lat[0], latency_p99_ms=lat[1], latency_n=lat[2])
        for name, hist in (("transport", self._transport_hist), ("queue_wait", self._wait_hist)):
            q = hist.percentiles_ms()
            if q is not None:
                self.gauges[f"{name}_p50_ms"], self.gauges[f"{name}_p99_ms"] = q[0], q[1]
        for k, v in self.errors.items():
            msg.error_counts[k] = v
        for k, v in self.gauges.items():
            msg.gauges[k] = float(v)
        try:
            self._status_pub.put(msg)
        except Exception as exc:
            log.warning("%s: cannot publish status: %s", self.source, exc)

    def open(self) -> None:
        if self.session is None:
            self.session = open_service_session(self.deployment, self.name, self.instance)  # own identity
        self._status_pub = TypedPublisher(self.session, keys.status(self.name, self.instance), pb.ServiceStatus, self.source)
        self._event_pub = TypedPublisher(self.session, keys.events(self.name, self.instance), pb.Event, self.source)
        # A recorder already on the bus must get this service's first status and event: give the
        # routes a moment to form (returns at once when they exist; costs up to 2 s when nobody listens).
        self._status_pub.wait_for_subscribers(2.0)
        self.setup()
        # The token goes last: who waits for it may rely on the subscriptions above existing.
        self._token = self.session.liveliness().declare_token(keys.alive(self.name, self.instance))

    def close(self) -> None:
        try:
            self.teardown()
        finally:
            if self._replicas is not None:
                self._replicas.close()
            for obj in [*self._subs, *self._queryables]:
                try:
                    obj.undeclare()
                except Exception:
                    pass
            if self._token is not None:
                try:
                    self._token.undeclare()
                except Exception:
                    pass
            if self._own_session and self.session is not None:
                try:
                    self.session.close()
                except Exception:
                    pass

    def run(self) -> int:
        """Open, loop until stopped, close. Returns the process exit code."""
        self.open()
        self.event(f"started (pid {os.getpid()})")
        self._next_status = time.monotonic()
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                self.heartbeat()
                next_status = self._next_status
                if self.tick_period_s is not None and now >= next_tick:
                    try:
                        self.tick(now)
                    except LpsError as exc:
                        self.count_error("tick", str(exc))
                    except Exception as exc:
                        self.count_error("core", f"tick: {type(exc).__name__}: {exc}")
                        log.error("%s: tick failed\n%s", self.source, traceback.format_exc())
                    next_tick = max(next_tick + self.tick_period_s, time.monotonic() - self.tick_period_s)
                deadline = min(next_status, next_tick if self.tick_period_s is not None else next_status)
                items = self._take(max(0.0, deadline - time.monotonic()))
                if items and not self._dispatch_all(items):
                    break
                self._report_late()
        finally:
            self._publish_status()
            self.event("stopping")
            self.close()
        return 0


# Signals within this window of the first are one request: the kernel sends the parent-death signal
# once per thread of the child that holds it, so one SIGKILLed launcher arrives as several SIGTERMs.
REPEAT_WINDOW_S = 0.2
STOP_GRACE_S = 10.0   # a service still running this long after SIGTERM exits hard (a busy handler)


def install_signal_handlers(service: Service, grace_s: float = STOP_GRACE_S) -> None:
    """SIGINT/SIGTERM stop the loop cleanly; a second signal, or ``grace_s`` without the loop ending (a
    handler busy in a long computation), ends the process at once (``os._exit``): SIGTERM always works."""
    state = {"n": 0, "first": 0.0}

    def hard_exit(signum: int) -> None:
        log.error("%s: still running %.0f s after signal %d; exiting now", service.source, grace_s, signum)
        os._exit(128 + signum)

    def handler(signum, _frame):
        now = time.monotonic()
        if state["n"] and now - state["first"] < REPEAT_WINDOW_S:
            return   # the same request delivered again (a parent-death signal reaches every thread)
        state["n"] += 1
        if state["n"] > 1:
            os._exit(128 + signum)
        state["first"] = now
        service.stop()
        timer = threading.Timer(grace_s, hard_exit, args=(signum,))
        timer.daemon = True
        timer.start()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def service_main(cls: type[Service], argv: list[str] | None = None) -> int:
    """Entry point of ``lps service NAME``: parse args, load the deployment, run the loop."""
    p = argparse.ArgumentParser(prog=f"lps service {cls.name}", description=(cls.__doc__ or "").strip().splitlines()[0]
                                if cls.__doc__ else None)
    p.add_argument("--config", help="deployment TOML (default deploy/default.toml)")
    p.add_argument("--instance", default=None, help="instance id (receiver id, cell id, or 'main')")
    p.add_argument("--log-level", default=os.environ.get("LPS_LOG_LEVEL", "INFO"))
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format=f"%(asctime)s {cls.name}[%(process)d] %(levelname)s %(message)s")
    try:
        dep = load_deployment(args.config)
        svc = cls(dep, args.instance or cls.default_instance(dep))
    except LpsError as exc:
        print(f"lps service {cls.name}: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers(svc)
    import faulthandler

    faulthandler.register(signal.SIGUSR1, all_threads=True)   # `kill -USR1 PID`: every thread's stack in the log
    prof_dir = os.environ.get("LPS_PROFILE_DIR")   # a cProfile of the service loop's thread, written at exit
    prof = None
    if prof_dir:
        import cProfile

        prof = cProfile.Profile(time.thread_time)   # CPU of this thread (wall time would count the load)
        prof.enable()
    try:
        return svc.run()
    except LpsError as exc:
        print(f"lps service {cls.name}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if prof is not None:
            prof.disable()
            Path(prof_dir).mkdir(parents=True, exist_ok=True)
            prof.dump_stats(str(Path(prof_dir) / f"{cls.name}-{svc.instance}.prof"))

