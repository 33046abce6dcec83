"""Centralized LPS (thesis ch. 5): LSE / NLSE / EKF / rigid pose, the simulation with moving LEDs, the scenarios."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lps.centralized import FixedReceiver, solve_target
from lps.centralized.ekf import ekf_snapshot, ratio_model
from lps.centralized.evaluate import load_scenario, run_scenario, run_tracking
from lps.centralized.lse import lse_led, observations_from_image_points, triangulate_rays
from lps.centralized.nlse import layout_distances, nlse
from lps.centralized.rigid import align
from lps.centralized.world import Target, ideal_observations, ideal_ratios, targets_from_config
from lps.conventions import project, rotation_from_euler
from lps.qada.geometry import Intrinsics
from lps.world.trajectory import drone_path

ROOT = Path(__file__).resolve().parents[1]
DOWN = rotation_from_euler(np.pi, 0.0, 0.0)
INTR = Intrinsics(h_ap_mm=2.0)
LAYOUT = np.array([[0.05, 0.05, 0.0], [-0.05, 0.05, 0.0], [-0.05, -0.05, 0.0], [0.05, -0.05, 0.0]])


def ceiling(points, intr=INTR):
    return [FixedReceiver(f"q{k + 1}", (x, y, 3.4), DOWN, intr) for k, (x, y) in enumerate(points)]


NONALIGNED = ceiling([(2 + 0.1414 * np.cos(a), 2 + 0.1414 * np.sin(a)) for a in np.radians([30, 120, 210, 300])])
TWO = ceiling([(1.9, 2.0), (2.1, 2.0)])


def p90_mm(errs):
    return np.percentile(np.abs(np.asarray(errs)), 90, axis=0) * 1e3


# --- LSE (Eqs. 5.3-5.8) ------------------------------------------------------------------------------------------

def test_lse_ceiling_rows_are_eq_5_6():
    """For a level ceiling receiver the generalised row is the thesis' Eq. 5.6 row [-y_r, x_r] (up to sign)."""
    rx = ceiling([(1.0, 2.0)])[0]
    led = np.array([2.3, 0.7, 0.0])
    u = project(led[None], rx.position_m, rx.R, rx.intrinsics.h_ap_mm)[0]
    # thesis image axes are the world's: (x_r, y_r) is along (x_j - x_t, y_j - y_t); Eq. 5.6 holds for the LED
    x_r, y_r = rx.position_m[0] - led[0], rx.position_m[1] - led[1]
    assert np.isclose(-led[0] * y_r + rx.position_m[0] * y_r, -led[1] * x_r + rx.position_m[1] * x_r)
    # our downward receiver has Y_r = -Y: the image point is (x_r, -y_r) scaled
    s = u / np.array([x_r, -y_r])
    assert np.isclose(s[0], s[1]) and s[0] > 0


@pytest.mark.parametrize("rxs", [NONALIGNED, TWO], ids=["four", "two"])
def test_lse_exact_without_noise(rxs):
    rng = np.random.default_rng(0)
    for _ in range(20):
        led = np.array([rng.uniform(0.2, 3.8), rng.uniform(0.2, 3.8), rng.uniform(0.0, 1.0)])
        if abs(led[1] - 2.0) < 0.05 and len(rxs) == 2:
            continue
        obs = ideal_observations(led[None], rxs)
        if not obs.valid.all():          # out of a receiver's field of view
            continue
        est = lse_led(obs.u_mm[:, 0], obs.valid[:, 0], rxs, obs.cov_mm2[:, 0])
        assert est.status == "ok", est.reason
        np.testing.assert_allclose(est.position_m, led, atol=1e-9)


def test_lse_wall_receivers():
    """Receivers on a wall (boresight +X, rotated about it): the same equations with n = the wall's normal."""
    R1 = rotation_from_euler(0.3, np.pi / 2, 0.0)
    R2 = rotation_from_euler(-0.2, np.pi / 2 + 0.1, 0.05)
    rxs = [FixedReceiver("w1", (0.0, 1.8, 1.5), R1, INTR), FixedReceiver("w2", (0.0, 2.3, 1.6), R2, INTR)]
    led = np.array([2.5, 2.1, 1.2])
    obs = ideal_observations(led[None], rxs)
    assert obs.valid.all()
    est = lse_led(obs.u_mm[:, 0], obs.valid[:, 0], rxs)
    assert est.status == "ok"
    np.testing.assert_allclose(est.position_m, led, atol=1e-9)
    np.testing.assert_allclose(triangulate_rays(obs.u_mm[:, 0], obs.valid[:, 0], rxs), led, atol=1e-9)
    f = solve_target("nlse", ideal_observations(LAYOUT + led, rxs), rxs, LAYOUT)
    np.testing.assert_allclose(f.led_positions_m, LAYOUT + led, atol=1e-7)


