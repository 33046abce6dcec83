"""Parallel Monte Carlo over a scenario: simulated frames through the receiver chain the services run.

One trial = one frame of :class:`lps.acquisition.sim_source.SimulatedReceiver` at a static pose, turned
into a ``lps.v1.RawFrame`` (``RawFrameData.to_proto``) and passed through the same stages as the services
(:class:`lps.pipeline.CorrelationStage` → :class:`~lps.pipeline.ImagePointStage` →
:class:`~lps.pipeline.PoseStage`). Trials are independent: the pose stage's priors and trackers are cleared
before each trial (a prior is tracking, not Monte Carlo), so a tracking method (``track``, ``track-level``)
answers each trial from that frame alone: its initialisation, the ``ml`` fix of the frame.

Reproducibility. The noise of trial k at (variant v, point p, rotation r) is frame k of a receiver whose
seed is ``SeedSequence([seed, v, p, r])``; the beacon error of ``[estimator] beacon_sigma_m`` comes from
``default_rng([seed, v, p, r, k, 7])``; a ratio copy (``[estimator] ratio`` lists) uses its base variant's
``v``, so both readings see the same frames. Results are assembled by index, so they do not depend on
``--jobs`` or on how trials are split into tasks.

Gains (``receiver.agc``). ``"settled"`` (default): the front end's gains are fixed per (point, rotation)
where its AGC (§3.1.2, Fig. 3.8) settles — the step whose peak code is 85 % of the ADC half range,
measured on a separate noisy calibration frame — so every trial is an independent frame acquired with
settled gains. The AGC itself needs about ten frames to climb from step 0 and then creeps up by one
step per frame until a frame clips (:mod:`lps.acquisition.frontend`); running it inside a Monte Carlo
would make trials depend on each other and throw away the clipped ones. ``"run"``: the AGC runs frame
after frame from step 0, as in the device (its first frames are poor: that is what it measures).

Workers are spawned processes (``concurrent.futures.ProcessPoolExecutor`` with the spawn context), each
builds its stages once per variant; BLAS is limited to one thread per worker.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context

import numpy as np

from lps.evaluation.scenario import Scenario

__all__ = ["AGC_HEADROOM", "STATUS_CODES", "RunResult", "run_scenario", "run_tasks", "trial_tasks"]

STATUS_CODES = {"ok": 0, "no_fix": 1, "ambiguous": 2, "invalid": 3}
AGC_HEADROOM = 0.85      # settled peak as a fraction of the ADC half range (inside the AGC's top range)
CHUNK_TRIALS = 25        # trials per task


@dataclass
class RunResult:
    """Everything a run produced, indexed [variant, point, rotation, trial(, method)].

    ``estimates`` (V, P, Rr, T, M, 6): x, y, z (m), alpha, beta, gamma (rad); NaN where there is no pose.
    ``position_cov`` (V, P, Rr, T, M, 3, 3): the 3 x 3 position block of each fix's own covariance (m^2);
    NaN where the fix has no pose or carries no covariance. ``truth`` (V, P, Rr, T, 6); ``status`` (V, P, Rr, T, M) int8 of ``STATUS_CODES``; ``messages`` a list of
    (variant, point, rotation, trial, truth_bytes, [fix_bytes per method]) for the MCAP.
    """

    scenario: Scenario
    seed: int
    trials: int
    jobs: int
    estimates: np.ndarray
    truth: np.ndarray
    status: np.ndarray
    messages: list = field(default_factory=list)
    wall_time_s: float = 0.0
    position_cov: np.ndarray | None = None

    @property
    def has_pose(self) -> np.ndarray:
        return (self.status == STATUS_CODES["ok"]) | (self.status == STATUS_CODES["ambiguous"])


def trial_tasks(scn: Scenario, trials: int) -> list[tuple[int, int, int, int, int]]:
    """(variant, point, rotation, first trial, end trial) tasks; a running AGC keeps a point's trials together."""
    chunk = trials if scn.receiver.agc == "run" else CHUNK_TRIALS
    out = []
    for v in range(len(scn.variants)):
        for p in range(len(scn.points)):
            for r in range(len(scn.rotations_deg)):
                for t0 in range(0, trials, chunk):
                    out.append((v, p, r, t0, min(trials, t0 + chunk)))
    return out


