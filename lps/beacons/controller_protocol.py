"""Command protocol of a beacon controller (the microcontroller driving the LEDs, section 3.1.1).

A controller (a Blueboard LPC1768 for the visible lamps, one microprocessor per IR beacon in the
thesis) stores each output's code, shift and the common carrier, and starts emitting Eq. 3.1 when a sync
pulse arrives while armed. The host configures it with framed, checksummed request/response packets;
the byte-by-byte definition is in ``docs/serial_protocols.md``. All fields little-endian::

    off   size  field
    0     2     sync B3 4C
    2     1     version (1)
    3     1     type: a command (below), or ACK 0x06 / NAK 0x15 in replies
    4     1     seq: chosen by the host, echoed by the reply
    5     2     payload length N (u16, at most MAX_PAYLOAD)
    7     N     payload
    7+N   2     CRC-16/CCITT-FALSE (binascii.crc_hqx, init 0xFFFF) of bytes 2 .. 7+N

An ACK payload starts with the command it answers; a NAK payload is ``[command, error code, UTF-8 text]``.
Chips travel packed 2 bits each, two's complement (0 → 00, +1 → 01, −1 → 11), four per byte, chip k in
bits 2(k mod 4)..2(k mod 4)+1 of byte k div 4. A code's identity is ``code_crc32(chips)`` — zlib.crc32 of
the chips as int8 bytes — which the controller reports back in STATUS.
"""

from __future__ import annotations

import binascii
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from lps.errors import LpsError

SYNC = b"\xb3\x4c"
VERSION = 1
MAX_CHIPS = 4096
MAX_PAYLOAD = 4 + MAX_CHIPS // 4 + 64      # UPLOAD_CODE of MAX_CHIPS chips, with room to spare
_HEAD = struct.Struct("<BBBH")             # version, type, seq, length (bytes 2..6)
HEADER_BYTES = len(SYNC) + _HEAD.size      # 7
_CRC = struct.Struct("<H")

# Commands
IDENTIFY = 0x01
UPLOAD_CODE = 0x10
SET_SHIFT = 0x11
SET_CARRIER = 0x12
ARM_ON_SYNC = 0x20
DISARM = 0x21
STATUS = 0x30
CLEAR_ERRORS = 0x31
COMMANDS = {IDENTIFY: "IDENTIFY", UPLOAD_CODE: "UPLOAD_CODE", SET_SHIFT: "SET_SHIFT",
            SET_CARRIER: "SET_CARRIER", ARM_ON_SYNC: "ARM_ON_SYNC", DISARM: "DISARM", STATUS: "STATUS",
            CLEAR_ERRORS: "CLEAR_ERRORS"}
# Replies
ACK = 0x06
NAK = 0x15

# NAK error codes
ERR_BAD_CHECKSUM = 1      # the request arrived damaged: safe to resend
ERR_BAD_LENGTH = 2        # payload length impossible for the command
ERR_UNKNOWN_COMMAND = 3
ERR_BAD_ARGUMENT = 4
ERR_NOT_CONFIGURED = 5    # ARM_ON_SYNC without a code or carrier
ERR_BUSY = 6              # configuration change while armed: DISARM first
ERR_BAD_VERSION = 7
ERRORS = {ERR_BAD_CHECKSUM: "BAD_CHECKSUM", ERR_BAD_LENGTH: "BAD_LENGTH",
          ERR_UNKNOWN_COMMAND: "UNKNOWN_COMMAND", ERR_BAD_ARGUMENT: "BAD_ARGUMENT",
          ERR_NOT_CONFIGURED: "NOT_CONFIGURED", ERR_BUSY: "BUSY", ERR_BAD_VERSION: "BAD_VERSION"}

SHAPES = {"square": 0, "sine": 1}          # = lps.v1.CarrierShape
NO_CODE = 0xFF                             # code_index of an output without a code

# Payload layouts
UPLOAD_HEAD = struct.Struct("<BBH")        # channel, code_index, n_chips; then the packed chips
SHIFT = struct.Struct("<BI")               # channel, shift_samples
CARRIER = struct.Struct("<IIHB")           # carrier_hz, sample_rate_hz, periods_per_chip, shape
IDENT = struct.Struct("<BBBH")             # fw_major, fw_minor, n_channels, max_chips; then name (UTF-8)
STATUS_HEAD = struct.Struct("<BIIHBIBIB")  # flags, carrier_hz, sample_rate_hz, N_c, shape, rx_errors,
#                                            last_error, sync_count, n_channels
STATUS_CHANNEL = struct.Struct("<BHII")    # code_index, n_chips, code_crc32, shift_samples
STATUS_ARMED = 0x01
STATUS_CARRIER_SET = 0x02


