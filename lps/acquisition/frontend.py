"""Receiver analogue front end: QADA channel combination, 2–75 kHz band-pass, programmable gain, AGC,
12-bit ADC (thesis §3.1.2, Figs. 3.5, 3.7, 3.8; Eqs. 4.1–4.2).

Signal chain, per acquisition frame
-----------------------------------
1. **Channel combination** (numerators of Eqs. 4.1–4.2), from the four transimpedance outputs
   ``v1..v4`` (quadrants as in :mod:`lps.conventions`):
   ``v_sum = v1 + v2 + v3 + v4``, ``v_LR = (v2 + v3) - (v1 + v4)``, ``v_BT = (v3 + v4) - (v1 + v2)``.
2. **Band-pass** 2–75 kHz (the thesis' inverted band-pass, Fig. 3.7), modelled as a digital Butterworth
   band-pass of prototype order 2 (a 4th-order band-pass, ``scipy.signal.butter(2, [2e3, 75e3],
   "bandpass", fs=250e3, output="sos")``), run causally like the analogue filter. It attenuates 100 Hz
   mains flicker by 52 dB, 200 Hz by 40 dB, and passes the 25 kHz carrier at 0 dB. The three channels go
   through the *same* filter, so ratios of channels (``p_x = v_LR / v_sum``) are preserved exactly.
   The analogue filter runs continuously; to emulate that, its state starts at the steady state of each
   channel's first input sample (``sosfilt_zi``), and callers may prepend ``n_preroll`` samples of what
   the receiver saw before the sync (ambient light, noise): they settle the filter and are dropped.
3. **Programmable gain** per channel from a 256-step digital potentiometer (SPI, [Inc03]):
   ``gain = gain_min + step * (gain_max - gain_min) / (n_steps - 1)``, step ∈ 0..n_steps−1
   (a potentiometer in the feedback of an inverting stage gives a gain linear in the step; defaults
   ``gain_min = 1``, ``gain_max = 256``, i.e. ``gain = 1 + step``).
4. **ADC**, 12 bit, clipped at 4000 (4096 reduced for safety, §3.1.2):
   ``code = clip(round(adc_offset + gain * v * codes_per_volt), 0, 4000)`` as int16, ``adc_offset = 2000``
   (mid-scale: the band-passed signals are bipolar) and ``codes_per_volt = 1000`` (so ±2 V at the ADC
   input span the range). A channel is *saturated* when any code reached 0 or 4000.
5. **AGC** (Fig. 3.8), independent per channel, applied *after* a frame to the gain of the next one (the
   gain used for a frame is the one set before it and travels with the frame). The thesis' ``maxValue``
   is a raw ADC code (ranges up to 4000), so we measure it as
   ``max_value = adc_offset + max|code - adc_offset|`` (the peak code of a bipolar signal, mirrored for
   negative peaks). Then, with the thesis ranges (``lps.constants.AGC_RANGES``):
   ``max_value < 3000 → step += 20``, ``3000 ≤ max_value < 3500 → step += 10``,
   ``3500 ≤ max_value < 4000 → step += 1``. The thesis gives no decrease rule; ours: when a channel
   saturated, its gain is lowered to ``agc_down_factor`` (0.85) of its value, rounded down to a step (at
   least one step). The clipped frame's true peak is unknown but only just above full scale (the gain
   crept up by one step), and 0.85 puts it back inside the top range (1500–2000 codes from mid-scale is
   a 25 % span) at any gain — a fixed number of steps would not, the gain law being linear. Steps are
   clamped to 0..n_steps−1. With the thesis ranges the top range keeps creeping up by one step per frame
   until a frame saturates, then drops: a slow limit cycle whose saturated frames are flagged
   (``saturated``); ``agc_ranges=((3000, 20), (3500, 10), (4000, 0))`` holds the gain instead.
   ``fixed_gains`` disables the AGC. This is ``agc_mode = "thesis"`` (the default).
6. **Headroom AGC** (``agc_mode = "headroom"``). Holding anywhere up to full scale aims at the edge: when
   noise dominates a channel (v_LR, v_BT at 10 dB), the frame's peak is the maximum of N noisy samples,
   and it fluctuates from frame to frame (extreme-value statistics: its spread is ~σ·π/√6/√(2 ln N),
   ~7 % of its value for N = 11560), so a gain held at a peak of 3900 clips in a good fraction of
   frames. For N iid Gaussian samples of standard deviation σ, ``P(max|x| ≤ c) = (1 − 2Q(c/σ))^N ≈
   exp(−2N·Q(c/σ))``, so the q-quantile of the peak is ``σ·d(q)`` with ``d(q) = Q⁻¹(−ln q / 2N)``, and a
   peak of ``σ·d_p``, ``d_p = Q⁻¹(p / 2N)``, is exceeded with probability p (``agc_clip_probability``,
   default 1e-3 per channel and frame). The level the AGC must not hold beyond is the one whose *median*
   peak clips with probability p: ``m_hi = half·d(0.5)/d_p`` from mid-scale (``half = min(adc_offset,
   adc_full_scale − adc_offset)``); the hold band below it is as wide as the peak's own 2 %–98 % range,
   ``m_lo = m_hi·d(0.02)/d(0.98)``, so a held gain is not pushed around by that fluctuation. For
   N = 11560 and p = 1e-3: maxValue 3124–3499 (the thesis' 3500 is this ``m_hi``). Rules: saturated →
   the 0.85 decrease above; ``max_value ≥ m_hi`` → the gain scaled to put the peak at the band's centre
   ``sqrt(m_lo·m_hi)`` (at least one step down); ``m_lo ≤ max_value < m_hi`` → hold; below ``m_lo`` → the
   ``agc_ranges`` increment, capped at the step whose expected peak stays below ``m_hi``. A channel whose
   peak is signal (high SNR) fluctuates less than noise, so the band is conservative there.
   :func:`headroom_levels` computes the band.

Examples
--------
>>> import numpy as np
>>> fe = FrontEnd(fixed_gains=(10.0, 10.0, 10.0))
>>> t = np.arange(2000) / 250e3
>>> q = np.tile(0.01 * np.sin(2 * np.pi * 25e3 * t), (4, 1))
>>> acq = fe.acquire(q)
>>> acq.samples.dtype.name, acq.samples.shape, acq.gains.tolist()
('int16', (3, 2000), [10.0, 10.0, 10.0])
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from lps import constants as C
from lps.errors import ConfigError

__all__ = ["AGC_MODES", "AcquiredFrame", "FrontEnd", "FrontEndOptions", "bandpass_sos", "combine_quadrants",
           "headroom_levels"]

AGC_MODES = ("thesis", "headroom")


@functools.lru_cache(maxsize=64)
def headroom_levels(n_samples: int, clip_probability: float = 1e-3, adc_offset: float = 2000.0,
                    adc_full_scale: float = float(C.ADC_FULL_SCALE)) -> tuple[float, float]:
    """``(lo, hi)``: the headroom AGC's hold band in maxValue codes (module docstring, item 6).

    Examples
    --------
    >>> lo, hi = headroom_levels(11560, 1e-3)
    >>> round(lo), round(hi)
    (3124, 3499)
    """
    from scipy.stats import norm

    n = int(n_samples)
    if n < 2 or not 0 < clip_probability < 1:
        raise ConfigError("agc_clip_probability", f"need n_samples >= 2 and 0 < p < 1, got {n}, {clip_probability}")
    half = min(adc_offset, adc_full_scale - adc_offset)
    d = lambda q: float(norm.isf(-math.log(q) / (2 * n)))          # peak quantile / σ
    hi = half * d(0.5) / float(norm.isf(clip_probability / (2 * n)))
    lo = hi * d(0.02) / d(0.98)
    return adc_offset + lo, adc_offset + hi


def combine_quadrants(quadrant_volts: np.ndarray) -> np.ndarray:
    """``[v_sum, v_LR, v_BT]`` (3, n) from the quadrant voltages ``v1..v4`` (4, n) (Eqs. 4.1–4.2 numerators).

    Examples
    --------
    >>> combine_quadrants(np.array([[1.0], [2.0], [3.0], [4.0]])).ravel().tolist()
    [10.0, 0.0, 4.0]
    """
    q = np.asarray(quadrant_volts, dtype=float)
    if q.ndim != 2 or q.shape[0] != 4:
        raise ConfigError("quadrant_volts", f"expected shape (4, n), got {q.shape}")
    v1, v2, v3, v4 = q
    return np.stack([v1 + v2 + v3 + v4, (v2 + v3) - (v1 + v4), (v3 + v4) - (v1 + v2)])


def bandpass_sos(low_hz: float = C.BANDPASS_LOW_HZ, high_hz: float = C.BANDPASS_HIGH_HZ,
                 sample_rate_hz: float = C.SAMPLE_RATE_HZ, order: int = 2) -> np.ndarray:
    """Second-order sections of the receiver band-pass (Butterworth, prototype ``order``).

    The design is cached (a few ms of scipy per call; Monte Carlo runs build thousands of front ends):
    each call returns a fresh copy of it."""
    if not (0 < low_hz < high_hz < sample_rate_hz / 2):
        raise ConfigError("bandpass", f"need 0 < low ({low_hz}) < high ({high_hz}) < fs/2 ({sample_rate_hz / 2})")
    return _butter_bandpass(int(order), float(low_hz), float(high_hz), float(sample_rate_hz)).copy()


@functools.lru_cache(maxsize=32)
def _butter_bandpass(order: int, low_hz: float, high_hz: float, sample_rate_hz: float) -> np.ndarray:
    return signal.butter(order, [low_hz, high_hz], btype="bandpass", fs=sample_rate_hz, output="sos")


@dataclass
class AcquiredFrame:
    """One frame out of the front end: what :class:`lps.acquisition.frame.RawFrameData` needs."""

    samples: np.ndarray          # (3, n) int16 ADC codes [v_sum, v_LR, v_BT]
    gains: np.ndarray            # (3,) gain used for this frame (set before it)
    adc_offset: float
    codes_per_volt: float
    saturated: np.ndarray        # (3,) bool: a code reached 0 or the full scale
    adc_full_scale: float = float(C.ADC_FULL_SCALE)
    max_value: np.ndarray = field(default_factory=lambda: np.zeros(3))   # (3,) AGC maxValue (codes)
    steps: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=int))  # (3,) pot steps used
    clipped_samples: np.ndarray | None = None   # (3,) codes at 0 or the full scale per channel

    def to_raw_frame(self, receiver_id: str, frame_seq: int, acq_time_ns: int, **kwargs):
        """A :class:`~lps.acquisition.frame.RawFrameData` with these samples (extra fields by keyword)."""
        from lps.acquisition.frame import RawFrameData

        return RawFrameData(receiver_id=receiver_id, frame_seq=int(frame_seq), acq_time_ns=int(acq_time_ns),
                            samples=self.samples, gains=np.asarray(self.gains, dtype=float),
                            adc_offset=float(self.adc_offset), adc_full_scale=float(self.adc_full_scale),
                            codes_per_volt=float(self.codes_per_volt), saturated=self.saturated.copy(),
                            clipped_samples=None if self.clipped_samples is None else self.clipped_samples.copy(),
                            **kwargs)


_OPTION_KEYS = ("sample_rate_hz", "low_hz", "high_hz", "filter_order", "codes_per_volt", "adc_offset",
                "adc_full_scale", "gain_min", "gain_max", "n_steps", "initial_steps", "fixed_gains",
                "agc_ranges", "agc_down_factor", "bandpass", "agc_mode", "agc_clip_probability")


@dataclass(frozen=True)
class FrontEndOptions:
    """Parameters of :class:`FrontEnd` (defaults: thesis §3.1.2 where it gives them, documented above)."""

    sample_rate_hz: float = C.SAMPLE_RATE_HZ
    low_hz: float = C.BANDPASS_LOW_HZ
    high_hz: float = C.BANDPASS_HIGH_HZ
    filter_order: int = 2
    bandpass: bool = True
    codes_per_volt: float = 1000.0
    adc_offset: float = 2000.0
    adc_full_scale: float = float(C.ADC_FULL_SCALE)
    gain_min: float = 1.0
    gain_max: float = 256.0
    n_steps: int = 256
    initial_steps: tuple = (0, 0, 0)
    fixed_gains: tuple | None = None
    agc_ranges: tuple = C.AGC_RANGES
    agc_down_factor: float = 0.85
    agc_mode: str = "thesis"
    agc_clip_probability: float = 1e-3

    @classmethod
    def from_dict(cls, d: dict | None, prefix: str = "frontend", source: str | None = None) -> FrontEndOptions:
        """Options from a TOML table; unknown keys raise ConfigError naming the key."""
        d = dict(d or {})
        for key in d:
            if key not in _OPTION_KEYS:
                raise ConfigError(f"{prefix}.{key}", f"unknown key; expected one of {', '.join(_OPTION_KEYS)}",
                                  source)
        kw = {}
        for key, value in d.items():
            if key in ("initial_steps", "fixed_gains"):
                value = None if value is None else tuple(value)
            elif key == "agc_ranges":
                value = tuple(tuple(r) for r in value)
            kw[key] = value
        opts = cls(**kw)
        opts.validate(prefix, source)
        return opts

    def validate(self, prefix: str = "frontend", source: str | None = None) -> None:
        def bad(key, msg):
            raise ConfigError(f"{prefix}.{key}", msg, source)

        if not (self.codes_per_volt > 0):
            bad("codes_per_volt", f"must be > 0, got {self.codes_per_volt}")
        if not (0 < self.adc_offset < self.adc_full_scale):
            bad("adc_offset", f"must lie inside (0, adc_full_scale={self.adc_full_scale}), got {self.adc_offset}")
        if self.adc_full_scale > 2 ** C.ADC_BITS - 1:
            bad("adc_full_scale", f"a {C.ADC_BITS}-bit ADC tops out at {2 ** C.ADC_BITS - 1}")
        if not (0 < self.gain_min < self.gain_max):
            bad("gain_min", f"need 0 < gain_min < gain_max, got {self.gain_min}, {self.gain_max}")
        if int(self.n_steps) < 2:
            bad("n_steps", f"must be >= 2, got {self.n_steps}")
        if len(self.initial_steps) != 3 or not all(0 <= int(s) < self.n_steps for s in self.initial_steps):
            bad("initial_steps", f"need 3 steps in 0..{self.n_steps - 1}, got {self.initial_steps}")
        if self.fixed_gains is not None and (len(self.fixed_gains) != 3
                                             or not all(np.isfinite(g) and g > 0 for g in self.fixed_gains)):
            bad("fixed_gains", f"need 3 positive gains, got {self.fixed_gains}")
        bounds = [r[0] for r in self.agc_ranges]
        if any(len(r) != 2 for r in self.agc_ranges) or bounds != sorted(bounds):
            bad("agc_ranges", f"need increasing (upper_bound, increment) pairs, got {self.agc_ranges}")
        if not 0 < self.agc_down_factor < 1:
            bad("agc_down_factor", f"must be in (0, 1), got {self.agc_down_factor}")
        if self.agc_mode not in AGC_MODES:
            bad("agc_mode", f"expected one of {', '.join(AGC_MODES)}, got {self.agc_mode!r}")
        if not 0 < self.agc_clip_probability < 1:
            bad("agc_clip_probability", f"must be in (0, 1), got {self.agc_clip_probability}")
        bandpass_sos(self.low_hz, self.high_hz, self.sample_rate_hz, self.filter_order)


class FrontEnd:
    """Band-pass, programmable gain with AGC, and 12-bit ADC of the three QADA channels (§3.1.2).

    Parameters
    ----------
    options : FrontEndOptions, optional
    **overrides
        Any :class:`FrontEndOptions` field, e.g. ``FrontEnd(fixed_gains=(5, 20, 20))``.

    Notes
    -----
    State: the potentiometer step of each channel. :meth:`acquire` uses the current steps and then updates
    them (AGC); :attr:`steps` may be read or set (e.g. to replay a simulation from a stored state).
    """

    def __init__(self, options: FrontEndOptions | None = None, **overrides):
        opts = options or FrontEndOptions()
        if overrides:
            kw = {k: getattr(opts, k) for k in opts.__dataclass_fields__}
            kw.update(overrides)
            opts = FrontEndOptions(**kw)
        opts.validate()
        self.options = opts
        self._sos = bandpass_sos(opts.low_hz, opts.high_hz, opts.sample_rate_hz, opts.filter_order)
        self._zi = signal.sosfilt_zi(self._sos)          # (n_sections, 2) steady state for a unit step
        self.steps = np.array([int(s) for s in opts.initial_steps], dtype=int)

    # --- gain law ----------------------------------------------------------------------------------
    def gain_of_step(self, step) -> np.ndarray:
        """Potentiometer gain law ``gain_min + step * (gain_max - gain_min) / (n_steps - 1)``."""
        o = self.options
        return o.gain_min + np.asarray(step, dtype=float) * (o.gain_max - o.gain_min) / (o.n_steps - 1)

    def step_of_gain(self, gain: float) -> int:
        """The largest step whose gain does not exceed ``gain`` (clamped to 0..n_steps−1)."""
        o = self.options
        step = np.floor((gain - o.gain_min) * (o.n_steps - 1) / (o.gain_max - o.gain_min) + 1e-9)
        return int(np.clip(step, 0, o.n_steps - 1))

    @property
    def gains(self) -> np.ndarray:
        """(3,) gains the next frame will be acquired with."""
        if self.options.fixed_gains is not None:
            return np.asarray(self.options.fixed_gains, dtype=float)
        return self.gain_of_step(self.steps)

    # --- signal chain -----------------------------------------------------------------------------
    def filter(self, channels: np.ndarray) -> np.ndarray:
        """Band-pass (3, n) channels, each from the steady state of its first sample."""
        x = np.asarray(channels, dtype=float)
        if not self.options.bandpass:
            return x
        zi = self._zi[:, None, :] * x[None, :, 0:1]      # (n_sections, 3, 2)
        y, _ = signal.sosfilt(self._sos, x, axis=-1, zi=zi)
        return y

    def digitise(self, volts: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ADC codes (3, n) int16 and saturation flags (3,) of band-passed volts at the given gains
        (:meth:`clipped_counts` counts the clipped samples)."""
        o = self.options
        codes = (np.asarray(gains, dtype=float)[:, None] * o.codes_per_volt) * np.asarray(volts, dtype=float)
        codes += o.adc_offset
        np.rint(codes, out=codes)
        np.clip(codes, 0.0, o.adc_full_scale, out=codes)
        codes = codes.astype(np.int16)
        saturated = (codes.max(axis=1) >= o.adc_full_scale) | (codes.min(axis=1) <= 0)
        return codes, saturated

    def clipped_counts(self, codes: np.ndarray) -> np.ndarray:
        """(3,) number of codes per channel at 0 or the full scale (the clipped samples)."""
        return ((codes >= self.options.adc_full_scale) | (codes <= 0)).sum(axis=1).astype(np.int64)

    def max_value(self, codes: np.ndarray) -> np.ndarray:
        """(3,) the AGC's ``maxValue``: ``adc_offset + max|code - adc_offset|`` per channel."""
        off = self.options.adc_offset
        return off + np.maximum(codes.max(axis=1) - off, off - codes.min(axis=1))

    def agc_update(self, max_value: np.ndarray, saturated: np.ndarray, n_samples: int | None = None) -> np.ndarray:
        """Next steps from this frame's ``maxValue`` and saturation (Fig. 3.8, rules in the module doc;
        ``agc_mode = "headroom"`` needs the frame's ``n_samples``)."""
        o = self.options
        inc = np.zeros(3, dtype=int)
        headroom = o.agc_mode == "headroom"
        if headroom:
            if n_samples is None:
                raise ConfigError("n_samples", "the headroom AGC needs the frame's sample count")
            lo, hi = headroom_levels(int(n_samples), float(o.agc_clip_probability), float(o.adc_offset),
                                     float(o.adc_full_scale))
        for c in range(3):
            if saturated[c]:
                target = self.step_of_gain(o.agc_down_factor * float(self.gain_of_step(self.steps[c])))
                inc[c] = min(target - int(self.steps[c]), -1)
                continue
            if headroom and max_value[c] >= lo:
                if max_value[c] >= hi:     # peak at the band's centre, at least one step down
                    g = float(self.gain_of_step(self.steps[c]))
                    centre = math.sqrt((lo - o.adc_offset) * (hi - o.adc_offset))
                    target = self.step_of_gain(g * centre / (max_value[c] - o.adc_offset))
                    inc[c] = min(target - int(self.steps[c]), -1)
                continue                   # in the band: hold
            for upper, step in o.agc_ranges:
                if max_value[c] < upper:
                    inc[c] = int(step)
                    break
            if headroom:                   # never past the step whose expected peak reaches hi
                m = max(float(max_value[c]) - o.adc_offset, 1.0)
                cap = self.step_of_gain(float(self.gain_of_step(self.steps[c])) * (hi - o.adc_offset) / m)
                inc[c] = max(min(inc[c] if inc[c] > 0 else 1, cap - int(self.steps[c])), 0)
        self.steps = np.clip(self.steps + inc, 0, o.n_steps - 1)
        return self.steps

    def acquire(self, quadrant_volts: np.ndarray, n_preroll: int = 0) -> AcquiredFrame:
        """Acquire one frame from the four quadrant voltages (4, n_preroll + n) at the transimpedance outputs.

        The first ``n_preroll`` samples only settle the band-pass and are dropped. Returns the frame
        acquired with the gains set before it, then updates the AGC (unless ``fixed_gains``).
        """
        q = np.asarray(quadrant_volts, dtype=float)
        if q.ndim != 2 or q.shape[0] != 4:
            raise ConfigError("quadrant_volts", f"expected shape (4, n), got {q.shape}")
        if not 0 <= int(n_preroll) < q.shape[1]:
            raise ConfigError("n_preroll", f"must be in 0..{q.shape[1] - 1}, got {n_preroll}")
        if not np.all(np.isfinite(q)):
            raise ConfigError("quadrant_volts", "non-finite samples")
        return self.acquire_filtered(self.filter(combine_quadrants(q))[:, int(n_preroll):])

    def acquire_filtered(self, channels_v: np.ndarray) -> AcquiredFrame:
        """The rest of :meth:`acquire` from already band-passed channels ``[v_sum, v_LR, v_BT]`` (3, n) volts
        (preroll dropped): gains, ADC, AGC. The simulator's fast path filters the emission once and the
        noise per frame (the filter is linear) and enters here."""
        y = np.asarray(channels_v)
        if y.ndim != 2 or y.shape[0] != 3:
            raise ConfigError("channels_v", f"expected shape (3, n), got {y.shape}")
        gains = self.gains.copy()
        steps = self.steps.copy()
        codes, saturated = self.digitise(y, gains)
        mv = self.max_value(codes)
        if self.options.fixed_gains is None:
            self.agc_update(mv, saturated, codes.shape[1])
        o = self.options
        return AcquiredFrame(samples=codes, gains=gains, adc_offset=float(o.adc_offset),
                             codes_per_volt=float(o.codes_per_volt), saturated=saturated,
                             adc_full_scale=float(o.adc_full_scale), max_value=mv, steps=steps,
                             clipped_samples=self.clipped_counts(codes) if saturated.any()
                             else np.zeros(3, dtype=np.int64))

    def acquire_digitised(self, codes: np.ndarray, code_max, code_min, clipped) -> AcquiredFrame:
        """The rest of :meth:`acquire_filtered` from codes (3, n) int16 already digitised at :attr:`gains`
        (:meth:`digitise`), with their largest and smallest code and clipped-sample count per channel (3,)
        (the simulator's compiled fast path computes them in the same pass): saturation, maxValue, AGC."""
        o = self.options
        gains = self.gains.copy()
        steps = self.steps.copy()
        code_max, code_min = np.asarray(code_max), np.asarray(code_min)
        saturated = (code_max >= o.adc_full_scale) | (code_min <= 0)
        mv = o.adc_offset + np.maximum(code_max - o.adc_offset, o.adc_offset - code_min)
        if o.fixed_gains is None:
            self.agc_update(mv, saturated, codes.shape[1])
        return AcquiredFrame(samples=codes, gains=gains, adc_offset=float(o.adc_offset),
                             codes_per_volt=float(o.codes_per_volt), saturated=saturated,
                             adc_full_scale=float(o.adc_full_scale), max_value=mv, steps=steps,
                             clipped_samples=np.asarray(clipped, dtype=np.int64).copy())
