"""SerialReceiver against the pty board emulator: the real pyserial path, real pseudo-terminals."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from lps.acquisition import emulator
from lps.acquisition.emulator import BoardEmulator, SineFrames
from lps.acquisition.serial_source import SerialReceiver

N = 400
GEN = SineFrames(n_samples=N)


@pytest.fixture
def board(tmp_path):
    boards = []

    def make(**kw):
        kw.setdefault("rate_hz", 40.0)
        kw.setdefault("backlog_frames", 64)     # a loaded test machine may stall the reader for a while
        b = BoardEmulator(GEN, link_path=str(tmp_path / "board"), seed=3, **kw)
        boards.append(b)
        return b
    yield make
    for b in boards:
        b.stop()


@pytest.fixture
def receiver():
    rxs = []

    def make(port, **kw):
        kw.setdefault("reconnect_s", 0.05)
        rx = SerialReceiver(port, "rx7", **kw)
        rxs.append(rx)
        return rx
    yield make
    for rx in rxs:
        rx.close()


def _take(rx, n, timeout_s=5.0):
    out = []
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out.extend(rx.poll(timeout_s=0.5))
    assert len(out) >= n, f"got {len(out)} of {n} frames; stats {rx.stats}"
    return out[:n]


def _matches_generator(f):
    want = GEN(f.frame_seq)
    np.testing.assert_array_equal(f.samples, want.samples)
    np.testing.assert_allclose(f.gains, want.gains)


def test_frames_arrive_through_pyserial(board, receiver):
    b = board()
    b.pause()                       # frames sent before the port is opened are flushed by pyserial's open
    b.start()
    assert os.path.realpath(b.port) == b.device_path and b.device_path.startswith("/dev/")
    rx = receiver(b.port)
    assert rx.next_frame(timeout_s=0.1) is None and rx.connected
    b.resume()
    frames = _take(rx, 8)
    seqs = [f.frame_seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 8))          # nothing lost on a clean line
    for f in frames:
        assert f.source_kind == "serial" and f.receiver_id == "rx7" and f.samples.shape == (3, N)
        _matches_generator(f)
    assert frames[1].acq_time_ns > frames[0].acq_time_ns     # board clock advances
    st = rx.stats
    assert st["connected"] and st["connects"] == 1 and st["crc_errors"] == 0


def test_corruption_on_the_line_is_counted_and_never_yielded(board, receiver):
    b = board(corrupt_rate=0.35).start()
    rx = receiver(b.port)
    frames = _take(rx, 25, timeout_s=10.0)
    got = {f.frame_seq for f in frames}
    assert not got & b.corrupted_seqs
    for f in frames:
        _matches_generator(f)
    st = rx.stats
    assert b.frames_corrupted > 0
    assert st["crc_errors"] + st["header_errors"] > 0 and st["resyncs"] > 0 and st["bytes_discarded"] > 0
    # frames keep coming after damaged ones
    assert max(got) > min(b.corrupted_seqs)


def test_unplug_and_replug_reconnects_and_frames_resume(board, receiver):
    b = board().start()
    events = []
    rx = receiver(b.port, on_event=lambda kind, detail: events.append(kind))
    before = _take(rx, 3)
    b.unplug()
    assert not os.path.lexists(b.port)                        # the port is gone, as when a cable is pulled
    end = time.monotonic() + 3.0
    while rx.stats["disconnects"] == 0 and time.monotonic() < end:
        rx.next_frame(timeout_s=0.1)                                # frames already in flight may still come
    assert rx.stats["disconnects"] == 1 and not rx.connected
    assert rx.next_frame(timeout_s=0.3) is None                     # waits, does not fail, while unplugged
    assert rx.stats["open_failures"] >= 1
    b.replug()
    after = _take(rx, 3)
    assert after[0].frame_seq > before[-1].frame_seq
    for f in after:
        _matches_generator(f)
    st = rx.stats
    assert st["reconnects"] == 1 and st["connected"]
    assert events[0] == "connected" and "disconnected" in events and events[-1] == "connected"
    assert events.count("open_failed") == 1                  # one event per outage, not per attempt


def test_paused_board_times_out_then_resumes(board, receiver):
    b = board().start()
    rx = receiver(b.port)
    _take(rx, 2)
    b.pause()
    time.sleep(0.1)
    while rx.next_frame(timeout_s=0.05) is not None:                 # drain what was in flight
        pass
    assert rx.next_frame(timeout_s=0.2) is None and rx.connected
    b.resume()
    _take(rx, 2)


def test_missing_port_is_retried_quietly(tmp_path, receiver):
    events = []
    rx = receiver(str(tmp_path / "nothing"), on_event=lambda kind, detail: events.append(kind))
    assert rx.next_frame(timeout_s=0.3) is None
    assert rx.stats["open_failures"] >= 2 and events == ["open_failed"]


def test_sequence_number_is_unwrapped(board, receiver):
    b = board()
    b.seq = 2**32 - 2
    b.pause()
    b.start()
    rx = receiver(b.port)
    assert rx.next_frame(timeout_s=0.1) is None and rx.connected
    b.resume()
    seqs = [f.frame_seq for f in _take(rx, 4)]
    assert seqs == [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 1]


def test_iteration_ends_on_close_from_another_thread(board, receiver):
    b = board().start()
    rx = receiver(b.port)
    seen = []

    def consume():
        for f in rx:
            seen.append(f.frame_seq)

    t = threading.Thread(target=consume, daemon=True)
    t.start()
    end = time.monotonic() + 5.0
    while len(seen) < 3 and time.monotonic() < end:
        time.sleep(0.02)
    rx.close()
    t.join(timeout=3.0)
    assert not t.is_alive() and len(seen) >= 3


def test_emulate_command_serves_a_port(tmp_path, receiver, capsys):
    link = str(tmp_path / "cli-board")
    t = threading.Thread(target=emulator.main, daemon=True,
                         args=(["--rate", "30", "--samples", "64", "--link", link, "--duration", "1.0"],))
    t.start()
    end = time.monotonic() + 3.0
    while not os.path.lexists(link) and time.monotonic() < end:
        time.sleep(0.02)
    rx = receiver(link)
    frames = _take(rx, 2)
    assert frames[0].samples.shape == (3, 64)
    t.join(timeout=5.0)
    assert not t.is_alive()
    out = capsys.readouterr().out.split()
    assert out and out[0].startswith("/dev/")


def test_waiting_does_not_spin(board, receiver, tmp_path):
    # a busy loop would burn about the whole wait in CPU time; blocking reads and waits burn almost none
    rx = receiver(str(tmp_path / "absent"), reconnect_s=0.05)
    cpu = time.process_time()
    assert rx.next_frame(timeout_s=0.6) is None
    assert time.process_time() - cpu < 0.3
    b = board()
    b.pause()
    b.start()
    rx = receiver(b.port)
    cpu = time.process_time()
    assert rx.next_frame(timeout_s=0.6) is None and rx.connected
    assert time.process_time() - cpu < 0.3


def test_service_style_polling(board, receiver):
    # services/acquisition.py ticks at 100 Hz: poll(timeout=0.005) -> list, stats -> numbers for gauges
    b = board().start()
    rx = receiver(b.port)
    got = []
    end = time.monotonic() + 5.0
    while len(got) < 5 and time.monotonic() < end:
        batch = rx.poll(timeout=0.005)
        assert isinstance(batch, list)
        got.extend(batch)
    assert len(got) >= 5 and all(f.source_kind == "serial" for f in got)
    assert all(isinstance(float(v), float) for v in rx.stats.values()) and rx.stats["connected"] == 1


def test_unread_board_drops_whole_frames_and_recovers(board, receiver):
    gen = SineFrames(n_samples=2000)                                  # 12 kB frames: the pty buffer fills fast
    b = BoardEmulator(gen, rate_hz=100.0, backlog_frames=1, seed=1)
    try:
        b.start()
        end = time.monotonic() + 5.0
        while b.frames_dropped == 0 and time.monotonic() < end:
            time.sleep(0.02)
        assert b.frames_dropped > 0                                   # nobody reads: frames are dropped
        rx = receiver(b.port)
        frames = _take(rx, 5)
        for f in frames:
            np.testing.assert_array_equal(f.samples, gen(f.frame_seq).samples)
    finally:
        b.stop()
