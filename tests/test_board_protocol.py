"""Acquisition-board wire format: round trips, resynchronisation, and nothing yielded from bad bytes."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from lps.acquisition import board_protocol as bp
from lps.acquisition.emulator import SineFrames, corrupt
from lps.acquisition.frame import RawFrameData


def _frame(seq: int, n: int = 300, rng=None) -> RawFrameData:
    rng = rng or np.random.default_rng(seq)
    return RawFrameData(
        receiver_id="x", frame_seq=seq, acq_time_ns=1_000_000_007 * seq,
        samples=rng.integers(0, 4001, size=(3, n)).astype(np.int16),
        gains=np.array([1.0, 2.5, 0.75]), sample_rate_hz=250_000.0, adc_offset=2000.0,
        adc_full_scale=4000.0, codes_per_volt=1240.9, sync=bool(seq % 2),
        saturated=np.array([seq % 3 == 0, False, True]))


def _same(a: RawFrameData, b: RawFrameData) -> None:
    assert a.frame_seq == b.frame_seq and a.acq_time_ns == b.acq_time_ns
    np.testing.assert_array_equal(a.samples, b.samples)
    assert a.samples.dtype == np.int16 and a.samples.shape == b.samples.shape
    np.testing.assert_allclose(a.gains, b.gains, rtol=1e-7)           # float32 on the wire
    assert a.sample_rate_hz == b.sample_rate_hz and a.sync == b.sync
    assert a.adc_offset == b.adc_offset and a.adc_full_scale == b.adc_full_scale
    assert a.codes_per_volt == pytest.approx(b.codes_per_volt, rel=1e-7)
    np.testing.assert_array_equal(a.saturated, b.saturated)


def test_layout_matches_the_documented_offsets():
    f = _frame(5, n=4)
    wire = bp.encode_frame(f)
    assert len(wire) == bp.frame_size(4) == 62 + 6 * 4
    assert wire[:4] == b"\xa5\x5a\xc3\x3c" and wire[4] == 1 and wire[6] == 3 and wire[7] == 1
    assert wire[5] == 0b1001                                          # sync + saturated v_BT
    assert struct.unpack_from("<IQdI", wire, 8) == (5, 5_000_000_035, 250_000.0, 4)
    assert struct.unpack_from("<3f", wire, 32) == (1.0, 2.5, 0.75)
    assert struct.unpack_from("<H", wire, 56)[0] == __import__("binascii").crc_hqx(wire[4:56], 0xFFFF)
    assert np.array_equal(np.frombuffer(wire[58:58 + 24], "<i2").reshape(3, 4), f.samples)   # channel-major
    assert struct.unpack_from("<I", wire, len(wire) - 4)[0] == zlib.crc32(wire[4:-4])


def test_round_trip_in_any_chunking():
    frames = [_frame(s, n=50 + 37 * s) for s in range(6)]
    wire = b"".join(bp.encode_frame(f) for f in frames)
    for chunk in (1, 7, 4096, len(wire)):
        dec = bp.FrameDecoder("rx9")
        out = [g for i in range(0, len(wire), chunk) for g in dec.feed(wire[i:i + chunk])]
        assert len(out) == len(frames)
        for a, b in zip(out, frames):
            _same(a, b)
            assert a.receiver_id == "rx9" and a.source_kind == "serial"
        assert dec.stats() == dict(frames=6, crc_errors=0, header_errors=0, oversize=0, invalid=0,
                                   resyncs=0, bytes_discarded=0)


def test_volts_survive_the_wire():
    f = SineFrames(n_samples=200)(3)
    g = bp.FrameDecoder().feed(bp.encode_frame(f))[0]
    np.testing.assert_allclose(g.volts(), f.volts(), rtol=1e-6)


def test_garbage_between_frames_is_skipped_and_counted():
    rng = np.random.default_rng(1)
    frames = [_frame(s) for s in range(5)]
    garbage = [rng.integers(0, 256, size=k, dtype=np.uint8).tobytes() for k in (0, 13, 1, 500, 3)]
    wire = b"".join(g + bp.encode_frame(f) for g, f in zip(garbage, frames))
    dec = bp.FrameDecoder()
    out = dec.feed(wire)
    assert [f.frame_seq for f in out] == list(range(5))
    assert dec.bytes_discarded == sum(len(g) for g in garbage)
    assert dec.resyncs == sum(1 for g in garbage if g)


@pytest.mark.parametrize("kind", ["flip", "drop", "insert"])
def test_corrupt_frames_are_dropped_and_the_next_ones_survive(kind):
    rng = np.random.default_rng(7)
    frames = [_frame(s) for s in range(40)]
    bad = set(range(1, 40, 3))
    wire = b"".join(corrupt(bp.encode_frame(f), rng, kind) if f.frame_seq in bad else bp.encode_frame(f)
                    for f in frames)
    dec = bp.FrameDecoder()
    out = [g for i in range(0, len(wire), 333) for g in dec.feed(wire[i:i + 333])]
    got = [g.frame_seq for g in out]
    assert not set(got) & bad                                          # nothing from a damaged frame
    assert got == [s for s in range(40) if s not in bad]               # every good frame, in order
    for g in out:
        _same(g, frames[g.frame_seq])
    lost = dec.crc_errors + dec.header_errors + dec.invalid + dec.oversize
    assert lost >= len(bad) - 2           # a damaged sync word loses a frame without a check failing
    assert dec.resyncs >= 1 and dec.bytes_discarded > 0


def test_every_single_byte_flip_is_caught():
    f = _frame(3, n=20)
    wire = bp.encode_frame(f)
    good_next = bp.encode_frame(_frame(4, n=20))
    for pos in range(len(wire)):
        damaged = bytearray(wire)
        damaged[pos] ^= 0x40
        dec = bp.FrameDecoder()
        out = dec.feed(bytes(damaged) + good_next)
        assert [g.frame_seq for g in out] == [4], pos


def test_absurd_length_is_rejected_without_waiting_or_allocating():
    wire = bytearray(bp.encode_frame(_frame(1, n=10)))
    struct.pack_into("<I", wire, 28, 0xFFFFFFF0)                       # n_samples ≈ 4e9
    struct.pack_into("<H", wire, 56, __import__("binascii").crc_hqx(bytes(wire[4:56]), 0xFFFF))
    dec = bp.FrameDecoder(max_samples=1000)
    out = dec.feed(bytes(wire) + bp.encode_frame(_frame(2, n=10)))
    assert [g.frame_seq for g in out] == [2]
    assert dec.oversize == 1 and dec.buffered == 0
    # the same with a header that does not check: rejected as a header error, not waited for
    struct.pack_into("<I", wire, 28, 50_000)
    dec = bp.FrameDecoder()
    assert [g.frame_seq for g in dec.feed(bytes(wire) + bp.encode_frame(_frame(3, n=10)))] == [3]
    assert dec.header_errors == 1 and dec.oversize == 0


def test_valid_crc_with_impossible_content_is_invalid():
    f = _frame(1, n=8)
    f.gains = np.array([1.0, 1.0, 1.0])
    wire = bytearray(bp.encode_frame(f))
    struct.pack_into("<f", wire, 36, -2.0)                             # negative gain on v_LR
    struct.pack_into("<H", wire, 56, __import__("binascii").crc_hqx(bytes(wire[4:56]), 0xFFFF))
    struct.pack_into("<I", wire, len(wire) - 4, zlib.crc32(bytes(wire[4:-4])))
    dec = bp.FrameDecoder()
    assert dec.feed(bytes(wire)) == [] and dec.invalid == 1


def test_sync_word_cannot_appear_in_adc_codes():
    # every byte pair of a 12-bit code has a high byte <= 0x0F; the sync bytes are all above it
    f = _frame(0, n=5000)
    payload = bp.encode_frame(f)[bp.PAYLOAD_START:-4]
    assert payload.find(bp.SYNC) < 0 and min(bp.SYNC) > 0x0F


def test_encode_rejects_what_the_board_cannot_send():
    f = _frame(0)
    with pytest.raises(bp.FrameEncodeError, match="int16"):
        bp.encode_frame(RawFrameData("x", 0, 0, f.samples.astype(np.float32), f.gains))
    with pytest.raises(bp.FrameEncodeError, match="gains"):
        bp.encode_frame(RawFrameData("x", 0, 0, f.samples, np.array([1.0, 0.0, 1.0])))
    with pytest.raises(bp.FrameEncodeError, match=r"\(3, n\)"):
        bp.encode_frame(RawFrameData("x", 0, 0, f.samples[:2], f.gains))


def test_partial_frame_is_held_then_dropped_on_reset():
    wire = bp.encode_frame(_frame(0))
    dec = bp.FrameDecoder()
    assert dec.feed(wire[:-10]) == [] and dec.buffered == len(wire) - 10
    dec.reset()
    assert dec.buffered == 0 and dec.bytes_discarded == len(wire) - 10
    assert dec.feed(wire[-10:]) == [] and [g.frame_seq for g in dec.feed(wire)] == [0]


def test_random_bytes_full_of_false_sync_words_yield_nothing():
    rng = np.random.default_rng(11)
    noise = bytearray(rng.integers(0, 256, size=300_000, dtype=np.uint8).tobytes())
    for pos in range(0, len(noise) - 100, 97):                        # ~3000 false sync words
        noise[pos:pos + 4] = bp.SYNC
    dec = bp.FrameDecoder()
    out = [g for i in range(0, len(noise), 4096) for g in dec.feed(bytes(noise[i:i + 4096]))]
    assert out == [] and dec.frames == 0
    assert dec.header_errors >= 3000 and dec.crc_errors == 0
    assert dec.bytes_discarded + dec.buffered == len(noise)
    # and the stream is still usable afterwards
    dec.reset()
    assert [g.frame_seq for g in dec.feed(bp.encode_frame(_frame(9)))] == [9]
