"""Correlation bank and peak detection of the receiver (thesis §4.1, Eqs. 4.3–4.4).

``CorrelationBank(waveforms, n_samples, expected_lags, search_halfwidth).correlate(volts)`` matched-
filters ``[v_sum, v_LR, v_BT]`` against every beacon's waveform; ``detect(result, beacon_ids, ...)``
finds each beacon's ``s`` peak, reads ``r`` and ``t`` at the same lag and returns the ratios
``p_x = r/s``, ``p_y = t/s`` with a quality record (``BeaconPeakData``). ``lps bench`` times it.
"""

from lps.correlation.bank import CHANNELS, CorrelationBank, CorrelationResult, factor_waveforms
from lps.correlation.peaks import BeaconPeakData, detect, noise_covariance

__all__ = ["CHANNELS", "BeaconPeakData", "CorrelationBank", "CorrelationResult", "detect", "factor_waveforms",
           "noise_covariance"]
