"""Offline re-enactment of the IR/US fusion experiment of thesis §6.3.3 (Figs. 6.22-6.27).

A line-following robot (15 cm/s) runs the outer (3 m square) or inner (2 x 2 m) trajectory of
scenario no. 2 (a 4 x 4 m room, IR cell of 1.25 m at the centre of the 3.4 m ceiling, US beacons at
the corners). At every sync epoch (0.5 s, ``lps.constants.SYNC_PERIOD_S``) the IR system and the
simulated ULPS (:mod:`lps.fusion.ultrasonic` + :mod:`lps.fusion.trilateration`) each give a fix or
none, the :class:`~lps.fusion.kalman.FusionFilter` fuses them, and every fix is scored by the thesis'
metric: the horizontal distance to the nearest point of the ground-truth path. A KF fix is an
epoch in which the filter answered to at least one input (``FIX_STATUSES``); IR and US fixes are
the epochs in which that system gave a position (outliers included, as in the thesis' CDFs).

The IR input is any callable ``ir_fix(t_s, position_m, rng) -> position (3,) | None``, so the full
optical chain can replace :class:`IrErrorModel`, the statistical stand-in used here.

Examples
--------
>>> r = run_robot_experiment("inner", n_laps=1, seed=1, duration_s=10.0)
>>> sorted(r.errors_m), r.n_epochs
(['ir', 'kf', 'us'], 20)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from lps import constants as K
from lps.errors import ConfigError
from lps.fusion.kalman import FIX_STATUSES, FusionConfig, FusionFilter
from lps.fusion.trilateration import range_residuals_m, trilaterate
from lps.fusion.ultrasonic import UltrasonicSystem, corner_beacons
from lps.world.robot import thesis_robot

__all__ = ["IrErrorModel", "ExperimentResult", "run_robot_experiment", "default_us_system"]


@dataclass
class IrErrorModel:
    """Statistical model of the IR LPS' horizontal fixes in scenario no. 2 (a stand-in).

    ``fix = truth + a(r) * bias_field(x, y) + s(r) * noise``, with r the horizontal distance to the
    IR cell's centre, ``a(r) = bias0_m + bias_growth_m * r^2`` and ``s(r) = noise0_m + noise_growth_m
    * r^2``. ``bias_field`` is a smooth random field of unit RMS per axis (``n_modes`` plane waves of
    wavelength about ``bias_wavelength_m``): the thesis' fixed-point errors are mostly systematic
    (Table 6.5: mean errors well above the standard deviations). Defaults: about 2 cm at the centre
    (Table 6.5, P1), 6 cm RMS per axis below a beacon (r = 0.88 m; Table 6.5 has 10 cm at P5 with the
    receiver rotated), 12 cm at the inner path's corners (Fig. 4.20: 12 cm in 90 % over a 2 x 2 m
    grid) and 25 cm at the outer path's corners, where the thesis sees the IR errors grow. A fix is missing with probability
    ``dropout0 + (1 - dropout0) / (1 + exp(-(r - coverage_radius_m) / coverage_width_m))`` (the
    IR cell's limited coverage, worse toward the room's corners), and an outlier (an error of
    ``outlier_min_m`` .. ``outlier_max_m`` in a random direction) with probability
    ``outlier_probability``. The z of a fix is the truth plus ``z_sigma_m`` noise (not scored).
    """

    centre_xy: tuple = (2.0, 2.0)
    bias0_m: float = 0.02
    bias_growth_m: float = 0.05
    noise0_m: float = 0.01
    noise_growth_m: float = 0.02
    bias_wavelength_m: float = 1.5
    n_modes: int = 8
    dropout0: float = 0.03
    coverage_radius_m: float = 2.0
    coverage_width_m: float = 0.15
    outlier_probability: float = 0.03
    outlier_min_m: float = 0.4
    outlier_max_m: float = 1.5
    z_sigma_m: float = 0.3
    seed: int = 0
    _k: np.ndarray = field(init=False, repr=False)
    _phase: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        g = np.random.default_rng([int(self.seed), 0x1F])
        ang = g.uniform(0, 2 * np.pi, self.n_modes)
        kmag = 2 * np.pi / self.bias_wavelength_m * g.uniform(0.7, 1.3, self.n_modes)
        self._k = kmag[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self._phase = g.uniform(0, 2 * np.pi, (2, self.n_modes))

    def radius_m(self, xy) -> float:
        return float(np.linalg.norm(np.asarray(xy, dtype=float)[:2] - np.asarray(self.centre_xy)))

    def bias_m(self, xy) -> np.ndarray:
        """Systematic horizontal error (2,) at a point."""
        xy = np.asarray(xy, dtype=float)[:2]
        r = self.radius_m(xy)
        arg = self._k @ xy
        field_ = np.sqrt(2.0 / self.n_modes) * np.cos(arg[None, :] + self._phase).sum(axis=1)
        return (self.bias0_m + self.bias_growth_m * r**2) * field_

    def __call__(self, t_s: float, position_m, rng: np.random.Generator):
        p = np.asarray(position_m, dtype=float)
        r = self.radius_m(p)
        p_drop = self.dropout0 + (1 - self.dropout0) / (1 + np.exp(-(r - self.coverage_radius_m) / self.coverage_width_m))
        if rng.random() < p_drop:
            return None
        xy = p[:2] + self.bias_m(p) + (self.noise0_m + self.noise_growth_m * r**2) * rng.standard_normal(2)
        if rng.random() < self.outlier_probability:
            a = rng.uniform(0, 2 * np.pi)
            xy = p[:2] + rng.uniform(self.outlier_min_m, self.outlier_max_m) * np.array([np.cos(a), np.sin(a)])
        return np.array([xy[0], xy[1], p[2] + self.z_sigma_m * rng.standard_normal()])


def default_us_system(seed: int = 0, room_size_m=K.SCENARIO2_ROOM_SIZE_M, **overrides) -> UltrasonicSystem:
    """The ULPS of the experiment: 4 corner beacons and the non-idealities we chose (documented).

    SNR 20 dB at 1 m; walls and floor reflect (pressure coefficient 0.5); the air is at 22 degC
    while the receiver assumes 20 degC (0.35 % range scale error); the beacon survey has 3 cm
    errors; the sync jitters by 10 us; each line of sight is blocked (40 dB) with probability 3 %.
    """
    kw = dict(temperature_c=22.0, assumed_temperature_c=20.0, snr_db=20.0, reflection_coefficient=0.5,
              beacon_position_sigma_m=0.03, sync_jitter_s=10e-6, blockage_probability=0.03)
    kw.update(overrides)
    return UltrasonicSystem(corner_beacons(room_size_m), room_size_m, seed=seed, **kw)


@dataclass
class ExperimentResult:
    """Per-fix horizontal errors (m) to the nearest path point, fix rates and the traces."""

    path: str
    n_epochs: int
    t_s: np.ndarray
    truth_m: np.ndarray
    estimates_m: dict          # name -> (n_epochs, 2) with NaN where that system gave no fix
    errors_m: dict             # name -> (n_fixes,) errors of the fixes it gave
    fix_rate: dict             # name -> fraction of epochs with a fix
    kf_status: list
    counters: dict
    resets: int
    reinits: int

    def p90_m(self) -> dict:
        return {k: float(np.percentile(v, 90)) if v.size else float("inf") for k, v in self.errors_m.items()}

    def summary(self) -> str:
        p90 = self.p90_m()
        lines = [f"{self.path}: {self.n_epochs} epochs"]
        for k in ("ir", "us", "kf"):
            e = self.errors_m[k]
            med = float(np.median(e)) if e.size else float("nan")
            lines.append(f"  {k}: fix rate {self.fix_rate[k]:.3f}, median {med * 100:.1f} cm, p90 {p90[k] * 100:.1f} cm")
        lines.append(f"  kf resets {self.resets}, reinits {self.reinits}, counters {self.counters}")
        return "\n".join(lines)


def run_robot_experiment(path: str = "outer", ir_error_model: Callable | None = None, n_laps: float = 1,
                         seed: int = 0, *, us_system: UltrasonicSystem | None = None,
                         fusion_config: FusionConfig | None = None, epoch_s: float = K.SYNC_PERIOD_S,
                         robot=None, us_known_z: bool = False, us_max_residual_m: float | None = 0.05,
                         duration_s: float | None = None) -> ExperimentResult:
    """Simulate the §6.3.3 experiment and score IR, US and the fused (KF) fixes.

    Parameters
    ----------
    path : "outer" or "inner"
    ir_error_model : callable ``(t_s, position_m, rng) -> (3,) | None``; default :class:`IrErrorModel`.
    n_laps : laps of the trajectory (``duration_s`` overrides).
    seed : seeds the IR model, the ULPS and the epochs.
    us_system : default :func:`default_us_system`.
    fusion_config : default ``FusionConfig.thesis()`` (Eqs. 6.3-6.5, 35 cm gate, four-solution reset).
    us_known_z : trilaterate in 2-D at the robot's known receiver height instead of 3-D.
    us_max_residual_m : the ULPS' integrity check: an over-determined fix whose range residual RMS
        exceeds this is dropped (a range locked onto a reflection); None disables it.
    """
    robot = thesis_robot(path) if robot is None else robot
    ir = IrErrorModel(seed=seed) if ir_error_model is None else ir_error_model
    us = default_us_system(seed) if us_system is None else us_system
    kf = FusionFilter(FusionConfig.thesis() if fusion_config is None else fusion_config)
    if not epoch_s > 0:
        raise ConfigError("epoch_s", f"must be positive, got {epoch_s!r}")
    total = robot.lap_time_s * float(n_laps) if duration_s is None else float(duration_s)
    t = np.arange(0.0, total - 1e-9, epoch_s)
    if t.size == 0:
        raise ConfigError("n_laps", "the run is shorter than one epoch")
    truth = robot.position_m(t)
    rng = np.random.default_rng([int(seed), 0x1E])
    est = {k: np.full((t.size, 2), np.nan) for k in ("ir", "us", "kf")}
    status = []
    for k, (tk, p) in enumerate(zip(t, truth)):
        ir_fix = ir(float(tk), p, rng)
        ranges, ok = us.ranges_m(us.acquire(p, k))
        fix = trilaterate(us.beacons_m, np.where(ok, ranges, np.nan),
                          known_z=float(p[2]) if us_known_z else None)
        us_fix = fix.position_m if fix.status == "ok" else None
        n_used = int(ok.sum())
        if us_fix is not None and us_max_residual_m is not None and n_used > (2 if us_known_z else 3):
            res = range_residuals_m(us.beacons_m[ok], ranges[ok], us_fix)
            if float(np.sqrt(np.mean(res**2))) > us_max_residual_m:
                us_fix = None
        out = kf.step(float(tk), ir_fix=ir_fix, us_fix=us_fix)
        status.append(out.status)
        if ir_fix is not None:
            est["ir"][k] = np.asarray(ir_fix, dtype=float)[:2]
        if us_fix is not None:
            est["us"][k] = us_fix[:2]
        if out.status in FIX_STATUSES:
            est["kf"][k] = out.position_m[:2]
    errors, rate = {}, {}
    for name, e in est.items():
        have = np.all(np.isfinite(e), axis=1)
        errors[name] = robot.nearest_point_distance(e[have]) if have.any() else np.zeros(0)
        rate[name] = float(have.mean())
    return ExperimentResult(path, int(t.size), t, truth, est, errors, rate, status,
                            {k: dict(v) for k, v in kf.counters.items()}, kf.resets, kf.reinits)
