"""The 6-DoF goodness-of-fit test (lps.pose.ml.fit_test, issue 14): an image point off its model by many
sigma (a saturated ratio that passed the field-of-view gate: its spot placed at the edge of the linear
region while it lies beyond) is refused, not reported as a confident fix; right frames pass at the rate
1 - alpha."""

import numpy as np
import pytest

from lps.conventions import project, rotation_from_euler
from lps.pose import solve
from lps.pose.ml import FIT_TEST_ALPHA

B5 = np.array([[0.4, 0.3, 3.0], [1.9, 0.5, 3.0], [1.2, 1.6, 3.0], [0.3, 1.5, 3.0], [1.6, 1.4, 3.0]])
T = np.array([0.9, 0.8, 0.4])
R = rotation_from_euler(np.radians(4.0), np.radians(-3.0), 1.0)
SIGMA = 2e-4          # mm: ~50 dB


@pytest.mark.parametrize("method", ["ml", "ippe", "epnp", "sqpnp", "rpnp"])
def test_point_off_its_model_is_refused(method):
    rng = np.random.default_rng(7)
    p = project(B5, T, R, 2.6) + rng.normal(0, SIGMA, (5, 2))
    assert solve(B5, p, 2.6, method=method, sigma_mm=SIGMA).status == "ok"
    p[0, 0] += 20 * SIGMA          # the edge of the linear region instead of 4 um beyond it
    r = solve(B5, p, 2.6, method=method, sigma_mm=SIGMA)
    assert r.status == "no_fix" and r.position_m is None
    assert r.reason.startswith("inconsistent fit"), r.reason


def test_right_frames_pass_at_the_rate_one_minus_alpha():
    rng = np.random.default_rng(11)
    p0 = project(B5, T, R, 2.6)
    n = 400
    refused = sum(solve(B5, p0 + rng.normal(0, SIGMA, p0.shape), 2.6, method="ml", sigma_mm=SIGMA).reason
                  .startswith("inconsistent fit") for _ in range(n))
    assert refused <= 3            # Binomial(400, 1e-3): P(> 3) = 7e-4
    assert FIT_TEST_ALPHA == 1e-3


def test_no_redundancy_is_not_tested():
    p = project(B5[:3], T, R, 2.6)
    p[0, 0] += 0.05
    r = solve(B5[:3], p, 2.6, method="ml", sigma_mm=SIGMA)
    assert not r.reason.startswith("inconsistent fit")
