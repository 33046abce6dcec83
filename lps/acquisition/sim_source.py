"""Simulated acquisition source: raw frames and ground truth from the optical world (thesis §3.1, §3.3).

A :class:`SimulatedReceiver` is a receiver on a trajectory in a cell. Frame k is acquired at
``t_k = k · sync.period_s`` after the start (0.5 s, §3.1), or, with ``sync.back_to_back``, at
``k · repetition_samples / f_s`` — the k-th repetition of the continuous emission. Its samples are:

1. :meth:`lps.world.simulator.OpticalWorld.render` at the trajectory's pose at ``t_k`` (motion during
   the 46 ms frame is ignored: 7 mm at the robot's 0.15 m/s), over ``cell.frame_samples`` samples from
   the sync (or from the repetition), preceded by ``n_preroll`` samples (default 500, 2 ms) that settle
   the band-pass and are dropped;
2. :class:`lps.acquisition.frontend.FrontEnd`: channels, band-pass, gains, 12-bit ADC, AGC.

Reproducibility: the noise of frame k of receiver r comes from
``numpy.random.default_rng([seed, crc32(r), k])``, so a frame is the same whatever order frames are asked
in. The AGC is the one piece of state: the gains of frame k depend on frames 0..k−1. The source stores
the potentiometer steps before every frame it has produced; asking for a frame beyond the last one first
runs the frames in between (their outputs are discarded), asking for an earlier one reuses its stored
steps. With fixed gains there is no state at all.

TOML (one receiver; :meth:`SimulatedReceiver.from_config`, :func:`receivers_from_config`)::

    [receivers.rx0]
    position_m = [1.0, 1.0, 0.0]
    rotation_deg = [0.0, 0.0, 30.0]        # alpha, beta, gamma (or rotation_rad)
    # or: trajectory = { kind = "circle", centre_m = [1, 1, 0], radius_m = 0.3, period_s = 20 }
    snr_db = 10.0                          # or "absolute": amplifier + shot noise (lps.world.simulator)
    noise_model = "quadrant"               # or "sum": one common noise sample on the four quadrants, i.e.
                                           # noise on v_sum only (the thesis' apparent model; same SNR)
    seed = 1
    multipath = true                       # first reflections; noise = false renders noise-free frames
    patch_size_m = 0.25                    # also: reflect_floor, reflect_ceiling, led_cone,
    transimpedance_v_per_a = 5e4           #       noise_density_v_per_sqrt_hz, n_preroll, start_time_ns
    [receivers.rx0.intrinsics]             # the true receiver (lps.qada.geometry.Intrinsics fields)
    h_ap_mm = 2.6
    side_mm = 2.75
    [receivers.rx0.ambient]                # lps.world.channel.Ambient: W/m² (or *_lux at 100 lm/W)
    dc_lux = 300
    flicker_depth = 0.2
    [receivers.rx0.room]                   # lps.world.room.Room
    size_m = [4.0, 4.0, 3.4]
    [receivers.rx0.frontend]               # lps.acquisition.frontend.FrontEndOptions
    fixed_gains = [30.0, 150.0, 150.0]
    [receivers.rx0.imu]                    # a 6-axis IMU on the receiver (lps.world.imu.ImuSpec fields;
    rate_hz = 200.0                        # default: a BMI088), published as lps.v1.ImuSamples
    mount = { rotation_deg = [0, 0, -90], receiver_in_imu_m = [0.012, -0.004, 0.009] }
    # blank = [{ start_s = 40.0, duration_s = 2.0 }]   # beacons hidden (all, or beacons = [ids]) over intervals

Moving beacons (the centralized LPS of thesis ch. 5: LEDs on a target, fixed receivers). ``targets = ["T1"]``
in a receiver table makes the cell beacons listed by the top-level ``[targets.T1]`` table (body-frame
positions, a trajectory: :mod:`lps.centralized.world`) follow that target; ``from_config`` then needs the
``targets`` table. In code: ``beacon_motion=motion`` with ``motion(t_s) -> (positions (K, 3), boresights
(K, 3))`` in the world; each frame is rendered with the beacons where they are at its time (the optical
world is rebuilt only when they moved).

Unknown keys raise :class:`lps.errors.ConfigError` naming the key.

Fast path (``path="channels"``, the default)
--------------------------------------------
Everything between the beacons and the ADC is linear, so a frame is computed in the channel domain:
``[v_sum, v_LR, v_BT] = A·BP(E) + BP(w)`` with ``A`` (3, K) the beacons' channel amplitudes (the quadrant
amplitudes of :meth:`OpticalWorld.beacon_signals` combined as in :func:`~lps.acquisition.frontend.combine_quadrants`),
``BP(E)`` the band-passed unit emissions (computed once per window and cached, with the Gram matrix
``E·Eᵀ/n`` that gives ``P_sum = a_sumᵀ·G·a_sum`` exactly), and ``w`` the noise (plus the ambient light on
``v_sum``), band-passed per frame. The band-pass is run from each input's first-sample steady state
(:meth:`FrontEnd.filter`), which is linear in the input too, so the split is exact. The noise is drawn in
the channel domain with the same distribution as the quadrant model's: the combination rows are
orthogonal with squared norm 4, so four iid quadrant noises of σ_q give three iid channel noises of
2σ_q (``"quadrant"``), and a common-mode sample of σ_c gives ``4σ_c`` on ``v_sum`` and none on the
differences (``"sum"``, ``"thesis"``). The quadrant model's three rows are drawn in float32 from the
per-frame generator (``frame_rng``) and band-passed in float32 (ambient light, a large DC, in float64):
same seed, same frames, but not the reference path's draws (four float64 quadrant noises). The common
models draw the reference path's very row (one float64 row per frame), so their frames are the
reference's to float rounding.
:func:`simulate_frames` computes many receivers' frames in one call (the areas in one
``quadrant_areas`` call, the noise of all of them in one band-pass). The receivers of one cell share the
band-passed emissions (one copy for a fleet). The band-pass of the noise rows and the ADC (codes, their
extremes and clipped counts for the AGC) run in compiled kernels (:mod:`lps.acquisition._sim_kernels`: scipy's
``sosfilt`` recursion stepping all rows side by side, then one pass per channel), loaded at first use;
``LPS_SIM_BACKEND=numpy`` runs ``sosfilt`` and numpy instead (no numba in the process): the same frames (the
clean channels ``A·BP(E)`` are summed in another order than BLAS's, so a code may differ on an exact .5).
``python -m lps.acquisition.sim_bench`` measures the CPU per receiver frame and its pieces; half of it is
drawing the noise (three rows of float32 standard normals per frame, numpy's ziggurat).
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from lps.acquisition.frame import RawFrameData
from lps.acquisition.frontend import AcquiredFrame, FrontEnd, FrontEndOptions
from lps.conventions import euler_from_rotation
from lps.errors import ConfigError
from lps.msg import pb
from lps.qada.geometry import Intrinsics
from lps.world.channel import Ambient
from lps.world.room import Room
from lps.world.simulator import OpticalWorld, Rendered, WorldOptions, beacon_signals_many
from lps.world.trajectory import StaticPose, Trajectory, as_trajectory, trajectory_from_dict

__all__ = ["PATHS", "SimulatedReceiver", "Truth", "TruthData", "frame_rng", "receivers_from_config", "simulate_frames",
           "target_truth_to_proto", "truth_to_proto"]

PATHS = ("channels", "quadrants")
# [v_sum, v_LR, v_BT] from quadrants 1..4 (lps.acquisition.frontend.combine_quadrants): orthogonal rows, |row|² = 4
_COMBINE = np.array([[1.0, 1.0, 1.0, 1.0], [-1.0, 1.0, 1.0, -1.0], [-1.0, -1.0, 1.0, 1.0]])

DEFAULT_PREROLL = 500
# band-passed unit emissions and Gram matrices shared by the receivers of a cell (SimulatedReceiver._filtered_emission)
_SHARED_EMISSIONS: dict[tuple, tuple] = {}


class _StepLog:
    """The potentiometer steps (3,) before every frame produced so far, k = 0, 1, …: ``len``, ``log[k]`` (a new
    int64 array) and ``append(steps)``. One int32 row per frame in a growing array (12 bytes a frame, not the
    ~120 of a list of arrays: a receiver at 20.8 Hz logs 0.9 MB a day)."""

    def __init__(self, steps):
        self._a = np.empty((64, 3), np.int32)
        self._n = 0
        self.append(steps)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, k: int) -> np.ndarray:
        if not 0 <= k < self._n:
            raise IndexError(k)
        return self._a[k].astype(np.int64)

    def append(self, steps) -> None:
        if self._n == self._a.shape[0]:
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self._n] = steps
        self._n += 1


@dataclass
class Truth:
    """Ground truth of one simulated frame."""

    receiver_id: str
    frame_seq: int
    acq_time_ns: int
    position_m: np.ndarray            # (3,)
    R: np.ndarray                     # (3, 3) receiver -> world
    rotation_rad: np.ndarray          # (3,) alpha, beta, gamma
    beacon_ids: list
    image_points_mm: np.ndarray       # (K, 2) ideal pin-hole image points, 0 where not in front
    visible: np.ndarray               # (K,) the beacon's direct light reaches the photodiode
    snr_db: float                     # achieved SNR (module lps.world.simulator definition)
    saturated: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=bool))


TruthData = Truth   # the name docs/architecture.md uses


def truth_to_proto(truth: Truth, msg: pb.GroundTruth | None = None) -> pb.GroundTruth:
    """Fill an ``lps.v1.GroundTruth`` (the header is left to the publisher)."""
    msg = msg if msg is not None else pb.GroundTruth()
    msg.frame.receiver_id = truth.receiver_id
    msg.frame.frame_seq = int(truth.frame_seq)
    msg.frame.acq_time_ns = int(truth.acq_time_ns)
    msg.position_m.x, msg.position_m.y, msg.position_m.z = (float(v) for v in truth.position_m)
    msg.rotation_rad.x, msg.rotation_rad.y, msg.rotation_rad.z = (float(v) for v in truth.rotation_rad)
    del msg.image_points[:]
    for bid, u, vis in zip(truth.beacon_ids, truth.image_points_mm, truth.visible):
        ip = msg.image_points.add()
        ip.beacon_id = bid
        ip.x_mm, ip.y_mm = float(u[0]), float(u[1])
        ip.valid = bool(vis)
        if not vis:
            ip.reason = "not visible"
    msg.snr_db = float(truth.snr_db)
    return msg


def target_truth_to_proto(truth: Truth, position_m, R) -> pb.GroundTruth:
    """``lps.v1.GroundTruth`` of a moving target at the frame of ``truth`` (its receiver, seq and time)."""
    msg = pb.GroundTruth()
    msg.frame.receiver_id = truth.receiver_id
    msg.frame.frame_seq = int(truth.frame_seq)
    msg.frame.acq_time_ns = int(truth.acq_time_ns)
    msg.position_m.x, msg.position_m.y, msg.position_m.z = (float(v) for v in position_m)
    msg.rotation_rad.x, msg.rotation_rad.y, msg.rotation_rad.z = (float(v) for v in euler_from_rotation(R))
    return msg


def frame_rng(seed: int, receiver_id: str, k: int) -> np.random.Generator:
    """The noise generator of frame k of a receiver: ``default_rng([seed, crc32(receiver_id), k])``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, zlib.crc32(receiver_id.encode()), int(k)])


