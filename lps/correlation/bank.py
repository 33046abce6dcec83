"""Correlation bank: matched filtering of the three QADA channels with every beacon's waveform (§4.1).

Each channel ``v_sum``, ``v_LR``, ``v_BT`` is correlated with each emitted waveform ``w_i`` (Eq. 3.1):
``s_i[τ] = Σ_n v_sum[n + τ] w_i[n] / E_i`` (likewise ``r_i`` from ``v_LR`` and ``t_i`` from ``v_BT``),
with ``E_i = Σ_n w_i[n]²``. A lag τ means "the emission started at sample τ of the frame", so for a
synchronised frame a beacon's peak is at its emission shift. Dividing by ``E_i`` makes the peak of a
noise-free, fully overlapped emission of amplitude ``A`` equal to ``A`` (volts): it is the
matched-filter amplitude estimate of REFERENCES §4, whose noise variance in white noise of variance
``σ_w²`` is ``σ_w² / E_i`` (``σ_w² / (L·M)`` for a ±1 code of L chips × M samples).

Two exact computations, picked by a cost rule (``method="auto"``):

``"direct"``
    Only the lags of a small window are needed when the lags are known (sync + shifts). A BPSK
    waveform is a chip sequence times one pulse of ``P = N_c·M`` samples, ``w = c ⊗ p``; the bank finds
    that factorisation once. Then ``corr[τ] = Σ_i c[i]·y[τ + i·P]`` with ``y[q] = Σ_p p[p]·v[q + p]``:
    the pulse filter costs ``n·P`` and the lags ``n_lags·L`` per beacon instead of ``n_lags·L·P``
    (10× fewer operations than plain dot products for M = 10). The chip sums of all beacons and
    lags are matrix products of the pulse-filtered samples, in place, with a banded (Toeplitz) matrix of
    the chips (templates × lags), every frame of a batch in the same product.
``"fft"``
    Code spectra computed once (``scipy.fft.rfft`` at ``next_fast_len``), one forward transform per
    channel, the products with all K conjugate spectra batched, one batched inverse transform.

Rule: ``direct`` when ``3·(n_y·P + n_lags·K·L) < 1.8·(3 + 3K)·N·log2(N)`` (MACs of the direct path vs
the transforms of the FFT path, N the FFT size; the 1.8 is the ratio of the measured costs per unit
on the development machine, see ``lps bench`` which times both). Both paths agree to float32
rounding (~1e-6 of the peak); float32 is the default dtype because that costs no accuracy here (the
ADC has 12 bits; the float32 error is three orders of magnitude below one ADC step).

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(1)
>>> code = rng.choice([-1.0, 1.0], size=(2, 127))
>>> pulse = np.array([1.0, 1.0, -1.0, -1.0])
>>> w = (code[:, :, None] * pulse).reshape(2, -1)
>>> v = np.zeros((3, 600)); v[:, 20:20 + w.shape[1]] = [[1.0], [0.5], [-0.25]] * w[0]
>>> bank = CorrelationBank(w, 600, expected_lags=[20, 30], search_halfwidth=8)
>>> res = bank.correlate(v)
>>> k = int(np.argmax(res.s[0])); int(res.lags[k]), round(float(res.r[0, k] / res.s[0, k]), 6)
(20, 0.5)
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import scipy.fft

from lps.errors import ConfigError, DecodeError

__all__ = ["CHANNELS", "METHODS", "CorrelationBank", "CorrelationResult", "Crosstalk", "factor_waveforms"]

CHANNELS = ("v_sum", "v_LR", "v_BT")
METHODS = ("auto", "direct", "fft")
# Measured ratio (cost of one MAC of the direct path) / (cost of one N·log2 N unit of a transform):
# 0.33 ns / 0.59 ns on the development machine; the rule only needs the order of magnitude.
_FFT_TO_DIRECT_COST = 1.8
_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                 "openblas_set_num_threads64_", "openblas_set_num_threads", "MKL_Set_Num_Threads")
_blas_pinned = False


def blas_thread_setters() -> list:
    """``(set_num_threads, get_num_threads or None)`` of every OpenBLAS/MKL loaded in this process (ctypes,
    found through ``/proc/self/maps``; empty elsewhere)."""
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = sorted({ln.split()[-1] for ln in fh if "blas" in ln.lower() or "mkl" in ln.lower()})
    except OSError:
        libs = []
    found = []
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                found.append((setter, getattr(lib, name.replace("set_num", "get_num"), None)))
                break
    return found


def pin_blas_one_thread() -> bool:
    """Set every loaded OpenBLAS/MKL to one thread, once per process (the environment variables only act
    before numpy loads its BLAS). The direct path's GEMM is then summed the same way in every process: a
    multi-threaded GEMM may split a product differently with the thread count, so a frame's correlations
    would depend on the host's threads (``lps simulate --jobs 1`` in-process against its workers, which run
    with one thread; a replay against the live services, which the launcher starts with one). Process-wide:
    a program that needs threaded BLAS for its own work sets it back after building a bank."""
    global _blas_pinned
    if not _blas_pinned:
        for setter, _getter in blas_thread_setters():
            setter(1)
            _blas_pinned = True
    return _blas_pinned


_KEEP_BAND_BYTES = 256 << 10   # a subset bank keeps its chip band up to this size (a 4-beacon bank's is 144 kB)


@dataclass(frozen=True)
class CorrelationResult:
    """Correlations of the three channels with each beacon's waveform, over a common set of lags.

    Attributes
    ----------
    lags : (n_lags,) int64
        Lag of each column, samples (the emission starts at frame sample ``lag``).
    corr : (3, K, n_lags) float
        ``[s, r, t]`` stacked; ``s``, ``r``, ``t`` are views of it (amplitude units: volts).
    energy : (K,) float64
        ``E_i = Σ w_i²``.
    coverage : (K, n_lags) float64
        Fraction of ``E_i`` that overlaps the frame at each lag (1 inside the frame; less where the
        waveform runs past either end and the missing samples count as zero).
    samples_per_chip : int
        Main-lobe half-width: lags within ``samples_per_chip − 1`` of a peak belong to its main lobe.
    expected_lags, search_halfwidth
        The bank's expected lags (K,) and window half-width, or None.
    method : str
        ``"direct"`` or ``"fft"``.
    """

    lags: np.ndarray
    corr: np.ndarray
    energy: np.ndarray
    coverage: np.ndarray
    samples_per_chip: int
    expected_lags: np.ndarray | None = None
    search_halfwidth: int | None = None
    method: str = "fft"
    bank: CorrelationBank | None = field(default=None, repr=False, compare=False)

    def crosstalk(self) -> Crosstalk | None:
        """The bank's template cross-correlations (MAI model), or None without a bank."""
        return None if self.bank is None else self.bank.crosstalk()

    @property
    def s(self) -> np.ndarray:
        """(K, n_lags) correlation of ``v_sum``."""
        return self.corr[0]

    @property
    def r(self) -> np.ndarray:
        """(K, n_lags) correlation of ``v_LR``."""
        return self.corr[1]

    @property
    def t(self) -> np.ndarray:
        """(K, n_lags) correlation of ``v_BT``."""
        return self.corr[2]

    @property
    def n_beacons(self) -> int:
        return int(self.corr.shape[1])

    def __iter__(self):
        """``s, r, t = bank.correlate(volts)`` (the architecture's tuple form)."""
        return iter((self.s, self.r, self.t))

    def to_traces_proto(self, beacon_ids, msg=None):
        """``lps.v1.CorrelationTraces`` (float32 [K, n_lags] per channel) for viewers."""
        from lps.msg import pb

        msg = msg or pb.CorrelationTraces()
        del msg.beacon_ids[:]
        msg.beacon_ids.extend(str(b) for b in beacon_ids)
        msg.first_lag = int(self.lags[0]) if self.lags.size else 0
        msg.n_lags = int(self.lags.size)
        c = np.ascontiguousarray(self.corr, dtype="<f4")
        msg.s, msg.r, msg.t = c[0].tobytes(), c[1].tobytes(), c[2].tobytes()
        return msg


