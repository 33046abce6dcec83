"""Peak detection on the correlation bank's output, ratios and their quality record (§4.1, Eqs. 4.3–4.4).

Per beacon i (thesis §4.1): the dominant peak of ``s_i`` (largest ``|s_i|``) is found first, because
the sum channel has the largest amplitude; ``r_i`` and ``t_i`` are then read at that same lag (the
beacon's emission reaches all three channels with the same delay), and

    p_x = r_i / s_i   (Eq. 4.3),      p_y = t_i / s_i   (Eq. 4.4),

signs as in :mod:`lps.conventions` (``p_x = v_LR / v_sum``, ``p_y = v_BT / v_sum``). No sub-sample
refinement: sampling is synchronous with the emission, and a fractional delay scales s, r and t alike
(same front-end filter on every channel), which leaves the ratios unchanged.

Noise and the ratio covariance
------------------------------
The noise floor is measured in the frame itself, from the correlation lags outside every beacon's
main lobe (``|τ − τ_peak,i| ≥ samples_per_chip``). Each such value, scaled to white-noise units
``z = s_i[τ]·E_i / sqrt(E_i(τ))`` (``E_i(τ)`` the overlapping waveform energy), has the variance
``σ_w²`` of the channel noise (REFERENCES §4: ``var(Â) = σ_w² / E``, ``E = L·M`` for a ±1 code); the
3×3 covariance ``Σ_w`` of ``(z_s, z_r, z_t)`` is pooled over beacons and lags, and the covariance of
``(s, r, t)`` at beacon i's peak is ``Σ = Σ_w · E_i(τ) / E_i²``. For LS codes the lags in the
interference-free window hold noise only; for Kasami codes they also hold the cross-correlation
sidelobes (MAI), which are then counted as noise — a conservative figure.

Linearising ``p = (r, t) / s`` at the peak, ``J = [[−p_x, 1, 0], [−p_y, 0, 1]] / s`` and
``cov(p_x, p_y) = J Σ Jᵀ``, i.e.

    var(p_x) = (σ_r² − 2 p_x σ_rs + p_x² σ_s²) / s²  = var(r − p_x·s) / s²
    var(p_y) = (σ_t² − 2 p_y σ_ts + p_y² σ_s²) / s²  = var(t − p_y·s) / s²
    cov(p_x, p_y) = (σ_rt − p_y σ_rs − p_x σ_ts + p_x p_y σ_s²) / s²  = cov(r − p_x·s, t − p_y·s) / s².

With iid quadrant noise σ_A the channels are sums/differences of four quadrants with orthogonal sign
vectors, so σ_s² = σ_r² = σ_t² = 4σ_A² and all cross terms vanish: this is REFERENCES §4's
``var(p_x) = 4σ_A²(1 + p_x²)/S²``, ``cov = 4σ_A² p_x p_y / S²``.

The numerators are measured directly: beacon i's signal has the ratios (p_x, p_y) at *every* lag
(same delay and same front-end filter on all channels), so the residuals ``r_i − p_x·s_i`` and
``t_i − p_y·s_i`` at beacon i's noise lags hold no signal at all — not even the band-pass tail of its
main lobe, which leaks past one chip and would inflate a plain noise estimate by ~5–10 % at 40 dB.
Their mean squares and mean product (scaled by the lag's coverage) are the three numerators. With
fewer than ``MIN_RESIDUAL_LAGS`` such lags the pooled ``Σ`` above is used. ``σ_s`` (for the SNR)
comes from the pooled ``Σ``.

Ratio over the main lobe (``ratio="lobe"``)
-----------------------------------------
The thesis reads the ratios at the one lag of largest ``|s_i|`` (``ratio="peak"``, the default). When the
front end's group delay puts the true peak between two samples, that choice is made by the noise: it
favours the lag where the noise inflates ``s``, which shrinks the image points and biases the AoA height
(Eq. 4.56) — with common-mode noise on Table 3.5's layout, z by about 2 cm at SNR -2 dB on v_sum.
``ratio="lobe"`` fits ``(r, t) = p·s`` by least squares over the ``2·lobe_halfwidth + 1`` lags around
that peak, ``p_x = Σ r·s / Σ s²`` (the same for ``p_y``): the beacon's signal has the same ratios at every
lag, so the fit is exact without noise, and the chosen lag's noise is diluted among its neighbours
(measured on deploy/scenarios/thesis-table-3.5.toml with its ``thesis`` noise, 200 trials: z bias
1.95 → 0.71 cm, spreads unchanged within their scatter, x 0.98 → 1.01 cm; with iid quadrant noise nothing
changes: 0.75 → 0.73 cm). ``sigma_p`` is still the single-lag figure, slightly conservative.

Multiple-access interference (``mai="joint"``, the default; REFERENCES §8)
-------------------------------------------------------------------------
With codes that interfere (Kasami: no interference-free window; LS beyond four beacons or across cells),
beacon i's peak also holds the other beacons' cross-correlations, which bias its ratios by micrometres on
the image plane (13.8 µm for Kasami-1023 shift 5 on the thesis square, ~10 cm in AoA z). The codes, the
receiver's band-pass and the lags are known, so the amplitudes can be separated. Beacon k's part of a
channel is ``a_k·x_k(n − τ_k)`` with ``x_k`` its waveform through the band-pass, and the bank's output for
beacon i at its detected peak ``τ̂_i`` is exactly ``z_i = Σ_k G_ik a_k + noise`` with
``G_ik = X[i, k](τ̂_i − τ_k)`` (``lps.correlation.bank.Crosstalk``: the templates' cross-correlations at
the lag differences). ``a = G⁻¹ z`` per channel (s, r, t: three right-hand sides of one K×K system, over
the beacons that pass the detection checks) is the decorrelating detector: no MAI at all, without noise
exact. The emission lag ``τ_k`` is the detected peak minus the band-pass delay (``Crosstalk.peak_offset``),
refined to the integer shift whose template fits ``s`` over the main lobe best (adjacent lags can nearly tie).
Every present beacon's modelled part is then removed from the other beacons' rows, and the ratios are read
on those cleaned correlations exactly as above (``peak`` or ``lobe``); at the peak this is
``p_x = a_r,k / a_s,k``. Covariance: ``cov(z_i, z_j) = σ² W[i, j](τ̂_i − τ̂_j) / E_j`` (white-equivalent
noise, ``W`` the bare references' cross-correlations), so the cleaned peak's variance over the single-code
one is ``E_k G_kk² (G⁻¹ C G⁻ᵀ)_kk`` (≥ 1: the Gram inverse inflates it), which multiplies ``J Σ Jᵀ``. Here
numerators are measured on the residuals of the whole model, free of the other beacons' MAI too, and pooled:
the channel noise is common to every beacon, so the beacons' residual moments are fitted with one
white-equivalent covariance ``Σ_w``: when the model includes the receiver's band-pass (``template_sos``, as
:class:`lps.pipeline.CorrelationStage` builds it) the residuals of every row are noise only and ``Σ_w`` is
their covariance pooled over all present beacons' noise lags; without it the own main-lobe tail is not
modelled, and each beacon's own residual moments (immune to it) are kept. A beacon's own ~50 noise lags are correlated over a chip: its
numerators alone have ~15 degrees of freedom ν, and a covariance that random makes ``E[eᵀ Ĉ⁻¹ e] =
2ν/(ν − 3)``, not 2 (measured on beyond-*.toml: image-point NEES 2.42–2.59 with the per-beacon numerators
although their mean matched the scatter). Cost per frame: one K×K solve and K gathers of the precomputed table (no convolution).
``mai="none"`` is the thesis' single-code reading, unchanged.

Weak beacons and interferers (``mai="joint"``, expected lags known)
------------------------------------------------------------------
The single-code checks measure the noise floor and the PSR on lags that, with Kasami codes, also hold the
strong beacons' cross-correlations: on a site, a beacon of the next room lit through a door at a few % of
the room's amplitude hides under them (SNR 6–11 dB against that floor at 60 dB input SNR), is not
detected, and — left out of the joint model — its own MAI biases every detected beacon (20–100 µm on the
image plane at the site's doors). So when some bank beacon fails those checks, one joint model of the
**whole bank** is solved: the detected at their peaks, the others at their expected lags plus the delay the
detected show (``median(lag − expected)``), lags fixed. Each undetected beacon's ``clean`` row is then its
correlation with every other beacon's modelled part removed, whose floor is the channel noise; on it the
beacon is

* **detected** with the same checks and thresholds (its peak in ``expected ± search_halfwidth``, positive,
  ``snr_db`` against the residuals' pooled ``Σ_w``, ``psr_db`` against the cleaned row's sidelobes): the
  threshold keeps its false-alarm meaning, now against noise instead of MAI;
* else kept **in the model as an interferer** when ``â_k² > var(â_k) = Σ_w,ss (B C Bᵀ)_kk``. The rule is the
  mean-square error of the others: leaving beacon k out biases beacon i's amplitude by ``G_ik a_k``;
  modelling it removes that bias and adds ``G_ik² var(â_k)`` of variance (first order in the small
  cross-correlation ``G_ik``), so including it helps exactly when ``a_k² > var(â_k)`` — amplitude SNR above
  0 dB, whatever the code family's ``G`` (its MAI scales both terms alike). ``â_k`` stands for ``a_k``.
  Beacons that are not lit at all fail it (``â_k`` is noise) about one time in six and then cost their
  ``G_ik² var(â_k)``, which the reported covariances include (the Gram inflation).

A second solve places the newly detected at their peaks (lags refined on the cleaned ``s``) and drops the
interferers that failed; it is skipped when nothing changed. Cost: at most two K×K solves per frame instead
of one. Measured on deploy/site.toml's door points at 60 dB (7 points, 4 frames each): image-point error
against the simulator's ideal points median 28.8 → 0.36 µm, max 105 → 2.3 µm; every lit beacon of the bank
detected.

Definitions
-----------
snr_db
    ``20·log10(|s| / σ_s)``: the post-correlation amplitude SNR of the peak (the input SNR plus the
    processing gain ``10·log10(E)``, ~40.6 dB for LS-1151 × M = 10).
psr_db
    ``20·log10(|s| / max |s_i[τ]|)`` over the computed lags outside the main lobe
    (``|τ − τ_peak| ≥ samples_per_chip``).
Both are capped at ±``DB_CAP`` (a noise-free frame has no sidelobes); neither is ever NaN.

A beacon is ``detected`` when no channel is saturated, its dominant ``s`` peak is positive (a real
beacon's sum-channel amplitude is positive; a negative dominant peak is interference or an
inverted channel), ``snr_db`` and ``psr_db`` reach their thresholds and, when expected lags are
known, the peak lies within ``expected ± search_halfwidth``. ``reason`` lists every failed check.
An undetected beacon reports ``p_x = p_y = 0``, infinite ``sigma_p_x``/``sigma_p_y`` and zero
covariance (its s, r, t stay as measured), so no consumer can mistake it for a ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lps.correlation.bank import CHANNELS, CorrelationResult
from lps.errors import ConfigError

__all__ = ["DB_CAP", "MAI", "PSR_THRESHOLD_DB", "RATIOS", "SNR_THRESHOLD_DB", "BeaconPeakData", "check_mai",
           "check_ratio", "detect", "detect_many", "joint_amplitudes", "noise_covariance"]

DB_CAP = 200.0
SNR_THRESHOLD_DB = 12.0   # ~4σ: below 1e-3 false alarms per beacon over ~70 correlated noise lags
PSR_THRESHOLD_DB = 3.0    # peak >= 1.41x anything outside its main lobe: LS codes have SMR 0.5 (6 dB) over
                          # the whole sequence (Fig. 3.11), which a full-range search sees
MIN_COVERAGE = 0.9        # noise lags must overlap the frame by >= 90 % of the waveform energy
MIN_RESIDUAL_LAGS = 8     # fewer ratio-residual lags than this: use the pooled covariance instead
DETECT_CHUNK_FRAMES = 20  # detect_many's frames per pass (one fleet tick). Per frame it costs less the more
                          # frames share a pass, until its (F, 3, K, n_lags) float64 intermediates grow past what
                          # the allocator keeps on its heap and are mapped and page-faulted in at every call:
                          # measured on fleet frames 0.14 ms (8), 0.08 (20), 0.08 (24), 0.13 (32)
RATIOS = ("peak", "lobe")  # how the ratios are read (module docstring)
MAI = ("joint", "none")    # multiple-access interference: cancelled jointly, or the thesis' single-code reading


@dataclass
class BeaconPeakData:
    """Peak and quality record of one beacon in one frame (↔ ``lps.v1.BeaconPeak``)."""

    beacon_id: str
    lag_samples: int
    s: float
    r: float
    t: float
    p_x: float
    p_y: float
    psr_db: float
    snr_db: float
    saturated: bool
    detected: bool
    reason: str
    sigma_p_x: float
    sigma_p_y: float
    cov_p_xy: float
    noise_dof: float = 0.0      # effective degrees of freedom of the noise estimate behind sigma_p (0: unknown)

    @property
    def cov_p(self) -> np.ndarray:
        """2×2 covariance of (p_x, p_y)."""
        return np.array([[self.sigma_p_x**2, self.cov_p_xy], [self.cov_p_xy, self.sigma_p_y**2]])

    def to_proto(self, msg=None):
        from lps.msg import pb

        # one constructor call with every field (14 attribute sets cost ~2x as much; same message)
        out = pb.BeaconPeak(
            beacon_id=str(self.beacon_id), lag_samples=int(self.lag_samples), s=float(self.s), r=float(self.r),
            t=float(self.t), p_x=float(self.p_x), p_y=float(self.p_y), psr_db=float(self.psr_db),
            snr_db=float(self.snr_db), sigma_p_x=float(self.sigma_p_x), sigma_p_y=float(self.sigma_p_y),
            cov_p_xy=float(self.cov_p_xy), noise_dof=float(self.noise_dof), saturated=bool(self.saturated),
            detected=bool(self.detected), reason=str(self.reason))
        if msg is None:
            return out
        msg.CopyFrom(out)
        return msg

    @classmethod
    def from_proto(cls, msg) -> BeaconPeakData:
        return cls(msg.beacon_id, int(msg.lag_samples), msg.s, msg.r, msg.t, msg.p_x, msg.p_y, msg.psr_db,
                   msg.snr_db, bool(msg.saturated), bool(msg.detected), msg.reason, msg.sigma_p_x,
                   msg.sigma_p_y, msg.cov_p_xy, msg.noise_dof)


def _db(num: float, den: float) -> float:
    if den <= 0.0:
        return DB_CAP if num > 0.0 else -DB_CAP
    if num <= 0.0:
        return -DB_CAP
    return min(max(20.0 * math.log10(num / den), -DB_CAP), DB_CAP)


def _peak_index(result: CorrelationResult) -> np.ndarray:
    return np.argmax(np.abs(result.s), axis=1)


def _outside_main_lobe(result: CorrelationResult, peak_index) -> np.ndarray:
    """(K, n_lags) bool: lags at least ``samples_per_chip`` away from each beacon's peak."""
    peak_lags = result.lags[np.asarray(peak_index)]
    return np.abs(result.lags[None, :] - peak_lags[:, None]) >= result.samples_per_chip


