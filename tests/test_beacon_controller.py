"""Beacon-controller protocol and link, against the pty controller emulator through pyserial."""

from __future__ import annotations

import numpy as np
import pytest

from lps import constants as C
from lps.beacons import controller_protocol as P
from lps.beacons.cell import Beacon, Carrier
from lps.beacons.controller import (
    BeaconControllerLink,
    ControllerBank,
    ControllerError,
    ControllerNak,
    ControllerTimeout,
)
from lps.beacons.controller_emulator import BeaconControllerEmulator
from lps.codes import ls_codes
from lps.errors import ConfigError

LS = ls_codes(C.LS_DEFAULT_LENGTH)            # (4, 1151) in {-1, 0, +1}


@pytest.fixture
def emu():
    emus = []

    def make(**kw):
        e = BeaconControllerEmulator(**kw).start()
        emus.append(e)
        return e
    yield make
    for e in emus:
        e.stop()


@pytest.fixture
def link():
    links = []

    def make(port, **kw):
        kw.setdefault("timeout_s", 0.3)
        lk = BeaconControllerLink(port, **kw).open()
        links.append(lk)
        return lk
    yield make
    for lk in links:
        lk.close()


# -- protocol, no port ----------------------------------------------------------------------------
def test_chip_packing_round_trips_and_is_two_bits_per_chip():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 5, 71, 1151, P.MAX_CHIPS):
        chips = rng.integers(-1, 2, size=n)
        packed = P.pack_chips(chips)
        assert len(packed) == -(-n // 4)
        np.testing.assert_array_equal(P.unpack_chips(packed, n), chips)
    assert len(P.pack_chips(LS[0])) == 288
    with pytest.raises(P.ProtocolError, match="reserved"):
        P.unpack_chips(b"\x02", 1)
    with pytest.raises(P.ProtocolError, match="-1, 0 or"):
        P.pack_chips([1, 2, -1])


def test_packet_parser_resyncs_and_flags_damage():
    good = [P.encode_packet(P.SET_SHIFT, s, P.SHIFT.pack(1, 10 * s)) for s in range(4)]
    damaged = bytearray(good[1])
    damaged[8] ^= 0x01
    stream = b"\x00\xb3" + good[0] + bytes(damaged) + b"noise" + good[2] + good[3]
    parser = P.PacketParser()
    pkts = [p for i in range(len(stream)) for p in parser.feed(stream[i:i + 1])]
    assert [(p.seq, p.ok) for p in pkts] == [(0, True), (1, False), (2, True), (3, True)]
    assert pkts[1].error == P.ERR_BAD_CHECKSUM
    assert P.SHIFT.unpack(pkts[3].payload) == (1, 30)


def test_status_codec_round_trip():
    st = P.ControllerStatus(True, True, 25_000, 250_000, 1, "sine", 3, P.ERR_BUSY, 17,
                            (P.ChannelStatus(0, 2, 1151, 0xDEADBEEF, 20), P.ChannelStatus(1, None, 0, 0, 0)))
    assert P.decode_status(P.encode_status(st)) == st
    assert st.last_error_name == "BUSY"


# -- through the pty ------------------------------------------------------------------------------
def test_upload_shift_arm_status_round_trip(emu, link):
    e = emu(n_channels=4)
    lk = link(e.port)
    info = lk.identify()
    assert info.n_channels == 4 and info.max_chips >= 1151
    crc = lk.upload_code(3, LS[3], channel=2)
    assert crc == P.code_crc32(LS[3])
    lk.set_shift(30, channel=2)
    lk.set_carrier(C.CARRIER_HZ, C.SAMPLE_RATE_HZ, C.PERIODS_PER_CHIP, "square")
    assert not lk.status().armed
    lk.arm_on_sync()
    st = lk.status()
    assert st.armed and st.carrier_set
    assert (st.carrier_hz, st.sample_rate_hz, st.periods_per_chip, st.shape) == (25_000, 250_000, 1, "square")
    ch = st.channels[2]
    assert (ch.code_index, ch.n_chips, ch.code_crc32, ch.shift_samples) == (3, 1151, crc, 30)
    assert st.channels[0].code_index is None and st.rx_errors == 0
    np.testing.assert_array_equal(e.chips(2), LS[3])           # the controller holds the exact chips
    assert e.sync_pulse() and lk.status().sync_count == 1
    lk.disarm()
    assert not lk.status().armed and not e.sync_pulse()


def test_corrupted_command_is_nakked_and_reported(emu, link):
    e = emu()
    lk = link(e.port, retries=0)
    e.corrupt_next(1)
    with pytest.raises(ControllerNak) as info:
        lk.set_shift(10)
    assert info.value.code == P.ERR_BAD_CHECKSUM and "SET_SHIFT" in str(info.value) and e.port in str(info.value)
    assert lk.stats["naks"] == 1 and lk.last_nak[0] == P.ERR_BAD_CHECKSUM
    st = lk.status()
    assert st.rx_errors == 1 and st.last_error_name == "BAD_CHECKSUM"
    assert st.channels[0].shift_samples == 0                   # the damaged request changed nothing
    # raw bytes with a bad checksum get a NAK too
    bad = bytearray(P.encode_packet(P.STATUS, 77))
    bad[-2] ^= 0xFF
    reply = lk.exchange_raw(bytes(bad))
    assert reply is not None and reply.ptype == P.NAK and reply.seq == 77
    assert reply.payload[:2] == bytes([P.STATUS, P.ERR_BAD_CHECKSUM])
    lk.clear_errors()
    assert lk.status().rx_errors == 0


def test_damaged_request_is_resent_and_succeeds(emu, link):
    e = emu()
    lk = link(e.port, retries=2)
    e.corrupt_next(2)
    lk.upload_code(0, LS[0])
    assert lk.stats["naks"] == 2 and lk.stats["retries"] == 2
    assert lk.status().channels[0].code_crc32 == P.code_crc32(LS[0])


def test_rejections_name_the_reason(emu, link):
    e = emu(n_channels=2)
    lk = link(e.port)
    with pytest.raises(ControllerNak, match="NOT_CONFIGURED") as info:
        lk.arm_on_sync()
    assert info.value.code == P.ERR_NOT_CONFIGURED and lk.stats["retries"] == 0   # not resent
    with pytest.raises(ControllerNak, match="BAD_ARGUMENT"):
        lk.set_shift(5, channel=3)                               # the controller has 2 outputs
    with pytest.raises(ControllerNak, match="multiple"):
        lk.set_carrier(30_000, 250_000)                          # M = f_s / f_c not an integer
    lk.upload_code(0, LS[0])
    lk.set_carrier(25_000, 250_000)
    lk.arm_on_sync()
    with pytest.raises(ControllerNak, match="BUSY"):
        lk.upload_code(1, LS[1])
    with pytest.raises(ControllerNak, match="UNKNOWN_COMMAND"):
        lk.request(0x7F)
    with pytest.raises(ConfigError, match="whole number of Hz"):
        lk.set_carrier(25_000.5, 250_000)
    with pytest.raises(ConfigError, match="chips"):
        lk.upload_code(0, np.array([1, 3, -1]))


def test_silent_controller_times_out_after_retries(emu, link):
    e = emu()
    lk = link(e.port, timeout_s=0.1, retries=1)
    e.hang()
    with pytest.raises(ControllerTimeout, match="STATUS"):
        lk.status()
    assert lk.stats["timeouts"] == 2 and lk.stats["retries"] == 1
    e.hang(False)
    assert not lk.status().armed                                 # answers again; late replies were ignored


def test_emulate_command_serves_a_controller(tmp_path, link):
    import os
    import threading
    import time

    from lps.acquisition import emulator
    path = str(tmp_path / "ctl")
    t = threading.Thread(target=emulator.main, daemon=True,
                         args=(["--device", "beacon-controller", "--channels", "3", "--link", path,
                                "--duration", "1.0"],))
    t.start()
    end = time.monotonic() + 3.0
    while not os.path.lexists(path) and time.monotonic() < end:
        time.sleep(0.02)
    assert link(path).identify().n_channels == 3
    t.join(timeout=5.0)
    assert not t.is_alive()


def test_missing_port_is_a_clear_error(tmp_path):
    with pytest.raises(ControllerError, match="open"):
        BeaconControllerLink(str(tmp_path / "nope")).open()


def test_configure_a_cell_beacon_and_a_bank_of_controllers(emu, link, tmp_path):
    carrier = Carrier()
    b = Beacon("b2", np.array([1.33, 1.33, 3.4]), 1, 10)
    e = emu()
    lk = link(e.port)
    ch = lk.configure(b, LS[1], carrier, channel=1, arm=True)
    assert (ch.code_index, ch.shift_samples, ch.code_crc32) == (1, 10, P.code_crc32(LS[1]))
    assert lk.status().armed
    ch = lk.configure(b, LS[1], carrier, channel=1)              # re-configuring an armed controller disarms
    assert not lk.status().armed
    lk.close()

    # two controllers: b0, b1 on outputs 0 and 1 of the first, b2, b3 on the second
    e1, e2 = emu(link_path=str(tmp_path / "ctl1")), emu(link_path=str(tmp_path / "ctl2"))
    beacons = [Beacon(f"b{i}", np.array(p), i, C.LS_SHIFT_SAMPLES * i)
               for i, p in enumerate(C.TABLE_3_1_BEACONS_M)]
    routes = {"b0": f"{e1.port}#0", "b1": f"{e1.port}#1", "b2": f"{e2.port}#0", "b3": f"{e2.port}#1"}
    with ControllerBank(routes, timeout_s=0.3) as bank:
        done = bank.configure_cell(beacons, LS, carrier, arm=True)
        assert set(done) == {"b0", "b1", "b2", "b3"}
        sts = bank.status_all()
        assert all(st.armed for st in sts.values())
        assert sts[e2.port].channels[1].shift_samples == 30 and sts[e2.port].channels[1].code_index == 3
        bank.disarm_all()
        assert not any(st.armed for st in bank.status_all().values())
    np.testing.assert_array_equal(e1.chips(1), LS[1])
    with ControllerBank({"b0": e1.port}) as bank, pytest.raises(ConfigError, match="no controller route"):
        bank.configure_cell(beacons[1:2], LS, carrier)
