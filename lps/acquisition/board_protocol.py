"""Wire format of the acquisition board (STM32F469 receiver, section 3.1.2) and its streaming decoder.

After each sync pulse the board sends the three acquired channels ``[v_sum, v_LR, v_BT]`` and the gains
used to capture them over USB (section 3.1.2: "when the acquired signals are transmitted via the USB, the
value of the gain used in the capture of those signals is also transmitted"). One frame, all fields
little-endian (full table in ``docs/serial_protocols.md``)::

    off   size  field
    0     4     sync word A5 5A C3 3C
    4     1     version (1)
    5     1     flags: bit0 sync pulse, bits 1..3 saturated v_sum / v_LR / v_BT
    6     1     n_channels (3)
    7     1     sample format (1 = int16 ADC codes)
    8     4     frame_seq u32 (wraps; SerialReceiver unwraps it)
    12    8     acq_time_ns u64, board clock at the sync pulse
    20    8     sample_rate_hz f64
    28    4     n_samples u32 (per channel)
    32    12    gains f32 x3 (linear gain of each channel's AGC stage)
    44    4     adc_offset f32 (code of 0 V)
    48    4     adc_full_scale f32 (4000 in the thesis)
    52    4     codes_per_volt f32
    56    2     header check: CRC-16/CCITT-FALSE (binascii.crc_hqx, init 0xFFFF) of bytes 4..55
    58    6n    samples int16, channel-major: v_sum[0..n), v_LR[0..n), v_BT[0..n)
    58+6n 4     CRC-32 (zlib.crc32) of bytes 4 .. 58+6n (header, header check and samples)

The header check lets the decoder reject a corrupted length at once instead of waiting for megabytes of
a frame that never comes; the CRC-32 guards the samples. A 12-bit ADC code never has a byte above 0x0F in
its high byte, and every sync byte is above 0x0F, so the sync word cannot appear inside valid samples.
"""

from __future__ import annotations

import binascii
import math
import struct
import zlib

import numpy as np

from lps.acquisition.frame import MAX_SAMPLES, RawFrameData
from lps.errors import LpsError

SYNC = b"\xa5\x5a\xc3\x3c"
VERSION = 1
N_CHANNELS = 3
FORMAT_INT16 = 1
FLAG_SYNC = 0x01
FLAG_SATURATED_SHIFT = 1          # bits 1..3: saturated[0..2]

_HEADER = struct.Struct("<BBBBIQdI3ffff")   # bytes 4..55
_HCRC = struct.Struct("<H")
_CRC = struct.Struct("<I")
HEADER_END = len(SYNC) + _HEADER.size     # 56: where the header check starts
PAYLOAD_START = HEADER_END + _HCRC.size   # 58: first sample byte
OVERHEAD_BYTES = PAYLOAD_START + _CRC.size  # 62 bytes around the samples
DEFAULT_MAX_SAMPLES = 1 << 20             # 4.2 s at 250 kHz: a thesis frame is 11,510 .. 125,000 samples


class FrameEncodeError(LpsError):
    """A RawFrameData cannot be put on the board's wire format."""


def frame_size(n_samples: int) -> int:
    """Bytes of one frame holding ``n_samples`` per channel.

    >>> frame_size(11510)
    69122
    """
    return OVERHEAD_BYTES + N_CHANNELS * 2 * int(n_samples)