class ProtocolError(LpsError):
    """Bytes or values that the beacon-controller protocol cannot carry."""


def crc16(data) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def encode_packet(ptype: int, seq: int, payload: bytes = b"") -> bytes:
    """One framed packet.

    >>> encode_packet(STATUS, 1).hex(" ")
    'b3 4c 01 30 01 00 00 84 a0'
    """
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = _HEAD.pack(VERSION, ptype & 0xFF, seq & 0xFF, len(payload)) + bytes(payload)
    return SYNC + body + _CRC.pack(crc16(body))


@dataclass(frozen=True)
class Packet:
    """A parsed packet; ``error`` is 0 for a good one, else the NAK code it deserves."""
    ptype: int
    seq: int
    payload: bytes
    error: int = 0

    @property
    def ok(self) -> bool:
        return self.error == 0


class PacketParser:
    """Streaming parser for either direction; resynchronises on the sync word.

    Damaged packets are returned with ``error`` set (``ERR_BAD_CHECKSUM``, ``ERR_BAD_LENGTH``,
    ``ERR_BAD_VERSION``) so the controller can NAK them; their ``seq`` is as received and may itself be
    damaged. After a damaged packet the parser rescans from the byte after its sync word.

    >>> p = PacketParser()
    >>> [(x.ptype, x.ok) for x in p.feed(b"xx" + encode_packet(STATUS, 3))]
    [(48, True)]
    """

    def __init__(self):
        self._buf = bytearray()
        self.bytes_discarded = 0
        self.bad_packets = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        """Drop a partial packet (the inter-byte timeout of real firmware)."""
        self.bytes_discarded += len(self._buf)
        self._buf.clear()

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self.bytes_discarded += n

    def feed(self, data: bytes) -> list[Packet]:
        buf = self._buf
        buf += data
        out: list[Packet] = []
        while True:
            i = buf.find(SYNC)
            if i < 0:
                self._skip(len(buf) - (1 if buf.endswith(SYNC[:1]) else 0))
                return out
            self._skip(i)
            if len(buf) < HEADER_BYTES:
                return out
            version, ptype, seq, n = _HEAD.unpack_from(buf, len(SYNC))
            if n > MAX_PAYLOAD:
                out.append(Packet(ptype, seq, b"", ERR_BAD_LENGTH))
                self.bad_packets += 1
                self._skip(1)
                continue
            total = HEADER_BYTES + n + _CRC.size
            if len(buf) < total:
                return out
            if _CRC.unpack_from(buf, HEADER_BYTES + n)[0] != crc16(bytes(buf[len(SYNC):HEADER_BYTES + n])):
                out.append(Packet(ptype, seq, b"", ERR_BAD_CHECKSUM))
                self.bad_packets += 1
                self._skip(1)
                continue
            payload = bytes(buf[HEADER_BYTES:HEADER_BYTES + n])
            del buf[:total]
            if version != VERSION:
                out.append(Packet(ptype, seq, payload, ERR_BAD_VERSION))
                self.bad_packets += 1
                continue
            out.append(Packet(ptype, seq, payload))


# -- chips ----------------------------------------------------------------------------------------
def check_chips(chips) -> np.ndarray:
    """``chips`` as a 1-D int8 array in {−1, 0, +1}, or ProtocolError saying what is wrong."""
    arr = np.asarray(chips)
    if arr.ndim != 1 or not 0 < arr.size <= MAX_CHIPS:
        raise ProtocolError(f"code must be 1-D with 1..{MAX_CHIPS} chips, got shape {arr.shape}")
    if not np.all(np.isin(arr, (-1, 0, 1))):
        bad = arr[~np.isin(arr, (-1, 0, 1))][:3]
        raise ProtocolError(f"chips must be -1, 0 or +1, found {bad.tolist()}")
    return arr.astype(np.int8)


def code_crc32(chips) -> int:
    """Identity of a code: zlib.crc32 of its chips as int8 bytes."""
    return zlib.crc32(check_chips(chips).tobytes())


