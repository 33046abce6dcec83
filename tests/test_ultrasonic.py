"""Ultrasonic LPS simulation (thesis §6.3.1): emission, channel, 8-bit acquisition, ToF."""

import numpy as np
import pytest

from lps import constants as K
from lps.codes import kasami
from lps.errors import ConfigError
from lps.fusion.ultrasonic import (
    UltrasonicSystem,
    atmospheric_absorption_db_per_m,
    bpsk_sine_waveform,
    corner_beacons,
    speed_of_sound_m_s,
)

ROOM = K.SCENARIO2_ROOM_SIZE_M


def _positions(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0.3, 3.7, n), rng.uniform(0.3, 3.7, n), np.full(n, 0.15)])


def test_constants_of_the_emission():
    assert K.US_EMISSION_S == pytest.approx(12.24e-3, abs=1e-5)  # thesis: 12.24 ms
    assert speed_of_sound_m_s(0.0) == pytest.approx(331.3)
    assert speed_of_sound_m_s(20.0) == pytest.approx(343.2, abs=0.05)
    # ISO 9613-1 at 20 degC / 50 % RH: 4.7 dB/km at 1 kHz, about 1.3-1.4 dB/m around 40 kHz.
    assert atmospheric_absorption_db_per_m(1000.0) == pytest.approx(4.7e-3, abs=0.1e-3)
    assert atmospheric_absorption_db_per_m(K.US_CARRIER_HZ) == pytest.approx(K.US_ABSORPTION_DB_PER_M, abs=0.01)


def test_waveform_is_bpsk_with_two_periods_per_chip():
    code = kasami(8)[1]
    t = np.arange(int(K.US_EMISSION_S * 1e6)) * 1e-6
    w = bpsk_sine_waveform(code, t)
    chip = np.floor(t * K.US_CARRIER_HZ / 2).astype(int)
    assert np.allclose(w, code[chip] * np.sin(2 * np.pi * K.US_CARRIER_HZ * t))
    assert np.max(np.abs(np.diff(w))) < 0.3  # phase flips at zero crossings: continuous waveform
    assert bpsk_sine_waveform(code, np.array([-1e-6, K.US_EMISSION_S + 1e-6])).tolist() == [0.0, 0.0]


def test_acquisition_is_8_bit_and_uses_kasami_255():
    us = UltrasonicSystem(corner_beacons(ROOM), ROOM, seed=0)
    assert np.array_equal(us.codes, kasami(8)[:4])
    s = us.acquire([2.0, 2.0, 0.15], 0)
    assert s.dtype == np.uint8 and s.ndim == 1
    assert np.array_equal(s, us.acquire([2.0, 2.0, 0.15], 0))  # acquisition k is reproducible
    loud = UltrasonicSystem(corner_beacons(ROOM), ROOM, seed=0, full_scale=0.05)
    s = loud.acquire([2.0, 2.0, 0.15], 0)
    assert s.min() == 0 and s.max() == 255  # clipping


def test_tof_within_1cm_at_20db_without_multipath():
    us = UltrasonicSystem(corner_beacons(ROOM), ROOM, snr_db=20.0, seed=4, reflection_coefficient=0.0)
    errs = []
    for k, p in enumerate(_positions(25)):
        tof, ok = us.times_of_flight(us.acquire(p, k))
        assert ok.all()
        errs.append(tof * us.c_m_s - np.linalg.norm(us.beacons_m - p, axis=1))
    errs = np.abs(np.array(errs))
    assert errs.max() < 0.01
    assert np.sqrt(np.mean(errs**2)) < 0.003  # sub-sample interpolation: well below 3.4 mm/sample


def test_multipath_and_temperature():
    p = np.array([1.0, 3.0, 0.15])
    us = UltrasonicSystem(corner_beacons(ROOM), ROOM, snr_db=30.0, seed=1, reflection_coefficient=0.5)
    paths = us.paths(p)
    # line of sight + 4 walls + floor per beacon; the ceiling is behind the baffled emitters
    assert len(paths) == 4 * 6
    for j in range(4):
        mine = [(d, g) for i, d, g in paths if i == j]
        assert mine[0][0] == min(d for d, _ in mine)  # the line of sight comes first and earliest
        assert mine[0][1] > max(g for _, g in mine[1:])
    ranges, ok = us.ranges_m(us.acquire(p, 0))
    assert ok.all() and np.max(np.abs(ranges - np.linalg.norm(us.beacons_m - p, axis=1))) < 0.01
    # The receiver assuming 20 degC in 30 degC air underestimates every range by c20/c30.
    warm = UltrasonicSystem(corner_beacons(ROOM), ROOM, temperature_c=30.0, assumed_temperature_c=20.0,
                            snr_db=30.0, seed=1, reflection_coefficient=0.0)
    r, _ = warm.ranges_m(warm.acquire(p, 0))
    true = np.linalg.norm(warm.beacons_m - p, axis=1)
    assert np.allclose(r / true, speed_of_sound_m_s(20.0) / speed_of_sound_m_s(30.0), atol=1e-3)


def test_blocked_line_of_sight_is_missed_or_late():
    us = UltrasonicSystem(corner_beacons(ROOM), ROOM, snr_db=30.0, seed=2, blockage_probability=1.0)
    p = np.array([2.0, 1.0, 0.15])
    ranges, ok = us.ranges_m(us.acquire(p, 0))
    true = np.linalg.norm(us.beacons_m - p, axis=1)
    assert np.all(~ok | (ranges > true + 0.05))  # only reflections left: never a correct range


def test_bad_input():
    with pytest.raises(ConfigError):
        UltrasonicSystem(np.zeros((4, 2)), ROOM)
    with pytest.raises(ConfigError):
        UltrasonicSystem(corner_beacons(ROOM) + 10.0, ROOM)
    us = UltrasonicSystem(corner_beacons(ROOM), ROOM)
    with pytest.raises(ConfigError):
        us.acquire([5.0, 1.0, 0.1], 0)
    with pytest.raises(ConfigError):
        us.times_of_flight(np.zeros(10, dtype=np.uint8))