def _crc16(data) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(frame: RawFrameData) -> bytes:
    """One wire frame for ``frame`` (the board's side of the link).

    Gains, offset, full scale and codes-per-volt travel as float32 (the board's own precision);
    ``frame_seq`` travels modulo 2**32. ``receiver_id``, ``source_kind`` and ``cell_version`` are host-side
    fields and are not sent.

    >>> import numpy as np
    >>> f = RawFrameData("rx0", 7, 123, np.zeros((3, 4), np.int16), np.ones(3))
    >>> len(encode_frame(f)) == frame_size(4)
    True
    """
    samples = np.asarray(frame.samples)
    if samples.ndim != 2 or samples.shape[0] != N_CHANNELS:
        raise FrameEncodeError(f"encode_frame: samples must be (3, n) [v_sum, v_LR, v_BT], got {samples.shape}")
    if samples.dtype.kind not in "iu":
        raise FrameEncodeError(f"encode_frame: the board sends int16 ADC codes, got {samples.dtype} samples")
    n = samples.shape[1]
    if not 0 < n <= MAX_SAMPLES:
        raise FrameEncodeError(f"encode_frame: n_samples {n} outside 1..{MAX_SAMPLES}")
    if samples.dtype != np.int16 and (samples.min() < -32768 or samples.max() > 32767):
        raise FrameEncodeError("encode_frame: samples do not fit int16")
    gains = np.asarray(frame.gains, dtype=float).reshape(-1)
    if gains.size != N_CHANNELS or not np.all(np.isfinite(gains) & (gains > 0)):
        raise FrameEncodeError(f"encode_frame: gains must be 3 positive finite values, got {gains.tolist()}")
    if not (math.isfinite(frame.sample_rate_hz) and frame.sample_rate_hz > 0):
        raise FrameEncodeError(f"encode_frame: sample_rate_hz {frame.sample_rate_hz} is not a positive rate")
    if not 0 <= int(frame.acq_time_ns) < 1 << 64:
        raise FrameEncodeError(f"encode_frame: acq_time_ns {frame.acq_time_ns} does not fit u64")
    flags = FLAG_SYNC if frame.sync else 0
    sat = np.asarray(frame.saturated, dtype=bool).reshape(-1)
    for k in range(min(N_CHANNELS, sat.size)):
        if sat[k]:
            flags |= 1 << (FLAG_SATURATED_SHIFT + k)
    header = _HEADER.pack(VERSION, flags, N_CHANNELS, FORMAT_INT16, int(frame.frame_seq) & 0xFFFFFFFF,
                          int(frame.acq_time_ns), float(frame.sample_rate_hz), n, *gains.tolist(),
                          float(frame.adc_offset), float(frame.adc_full_scale), float(frame.codes_per_volt))
    body = header + _HCRC.pack(_crc16(header)) + np.ascontiguousarray(samples, dtype="<i2").tobytes()
    return SYNC + body + _CRC.pack(zlib.crc32(body))


