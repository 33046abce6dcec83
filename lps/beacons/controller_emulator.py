"""A beacon controller on a pseudo-terminal: answers ``controller_protocol`` like the firmware would.

It keeps the state a controller keeps (per-output code, code index and shift; the common carrier;
armed or not; error counters), NAKs damaged or invalid requests, refuses configuration changes while
armed, and counts emissions when ``sync_pulse()`` is called while armed. Faults for tests:
``corrupt_next(n)`` damages the next ``n`` requests on the line (a byte flipped as they arrive),
``corrupt_rate`` does so at random, and ``hang()`` makes the firmware stop answering. A partial request followed by ``inter_byte_timeout_s`` of silence is
dropped, as UART firmware does.

``lps emulate --device beacon-controller [--link PATH]`` runs one until Ctrl-C.
"""

from __future__ import annotations

import os
import select
import threading
from dataclasses import dataclass

import numpy as np

from lps.acquisition.emulator import EmulatedDevice, PtyDevice
from lps.beacons import controller_protocol as P
from lps.errors import ConfigError


@dataclass
class _Output:
    code_index: int | None = None
    chips: np.ndarray | None = None
    code_crc32: int = 0
    shift_samples: int = 0


class BeaconControllerEmulator(EmulatedDevice):
    """An emulated controller with ``n_channels`` beacon outputs on a pty (``.port`` for pyserial)."""

    FW_VERSION = (1, 0)

    def __init__(self, n_channels: int = 4, link_path: str | None = None, corrupt_rate: float = 0.0,
                 seed: int | None = None, inter_byte_timeout_s: float = 0.05, name: str = "lps-emulated"):
        if not 1 <= n_channels <= 32:
            raise ConfigError("controller.channels", f"must be 1..32, got {n_channels}")
        if not 0.0 <= corrupt_rate <= 1.0:
            raise ConfigError("controller.corrupt", f"probability must be in [0, 1], got {corrupt_rate}")
        self.n_channels = n_channels
        self.name = name
        self.corrupt_rate = corrupt_rate
        self.inter_byte_timeout_s = inter_byte_timeout_s
        self._rng = np.random.default_rng(seed)
        self._pty = PtyDevice(link_path)
        self._parser = P.PacketParser()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._corrupt_next = 0
        self._silent = False
        # controller state
        self.outputs = [_Output() for _ in range(n_channels)]
        self.carrier: tuple[int, int, int, str] | None = None   # (f_c, f_s, N_c, shape)
        self.armed = False
        self.rx_errors = 0
        self.last_error = 0
        self.sync_count = 0
        self.requests = 0
        self.naks_sent = 0

    # -- lifecycle (start, stop, device_path, port: EmulatedDevice) ----------------------------
    thread_name = "beacon-controller-emulator"

    def corrupt_next(self, n: int = 1) -> None:
        """Damage the next ``n`` requests as they arrive (one byte flipped in each)."""
        with self._lock:
            self._corrupt_next += n

    def hang(self, silent: bool = True) -> None:
        """Firmware stops answering (requests are read and ignored) until ``hang(False)``."""
        self._silent = silent

    def sync_pulse(self) -> bool:
        """A sync pulse reaches the controller; True if it starts an emission (armed)."""
        with self._lock:
            if self.armed:
                self.sync_count += 1
            return self.armed

    def chips(self, channel: int) -> np.ndarray | None:
        """The code stored on an output (a copy), None if none."""
        out = self.outputs[channel]
        return None if out.chips is None else out.chips.copy()

    def stats(self) -> dict:
        return dict(requests=self.requests, naks_sent=self.naks_sent, rx_errors=self.rx_errors,
                    armed=self.armed, sync_count=self.sync_count)

    # -- the firmware loop ----------------------------------------------------------------------
    def _run(self) -> None:
        fd = self._pty.master
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], self.inter_byte_timeout_s)
            except (OSError, ValueError):
                return
            if not ready:
                if self._parser.pending:
                    self._parser.reset()          # inter-byte timeout: a truncated request is dropped
                    self.rx_errors += 1
                continue
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                continue
            except OSError:                       # EIO while no one holds the slave open
                self._stop.wait(0.01)
                continue
            if self._silent:
                continue
            with self._lock:
                if data and (self._corrupt_next > 0 or (self.corrupt_rate and self._rng.random() < self.corrupt_rate)):
                    if self._corrupt_next > 0:
                        self._corrupt_next -= 1
                    buf = bytearray(data)
                    buf[-1] ^= 0x5A               # the CRC's last byte: the request is NAKed, seq intact
                    data = bytes(buf)
                for pkt in self._parser.feed(data):
                    self._reply(fd, pkt)

    def _send(self, fd: int, ptype: int, seq: int, payload: bytes) -> None:
        data = P.encode_packet(ptype, seq, payload)
        while data and not self._stop.is_set():
            try:
                n = os.write(fd, data)
                data = data[n:]
            except BlockingIOError:
                select.select([], [fd], [], 0.05)
            except OSError:
                return

    def _nak(self, fd: int, pkt: P.Packet, code: int, text: str) -> None:
        self.rx_errors += 1
        self.last_error = code
        self.naks_sent += 1
        self._send(fd, P.NAK, pkt.seq, bytes([pkt.ptype, code]) + text.encode()[:200])

    def _reply(self, fd: int, pkt: P.Packet) -> None:
        self.requests += 1
        if not pkt.ok:
            self._nak(fd, pkt, pkt.error, P.ERRORS[pkt.error].lower().replace("_", " "))
            return
        handler = self._HANDLERS.get(pkt.ptype)
        if handler is None:
            self._nak(fd, pkt, P.ERR_UNKNOWN_COMMAND, f"unknown command 0x{pkt.ptype:02x}")
            return
        try:
            body = handler(self, pkt.payload)
        except _Reject as rej:
            self._nak(fd, pkt, rej.code, rej.text)
            return
        self._send(fd, P.ACK, pkt.seq, bytes([pkt.ptype]) + body)

    # -- commands -------------------------------------------------------------------------------
    def _channel(self, channel: int) -> _Output:
        if channel >= self.n_channels:
            raise _Reject(P.ERR_BAD_ARGUMENT, f"channel {channel} >= {self.n_channels} outputs")
        return self.outputs[channel]

    def _not_armed(self) -> None:
        if self.armed:
            raise _Reject(P.ERR_BUSY, "armed: DISARM before changing the configuration")

    def _identify(self, payload: bytes) -> bytes:
        _expect(payload, 0)
        return P.IDENT.pack(*self.FW_VERSION, self.n_channels, P.MAX_CHIPS) + self.name.encode()

    def _upload(self, payload: bytes) -> bytes:
        if len(payload) < P.UPLOAD_HEAD.size:
            raise _Reject(P.ERR_BAD_LENGTH, "UPLOAD_CODE needs channel, code index and chip count")
        channel, index, n = P.UPLOAD_HEAD.unpack_from(payload)
        if not 0 < n <= P.MAX_CHIPS:
            raise _Reject(P.ERR_BAD_ARGUMENT, f"{n} chips outside 1..{P.MAX_CHIPS}")
        if index == P.NO_CODE:
            raise _Reject(P.ERR_BAD_ARGUMENT, f"code index {index} is reserved")
        _expect(payload, P.UPLOAD_HEAD.size + -(-n // 4))
        out = self._channel(channel)
        self._not_armed()
        try:
            chips = P.unpack_chips(payload[P.UPLOAD_HEAD.size:], n)
        except P.ProtocolError as exc:
            raise _Reject(P.ERR_BAD_ARGUMENT, str(exc)) from None
        out.code_index, out.chips, out.code_crc32 = index, chips, P.code_crc32(chips)
        return bytes([channel]) + out.code_crc32.to_bytes(4, "little")

    def _set_shift(self, payload: bytes) -> bytes:
        _expect(payload, P.SHIFT.size)
        channel, shift = P.SHIFT.unpack(payload)
        out = self._channel(channel)
        self._not_armed()
        out.shift_samples = shift
        return bytes([channel])

    def _set_carrier(self, payload: bytes) -> bytes:
        _expect(payload, P.CARRIER.size)
        fc, fs, n_c, shape = P.CARRIER.unpack(payload)
        names = {v: k for k, v in P.SHAPES.items()}
        if fc == 0 or fs == 0 or fs % fc or fs // fc < 2:
            raise _Reject(P.ERR_BAD_ARGUMENT, f"f_s {fs} Hz must be an integer multiple M >= 2 of f_c {fc} Hz")
        if n_c == 0:
            raise _Reject(P.ERR_BAD_ARGUMENT, "periods per chip N_c must be >= 1")
        if shape not in names:
            raise _Reject(P.ERR_BAD_ARGUMENT, f"unknown carrier shape {shape}")
        self._not_armed()
        self.carrier = (fc, fs, n_c, names[shape])
        return b""

    def _arm(self, payload: bytes) -> bytes:
        _expect(payload, 0)
        if self.carrier is None:
            raise _Reject(P.ERR_NOT_CONFIGURED, "no carrier set")
        if not any(o.chips is not None for o in self.outputs):
            raise _Reject(P.ERR_NOT_CONFIGURED, "no code uploaded on any output")
        self.armed = True
        return b""

    def _disarm(self, payload: bytes) -> bytes:
        _expect(payload, 0)
        self.armed = False
        return b""

    def _status(self, payload: bytes) -> bytes:
        _expect(payload, 0)
        fc, fs, n_c, shape = self.carrier or (0, 0, 0, "square")
        chans = tuple(P.ChannelStatus(k, o.code_index, 0 if o.chips is None else o.chips.size, o.code_crc32,
                                      o.shift_samples) for k, o in enumerate(self.outputs))
        return P.encode_status(P.ControllerStatus(self.armed, self.carrier is not None, fc, fs, n_c, shape,
                                                  self.rx_errors, self.last_error, self.sync_count, chans))

    def _clear_errors(self, payload: bytes) -> bytes:
        _expect(payload, 0)
        self.rx_errors = 0
        self.last_error = 0
        return b""

    _HANDLERS = {P.IDENTIFY: _identify, P.UPLOAD_CODE: _upload, P.SET_SHIFT: _set_shift,
                 P.SET_CARRIER: _set_carrier, P.ARM_ON_SYNC: _arm, P.DISARM: _disarm, P.STATUS: _status,
                 P.CLEAR_ERRORS: _clear_errors}


class _Reject(Exception):
    def __init__(self, code: int, text: str):
        super().__init__(text)
        self.code = code
        self.text = text


def _expect(payload: bytes, n: int) -> None:
    if len(payload) != n:
        raise _Reject(P.ERR_BAD_LENGTH, f"payload of {len(payload)} bytes, expected {n}")
