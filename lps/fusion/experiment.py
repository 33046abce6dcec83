"""Offline re-enactment of the IR/US fusion experiment of thesis §6.3.3 (Figs. 6.22-6.27).

A line-following robot (15 cm/s) runs the outer (3 m square) or inner (2 x 2 m) trajectory of
scenario no. 2 (a 4 x 4 m room, IR cell of 1.25 m at the centre of the 3.4 m ceiling, US beacons at
the corners). At every sync epoch (0.5 s, ``lps.constants.SYNC_PERIOD_S``) the IR system and the
simulated ULPS (:mod:`lps.fusion.ultrasonic` + :mod:`lps.fusion.trilateration`) each give a fix or
none, the :class:`~lps.fusion.kalman.FusionFilter` fuses them, and every fix is scored by the thesis'
metric: the horizontal distance to the nearest point of the ground-truth path. A KF fix is an
epoch in which the filter answered to at least one input (``FIX_STATUSES``); IR and US fixes are
the epochs in which that system gave a position (outliers included, as in the thesis' CDFs).

The IR input is any callable ``ir_fix(t_s, position_m, rng) -> position (3,) | None`` (a source with a
``position_fix`` method of the same signature gives a :class:`~lps.fusion.kalman.PositionFix` with its own
covariance instead; the US input is the trilateration with its residual-based covariance):
``ir_source="model"`` uses :class:`IrErrorModel`, a fast statistical stand-in, and
``ir_source="chain"`` the optical receiver chain itself (:class:`OpticalChainIr`): the simulated QADA
receiver riding the robot (:class:`lps.acquisition.sim_source.SimulatedReceiver`, frame k at
``k * 0.5 s`` -- the same epochs), then the stages the services run
(:class:`lps.pipeline.CorrelationStage` -> :class:`~lps.pipeline.ImagePointStage` ->
:class:`~lps.pipeline.PoseStage`, method ``"ml-level"``: the robot's receiver is level).

The scene of scenario no. 2 (§6.1, §6.3.1): a 4 x 4 m room with a 3.4 m ceiling, origin at a floor
corner; the four IR LEDs (LS-1151, shifts of 10 samples) on a 1.25 m square at the centre of the
ceiling (:func:`scenario2_cell`); the US beacons at the corners; the receivers on the robot on the
floor, z = 0 (§6.1: "the receiver is located on the floor of the room, the distance between the
transmitters and the receiver is longer than 3.4 m"; ``THESIS_RECEIVER_HEIGHT_M``). The QADA has the
l = 3.9 mm aperture of scenario no. 2 (§6.1; non-linear image points, §4.2.1): with the 2.75 mm
aperture (incidence below 28 deg per axis) no point of the outer path sees three beacons with all
quadrants lit, so the IR system would give no fix there at all.

Examples
--------
>>> r = run_robot_experiment("inner", n_laps=1, seed=1, duration_s=10.0)
>>> sorted(r.errors_m), r.n_epochs
(['ir', 'kf', 'us'], 20)
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lps import constants as K
from lps.errors import ConfigError
from lps.fusion.kalman import FIX_STATUSES, FusionConfig, FusionFilter, PositionFix
from lps.fusion.trilateration import Trilateration, range_residuals_m, trilaterate
from lps.fusion.ultrasonic import UltrasonicSystem, corner_beacons
from lps.world.robot import thesis_robot

__all__ = [
    "FUSION_PRESETS",
    "IR_SOURCES",
    "THESIS_APERTURE_SIDE_MM",
    "THESIS_RECEIVER_HEIGHT_M",
    "ExperimentResult",
    "IrErrorModel",
    "OpticalChainIr",
    "default_us_system",
    "fusion_config_from_dict",
    "run_robot_experiment",
    "scenario2_cell",
    "ultrasonic_fix",
    "us_system_from_dict",
]

IR_SOURCES = ("model", "chain")
THESIS_RECEIVER_HEIGHT_M = 0.0      # §6.1: the receiver lies on the floor (z = 0) in scenario no. 2
THESIS_APERTURE_SIDE_MM = 3.9       # §6.1: scenario no. 2's QADA aperture (also run with 2.75 mm)
# deploy/default.toml's AGC: hold the gain in the top range instead of creeping up until a frame clips
HOLD_AGC_RANGES = ((3000, 20), (3500, 10), (4000, 0))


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
    kw = {"temperature_c": 22.0, "assumed_temperature_c": 20.0, "snr_db": 20.0, "reflection_coefficient": 0.5,
              "beacon_position_sigma_m": 0.03, "sync_jitter_s": 10e-6, "blockage_probability": 0.03}
    kw.update(overrides)
    return UltrasonicSystem(corner_beacons(room_size_m), room_size_m, seed=seed, **kw)


# --- configuration tables (the scenario files and the services share them) ------------------------
FUSION_PRESETS = ("thesis", "cv")
_FUSION_FIELDS = ("motion_model", "accel_psd_m2_s3", "q_step_m2", "p0_m2", "p0_velocity_m2_s2", "r_m2",
                  "r_joint_m2", "use_fix_covariance", "gate", "gate_distance_m", "gate_probability",
                  "adaptive_window", "adaptive_min", "bias_inputs", "bias_tau_s",
                  "fallback_history", "reinit_after", "init_order")


def fusion_config_from_dict(d: dict | None, where: str = "fusion") -> FusionConfig:
    """A :class:`FusionConfig` from a TOML table: ``preset = "thesis"`` (Eqs. 6.3-6.5, default) or
    ``"cv"`` (``FusionConfig()`` defaults: constant velocity), then any FusionConfig field
    (``r_m2 = { ir = 9e-4, us = 9e-4 }``, ``gate = "mahalanobis"``, ...). Unknown keys raise."""
    d = dict(d or {})
    preset = d.pop("preset", "thesis")
    if preset not in FUSION_PRESETS:
        raise ConfigError(f"{where}.preset", f"must be one of {FUSION_PRESETS}, got {preset!r}")
    kw = {}
    for key, value in d.items():
        if key not in _FUSION_FIELDS:
            raise ConfigError(f"{where}.{key}", f"unknown key (allowed: preset, {', '.join(_FUSION_FIELDS)})")
        if key in ("r_m2", "r_joint_m2"):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{key}", f"expected a table {{ ir = ..., us = ... }}, got {value!r}")
            value = {str(k): float(v) for k, v in value.items()}
        elif key in ("init_order", "bias_inputs"):
            value = tuple(value)
        kw[key] = value
    try:
        cfg = FusionConfig.thesis(**kw) if preset == "thesis" else FusionConfig(**kw)
        return cfg.validate()
    except ConfigError as e:
        raise ConfigError(f"{where}.{e.key.split('.', 1)[-1]}", str(e).split(": ", 1)[-1]) from None
    except (TypeError, ValueError) as e:
        raise ConfigError(where, str(e)) from None


_US_KEYS = ("seed", "room_size_m", "beacons_m", "temperature_c", "assumed_temperature_c", "snr_db",
            "reflection_coefficient", "floor_reflection_coefficient", "beacon_position_sigma_m", "sync_jitter_s",
            "blockage_probability", "blockage_loss_db", "detection_threshold")


def us_system_from_dict(d: dict | None, seed: int = 0, where: str = "ultrasonic") -> UltrasonicSystem:
    """The ULPS from a TOML table: :func:`default_us_system` with overrides (``_US_KEYS``);
    ``beacons_m`` replaces the corner beacons; ``seed`` the given seed."""
    d = dict(d or {})
    for key in d:
        if key not in _US_KEYS:
            raise ConfigError(f"{where}.{key}", f"unknown key (allowed: {', '.join(_US_KEYS)})")
    seed = int(d.pop("seed", seed))
    room = tuple(float(v) for v in d.pop("room_size_m", K.SCENARIO2_ROOM_SIZE_M))
    beacons = d.pop("beacons_m", None)
    try:
        us = default_us_system(seed, room, **{k: float(v) for k, v in d.items()})
        if beacons is not None:
            kw = {"temperature_c": us.temperature_c, "assumed_temperature_c": us.assumed_temperature_c,
                      "snr_db": us.snr_db, "reflection_coefficient": us.reflection_coefficient,
                      "sync_jitter_s": us.sync_jitter_s, "blockage_probability": us.blockage_probability}
            kw.update({k: float(v) for k, v in d.items()})
            kw.setdefault("beacon_position_sigma_m", 0.03)
            us = UltrasonicSystem(np.asarray(beacons, dtype=float), room, seed=seed, **kw)
        return us
    except ConfigError as e:
        raise ConfigError(f"{where}.{e.key}", str(e).split(": ", 1)[-1]) from None
    except (TypeError, ValueError) as e:
        raise ConfigError(where, str(e)) from None


def ultrasonic_fix(us: UltrasonicSystem, position_m, k: int, *, known_z: float | None = None,
                   max_residual_m: float | None = 0.05) -> Trilateration:
    """One ULPS epoch: acquisition ``k`` at the true receiver position, ToFs, trilateration (§6.3.1).

    ``max_residual_m`` is the ULPS' integrity check: an over-determined fix whose range residual RMS
    exceeds it is dropped (a range locked onto a reflection); None disables it. A dropped or failed
    fix is returned with status ``"no_fix"`` and the reason. Used by the experiment and by the
    ``ultrasonic`` service alike.
    """
    ranges, ok = us.ranges_m(us.acquire(np.asarray(position_m, dtype=float), int(k)))
    fix = trilaterate(us.beacons_m, np.where(ok, ranges, np.nan), known_z=known_z, sigma_floor_m=us.range_sigma_m())
    n_used = int(ok.sum())
    if fix.status == "ok" and max_residual_m is not None and n_used > (2 if known_z is not None else 3):
        res = range_residuals_m(us.beacons_m[ok], ranges[ok], fix.position_m)
        rms = float(np.sqrt(np.mean(res**2)))
        if rms > max_residual_m:
            return Trilateration(None, None, "no_fix", f"integrity: range residual RMS {rms:.3f} m "
                                                       f"> {max_residual_m} m ({n_used} ranges)")
    return fix


def scenario2_cell(room_size_m=K.SCENARIO2_ROOM_SIZE_M, side_m: float = K.SCENARIO2_IR_CELL_SIDE_M):
    """The IR cell of scenario no. 2: :func:`lps.beacons.default_cell` (LS-1151, shifts of 10
    samples, 150 deg IR LEDs) with its four beacons on a ``side_m`` square at the centre of the
    ceiling of a room with its origin at a floor corner (B1 at (+x, -y), then counter-clockwise,
    as in Table 3.1)."""
    import dataclasses

    from lps.beacons import default_cell

    cell = default_cell()
    cx, cy, z = 0.5 * float(room_size_m[0]), 0.5 * float(room_size_m[1]), float(room_size_m[2])
    h = 0.5 * float(side_m)
    corners = [(cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h), (cx - h, cy - h)]
    beacons = [dataclasses.replace(b, position_m=np.array([x, y, z])) for b, (x, y) in zip(cell.beacons, corners)]
    return dataclasses.replace(cell, cell_id="scenario2", beacons=beacons).validate()


class OpticalChainIr:
    """IR fixes from the optical receiver chain along the robot's trajectory.

    Frame k of a :class:`~lps.acquisition.sim_source.SimulatedReceiver` riding ``robot`` (acquired
    at ``k * frame_period_s``) goes through ``CorrelationStage -> ImagePointStage -> PoseStage``
    (lps.pipeline, as the services do). A call ``(t_s, position_m, rng)`` returns the fix of the
    frame acquired at ``t_s`` (``t_s`` must be a frame time) or None when the chain gave none --
    fewer than three usable beacons (a beacon's spot off a quadrant, a saturated channel), or the
    pose's reprojection check failed; ``log`` keeps ``(k, status, reason, n_image_points)``.
    ``rng`` is unused: frame k's noise is its own (``seed``, receiver id, k).

    Parameters
    ----------
    robot : anything with ``position_m(t)`` and ``R(t)`` (``lps.world.robot.LineFollowingRobot``).
    cell : default :func:`scenario2_cell`.
    method : pose method (``lps.pipeline.method_spec``): "ml-level" (default) or "aoa".
    intrinsics : the true receiver; default h_ap = 2.6 mm, l = 3.9 mm (scenario no. 2).
    snr_db, multipath : the world (lps.world.simulator); multipath off as in the default deployment.
    room_size_m : the room, origin at a floor corner.
    frontend : FrontEndOptions fields; default the deployment's holding AGC.
    """

    def __init__(self, robot, cell=None, *, method: str = "ml-level", intrinsics=None, seed: int = 0,
                 snr_db: float = K.SIMULATION_SNR_DB, multipath: bool = False,
                 room_size_m=K.SCENARIO2_ROOM_SIZE_M, frontend: dict | None = None,
                 image_model: str = "auto", receiver_id: str = "rx0"):
        from lps.acquisition.sim_source import SimulatedReceiver
        from lps.pipeline import CorrelationStage, ImagePointStage, PoseStage
        from lps.qada.geometry import Intrinsics

        self.cell = scenario2_cell(room_size_m) if cell is None else cell
        self.intrinsics = Intrinsics(h_ap_mm=2.6, side_mm=THESIS_APERTURE_SIDE_MM) if intrinsics is None else intrinsics
        self.method = method
        world = {"multipath": bool(multipath), "snr_db": float(snr_db),
                 "room": {"size_m": [float(v) for v in room_size_m], "origin_m": [0.0, 0.0, 0.0]}}
        fe = {"agc_ranges": [list(r) for r in HOLD_AGC_RANGES]} if frontend is None else dict(frontend)
        self.receiver = SimulatedReceiver(self.cell, receiver_id, robot, self.intrinsics, world=world, frontend=fe,
                                          seed=seed)
        self.correlation = CorrelationStage(self.cell)
        self.image_points = ImagePointStage(self.intrinsics, model=image_model)
        self.pose = PoseStage(self.cell, [method])
        self.log: list[tuple[int, str, str, int]] = []
        self._args = (robot, dict(cell=cell, method=method, intrinsics=intrinsics, seed=seed, snr_db=snr_db,
                                  multipath=multipath, room_size_m=room_size_m, frontend=frontend,
                                  image_model=image_model, receiver_id=receiver_id))
        self._precomputed: dict = {}

    def precompute(self, frames, jobs: int = 1) -> None:
        """Compute the fixes of ``frames`` in ``jobs`` worker processes; calls then return them.

        Each worker gets a contiguous chunk and builds the same chain; its receiver runs the AGC through the
        frames before its chunk (:class:`~lps.acquisition.sim_source.SimulatedReceiver`), so every frame, and
        its fix, is the one a single process gives: the results do not depend on ``jobs``."""
        ks = sorted({int(k) for k in frames})
        if jobs <= 1 or len(ks) < 2:
            return
        import os
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        chunks = [list(map(int, c)) for c in np.array_split(np.array(ks), min(jobs, len(ks))) if len(c)]
        with ProcessPoolExecutor(max_workers=len(chunks), mp_context=get_context("spawn")) as pool:
            for part in pool.map(_chain_fixes, [(self._args, c) for c in chunks]):
                for k, pos, cov, entry, truth_m in part:
                    self._precomputed[k] = (pos, cov, entry, truth_m)

    @property
    def frame_period_s(self) -> float:
        return self.receiver.frame_period_s

    def frame_fix(self, k: int):
        """``(position (3,) | None, PoseResult, truth)`` of frame k."""
        raw, truth = self.receiver.frame(int(k))
        peaks, _, _ = self.correlation.process(raw.to_proto())
        ips = self.image_points.process(peaks)
        (mf,) = self.pose.process(ips)
        r = mf.result
        self.log.append((int(k), r.status, r.reason or "", sum(1 for p in ips.points if p.valid)))
        pos = np.array(r.position_m, dtype=float) if r.status in ("ok", "ambiguous") else None
        return pos, r, truth

    def __call__(self, t_s: float, position_m, rng=None):
        """The position (3,) of the frame acquired at ``t_s``, or None (see :meth:`position_fix`)."""
        fix = self.position_fix(t_s, position_m, rng)
        return None if fix is None else fix.position_m

    def position_fix(self, t_s: float, position_m, rng=None) -> PositionFix | None:
        """The fix of the frame acquired at ``t_s`` with the pose's own position covariance (3 x 3)."""
        period = self.frame_period_s
        k = round(float(t_s) / period)
        if k < 0 or abs(k * period - float(t_s)) > 1e-6:
            raise ConfigError("epoch_s", f"t = {t_s} s is not a frame time of the optical chain "
                                         f"(frames every {period} s)")
        if k in self._precomputed:
            pos, cov, entry, truth_m = self._precomputed.pop(k)
            self.log.append(entry)
        else:
            pos, res, truth = self.frame_fix(k)
            truth_m = truth.position_m
            cov = _position_cov(res)
        if np.linalg.norm(truth_m - np.asarray(position_m, dtype=float)) > 1e-6:
            raise ConfigError("robot", "the optical chain's receiver is not where the experiment's robot is "
                                       f"(t = {t_s} s: {truth_m} vs {position_m})")
        if pos is None:
            return None
        return PositionFix(pos, cov)

    def reasons(self) -> Counter:
        """How often each kind of failure occurred (the reason with its numbers dropped)."""
        out: Counter = Counter()
        for _, status, reason, _ in self.log:
            if status not in ("ok", "ambiguous"):
                head = re.sub(r"\s*\([^)]*\)", "", reason)
                head = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", head).strip()
                out[head or status] += 1
        return out


def _position_cov(res) -> np.ndarray | None:
    """The 3 x 3 position block of a PoseResult's covariance, or None."""
    return None if res.covariance is None else np.asarray(res.covariance, dtype=float)[:3, :3]


def _chain_fixes(task) -> list:
    """Worker of :meth:`OpticalChainIr.precompute`:
    ``(k, position | None, position covariance | None, log entry, truth position)``."""
    (robot, kwargs), ks = task
    ir = OpticalChainIr(robot, **kwargs)
    out = []
    for k in ks:
        pos, res, truth = ir.frame_fix(k)
        out.append((k, pos, _position_cov(res), ir.log[-1], np.asarray(truth.position_m, dtype=float)))
    return out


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
    ir_source: str = "model"
    ir_failures: dict = field(default_factory=dict)   # chain only: why frames gave no IR fix
    z_m: dict = field(default_factory=dict)           # name -> (n_epochs,) z of the fixes (NaN: none / planar)
    robot: object = None
    filters: dict = field(default_factory=dict)       # per fused series: counters, resets, reinits, status

    def p90_m(self) -> dict:
        return {k: float(np.percentile(v, 90)) if v.size else float("inf") for k, v in self.errors_m.items()}

    def summary(self) -> str:
        p90 = self.p90_m()
        lines = [f"{self.path}: {self.n_epochs} epochs, IR from the {self.ir_source}"]
        for k in self.errors_m:
            e = self.errors_m[k]
            med = float(np.median(e)) if e.size else float("nan")
            lines.append(f"  {k}: fix rate {self.fix_rate[k]:.3f}, median {med * 100:.1f} cm, p90 {p90[k] * 100:.1f} cm")
        lines.append(f"  kf resets {self.resets}, reinits {self.reinits}, counters {self.counters}")
        if self.ir_failures:
            lines.append(f"  IR no-fix reasons: {self.ir_failures}")
        return "\n".join(lines)


def run_robot_experiment(path: str = "outer", ir_error_model: Callable | None = None, n_laps: float = 1,
                         seed: int = 0, *, us_system: UltrasonicSystem | None = None,
                         fusion_config: FusionConfig | None = None, epoch_s: float = K.SYNC_PERIOD_S,
                         robot=None, us_known_z: bool = False, us_max_residual_m: float | None = 0.05,
                         duration_s: float | None = None, ir_source: str = "model",
                         ir_options: dict | None = None,
                         receiver_height_m: float = THESIS_RECEIVER_HEIGHT_M,
                         extra_filters: dict | None = None, jobs: int = 1) -> ExperimentResult:
    """Simulate the §6.3.3 experiment and score IR, US and the fused (KF) fixes.

    Parameters
    ----------
    path : "outer" or "inner"
    ir_error_model : callable ``(t_s, position_m, rng) -> (3,) | None``; overrides ``ir_source``.
    ir_source : "model" (:class:`IrErrorModel`, fast) or "chain" (:class:`OpticalChainIr`, the
        optical chain; ``epoch_s`` must then be its frame period, 0.5 s).
    ir_options : keyword arguments of the IR source (e.g. ``{"method": "aoa", "multipath": True}``).
    receiver_height_m : the receivers' height on the robot (thesis: on the floor, 0 m); used when
        ``robot`` is None.
    n_laps : laps of the trajectory (``duration_s`` overrides).
    seed : seeds the IR model, the ULPS and the epochs.
    us_system : default :func:`default_us_system`.
    fusion_config : default ``FusionConfig.thesis()`` (Eqs. 6.3-6.5, 35 cm gate, four-solution reset).
    us_known_z : trilaterate in 2-D at the robot's known receiver height instead of 3-D.
    us_max_residual_m : the ULPS' integrity check: an over-determined fix whose range residual RMS
        exceeds this is dropped (a range locked onto a reflection); None disables it.
    extra_filters : ``{name: FusionConfig}``, more filters fed the same IR and US fixes (their
        series appear under ``name`` beside "kf").
    jobs : worker processes for the optical chain's frames (:meth:`OpticalChainIr.precompute`); the
        filters run in order in this process. The results do not depend on it.
    """
    robot = thesis_robot(path, height_m=receiver_height_m) if robot is None else robot
    if ir_source not in IR_SOURCES:
        raise ConfigError("ir_source", f"must be one of {IR_SOURCES}, got {ir_source!r}")
    if ir_error_model is not None:
        ir = ir_error_model
    elif ir_source == "chain":
        ir = OpticalChainIr(robot, seed=seed, **(ir_options or {}))
    else:
        ir = IrErrorModel(seed=seed, **(ir_options or {}))
    ir_call = getattr(ir, "position_fix", ir)      # a source that knows its covariance gives it
    us = default_us_system(seed) if us_system is None else us_system
    filters = {"kf": FusionFilter(FusionConfig.thesis() if fusion_config is None else fusion_config)}
    for name, cfg in (extra_filters or {}).items():
        if name in ("ir", "us", "kf"):
            raise ConfigError("extra_filters", f"{name!r} is a reserved series name")
        filters[name] = FusionFilter(cfg)
    kf = filters["kf"]
    if not epoch_s > 0:
        raise ConfigError("epoch_s", f"must be positive, got {epoch_s!r}")
    total = robot.lap_time_s * float(n_laps) if duration_s is None else float(duration_s)
    t = np.arange(0.0, total - 1e-9, epoch_s)
    if t.size == 0:
        raise ConfigError("n_laps", "the run is shorter than one epoch")
    truth = robot.position_m(t)
    if jobs > 1 and isinstance(ir, OpticalChainIr):
        ir.precompute([round(float(tk) / ir.frame_period_s) for tk in t], jobs)
    rng = np.random.default_rng([int(seed), 0x1E])
    names = ("ir", "us", *filters)
    est = {k: np.full((t.size, 2), np.nan) for k in names}
    z = {k: np.full(t.size, np.nan) for k in names}   # the fused filters are planar: no z
    status = {k: [] for k in filters}
    for k, (tk, p) in enumerate(zip(t, truth)):
        ir_fix = ir_call(float(tk), p, rng)
        fix = ultrasonic_fix(us, p, k, known_z=float(p[2]) if us_known_z else None, max_residual_m=us_max_residual_m)
        us_fix = fix.position_m if fix.status == "ok" else None
        for name, f in filters.items():   # the fixes with their own covariances (used if use_fix_covariance)
            out = f.step(float(tk), ir_fix=ir_fix, us_fix=fix if us_fix is not None else None)
            status[name].append(out.status)
            if out.status in FIX_STATUSES:
                est[name][k] = out.position_m[:2]
        if ir_fix is not None:
            v = np.asarray(getattr(ir_fix, "position_m", ir_fix), dtype=float).reshape(-1)
            est["ir"][k] = v[:2]
            z["ir"][k] = v[2] if v.size > 2 else np.nan
        if us_fix is not None:
            est["us"][k] = us_fix[:2]
            z["us"][k] = us_fix[2]
    errors, rate = {}, {}
    for name, e in est.items():
        have = np.all(np.isfinite(e), axis=1)
        errors[name] = robot.nearest_point_distance(e[have]) if have.any() else np.zeros(0)
        rate[name] = float(have.mean())
    return ExperimentResult(path, int(t.size), t, truth, est, errors, rate, status["kf"],
                            {k: dict(v) for k, v in kf.counters.items()}, kf.resets, kf.reinits,
                            ir_source="custom" if ir_error_model is not None else ir_source,
                            ir_failures=dict(ir.reasons()) if isinstance(ir, OpticalChainIr) else {},
                            z_m=z, robot=robot,
                            filters={n: {"counters": {k: dict(v) for k, v in f.counters.items()},
                                         "resets": f.resets, "reinits": f.reinits, "status": status[n]}
                                     for n, f in filters.items()})