class SimulatedReceiver:
    """A simulated QADA receiver producing ``(RawFrameData, Truth)`` per frame.

    Parameters
    ----------
    cell : lps.beacons.cell.CellConfig
    receiver_id : str
    trajectory : Trajectory
        e.g. :class:`lps.world.trajectory.StaticPose`, or anything with ``position_m(t)`` and ``R(t)``
        (such as :class:`lps.world.robot.LineFollowingRobot`).
    intrinsics_true : Intrinsics, optional
    world : WorldOptions or dict, optional
    frontend : FrontEndOptions or dict, optional
    seed : int
    start_time_ns : int
        Acquisition time of frame 0.
    n_preroll : int
        Samples before each frame that settle the band-pass (dropped).
    beacon_motion : callable, optional
        ``motion(t_s) -> (positions_m (K, 3), boresights (K, 3))`` of the cell's beacons in the world at time
        ``t_s`` (module docstring); None: the beacons are where the cell puts them.
    path : {"channels", "quadrants"}
        How a frame is computed (module docstring, "Fast path"): ``"channels"`` (default) renders the three
        band-passed channels directly; ``"quadrants"`` is the reference, :meth:`OpticalWorld.render` then
        :meth:`FrontEnd.acquire`. Same physics; the noise draws differ.

    Examples
    --------
    >>> from lps.beacons import default_cell
    >>> from lps.world.trajectory import StaticPose
    >>> rx = SimulatedReceiver(default_cell(), "rx0", StaticPose([1.0, 1.0, 0.0]), world={"multipath": False})
    >>> raw, truth = rx.frame(0)
    >>> raw.samples.shape, truth.visible.tolist()
    ((3, 11560), [True, True, True, True])
    """

    def __init__(self, cell, receiver_id: str, trajectory: Trajectory, intrinsics_true: Intrinsics | None = None,
                 world: WorldOptions | dict | None = None, frontend: FrontEndOptions | dict | None = None,
                 seed: int = 0, start_time_ns: int = 0, n_preroll: int = DEFAULT_PREROLL, beacon_motion=None,
                 path: str = "channels"):
        if not isinstance(receiver_id, str) or not receiver_id:
            raise ConfigError("receiver_id", f"must be a non-empty string, got {receiver_id!r}")
        trajectory = as_trajectory(trajectory)
        if isinstance(world, dict) or world is None:
            world = WorldOptions.from_dict(world)
        if isinstance(frontend, dict) or frontend is None:
            frontend = FrontEndOptions.from_dict(frontend)
        if float(frontend.sample_rate_hz) != float(cell.carrier.sample_rate_hz):
            raise ConfigError("frontend.sample_rate_hz", f"{frontend.sample_rate_hz} differs from the cell's "
                                                         f"{cell.carrier.sample_rate_hz}")
        if int(n_preroll) < 0:
            raise ConfigError("n_preroll", f"must be >= 0, got {n_preroll}")
        self.cell = cell
        self.receiver_id = receiver_id
        self.trajectory = trajectory
        self.intrinsics = intrinsics_true or Intrinsics()
        self.world_options = world
        if beacon_motion is not None and not callable(beacon_motion):
            raise ConfigError("beacon_motion", f"must be callable (t_s -> positions, boresights), got {beacon_motion!r}")
        self.beacon_motion = beacon_motion
        self.targets: dict = {}      # {id: lps.centralized.world.Target} moved by beacon_motion (from_config)
        self._moved_key: bytes | None = None
        self.world = OpticalWorld.from_options(cell, self.intrinsics, world)
        if beacon_motion is not None:
            self._world_at(0.0)
        self.frontend = FrontEnd(frontend)
        self.seed = int(seed)
        self.start_time_ns = int(start_time_ns)
        self.n_preroll = int(n_preroll)
        self.fixed_gains = frontend.fixed_gains is not None
        self._steps_before = _StepLog(self.frontend.steps)      # the AGC's steps before frame k
        self.last_render: Rendered | None = None
        if path not in PATHS:
            raise ConfigError("path", f"must be one of {', '.join(PATHS)}, got {path!r}")
        self.path = path
        self._emission_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.imu = None            # lps.world.imu.SimulatedImu (the ``imu`` table; issue 18)
        self.blank: list = []      # [(start_s, end_s, beacon index mask (K,))]: beacons hidden (``blank``)

    # --- timing -------------------------------------------------------------------------------
    @property
    def frame_period_s(self) -> float:
        """Time between frames: the sync period, or one emission repetition back to back."""
        if self.cell.sync.back_to_back:
            return self.cell.repetition_samples / float(self.cell.carrier.sample_rate_hz)
        return float(self.cell.sync.period_s)

    def frame_time_s(self, k: int) -> float:
        """Seconds since the start of frame k's acquisition."""
        return int(k) * self.frame_period_s

    def _frame_samples(self) -> int:
        """``cell.frame_samples``, computed once per cell object (a property summing several others)."""
        c = self.__dict__.get("_frame_samples_of")
        if c is None or c[0] is not self.cell:
            c = self._frame_samples_of = (self.cell, int(self.cell.frame_samples))
        return c[1]

    def _start_sample(self, k: int) -> int:
        return int(k) * int(self.cell.repetition_samples) if self.cell.sync.back_to_back else 0

    # --- frames -------------------------------------------------------------------------------
    def _world_at(self, t_s: float) -> OpticalWorld:
        """The optical world with the beacons where ``beacon_motion`` puts them at ``t_s``."""
        if self.beacon_motion is None:
            return self.world
        pos, axes = self.beacon_motion(float(t_s))
        pos = np.asarray(pos, dtype=float).reshape(-1, 3)
        axes = np.asarray(axes, dtype=float).reshape(-1, 3)
        if pos.shape[0] != len(self.cell.beacons) or axes.shape != pos.shape:
            raise ConfigError("beacon_motion", f"returned {pos.shape[0]} positions for {len(self.cell.beacons)} beacons")
        key = pos.tobytes() + axes.tobytes()
        if key != self._moved_key:
            import dataclasses

            beacons = [dataclasses.replace(b, position_m=p, boresight=a) for b, p, a in zip(self.cell.beacons, pos, axes)]
            moved = dataclasses.replace(self.cell, beacons=beacons, codes=self.cell.codes)
            self.world = OpticalWorld.from_options(moved, self.intrinsics, self.world_options)
            self._moved_key = key
        return self.world

    def _acquire(self, k: int) -> tuple[AcquiredFrame, Rendered, np.ndarray, np.ndarray]:
        if self.path == "channels":
            return _acquire_many([(self, k)])[0]
        return self._acquire_quadrants(k)

    def _acquire_quadrants(self, k: int) -> tuple[AcquiredFrame, Rendered, np.ndarray, np.ndarray]:
        """The reference path: :meth:`OpticalWorld.render` (four quadrants) then :meth:`FrontEnd.acquire`."""
        t = self.frame_time_s(k)
        if self.blank:
            raise ConfigError("blank", "hidden beacons are simulated on the channels path only")
        pose = self.trajectory.pose(t)
        rendered = self._world_at(t).render(pose.position_m, pose.R, self.cell.frame_samples,
                                     start_sample=self._start_sample(k), n_preroll=self.n_preroll, t0_s=t,
                                     rng=frame_rng(self.seed, self.receiver_id, k))
        if not self.fixed_gains:
            self.frontend.steps = self._steps_before[k]
        acq = self.frontend.acquire(rendered.quadrant_volts, n_preroll=self.n_preroll)
        if not self.fixed_gains and len(self._steps_before) == k + 1:
            self._steps_before.append(self.frontend.steps.copy())
        return acq, rendered, pose.position_m, pose.R

    def frame(self, k: int) -> tuple[RawFrameData, Truth]:
        """Frame k (0-based) and its ground truth; reproducible in any order (module docstring)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ConfigError("frame_seq", f"must be an integer >= 0, got {k!r}")
        k = int(k)
        if not self.fixed_gains:
            while len(self._steps_before) <= k:          # run the AGC up to frame k
                self._acquire(len(self._steps_before) - 1)
        return self._finish(k, *self._acquire(k))

    def _finish(self, k: int, acq: AcquiredFrame, rendered: Rendered, position, R) -> tuple[RawFrameData, Truth]:
        self.last_render = rendered
        t_ns = self.start_time_ns + round(self.frame_time_s(k) * 1e9)
        raw = acq.to_raw_frame(self.receiver_id, k, t_ns, sample_rate_hz=float(self.cell.carrier.sample_rate_hz),
                               sync=not self.cell.sync.back_to_back, source_kind="sim",
                               cell_version=int(self.cell.version))
        sig = rendered.signals
        truth = Truth(receiver_id=self.receiver_id, frame_seq=k, acq_time_ns=t_ns,
                      position_m=np.array(position, dtype=float), R=np.array(R, dtype=float),
                      rotation_rad=euler_from_rotation(R), beacon_ids=self.cell.beacon_ids(),
                      image_points_mm=np.array(sig.image_points_mm),
                      visible=np.array(sig.visible) & ~self.blanked(k) if self.blank else np.array(sig.visible),
                      snr_db=float(rendered.snr_db), saturated=acq.saturated.copy())
        return raw, truth

    def _filtered_emission(self, world: OpticalWorld, start_sample: int, n_preroll: int, n: int):
        """Band-passed unit emissions (K, n) of the window (preroll dropped) and the Gram matrix (K, K) of the
        unfiltered ones over the frame, cached per window (back to back: per repetition phase)."""
        s0, total = int(start_sample) - int(n_preroll), int(n_preroll) + int(n)
        if self.cell.sync.back_to_back:          # periodic once every beacon has started: key on the phase
            first = int(np.max(self.cell.expected_lags()))
            rep = int(self.cell.repetition_samples)
            if s0 >= first:
                s0 = first + (s0 - first) % rep
        key = (s0, total)
        hit = self._emission_cache.get(key)
        if hit is None:
            # receivers of one cell with the same band-pass share them (a fleet in one process: one copy
            # stays in cache instead of one per receiver); the cell is held so that its id stays its own
            fo = self.frontend.options
            shared_key = (id(self.cell), s0, total, int(n_preroll), fo.bandpass, self.frontend._sos.tobytes())
            shared = _SHARED_EMISSIONS.get(shared_key)
            if shared is not None and shared[0] is self.cell:
                hit = shared[1]
            else:
                E = world.emission(total, s0)
                tail = E[:, n_preroll:]
                gram = tail @ tail.T / float(n)
                ef = np.ascontiguousarray(self.frontend.filter(E)[:, n_preroll:])
                ef.flags.writeable = gram.flags.writeable = False
                hit = (ef, gram)
                if len(_SHARED_EMISSIONS) >= 16:
                    _SHARED_EMISSIONS.pop(next(iter(_SHARED_EMISSIONS)))
                _SHARED_EMISSIONS[shared_key] = (self.cell, hit)
            if len(self._emission_cache) >= 4:
                self._emission_cache.pop(next(iter(self._emission_cache)))
            self._emission_cache[key] = hit
        return hit

    def target_truth(self, k: int) -> dict:
        """``{target: (position_m (3,), R (3, 3))}`` of the moving targets at frame k's time (the time the
        beacons are rendered at), or ``{}`` without targets."""
        t = self.frame_time_s(k)
        out = {}
        for tid, tg in self.targets.items():
            pose = tg.pose(t)
            out[tid] = (np.asarray(pose.position_m, dtype=float), np.asarray(pose.R, dtype=float))
        return out

    def blanked(self, k: int) -> np.ndarray:
        """(K,) bool: the beacons hidden at frame k's time (the ``blank`` intervals: an occlusion)."""
        t = self.frame_time_s(k)
        out = np.zeros(len(self.cell.beacons), dtype=bool)
        for t0, t1, mask in self.blank:
            if t0 <= t < t1:
                out |= mask
        return out

    def imu_batch(self, k: int):
        """The IMU samples of frame k's period (:meth:`lps.world.imu.SimulatedImu.batch`), or None."""
        if self.imu is None:
            return None
        self.imu.start_time_ns = self.start_time_ns      # the acquisition clock (set at start by the service)
        return self.imu.batch(k)

    def frames(self, start: int = 0, count: int | None = None):
        """Iterate ``(raw, truth)`` from frame ``start`` (forever when ``count`` is None)."""
        k = int(start)
        while count is None or k < start + count:
            yield self.frame(k)
            k += 1

    __iter__ = frames

    # --- configuration --------------------------------------------------------------------------
    _KEYS = ("position_m", "rotation_deg", "rotation_rad", "trajectory", "snr_db", "seed", "multipath", "noise",
             "patch_size_m", "reflect_floor", "reflect_ceiling", "led_cone", "transimpedance_v_per_a",
             "noise_density_v_per_sqrt_hz", "intrinsics", "ambient", "room", "frontend", "n_preroll",
             "start_time_ns", "targets", "noise_model", "imu", "blank",
             "attitude")   # attitude: the declared mount, read by the pose stage (lps.config.receiver_attitude)

    @classmethod
    def from_config(cls, receiver_table: dict, cell, receiver_id: str = "rx0", source: str | None = None,
                    room: Room | dict | None = None, targets: dict | None = None) -> SimulatedReceiver:
        """A receiver from its ``[receivers.<id>]`` table (module docstring).

        ``room`` is the scenario's room, used when the receiver's table has none. ``targets`` is the top-level
        ``[targets]`` table, needed when the receiver's table lists ``targets`` (moving beacons).
        """
        where = f"receivers.{receiver_id}"
        if not isinstance(receiver_table, dict):
            raise ConfigError(where, f"must be a table, got {type(receiver_table).__name__}", source)
        d = dict(receiver_table)
        for key in d:
            if key not in cls._KEYS:
                raise ConfigError(f"{where}.{key}", f"unknown key; expected one of {', '.join(cls._KEYS)}", source)
        # pose
        if "trajectory" in d:
            for key in ("position_m", "rotation_deg", "rotation_rad"):
                if key in d:
                    raise ConfigError(f"{where}.{key}", "give either a trajectory or a fixed pose, not both", source)
            trajectory = trajectory_from_dict(d["trajectory"], f"{where}.trajectory", source)
        else:
            if "position_m" not in d:
                raise ConfigError(f"{where}.position_m", "missing: give position_m (and rotation_deg) or a "
                                                        "trajectory table", source)
            static = {"kind": "static", "position_m": d["position_m"]}
            for key in ("rotation_deg", "rotation_rad"):
                if key in d:
                    static[key] = d[key]
            trajectory = trajectory_from_dict(static, where, source)
        # world
        world: dict = {}
        snr = d.get("snr_db", 10.0)
        if isinstance(snr, str):
            if snr.strip().lower() not in ("absolute", "none"):
                raise ConfigError(f"{where}.snr_db", f"must be a number (dB) or \"absolute\", got {snr!r}", source)
            snr = None
        elif isinstance(snr, bool) or not isinstance(snr, (int, float)) or not np.isfinite(snr):
            raise ConfigError(f"{where}.snr_db", f"must be a number (dB) or \"absolute\", got {snr!r}", source)
        world["snr_db"] = None if snr is None else float(snr)
        for key in ("multipath", "noise", "patch_size_m", "reflect_floor", "reflect_ceiling", "led_cone",
                    "transimpedance_v_per_a", "noise_density_v_per_sqrt_hz", "noise_model"):
            if key in d:
                world[key] = d[key]
        if getattr(cell, "site_walls", ()):        # a site's walls (lps.site.model.Site.view)
            world["walls"] = cell.site_walls
        room_table = d.get("room", room)
        if room_table is not None:
            world["room"] = room_table if isinstance(room_table, Room) else Room.from_dict(room_table,
                                                                                            f"{where}.room", source)
        if "ambient" in d:
            world["ambient"] = Ambient.from_dict(d["ambient"], f"{where}.ambient", source)
        try:
            world_options = WorldOptions.from_dict(world, where, source)
        except TypeError as e:
            raise ConfigError(where, str(e), source) from None
        intr = Intrinsics()
        if "intrinsics" in d:
            intr = Intrinsics.from_dict(d["intrinsics"], source, where=f"{where}.intrinsics")
        fe = FrontEndOptions.from_dict(d.get("frontend"), f"{where}.frontend", source)
        seed = d.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{where}.seed", f"must be an integer >= 0, got {seed!r}", source)
        n_pre = d.get("n_preroll", DEFAULT_PREROLL)
        if isinstance(n_pre, bool) or not isinstance(n_pre, int) or n_pre < 0:
            raise ConfigError(f"{where}.n_preroll", f"must be an integer >= 0, got {n_pre!r}", source)
        t0 = d.get("start_time_ns", 0)
        if isinstance(t0, bool) or not isinstance(t0, int):
            raise ConfigError(f"{where}.start_time_ns", f"must be an integer, got {t0!r}", source)
        motion, tg = None, {}
        if "targets" in d:
            wanted = d["targets"]
            if not isinstance(wanted, list) or not all(isinstance(x, str) for x in wanted):
                raise ConfigError(f"{where}.targets", f"must be a list of target ids, got {wanted!r}", source)
            if wanted:
                from lps.centralized.world import beacon_motion, targets_from_config

                table = targets if targets is not None else {}
                missing = [x for x in wanted if x not in table]
                if missing:
                    raise ConfigError(f"{where}.targets", f"no [targets.{missing[0]}] table", source)
                tg = targets_from_config({x: table[x] for x in wanted}, cell, source)
                motion = beacon_motion(cell, tg)
        rx = cls(cell, receiver_id, trajectory, intr, world_options, fe, seed=seed, start_time_ns=t0,
                 n_preroll=n_pre, beacon_motion=motion)
        rx.targets = tg
        if "imu" in d:        # a 6-axis IMU on the receiver (lps.world.imu; issue 18)
            from lps.world.imu import ImuMount, ImuSpec, SimulatedImu

            it = d["imu"]
            if not isinstance(it, dict):
                raise ConfigError(f"{where}.imu", f"must be a table, got {it!r}", source)
            it = dict(it)
            try:
                mount = ImuMount.from_dict(it.pop("mount", None), f"{where}.imu.mount")
                spec = ImuSpec.from_dict(it, f"{where}.imu")
            except ConfigError as e:
                raise ConfigError(e.key, str(e).split(": ", 1)[-1], source) from None
            rx.imu = SimulatedImu(trajectory, receiver_id, rx.frame_period_s, spec, mount, seed=seed,
                                  start_time_ns=t0)
        if "blank" in d:      # beacons hidden over intervals: [{start_s, duration_s, beacons = [ids]}]
            ids = cell.beacon_ids()
            items = d["blank"]
            if not isinstance(items, list):
                raise ConfigError(f"{where}.blank", f"must be a list of tables, got {items!r}", source)
            for j, b in enumerate(items):
                w = f"{where}.blank[{j}]"
                if not isinstance(b, dict) or set(b) - {"start_s", "duration_s", "beacons"} or \
                        not {"start_s", "duration_s"} <= set(b):
                    raise ConfigError(w, "need a table {start_s, duration_s[, beacons]}", source)
                t0_s, dur = float(b["start_s"]), float(b["duration_s"])
                if not (np.isfinite(t0_s) and np.isfinite(dur) and dur > 0):
                    raise ConfigError(w, "start_s must be finite and duration_s > 0", source)
                which = b.get("beacons", ids)
                unknown = [x for x in which if x not in ids]
                if unknown:
                    raise ConfigError(f"{w}.beacons", f"unknown beacons {unknown} (cell: {ids})", source)
                rx.blank.append((t0_s, t0_s + dur, np.array([x in which for x in ids])))
        return rx