def receiver_seed(seed: int, v: int, p: int, r: int) -> int:
    """Seed of the simulated receiver of (variant, point, rotation)."""
    return int(np.random.SeedSequence([int(seed), v, p, r]).generate_state(1, np.uint64)[0] >> np.uint64(1))


# --- worker side ------------------------------------------------------------------------------------
_STATE: dict = {}


def _init_worker(scn: Scenario, seed: int) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001 - OpenCV is only used by some pose methods
        pass
    _STATE.clear()
    _STATE.update(scn=scn, seed=int(seed), stages={})


def _stages(v: int):
    st = _STATE["stages"].get(v)
    if st is None:
        from lps.pipeline import CorrelationStage, ImagePointStage, PoseStage

        scn: Scenario = _STATE["scn"]
        cell = scn.variants[v].cell
        intr_est = scn.receiver.estimator_intrinsics
        ratio = scn.variants[v].ratio or scn.ratio
        st = (CorrelationStage(cell, ratio=ratio, mai=scn.variants[v].mai or scn.mai), ImagePointStage(intr_est, scn.receiver.image_model),
              PoseStage(cell, scn.methods, h_ap_mm=intr_est.h_ap_mm, attitude=scn.receiver.attitude))
        _STATE["stages"][v] = st
    return st


def _world_options(scn: Scenario, variant=None) -> dict:
    snr = variant.snr_db if variant is not None and variant.snr_db is not None else scn.receiver.snr_db
    w = {"snr_db": snr, "multipath": scn.receiver.multipath,
         "noise_model": (variant.noise_model if variant is not None else None) or scn.receiver.noise_model}
    if scn.receiver.room is not None:
        w["room"] = scn.receiver.room
    if scn.receiver.patch_size_m is not None:
        w["patch_size_m"] = scn.receiver.patch_size_m
    return w


def settled_gains(rx, seed: int) -> tuple[float, float, float]:
    """Gains where the AGC settles for this receiver's pose, rounded down to a potentiometer step.

    The AGC's top range keeps the peak code between 75 % and 100 % of the ADC half range; we put the
    frame's expected peak — the noise-free peak plus 5.5 noise standard deviations (after the band-pass),
    from a calibration frame with its own noise stream — at ``AGC_HEADROOM`` = 85 % of it, so that a trial
    clips with a probability below 1e-3 instead of the AGC's limit cycle.
    """
    from lps.acquisition.frontend import combine_quadrants

    fe = rx.frontend      # its band-pass and gain law only (stateless: filter, gain_of_step, step_of_gain)
    pose = rx.trajectory.pose(0.0)
    kw = dict(n_preroll=rx.n_preroll, rng=np.random.default_rng([int(seed), 0xCA11B]))
    noisy = rx.world.render(pose.position_m, pose.R, rx.cell.frame_samples, **kw)
    clean = rx.world.render(pose.position_m, pose.R, rx.cell.frame_samples, noise=False, **kw)
    y = fe.filter(combine_quadrants(noisy.quadrant_volts))[:, rx.n_preroll:]
    y0 = fe.filter(combine_quadrants(clean.quadrant_volts))[:, rx.n_preroll:]
    peak = np.abs(y0).max(axis=1) + 5.5 * (y - y0).std(axis=1)
    o = fe.options
    half = min(o.adc_full_scale - o.adc_offset, o.adc_offset)
    gains = []
    for pk in peak:
        g = o.gain_max if pk <= 0 else AGC_HEADROOM * half / (o.codes_per_volt * pk)
        g = min(max(g, o.gain_min), o.gain_max)
        gains.append(float(fe.gain_of_step(fe.step_of_gain(g))))
    return tuple(gains)


def _perturbed_cell(cell, index: int, delta_m: np.ndarray):
    beacons = list(cell.beacons)
    b = beacons[index]
    beacons[index] = dataclasses.replace(b, position_m=np.asarray(b.position_m, dtype=float) + delta_m)
    return dataclasses.replace(cell, beacons=beacons, codes=cell.codes)


