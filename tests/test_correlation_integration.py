"""Correlation + peaks on simulated frames: world → front end → bank → ratios → image points.

* noise-free frames (no noise, no multipath, l = 2.75 mm): image points within 1 µm of the truth over
  the coverage area;
* SNR 10 dB: the spread of p_x, p_y matches the predicted sigma_p_x, sigma_p_y within 20 %, and the
  image-point spread matches the covariance propagated from it;
* MAI (thesis Figs. 3.15–3.16): Kasami-1023 shifted by 5 samples biases the image points; LS-1151 shifted
  by 10 samples (inside the IFW) removes that bias — at least 5× smaller, on noise-free frames (MAI is
  deterministic).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("lps.acquisition.sim_source")
pytest.importorskip("lps.image_points")

from lps import constants as C
from lps.acquisition.frontend import FrontEnd
from lps.acquisition.sim_source import SimulatedReceiver
from lps.beacons.cell import Beacon, CellConfig, default_cell
from lps.conventions import rotation_from_euler
from lps.correlation import CorrelationBank, detect
from lps.image_points import estimate_image_points
from lps.qada.geometry import Intrinsics
from lps.world.simulator import OpticalWorld
from lps.world.trajectory import StaticPose

INTR = Intrinsics(side_mm=C.LINEAR_APERTURE_SIDE_MM)
PREROLL = 500
# receiver poses on the floor (z = 0) under the 3.4 m beacons of Table 3.1
GRID = [(x, y, g) for x in (0.2, 0.6, 1.0, 1.4, 1.8) for y in (0.2, 1.0, 1.8) for g in (np.deg2rad(5.0),)] + \
       [(0.7, 1.3, np.deg2rad(45.0)), (1.2, 0.5, np.deg2rad(45.0))]


def _cell(family: str, length: int, shift: int) -> CellConfig:
    beacons = [Beacon(id=f"B{i + 1}", position_m=p, code_index=i, shift_samples=i * shift)
               for i, p in enumerate(C.TABLE_3_1_BEACONS_M)]
    return CellConfig(cell_id="test", family=family, code_length=length, beacons=beacons).validate()


def _noise_free_errors(cell: CellConfig):
    """Per pose: (image point errors (4, 2) mm, ratio errors (4, 2)) on noise-free frames."""
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=None)
    n = cell.frame_samples
    bank = CorrelationBank(cell.waveforms(), n, expected_lags=cell.expected_lags())
    ids = cell.beacon_ids()
    out_u, out_p = [], []
    for x, y, g in GRID:
        pos, R = np.array([x, y, 0.0]), rotation_from_euler(0.0, 0.0, g)
        q = world.render(pos, R, n, n_preroll=PREROLL, noise=False).quadrant_volts
        gain = 0.5 / np.max(np.abs(q.sum(axis=0)))           # v_sum at ~500 ADC codes: no clipping
        acq = FrontEnd(fixed_gains=(gain, gain, gain)).acquire(q, n_preroll=PREROLL)
        raw = acq.to_raw_frame("rx", 0, 0)
        assert not raw.saturated.any()
        # the thesis' single-code reading (Figs. 3.15-3.16); the joint reading is tests/test_mai.py's
        peaks = detect(bank.correlate(raw.volts()), ids, saturated=raw.saturated, mai="none")
        assert all(p.detected for p in peaks), [p.reason for p in peaks]
        # the causal band-pass delays every channel alike by ~1 sample: same lag, same ratios
        assert np.all(np.abs(np.array([p.lag_samples for p in peaks]) - cell.expected_lags()) <= 2)
        p = np.array([[pk.p_x, pk.p_y] for pk in peaks])
        u_true, visible = world.truth(pos, R)
        assert visible.all()
        est = estimate_image_points(p, INTR, model="linear")
        assert est.valid.all()
        # the ideal ratios of the true spot (linear region, Eq. 4.23): p = -(2 / l) s
        p_true = -2.0 / INTR.side_mm * u_true
        out_u.append(est.u_mm - u_true)
        out_p.append(p - p_true)
    return np.array(out_u), np.array(out_p)


@pytest.fixture(scope="module")
def ls_errors():
    return _noise_free_errors(default_cell())


def test_noise_free_image_points_within_1um(ls_errors):
    du, dp = ls_errors
    assert np.max(np.abs(du)) < 1e-3          # mm
    assert np.max(np.abs(dp)) < 1e-3


def test_kasami_mai_bias_removed_by_ls(ls_errors):
    du_ls, _ = ls_errors
    du_ka, _ = _noise_free_errors(_cell("kasami", 1023, C.KASAMI_SHIFT_SAMPLES))
    bias_ls = np.mean(np.linalg.norm(du_ls, axis=-1))
    bias_ka = np.mean(np.linalg.norm(du_ka, axis=-1))
    assert bias_ka > 2e-3                     # a visible systematic error: micrometres
    assert bias_ls * 5 < bias_ka, (bias_ls, bias_ka)


def test_snr10_spread_matches_predicted_sigma():
    cell = default_cell()
    pos, rot = [0.9, 1.2, 0.0], [0.0, 0.0, 0.3]
    # fixed gains from a noise-free look so that 10 dB of noise never clips
    world = OpticalWorld(cell, INTR, reflections=False, snr_db=None)
    q = world.render(np.array(pos), rotation_from_euler(*rot), cell.frame_samples, n_preroll=PREROLL,
                     noise=False).quadrant_volts
    gain = 0.3 / np.max(np.abs(q.sum(axis=0)))
    rx = SimulatedReceiver(cell, "rx0", StaticPose(pos, rot), intrinsics_true=INTR,
                           world={"multipath": False, "snr_db": 10.0},
                           frontend={"fixed_gains": (gain, gain, gain)}, seed=7)
    bank = CorrelationBank(cell.waveforms(), cell.frame_samples, expected_lags=cell.expected_lags())
    ids = cell.beacon_ids()
    P, S, U, CU = [], [], [], []
    for k in range(120):
        raw, truth = rx.frame(k)
        peaks = detect(bank.correlate(raw.volts()), ids, saturated=raw.saturated)
        assert all(pk.detected for pk in peaks), [pk.reason for pk in peaks]
        p = np.array([[pk.p_x, pk.p_y] for pk in peaks])
        cov = np.array([pk.cov_p for pk in peaks])
        est = estimate_image_points(p, INTR, model="linear", cov_p=cov)
        P.append(p)
        S.append(cov)
        U.append(est.u_mm)
        CU.append(est.cov_mm2)
    P, S, U, CU = map(np.array, (P, S, U, CU))
    emp = P.std(axis=0, ddof=1)                                         # (4 beacons, 2)
    pred = np.sqrt(np.mean(np.diagonal(S, axis1=2, axis2=3), axis=0))
    assert np.all(np.abs(pred / emp - 1) < 0.2), (pred, emp)
    emp_u = U.std(axis=0, ddof=1)
    pred_u = np.sqrt(np.mean(np.diagonal(CU, axis1=2, axis2=3), axis=0))
    assert np.all(np.abs(pred_u / emp_u - 1) < 0.2), (pred_u, emp_u)
    # REFERENCES §4 with iid quadrant noise: var(p_x) = 4σ_A²(1 + p_x²)/S² — sigma_p_x / sigma_p_y
    # then depends on the ratios only
    pm = P.mean(axis=0)
    ratio_pred = np.sqrt((1 + pm[:, 0] ** 2) / (1 + pm[:, 1] ** 2))
    assert np.allclose(pred[:, 0] / pred[:, 1], ratio_pred, rtol=0.1)
    # and no bias beyond the noise: the mean image point is the truth
    assert np.all(np.abs(U.mean(axis=0) - truth.image_points_mm) < 4 * emp_u / np.sqrt(len(U)) + 2e-4)
