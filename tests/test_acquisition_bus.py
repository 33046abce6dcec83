"""Beacon control and acquisition as real processes on the bus: configuration, raw frames and truth
at the configured rate; and the serial path through a pseudo-terminal board emulator with corrupt
bytes injected."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from conftest import start_service, stop, wait_alive

from lps.acquisition.emulator import BoardEmulator, SineFrames
from lps.bus import keys
from lps.bus.typed import decode_sample
from lps.msg import pb

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "deploy" / "default.toml"


def _collect(session, key, cls, into):
    return session.declare_subscriber(key, lambda s: into.append(decode_sample(s, cls).msg))


def test_sim_acquisition_publishes_config_raw_and_truth_at_the_sync_rate(router, tmp_path):
    session, _ = router
    cells, raws, truths = [], [], []
    subs = [_collect(session, keys.cell_config("cell0"), pb.CellConfig, cells),
            _collect(session, keys.raw("rx0"), pb.RawFrame, raws),
            _collect(session, keys.truth("rx0"), pb.GroundTruth, truths)]
    bc = start_service("beacon_control", DEFAULT, "cell0", tmp_path / "bc.log")
    acq = None
    try:
        assert wait_alive(session, keys.alive("beacon_control", "cell0"), proc=bc), (tmp_path / "bc.log").read_text()
        replies = list(session.get(keys.cell_config("cell0"), timeout=5))
        cell = decode_sample(replies[0].ok, pb.CellConfig).msg        # the queryable answers
        assert [b.id for b in cell.beacons] == ["B1", "B2", "B3", "B4"] and cell.code_length == 1151
        acq = start_service("acquisition", DEFAULT, "rx0", tmp_path / "acq.log")
        assert wait_alive(session, keys.alive("acquisition", "rx0"), proc=acq), (tmp_path / "acq.log").read_text()
        deadline = time.monotonic() + 30
        while len(raws) < 8 and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        if acq is not None:
            stop(acq)
        stop(bc)
        for s in subs:
            s.undeclare()
    assert len(raws) >= 8, (tmp_path / "acq.log").read_text()
    seqs = [m.frame.frame_seq for m in raws]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    dt = [(b.frame.acq_time_ns - a.frame.acq_time_ns) / 1e9 for a, b in zip(raws, raws[1:])]
    assert all(abs(d - 0.5) < 1e-6 for d in dt)                       # one frame per sync period
    assert raws[0].n_samples == 11560 and len(raws[0].samples) == 3 * 11560 * 2
    by_seq = {t.frame.frame_seq: t for t in truths}
    for m in raws:
        t = by_seq[m.frame.frame_seq]
        assert t.frame.acq_time_ns == m.frame.acq_time_ns
        # as a board: published only once the frame's last sample is taken (acq_time + n_samples / f_s)
        assert m.header.stamp_ns >= m.frame.acq_time_ns + round(m.n_samples * 1e9 / m.sample_rate_hz)
    assert cells, "beacon control publishes its configuration too"


@pytest.fixture
def emulator():
    emu = BoardEmulator(SineFrames(n_samples=2000, receiver_id="board"), rate_hz=20, corrupt_rate=0.3, seed=3)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def test_serial_acquisition_through_a_pty_resynchronises_and_counts_corruption(router, tmp_path, emulator):
    session, _ = router
    cfg = tmp_path / "serial.toml"
    cfg.write_text(DEFAULT.read_text().replace('zenoh_config = "zenoh/peer.json5"',
                                               f'zenoh_config = "{ROOT / "deploy" / "zenoh" / "peer.json5"}"')
                   .replace('source = "sim"            # "sim" (default) or "serial"',
                            f'source = "serial"\nport = "{emulator.device_path}"'))
    raws, statuses = [], []
    subs = [_collect(session, keys.raw("rx0"), pb.RawFrame, raws),
            _collect(session, keys.status("acquisition", "rx0"), pb.ServiceStatus, statuses)]
    bc = start_service("beacon_control", cfg, "cell0", tmp_path / "bc.log")
    acq = None
    try:
        assert wait_alive(session, keys.alive("beacon_control", "cell0"), proc=bc)
        acq = start_service("acquisition", cfg, "rx0", tmp_path / "acq.log")
        assert wait_alive(session, keys.alive("acquisition", "rx0"), proc=acq), (tmp_path / "acq.log").read_text()
        deadline = time.monotonic() + 30
        while len(raws) < 40 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)  # one more status
    finally:
        if acq is not None:
            stop(acq)
        stop(bc)
        for s in subs:
            s.undeclare()
    assert len(raws) >= 40, (tmp_path / "acq.log").read_text()
    gen = SineFrames(n_samples=2000, receiver_id="board")
    got = {m.frame.frame_seq for m in raws}
    assert not got & emulator.corrupted_seqs                # nothing published from a corrupt frame
    for m in raws[:10]:                                      # what was published is exactly what was sent
        assert m.samples == gen(m.frame.frame_seq).samples.astype("<i2").tobytes()
        assert m.source_kind == "serial" and m.frame.receiver_id == "rx0"
    g = statuses[-1].gauges
    assert g["crc_errors"] + g.get("header_errors", 0) + g.get("invalid", 0) > 0
    assert g["resyncs"] > 0
