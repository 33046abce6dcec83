"""Typed publish/subscribe over zenoh: protobuf payloads, the message type in the encoding.

A publisher stamps each message's ``header`` (``topic_seq`` contiguous per key and epoch, publish
time, source) and puts the serialized bytes with encoding ``application/protobuf;<full name>``.
A subscriber checks the encoding and the size before decoding and reports what was wrong.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import zenoh
from google.protobuf.message import DecodeError as PbDecodeError
from google.protobuf.message import Message

from lps.bus import limits
from lps.errors import DecodeError
from lps.msg import encoding_of, message_class, type_from_encoding

MAX_PAYLOAD_BYTES = 64 << 20  # 64 MiB: larger is an absurd message for this system


class TypedPublisher:
    """Publish messages of one type on one key."""

    def __init__(self, session: zenoh.Session, key: str, msg_cls: type[Message], source: str,
                 epoch_ns: int | None = None):
        self.key = key
        self.msg_cls = msg_cls
        self.source = source
        self.encoding = encoding_of(msg_cls)
        self.epoch_ns = epoch_ns if epoch_ns is not None else time.time_ns()
        self.seq = 0
        self._has_header = "header" in msg_cls.DESCRIPTOR.fields_by_name
        self._zenc = zenoh.Encoding(self.encoding)     # built once, not per message
        # BLOCK rather than zenoh's default DROP: under a burst nothing is lost (subscribers here only
        # enqueue in their callbacks, so a slow consumer cannot stall the publisher through zenoh).
        self._pub = session.declare_publisher(key, encoding=self._zenc,
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def has_subscribers(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait until some subscriber matches (so the first messages are not lost at start-up)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.has_subscribers():
                return True
            time.sleep(0.01)
        return self.has_subscribers()

    def stamp(self, msg: Message) -> Message:
        if type(msg) is not self.msg_cls and not isinstance(msg, self.msg_cls):
            raise TypeError(f"{self.key} carries {self.msg_cls.DESCRIPTOR.full_name}, "
                            f"not {msg.DESCRIPTOR.full_name}")
        if self._has_header:
            h = msg.header
            h.topic_seq = self.seq
            h.stamp_ns = time.time_ns()
            h.source = self.source
            h.epoch = self.epoch_ns
        self.seq += 1
        return msg

    def put(self, msg: Message) -> bytes:
        payload = self.stamp(msg).SerializeToString()
        self._pub.put(payload)          # the publisher's declared encoding (self._zenc) goes with it
        return payload

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:
            pass


@dataclass
class Received:
    key: str
    msg: Message
    payload: bytes
    encoding: str


_ENCODINGS: dict[str, tuple] = {}    # encoding -> (type name, registered class or None, payload bound)


def decode_sample(sample: zenoh.Sample, expected: type[Message] | None) -> Received:
    """Decode a sample; raise DecodeError saying what was wrong (type, size, bytes).

    ``expected=None`` accepts any registered protobuf type named by the encoding.
    """
    key = str(sample.key_expr)
    enc = str(sample.encoding)
    payload = sample.payload.to_bytes()
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{key}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    known = _ENCODINGS.get(enc)
    if known is None:
        name = type_from_encoding(enc)
        if name is None:
            raise DecodeError(f"{key}: encoding {enc!r} names no protobuf message type")
        known = (name, message_class(name), limits.max_payload_bytes(name))
        if len(_ENCODINGS) < 1024:      # bounded: a stream of made-up encodings cannot grow it
            _ENCODINGS[enc] = known
    name, registered, max_bytes = known
    if len(payload) > max_bytes:
        raise limits.LimitError(f"{key}: {name} of {len(payload)} bytes exceeds {max_bytes} "
                                "(lps.bus.limits)")
    if expected is not None and name != expected.DESCRIPTOR.full_name:
        raise DecodeError(f"{key}: message type {name}, expected {expected.DESCRIPTOR.full_name}")
    cls = expected or registered
    if cls is None:
        raise DecodeError(f"{key}: unknown message type {name}")
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (PbDecodeError, RuntimeError, ValueError) as exc:
        raise DecodeError(f"{key}: {len(payload)} bytes do not decode as {name}: {exc}") from exc
    try:
        limits.check(msg, n_bytes=len(payload))   # bounded work: sizes checked before any handler sees the message
    except limits.LimitError as exc:
        raise limits.LimitError(f"{key}: {exc}") from None
    return Received(key, msg, payload, enc)