def _ratio_residual_moments(result: CorrelationResult, idx: np.ndarray, mask: np.ndarray):
    """Per beacon: mean of e_r², e_t², e_r·e_t over its noise lags, with ``e_r = r − p_x·s`` and
    ``e_t = t − p_y·s`` (p from the peak), each lag scaled to the peak's variance (coverage 1)."""
    K = result.n_beacons
    cols = np.arange(K)
    s, r, t = (result.corr[c].astype(np.float64) for c in range(3))
    s_pk = s[cols, idx]
    safe = np.where(s_pk > 0.0, s_pk, 1.0)
    p_x, p_y = r[cols, idx] / safe, t[cols, idx] / safe
    w = np.zeros(mask.shape)
    np.divide(1.0, result.coverage, out=w, where=mask)           # 1 / coverage on the noise lags, else 0
    e_r = r - p_x[:, None] * s
    e_t = t - p_y[:, None] * s
    n = np.maximum(mask.sum(axis=1), 1)
    return (np.sum(w * e_r * e_r, axis=1) / n, np.sum(w * e_t * e_t, axis=1) / n,
            np.sum(w * e_r * e_t, axis=1) / n)


def _impulse_response(sos, n: int) -> np.ndarray:
    import scipy.signal

    imp = np.zeros(n)
    imp[0] = 1.0
    return imp if sos is None else scipy.signal.sosfilt(sos, imp)