def factor_waveforms(waveforms: np.ndarray, max_chip_len: int | None = None, rtol: float = 1e-6):
    """All factorisations ``w_k = chips_k ⊗ pulse`` (one pulse shared by every beacon), Eq. 3.1.

    Returns a dict ``{P: (chips (K, Lw/P), pulse (P,))}`` over the divisors P of the waveform length
    for which every P-sample block of every waveform is a multiple of one common pulse (P = 1 always
    factors). A BPSK waveform of N_c·M samples per chip factors for P = N_c·M and its divisors that
    the carrier allows.

    Examples
    --------
    >>> import numpy as np
    >>> w = np.kron([[1, -1, 1], [-1, -1, 1]], [1.0, 1.0, -1.0, -1.0])
    >>> sorted(factor_waveforms(w))
    [1, 2, 4]
    """
    w = np.asarray(waveforms, dtype=np.float64)
    K, n = w.shape
    tol = rtol * max(float(np.max(np.abs(w))), 1e-300)
    out = {}
    top = n if max_chip_len is None else min(n, int(max_chip_len))
    for P in range(1, top + 1):
        if n % P:
            continue
        blocks = w.reshape(K * (n // P), P)
        norms = np.einsum("ij,ij->i", blocks, blocks)
        j = int(np.argmax(norms))
        if norms[j] <= 0.0:
            continue
        pulse = blocks[j] / np.sqrt(norms[j])
        chips = blocks @ pulse
        if np.max(np.abs(blocks - chips[:, None] * pulse[None, :])) <= tol:
            out[P] = (chips.reshape(K, n // P), pulse)
    return out


def _pulse_runs(pulse: np.ndarray):
    """``[(start, width, value)]`` of the pulse's constant non-zero runs, scaled so that the values
    are ±1 where possible; None when box sums would not be cheaper than multiply-adds."""
    runs, start = [], 0
    P = pulse.size
    while start < P:
        end = start + 1
        while end < P and pulse[end] == pulse[start]:
            end += 1
        if pulse[start] != 0:
            runs.append((start, end - start, float(pulse[start])))
        start = end
    cost = sum(w - 1 for w in {w for _, w, _ in runs}) + len(runs)
    return runs if runs and cost < 2 * P - 1 else None


def _as_lags(values, key: str, k: int) -> np.ndarray:
    a = np.asarray(values)
    if a.shape != (k,) or not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ConfigError(key, f"expected {k} finite integer lags (one per waveform), got {values!r}")
    if not np.all(a == np.round(a)):
        raise ConfigError(key, f"lags must be whole samples, got {a.tolist()}")
    return a.astype(np.int64)


class CorrelationBank:
    """Matched filters of the three channels ``[v_sum, v_LR, v_BT]`` against K beacon waveforms.

    Parameters
    ----------
    waveforms : (K, Lw) array
        Each beacon's emitted unit waveform (``CellConfig.waveforms()``).
    n_samples : int
        Samples per channel of the frames to correlate (``CellConfig.frame_samples``).
    expected_lags : (K,) ints, optional
        Where each beacon's peak should be (``CellConfig.expected_lags()``: sync + shifts). With
        them only the lags ``min(expected) − h … max(expected) + h`` are computed.
    search_halfwidth : int, optional
        h; default ``2 · samples_per_chip``. Must be ≥ ``samples_per_chip`` so that every beacon
        has lags outside its main lobe to estimate the noise floor from.
    dtype : numpy dtype
        Working precision, float32 by default (float64 for reference checks).
    method : {"auto", "direct", "fft"}
        See the module docstring for the rule ``auto`` applies.
    lag_range : (int, int), optional
        Explicit inclusive lag range (overrides the window). Without it and without expected lags
        the range is the full linear correlation, ``−(Lw − 1) … n_samples − 1`` (as
        ``scipy.signal.correlate(mode="full")``).
    samples_per_chip : int, optional
        Main-lobe width; by default the largest factorisation block with ≥ 2 chips (N_c·M for BPSK).
    template_sos : (n_sections, 6) array, optional
        The receiver's band-pass as second-order sections (``lps.acquisition.frontend.bandpass_sos``):
        what every received waveform went through before the ADC. Used only by ``crosstalk()``, the
        model of the multiple-access interference (``lps.correlation.peaks``, ``mai="joint"``); None:
        the received waveforms are the emitted ones.

    Raises
    ------
    ConfigError
        Bad shapes, zero-energy waveforms, non-integer lags, a too small half-width, unknown method.
    """

    def __init__(self, waveforms, n_samples: int, expected_lags=None, search_halfwidth: int | None = None,
                 dtype=np.float32, method: str = "auto", lag_range: tuple[int, int] | None = None,
                 samples_per_chip: int | None = None, template_sos=None):
        w = np.asarray(waveforms, dtype=np.float64)
        if w.ndim == 1:
            w = w[None, :]
        if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] < 1:
            raise ConfigError("waveforms", f"expected a (K, Lw) array, got shape {np.shape(waveforms)}")
        if not np.all(np.isfinite(w)):
            raise ConfigError("waveforms", "non-finite samples")
        energy = np.einsum("kn,kn->k", w, w)
        if np.any(energy <= 0.0):
            raise ConfigError("waveforms", f"waveform(s) {np.flatnonzero(energy <= 0).tolist()} are all zero")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ConfigError("n_samples", f"must be an integer >= 1, got {n_samples!r}")
        if method not in METHODS:
            raise ConfigError("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
        self.dtype = np.dtype(dtype)
        if self.dtype.kind != "f":
            raise ConfigError("dtype", f"must be a float type, got {self.dtype}")
        K, Lw = w.shape
        self.n_beacons, self.waveform_samples, self.n_samples = K, Lw, int(n_samples)
        self.energy = energy
        self.waveform_peak = np.max(np.abs(w), axis=1)      # (K,) max |w_i| (kept by subset, which drops w)

        factors = factor_waveforms(w)
        if samples_per_chip is None:
            chip_lens = [P for P in factors if Lw // P >= 2] or [1]
            samples_per_chip = max(chip_lens)
        if isinstance(samples_per_chip, bool) or not isinstance(samples_per_chip, (int, np.integer)) \
                or samples_per_chip < 1:
            raise ConfigError("samples_per_chip", f"must be an integer >= 1, got {samples_per_chip!r}")
        self.samples_per_chip = int(samples_per_chip)

        self.expected_lags = None if expected_lags is None else _as_lags(expected_lags, "expected_lags", K)
        if search_halfwidth is None:
            search_halfwidth = 2 * self.samples_per_chip if self.expected_lags is not None else None
        elif isinstance(search_halfwidth, bool) or not isinstance(search_halfwidth, (int, np.integer)) \
                or search_halfwidth < self.samples_per_chip:
            raise ConfigError("search_halfwidth",
                              f"must be an integer >= samples per chip ({self.samples_per_chip}) so the noise "
                              f"floor can be measured outside the main lobe, got {search_halfwidth!r}")
        self.search_halfwidth = None if search_halfwidth is None else int(search_halfwidth)

        if lag_range is not None:
            lo, hi = (int(x) for x in lag_range)
            if hi < lo:
                raise ConfigError("lag_range", f"empty range {lag_range!r}")
        elif self.expected_lags is not None:
            lo = int(self.expected_lags.min()) - self.search_halfwidth
            hi = int(self.expected_lags.max()) + self.search_halfwidth
        else:
            lo, hi = -(Lw - 1), self.n_samples - 1
        self.lags = np.arange(lo, hi + 1, dtype=np.int64)
        m = self.lags.size
        self._seg_len = m + Lw - 1      # frame samples lo … hi + Lw − 1 feed these lags
        self._lo = lo

        # Overlap energy per lag: the waveform samples n with 0 <= n + lag < n_samples.
        cw = np.concatenate([np.zeros((K, 1)), np.cumsum(w * w, axis=1)], axis=1)
        first = np.clip(-self.lags, 0, Lw)
        last = np.clip(self.n_samples - self.lags, 0, Lw)
        self.coverage = (cw[:, last] - cw[:, np.minimum(first, last)]) / energy[:, None]

        # Direct path: the cheapest factorisation.
        def direct_cost(P):
            return 3 * ((m + Lw - P) * P + m * K * (Lw // P))

        self._P = min(factors, key=direct_cost)
        chips, pulse = factors[self._P]
        peak = float(np.max(np.abs(pulse)))                 # pulse values ±1 for a square carrier
        chips, pulse = chips * peak, pulse / peak
        self._chips_T = np.ascontiguousarray((chips / energy[:, None]).T, dtype=self.dtype)  # (L, K), 1/E folded in
        self._pulse = pulse.astype(self.dtype)
        self._runs = _pulse_runs(self._pulse)
        n_chips = Lw // self._P
        # The chip sums of every lag as products with a banded (Toeplitz) matrix of the chips,
        # T[b, a·K + k] = chips[b − a, k] (zero outside 0 <= b − a < L), for a block of B lags per residue:
        # the polyphase rows (C·P, B + L − 1) of the pulse-filtered channels, from block j's first sample on,
        # times T (B + L − 1, B·K) give lags (j·B + a)·P + r of every beacon — one GEMM per block reading the
        # input in place (no (A·P, L) Hankel copy per channel); B·K <= 128 columns bounds T's size.
        A = -(-m // self._P)                                          # ceil(m / P) lags per residue
        self._band_lags = max(1, min(A, 128 // K))                    # B
        self._n_lag_blocks = -(-A // self._band_lags)
        self._n_phase_blocks = self._n_lag_blocks * self._band_lags   # A rounded up to whole blocks
        self._n_blocks = self._n_phase_blocks + n_chips - 1           # y holds n_blocks · P samples
        self._direct_seg_len = self._n_blocks * self._P + self._P - 1
        self._chips_band = None                                       # T, built at the first direct call
        self._keep_band = True                                        # kept for the next calls (subsets: if small)
        # FFT path: conjugate code spectra at one fast size.
        self._nfft = scipy.fft.next_fast_len(self._seg_len, real=True)
        cost_fft = (3 + 3 * K) * self._nfft * np.log2(self._nfft)
        self.cost = {"direct": float(direct_cost(self._P)), "fft": float(_FFT_TO_DIRECT_COST * cost_fft)}
        self.method = method if method != "auto" else min(self.cost, key=self.cost.get)
        self._wspec = None
        self._waveforms = w
        if template_sos is not None:
            template_sos = np.asarray(template_sos, dtype=np.float64)
            if template_sos.ndim != 2 or template_sos.shape[1] != 6 or not np.all(np.isfinite(template_sos)):
                raise ConfigError("template_sos", f"expected finite (n_sections, 6) second-order sections, "
                                                  f"got shape {template_sos.shape}")
        self.template_sos = template_sos
        self._crosstalk = None
        self._work = threading.local()      # per-thread scratch arrays of the direct path (``_buffer``)
        if self.method == "direct":
            pin_blas_one_thread()           # the same sums in every process (pin_blas_one_thread)
        if self.method == "fft":
            self._build_fft()

    def _buffer(self, name: str, shape: tuple) -> np.ndarray:
        """A scratch array of this thread, reused from call to call (grown when a call needs more rows).

        The direct path's intermediates of a batch are MBs (3 channels × F frames × ~11.6k samples): fresh
        arrays that size are mmap'ed and page-faulted in by the allocator at every call, which cost more than
        the arithmetic (the correlation stage on the fleet's batches of 20 frames: 0.86 → 0.52 ms per frame
        with the buffers reused)."""
        store = self._work.__dict__
        buf = store.get(name)
        size = int(np.prod(shape))
        if buf is None or buf.size < size:
            buf = store[name] = np.empty(size, dtype=self.dtype)
        return buf[:size].reshape(shape)

    def _band(self) -> np.ndarray:
        """The banded chip matrix T (B + L − 1, B·K) of the direct path (see ``__init__``). A subset bank (a site
        has ~130) keeps it only up to ``_KEEP_BAND_BYTES`` and else builds it at each call (0.3 ms for 0.6 MB)."""
        if self._chips_band is not None:
            return self._chips_band
        B, (L, K) = self._band_lags, self._chips_T.shape
        band = np.zeros((B + L - 1, B, K), dtype=self.dtype)
        for a in range(B):
            band[a:a + L, a, :] = self._chips_T
        band = band.reshape(B + L - 1, B * K)
        if self._keep_band or band.nbytes <= _KEEP_BAND_BYTES:
            self._chips_band = band
        return band

    def _build_fft(self) -> None:
        if self._wspec is None:
            ctype = np.result_type(self.dtype, np.complex64)
            spec = scipy.fft.rfft(self._waveforms / self.energy[:, None], self._nfft, axis=-1)
            self._wspec = np.conj(spec).astype(ctype)

    def _segment(self, volts: np.ndarray, length: int | None = None) -> np.ndarray:
        """Frame samples lo … lo + length − 1 of every channel (default seg_len), zero outside the frame."""
        lo, n, L = self._lo, self.n_samples, length or self._seg_len
        if lo >= 0 and lo + L <= n:
            return np.ascontiguousarray(volts[:, lo:lo + L], dtype=self.dtype)
        seg = np.zeros((3, L), dtype=self.dtype)
        a, b = max(lo, 0), min(lo + L, n)
        if b > a:
            seg[:, a - lo:b - lo] = volts[:, a:b]
        return seg

    def _check(self, volts) -> np.ndarray:
        v = np.asarray(volts)
        if v.shape != (3, self.n_samples):
            raise DecodeError(f"correlate: expected volts of shape (3, {self.n_samples}) "
                              f"[v_sum, v_LR, v_BT], got {v.shape}")
        if v.dtype.kind not in "fiu":
            raise DecodeError(f"correlate: volts must be numeric, got dtype {v.dtype}")
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise DecodeError("correlate: non-finite samples in the frame")
        return v

    def correlate(self, volts, method: str | None = None) -> CorrelationResult:
        """Correlate one frame (3, n_samples) volts (AGC gains already undone); see the class doc.

        ``method`` overrides the bank's choice for this call (used by ``lps bench`` to time both).
        """
        v = self._check(volts)
        method = method or self.method
        if method == "direct":
            corr = self._direct(self._segment(v, self._direct_seg_len))
        elif method == "fft":
            self._build_fft()
            corr = self._fft(self._segment(v))
        else:
            raise ConfigError("method", f"must be 'direct' or 'fft', got {method!r}")
        return CorrelationResult(self.lags, corr, self.energy, self.coverage, self.samples_per_chip,
                                 self.expected_lags, self.search_halfwidth, method, bank=self)

    def correlate_many(self, frames) -> list[CorrelationResult]:
        """``correlate`` of many frames (a list of (3, n_samples) volts, e.g. one per receiver of a sync tick)
        in one pass of the direct method over their stacked channels, in the bank's reused buffers: the same
        numbers as frame by frame to float32 rounding (the same sums; BLAS may block a taller product
        differently), without the per-call overhead. The FFT method correlates frame by frame."""
        vs = [self._check(v) for v in frames]
        if self.method != "direct" or not vs:
            return [self.correlate(v) for v in vs]
        L = self._direct_seg_len
        seg = self._buffer("seg", (3 * len(vs), L))
        for i, v in enumerate(vs):
            seg[3 * i:3 * i + 3] = self._segment(v, L)
        return self._results(self._direct(seg))

    def correlate_codes(self, codes, adc_offsets, scales) -> list[CorrelationResult]:
        """``correlate_many`` of ADC frames given as codes: frame i's volts are
        ``(codes[i] − adc_offsets[i]) / scales[i][:, None]`` in float32 (``RawFrameData.volts``: the scale is
        codes per volt × each channel's AGC gain), converted straight into the direct path's segment
        buffer. The same numbers as ``correlate_many`` of those volts, without the per-frame volts arrays.
        A frame longer than ``n_samples`` is cut, a shorter one zero padded (as ``CorrelationStage`` does).

        Parameters
        ----------
        codes : sequence of (3, n_i) integer arrays
        adc_offsets : sequence of float
        scales : sequence of (3,) float
        """
        F = len(codes)
        if len(adc_offsets) != F or len(scales) != F:
            raise DecodeError(f"correlate_codes: {F} frames, {len(adc_offsets)} offsets, {len(scales)} scales")
        for x in codes:
            if np.ndim(x) != 2 or np.shape(x)[0] != 3 or np.asarray(x).dtype.kind not in "iu":
                raise DecodeError(f"correlate_codes: expected (3, n) integer codes [v_sum, v_LR, v_BT], got "
                                  f"{np.shape(x)} {np.asarray(x).dtype}")
        if self.method != "direct" or F == 0:
            return [self.correlate(self._volts(x, off, sc)) for x, off, sc in zip(codes, adc_offsets, scales)]
        L, lo = self._direct_seg_len, self._lo
        seg = self._buffer("seg", (3 * F, L))
        for i, (x, off, sc) in enumerate(zip(codes, adc_offsets, scales)):
            rows = seg[3 * i:3 * i + 3]
            a, b = max(lo, 0), min(lo + L, min(x.shape[1], self.n_samples))
            if b <= a:
                rows[:] = 0.0
                continue
            rows[:, :a - lo] = 0.0
            rows[:, b - lo:] = 0.0
            dst = rows[:, a - lo:b - lo]
            np.subtract(x[:, a:b], np.float32(off), out=dst, dtype=np.float32)
            np.divide(dst, np.asarray(sc, dtype=np.float32).reshape(3, 1), out=dst)
        return self._results(self._direct(seg))

    def _volts(self, x, off, sc) -> np.ndarray:
        """One frame's float32 volts from its codes (``correlate_codes``), cut or padded to ``n_samples``."""
        v = (np.asarray(x).astype(np.float32) - np.float32(off)) / np.asarray(sc, dtype=np.float32).reshape(3, 1)
        n = self.n_samples
        return v[:, :n] if v.shape[1] >= n else np.pad(v, ((0, 0), (0, n - v.shape[1])))

    def _results(self, corr: np.ndarray) -> list[CorrelationResult]:
        """Per-frame results of a stacked (3F, K, m) direct correlation (views of it)."""
        return [CorrelationResult(self.lags, corr[3 * i:3 * i + 3], self.energy, self.coverage, self.samples_per_chip,
                                  self.expected_lags, self.search_halfwidth, "direct", bank=self)
                for i in range(corr.shape[0] // 3)]

    def subset(self, rows) -> CorrelationBank:
        """A bank of some of this bank's beacons (``rows``, in that order) over the same lags, sharing its
        precomputed tables: the chip matrix's columns, the code spectra's rows and a view of its
        :class:`Crosstalk` (built here once if not yet). Same numbers as those beacons' rows of this bank;
        costs no transform (a site builds one bank of every beacon and one subset per tile's bank).

        >>> import numpy as np
        >>> rng = np.random.default_rng(1)
        >>> w = np.repeat(rng.choice([-1.0, 1.0], size=(3, 63)), 4, axis=1)
        >>> bank = CorrelationBank(w, 300, expected_lags=[0, 10, 20])
        >>> v = rng.standard_normal((3, 300))
        >>> sub = bank.subset([2, 0])
        >>> bool(np.allclose(sub.correlate(v).corr, bank.correlate(v).corr[:, [2, 0]]))
        True
        """
        import copy

        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        if r.size == 0 or r.min() < 0 or r.max() >= self.n_beacons or np.unique(r).size != r.size:
            raise ConfigError("rows", f"expected distinct beacon rows in [0, {self.n_beacons}), got {r.tolist()}")
        ct = self.crosstalk()
        if self.method == "fft":
            self._build_fft()
        b = copy.copy(self)
        b.n_beacons = int(r.size)
        b.energy = self.energy[r]
        b.waveform_peak = self.waveform_peak[r]
        b.coverage = self.coverage[r]
        b.expected_lags = None if self.expected_lags is None else self.expected_lags[r]
        b._chips_T = np.ascontiguousarray(self._chips_T[:, r])
        b._chips_band, b._keep_band = None, False     # its own T, from its chips (``_band``)
        b._wspec = None if self._wspec is None else self._wspec[r]
        b._waveforms = None                       # not needed: spectra and crosstalk are the parent's
        b._work = threading.local()
        b._crosstalk = CrosstalkView(ct, r)
        return b

    def crosstalk(self) -> Crosstalk:
        """The ``Crosstalk`` of this bank's waveforms through ``template_sos`` (built once, on first use)."""
        if self._crosstalk is None:
            self._crosstalk = Crosstalk(self._waveforms, self.energy, self.lags, self.samples_per_chip,
                                        self.template_sos)
        return self._crosstalk

    def _pulse_filter(self, seg: np.ndarray, ny: int) -> np.ndarray:
        """``y[q] = Σ_p pulse[p]·seg[q + p]`` for q < ny: box sums over the pulse's constant runs
        (a square carrier period is two runs: 5 additions instead of 10 multiply-adds), else axpys."""
        P, pulse = self._P, self._pulse
        if self._runs is None:
            y = pulse[0] * seg[:, 0:ny]
            for p in range(1, P):
                y += pulse[p] * seg[:, p:p + ny]
            return y
        boxes = {}
        for width in sorted({w for _, w, _ in self._runs}):
            n_box = ny + P - width
            b = self._buffer(f"box{width}", (seg.shape[0], n_box))
            np.copyto(b, seg[:, 0:n_box])
            for i in range(1, width):
                b += seg[:, i:i + n_box]
            boxes[width] = b
        y = self._buffer("y", (seg.shape[0], ny))
        for j, (start, width, value) in enumerate(self._runs):
            part = boxes[width][:, start:start + ny]
            if j == 0:
                np.multiply(part, value, out=y) if value != 1.0 else np.copyto(y, part)
            elif value == 1.0:
                y += part
            elif value == -1.0:
                y -= part
            else:
                y += value * part
        return y

    def _direct(self, seg: np.ndarray) -> np.ndarray:
        """``seg`` (C, len): C = 3 channels of one frame, or 3F of F frames stacked (``correlate_many``)."""
        P, m, K = self._P, self.lags.size, self._chips_T.shape[1]
        B, J, nb = self._band_lags, self._n_lag_blocks, self._n_blocks
        L = self.waveform_samples // P
        C = seg.shape[0]
        y = self._pulse_filter(seg, nb * P)                     # (C, nb·P)
        # Polyphase: yp[c, r, b] = y[c, b·P + r]; lag a·P + r of beacon k is Σ_i chips[i, k]·yp[c, r, a + i],
        # i.e. row (c, r) of yp, from sample j·B of block j on, times column (a − j·B, k) of the band.
        yp = self._buffer("yp", (C, P, nb))
        np.copyto(yp, y.reshape(C, nb, P).transpose(0, 2, 1))
        # One (3·P, B + L − 1) × (B + L − 1, B·K) product per frame (stacked; C = 3 channels per frame): a
        # frame's numbers are then the same in any batch (one taller product could be blocked differently by
        # BLAS), as replay determinism needs (a recording reprocessed frame by frame = the live batches).
        band = self._band()
        F = C // 3
        rows = yp.reshape(F, 3 * P, nb)
        out = np.empty((J, F, 3 * P, B * K), dtype=self.dtype)
        for j in range(J):
            np.matmul(rows[:, :, j * B:j * B + B + L - 1], band, out=out[j])
        # out[j, c, r, a·K + k]: lag (j·B + a)·P + r
        out = out.reshape(J, C, P, B, K).transpose(1, 4, 0, 3, 2).reshape(C, K, J * B * P)
        return np.ascontiguousarray(out[:, :, :m])

    def _fft(self, seg: np.ndarray) -> np.ndarray:
        m, nf = self.lags.size, self._nfft
        X = scipy.fft.rfft(seg, nf, axis=-1, workers=1)                 # 3 transforms
        prod = X[:, None, :] * self._wspec[None, :, :]                   # (3, K, nf/2+1)
        full = scipy.fft.irfft(prod, nf, axis=-1, workers=1)            # 3K inverse transforms, batched
        return np.ascontiguousarray(full[:, :, :m], dtype=self.dtype)


class Crosstalk:
    """Cross-correlations of the received templates with the bank's references: the MAI model (REFERENCES §8).

    Beacon k's part of a channel is ``a_k · x_k(n − τ_k)`` with ``x_k = h * w_k`` its emitted waveform
    through the receiver's band-pass ``h`` (zero state: the band-pass is linear, and the emission starts at
    its lag ``τ_k``), so the bank's output for beacon i at lag τ is, exactly,

        ``corr_i[τ] = Σ_k a_k X[i, k](τ − τ_k) + noise``,  ``X[i, k](Δ) = Σ_n x_k[n + Δ] w_i[n] / E_i``

    (for every lag the bank computes: before the frame both are zero, and no lag reads past its end).
    ``X`` is computed once per bank by FFT over the lag differences the bank's window can produce,
    ``Δ ∈ [lo − hi − m, hi − lo + m]`` with ``m = 2·samples_per_chip`` (room for the band-pass delay).
    ``W[i, j](Δ) = Σ_n w_j[n + Δ] w_i[n] / E_i`` is the same for the bare references: the covariance of
    two correlator outputs in white noise, ``cov(corr_i[τ_i], corr_j[τ_j]) = σ² W[i, j](τ_i − τ_j) / E_j``.

    Attributes
    ----------
    delta : (n_delta,) int64 lag differences; ``X``, ``W`` : (K, K, n_delta) float64.
    peak_offset : (K,) int: ``argmax_Δ |X[k, k](Δ)|`` over ``0 ≤ Δ < samples_per_chip`` — where beacon k's
        own peak sits after its emission lag (the band-pass's delay, ~1 sample).
    """

    def __init__(self, waveforms, energy, lags, samples_per_chip: int, template_sos=None):
        from scipy import signal

        w = np.asarray(waveforms, dtype=np.float64)
        K, Lw = w.shape
        lo, hi = int(lags[0]), int(lags[-1])
        m = 2 * int(samples_per_chip)
        d_lo, d_hi = lo - hi - m, hi - lo + m
        self.delta = np.arange(d_lo, d_hi + 1, dtype=np.int64)
        Lx = Lw + max(d_hi, 0)                           # x_k[n + Δ] for n < Lw, Δ <= d_hi
        pad = np.zeros((K, Lx))
        pad[:, :Lw] = w
        x = signal.sosfilt(template_sos, pad, axis=-1) if template_sos is not None else pad
        nfft = scipy.fft.next_fast_len(Lx + Lw, real=True)
        ref = np.conj(scipy.fft.rfft(w, nfft, axis=-1)) / np.asarray(energy, dtype=np.float64)[:, None]
        # circular index of Δ; only -(Lw-1) <= Δ <= Lx-1 can be non-zero (no wrap: nfft >= Lx + Lw)
        live = (self.delta > -Lw) & (self.delta < Lx)
        idx = np.where(live, self.delta % nfft, 0)
        self.X = np.zeros((K, K, self.delta.size))
        self.W = np.zeros((K, K, self.delta.size))
        for k in range(K):
            for arr, src in ((self.X, x[k]), (self.W, pad[k])):
                full = scipy.fft.irfft(scipy.fft.rfft(src, nfft)[None, :] * ref, nfft, axis=-1)   # (K_i, nfft)
                arr[:, k, :] = np.where(live[None, :], full[:, idx], 0.0)
        self._d0 = d_lo
        self.filtered = template_sos is not None            # X models the receiver's band-pass (complete model)
        diag = self.X[np.arange(K), np.arange(K)]           # (K, n_delta)
        offs = np.arange(int(samples_per_chip))
        self.peak_offset = np.argmax(np.abs(diag[:, offs - d_lo]), axis=1).astype(np.int64)

    def index(self, delta) -> np.ndarray:
        """Column of ``delta`` (array of ints) in ``X``/``W``; raises if outside the table."""
        j = np.asarray(delta, dtype=np.int64) - self._d0
        if j.size and (j.min() < 0 or j.max() >= self.delta.size):
            raise ConfigError("crosstalk", f"lag difference outside the table [{self.delta[0]}, {self.delta[-1]}]")
        return j

    def at(self, i, k, delta, table: str = "X") -> np.ndarray:
        """``X[i, k](delta)`` (or ``W``) for broadcastable index arrays."""
        T = self.X if table == "X" else self.W
        return T[np.asarray(i), np.asarray(k), self.index(delta)]


class CrosstalkView:
    """The :class:`Crosstalk` of some of a bank's beacons (``CorrelationBank.subset``): indexes the parent's
    tables, no copy. Same interface as far as the MAI model uses it (``at``, ``index``, ``peak_offset``,
    ``filtered``, ``delta``)."""

    def __init__(self, parent: Crosstalk, rows):
        self.parent = parent
        self.rows = np.asarray(rows, dtype=np.int64)
        self.delta = parent.delta
        self.filtered = parent.filtered
        self.peak_offset = parent.peak_offset[self.rows]

    def index(self, delta) -> np.ndarray:
        return self.parent.index(delta)

    def at(self, i, k, delta, table: str = "X") -> np.ndarray:
        """``X[i, k](delta)`` (or ``W``) of the subset's rows."""
        return self.parent.at(self.rows[np.asarray(i)], self.rows[np.asarray(k)], delta, table)

    @property
    def X(self) -> np.ndarray:
        return self.parent.X[np.ix_(self.rows, self.rows)]

    @property
    def W(self) -> np.ndarray:
        return self.parent.W[np.ix_(self.rows, self.rows)]
