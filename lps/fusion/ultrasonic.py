"""Ultrasonic LPS simulation: coded emission, propagation, MEMS microphone, matched filtering (§6.3.1).

The ULPS of the thesis (§6.3.1, [Ure18]): beacons at the room's corners emit, simultaneously (an IR
sync block starts every emission and the acquisition), a different Kasami code of 255 chips,
BPSK-modulated on a 41.667 kHz carrier with two carrier periods per symbol (12.24 ms); a MEMS
microphone (SPU0414HR5H-SB) is sampled at 100 kHz with 8 bits; matched filtering against each code
gives the times of flight (ToF), hence the ranges, hence the position by trilateration
(:mod:`lps.fusion.trilateration`).

Signal model (modelling choices, documented here because the thesis does not give them)
-----------------------------------------------------------------------------------------
* Emission: ``e_i(t) = c_i[floor(t / T_chip)] * sin(2 pi f_c t)``, ``T_chip = 2 / f_c``. Every chip
  holds whole carrier periods, so the waveform is continuous (phase flips at zero crossings).
* Transducers: emitter and receiver together are a zero-phase band-pass, a Gaussian magnitude of
  ``transducer_bandwidth_hz`` (-3 dB, default 20 kHz) around the carrier. Zero phase means the
  group delay is taken as calibrated out. Emitters are baffled pistons of radius
  ``transducer_radius_m`` aimed at ``beacon_aim_m`` (default: the floor centre):
  ``D(theta) = |2 J1(ka sin theta) / (ka sin theta)|`` for theta < 90 deg, 0 behind (a beacon on the
  ceiling does not radiate into it). The MEMS microphone is omnidirectional.
* Propagation: delay ``d / c`` with ``c = 331.3 sqrt(1 + T / 273.15)`` m/s, spherical spreading
  ``1 / d`` and atmospheric absorption (ISO 9613-1, 1.38 dB/m at 41.667 kHz, 20 degC, 50 % RH).
  Fractional delays are exact phase shifts in the frequency domain.
* Multipath: first-order image method over the six room surfaces, pressure reflection coefficient
  ``reflection_coefficient`` (walls and ceiling) and ``floor_reflection_coefficient``.
* Blockage: with probability ``blockage_probability`` per beacon and acquisition the line of sight
  is attenuated by ``blockage_loss_db`` (a person or the robot's own body), so the receiver may lock
  onto a reflection: that is how the real system's range outliers arise.
* Acquisition: ideal anti-aliasing (brick wall at f_s / 2, the emission is synthesised 10x
  oversampled and band-limited in the frequency domain), white Gaussian noise, then an 8-bit ADC
  that clips at ``+-full_scale`` (amplitude units: an on-axis direct path at 1 m has amplitude 1).
* SNR: ``snr_db`` is the per-sample SNR of an on-axis, unfiltered direct path at
  ``snr_reference_m`` (default 1 m) with no absorption: ``sigma_n^2 = (1 / d_ref)^2 / 2 / 10^(snr/10)``.
  The SNR of a given beacon therefore falls with its distance, as in the room.
* Synchronisation: all emissions start at t = 0 (the sync burst); a per-acquisition sync jitter
  ``sync_jitter_s`` (Gaussian sigma) shifts every ToF alike. The receiver converts ToF to range with
  the speed of sound at ``assumed_temperature_c`` (default: the true temperature).

Receiver: each code's template is the emission seen through the nominal transducer response; the
cross-correlation, computed in the frequency domain as an analytic signal, gives the envelope, the strongest peak in the admissible
lag window is found, an earlier peak of at least ``first_path_ratio`` of it (and above the
detection threshold) up to ``first_path_window_m`` of path earlier is preferred (the direct path
arrives first; off by default, ``first_path_ratio = 1``: in this channel model a reflection is
rarely stronger than an unblocked line of sight, and at low SNR the rule picks up sidelobes), and
a parabola through the envelope's three top samples gives the sub-sample delay.

Examples
--------
>>> import numpy as np
>>> from lps.fusion.ultrasonic import UltrasonicSystem, corner_beacons
>>> room = (4.0, 4.0, 3.4)
>>> us = UltrasonicSystem(corner_beacons(room), room, snr_db=20.0, seed=1, reflection_coefficient=0.0)
>>> p = np.array([1.2, 2.5, 0.15])
>>> ranges, ok = us.ranges_m(us.acquire(p, 0))
>>> bool(ok.all()), bool(np.max(np.abs(ranges - np.linalg.norm(us.beacons_m - p, axis=1))) < 0.01)
(True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.signal
import scipy.special

from lps import constants as K
from lps.codes import kasami
from lps.errors import ConfigError

__all__ = [
    "ToFDetection",
    "UltrasonicSystem",
    "atmospheric_absorption_db_per_m",
    "bpsk_sine_waveform",
    "corner_beacons",
    "room_bounds_m",
    "speed_of_sound_m_s",
]


def speed_of_sound_m_s(temperature_c):
    """Speed of sound in air, ``c = 331.3 * sqrt(1 + T / 273.15)`` m/s (T in degC).

    Examples
    --------
    >>> round(float(speed_of_sound_m_s(20.0)), 2)
    343.21
    """
    t = np.asarray(temperature_c, dtype=float)
    if np.any(t <= -273.15):
        raise ConfigError("temperature_c", f"must be above -273.15 degC, got {temperature_c!r}")
    return K.SPEED_OF_SOUND_0C_M_S * np.sqrt(1.0 + t / 273.15)


def atmospheric_absorption_db_per_m(frequency_hz, temperature_c=K.US_DEFAULT_TEMPERATURE_C,
                                    humidity_pct=K.US_DEFAULT_HUMIDITY_PCT, pressure_kpa=101.325):
    """Pure-tone atmospheric absorption of ISO 9613-1 (oxygen and nitrogen relaxation), dB/m.

    Examples
    --------
    >>> round(float(atmospheric_absorption_db_per_m(41_667.0)), 2)  # 20 degC, 50 % RH
    1.38
    >>> round(float(atmospheric_absorption_db_per_m(1_000.0)) * 1000, 1)  # ISO table: 4.7 dB/km
    4.7
    """
    if not 0.0 <= float(humidity_pct) <= 100.0:
        raise ConfigError("humidity_pct", f"must be in 0..100, got {humidity_pct!r}")
    f = np.asarray(frequency_hz, dtype=float)
    T = float(temperature_c) + 273.15
    T0, T01, pr = 293.15, 273.16, 101.325
    pa = float(pressure_kpa) / pr
    C = -6.8346 * (T01 / T) ** 1.261 + 4.6151
    h = float(humidity_pct) * 10.0**C / pa          # molar concentration of water vapour, %
    fr_o = pa * (24.0 + 4.04e4 * h * (0.02 + h) / (0.391 + h))
    fr_n = pa * (T / T0) ** -0.5 * (9.0 + 280.0 * h * np.exp(-4.170 * ((T / T0) ** (-1.0 / 3.0) - 1.0)))
    return 8.686 * f**2 * (
        1.84e-11 / pa * (T / T0) ** 0.5
        + (T / T0) ** -2.5 * (0.01275 * np.exp(-2239.1 / T) / (fr_o + f**2 / fr_o)
                              + 0.1068 * np.exp(-3352.0 / T) / (fr_n + f**2 / fr_n)))


def room_bounds_m(room) -> np.ndarray:
    """Room as a (3, 2) array of [min, max] per axis (metres).

    Accepts a size ``(Lx, Ly, Lz)`` (origin at a floor corner), a (3, 2) bounds array, or an object
    with a ``bounds_m`` or ``size_m`` attribute.
    """
    obj = getattr(room, "bounds_m", None)
    if obj is None:
        obj = getattr(room, "size_m", room)
    a = np.asarray(obj, dtype=float)
    if a.shape == (3,):
        a = np.stack([np.zeros(3), a], axis=1)
    if a.shape != (3, 2) or not np.all(np.isfinite(a)) or np.any(a[:, 1] <= a[:, 0]):
        raise ConfigError("room", f"expected a size (3,) or bounds (3, 2) with max > min, got {obj!r}")
    return a


def corner_beacons(room, inset_m: float = 0.1, below_ceiling_m: float = 0.05) -> np.ndarray:
    """Four US beacons at the room's corners, ``inset_m`` from both walls, just below the ceiling.

    The thesis puts the US beacons "at the corners of the room" (§6.3.1); the inset is ours.
    Order: (min x, min y), (max x, min y), (max x, max y), (min x, max y). Returns (4, 3) metres.
    """
    b = room_bounds_m(room)
    x0, x1 = b[0, 0] + inset_m, b[0, 1] - inset_m
    y0, y1 = b[1, 0] + inset_m, b[1, 1] - inset_m
    z = b[2, 1] - below_ceiling_m
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])


def bpsk_sine_waveform(code, t_s, carrier_hz=K.US_CARRIER_HZ, periods_per_chip=K.US_PERIODS_PER_CHIP):
    """BPSK with a sine carrier evaluated at times ``t_s``: ``c[floor(t / T_chip)] sin(2 pi f_c t)``.

    Zero outside ``0 <= t < L * T_chip`` (the thesis' Eq. 3.1 with a sine carrier and N_c periods
    per chip, in continuous time).
    """
    code = np.asarray(code, dtype=float)
    t = np.asarray(t_s, dtype=float)
    chip = np.floor(t * carrier_hz / periods_per_chip).astype(np.int64)
    inside = (chip >= 0) & (chip < code.size)
    out = np.zeros_like(t)
    out[inside] = code[chip[inside]] * np.sin(2.0 * np.pi * carrier_hz * t[inside])
    return out


@dataclass(frozen=True)
class ToFDetection:
    """Matched-filter result per beacon.

    ``tof_s`` is NaN where ``detected`` is False (missing, as image points are NaN rows);
    ``quality`` is the envelope peak over the RMS envelope of the search window outside +-2 chips
    of the peak (sidelobes, multiple-access interference and noise); detection needs
    ``quality >= detection_threshold``.
    """

    tof_s: np.ndarray
    detected: np.ndarray
    quality: np.ndarray
    peak_amplitude: np.ndarray


class UltrasonicSystem:
    """Simulated ULPS of §6.3.1: acquisition at a receiver position and ToF estimation.

    Parameters
    ----------
    beacons_m : (N, 3) array
        Nominal (surveyed) beacon positions, used by the receiver. The true positions add an
        optional survey error ``beacon_position_sigma_m`` drawn once from ``seed``.
    room : size (3,) or bounds (3, 2)
        The room (see :func:`room_bounds_m`), for the image sources and the search window.
    temperature_c : float
        True air temperature (propagation).
    snr_db : float
        Per-sample SNR of an on-axis direct path at ``snr_reference_m`` (see module docstring).
    seed : int or None
        Seeds the survey error; acquisition ``k`` draws its noise from ``(seed, k)`` so any
        acquisition is reproducible on its own.
    codes : (N, L) array, optional
        ±1 codes; default the first N codes of ``lps.codes.kasami(8)`` (255 chips).

    Other keyword parameters are described in the module docstring.
    """

    OVERSAMPLE = 10

    def __init__(self, beacons_m, room, temperature_c: float = K.US_DEFAULT_TEMPERATURE_C,
                 snr_db: float = 20.0, seed: int | None = None, *, codes=None,
                 carrier_hz: float = K.US_CARRIER_HZ, sample_rate_hz: float = K.US_SAMPLE_RATE_HZ,
                 periods_per_chip: int = K.US_PERIODS_PER_CHIP, adc_bits: int = K.US_ADC_BITS,
                 full_scale: float = 1.0, humidity_pct: float = K.US_DEFAULT_HUMIDITY_PCT,
                 absorption_db_per_m: float | None = None, reflection_coefficient: float = 0.5,
                 floor_reflection_coefficient: float | None = None, snr_reference_m: float = 1.0,
                 transducer_bandwidth_hz: float | None = 20_000.0,
                 transducer_radius_m: float | None = 0.004, beacon_aim_m=None,
                 assumed_temperature_c: float | None = None, sync_jitter_s: float = 0.0,
                 beacon_position_sigma_m: float = 0.0, blockage_probability: float = 0.0,
                 blockage_loss_db: float = 40.0, detection_threshold: float = 4.0,
                 first_path_ratio: float = 1.0, first_path_window_m: float = 1.5):
        b = np.asarray(beacons_m, dtype=float)
        if b.ndim != 2 or b.shape[1] != 3 or b.shape[0] < 1 or not np.all(np.isfinite(b)):
            raise ConfigError("beacons_m", f"expected a finite (N, 3) array, got shape {b.shape}")
        self.beacons_m = b
        self.room_bounds_m = room_bounds_m(room)
        if np.any(b < self.room_bounds_m[:, 0]) or np.any(b > self.room_bounds_m[:, 1]):
            raise ConfigError("beacons_m", "every beacon must be inside the room")
        n = b.shape[0]
        if codes is None:
            family = kasami(K.US_CODE_BITS)
            if n > family.shape[0]:
                raise ConfigError("beacons_m", f"{n} beacons but the Kasami-255 set has {family.shape[0]} codes")
            codes = family[:n]
        codes = np.asarray(codes, dtype=float)
        if codes.ndim != 2 or codes.shape[0] != n:
            raise ConfigError("codes", f"expected ({n}, L) codes, got shape {codes.shape}")
        self.codes = codes
        for key, val in (("carrier_hz", carrier_hz), ("sample_rate_hz", sample_rate_hz),
                         ("full_scale", full_scale), ("snr_reference_m", snr_reference_m)):
            if not np.isfinite(val) or val <= 0:
                raise ConfigError(key, f"must be positive, got {val!r}")
        if not 0.0 <= reflection_coefficient <= 1.0:
            raise ConfigError("reflection_coefficient", f"must be in [0, 1], got {reflection_coefficient!r}")
        if not 0.0 <= blockage_probability <= 1.0:
            raise ConfigError("blockage_probability", f"must be in [0, 1], got {blockage_probability!r}")
        if not 0.0 < first_path_ratio <= 1.0:
            raise ConfigError("first_path_ratio", f"must be in (0, 1], got {first_path_ratio!r}")
        if int(adc_bits) < 2:
            raise ConfigError("adc_bits", f"must be >= 2, got {adc_bits!r}")
        self.carrier_hz = float(carrier_hz)
        self.sample_rate_hz = float(sample_rate_hz)
        self.periods_per_chip = int(periods_per_chip)
        self.adc_bits = int(adc_bits)
        self.full_scale = float(full_scale)
        self.temperature_c = float(temperature_c)
        self.assumed_temperature_c = float(temperature_c if assumed_temperature_c is None else assumed_temperature_c)
        self.c_m_s = float(speed_of_sound_m_s(self.temperature_c))
        self.c_assumed_m_s = float(speed_of_sound_m_s(self.assumed_temperature_c))
        self.absorption_db_per_m = float(
            atmospheric_absorption_db_per_m(self.carrier_hz, self.temperature_c, humidity_pct)
            if absorption_db_per_m is None else absorption_db_per_m)
        self.reflection_coefficient = float(reflection_coefficient)
        self.floor_reflection_coefficient = float(
            reflection_coefficient if floor_reflection_coefficient is None else floor_reflection_coefficient)
        self.snr_db = float(snr_db)
        signal_power = 0.5 / float(snr_reference_m) ** 2
        self.noise_sigma = float(np.sqrt(signal_power / 10.0 ** (self.snr_db / 10.0)))
        self.transducer_radius_m = transducer_radius_m
        bounds = self.room_bounds_m
        aim = (np.array([bounds[0].mean(), bounds[1].mean(), bounds[2, 0]])
               if beacon_aim_m is None else np.asarray(beacon_aim_m, dtype=float))
        aim = np.broadcast_to(aim, b.shape) - b
        norms = np.linalg.norm(aim, axis=1, keepdims=True)
        if np.any(norms == 0):
            raise ConfigError("beacon_aim_m", "a beacon cannot aim at its own position")
        self.aim_unit = aim / norms
        self.sync_jitter_s = float(sync_jitter_s)
        self.blockage_probability = float(blockage_probability)
        self.blockage_gain = 10.0 ** (-float(blockage_loss_db) / 20.0)
        self.detection_threshold = float(detection_threshold)
        self.first_path_ratio = float(first_path_ratio)
        if not first_path_window_m >= 0:
            raise ConfigError("first_path_window_m", f"must be >= 0, got {first_path_window_m!r}")
        self.first_path_window_s = float(first_path_window_m) / speed_of_sound_m_s(self.temperature_c)
        self.seed = seed
        survey = np.random.default_rng(None if seed is None else [int(seed), 0x5EED])
        self.beacons_true_m = b + float(beacon_position_sigma_m) * survey.standard_normal(b.shape)
        self.beacon_position_sigma_m = float(beacon_position_sigma_m)

        self.chip_s = self.periods_per_chip / self.carrier_hz
        self.emission_s = self.codes.shape[1] * self.chip_s
        # Longest path worth listening for: a first-order reflection across the room's diagonal.
        diag = float(np.linalg.norm(np.diff(bounds, axis=1)))
        self.max_direct_tof_s = diag / self.c_m_s * 1.05
        self.n_samples = int(np.ceil((2.0 * diag / self.c_m_s + self.emission_s + 2e-3) * self.sample_rate_hz))
        self.n_fft = scipy.fft.next_fast_len(self.n_samples + 64, real=True)
        self._freq_hz = scipy.fft.rfftfreq(self.n_fft, 1.0 / self.sample_rate_hz)
        self._spectra = self._emission_spectra(transducer_bandwidth_hz)
        # Matched filters: the conjugate emission spectra. Multiplying by them and keeping the
        # positive frequencies (doubled) gives the analytic cross-correlation, whose magnitude is
        # the envelope, in one inverse FFT; lag l of the circular result is a delay of l / f_s.
        self._mf = np.conj(self._spectra)
        self._template_energy = np.sum(scipy.fft.irfft(self._spectra, self.n_fft, axis=1) ** 2, axis=1)
        self._min_samples = int(np.ceil((self.max_direct_tof_s + self.emission_s) * self.sample_rate_hz))

    # --- forward model ------------------------------------------------------------------------
    def _emission_spectra(self, bandwidth_hz) -> np.ndarray:
        """Spectra (N, n_fft // 2 + 1) of the emissions at f_s, band-limited (anti-aliasing, transducers)."""
        os_ = self.OVERSAMPLE
        t_hi = np.arange(self.n_fft * os_) / (self.sample_rate_hz * os_)
        spectra = []
        for code in self.codes:
            e = bpsk_sine_waveform(code, t_hi, self.carrier_hz, self.periods_per_chip)
            # The low-rate bins are the first n_fft // 2 + 1 bins of the oversampled spectrum:
            # keeping only them is an ideal anti-aliasing filter followed by decimation.
            spectra.append(scipy.fft.rfft(e)[: self.n_fft // 2 + 1] / os_)
        spectra = np.array(spectra)
        spectra[:, -1] = 0.0  # Nyquist bin of an even n_fft: drop rather than alias
        if bandwidth_hz is not None:
            if bandwidth_hz <= 0:
                raise ConfigError("transducer_bandwidth_hz", f"must be positive or None, got {bandwidth_hz!r}")
            # Gaussian magnitude with -3 dB at +-bandwidth/2: exp(-ln2/2 ((f-fc)/(B/2))^2).
            x = (self._freq_hz - self.carrier_hz) / (0.5 * bandwidth_hz)
            spectra *= np.exp(-0.5 * np.log(2.0) * x**2)
        return spectra

    def _directivity(self, i: int, direction) -> np.ndarray:
        """Baffled-piston pressure directivity of beacon i toward unit vectors ``direction`` (M, 3)."""
        cos_t = direction @ self.aim_unit[i]
        if self.transducer_radius_m is None:
            return np.where(cos_t > 0, 1.0, 0.0)
        ka = 2.0 * np.pi * self.carrier_hz / self.c_m_s * float(self.transducer_radius_m)
        x = ka * np.sqrt(np.clip(1.0 - cos_t**2, 0.0, 1.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(x > 1e-9, 2.0 * scipy.special.j1(x) / x, 1.0)
        return np.where(cos_t > 0, np.abs(d), 0.0)

    def paths(self, position_m) -> list[tuple[int, float, float]]:
        """Propagation paths ``(beacon index, delay_s, amplitude)``, beacon by beacon: the line of sight
        first (always present, amplitude 0 if the receiver is behind the beacon), then the images.

        Images are taken of the receiver (equivalent to image sources, and the emission direction is
        then simply toward the image).
        """
        p = self._check_position(position_m)
        out = []
        surfaces = []
        if self.reflection_coefficient > 0 or self.floor_reflection_coefficient > 0:
            for axis in range(3):
                for side in range(2):
                    coef = (self.floor_reflection_coefficient if (axis == 2 and side == 0)
                            else self.reflection_coefficient)
                    if coef > 0:
                        img = p.copy()
                        img[axis] = 2.0 * self.room_bounds_m[axis, side] - p[axis]
                        surfaces.append((img, coef))
        alpha_np_per_m = self.absorption_db_per_m / 20.0 * np.log(10.0)
        for i, b in enumerate(self.beacons_true_m):
            for target, coef in [(p, 1.0)] + surfaces:
                v = target - b
                d = float(np.linalg.norm(v))
                gain = coef * float(self._directivity(i, (v / d)[None, :])[0]) * np.exp(-alpha_np_per_m * d) / d
                if gain > 0 or coef == 1.0 and target is p:  # keep the line of sight first, even if 0
                    out.append((i, d / self.c_m_s, gain))
        return out

    def _check_position(self, position_m) -> np.ndarray:
        p = np.asarray(position_m, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ConfigError("position_m", f"expected a finite (3,) position, got {position_m!r}")
        lo, hi = self.room_bounds_m[:, 0], self.room_bounds_m[:, 1]
        if np.any(p < lo) or np.any(p > hi):
            raise ConfigError("position_m", f"receiver {p.tolist()} is outside the room {self.room_bounds_m.tolist()}")
        return p

    def rng(self, k: int) -> np.random.Generator:
        """Random generator of acquisition k (independent of the order acquisitions are made)."""
        return np.random.default_rng(None if self.seed is None else [int(self.seed), int(k)])

    def received(self, position_m, k: int = 0, noise: bool = True) -> np.ndarray:
        """Analogue microphone signal (n_samples,) in amplitude units, before the ADC."""
        rng = self.rng(k)
        jitter = self.sync_jitter_s * rng.standard_normal() if self.sync_jitter_s > 0 else 0.0
        blocked = rng.random(self.beacons_m.shape[0]) < self.blockage_probability
        paths = self.paths(position_m)
        idx = np.array([i for i, _, _ in paths], dtype=int)
        delay = np.array([d for _, d, _ in paths]) + jitter
        gain = np.array([g for _, _, g in paths])
        first = np.r_[True, idx[1:] != idx[:-1]]  # the first path of each beacon is its line of sight
        gain = np.where(first & blocked[idx], gain * self.blockage_gain, gain)
        # Channel transfer function per beacon: sum of delayed, scaled copies (exact fractional delays).
        phasors = gain[:, None] * np.exp(-2j * np.pi * delay[:, None] * self._freq_hz[None, :])
        channel = np.zeros_like(self._spectra)
        np.add.at(channel, idx, phasors)
        spec = np.sum(channel * self._spectra, axis=0)
        x = scipy.fft.irfft(spec, self.n_fft)[: self.n_samples]
        if noise and self.noise_sigma > 0:
            x = x + self.noise_sigma * rng.standard_normal(x.size)
        return x

    def quantise(self, x) -> np.ndarray:
        """8-bit ADC (unsigned, mid-scale 2^(b-1)) clipping at ``+-full_scale``."""
        half = 2 ** (self.adc_bits - 1)
        codes = np.round(half + np.asarray(x) * (half - 1) / self.full_scale)
        dtype = np.uint8 if self.adc_bits <= 8 else np.uint16
        return np.clip(codes, 0, 2 * half - 1).astype(dtype)

    def acquire(self, position_m, k: int = 0) -> np.ndarray:
        """Samples (n_samples,) of the 8-bit acquisition started by sync burst k at the receiver."""
        return self.quantise(self.received(position_m, k))

    # --- receiver -----------------------------------------------------------------------------
    def detect(self, samples) -> ToFDetection:
        """Matched filtering of an acquisition: ToF per beacon with sub-sample interpolation."""
        s = np.asarray(samples)
        if s.ndim != 1 or s.size < self._min_samples:
            raise ConfigError("samples", f"expected a 1-D acquisition of >= {self._min_samples} samples, got {s.shape}")
        half = 2 ** (self.adc_bits - 1)
        x = (s.astype(float) - half) * self.full_scale / (half - 1)
        x = x[: self.n_fft]
        n_b = self.beacons_m.shape[0]
        tof = np.full(n_b, np.nan)
        quality = np.zeros(n_b)
        amp = np.zeros(n_b)
        fs = self.sample_rate_hz
        X = scipy.fft.rfft(x, self.n_fft)
        Z = np.zeros((n_b, self.n_fft), dtype=complex)
        Z[:, : X.size] = X[None, :] * self._mf
        Z[:, 1:(self.n_fft + 1) // 2] *= 2.0  # one-sided spectrum: analytic signal
        envs = np.abs(scipy.fft.ifft(Z, axis=1))
        lo, hi = 1, int(np.ceil(self.max_direct_tof_s * fs)) + 2
        for i in range(n_b):
            env = envs[i]
            win = env[lo:hi]
            j = int(np.argmax(win))
            peak = float(win[j])
            # Background: the window without +-2 chips around the peak (sidelobes, MAI, noise).
            guard = int(np.ceil(2.0 * self.chip_s * fs))
            rest = np.concatenate([win[: max(j - guard, 0)], win[j + guard + 1:]])
            rms = float(np.sqrt(np.mean(rest**2))) if rest.size else 0.0
            if rms <= 0 or peak / rms < self.detection_threshold:
                quality[i] = 0.0 if rms <= 0 else peak / rms
                continue
            # Prefer an earlier local maximum that is strong enough: the direct path comes first.
            j0 = max(j - int(np.ceil(self.first_path_window_s * fs)), 0)
            early = win[j0:j]
            if early.size > 2:
                floor = max(self.first_path_ratio * peak, self.detection_threshold * rms)
                cand = np.flatnonzero((early[1:-1] >= early[:-2]) & (early[1:-1] > early[2:])
                                      & (early[1:-1] >= floor)) + 1
                if cand.size:
                    j = j0 + int(cand[0])
                    peak = float(win[j])
            kk = lo + j
            y0, y1, y2 = env[kk - 1], env[kk], env[kk + 1]  # lo >= 1 and hi < n_fft keep these inside
            den = y0 - 2.0 * y1 + y2
            frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
            frac = float(np.clip(frac, -0.5, 0.5))
            tof[i] = (kk + frac) / fs
            quality[i] = peak / rms
            amp[i] = peak / float(self._template_energy[i])
        return ToFDetection(tof_s=tof, detected=np.isfinite(tof), quality=quality, peak_amplitude=amp)

    def times_of_flight(self, samples) -> tuple[np.ndarray, np.ndarray]:
        """``(tof_s (N,), detected (N,) bool)``; undetected ToFs are NaN."""
        d = self.detect(samples)
        return d.tof_s, d.detected

    def range_sigma_m(self) -> float:
        """The range noise model from the system's own specification (metres, one sigma per range):
        the ToF's sample quantisation ``c / f_s / sqrt(12)`` (the sub-sample interpolation does better at
        high SNR: this is the bound without it), the sync jitter ``c sigma_sync`` and the beacon survey
        error ``beacon_position_sigma_m`` (isotropic: the same sigma along any line of sight), added in
        quadrature. What it leaves out (reflections, temperature) shows in the residuals."""
        c = self.c_assumed_m_s
        return float(np.sqrt((c / self.sample_rate_hz) ** 2 / 12.0 + (c * self.sync_jitter_s) ** 2
                             + self.beacon_position_sigma_m ** 2))

    def ranges_m(self, samples) -> tuple[np.ndarray, np.ndarray]:
        """``(ranges_m (N,), detected (N,))``: ToF times the speed of sound the receiver assumes."""
        tof, ok = self.times_of_flight(samples)
        return tof * self.c_assumed_m_s, ok