def noise_dof_terms(result: CorrelationResult, mask: np.ndarray, ct=None) -> tuple[np.ndarray, np.ndarray]:
    """Per row k of ``mask`` (K, n_lags): the lag count ``n_k`` and ``S_k = Σ_{a,b} ρ_k(τ_a − τ_b)²`` over its
    lags, with ``ρ_k`` the correlation of beacon k's correlator output in white channel noise from lag to
    lag: the normalised autocorrelation ``R_xx`` of its template through the band-pass, from the crosstalk
    table, ``R_xx(d) = Σ_j h[j] X_kk(d + j)`` (``x = h * w``), over ``|d| <= 2 samples_per_chip`` (beyond,
    sidelobes of order ``1/sqrt(E)``). A mean of squares over those lags has the variance of a chi-square
    with ``ν = n² / S`` degrees of freedom (Isserlis; pooled rows: ``(Σ n_k)² / Σ S_k``). ``S`` is zero
    without a crosstalk table (unknown)."""
    m = np.asarray(mask, dtype=np.float64)
    n = m.sum(axis=-1)
    ct = ct if ct is not None else result.crosstalk()
    if ct is None:
        return n, np.zeros_like(n)
    K = m.shape[-2]
    D = min(2 * int(result.samples_per_chip), m.shape[-1] - 1)
    J = max(int(ct.delta[-1]) - D + 1, 1)
    sos = getattr(result.bank, "template_sos", None) if ct.filtered else None
    key = (K, D, J, None if sos is None else np.asarray(sos, dtype=np.float64).tobytes())
    cache = ct.__dict__.setdefault("_noise_rho", {})      # the lag correlation depends on the templates only
    rho = cache.get(key)
    if rho is None:
        h = _impulse_response(sos, J)
        d = np.arange(-D, D + 1)
        k = np.arange(K)
        X = ct.at(k[:, None, None], k[:, None, None], d[None, :, None] + np.arange(J)[None, None, :])  # (K, 2D+1, J)
        R = X @ h                                                                    # (K, 2D+1)
        rho = cache[key] = R / np.where(R[:, D:D + 1] != 0.0, R[:, D:D + 1], 1.0)
    L = m.shape[-1]
    # pair counts at lag v = ±0..D (the same at -v as at v): a boolean mask's are integers, counted exactly
    # on the booleans (the float sum of 0/1 products gives the same integers, 8x the memory traffic)
    mb = mask if isinstance(mask, np.ndarray) and mask.dtype == np.bool_ else None
    half = [np.count_nonzero(mb[..., :L - v] & mb[..., v:], axis=-1).astype(np.float64) if mb is not None
            else np.sum(m[..., :L - v] * m[..., v:], axis=-1) for v in range(D + 1)]
    c = np.stack(half[:0:-1] + half, axis=-1)          # lags -D..D
    return n, np.sum(c * rho * rho, axis=-1)          # a mask (..., K, n_lags) of several frames: (..., K)


def noise_covariance(result: CorrelationResult, peak_index=None, side=None) -> tuple[np.ndarray, int]:
    """Pooled 3×3 white-equivalent noise covariance ``Σ_w`` of (v_sum, v_LR, v_BT) and its lag count.

    Uses every lag outside each beacon's main lobe (around ``peak_index``, default its dominant |s|
    peak) with at least ``MIN_COVERAGE`` overlap; see the module docstring.
    """
    if side is None:
        side = _outside_main_lobe(result, _peak_index(result) if peak_index is None else peak_index)
    mask = side & (result.coverage >= MIN_COVERAGE)
    count = int(mask.sum())
    if count == 0:
        return np.zeros((3, 3)), 0
    # z = s·E / sqrt(E·coverage) = s·sqrt(E / coverage): white-noise units (module docstring)
    scale = np.zeros(mask.shape)
    np.sqrt(result.energy[:, None] / result.coverage, out=scale, where=mask)
    z = (result.corr * scale[None].astype(result.corr.dtype)).reshape(3, -1).astype(np.float64)
    return (z @ z.T) / count, count


def check_mai(mai) -> str:
    """``mai`` if it is one of :data:`MAI`, else ConfigError naming ``correlation.mai``."""
    if mai not in MAI:
        raise ConfigError("correlation.mai", f"expected one of {', '.join(MAI)}, got {mai!r}")
    return mai


@dataclass
class _Joint:
    row: dict                 # beacon index -> row of the arrays below
    clean: np.ndarray         # (3, K, n_lags) correlations with the other present beacons' parts removed
    amplitudes: np.ndarray    # (P, 3) joint amplitudes a_s, a_r, a_t (volts of the received template)
    tau: np.ndarray           # (P,) emission lags
    inflation: np.ndarray     # (P,) E_k G_kk² (B C Bᵀ)_kk: variance of a cleaned peak over a single-code one
    moments: np.ndarray       # (P, 3) mean e_r'², e_t'², e_r'·e_t' of the model residuals at the noise lags
    pooled: np.ndarray        # (P, 3) the same from the pooled Σ_w when the model is complete (else = moments)
    sigma_w: np.ndarray       # (3, 3) pooled white-equivalent noise covariance of the residuals
    failed: dict              # beacon index -> reason (not separable, amplitude not positive)
    residual: np.ndarray | None = None   # (3, K, n_lags) correlations minus every modelled part (noise + the unmodelled)
    var_unit: np.ndarray | None = None   # (P,) (B C Bᵀ)_kk: var(a_k) over the white-equivalent σ² of the channel