def _acquire_many(items) -> list[tuple[AcquiredFrame, Rendered, np.ndarray, np.ndarray]]:
    """The channel-domain frames of ``[(receiver, k), ...]`` (module docstring, "Fast path"); each receiver's
    AGC steps before frame k must be known (``len(rx._steps_before) > k``)."""
    poses, worlds = [], []
    for rx, k in items:
        t = rx.frame_time_s(k)
        poses.append(rx.trajectory.pose(t))
        worlds.append(rx._world_at(t))
    sigs = beacon_signals_many(worlds, [p.position_m for p in poses], [p.R for p in poses])
    for i, (rx, k) in enumerate(items):
        hide = rx.blanked(k) if rx.blank else None
        if hide is not None and hide.any():    # an occlusion: no light (direct or reflected) from these beacons
            import dataclasses

            sig = sigs[i]
            sigs[i] = dataclasses.replace(sig, los_v=np.where(hide[:, None], 0.0, sig.los_v),
                                          reflected_v=np.where(hide[:, None], 0.0, sig.reflected_v),
                                          visible=sig.visible & ~hide)
    rendered, specs, groups = [], [], {}
    for i, ((rx, k), w, sig) in enumerate(zip(items, worlds, sigs)):
        o = w.options
        pre, n = rx.n_preroll, rx._frame_samples()
        ef, gram = rx._filtered_emission(w, rx._start_sample(k), pre, n)
        a = _COMBINE @ sig.total_v.T                                   # (3, K) channel amplitudes
        p_sum = float(a[0] @ gram @ a[0])
        common = o.noise_model in ("sum", "thesis")
        k_sum = {"quadrant": 4.0, "sum": 16.0, "thesis": 1.0}[o.noise_model]
        if not o.noise:
            sigma = 0.0
        elif o.snr_db is not None and p_sum > 0:
            sigma = float(np.sqrt(p_sum / (k_sum * 10.0 ** (o.snr_db / 10.0))))
        else:
            sigma = w.noise_sigma_absolute_v(sig) * (0.5 if common else 1.0)
        snr = (float("-inf") if p_sum <= 0 else float("inf") if sigma <= 0
               else float(10.0 * np.log10(p_sum / (k_sum * sigma**2))))
        rendered.append(Rendered(quadrant_volts=None, signals=sig, sigma_q_v=sigma, snr_db=snr,
                                 signal_power_v2=p_sum, n_preroll=pre, noise_model=o.noise_model))
        amb = o.ambient
        ambient = amb.steady_w_m2 > 0 or (amb.flicker_depth > 0 and amb.dc_w_m2 > 0)
        # the noise rows the channels get, band-passed from their first sample (module docstring):
        # quadrant noise: three float32 rows; common mode: one float64 row (the reference's draws); ambient
        # light (a large DC on v_sum): float64
        m = 0 if sigma <= 0 and not ambient else 3 if sigma > 0 and not common else 1
        dtype = np.float32 if m == 3 and not ambient else np.float64
        spec = (a, ef, sigma, common, ambient, m, dtype, pre, n)
        specs.append(spec)
        if m:
            fe = rx.frontend
            gkey = (fe._sos.tobytes() if fe.options.bandpass else None, pre + n, np.dtype(dtype).str)
            groups.setdefault(gkey, []).append(i)
    noise_rows: list = [None] * len(items)          # (group buffer, first row) per receiver
    for gkey, members in groups.items():
        L, dtype = gkey[1], np.dtype(gkey[2])
        X = np.empty((sum(specs[i][5] for i in members), L), dtype)
        scale = np.ones(X.shape[0], dtype)
        r0 = 0
        for i in members:
            rx, k = items[i]
            a, ef, sigma, common, ambient, m, _dt, pre, n = specs[i]
            x = X[r0:r0 + m]
            if sigma > 0:
                gen = frame_rng(rx.seed, rx.receiver_id, k)
                if common:   # one common sample per step: 4·σ_c on v_sum, nothing on the differences; the
                    # reference path's very draws (one float64 row: cheap, and the same frames)
                    gen.standard_normal(out=x)
                    x *= 4.0 * sigma
                elif not ambient:   # four iid quadrant noises of σ_q: three iid channel noises of 2·σ_q,
                    gen.standard_normal(dtype=np.float32, out=x)    # scaled in float32 by the band-pass kernel
                    scale[r0:r0 + m] = 2.0 * sigma
                else:
                    w32 = gen.standard_normal((3, L), dtype=np.float32)
                    w32 *= np.float32(2.0 * sigma)
                    x[...] = w32
            else:
                x[...] = 0.0
            if ambient:
                w = worlds[i]
                amb = w.options.ambient
                tt = rx.frame_time_s(k) + (np.arange(L) - pre) / w.sample_rate_hz
                i_amb = amb.photocurrent_a(tt, w.area_m2, float(np.mean(w.resp)))
                x[0] += w.options.transimpedance_v_per_a * i_amb              # 4 quadrants x G/4: v_sum only
            noise_rows[i] = (X, r0)
            r0 += m
        fe = items[members[0]][0].frontend
        if gkey[0] is not None:     # one band-pass over every receiver's noise rows (lps.acquisition._sim_kernels)
            _kernels().bandpass_rows(X, scale, fe._sos.astype(dtype), fe._zi.astype(dtype))
        elif np.any(scale != 1):
            X *= scale[:, None]
    out = []
    K = _kernels()
    none32 = np.zeros((0, 1), np.float32)
    for i, (rx, k) in enumerate(items):
        a, ef, sigma, common, ambient, m, dtype, pre, n = specs[i]
        fe = rx.frontend
        if not rx.fixed_gains:
            fe.steps = rx._steps_before[k]
        o = fe.options
        gains = fe.gains.copy()
        codes = np.empty((3, n), np.int16)
        cmax, cmin, clipped = np.empty(3, np.int64), np.empty(3, np.int64), np.empty(3, np.int64)
        noise, off = none32, 0
        if m:
            X, r0 = noise_rows[i]
            noise, off = X[r0:r0 + m], pre
        gcpv = np.asarray(gains, dtype=float) * o.codes_per_volt
        if ef.shape[0] == 4:
            K.adc_frame4(a, ef, noise, off, gcpv, float(o.adc_offset), float(o.adc_full_scale),
                         codes, cmax, cmin, clipped)
        else:
            K.adc_frame(a @ ef, noise, off, gcpv, float(o.adc_offset), float(o.adc_full_scale),
                        codes, cmax, cmin, clipped)
        acq = fe.acquire_digitised(codes, cmax, cmin, clipped)
        if not rx.fixed_gains and len(rx._steps_before) == k + 1:
            rx._steps_before.append(fe.steps.copy())
        out.append((acq, rendered[i], poses[i].position_m, poses[i].R))
    return out


