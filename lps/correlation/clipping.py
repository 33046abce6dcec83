"""How much a few clipped ADC samples can move a correlation peak (issue 15: a clipped channel used to
discard every beacon of its frame).

A sample the ADC clipped at a rail (code 0 or ``adc_full_scale``) reads ``c`` instead of its true value
``c + e`` (``e ≥ 0`` above the top rail, mirrored at the bottom one). The bank's peak of beacon i is
``Σ_n v[n + τ] w_i[n] / E_i`` (:mod:`lps.correlation.bank`), so k clipped samples move it by

    |δ| = |Σ_clipped e_n w_i[n − τ]| / E_i  ≤  (Σ_clipped e_n) · max|w_i| / E_i,

against the peak's own noise standard deviation ``σ_i = sqrt(Σ_w[c, c] · coverage / E_i)`` (the
white-equivalent noise measured in the frame, :mod:`lps.correlation.peaks`).

Bounding the excesses
---------------------
The true excess of a clipped sample is not in the data; it is bounded from the channel's own sample
statistics. With the channel's unclipped samples of mean μ and standard deviation σ (codes) and the rails
``d_hi = (full_scale − μ)/σ`` and ``d_lo = μ/σ`` standard deviations away, a Gaussian model of the
samples predicts ``λ = N·(Q(d_hi) + Q(d_lo))`` clipped samples per frame, and the excess of a sample past
a rail, given that it passed it, has ``P(e > σ·x | passed) = Q(d + x)/Q(d)``. A union bound over the k
clipped samples at level α (``CLIP_ALPHA`` = 1e-3, the false-alarm level of the detection threshold)
gives every excess at most ``σ·(Q⁻¹(α/k · Q(d)) − d)``, whatever the samples' correlation, and the sum at
most k times that. The model is checked first: when more samples are clipped than a Poisson count of mean
λ reaches with probability α, the clipping is not a noise tail (the gain is too high, or a strong signal
clips) and the excess is unbounded (``inf``): the channel is then saturated as before.

When noise dominates the channel (v_LR, v_BT at 10 dB) the bound is a few ADC codes on a correlation
whose noise σ is ~4 codes, so a handful of clipped samples keep the beacons; at high SNR the peak's σ is
tiny and any clipping rejects them (their ratios would be biased beyond their covariance).

Decision (:func:`lps.correlation.peaks.detect`, ``clip_excess_v``): a saturated channel is usable for
beacon i when the bound on ``|δ|`` is at most ``CLIP_BIAS_FRACTION`` = 0.1 of ``σ_i``; a bias of f·σ adds
f² (1 %) to the peak's mean-squared error, and at most ``(1 + |p|)·f/sqrt(1 + p²) ≤ √2·f`` of σ to a ratio
``p = r/s`` whose two channels are both clipped.
"""

from __future__ import annotations

import numpy as np
from scipy import special

__all__ = ["CLIP_ALPHA", "CLIP_BIAS_FRACTION", "clip_excess_bound"]

CLIP_ALPHA = 1e-3
CLIP_BIAS_FRACTION = 0.1


def clip_excess_bound(frame, alpha: float = CLIP_ALPHA) -> tuple[np.ndarray, list[str]]:
    """Per channel, a bound (volts at the front-end input) on ``Σ e_n`` over the clipped samples.

    Parameters
    ----------
    frame : lps.acquisition.frame.RawFrameData
    alpha : float
        Level of the count check and of the union bound (module docstring).

    Returns
    -------
    bound_v : (3,) float
        0 for an unclipped channel, ``inf`` when the clipping is not a noise tail.
    why : list of str
        Per channel, why the bound is infinite ('' otherwise).

    Examples
    --------
    >>> import numpy as np
    >>> from lps.acquisition.frame import RawFrameData
    >>> rng = np.random.default_rng(0)
    >>> x = np.clip(np.rint(2000 + 480 * rng.standard_normal((3, 11560))), 0, 4000).astype(np.int16)
    >>> x[0, :3] = 4000                           # three clipped samples on v_sum
    >>> x[1, :400] = 4000                         # 400 on v_LR: not a noise tail
    >>> b, why = clip_excess_bound(RawFrameData("rx0", 0, 0, x, np.ones(3)))
    >>> round(float(b[0]), 2), bool(np.isinf(b[1])), float(b[2])   # v_sum: 3 x 1.56 sigma of 480 codes
    (2.25, True, 0.0)
    """
    bound = np.zeros(3)
    why = ["", "", ""]
    x = np.asarray(frame.samples)
    if x.dtype.kind == "f":
        return bound, why
    fs = float(frame.adc_full_scale)
    reported = frame.clipped_counts()
    gains = np.asarray(frame.gains, dtype=float)
    for c in range(3):
        hi_mask, lo_mask = x[c] >= fs, x[c] <= 0
        k_hi, k_lo = int(hi_mask.sum()), int(lo_mask.sum())
        k = k_hi + k_lo
        if int(reported[c]) > k:
            bound[c] = np.inf
            why[c] = f"{int(reported[c])} samples reported clipped, {k} at the rails"
            continue
        if k == 0:
            continue
        u = x[c][~(hi_mask | lo_mask)].astype(np.float64)
        n = x.shape[1]
        sigma = float(u.std()) if u.size > 1 else 0.0
        if sigma <= 0.0:
            bound[c] = np.inf
            why[c] = f"{k} clipped samples and no spread in the others"
            continue
        mu = float(u.mean())
        d_hi, d_lo = (fs - mu) / sigma, mu / sigma
        # scipy.stats' norm.sf, poisson.sf and norm.isf are these special functions (the same numbers) behind
        # ~0.1 ms of argument handling each: 2 ms per clipped frame, against a few µs here
        lam = n * (special.ndtr(-d_hi) + special.ndtr(-d_lo))          # Q(d) = norm.sf(d)
        if special.pdtrc(k - 1, lam) < alpha:                           # poisson.sf(k - 1, lam)
            bound[c] = np.inf
            why[c] = f"{k} clipped samples, more than the noise tail explains ({lam:.2g} expected)"
            continue
        total = 0.0
        for kk, d in ((k_hi, d_hi), (k_lo, d_lo)):
            if kk:
                total += kk * sigma * (float(-special.ndtri(alpha / k * special.ndtr(-d))) - d)   # norm.isf
        bound[c] = total / (float(frame.codes_per_volt) * gains[c])
    return bound, why