def _run_task(task):
    """Run trials [t0, t1) of (variant, point, rotation); returns arrays and message bytes."""
    from lps.acquisition.sim_source import SimulatedReceiver, truth_to_proto
    from lps.world.trajectory import StaticPose

    v, p, r, t0, t1 = task
    scn: Scenario = _STATE["scn"]
    seed = _STATE["seed"]
    corr, ips, pose_stage = _stages(v)
    variant = scn.variants[v]
    rot_rad = tuple(math.radians(a) for a in scn.rotations_deg[r])
    traj = StaticPose(scn.points[p].position_m, rot_rad)
    sv = v if variant.seed_of is None else variant.seed_of   # a ratio copy sees its base variant's frames
    rseed = receiver_seed(seed, sv, p, r)
    rid = "rx"
    frontend = dict(scn.receiver.frontend)
    rx = SimulatedReceiver(variant.cell, rid, traj, scn.receiver.intrinsics, world=_world_options(scn, variant),
                           frontend=frontend, seed=rseed)
    if scn.receiver.agc == "settled" and "fixed_gains" not in frontend:
        frontend["fixed_gains"] = list(settled_gains(rx, rseed))
        rx = SimulatedReceiver(variant.cell, rid, traj, scn.receiver.intrinsics, world=_world_options(scn, variant),
                               frontend=frontend, seed=rseed)
    M = len(scn.methods)
    n = t1 - t0
    est = np.full((n, M, 6), np.nan)
    pcov = np.full((n, M, 3, 3), np.nan)
    status = np.full((n, M), STATUS_CODES["invalid"], dtype=np.int8)
    truth = np.zeros((n, 6))
    msgs = []
    for j, k in enumerate(range(t0, t1)):
        raw, tr = rx.frame(k)
        peaks_msg, _, _ = corr.process(raw.to_proto())
        ip_msg = ips.process(peaks_msg)
        if scn.beacon_sigma_m > 0:
            rng = np.random.default_rng([int(seed), sv, p, r, k, 7])
            pose_stage.set_cell(_perturbed_cell(variant.cell, scn.beacon_index,
                                                scn.beacon_sigma_m * rng.standard_normal(3)))
        else:
            pose_stage.priors.clear()
        pose_stage.trackers.clear()      # no track carried from one trial into the next (module doc)
        fixes = pose_stage.process(ip_msg)
        truth[j, :3], truth[j, 3:] = tr.position_m, tr.rotation_rad
        fix_bytes = []
        for m, f in enumerate(fixes):
            res = f.result
            status[j, m] = STATUS_CODES.get(res.status, STATUS_CODES["invalid"])
            if res.position_m is not None and res.status in ("ok", "ambiguous"):
                est[j, m, :3] = res.position_m
                est[j, m, 3:] = res.rotation_rad
                if res.covariance is not None:
                    pcov[j, m] = np.asarray(res.covariance, dtype=float)[:3, :3]
            fix_bytes.append(f.fix.SerializeToString())
        msgs.append((v, p, r, k, truth_to_proto(tr).SerializeToString(), fix_bytes))
    if scn.beacon_sigma_m > 0:
        pose_stage.set_cell(variant.cell)
    return task, est, status, truth, msgs, pcov


# --- parent side ------------------------------------------------------------------------------------
def run_tasks(tasks, work, store, jobs: int = 1, init=None, initargs: tuple = (), state: dict | None = None) -> None:
    """Run ``work(task)`` for every task and pass each result to ``store`` (the one parallel runner of the
    Monte Carlo, centralized and calibration kinds).

    ``jobs == 1``: in this process, in order, after ``init(*initargs)``; ``state`` (the worker module's state
    dict that ``init`` fills) is restored afterwards, so a run inside a worker or a test leaves it as it was.
    ``jobs > 1``: ``jobs`` spawned worker processes, each initialised once with ``init(*initargs)``, BLAS and
    OpenCV limited to one thread each; results arrive in completion order, so ``store`` must assemble them by
    the task's index (that is what makes every kind's results independent of ``jobs``).
    """
    if jobs == 1:
        saved = dict(state) if state is not None else None
        if init is not None:
            init(*initargs)
        try:
            for t in tasks:
                store(work(t))
        finally:
            if state is not None:
                state.clear()
                state.update(saved)
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")     # inherited by the spawned workers
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=init,
                             initargs=initargs) as pool:
        for fut in as_completed([pool.submit(work, t) for t in tasks]):
            store(fut.result())