def _joint_amplitudes(result: CorrelationResult, ct, idx: np.ndarray, present: np.ndarray,
                      noise_lags: np.ndarray, fixed=None, s_ref=None) -> _Joint:
    """Decorrelating detector over the detected lags (REFERENCES §8; module docstring, "MAI").

    ``fixed`` (K,) bool: rows whose emission lag is ``lags[idx] − peak_offset`` as given (weak interferers
    placed at their expected lags), not refined on ``s``. ``s_ref`` (K, n_lags): the ``s`` the emission lags
    are refined on (default the bank's; the cancellation passes the previous model's cleaned rows, on which
    a weak beacon's main lobe is not distorted by the strong beacons' sidelobes)."""
    lags = result.lags
    n = lags.size
    corr = result.corr.astype(np.float64)
    P = np.flatnonzero(present)
    spc = result.samples_per_chip
    # emission lag of each present beacon: its peak minus the band-pass delay, refined to the integer
    # shift whose template shape fits s around the peak best (adjacent lags can nearly tie)
    off = np.arange(-(spc - 1), spc)                                                   # the main lobe
    cols = idx[P][:, None] + off[None, :]                                              # (P, 2 spc - 1)
    inside = (cols >= 0) & (cols < n)
    cols = np.clip(cols, 0, n - 1)
    sref = corr[0] if s_ref is None else s_ref
    sw = np.where(inside, sref[P[:, None], cols], 0.0)
    base = lags[idx[P]] - ct.peak_offset[P]
    cand = base[:, None] + np.array([-1, 0, 1])[None, :]                               # (P, 3)
    x = ct.at(P[:, None, None], P[:, None, None], lags[cols][:, None, :] - cand[:, :, None])   # (P, 3, lobe)
    x = np.where(inside[:, None, :], x, 0.0)
    xx = np.einsum("pcl,pcl->pc", x, x)
    xs = np.einsum("pcl,pl->pc", x, sw)
    fit = np.where(xx > 0.0, xs * xs / np.where(xx > 0.0, xx, 1.0), 0.0)                # residual = |s|² − fit
    tau = cand[np.arange(P.size), np.argmax(fit, axis=1)]
    if fixed is not None:
        tau = np.where(np.asarray(fixed, dtype=bool)[P], base, tau)
    # one row per present beacon, at its detected peak: G a = z, per channel (a square system)
    G = ct.at(P[:, None], P[None, :], lags[idx[P]][:, None] - tau[None, :])            # (P, P)
    Z = corr[:, P, idx[P]].T                                                           # (P, 3)
    failed = {}
    try:
        B = np.linalg.inv(G)
        separable = np.linalg.norm(G, 1) * np.linalg.norm(B, 1) < 1e9          # condition number (1-norm)
    except np.linalg.LinAlgError:
        separable = False
    if not separable:
        for k in P:
            failed[k] = "MAI: the templates are not separable at these lags (singular cross-correlation matrix)"
        return _Joint({}, corr, np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3)),
                      np.zeros((0, 3)), np.zeros((3, 3)), failed)
    A = B @ Z                                                                          # (P, 3)
    # covariance: a = B z with B = G^-1 and cov(z_i, z_j) = σ² W[i, j](τ̂_i − τ̂_j) / E_j (white-equivalent);
    # the cleaned peak of beacon k is G_kk a_k, so its variance over the single-code one is E_k G_kk² V_kk
    tl = lags[idx[P]]
    C = ct.at(P[:, None], P[None, :], tl[:, None] - tl[None, :], "W") / result.energy[P][None, :]
    C = 0.5 * (C + C.T)
    var_unit = np.einsum("ij,jk,ik->i", B, C, B)
    inflation = var_unit * result.energy[P] * np.diag(G) ** 2
    # every beacon's modelled correlation functions; the cleaned rows keep only their own beacon's part
    Xall = ct.at(np.arange(result.n_beacons)[:, None, None], P[None, :, None],
                 lags[None, None, :] - tau[None, :, None])                             # (K, P, n)
    model = np.einsum("kpn,pc->ckn", Xall, A)                                          # (3, K, n)
    e = corr - model                                                                   # residuals: noise only
    clean = e.copy()
    clean[:, P] += Xall[P, np.arange(P.size)][None] * A.T[:, :, None]                  # add back the own part
    wgt = np.zeros(noise_lags.shape)
    np.divide(1.0, result.coverage, out=wgt, where=noise_lags)
    cnt = np.maximum(noise_lags.sum(axis=1), 1)
    s_pk = clean[0, P, idx[P]]
    ok = s_pk > 0.0
    safe = np.where(ok, s_pk, 1.0)
    px = np.where(ok, clean[1, P, idx[P]] / safe, 0.0)
    py = np.where(ok, clean[2, P, idx[P]] / safe, 0.0)
    er = e[1, P] - px[:, None] * e[0, P]
    et = e[2, P] - py[:, None] * e[0, P]
    wp, cp = wgt[P], cnt[P]
    moments = np.stack([np.sum(wp * er * er, axis=1) / cp, np.sum(wp * et * et, axis=1) / cp,
                        np.sum(wp * er * et, axis=1) / cp], axis=1)
    for j in np.flatnonzero(~ok):
        failed[int(P[j])] = f"MAI: s of the beacon alone is not positive ({s_pk[j]:.3g})"
    scale = np.zeros(noise_lags.shape)
    np.sqrt(result.energy[:, None] / result.coverage, out=scale, where=noise_lags)
    z = (e * scale[None]).reshape(3, -1)
    count = int(noise_lags.sum())
    sigma_w = (z @ z.T) / count if count else np.zeros((3, 3))
    if getattr(ct, "filtered", False):
        # the model holds every present beacon's whole correlation (band-pass included): the residuals of all
        # rows are noise only, and one pooled Σ_w (below) gives each beacon's numerators M_k Σ_w M_kᵀ
        pooled = None
    else:       # the own main-lobe tail is not modelled: only each beacon's own ratio residuals are free of it
        pooled = moments
    if pooled is None:
        Sw = sigma_w
        pooled = np.stack([Sw[1, 1] - 2 * px * Sw[0, 1] + px * px * Sw[0, 0],
                           Sw[2, 2] - 2 * py * Sw[0, 2] + py * py * Sw[0, 0],
                           Sw[1, 2] - py * Sw[0, 1] - px * Sw[0, 2] + px * py * Sw[0, 0]], axis=1) \
            / result.energy[P][:, None]
    return _Joint({int(k): j for j, k in enumerate(P)}, clean, A, tau, inflation, moments, pooled, sigma_w, failed,
                  e, var_unit)


def _cancel_and_redetect(result: CorrelationResult, ct, idx: np.ndarray, present: np.ndarray, expected_lags,
                         search_halfwidth: int, snr_threshold_db: float, psr_threshold_db: float):
    """Interference cancellation over the whole bank (module docstring, "Weak beacons and interferers").

    One joint model of every bank beacon — the detected at their peaks, the others at their expected lags
    plus the delay the detected show — gives each undetected beacon its correlations with every other
    beacon's part removed (``clean``); on those it is detected with the same SNR / PSR checks, or else kept in
    the model as an interferer when ``a_k² > var(â_k)``. A second solve places the newly detected at their
    peaks and drops the interferers that failed that test (skipped when nothing changes).

    Returns ``(joint, present, idx, noise_lags, found, interferers)``: the final joint model, the present
    beacons (those detected on the cleaned correlations added), their peak indices, the noise lags, ``found``
    {k: (snr_db, psr_db)} of the beacons detected only once the others' parts were removed, and the (K,)
    bool mask of the undetected beacons modelled as interferers."""
    K = result.n_beacons
    lags, spc = result.lags, result.samples_per_chip
    exp = np.asarray(expected_lags, dtype=np.int64)
    present, idx = present.copy(), idx.copy()
    rest = np.flatnonzero(~present)
    P = np.flatnonzero(present)
    interferers = np.zeros(K, dtype=bool)
    found: dict = {}
    noise_lags = _outside_main_lobe(result, idx) & (result.coverage >= MIN_COVERAGE)
    if rest.size == 0 or P.size == 0:
        return _joint_amplitudes(result, ct, idx, present, noise_lags), present, idx, noise_lags, found, interferers
    delay = int(np.median(lags[idx[P]] - exp[P]))
    trial_idx = idx.copy()
    trial_idx[rest] = np.clip(exp[rest] + delay - lags[0], 0, lags.size - 1)
    fixed = ~present
    nl = _outside_main_lobe(result, trial_idx) & (result.coverage >= MIN_COVERAGE)
    trial = _joint_amplitudes(result, ct, trial_idx, np.ones(K, dtype=bool), nl, fixed)
    if not trial.row:                               # not separable with every beacon: the detected alone
        return _joint_amplitudes(result, ct, idx, present, noise_lags), present, idx, noise_lags, found, interferers
    # 1. detection of the undetected on their cleaned correlations, within their search windows
    window = np.abs(lags[None, :] - exp[rest][:, None]) <= search_halfwidth                # (R, n)
    c_s = trial.clean[0, rest]
    mag = np.abs(c_s)
    j = np.argmax(np.where(window, mag, -1.0), axis=1)
    a = c_s[np.arange(rest.size), j]
    sigma = math.sqrt(max(float(trial.sigma_w[0, 0]), 0.0)) * np.sqrt(result.coverage[rest, j] / result.energy[rest])
    side = np.abs(lags[None, :] - lags[j][:, None]) >= spc
    sidelobe = np.max(mag * side, axis=1)
    for c in np.flatnonzero(a > 0.0):
        snr_k = _db(float(a[c]), float(sigma[c]))
        psr_k = _db(float(a[c]), float(sidelobe[c])) if side[c].any() else DB_CAP
        if snr_k >= snr_threshold_db and psr_k >= psr_threshold_db:
            k = int(rest[c])
            present[k], idx[k] = True, int(j[c])
            found[k] = (snr_k, psr_k)
    # 2. the others stay in the model when their amplitude exceeds its own standard deviation
    for k in rest:
        if not present[k]:
            r = trial.row[int(k)]
            amp = float(trial.amplitudes[r, 0])
            interferers[k] = amp > 0.0 and amp * amp > max(float(trial.sigma_w[0, 0]), 0.0) * float(trial.var_unit[r])
            idx[k] = trial_idx[k] if interferers[k] else idx[k]
    if all(present[k] or interferers[k] for k in rest) and all(idx[k] == trial_idx[k] for k in found):
        return trial, present, trial_idx, nl, found, interferers
    noise_lags = _outside_main_lobe(result, idx) & (result.coverage >= MIN_COVERAGE)
    joint = _joint_amplitudes(result, ct, idx, present | interferers, noise_lags, interferers, s_ref=trial.clean[0])
    if not joint.row:
        return trial, present, trial_idx, nl, found, interferers
    return joint, present, idx, noise_lags, found, interferers