def test_lse_singularity_is_reported():
    """Eq. 5.7: a LED in line with two aligned receivers (the same image-point direction on both) is a no_fix
    with the reason, not a wild fix; the NLSE with Eq. 5.9 still places it."""
    led = np.array([[0.8, 2.0, 0.0]])
    obs = ideal_observations(led, TWO)
    est = lse_led(obs.u_mm[:, 0], obs.valid[:, 0], TWO, obs.cov_mm2[:, 0])
    assert est.status == "no_fix" and "Eq. 5.7" in est.reason and est.position_m is None
    # noisy and 1 cm off the line: near-singular, still refused (predicted sigma too large)
    obs = ideal_observations(led + [0, 0.01, 0], TWO, sigma_mm=1e-4, rng=np.random.default_rng(1))
    est = lse_led(obs.u_mm[:, 0], obs.valid[:, 0], TWO, obs.cov_mm2[:, 0])
    assert est.status == "no_fix" and "near-singular" in est.reason
    # the target fix says which LED failed and why
    leds = LAYOUT + [0.8, 1.95, 0.0]           # LEDs 3 and 4 on y = 1.9 / LEDs 1-2 on y = 2.0
    obs = ideal_observations(leds, TWO)
    f = solve_target("lse", obs, TWO, LAYOUT)
    assert not f.led_ok[0] and "Eq. 5.7" in f.led_reasons[0]
    g = solve_target("nlse", obs, TWO, LAYOUT)
    assert g.status == "ok" and g.led_ok.all()
    np.testing.assert_allclose(g.led_positions_m, leds, atol=1e-6)


def test_lse_needs_two_receivers():
    obs = ideal_observations(np.array([[2.0, 2.0, 0.0]]), TWO[:1])
    est = lse_led(obs.u_mm[:, 0], obs.valid[:, 0], TWO[:1])
    assert est.status == "no_fix" and "two" in est.reason


# --- NLSE, EKF, rigid ----------------------------------------------------------------------------------------------

