"""Host side of the beacon controllers: configure codes, shifts and carrier over pyserial, then arm.

``BeaconControllerLink`` talks to one controller (``lps.beacons.controller_protocol``): every method
is one request and its reply, with a timeout, and a resend when the reply does not come or the
controller NAKs a damaged request (``ERR_BAD_CHECKSUM``). Every command is idempotent, so resending is
safe. Failures raise ``ControllerTimeout`` / ``ControllerNak`` / ``ControllerError`` naming the port
and the command. ``ControllerBank`` drives several controllers for a whole cell.

Example (an emulated controller)::

    with BeaconControllerEmulator().start() as emu, BeaconControllerLink(emu.port) as link:
        link.upload_code(0, chips)          # code index 0 on output 0
        link.set_shift(10)
        link.set_carrier(25_000, 250_000, 1, "square")
        link.arm_on_sync()
        link.status().armed                 # True
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np
import serial

from lps.beacons import controller_protocol as P
from lps.beacons.controller_protocol import ChannelStatus, ControllerInfo, ControllerStatus
from lps.errors import ConfigError, LpsError


class ControllerError(LpsError):
    """A beacon controller could not do what was asked (port, command and reason in the message)."""

    def __init__(self, port: str, command: str, message: str):
        self.port = port
        self.command = command
        super().__init__(f"beacon controller {port}: {command}: {message}")


class ControllerTimeout(ControllerError):
    """No valid reply within the timeout, after every retry."""


class ControllerNak(ControllerError):
    """The controller rejected the request; ``code`` is the NAK error code (``controller_protocol.ERR_*``)."""

    def __init__(self, port: str, command: str, code: int, text: str):
        self.code = code
        self.code_name = P.ERRORS.get(code, f"ERROR_{code}")
        self.text = text
        super().__init__(port, command, f"NAK {self.code_name}: {text}")


_RETRYABLE_NAKS = (P.ERR_BAD_CHECKSUM,)


def _hz(value: float, key: str) -> int:
    hz = float(value)
    if not (hz > 0 and hz == round(hz) and hz < 2**32):
        raise ConfigError(key, f"the controller takes a whole number of Hz below 2^32, got {value!r}")
    return int(round(hz))


class BeaconControllerLink:
    """Request/response link to one beacon controller on ``port_url`` (device path or pyserial URL).

    Parameters
    ----------
    timeout_s : float
        Wait for each reply. ``retries`` resends after a timeout or a checksum NAK.
    stats : dict
        ``requests``, ``retries``, ``timeouts``, ``naks``, ``bad_replies`` (damaged or stale replies ignored).
    """

    def __init__(self, port_url: str, baudrate: int = 115_200, timeout_s: float = 0.5, retries: int = 2,
                 exclusive: bool = True):
        if not port_url:
            raise ConfigError("beacons.controller.port", "empty serial port")
        if timeout_s <= 0 or retries < 0:
            raise ConfigError("beacons.controller.timeout_s", "timeout_s must be > 0 and retries >= 0")
        self.port_url = port_url
        self.baudrate = int(baudrate)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.exclusive = exclusive
        self._ser: serial.SerialBase | None = None
        self._parser = P.PacketParser()
        self._seq = 0
        self._lock = threading.Lock()            # one request at a time per controller
        self.stats = dict(requests=0, retries=0, timeouts=0, naks=0, bad_replies=0)
        self.last_nak: tuple[int, str] | None = None

    # -- port -----------------------------------------------------------------------------------
    def open(self) -> BeaconControllerLink:
        if self._ser is None:
            try:
                self._ser = serial.serial_for_url(self.port_url, baudrate=self.baudrate, timeout=0.02,
                                                  exclusive=self.exclusive)
            except (serial.SerialException, OSError, ValueError) as exc:
                raise ControllerError(self.port_url, "open", str(exc)) from None
            self._parser.reset()
        return self

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def __enter__(self) -> BeaconControllerLink:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- request/response -----------------------------------------------------------------------
    def _write(self, data: bytes, command: str) -> None:
        self.open()
        try:
            self._ser.write(data)
            self._ser.flush()
        except (serial.SerialException, OSError) as exc:
            self.close()                          # reopened by the next request
            raise ControllerError(self.port_url, command, f"write failed: {exc}") from None

    def _read_packets(self, deadline: float, command: str):
        """Packets as they arrive until ``deadline``."""
        while time.monotonic() < deadline:
            try:
                data = self._ser.read(max(1, self._ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                self.close()
                raise ControllerError(self.port_url, command, f"read failed: {exc}") from None
            if data:
                yield from self._parser.feed(data)

    def exchange_raw(self, data: bytes, timeout_s: float | None = None) -> P.Packet | None:
        """Write raw bytes and return the first good reply packet (or None): for diagnostics and tests."""
        with self._lock:
            self._write(data, "raw")
            deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
            for pkt in self._read_packets(deadline, "raw"):
                if pkt.ok:
                    return pkt
                self.stats["bad_replies"] += 1
            return None

    def request(self, command: int, payload: bytes = b"") -> bytes:
        """Send ``command`` and return its ACK payload (after the echoed command byte)."""
        name = P.COMMANDS.get(command, f"0x{command:02x}")
        with self._lock:
            self.stats["requests"] += 1
            failure: ControllerError | None = None
            for attempt in range(self.retries + 1):
                if attempt:
                    self.stats["retries"] += 1
                self._seq = (self._seq + 1) & 0xFF   # fresh seq per attempt: a late reply is recognised as stale
                seq = self._seq
                self._write(P.encode_packet(command, seq, payload), name)
                reply = None
                for pkt in self._read_packets(time.monotonic() + self.timeout_s, name):
                    if pkt.ok and pkt.seq == seq and pkt.ptype in (P.ACK, P.NAK):
                        reply = pkt
                        break
                    self.stats["bad_replies"] += 1
                if reply is None:
                    self.stats["timeouts"] += 1
                    failure = ControllerTimeout(self.port_url, name, f"no reply within {self.timeout_s:g} s "
                                                                     f"after {attempt + 1} attempt(s)")
                    continue
                if not reply.payload or reply.payload[0] != command:
                    self.stats["bad_replies"] += 1
                    failure = ControllerError(self.port_url, name, f"reply answers another command: "
                                                                   f"{reply.payload[:1].hex()}")
                    continue
                if reply.ptype == P.NAK:
                    code = reply.payload[1] if len(reply.payload) > 1 else 0
                    text = reply.payload[2:].decode("utf-8", "replace")
                    self.stats["naks"] += 1
                    self.last_nak = (code, text)
                    failure = ControllerNak(self.port_url, name, code, text)
                    if code in _RETRYABLE_NAKS:
                        continue
                    raise failure
                return reply.payload[1:]
            raise failure

    # -- commands -------------------------------------------------------------------------------
    def identify(self) -> ControllerInfo:
        body = self.request(P.IDENTIFY)
        if len(body) < P.IDENT.size:
            raise ControllerError(self.port_url, "IDENTIFY", f"reply of {len(body)} bytes is too short")
        major, minor, n_ch, max_chips = P.IDENT.unpack_from(body)
        return ControllerInfo((major, minor), n_ch, max_chips, body[P.IDENT.size:].decode("utf-8", "replace"))

    def upload_code(self, code_index: int, chips, channel: int = 0) -> int:
        """Store ``chips`` ({−1, 0, +1}) as code ``code_index`` on output ``channel``; returns the code CRC-32.

        The CRC the controller computes from what it received is checked against the host's.
        """
        try:
            arr = P.check_chips(chips)
        except P.ProtocolError as exc:
            raise ConfigError("beacons.code", str(exc)) from None
        if not 0 <= code_index < P.NO_CODE:
            raise ConfigError("beacons.code_index", f"must be 0..{P.NO_CODE - 1}, got {code_index}")
        _check_channel(channel)
        payload = P.UPLOAD_HEAD.pack(channel, code_index, arr.size) + P.pack_chips(arr)
        body = self.request(P.UPLOAD_CODE, payload)
        want = P.code_crc32(arr)
        got = int.from_bytes(body[1:5], "little") if len(body) >= 5 else None
        if got != want:
            raise ControllerError(self.port_url, "UPLOAD_CODE", f"controller stored a code with CRC-32 {got!r}, "
                                                                f"expected {want:#010x}")
        return want

    def set_shift(self, shift_samples: int, channel: int = 0) -> None:
        """Delay of this output's emission after the sync pulse, in samples at f_s (section 3.1.1)."""
        if not 0 <= int(shift_samples) < 2**32 or int(shift_samples) != shift_samples:
            raise ConfigError("beacons.shift_samples", f"must be a whole number >= 0, got {shift_samples!r}")
        _check_channel(channel)
        self.request(P.SET_SHIFT, P.SHIFT.pack(channel, int(shift_samples)))

    def set_carrier(self, carrier_hz: float, sample_rate_hz: float, periods_per_chip: int = 1,
                    shape: str = "square") -> None:
        """Carrier f_c, sample rate f_s (M = f_s / f_c), N_c periods per chip and shape (Eq. 3.1)."""
        fc = _hz(carrier_hz, "cell.carrier.carrier_hz")
        fs = _hz(sample_rate_hz, "cell.carrier.sample_rate_hz")
        if shape not in P.SHAPES:
            raise ConfigError("cell.carrier.shape", f"must be one of {sorted(P.SHAPES)}, got {shape!r}")
        if not 1 <= int(periods_per_chip) < 2**16:
            raise ConfigError("cell.carrier.periods_per_chip", f"must be 1..65535, got {periods_per_chip!r}")
        self.request(P.SET_CARRIER, P.CARRIER.pack(fc, fs, int(periods_per_chip), P.SHAPES[shape]))

    def arm_on_sync(self) -> None:
        """Emit at the next sync pulse (and every one after) until DISARM."""
        self.request(P.ARM_ON_SYNC)

    def disarm(self) -> None:
        self.request(P.DISARM)

    def clear_errors(self) -> None:
        self.request(P.CLEAR_ERRORS)

    def status(self) -> ControllerStatus:
        body = self.request(P.STATUS)
        try:
            return P.decode_status(body)
        except P.ProtocolError as exc:
            raise ControllerError(self.port_url, "STATUS", str(exc)) from None

    def configure(self, beacon, chips, carrier, channel: int = 0, arm: bool = False) -> ChannelStatus:
        """Put one ``lps.beacons.cell.Beacon`` on output ``channel`` and check it through STATUS.

        Uploads ``chips`` as ``beacon.code_index``, sets ``beacon.shift_samples`` and the carrier
        (``carrier.carrier_hz``, ``.sample_rate_hz``, ``.periods_per_chip``, ``.shape``), disarming first if
        needed; arms afterwards if ``arm``.
        """
        if self.status().armed:
            self.disarm()
        crc = self.upload_code(int(beacon.code_index), chips, channel)
        self.set_shift(int(beacon.shift_samples), channel)
        self.set_carrier(carrier.carrier_hz, carrier.sample_rate_hz, int(getattr(carrier, "periods_per_chip", 1)),
                         _shape_name(getattr(carrier, "shape", "square")))
        st = self.status()
        if channel >= len(st.channels):
            raise ControllerError(self.port_url, "STATUS", f"no output {channel} ({len(st.channels)} outputs)")
        ch = st.channels[channel]
        if (ch.code_index, ch.code_crc32, ch.shift_samples) != (int(beacon.code_index), crc, int(beacon.shift_samples)):
            raise ControllerError(self.port_url, "configure", f"beacon {beacon.id!r}: controller reports {ch}")
        if arm:
            self.arm_on_sync()
        return ch