def joint_amplitudes(result: CorrelationResult, present=None, crosstalk=None) -> tuple[np.ndarray, np.ndarray]:
    """Joint least-squares amplitudes (K, 3) of every beacon in s, r, t and their emission lags (K,).

    ``present`` (K,) bool selects the beacons of the model (default: all), at their dominant ``|s|`` peaks;
    rows not in it are NaN / -1. The core of ``detect(..., mai="joint")``, for analysis and tests.
    """
    K = result.n_beacons
    present = np.ones(K, dtype=bool) if present is None else np.asarray(present, dtype=bool)
    ct = crosstalk if crosstalk is not None else result.crosstalk()
    if ct is None:
        raise ConfigError("correlation.mai", "joint amplitudes need the bank's crosstalk")
    idx = _peak_index(result)
    noise_lags = _outside_main_lobe(result, idx) & (result.coverage >= MIN_COVERAGE)
    j = _joint_amplitudes(result, ct, idx, present, noise_lags)
    A = np.full((K, 3), np.nan)
    tau = np.full(K, -1, dtype=np.int64)
    for k, row in j.row.items():
        A[k], tau[k] = j.amplitudes[row], j.tau[row]
    return A, tau


def _saturation_reasons(result: CorrelationResult, sat, sigma_w, var_scale, clip_excess_v) -> list[str]:
    """Per beacon, why its saturated channels reject it ('' when they do not): every beacon when no bound
    is given, else those whose peak the clipping could move by more than ``CLIP_BIAS_FRACTION`` of its
    noise σ (lps.correlation.clipping)."""
    from lps.correlation.clipping import CLIP_BIAS_FRACTION

    K = result.n_beacons
    names = [CHANNELS[c] for c in range(3) if sat[c]]
    if not names:
        return [""] * K
    if clip_excess_v is None:
        return [f"channel{'s' if len(names) > 1 else ''} {', '.join(names)} saturated"] * K
    excess = np.asarray(clip_excess_v, dtype=float).reshape(-1)
    if excess.shape != (3,):
        raise ConfigError("clip_excess_v", f"expected 3 bounds [v_sum, v_LR, v_BT], got {excess.shape}")
    # max|w_i| of the bank's waveforms (CorrelationBank.waveform_peak, kept by subset banks, which drop the
    # waveforms); without it the always-valid |w_n| <= ||w||_2 = sqrt(E_i)
    w_peak = getattr(result.bank, "waveform_peak", None)
    if w_peak is None:
        waves = getattr(result.bank, "_waveforms", None)
        w_peak = np.abs(waves).max(axis=1) if waves is not None else np.sqrt(result.energy)
    out = []
    for k in range(K):
        bad = []
        for c in np.flatnonzero(sat):
            sigma = math.sqrt(max(float(sigma_w[c, c] * var_scale[k]), 0.0))
            bias = float(excess[c]) * float(w_peak[k]) / float(result.energy[k])
            if bias <= CLIP_BIAS_FRACTION * sigma:
                continue
            if math.isinf(bias):
                bad.append(f"{CHANNELS[c]} (clipping beyond the noise tail)")
            else:
                bad.append(f"{CHANNELS[c]} (clipping may bias the peak by "
                           f"{bias / sigma if sigma > 0 else math.inf:.2g} sigma > {CLIP_BIAS_FRACTION:g})")
        out.append(f"channel{'s' if len(bad) > 1 else ''} {', '.join(bad)} saturated" if bad else "")
    return out


def check_ratio(ratio) -> str:
    """``ratio`` if it is one of :data:`RATIOS`, else ConfigError naming ``correlation.ratio``."""
    if ratio not in RATIOS:
        raise ConfigError("correlation.ratio", f"expected one of {', '.join(RATIOS)}, got {ratio!r}")
    return ratio


def _check_options(result: CorrelationResult, beacon_ids, expected_lags, ratio, lobe_halfwidth, mai):
    """The checks of :func:`detect`'s options; returns the beacon ids (str) and the expected lags (or None)."""
    check_ratio(ratio)
    check_mai(mai)
    if ratio == "lobe" and (isinstance(lobe_halfwidth, bool) or not isinstance(lobe_halfwidth, (int, np.integer))
                            or not 1 <= lobe_halfwidth < result.samples_per_chip):
        raise ConfigError("correlation.lobe_halfwidth", f"expected an integer in [1, {result.samples_per_chip - 1}] "
                                                        f"(inside the main lobe), got {lobe_halfwidth!r}")
    K = result.n_beacons
    ids = [str(b) for b in beacon_ids]
    if len(ids) != K:
        raise ConfigError("beacon_ids", f"expected {K} ids (one per waveform), got {len(ids)}")
    if expected_lags is None:
        expected_lags = result.expected_lags
    if expected_lags is not None:
        expected_lags = np.asarray(expected_lags)
        if expected_lags.shape != (K,):
            raise ConfigError("expected_lags", f"expected {K} lags, got shape {expected_lags.shape}")
    return ids, expected_lags