def pack_chips(chips) -> bytes:
    """2 bits per chip, two's complement, four chips a byte, LSB first.

    >>> pack_chips([1, -1, 0, 1, -1]).hex()
    '4d03'
    """
    arr = check_chips(chips)
    codes = (arr & 0b11).astype(np.uint8)              # +1 → 01, −1 → 11, 0 → 00
    padded = np.zeros(-(-arr.size // 4) * 4, dtype=np.uint8)
    padded[:arr.size] = codes
    quads = padded.reshape(-1, 4)
    return (quads[:, 0] | quads[:, 1] << 2 | quads[:, 2] << 4 | quads[:, 3] << 6).astype(np.uint8).tobytes()


def unpack_chips(data: bytes, n_chips: int) -> np.ndarray:
    """Inverse of ``pack_chips``; ProtocolError for the reserved pattern 10 or a short buffer."""
    if len(data) != -(-n_chips // 4):
        raise ProtocolError(f"{n_chips} chips need {-(-n_chips // 4)} bytes, got {len(data)}")
    raw = np.frombuffer(data, dtype=np.uint8)
    codes = np.stack([(raw >> s) & 0b11 for s in (0, 2, 4, 6)], axis=1).reshape(-1)[:n_chips]
    if np.any(codes == 0b10):
        raise ProtocolError("reserved chip pattern 10")
    return np.where(codes == 0b11, -1, codes).astype(np.int8)


# -- typed replies --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerInfo:
    fw_version: tuple[int, int]
    n_channels: int
    max_chips: int
    name: str


@dataclass(frozen=True)
class ChannelStatus:
    channel: int
    code_index: int | None          # None: no code uploaded
    n_chips: int
    code_crc32: int
    shift_samples: int


@dataclass(frozen=True)
class ControllerStatus:
    armed: bool
    carrier_set: bool
    carrier_hz: int
    sample_rate_hz: int
    periods_per_chip: int
    shape: str
    rx_errors: int                  # requests the controller rejected (damaged, bad arguments, ...)
    last_error: int                 # NAK code of the last rejection (0: none)
    sync_count: int                 # sync pulses that started an emission while armed
    channels: tuple[ChannelStatus, ...]

    @property
    def last_error_name(self) -> str:
        return ERRORS.get(self.last_error, "NONE" if self.last_error == 0 else f"ERROR_{self.last_error}")


def encode_status(st: ControllerStatus) -> bytes:
    flags = (STATUS_ARMED if st.armed else 0) | (STATUS_CARRIER_SET if st.carrier_set else 0)
    out = STATUS_HEAD.pack(flags, st.carrier_hz, st.sample_rate_hz, st.periods_per_chip, SHAPES[st.shape],
                           st.rx_errors, st.last_error, st.sync_count, len(st.channels))
    for ch in st.channels:
        out += STATUS_CHANNEL.pack(NO_CODE if ch.code_index is None else ch.code_index, ch.n_chips,
                                   ch.code_crc32, ch.shift_samples)
    return out


def decode_status(payload: bytes) -> ControllerStatus:
    if len(payload) < STATUS_HEAD.size:
        raise ProtocolError(f"STATUS reply of {len(payload)} bytes is shorter than {STATUS_HEAD.size}")
    flags, fc, fs, n_c, shape, rx_err, last, syncs, n_ch = STATUS_HEAD.unpack_from(payload)
    if len(payload) != STATUS_HEAD.size + n_ch * STATUS_CHANNEL.size:
        raise ProtocolError(f"STATUS reply of {len(payload)} bytes does not hold {n_ch} channels")
    names = {v: k for k, v in SHAPES.items()}
    if shape not in names:
        raise ProtocolError(f"STATUS reply: unknown carrier shape {shape}")
    channels = []
    for k in range(n_ch):
        idx, n, crc, shift = STATUS_CHANNEL.unpack_from(payload, STATUS_HEAD.size + k * STATUS_CHANNEL.size)
        channels.append(ChannelStatus(k, None if idx == NO_CODE else idx, n, crc, shift))
    return ControllerStatus(bool(flags & STATUS_ARMED), bool(flags & STATUS_CARRIER_SET), fc, fs, n_c,
                            names[shape], rx_err, last, syncs, tuple(channels))