def _check_channel(channel: int) -> None:
    if not 0 <= int(channel) < 256:
        raise ConfigError("beacons.channel", f"must be 0..255, got {channel!r}")


def _shape_name(shape) -> str:
    """Carrier shape as "square"/"sine", from a string or the lps.v1.CarrierShape number."""
    if isinstance(shape, str):
        return shape.lower()
    names = {v: k for k, v in P.SHAPES.items()}
    if int(shape) not in names:
        raise ConfigError("cell.carrier.shape", f"unknown carrier shape {shape!r}")
    return names[int(shape)]


def parse_route(route: str) -> tuple[str, int]:
    """``"PORT"`` or ``"PORT#CHANNEL"`` → (port, channel).

    >>> parse_route("/dev/ttyACM1#2")
    ('/dev/ttyACM1', 2)
    """
    port, sep, ch = route.rpartition("#")
    if not sep:
        return route, 0
    if not ch.isdigit():
        raise ConfigError("beacons.controller", f"route {route!r}: channel after '#' must be a number")
    return port, int(ch)


class ControllerBank:
    """Several controllers for one cell: ``routes`` maps beacon id → ``"PORT"`` or ``"PORT#CHANNEL"``.

    One ``BeaconControllerLink`` per distinct port; ``configure_cell`` puts every beacon on its output,
    ``arm_all`` / ``disarm_all`` / ``status_all`` act on every controller.
    """

    def __init__(self, routes: Mapping[str, str], **link_kwargs):
        if not routes:
            raise ConfigError("beacons.controllers", "no beacon is routed to a controller")
        self.routes = {bid: parse_route(r) for bid, r in routes.items()}
        self.links = {port: BeaconControllerLink(port, **link_kwargs) for port, _ in self.routes.values()}

    def close(self) -> None:
        for link in self.links.values():
            link.close()

    def __enter__(self) -> ControllerBank:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def configure_cell(self, beacons: Sequence, codes, carrier, arm: bool = False) -> dict[str, ChannelStatus]:
        """Configure every routed beacon; ``codes`` is (K, L), row ``beacon.code_index`` is its code."""
        codes = np.asarray(codes)
        if codes.ndim != 2:
            raise ConfigError("cell.codes", f"expected (K, L) codes, got shape {codes.shape}")
        out = {}
        for b in beacons:
            if b.id not in self.routes:
                raise ConfigError(f"beacons.controllers.{b.id}", "beacon has no controller route")
            if not 0 <= b.code_index < codes.shape[0]:
                raise ConfigError(f"cell.beacons.{b.id}.code_index", f"{b.code_index} outside 0..{codes.shape[0] - 1}")
            port, channel = self.routes[b.id]
            out[b.id] = self.links[port].configure(b, codes[b.code_index], carrier, channel)
        if arm:
            self.arm_all()
        return out

    def arm_all(self) -> None:
        for link in self.links.values():
            link.arm_on_sync()

    def disarm_all(self) -> None:
        for link in self.links.values():
            link.disarm()

    def status_all(self) -> dict[str, ControllerStatus]:
        return {port: link.status() for port, link in self.links.items()}