def detect(result: CorrelationResult, beacon_ids, expected_lags=None, search_halfwidth: int | None = None,
           saturated=None, snr_threshold_db: float = SNR_THRESHOLD_DB,
           psr_threshold_db: float = PSR_THRESHOLD_DB, reject_saturated: bool = True,
           min_snr_db: float | None = None, min_psr_db: float | None = None, ratio: str = "peak",
           lobe_halfwidth: int = 2, mai: str = "joint", crosstalk=None, clip_excess_v=None) -> list[BeaconPeakData]:
    """Peaks of ``s_i``, ratios (Eqs. 4.3–4.4) and quality records, one per beacon.

    Parameters
    ----------
    result : CorrelationResult
        Output of ``CorrelationBank.correlate``.
    beacon_ids : sequence of str
        One id per waveform row.
    expected_lags : (K,) ints, optional
        Default: the bank's (``result.expected_lags``). With them a peak outside
        ``expected ± search_halfwidth`` is not detected.
    search_halfwidth : int, optional
        Default: the bank's, else ``2 · samples_per_chip``.
    saturated : (3,) bool, optional
        The frame's per-channel saturation flags (``RawFrameData.saturated`` / ``.saturation()``).
    snr_threshold_db, psr_threshold_db : float
        Detection thresholds on ``snr_db`` and ``psr_db`` (module docstring).
    reject_saturated : bool
        A clipped channel biases the ratios: by default such beacons are not detected.
    clip_excess_v : (3,) float, optional
        Per channel, a bound on the clipped samples' summed excess (volts;
        :func:`lps.correlation.clipping.clip_excess_bound`). With it a saturated channel rejects only the
        beacons whose peak that bound could move by more than ``CLIP_BIAS_FRACTION`` of its noise σ;
        without it (or where it is ``inf``) any saturated channel rejects every beacon.
    min_snr_db, min_psr_db : float, optional
        Aliases of ``snr_threshold_db`` / ``psr_threshold_db`` (the ``[correlation]`` TOML keys).
    ratio : {"peak", "lobe"}
        ``peak``: Eqs. 4.3-4.4 at the peak lag (thesis); ``lobe``: least squares over the
        ``lobe_halfwidth`` lags either side of it (module docstring).
    mai : {"joint", "none"}
        ``joint`` (default): every detected beacon's amplitudes in s, r, t estimated jointly, free of the
        other beacons' interference (module docstring); ``none``: the thesis' single-code reading.
    crosstalk : lps.correlation.bank.Crosstalk, optional
        For ``mai="joint"``; default: the bank's (``result.crosstalk()``).

    Returns
    -------
    list[BeaconPeakData]
        In waveform order.

    Examples
    --------
    >>> import numpy as np
    >>> from lps.correlation.bank import CorrelationBank
    >>> rng = np.random.default_rng(2)
    >>> w = rng.choice([-1.0, 1.0], size=(2, 255))
    >>> v = 0.01 * rng.standard_normal((3, 300))
    >>> v[:, 10:265] += [[1.0], [0.2], [-0.1]] * w[0]
    >>> res = CorrelationBank(w, 300, expected_lags=[10, 20], search_halfwidth=8).correlate(v)
    >>> a, b = detect(res, ["B1", "B2"])
    >>> a.detected, a.lag_samples, round(a.p_x, 2), round(a.p_y, 2), b.detected
    (True, 10, 0.2, -0.1, False)
    """
    ids, expected_lags = _check_options(result, beacon_ids, expected_lags, ratio, lobe_halfwidth, mai)
    if min_snr_db is not None:
        snr_threshold_db = float(min_snr_db)
    if min_psr_db is not None:
        psr_threshold_db = float(min_psr_db)
    K = result.n_beacons
    if search_halfwidth is None:
        search_halfwidth = result.search_halfwidth or 2 * result.samples_per_chip
    sat = np.zeros(3, dtype=bool) if saturated is None else np.asarray(saturated, dtype=bool).reshape(-1)
    if sat.shape != (3,):
        raise ConfigError("saturated", f"expected 3 flags [v_sum, v_LR, v_BT], got {sat.shape}")

    idx = _peak_index(result)
    side = _outside_main_lobe(result, idx)
    sigma_w, n_noise = noise_covariance(result, side=side)
    has_side = side.any(axis=1)
    sidelobes = np.max(np.abs(result.s) * side, axis=1)
    noise_lags = side & (result.coverage >= MIN_COVERAGE)
    n_res = noise_lags.sum(axis=1)
    m_rr, m_tt, m_rt = _ratio_residual_moments(result, idx, noise_lags)
    cols = np.arange(K)
    at_peak = result.corr[:, cols, idx].astype(np.float64)            # (3, K): s, r, t at each peak
    var_scale = result.coverage[cols, idx] / result.energy
    peak_lags = result.lags[idx]
    # 1. the checks of the single-code reading (s peak, SNR, PSR, lag); saturation is judged apart, so a
    #    clipped frame's beacons still enter the MAI model below (their peaks are real)
    signal_reasons = []
    sat_reasons = _saturation_reasons(result, sat, sigma_w, var_scale, clip_excess_v) if reject_saturated \
        else [""] * K
    snr, psr = np.zeros(K), np.zeros(K)
    for k in range(K):
        lag = int(peak_lags[k])
        s_k = float(at_peak[0, k])
        sigma_s = math.sqrt(max(float(sigma_w[0, 0] * var_scale[k]), 0.0))
        snr[k] = _db(abs(s_k), sigma_s)
        psr[k] = _db(abs(s_k), float(sidelobes[k]))
        reasons = []
        if not s_k > 0.0:
            reasons.append(f"dominant peak of s is not positive ({s_k:.3g} at lag {lag})")
        if n_noise == 0:
            reasons.append("no lags outside the main lobe to measure the noise floor")
        elif snr[k] < snr_threshold_db:
            reasons.append(f"snr {snr[k]:.1f} dB below {snr_threshold_db:g} dB threshold")
        if has_side[k] and psr[k] < psr_threshold_db:
            reasons.append(f"psr {psr[k]:.1f} dB below {psr_threshold_db:g} dB threshold")
        if expected_lags is not None and abs(lag - int(expected_lags[k])) > search_halfwidth:
            reasons.append(f"peak at lag {lag}, expected {int(expected_lags[k])} ± {search_halfwidth}")
        signal_reasons.append(reasons)
    present = np.array([not r for r in signal_reasons], dtype=bool)

    # 2. the joint (decorrelating) amplitudes of every present beacon in s, r and t (module docstring)
    joint = None
    if mai == "joint" and present.any():
        ct = crosstalk if crosstalk is not None else result.crosstalk()
        if ct is None:
            raise ConfigError("correlation.mai", "'joint' needs the bank's crosstalk (a CorrelationResult from "
                                                 "CorrelationBank.correlate, or crosstalk=bank.crosstalk())")
        if expected_lags is not None and not present.all():     # weak beacons and interferers (module docstring)
            joint, present, idx, noise_lags, found, _interf = _cancel_and_redetect(
                result, ct, idx, present, expected_lags, search_halfwidth, snr_threshold_db, psr_threshold_db)
            for k, (snr[k], psr[k]) in found.items():
                signal_reasons[k] = []
            n_res = noise_lags.sum(axis=1)
            if found:                   # their peaks on the cleaned correlations (the others' as before)
                fk = np.array(sorted(found))
                peak_lags, at_peak, var_scale = peak_lags.copy(), at_peak.copy(), var_scale.copy()
                peak_lags[fk] = result.lags[idx[fk]]
                at_peak[:, fk] = result.corr[:, fk, idx[fk]]
                var_scale[fk] = result.coverage[fk, idx[fk]] / result.energy[fk]
        else:
            joint = _joint_amplitudes(result, ct, idx, present, noise_lags)
        for k in np.flatnonzero(present):
            if k in joint.failed:
                signal_reasons[k].append(joint.failed[k])

    # degrees of freedom of each beacon's noise estimate (noise_dof_terms): its own lags, or all rows pooled
    try:
        n_k, S_k = noise_dof_terms(result, noise_lags, crosstalk)
    except ConfigError:             # a lag window the crosstalk table does not cover: unknown
        n_k, S_k = np.zeros(K), np.zeros(K)
    nu_own = np.divide(n_k * n_k, S_k, out=np.zeros(K), where=S_k > 0.0)
    nu_pool = float(n_k.sum() ** 2 / S_k.sum()) if S_k.sum() > 0.0 else 0.0
    out = []
    for k in range(K):
        lag = int(peak_lags[k])
        s, r, t = float(at_peak[0, k]), float(at_peak[1, k]), float(at_peak[2, k])
        cov3 = sigma_w * var_scale[k]
        reasons = ([sat_reasons[k]] if sat_reasons[k] else []) + signal_reasons[k]
        detected = not reasons
        jk = None if joint is None else joint.row.get(k)

        if detected:
            if jk is not None:              # joint: the correlations of this beacon alone (MAI removed)
                src, f = joint.clean, float(joint.inflation[jk])
                s, r, t = (float(v) for v in src[:, k, idx[k]])
                mrr, mtt, mrt = joint.pooled[jk]
                sig3 = joint.sigma_w * var_scale[k] * f
            else:
                src, f = result.corr, 1.0
                mrr, mtt, mrt = float(m_rr[k]), float(m_tt[k]), float(m_rt[k])
                sig3 = cov3
            p_x, p_y = r / s, t / s
            if ratio == "lobe":
                w = slice(max(int(idx[k]) - lobe_halfwidth, 0), int(idx[k]) + lobe_halfwidth + 1)
                sw = src[0, k, w].astype(np.float64)
                ss = float(sw @ sw)
                if ss > 0.0:
                    p_x = float(src[1, k, w].astype(np.float64) @ sw) / ss
                    p_y = float(src[2, k, w].astype(np.float64) @ sw) / ss
            s2 = s * s
            if n_res[k] >= MIN_RESIDUAL_LAGS:   # measured numerators of J Σ Jᵀ: free of the signal
                vx, vy, cxy = f * mrr / s2, f * mtt / s2, f * mrt / s2
                pooled_here = jk is not None and getattr(crosstalk or result.crosstalk(), "filtered", False)
                nu = nu_pool if pooled_here else float(nu_own[k])
            else:                   # J Σ Jᵀ with the pooled Σ, written out
                nu = nu_pool
                (ss, sr, st), (_, rr, rt), (_, _, tt) = sig3.tolist()
                vx = (rr - 2.0 * p_x * sr + p_x * p_x * ss) / s2
                vy = (tt - 2.0 * p_y * st + p_y * p_y * ss) / s2
                cxy = (rt - p_y * sr - p_x * st + p_x * p_y * ss) / s2
            sx, sy = math.sqrt(max(vx, 0.0)), math.sqrt(max(vy, 0.0))
        else:
            p_x = p_y = 0.0
            sx = sy = math.inf
            cxy = 0.0
            nu = 0.0
        out.append(BeaconPeakData(ids[k], lag, s, r, t, p_x, p_y, float(psr[k]), float(snr[k]), bool(sat.any()),
                                  detected, "; ".join(reasons), sx, sy, cxy, nu))
    return out