# "numba": the compiled kernels (lps.acquisition._sim_kernels, ~100 MB of RSS for numba and LLVM in the process);
# "numpy": scipy's sosfilt and numpy (the same frames, 0.5 ms more CPU per receiver frame; no numba)
BACKEND = os.environ.get("LPS_SIM_BACKEND", "numba")
if BACKEND not in ("numba", "numpy"):
    raise ConfigError("LPS_SIM_BACKEND", f"expected 'numba' or 'numpy', got {BACKEND!r}")


class _NumpyKernels:
    """The functions of :mod:`lps.acquisition._sim_kernels` in scipy and numpy (the reference; ``LPS_SIM_BACKEND
    = "numpy"``): :meth:`FrontEnd.filter`'s ``sosfilt`` from each row's first-sample steady state, ``A @ BP(E)``,
    :meth:`FrontEnd.digitise`."""

    @staticmethod
    def warm_up() -> float:
        return 0.0

    @staticmethod
    def bandpass_rows(X, scale, sos, zi):
        X *= scale[:, None]
        X[...], _ = signal.sosfilt(sos, X, axis=-1, zi=zi[:, None, :] * X[None, :, 0:1])

    @staticmethod
    def adc_frame(clean, noise, offset, gcpv, adc_offset, full_scale, codes, code_max, code_min, clipped):
        v = np.array(clean, dtype=np.float64)
        m = noise.shape[0]
        if m:
            v[:m] += noise[:, offset:offset + v.shape[1]]
        v *= gcpv[:, None]
        v += adc_offset
        np.rint(v, out=v)
        np.clip(v, 0.0, full_scale, out=v)
        codes[...] = v.astype(np.int16)
        code_max[...], code_min[...] = codes.max(axis=1), codes.min(axis=1)
        clipped[...] = ((codes >= full_scale) | (codes <= 0)).sum(axis=1)

    @classmethod
    def adc_frame4(cls, a, ef, noise, offset, gcpv, adc_offset, full_scale, codes, code_max, code_min, clipped):
        cls.adc_frame(a @ ef, noise, offset, gcpv, adc_offset, full_scale, codes, code_max, code_min, clipped)


