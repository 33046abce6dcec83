"""The noise estimate's degrees of freedom (BeaconPeak.noise_dof) and the covariance correction it drives.

* the reported ``noise_dof`` is the effective number of degrees of freedom of the frame's noise estimate:
  it matches the Monte Carlo scatter of the reported ratio variances (a scaled chi-square with ν dof has
  ``var = 2 mean² / ν``), for the pooled joint reading and for the single-code reading's own lags;
* ``noise_estimate_factor`` is the Hotelling correction: NEES against a covariance scaled by ``χ²_ν/ν`` and
  inflated by it has its 95 % coverage back;
* ``ImagePointStage`` multiplies the ratio covariance by it, and the field survives the protobuf round trip.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lps.correlation import CorrelationBank, detect
from lps.correlation.peaks import BeaconPeakData
from lps.pose.uncertainty import noise_estimate_factor

from test_mai import SOS, _amplitudes, _kasami, _received

N_TRIALS = 300


# the single-code reading of several Kasami beacons counts their deterministic cross-correlation (MAI) as
# noise (lps.correlation.peaks): its variances then scatter far less than noise alone; one beacon has none
@pytest.mark.parametrize("mai,K", [("joint", 5), ("none", 1)])
def test_noise_dof_matches_the_scatter_of_the_reported_variances(mai, K):
    rng = np.random.default_rng(3)
    w = _kasami(K)
    lags = np.arange(K) * 7
    n = w.shape[1] + 40
    amp = _amplitudes(K, rng)
    bank = CorrelationBank(w, n, expected_lags=lags, template_sos=SOS)
    ids = [f"B{i}" for i in range(K)]
    var, dof = [], []
    for _ in range(N_TRIALS):
        peaks = detect(bank.correlate(_received(w, lags, amp, n, noise=0.05, rng=rng)), ids, mai=mai)
        assert all(p.detected for p in peaks)
        var.append([p.sigma_p_x ** 2 for p in peaks] + [p.sigma_p_y ** 2 for p in peaks])
        dof.append([p.noise_dof for p in peaks])
    var, dof = np.array(var), np.array(dof)
    nu_mc = 2.0 * var.mean(axis=0) ** 2 / var.var(axis=0)         # (2K,) one per beacon and axis
    nu = dof.mean()
    assert np.all(dof > 0) and dof.std() < 0.05 * nu               # fixed by the lag layout, not by the noise
    # relative standard error of a variance-of-variances estimate over N trials: ~sqrt(2 / N) (8 %)
    se = np.sqrt(2.0 / N_TRIALS)
    assert abs(np.mean(nu_mc) / nu - 1.0) < 3 * se, (nu, nu_mc)
    if mai == "joint":           # pooled over every row's noise lags: several times one row's
        assert nu > 40
    else:
        assert 3 < nu < 25          # one row's lags only


def test_the_factor_restores_the_coverage_of_an_estimated_covariance():
    rng = np.random.default_rng(8)
    for nu in (10.0, 30.0, 67.0):
        m = 200000
        e = rng.standard_normal((m, 3))
        s = rng.chisquare(nu, m) / nu                   # the estimate's common scale
        nees = np.sum(e * e, axis=1) / s
        lim = chi2.ppf(0.95, 3)
        assert np.mean(nees < lim) < 0.95 - 0.002 or nu > 60     # uncorrected: under-covers
        inside = np.mean(nees / noise_estimate_factor(nu) < lim)
        assert inside == pytest.approx(0.95, abs=3 * np.sqrt(0.05 * 0.95 / m))
    assert noise_estimate_factor(0.0) == 1.0 and noise_estimate_factor(np.inf) == 1.0


def test_image_point_stage_inflates_by_the_factor_and_proto_keeps_noise_dof():
    from lps.msg import pb
    from lps.pipeline import ImagePointStage
    from lps.qada.geometry import Intrinsics

    pk = BeaconPeakData("B1", 10, 1.0, 0.1, -0.2, 0.1, -0.2, 30.0, 40.0, False, True, "", 1e-3, 2e-3, 1e-7, 20.0)
    msg = pb.CorrelationPeaks()
    pk.to_proto(msg.peaks.add())
    assert BeaconPeakData.from_proto(msg.peaks[0]).noise_dof == 20.0
    stage = ImagePointStage(Intrinsics(side_mm=2.75))
    with_dof = stage.process(msg).points[0]
    msg.peaks[0].noise_dof = 0.0
    without = stage.process(msg).points[0]
    assert with_dof.valid and without.valid
    f = float(noise_estimate_factor(20.0))
    assert f > 1.1
    for name in ("cov_xx_mm2", "cov_xy_mm2", "cov_yy_mm2"):
        assert getattr(with_dof, name) == pytest.approx(f * getattr(without, name), rel=1e-9)
    assert (with_dof.x_mm, with_dof.y_mm) == (without.x_mm, without.y_mm)
