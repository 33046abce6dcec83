"""Bounds on every decoded bus message, checked before any work is done with it.

One message must not buy unbounded work: a CellConfig with 1000 beacons would make the correlation
service build a 1000-code bank (minutes, gigabytes). :func:`check` walks a decoded message (only
its set fields; counts are read with ``len`` before anything is iterated) and raises
:class:`LimitError` naming the field, its size and the limit. ``decode_sample`` calls it for every
sample, ``CellConfig.from_proto`` for every configuration, whatever path it came by.

The limits follow from the system, not from one run:

- ``MAX_CODES`` / ``MAX_BEACONS``: the largest code family of :mod:`lps.codes` (Kasami, 4095 chips,
  64 codes); a cell's beacons need separable codes, so no cell has more beacons than that.
- ``MAX_CODE_LENGTH``: the longest code of any family (4095 chips).
- ``MAX_SAMPLES_PER_CHANNEL``: a frame holds one code period; the longest code at 64 samples per
  chip is 262,080 samples — 2^20 leaves a factor 4 of room.
- ``MAX_CHANNELS``: the QADA front end has 3 outputs (4 quadrants raw): 8.
- ids (beacon, receiver, method, source...) at most 128 characters; free text (reasons, events,
  errors, notes) at most 4096; maps (status counters, gauges) at most 256 entries; payloads at most
  1 MiB, raw frames and traces at most 2 bytes × ``MAX_CHANNELS`` × ``MAX_SAMPLES_PER_CHANNEL`` (16 MiB).
"""

from __future__ import annotations

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from lps.errors import DecodeError

MAX_CODES = 64
MAX_BEACONS = 64
MAX_CODE_LENGTH = 4095
MAX_SAMPLES_PER_CHANNEL = 1 << 20
MAX_CHANNELS = 8
MAX_ID_CHARS = 128
MAX_TEXT_CHARS = 4096
MAX_MAP_ENTRIES = 256
MAX_REPEATED = 4096             # any other repeated field
MAX_PAYLOAD_BYTES = 1 << 20
MAX_BULK_BYTES = 2 * MAX_CHANNELS * MAX_SAMPLES_PER_CHANNEL

# (message full name, field) -> limit; fields not listed get the defaults by kind
_FIELDS: dict[tuple[str, str], int] = {
    ("lps.v1.CellConfig", "beacons"): MAX_BEACONS,
    ("lps.v1.CellConfig", "codes"): MAX_CODES,
    ("lps.v1.Code", "chips"): MAX_CODE_LENGTH,
    ("lps.v1.RawFrame", "gains"): MAX_CHANNELS,
    ("lps.v1.RawFrame", "samples"): MAX_BULK_BYTES,
    ("lps.v1.GroundTruth", "image_points"): MAX_BEACONS,
    ("lps.v1.CorrelationPeaks", "peaks"): MAX_BEACONS,
    ("lps.v1.CorrelationTraces", "beacon_ids"): MAX_BEACONS,
    ("lps.v1.CorrelationTraces", "s"): MAX_BULK_BYTES,
    ("lps.v1.CorrelationTraces", "r"): MAX_BULK_BYTES,
    ("lps.v1.CorrelationTraces", "t"): MAX_BULK_BYTES,
    ("lps.v1.ImagePoints", "points"): MAX_BEACONS,
    ("lps.v1.Fix", "covariance"): 36,
    ("lps.v1.Fix", "beacons_used"): MAX_BEACONS,
    ("lps.v1.FusedFix", "covariance"): 9,
}
_TEXT_FIELDS = {"reason", "text", "last_error", "note", "description"}
_BULK_TYPES = {"lps.v1.RawFrame", "lps.v1.CorrelationTraces"}
# integer fields that size work to come (checked as values)
_SIZES: dict[tuple[str, str], int] = {
    ("lps.v1.RawFrame", "n_samples"): MAX_SAMPLES_PER_CHANNEL,
    ("lps.v1.RawFrame", "n_channels"): MAX_CHANNELS,
    ("lps.v1.CellConfig", "code_length"): MAX_CODE_LENGTH,
}


class LimitError(DecodeError):
    """A decoded message exceeds a bound of :mod:`lps.bus.limits`."""


def max_payload_bytes(type_name: str) -> int:
    return MAX_BULK_BYTES + MAX_PAYLOAD_BYTES if type_name in _BULK_TYPES else MAX_PAYLOAD_BYTES


def _limit(msg_name: str, fd: FieldDescriptor) -> int:
    lim = _FIELDS.get((msg_name, fd.name))
    if lim is not None:
        return lim
    if fd.type == FieldDescriptor.TYPE_MESSAGE and fd.message_type.GetOptions().map_entry:
        return MAX_MAP_ENTRIES
    if fd.is_repeated:
        return MAX_REPEATED
    if fd.type == FieldDescriptor.TYPE_STRING:
        return MAX_TEXT_CHARS if fd.name in _TEXT_FIELDS else MAX_ID_CHARS
    if fd.type == FieldDescriptor.TYPE_BYTES:
        return MAX_PAYLOAD_BYTES
    return 0