def test_ratio_model_matches_geometry_and_jacobian():
    rx = FixedReceiver("q", (1.0, 1.0, 3.4), DOWN @ rotation_from_euler(0.05, -0.03, 0.4),
                       Intrinsics(h_ap_mm=2.1, x_c_mm=0.03, lam=1.1, delta_rad=0.05))
    b = np.array([[1.5, 0.6, 0.3]])
    p, J = ratio_model(b, rx)
    u = project(b, rx.position_m, rx.R, rx.intrinsics.h_ap_mm)
    np.testing.assert_allclose(p, ideal_ratios(u[None], [rx])[0], atol=1e-9)   # exact areas, linear region
    eps = 1e-6
    num = np.stack([(ratio_model(b + eps * e, rx)[0] - ratio_model(b - eps * e, rx)[0])[0] / (2 * eps)
                    for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(J[0], num, rtol=1e-5, atol=1e-8)


def test_nlse_and_ekf_beat_lse_with_two_receivers():
    """Fig. 5.9's point: with 2 aligned QADAs the geometry (Eq. 5.9) makes NLSE/EKF much better than the LSE."""
    rng = np.random.default_rng(2)
    err = {m: [] for m in ("lse", "nlse", "ekf")}
    for _ in range(25):
        c = np.array([rng.uniform(0.3, 3.7), rng.uniform(0.3, 3.7), 0.0])
        obs = ideal_observations(LAYOUT + c, TWO, sigma_mm=1e-4, rng=rng)
        for m in err:
            f = solve_target(m, obs, TWO, LAYOUT)
            err[m].append(f.led_positions_m[0] - (LAYOUT[0] + c) if f.led_ok[0] else np.full(3, np.nan))
    lse_e = np.array(err["lse"])
    lse_p90 = np.nanpercentile(np.abs(lse_e), 90, axis=0)
    for m in ("nlse", "ekf"):
        e = np.array(err[m])
        assert np.all(np.isfinite(e))
        p90 = np.percentile(np.abs(e), 90, axis=0)
        assert np.linalg.norm(p90) < 0.5 * np.linalg.norm(lse_p90), (m, p90, lse_p90)


def test_ekf_snapshot_from_a_random_start():
    """The thesis starts the EKF at a random point of the area; it converges to the LEDs within 20 iterations."""
    rng = np.random.default_rng(3)
    leds = LAYOUT + [2.6, 1.3, 0.0]
    obs = ideal_observations(leds, NONALIGNED)
    x0 = leds + rng.uniform(-0.3, 0.3, size=3)
    res = ekf_snapshot(obs, NONALIGNED, layout_distances(LAYOUT), x0=x0)
    assert res.status == "ok" and res.iterations <= 20
    np.testing.assert_allclose(res.positions_m, leds, atol=1e-4)
    res = nlse(obs, NONALIGNED, layout_distances(LAYOUT), x0=np.tile(x0.mean(0), (4, 1)) + rng.normal(0, .05, (4, 3)))
    np.testing.assert_allclose(res.positions_m, leds, atol=1e-6)


def test_rigid_alignment_full_pose():
    rng = np.random.default_rng(4)
    R = rotation_from_euler(0.15, -0.1, 2.2)
    t = np.array([1.2, 2.5, 0.8])
    world = LAYOUT @ R.T + t + rng.normal(0, 1e-4, LAYOUT.shape)
    pose = align(LAYOUT, world)
    assert pose.status == "ok" and pose.dof == 6
    np.testing.assert_allclose(pose.position_m, t, atol=5e-4)
    np.testing.assert_allclose(pose.rotation_rad, [0.15, -0.1, 2.2], atol=5e-3)
    two = align(LAYOUT[:2], LAYOUT[:2] @ rotation_from_euler(0, 0, 0.7).T + t)
    assert two.dof == 4 and np.isclose(two.rotation_rad[2], 0.7)


# --- simulation through the receiver chain ----------------------------------------------------------------------

def _cell(n_leds=4, family="ls", length=1151):
    from lps.beacons.cell import CellConfig

    return CellConfig._from_dict({"id": "t", "family": family, "code_length": length, "beacons": [
        {"id": f"L{i + 1}", "position_m": list(p), "boresight": [0, 0, 1]} for i, p in enumerate(LAYOUT[:n_leds])]})


def test_moving_leds_through_the_chain_track_a_drone():
    """A drone-like target with rotations, 4 fixed receivers (one on a wall), the full chain: full pose tracked."""
    cell = _cell()
    tgt = Target("T1", cell.beacon_ids(), LAYOUT * 2, np.tile([0, 0, 1.0], (4, 1)),
                 drone_path(centre_m=(2.0, 2.0, 1.0), extent_m=(0.4, 0.25), period_s=20.0, max_tilt_deg=10.0))
    rxs = ceiling([(1.4, 1.6), (2.6, 1.7), (2.0, 2.7)], Intrinsics()) + [
        FixedReceiver("w", (0.05, 2.0, 1.3), rotation_from_euler(0.0, np.radians(105), 0.0), Intrinsics())]
    out = run_tracking(cell, tgt, rxs, 6, world={"snr_db": 30.0, "multipath": False}, seed=1,
                       frontend={"fixed_gains": [10.0, 25.0, 25.0]})
    for m in ("nlse", "ekf"):
        o = out[m]
        assert o["fix_rate"] == 1.0
        assert np.max(np.linalg.norm(o["position_err_m"], axis=1)) < 0.05, (m, o["position_err_m"])
        assert np.median(o["rotation_err_deg"]) < 3.0, (m, o["rotation_err_deg"])


def test_sim_source_targets_key(tmp_path):
    """``targets = [...]`` in a receiver table moves the cell beacons with the target (backward compatible)."""
    from lps.acquisition.sim_source import SimulatedReceiver
    from lps.config import load_deployment

    dep = load_deployment(ROOT / "deploy" / "centralized.toml")
    from lps.beacons.cell import CellConfig

    cell = CellConfig.from_dict(dep.table("cell"))
    tg = targets_from_config(dep.table("targets"), cell)
    table = dep.table("receivers")["rxA"]
    sim = SimulatedReceiver.from_config(table, cell, "rxA", targets=dep.table("targets"))
    for k in (0, 3):
        _, truth = sim.frame(k)
        t = sim.frame_time_s(k)
        leds = np.concatenate([tg["T1"].led_positions_m(t), tg["T2"].led_positions_m(t)])
        rx = FixedReceiver.from_dict("rxA", table)
        np.testing.assert_allclose(truth.image_points_mm, project(leds, rx.position_m, rx.R, 2.6), atol=1e-12)
    with pytest.raises(Exception, match="targets"):
        SimulatedReceiver.from_config(table, cell, "rxA")          # the [targets] table is needed


def test_observations_from_image_points_messages():
    from lps.msg import pb

    msg = pb.ImagePoints()
    msg.frame.receiver_id = "q1"
    msg.points.add(beacon_id="L2", x_mm=0.1, y_mm=-0.2, valid=True, p_x=0.3, p_y=0.1, cov_xx_mm2=1e-6,
                   cov_yy_mm2=1e-6)
    msg.points.add(beacon_id="L1", valid=False, reason="not detected")
    obs = observations_from_image_points({"q1": msg}, ["q1", "q2"], ["L1", "L2"])
    assert obs.valid.tolist() == [[False, True], [False, False]]
    np.testing.assert_allclose(obs.u_mm[0, 1], [0.1, -0.2])


# --- scenarios ---------------------------------------------------------------------------------------------------

def test_scenarios_load():
    for f in ("5.6", "5.8", "5.9"):
        scn = load_scenario(ROOT / "deploy" / "scenarios" / f"thesis-fig-{f}.toml")
        assert scn.points().shape == (1681, 3)
    assert len(load_scenario(ROOT / "deploy" / "scenarios" / "thesis-fig-5.6.toml").deployments) == 12


def test_fig_5_8_signal_chain_small(tmp_path):
    """Fig. 5.8 through the receiver chain on a coarse grid: every method below 4 mm at p90 on x, y, z."""
    m = run_scenario(ROOT / "deploy" / "scenarios" / "thesis-fig-5.8.toml", tmp_path, trials=1, seed=1, step_m=2.0)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["scenario"] == "thesis-fig-5.8" and set(saved["results"]) == {"lse", "nlse", "ekf"}
    for meth, res in m["results"].items():
        t = res["total"]
        assert t["fix_rate"] == 1.0
        for c in ("x", "y", "z"):
            assert t[c]["p90_abs_cm"] < 0.4, (meth, c, t[c])
        assert set(t["x"]) >= {"abs_mean_error_cm", "abs_median_error_cm", "std_cm", "mean_abs_cm", "p90_abs_cm"}


def test_fig_5_6_ordering_geometry(tmp_path):
    """Fig. 5.6's ordering (geometry fidelity, ideal image points + the noise the chain has at the scenario's
    SNR): more receivers and wider spacing are better."""
    scn = load_scenario(ROOT / "deploy" / "scenarios" / "thesis-fig-5.6.toml")
    scn.fidelity, scn.sigma_mm = "geometry", 1e-4
    keep = ["a-2-aligned-5cm", "a-2-aligned-20cm", "b-3-triangle-20cm", "c-4-square-20cm", "d-4-nonaligned-20cm"]
    scn.deployments = {k: scn.deployments[k] for k in keep}
    m = run_scenario(scn, tmp_path, trials=2, seed=2, step_m=0.5)

    def score(k):
        t = m["results"][f"{k}/lse"]["total"]
        return t["e3d"]["p90_abs_cm"] / max(t["fix_rate"], 1e-3)

    s = {k: score(k) for k in keep}
    assert s["a-2-aligned-20cm"] < s["a-2-aligned-5cm"]
    assert s["b-3-triangle-20cm"] < s["a-2-aligned-20cm"]
    assert s["d-4-nonaligned-20cm"] < s["b-3-triangle-20cm"]
    # against the axis-aligned square the advantage is a grid effect (its receiver rows coincide with grid rows
    # on the thesis' 10 cm grid, not on this coarse one): here the two are comparable
    assert s["d-4-nonaligned-20cm"] < 1.25 * s["c-4-square-20cm"]


def test_scenario_noise_model_is_checked_and_used(tmp_path):
    """[receiver] noise_model of a centralized scenario (lps.world.simulator): a bad one names the key."""
    from lps.errors import ConfigError

    src = (ROOT / "deploy" / "scenarios" / "thesis-fig-5.8.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace("[receiver]\n", "[receiver]\nnoise_model = \"loud\"\n", 1))
    with pytest.raises(ConfigError) as exc:
        load_scenario(bad)
    assert exc.value.key == "receiver.noise_model"
    good = tmp_path / "good.toml"
    good.write_text(src.replace("[receiver]\n", "[receiver]\nnoise_model = \"thesis\"\n", 1))
    assert load_scenario(good).receiver["noise_model"] == "thesis"