def _db_many(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """:func:`_db` element-wise."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v = np.clip(20.0 * np.log10(num / den), -DB_CAP, DB_CAP)
    return np.where(den <= 0.0, np.where(num > 0.0, DB_CAP, -DB_CAP), np.where(num <= 0.0, -DB_CAP, v))


def detect_many(results, beacon_ids, expected_lags=None, saturated=None, clip_excess_v=None,
                snr_threshold_db: float = SNR_THRESHOLD_DB, psr_threshold_db: float = PSR_THRESHOLD_DB,
                reject_saturated: bool = True, min_snr_db: float | None = None, min_psr_db: float | None = None,
                ratio: str = "peak", lobe_halfwidth: int = 2, mai: str = "joint",
                crosstalk=None) -> list[list[BeaconPeakData]]:
    """:func:`detect` of many frames correlated by one bank (``CorrelationBank.correlate_many``, e.g. every
    receiver of a sync tick), the common case vectorised across the frames.

    The common case is every beacon passing the single-code checks with ``mai="joint"``: then each frame's
    peaks, noise covariance, joint (decorrelating) amplitudes over all K beacons, cleaned correlations and
    ratio covariances are the arithmetic of :func:`detect` on stacked (F, 3, K, n_lags) arrays — one
    batched K×K inverse, one gather of the crosstalk table, a few reductions — instead of ~150 small array
    operations per frame. The same numbers as :func:`detect` frame by frame (the same float64 operations,
    batched; tests/test_correlation_fleet.py holds them to 1e-12 relative). Every other frame — a beacon
    missing or weak (the cancellation and re-detection of the module docstring), templates not separable,
    a cleaned peak not positive, ``mai="none"``, results of different banks — goes through :func:`detect`.

    Parameters
    ----------
    results : sequence of CorrelationResult
    beacon_ids, expected_lags, ratio, lobe_halfwidth, mai, crosstalk, thresholds
        As for :func:`detect` (shared by every frame).
    saturated, clip_excess_v : sequences, optional
        Per frame, what :func:`detect` takes for one (``None`` entries allowed).

    Returns
    -------
    list of list[BeaconPeakData]
        Per frame, in waveform order.
    """
    results = list(results)
    F = len(results)
    sats = [None] * F if saturated is None else list(saturated)
    clips = [None] * F if clip_excess_v is None else list(clip_excess_v)
    if len(sats) != F or len(clips) != F:
        raise ConfigError("saturated", f"expected one entry per frame ({F}), got {len(sats)} saturation flags "
                                       f"and {len(clips)} clipping bounds")
    kw = {"snr_threshold_db": snr_threshold_db, "psr_threshold_db": psr_threshold_db,
          "reject_saturated": reject_saturated, "min_snr_db": min_snr_db, "min_psr_db": min_psr_db, "ratio": ratio,
          "lobe_halfwidth": lobe_halfwidth, "mai": mai, "crosstalk": crosstalk}
    out: list = [None] * F

    def one(i: int) -> None:
        out[i] = detect(results[i], beacon_ids, expected_lags, saturated=sats[i], clip_excess_v=clips[i], **kw)

    if F == 0:
        return out
    if F > DETECT_CHUNK_FRAMES:
        for i in range(0, F, DETECT_CHUNK_FRAMES):
            j = slice(i, i + DETECT_CHUNK_FRAMES)
            out[j] = detect_many(results[j], beacon_ids, expected_lags, sats[j], clips[j], **kw)
        return out
    r0 = results[0]
    bank = r0.bank
    ids, exp = _check_options(r0, beacon_ids, expected_lags, ratio, lobe_halfwidth, mai)
    ct = crosstalk if crosstalk is not None else r0.crosstalk()
    if (mai != "joint" or ct is None
            or any(r.bank is not bank or r.corr.shape != r0.corr.shape for r in results)):
        for i in range(F):
            one(i)
        return out
    rest = np.arange(F)
    if min_snr_db is not None:
        snr_threshold_db = float(min_snr_db)
    if min_psr_db is not None:
        psr_threshold_db = float(min_psr_db)
    K = r0.n_beacons
    halfwidth = r0.search_halfwidth or 2 * r0.samples_per_chip
    lags, cov, energy, spc = r0.lags, r0.coverage, r0.energy, r0.samples_per_chip
    n = lags.size
    kk = np.arange(K)
    corr32 = np.stack([results[i].corr for i in rest])                        # (F', 3, K, n), the bank's dtype
    fr = np.arange(rest.size)[:, None]
    s32 = corr32[:, 0]
    idx = np.argmax(np.abs(s32), axis=2)                                        # (F', K)
    peak_lags = lags[idx]
    side = np.abs(lags[None, None, :] - peak_lags[:, :, None]) >= spc          # (F', K, n)
    covered = cov >= MIN_COVERAGE
    noise_lags = side & covered[None]
    count = noise_lags.sum(axis=(1, 2))                                         # (F',)
    # noise_covariance: z = corr · sqrt(E / coverage) on the noise lags (in the bank's dtype, as there)
    unit = np.zeros(cov.shape)
    np.sqrt(energy[:, None] / cov, out=unit, where=covered)
    unit_noise = unit[None] * noise_lags                                        # sqrt(E / coverage) on the noise lags
    z = (corr32 * unit_noise.astype(corr32.dtype)[:, None]).reshape(rest.size, 3, -1).astype(np.float64)
    sigma_w = np.matmul(z, z.transpose(0, 2, 1)) / np.maximum(count, 1)[:, None, None]
    has_side = side.any(axis=2)
    sidelobes = np.max(np.abs(s32) * side, axis=2).astype(np.float64)
    corr = corr32.astype(np.float64)
    at_peak = corr[fr[:, :, None], np.arange(3)[None, :, None], kk[None, None, :], idx[:, None, :]]   # (F', 3, K)
    var_scale = cov[kk[None, :], idx] / energy[None, :]
    s_pk = at_peak[:, 0]
    sigma_s = np.sqrt(np.maximum(sigma_w[:, 0, 0][:, None] * var_scale, 0.0))
    snr = _db_many(np.abs(s_pk), sigma_s)
    psr = _db_many(np.abs(s_pk), sidelobes)
    present = (s_pk > 0.0) & (count > 0)[:, None] & ~(snr < snr_threshold_db) & ~(has_side & (psr < psr_threshold_db))
    if exp is not None:
        present &= np.abs(peak_lags - np.asarray(exp, dtype=np.int64)[None, :]) <= halfwidth
    fast = present.all(axis=1)
    # the joint amplitudes of every beacon at its peak (_joint_amplitudes with P = all K), batched
    off = np.arange(-(spc - 1), spc)
    cols = idx[:, :, None] + off                                                # (F', K, 2 spc - 1)
    inside = (cols >= 0) & (cols < n)
    cols = np.clip(cols, 0, n - 1)
    sw = np.where(inside, np.take_along_axis(corr[:, 0], cols, axis=2), 0.0)
    base = peak_lags - ct.peak_offset[None, :]
    cand = base[:, :, None] + np.array([-1, 0, 1])                              # (F', K, 3)
    x = ct.at(kk[None, :, None, None], kk[None, :, None, None], lags[cols][:, :, None, :] - cand[:, :, :, None])
    x = np.where(inside[:, :, None, :], x, 0.0)                                 # (F', K, 3, lobe)
    xx = np.einsum("fpcl,fpcl->fpc", x, x)
    xs = np.einsum("fpcl,fpl->fpc", x, sw)
    fit = np.where(xx > 0.0, xs * xs / np.where(xx > 0.0, xx, 1.0), 0.0)
    tau = np.take_along_axis(cand, np.argmax(fit, axis=2)[:, :, None], axis=2)[:, :, 0]   # (F', K)
    G = ct.at(kk[None, :, None], kk[None, None, :], peak_lags[:, :, None] - tau[:, None, :])   # (F', K, K)
    Z = at_peak.transpose(0, 2, 1)                                              # (F', K, 3)
    try:
        B = np.linalg.inv(G)
        sep = np.abs(G).sum(axis=1).max(axis=1) * np.abs(B).sum(axis=1).max(axis=1) < 1e9
    except np.linalg.LinAlgError:     # some frame's matrix is singular: frame by frame
        B, sep = np.zeros_like(G), np.zeros(rest.size, dtype=bool)
    fast &= sep
    A = np.matmul(B, Z)                                                         # (F', K, 3)
    C = ct.at(kk[None, :, None], kk[None, None, :], peak_lags[:, :, None] - peak_lags[:, None, :], "W") \
        / energy[None, None, :]
    C = 0.5 * (C + C.transpose(0, 2, 1))
    var_unit = np.einsum("fij,fjk,fik->fi", B, C, B)
    inflation = var_unit * energy[None, :] * np.diagonal(G, axis1=1, axis2=2) ** 2
    Xall = ct.at(kk[None, :, None, None], kk[None, None, :, None],
                 lags[None, None, None, :] - tau[:, None, :, None])             # (F', K, K, n)
    model = np.einsum("fkpn,fpc->fckn", Xall, A)
    e = corr - model
    clean = e + Xall[:, kk, kk][:, None] * A.transpose(0, 2, 1)[:, :, :, None]
    c_pk = clean[fr[:, :, None], np.arange(3)[None, :, None], kk[None, None, :], idx[:, None, :]]   # (F', 3, K)
    ok = c_pk[:, 0] > 0.0
    fast &= ok.all(axis=1)
    safe = np.where(ok, c_pk[:, 0], 1.0)
    px, py = np.where(ok, c_pk[:, 1] / safe, 0.0), np.where(ok, c_pk[:, 2] / safe, 0.0)
    n_res = noise_lags.sum(axis=2)
    zj = (e * unit_noise[:, None]).reshape(rest.size, 3, -1)     # the white-equivalent Σ_w of the model residuals
    Sw = np.matmul(zj, zj.transpose(0, 2, 1)) / np.maximum(count, 1)[:, None, None]
    if getattr(ct, "filtered", False):      # one pooled Σ_w of the model residuals (see _joint_amplitudes)
        pooled = np.stack([Sw[:, 1, 1, None] - 2 * px * Sw[:, 0, 1, None] + px * px * Sw[:, 0, 0, None],
                           Sw[:, 2, 2, None] - 2 * py * Sw[:, 0, 2, None] + py * py * Sw[:, 0, 0, None],
                           Sw[:, 1, 2, None] - py * Sw[:, 0, 1, None] - px * Sw[:, 0, 2, None]
                           + px * py * Sw[:, 0, 0, None]], axis=2) / energy[None, :, None]
    else:                                   # each beacon's own ratio residuals (the own main-lobe tail unmodelled)
        wgt = np.zeros(noise_lags.shape)
        np.divide(1.0, np.broadcast_to(cov[None], noise_lags.shape), out=wgt, where=noise_lags)
        cnt = np.maximum(n_res, 1)
        er = e[:, 1] - px[:, :, None] * e[:, 0]
        et = e[:, 2] - py[:, :, None] * e[:, 0]
        pooled = np.stack([np.sum(wgt * er * er, axis=2) / cnt, np.sum(wgt * et * et, axis=2) / cnt,
                           np.sum(wgt * er * et, axis=2) / cnt], axis=2)
    s_c, r_c, t_c = c_pk[:, 0], c_pk[:, 1], c_pk[:, 2]
    p_x, p_y = r_c / safe, t_c / safe
    if ratio == "lobe":                     # least squares over the lags around the peak, within the row
        h = int(lobe_halfwidth)
        lc = idx[:, :, None] + np.arange(-h, h + 1)
        lin = (lc >= 0) & (lc < n)
        lc = np.clip(lc, 0, n - 1)
        lw = [np.where(lin, np.take_along_axis(clean[:, c], lc, axis=2), 0.0) for c in range(3)]
        ss = np.einsum("fkl,fkl->fk", lw[0], lw[0])
        pos = ss > 0.0
        den = np.where(pos, ss, 1.0)
        p_x = np.where(pos, np.einsum("fkl,fkl->fk", lw[1], lw[0]) / den, p_x)
        p_y = np.where(pos, np.einsum("fkl,fkl->fk", lw[2], lw[0]) / den, p_y)
    s2 = s_c * s_c
    s2 = np.where(s2 > 0.0, s2, 1.0)
    vx, vy, cxy = (inflation * pooled[:, :, j] / s2 for j in range(3))
    if (n_res < MIN_RESIDUAL_LAGS).any():   # J Σ Jᵀ with the pooled Σ where a beacon has too few noise lags
        sig = Sw[:, None] * var_scale[:, :, None, None] * inflation[:, :, None, None]
        ss_, sr_, st_ = sig[..., 0, 0], sig[..., 0, 1], sig[..., 0, 2]
        rr_, rt_, tt_ = sig[..., 1, 1], sig[..., 1, 2], sig[..., 2, 2]
        few = n_res < MIN_RESIDUAL_LAGS
        vx = np.where(few, (rr_ - 2.0 * p_x * sr_ + p_x * p_x * ss_) / s2, vx)
        vy = np.where(few, (tt_ - 2.0 * p_y * st_ + p_y * p_y * ss_) / s2, vy)
        cxy = np.where(few, (rt_ - p_y * sr_ - p_x * st_ + p_x * p_y * ss_) / s2, cxy)
    sx, sy = np.sqrt(np.maximum(vx, 0.0)), np.sqrt(np.maximum(vy, 0.0))
    # noise_dof as detect gives it (every beacon in the joint model): pooled over the rows when Σ_w is pooled
    # (filtered templates) or a beacon has too few noise lags, else its own lags' (noise_dof_terms)
    try:
        n_k, S_k = noise_dof_terms(r0, noise_lags, ct)                          # (F', K)
    except ConfigError:             # a lag window the crosstalk table does not cover: unknown
        n_k, S_k = np.zeros((rest.size, K)), np.zeros((rest.size, K))
    nu_own = np.divide(n_k * n_k, S_k, out=np.zeros_like(S_k), where=S_k > 0.0)
    S_sum = S_k.sum(axis=1, keepdims=True)
    nu_pool = np.divide(n_k.sum(axis=1, keepdims=True) ** 2, S_sum, out=np.zeros_like(S_sum), where=S_sum > 0.0)
    nu = np.where((n_res < MIN_RESIDUAL_LAGS) | bool(getattr(ct, "filtered", False)),
                  np.broadcast_to(nu_pool, nu_own.shape), nu_own)
    rows = {name: a.tolist() for name, a in (("lag", peak_lags), ("s", s_c), ("r", r_c), ("t", t_c), ("px", p_x),
                                              ("py", p_y), ("psr", psr), ("snr", snr), ("sx", sx), ("sy", sy),
                                              ("cxy", cxy), ("s0", at_peak[:, 0]), ("r0", at_peak[:, 1]),
                                              ("t0", at_peak[:, 2]), ("nu", nu))}
    for j, i in enumerate(rest.tolist()):
        if not fast[j]:
            one(i)
            continue
        sat = np.zeros(3, dtype=bool) if sats[i] is None else np.asarray(sats[i], dtype=bool).reshape(-1)
        if sat.shape != (3,):
            raise ConfigError("saturated", f"expected 3 flags [v_sum, v_LR, v_BT], got {sat.shape}")
        sat_reasons = (_saturation_reasons(results[i], sat, sigma_w[j], var_scale[j], clips[i])
                       if reject_saturated and sat.any() else [""] * K)
        g = {name: v[j] for name, v in rows.items()}
        peaks = []
        for k in range(K):
            if sat_reasons[k]:
                peaks.append(BeaconPeakData(ids[k], g["lag"][k], g["s0"][k], g["r0"][k], g["t0"][k], 0.0, 0.0,
                                            g["psr"][k], g["snr"][k], bool(sat.any()), False, sat_reasons[k],
                                            math.inf, math.inf, 0.0))
            else:
                peaks.append(BeaconPeakData(ids[k], g["lag"][k], g["s"][k], g["r"][k], g["t"][k], g["px"][k],
                                            g["py"][k], g["psr"][k], g["snr"][k], bool(sat.any()), True, "",
                                            g["sx"][k], g["sy"][k], g["cxy"][k], g["nu"][k]))
        out[i] = peaks
    return out