class Progress:
    """Trials done, elapsed time and an ETA on stderr, drawn by tqdm.

    The bar shows at once (``0/N``). The ETA is ``?`` until two tasks have finished, then the remaining
    trials at the rate measured since the first one finished: the first task carries the one-off set-up
    (worker start, OpenCV, ratio tables), which extrapolated over the run gave ETAs of many times the run.
    On a terminal the bar redraws at most every 0.3 s; otherwise (logs, CI) one line at the start and at
    every further tenth of the trials. ``clock`` is for tests.
    """

    def __init__(self, total: int, label: str, stream=None, enabled: bool = True, clock=time.monotonic):
        from tqdm import tqdm

        self.total, self.label, self.done = max(1, total), label, 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.clock = clock
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.last_decile = -1
        self.first: tuple[float, int] | None = None     # (time, trials done) when the first task finished
        self.bar = tqdm(total=self.total, desc=label, unit="trial", file=self.stream if self.tty else _NullStream(),
                        disable=not enabled, mininterval=0.3, dynamic_ncols=True, leave=True,
                        bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} trials [{elapsed}{postfix}]")
        self.bar.set_postfix_str("ETA ?", refresh=self.tty)
        self._line()

    def eta_s(self) -> float | None:
        """Seconds left at the rate since the first finished task (None before a second one)."""
        if self.first is None or self.done <= self.first[1]:
            return None
        t0, n0 = self.first
        rate = (self.done - n0) / max(self.clock() - t0, 1e-9)
        return (self.total - self.done) / rate

    def update(self, n: int) -> None:
        self.done += n
        if self.first is None:
            self.first = (self.clock(), self.done)
        if not self.enabled:
            return
        eta = self.eta_s()
        self.bar.set_postfix_str("ETA ?" if eta is None else f"ETA {eta:.0f} s", refresh=False)
        self.bar.update(n)
        self._line()

    def _line(self) -> None:
        if self.enabled and not self.tty and int(10 * self.done / self.total) > self.last_decile:
            self.last_decile = int(10 * self.done / self.total)
            self.stream.write(str(self.bar) + "\n")
            self.stream.flush()

    def close(self) -> None:
        self.bar.close()


class _NullStream:
    """Where tqdm draws when the stream is not a terminal (Progress writes whole lines itself)."""

    def write(self, _text: str) -> None:
        pass

    def flush(self) -> None:
        pass


def run_scenario(scn: Scenario, trials: int | None = None, seed: int | None = None, jobs: int = 1,
                 progress: bool = True, keep_messages: bool = True) -> RunResult:
    """Run every trial of a Monte Carlo scenario (module docstring); results do not depend on ``jobs``."""
    from lps.errors import ConfigError

    if scn.kind != "montecarlo":
        raise ConfigError("scenario.kind", f"run_scenario runs 'montecarlo' scenarios, got {scn.kind!r}")
    trials = int(trials or scn.trials)
    seed = int(scn.seed if seed is None else seed)
    if trials < 1:
        raise ConfigError("--trials", f"must be >= 1, got {trials}")
    if jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {jobs}")
    V, P, Rr, M = len(scn.variants), len(scn.points), len(scn.rotations_deg), len(scn.methods)
    est = np.full((V, P, Rr, trials, M, 6), np.nan)
    pcov = np.full((V, P, Rr, trials, M, 3, 3), np.nan)
    status = np.full((V, P, Rr, trials, M), STATUS_CODES["invalid"], dtype=np.int8)
    truth = np.zeros((V, P, Rr, trials, 6))
    messages = []
    tasks = trial_tasks(scn, trials)
    bar = Progress(V * P * Rr * trials, scn.name, enabled=progress)
    t_start = time.perf_counter()

    def store(out):
        (v, p, r, t0, t1), e, s, tr, msgs, pc = out
        est[v, p, r, t0:t1], status[v, p, r, t0:t1], truth[v, p, r, t0:t1] = e, s, tr
        pcov[v, p, r, t0:t1] = pc
        if keep_messages:
            messages.extend(msgs)
        bar.update(t1 - t0)

    run_tasks(tasks, _run_task, store, jobs, _init_worker, (scn, seed), _STATE)
    bar.close()
    messages.sort(key=lambda m: m[:4])
    return RunResult(scenario=scn, seed=seed, trials=trials, jobs=jobs, estimates=est, truth=truth, status=status,
                     messages=messages, wall_time_s=time.perf_counter() - t_start, position_cov=pcov)