def _plan(desc) -> tuple:
    """The checks of one message type, compiled once: ``(op, field name, limit, sub-plan)`` for the fields
    that can exceed a bound (repeated fields, maps, strings, bytes, sizing integers, and messages
    whose own plan is not empty). Scalars without a bound are left out: nothing to do for them."""
    plan = _PLANS.get(desc)
    if plan is not None:
        return plan
    _PLANS[desc] = ()                 # a recursive type: its inner occurrences see an empty plan first
    name = desc.full_name
    ops = []
    # Each op carries ``thr``: the payload size (bytes) at or below which it cannot fail — a string has at
    # most as many characters as the payload bytes, a repeated field or map at most as many entries — so a
    # small message skips the op without reading the field.
    for fd in desc.fields:
        lim = _limit(name, fd)
        is_msg = fd.type == FieldDescriptor.TYPE_MESSAGE
        if is_msg and fd.message_type.GetOptions().map_entry:
            ops.append(("len", fd.name, lim, (), lim))
        elif fd.is_repeated:
            if is_msg:
                sub = _plan(fd.message_type)
                ops.append(("rep_msg", fd.name, lim, sub, min([lim, *(o[4] for o in sub)])))
            elif fd.type == FieldDescriptor.TYPE_STRING:
                smax = MAX_TEXT_CHARS if fd.name in _TEXT_FIELDS else MAX_ID_CHARS
                ops.append(("rep_str", fd.name, lim, smax, min(lim, smax)))
            else:
                ops.append(("len", fd.name, lim, (), lim))
        elif is_msg:
            sub = _plan(fd.message_type)
            if fd.message_type.full_name == name:
                ops.append(("msg", fd.name, 0, fd.message_type, -1))
            elif sub:
                ops.append(("msg", fd.name, 0, fd.message_type, min(o[4] for o in sub)))
        elif fd.type == FieldDescriptor.TYPE_STRING:
            ops.append(("str", fd.name, lim, (), lim))
        elif fd.type == FieldDescriptor.TYPE_BYTES:
            ops.append(("bytes", fd.name, lim, (), lim))
        elif (name, fd.name) in _SIZES:
            ops.append(("size", fd.name, _SIZES[(name, fd.name)], (), -1))
    plan = _PLANS[desc] = tuple(ops)
    return plan


_PLANS: dict = {}


class _Exceeded(Exception):
    """Raised inside :func:`_run` with the path below the level that catches it (built only on failure)."""

    def __init__(self, path: str, text: str):
        self.path, self.text = path, text


def check(msg: Message, where: str = "", n_bytes: int | None = None) -> Message:
    """Raise :class:`LimitError` if ``msg`` (recursively) exceeds a limit; return it otherwise.

    The fields to look at are compiled once per message type (:func:`_plan`): a message costs a few
    attribute reads, not a walk over every set field (about 2-10 µs instead of 15-400 µs). ``n_bytes``:
    its serialized size when known (``decode_sample`` passes the payload's), else ``ByteSize()``; fields
    that cannot exceed their limit within that many bytes are not read."""
    n = msg.ByteSize() if n_bytes is None else int(n_bytes)
    try:
        _run(msg, _plan(msg.DESCRIPTOR), n)
    except _Exceeded as exc:
        raise LimitError(f"{where or msg.DESCRIPTOR.name}{exc.path} {exc.text}") from None
    return msg


def _run(msg: Message, plan: tuple, n: int) -> None:
    for op, fname, lim, sub, thr in plan:
        if n <= thr:
            continue
        value = getattr(msg, fname)
        if op == "str" or op == "bytes":
            if len(value) > lim:
                unit = "characters" if op == "str" else "bytes"
                raise _Exceeded(f".{fname}", f"has {len(value)} {unit}, more than the limit {lim} (lps.bus.limits)")
        elif op == "size":
            if not 0 <= value <= lim:
                raise _Exceeded(f".{fname}", f"= {value} is outside [0, {lim}] (lps.bus.limits)")
        elif op == "msg":
            if msg.HasField(fname):
                try:
                    _run(value, _plan(sub), n)
                except _Exceeded as exc:
                    exc.path = f".{fname}{exc.path}"
                    raise
        else:
            k = len(value)
            if k > lim:
                raise _Exceeded(f".{fname}", f"has {k} entries, more than the limit {lim} (lps.bus.limits)")
            if op == "rep_msg" and sub:
                for i, item in enumerate(value):
                    try:
                        _run(item, sub, n)
                    except _Exceeded as exc:
                        exc.path = f".{fname}[{i}]{exc.path}"
                        raise
            elif op == "rep_str":
                for i, s in enumerate(value):
                    if len(s) > sub:
                        raise _Exceeded(f".{fname}[{i}]", f"has {len(s)} characters, more than the limit {sub}")