class FrameDecoder:
    """Streaming decoder: bytes in any chunking → whole, checked frames.

    Resynchronises after corrupt or missing bytes by scanning for the next sync word. A frame is
    yielded only when both its header check and its CRC-32 match; everything else is dropped and
    counted:

    * ``header_errors`` — header check mismatch (a false or damaged sync / header),
    * ``crc_errors`` — header fine, CRC-32 of the frame wrong (damaged or missing sample bytes),
    * ``oversize`` — checked header announcing more than ``max_samples`` samples (rejected before any
      allocation), ``invalid`` — checked header or frame with impossible content (version, channels,
      gains),
    * ``resyncs`` — times alignment was lost and bytes skipped, ``bytes_discarded`` — bytes not part of
      a yielded frame, ``frames`` — frames yielded.

    After a rejected frame the decoder rescans from the byte after its sync word, so a good frame that
    starts inside the damaged one (bytes were dropped) is still found.

    >>> import numpy as np
    >>> f = RawFrameData("rx0", 1, 0, np.full((3, 5), 2000, np.int16), np.ones(3))
    >>> wire = b"junk" + encode_frame(f)
    >>> dec = FrameDecoder("rx0")
    >>> [g.frame_seq for g in dec.feed(wire[:30]) + dec.feed(wire[30:])], dec.resyncs, dec.bytes_discarded
    ([1], 1, 4)
    """

    COUNTERS = ("frames", "crc_errors", "header_errors", "oversize", "invalid", "resyncs", "bytes_discarded")

    def __init__(self, receiver_id: str = "", max_samples: int = DEFAULT_MAX_SAMPLES,
                 source_kind: str = "serial", cell_version: int = 0):
        if not 0 < max_samples <= MAX_SAMPLES:
            raise FrameEncodeError(f"FrameDecoder: max_samples {max_samples} outside 1..{MAX_SAMPLES}")
        self.receiver_id = receiver_id
        self.max_samples = int(max_samples)
        self.source_kind = source_kind
        self.cell_version = cell_version
        self._buf = bytearray()
        self._need: int | None = None       # total length of the frame whose checked header is at buf[0]
        self._header: tuple | None = None
        self._lost = False                  # inside a run of discarded bytes
        for name in self.COUNTERS:
            setattr(self, name, 0)

    def stats(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.COUNTERS}

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget a partial frame (the link was lost); the bytes count as discarded."""
        if self._buf:
            self._discard(len(self._buf))
        self._need = None
        self._header = None
        self._lost = False

    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        del self._buf[:n]
        self.bytes_discarded += n
        if not self._lost:
            self.resyncs += 1
            self._lost = True

    def _reject(self, counter: str) -> None:
        setattr(self, counter, getattr(self, counter) + 1)
        self._need = None
        self._header = None
        self._discard(1)                    # rescan from the byte after this sync word

    def feed(self, data: bytes) -> list[RawFrameData]:
        """Append ``data`` and return every frame completed by it, in order."""
        buf = self._buf
        buf += data
        out: list[RawFrameData] = []
        while True:
            if self._need is None:
                i = buf.find(SYNC)
                if i < 0:
                    keep = next((k for k in (3, 2, 1) if buf.endswith(SYNC[:k])), 0)
                    self._discard(len(buf) - keep)
                    return out
                self._discard(i)
                if len(buf) < PAYLOAD_START:
                    return out
                hdr = bytes(buf[len(SYNC):HEADER_END])
                if _HCRC.unpack_from(buf, HEADER_END)[0] != _crc16(hdr):
                    self._reject("header_errors")
                    continue
                fields = _HEADER.unpack(hdr)
                version, _flags, n_ch, fmt, _seq, _t, _fs, n = fields[:8]
                if version != VERSION or n_ch != N_CHANNELS or fmt != FORMAT_INT16:
                    self._reject("invalid")
                    continue
                if not 0 < n <= self.max_samples:
                    self._reject("oversize")
                    continue
                self._header = fields
                self._need = frame_size(n)
            if len(buf) < self._need:
                return out
            end = self._need - _CRC.size
            with memoryview(buf) as view:   # released before buf is resized
                crc = zlib.crc32(view[len(SYNC):end])
            if _CRC.unpack_from(buf, end)[0] != crc:
                self._reject("crc_errors")
                continue
            frame = self._build(self._header, buf, end)
            if frame is None:
                self._reject("invalid")
                continue
            del buf[:self._need]
            self._need = None
            self._header = None
            self._lost = False
            self.frames += 1
            out.append(frame)

    def _build(self, fields: tuple, buf: bytearray, end: int) -> RawFrameData | None:
        _v, flags, _n_ch, _fmt, seq, t_ns, fs, n, g0, g1, g2, offset, full_scale, cpv = fields
        gains = np.array([g0, g1, g2], dtype=float)
        if not (np.all(np.isfinite(gains) & (gains > 0)) and math.isfinite(fs) and fs > 0
                and math.isfinite(cpv) and cpv > 0 and math.isfinite(offset) and math.isfinite(full_scale)):
            return None
        with memoryview(buf) as view:       # copy out, so buf can be resized afterwards
            wire = np.frombuffer(view, dtype="<i2", count=N_CHANNELS * n, offset=PAYLOAD_START)
            samples = wire.astype(np.int16).reshape(N_CHANNELS, n)
            del wire
        saturated = np.array([bool(flags >> (FLAG_SATURATED_SHIFT + k) & 1) for k in range(N_CHANNELS)])
        return RawFrameData(
            receiver_id=self.receiver_id, frame_seq=seq, acq_time_ns=t_ns, samples=samples, gains=gains,
            sample_rate_hz=fs, adc_offset=offset, adc_full_scale=full_scale, codes_per_volt=cpv,
            sync=bool(flags & FLAG_SYNC), source_kind=self.source_kind, cell_version=self.cell_version,
            saturated=saturated)