def _kernels(backend: str | None = None):
    """The fast path's kernels: :mod:`lps.acquisition._sim_kernels` (imported on first use: numba is not loaded
    by ``import lps.acquisition.sim_source``), or their scipy/numpy reference (``BACKEND``)."""
    if (backend or BACKEND) == "numpy":
        return _NumpyKernels
    from lps.acquisition import _sim_kernels

    return _sim_kernels


def warm_up() -> float:
    """Compile (or load) the fast path's kernels now (:func:`lps.acquisition._sim_kernels.warm_up`); seconds taken."""
    return _kernels().warm_up()


def simulate_frames(items) -> list[tuple[RawFrameData, Truth]]:
    """Frames of many receivers in one call: ``[(receiver, k), ...] -> [(raw, truth), ...]``, the same frames
    as ``receiver.frame(k)`` one by one (a receiver may appear several times; its frames are taken in the
    order given). The line-of-sight areas of all of them go through one ``quadrant_areas`` call and their
    noise through one band-pass (module docstring, "Fast path"); receivers on the reference path, or whose
    AGC must first run through earlier frames, are computed on their own first.
    """
    items = [(rx, int(k)) for rx, k in items]
    for rx, k in items:
        if isinstance(k, bool) or k < 0:
            raise ConfigError("frame_seq", f"must be an integer >= 0, got {k!r}")
    out: list = [None] * len(items)
    batch, seen = [], set()
    for j, (rx, k) in enumerate(items):
        ready = rx.fixed_gains or len(rx._steps_before) > k
        if rx.path != "channels" or not ready or id(rx) in seen:
            out[j] = rx.frame(k)
        else:
            batch.append(j)
            seen.add(id(rx))
    for j, res in zip(batch, _acquire_many([items[j] for j in batch])):
        rx, k = items[j]
        out[j] = rx._finish(k, *res)
    return out


def receivers_from_config(receivers: dict, cell, source: str | None = None,
                          room: Room | dict | None = None, targets: dict | None = None) -> dict[str, SimulatedReceiver]:
    """Every receiver of a ``[receivers]`` table: ``{id: SimulatedReceiver}``."""
    if not isinstance(receivers, dict):
        raise ConfigError("receivers", f"must be a table of receiver tables, got {type(receivers).__name__}", source)
    return {rid: SimulatedReceiver.from_config(table, cell, rid, source, room=room, targets=targets)
            for rid, table in receivers.items()}


def static_receiver(cell, receiver_id: str, position_m, rotation_rad=(0.0, 0.0, 0.0), **kwargs) -> SimulatedReceiver:
    """Shorthand for a receiver at a fixed pose."""
    return SimulatedReceiver(cell, receiver_id, StaticPose(position_m, rotation_rad), **kwargs)
