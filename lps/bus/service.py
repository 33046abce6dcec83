"""The one service shell: a plain event loop around a pure core.

A service subclass declares, in :meth:`Service.setup`, what it subscribes to (with the expected
message type and a handler), what it publishes, its queryables and an optional periodic ``tick``.
The shell does everything else: the zenoh session, the liveliness token (health), decoding with
clear errors, per-kind error counters, loss detection from ``topic_seq`` gaps, a 1 Hz
``ServiceStatus``, ``Event`` messages for status changes, and a clean stop on SIGINT/SIGTERM.

Handlers run one at a time on the main thread (zenoh callbacks only enqueue), so cores need no
locks. A handler that raises never stops the service: the error is logged, counted and published.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections import defaultdict
from collections.abc import Callable

import zenoh
from google.protobuf.message import Message

from lps.bus import keys
from lps.bus.session import open_service_session
from lps.bus.typed import Received, TypedPublisher, decode_sample
from lps.config import Deployment, load_deployment
from lps.errors import DecodeError, LpsError
from lps.msg import encoding_of, pb

log = logging.getLogger("lps.service")

Handler = Callable[[Message, Received], None]

_STOP = object()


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
        self._queue: queue.Queue = queue.Queue(maxsize=self.queue_size)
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
        self._last_seq: dict[tuple[str, str, int], int] = {}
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

    def subscribe(self, key: str, msg_cls: type[Message] | None, handler: Handler) -> None:
        """Call ``handler(msg, received)`` on the loop for each message on ``key`` of type ``msg_cls``
        (``None``: any registered type)."""

        def on_sample(sample: zenoh.Sample, _cls=msg_cls, _h=handler) -> None:
            item = (sample, _cls, _h)
            try:
                self._queue.put_nowait(item)
            except queue.Full:  # keep the newest: drop the oldest waiting sample and count it
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
                self.errors["queue_overflow"] += 1
                self._queue.put_nowait(item)

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def publisher(self, key: str, msg_cls: type[Message]) -> TypedPublisher:
        pub = TypedPublisher(self.session, key, msg_cls, self.source)
        self._publishers.append(pub)
        return pub

    def publish(self, pub: TypedPublisher, msg: Message) -> None:
        pub.put(msg)
        self.published += 1

    def queryable(self, key: str, answer: Callable[[zenoh.Query], Message | None]) -> None:
        """Answer queries on ``key`` with the message ``answer(query)`` returns (None: no reply)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                msg = answer(query)
                if msg is not None:
                    query.reply(query.key_expr, msg.SerializeToString(), encoding=zenoh.Encoding(encoding_of(msg)))
            except Exception as exc:  # a bad query must not kill the queryable
                self.count_error("query", f"{key}: {exc}")

        self._queryables.append(self.session.declare_queryable(key, on_query))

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
        try:
            self._queue.put_nowait(_STOP)
        except queue.Full:
            pass

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ---- the loop ------------------------------------------------------------------------------
    def _dispatch(self, sample: zenoh.Sample, msg_cls, handler: Handler) -> None:
        self.received += 1
        try:
            rec = decode_sample(sample, msg_cls)
        except DecodeError as exc:
            self.count_error("decode", str(exc))
            return
        self._check_sequence(rec)
        try:
            handler(rec.msg, rec)
        except LpsError as exc:
            self.count_error("invalid", f"{rec.key}: {exc}")
        except Exception as exc:  # a core bug: log it fully, count it, keep serving
            self.count_error("core", f"{rec.key}: {type(exc).__name__}: {exc}")
            log.debug("%s", traceback.format_exc())
            log.error("%s: handler failed on %s\n%s", self.source, rec.key, traceback.format_exc())

    def _check_sequence(self, rec: Received) -> None:
        if "header" not in rec.msg.DESCRIPTOR.fields_by_name:
            return
        h = rec.msg.header
        k = (rec.key, h.source, h.epoch)
        prev = self._last_seq.get(k)
        if prev is not None and h.topic_seq > prev + 1:
            self.errors["missed"] += h.topic_seq - prev - 1
        self._last_seq[k] = h.topic_seq
        if len(self._last_seq) > 4096:  # bounded memory on long runs with many restarts
            self._last_seq.clear()

    def _publish_status(self) -> None:
        msg = pb.ServiceStatus(service=self.name, instance=self.instance, pid=os.getpid(),
                               uptime_s=time.monotonic() - self.started, received=self.received,
                               published=self.published, errors=sum(self.errors.values()),
                               last_error=self.last_error)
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
        next_status = time.monotonic()
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_status:
                    self._publish_status()
                    next_status = now + self.status_period_s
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
                try:
                    item = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    continue
                if item is _STOP:
                    break
                self._dispatch(*item)
        finally:
            self._publish_status()
            self.event("stopping")
            self.close()
        return 0


def install_signal_handlers(service: Service) -> None:
    def handler(signum, _frame):
        service.stop()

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
    try:
        return svc.run()
    except LpsError as exc:
        print(f"lps service {cls.name}: error: {exc}", file=sys.stderr)
        return 2

