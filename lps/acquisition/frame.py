"""Raw acquisition frames: the three QADA channels of one acquisition, with what undoes the front end.

Channel order is ``[v_sum, v_LR, v_BT]`` (section 4.2). Samples are ADC codes; volts at the
front-end input are ``(code - adc_offset) / (codes_per_volt * gain)`` per channel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lps.errors import DecodeError
from lps.msg import pb

CHANNELS = ("v_sum", "v_LR", "v_BT")
_DTYPES = {pb.SAMPLE_INT16: np.dtype("<i2"), pb.SAMPLE_FLOAT32: np.dtype("<f4")}
MAX_SAMPLES = 1 << 22  # 4 Mi samples per channel: anything larger is an absurd frame


@dataclass
class RawFrameData:
    receiver_id: str
    frame_seq: int
    acq_time_ns: int
    samples: np.ndarray                 # (3, n) int16 codes (or float32 volts for float frames)
    gains: np.ndarray                   # (3,) AGC gain per channel
    sample_rate_hz: float = 250_000.0
    adc_offset: float = 2000.0
    adc_full_scale: float = 4000.0
    codes_per_volt: float = 1000.0
    sync: bool = True
    source_kind: str = "sim"
    cell_version: int = 0
    saturated: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=bool))
    clipped_samples: np.ndarray | None = None   # (3,) samples at the rails per channel; None: count the codes

    def volts(self) -> np.ndarray:
        """(3, n) float32 input volts with each channel's AGC gain undone."""
        x = self.samples.astype(np.float32)
        if self.samples.dtype.kind == "f":
            return x / np.asarray(self.gains, dtype=np.float32)[:, None]
        scale = np.float32(self.codes_per_volt) * np.asarray(self.gains, dtype=np.float32)[:, None]
        return (x - np.float32(self.adc_offset)) / scale

    def saturation(self) -> np.ndarray:
        """(3,) bool: a channel touched 0 or the full-scale code."""
        if self.samples.dtype.kind == "f":
            return np.zeros(3, dtype=bool)
        return (self.samples.max(axis=1) >= self.adc_full_scale) | (self.samples.min(axis=1) <= 0)

    def clipped_counts(self) -> np.ndarray:
        """(3,) int64: samples per channel at the rails (code 0 or ``adc_full_scale``).

        The producer's count (``clipped_samples``, e.g. the front end's) when it sent one, else counted
        from the codes (float frames: zeros)."""
        if self.clipped_samples is not None:
            return np.asarray(self.clipped_samples, dtype=np.int64).reshape(3)
        if self.samples.dtype.kind == "f":
            return np.zeros(3, dtype=np.int64)
        return ((self.samples >= self.adc_full_scale) | (self.samples <= 0)).sum(axis=1).astype(np.int64)

    def to_proto(self, msg: pb.RawFrame | None = None) -> pb.RawFrame:
        msg = msg or pb.RawFrame()
        msg.frame.receiver_id = self.receiver_id
        msg.frame.frame_seq = int(self.frame_seq)
        msg.frame.acq_time_ns = int(self.acq_time_ns)
        kind = self.samples.dtype.kind
        msg.dtype = pb.SAMPLE_FLOAT32 if kind == "f" else pb.SAMPLE_INT16
        arr = np.ascontiguousarray(self.samples, dtype=_DTYPES[msg.dtype])
        msg.n_channels, msg.n_samples = arr.shape
        msg.sample_rate_hz = float(self.sample_rate_hz)
        del msg.gains[:]
        msg.gains.extend(float(g) for g in self.gains)
        msg.adc_offset = float(self.adc_offset)
        msg.adc_full_scale = float(self.adc_full_scale)
        msg.codes_per_volt = float(self.codes_per_volt)
        msg.sync = bool(self.sync)
        msg.samples = arr.tobytes()
        msg.source_kind = self.source_kind
        msg.cell_version = int(self.cell_version)
        del msg.clipped_samples[:]
        msg.clipped_samples.extend(int(c) for c in self.clipped_counts())
        return msg

    @classmethod
    def from_proto(cls, msg: pb.RawFrame) -> RawFrameData:
        """Decode and check a RawFrame; raise DecodeError naming the field that is wrong."""
        if msg.dtype not in _DTYPES:
            raise DecodeError(f"RawFrame.dtype: unknown sample type {msg.dtype}")
        if msg.n_channels != 3:
            raise DecodeError(f"RawFrame.n_channels: expected 3 ([v_sum, v_LR, v_BT]), got {msg.n_channels}")
        if not 0 < msg.n_samples <= MAX_SAMPLES:
            raise DecodeError(f"RawFrame.n_samples: {msg.n_samples} outside 1..{MAX_SAMPLES}")
        dt = _DTYPES[msg.dtype]
        expected = msg.n_channels * msg.n_samples * dt.itemsize
        if len(msg.samples) != expected:
            raise DecodeError(f"RawFrame.samples: {len(msg.samples)} bytes, expected {expected} "
                              f"for {msg.n_channels} x {msg.n_samples} {dt.name}")
        if len(msg.gains) != 3 or not all(np.isfinite(g) and g > 0 for g in msg.gains):
            raise DecodeError(f"RawFrame.gains: expected 3 positive finite gains, got {list(msg.gains)}")
        if not (np.isfinite(msg.sample_rate_hz) and msg.sample_rate_hz > 0):
            raise DecodeError(f"RawFrame.sample_rate_hz: {msg.sample_rate_hz} is not a positive rate")
        if msg.dtype == pb.SAMPLE_INT16 and not (np.isfinite(msg.codes_per_volt) and msg.codes_per_volt > 0):
            raise DecodeError(f"RawFrame.codes_per_volt: {msg.codes_per_volt} is not positive")
        samples = np.frombuffer(msg.samples, dtype=dt).reshape(msg.n_channels, msg.n_samples)
        if dt.kind == "f" and not np.all(np.isfinite(samples)):
            raise DecodeError("RawFrame.samples: non-finite values in a float frame")
        clipped = None
        if len(msg.clipped_samples):
            if len(msg.clipped_samples) != 3 or max(msg.clipped_samples) > msg.n_samples:
                raise DecodeError(f"RawFrame.clipped_samples: expected 3 counts in 0..n_samples={msg.n_samples}, "
                                  f"got {list(msg.clipped_samples)}")
            clipped = np.array(msg.clipped_samples, dtype=np.int64)
        return cls(
            receiver_id=msg.frame.receiver_id,
            frame_seq=msg.frame.frame_seq,
            acq_time_ns=msg.frame.acq_time_ns,
            samples=samples,
            gains=np.array(msg.gains, dtype=float),
            sample_rate_hz=msg.sample_rate_hz,
            adc_offset=msg.adc_offset,
            adc_full_scale=msg.adc_full_scale,
            codes_per_volt=msg.codes_per_volt,
            sync=msg.sync,
            source_kind=msg.source_kind,
            cell_version=msg.cell_version,
            clipped_samples=clipped,
        )
