"""Message-level stages of the receiver chain: raw frame → peaks → image points → fixes.

Each stage wraps a pure core (``lps.correlation``, ``lps.image_points``, ``lps.pose``) and turns
one bus message into the next one. The services call them on live messages; ``lps reprocess``
chains them over a recording; the evaluation runs them in Monte Carlo trials. One implementation,
three uses — so a recording reprocessed offline gives the fixes the live services gave.
Nothing here knows zenoh.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np

from lps.acquisition.frame import RawFrameData
from lps.beacons.cell import CellConfig
from lps.msg import pb

_STATUS = {"ok": pb.FIX_OK, "no_fix": pb.FIX_NO_FIX, "ambiguous": pb.FIX_AMBIGUOUS, "invalid": pb.FIX_INVALID}


def copy_frame(dst: pb.FrameRef, src: pb.FrameRef) -> None:
    dst.receiver_id, dst.frame_seq, dst.acq_time_ns = src.receiver_id, src.frame_seq, src.acq_time_ns


class CorrelationStage:
    """RawFrame → CorrelationPeaks (thesis §4.1, Eqs. 4.3-4.4).

    ``mai="joint"`` (default, every code family): the beacons' amplitudes are estimated jointly over their
    detected lags, cancelling the multiple-access interference (``lps.correlation.peaks``); ``"none"``: the
    thesis' single-code reading. The joint model needs the receiver's band-pass: ``frontend`` (a
    ``FrontEndOptions`` or its TOML table; default the nominal 2-75 kHz band-pass at the cell's sample rate).
    Other keywords go to ``lps.correlation.detect`` (``ratio``, ``lobe_halfwidth``, thresholds).
    """

    def __init__(self, cell: CellConfig, search_halfwidth: int | None = None, mai: str = "joint", frontend=None,
                 **detect_kwargs):
        from lps.acquisition.frontend import FrontEndOptions, bandpass_sos
        from lps.correlation import CorrelationBank
        from lps.correlation.peaks import check_mai

        self.cell = cell
        self.mai = check_mai(mai)
        self.detect_kwargs = dict(detect_kwargs, mai=self.mai)
        if frontend is None or isinstance(frontend, dict):
            frontend = FrontEndOptions.from_dict({"sample_rate_hz": float(cell.carrier.sample_rate_hz),
                                                  **(frontend or {})})
        sos = (bandpass_sos(frontend.low_hz, frontend.high_hz, frontend.sample_rate_hz, frontend.filter_order)
               if frontend.bandpass else None)
        self.bank = CorrelationBank(cell.waveforms(), cell.frame_samples, expected_lags=cell.expected_lags(),
                                    search_halfwidth=search_halfwidth, template_sos=sos)
        if self.mai == "joint":
            self.bank.crosstalk()          # built now (~50 ms), not at the first frame
        self.last_ms = 0.0

    def process(self, msg: pb.RawFrame):
        """Return (CorrelationPeaks, CorrelationResult, list of BeaconPeakData)."""
        return self.process_many([msg])[0]

    def process_many(self, msgs) -> list:
        """``process`` of many raw frames (any receivers of this cell), correlated in one pass
        (``CorrelationBank.correlate_many``: the same numbers as frame by frame)."""
        from lps.correlation.clipping import clip_excess_bound
        from lps.correlation.peaks import detect_many

        frames = [RawFrameData.from_proto(msg) for msg in msgs]
        t0 = time.perf_counter()
        n = self.cell.frame_samples
        if all(frame.samples.dtype.kind in "iu" for frame in frames):   # ADC codes: volts made in the bank's buffer
            # (a short frame still correlates, zero padded; its peaks say how good it is)
            results = self.bank.correlate_codes(
                [frame.samples for frame in frames], [frame.adc_offset for frame in frames],
                [np.float32(frame.codes_per_volt) * np.asarray(frame.gains, dtype=np.float32) for frame in frames])
        else:
            volts = []
            for frame in frames:
                v = frame.volts()
                if v.shape[1] < n:
                    v = np.pad(v, ((0, 0), (0, n - v.shape[1])))
                elif v.shape[1] > n:
                    v = v[:, :n]
                volts.append(v)
            results = self.bank.correlate_many(volts)
        ids, lags = self.cell.beacon_ids(), self.cell.expected_lags()
        sats = [frame.saturation() for frame in frames]
        clips = [clip_excess_bound(frame)[0] if sat.any() else None   # a few clipped samples need not cost the
                 for frame, sat in zip(frames, sats)]                  # beacons (lps.correlation.clipping)
        all_peaks = detect_many(results, ids, expected_lags=lags, saturated=sats, clip_excess_v=clips,
                                **self.detect_kwargs)
        out = []
        for msg, result, peaks in zip(msgs, results, all_peaks):
            pk = pb.CorrelationPeaks(cell_version=self.cell.version)
            copy_frame(pk.frame, msg.frame)
            for p in peaks:
                pk.peaks.append(p.to_proto())
            out.append((pk, result, peaks))
        self.last_ms = (time.perf_counter() - t0) * 1e3 / max(len(msgs), 1)
        return out


_IP_CODES = {"": pb.IMAGE_POINT_USED, "not_detected": pb.IMAGE_POINT_NOT_DETECTED, "saturated": pb.IMAGE_POINT_SATURATED,
             "outside_fov": pb.IMAGE_POINT_OUTSIDE_FOV, "ratio_out_of_range": pb.IMAGE_POINT_RATIO_OUT_OF_RANGE,
             "not_converged": pb.IMAGE_POINT_NOT_CONVERGED, "not_finite": pb.IMAGE_POINT_NOT_FINITE}


class ImagePointStage:
    """CorrelationPeaks → ImagePoints (thesis §4.2: Eq. 4.39 or the non-linear estimate of §4.2.1).

    Every point says whether it is used and why not (``ImagePoint.code``, and ``reason`` starting with
    the code): ``not_detected``, ``saturated`` (a clipped channel), or the field-of-view gate of
    ``lps.image_points`` (``outside_fov``, ``ratio_out_of_range``, ...). ``gate_alpha`` sets that gate's
    ``k`` (``lps.image_points.gate_k``).
    """

    def __init__(self, intrinsics, model: str = "auto", calibration_method: str = "nominal",
                 gate_alpha: float | None = None):
        from lps.image_points import GATE_ALPHA, gate_k

        self.intr = intrinsics
        self.model = model
        self.intr_msg = intrinsics.to_proto()
        self.calibration_method = calibration_method
        self.gate_alpha = GATE_ALPHA if gate_alpha is None else float(gate_alpha)
        gate_k(self.gate_alpha)            # a bad value fails here, naming the key

    @property
    def nonlinear(self) -> bool:
        """True when this stage may solve the non-linear model (section 4.2.1) and so needs ratio tables
        (``auto`` falls back to it per point outside the linear region)."""
        from lps.image_points import nonlinear_fallback

        return nonlinear_fallback(self.intr, self.model)

    def warm(self) -> None:
        """Build the ratio tables now (~1-2 s), not at the first frame that needs them."""
        if self.nonlinear:
            from lps.qada.geometry import ratio_tables

            ratio_tables(self.intr.side_mm, self.intr.radius_mm, delta_rad=self.intr.delta_rad)

    def process(self, msg: pb.CorrelationPeaks) -> pb.ImagePoints:
        return self.process_many([msg])[0]

    def process_many(self, msgs) -> list[pb.ImagePoints]:
        """``process`` of many messages (frames of any receivers with these intrinsics) with one
        ``estimate_image_points`` call over all their points: the estimate is per point, so the output
        is the one of ``process`` message by message."""
        from lps.image_points import estimate_image_points

        outs, rows = [], []
        for msg in msgs:
            out = pb.ImagePoints(cell_version=msg.cell_version, model=self.model)
            copy_frame(out.frame, msg.frame)
            out.intrinsics.CopyFrom(self.intr_msg)
            outs.append(out)
            rows.extend((pk.p_x, pk.p_y, pk.sigma_p_x, pk.sigma_p_y, pk.cov_p_xy, pk.detected, pk.noise_dof)
                        for pk in msg.peaks)
        if not rows:
            return outs
        a = np.array(rows, dtype=float)
        p = a[:, 0:2]
        cov_p = np.empty((a.shape[0], 2, 2))
        cov_p[:, 0, 0], cov_p[:, 0, 1], cov_p[:, 1, 0], cov_p[:, 1, 1] = a[:, 2] ** 2, a[:, 4], a[:, 4], a[:, 3] ** 2
        detected = (a[:, 5] != 0.0) & np.all(np.isfinite(p), axis=1)
        # the ratio covariance rests on the frame's own noise estimate (noise_dof degrees of freedom)
        from lps.pose.uncertainty import noise_estimate_factor

        cov_p *= noise_estimate_factor(a[:, 6])[:, None, None]
        est = estimate_image_points(np.where(detected[:, None], p, 0.0), self.intr, model=self.model,
                                    cov_p=np.where(detected[:, None, None], cov_p, 0.0), gate_alpha=self.gate_alpha)
        model = getattr(est, "model", self.model)
        u, cov = est.u_mm.tolist(), est.cov_mm2.tolist()
        i = 0
        for msg, out in zip(msgs, outs):
            if not msg.peaks:
                continue
            out.model = model
            for pk in msg.peaks:
                ip = out.points.add(beacon_id=pk.beacon_id, p_x=pk.p_x, p_y=pk.p_y)
                if detected[i]:
                    ip.sigma_p_x, ip.sigma_p_y = math.sqrt(max(cov_p[i, 0, 0], 0.0)), math.sqrt(max(cov_p[i, 1, 1], 0.0))
                    ip.noise_dof = pk.noise_dof      # the level test's limit (lps.pose._result.level_test)
                if not detected[i]:
                    code = "saturated" if pk.saturated and "saturated" in pk.reason else "not_detected"
                    ip.valid, ip.reason = False, f"{code}: {pk.reason or 'non-finite ratio'}"
                elif not est.valid[i]:
                    code = est.codes[i]
                    ip.valid, ip.reason = False, est.reasons[i]
                else:
                    code = ""
                    ip.valid, ip.model = True, est.models[i]
                    ip.x_mm, ip.y_mm = u[i]
                    (cxx, cxy), (_, cyy) = cov[i]
                    ip.cov_xx_mm2, ip.cov_xy_mm2, ip.cov_yy_mm2 = cxx, cxy, cyy
                ip.code = _IP_CODES.get(code, pb.IMAGE_POINT_CODE_UNSPECIFIED)
                i += 1
        return outs


def _visibility(msg: pb.ImagePoints, ids, h_ap_mm: float):
    """:func:`lps.pose.visibility.from_image_points` of a frame, None without usable intrinsics or rows."""
    from lps.errors import LpsError
    from lps.pose.visibility import from_image_points
    from lps.qada.geometry import Intrinsics

    i = msg.intrinsics
    if not any(not q.valid and q.sigma_p_x > 0 for q in msg.points) or i.side_mm <= 0 or i.radius_mm <= 0:
        return None
    try:
        intr = Intrinsics(h_ap_mm=float(h_ap_mm), side_mm=i.side_mm, x_c_mm=i.x_c_mm, y_c_mm=i.y_c_mm,
                          lam=i.lam or 1.0, delta_rad=i.delta_rad, radius_mm=i.radius_mm)
        return from_image_points(msg, ids, intr)
    except LpsError:
        return None


@dataclass
class MethodFix:
    method: str
    fix: pb.Fix
    result: object          # lps.pose.PoseResult


def fix_to_proto(result, method: str, msg: pb.Fix | None = None) -> pb.Fix:
    msg = msg or pb.Fix()
    msg.method = method
    msg.status = _STATUS[result.status]
    msg.reason = result.reason or ""
    if result.position_m is not None:
        msg.position_m.x, msg.position_m.y, msg.position_m.z = map(float, result.position_m)
        msg.rotation_rad.x, msg.rotation_rad.y, msg.rotation_rad.z = map(float, result.rotation_rad)
        if result.covariance is not None:
            msg.covariance.extend(float(v) for v in np.asarray(result.covariance).ravel())
        msg.residual_rms_mm = float(result.residual_rms_mm or 0.0)
        if result.status == "ambiguous":
            for c in result.alternatives or []:
                a = msg.alternatives.add(residual_rms_mm=float(c.residual_rms_mm))
                a.position_m.x, a.position_m.y, a.position_m.z = map(float, c.position_m)
                a.rotation_rad.x, a.rotation_rad.y, a.rotation_rad.z = map(float, c.rotation_rad)
    return msg


# Constrained variants of the pose methods, by name: the thesis' robot case is a level receiver
# (alpha = beta = 0), for which the 6-DoF solution from four coplanar beacons is ill-conditioned.
METHOD_VARIANTS = {
    "ml-level": ("ml", {"level": True}),
}
# Tracking: an EKF over the pose updated directly from the image points (lps.pose.tracking).
TRACKERS = ("track", "track-level")     # track-level: alpha = beta = 0 held (the thesis' robot case)
# IMU-aided tracking (lps.pose.imu_tracker, issue 18): needs the receiver's lps.v1.ImuSamples (PoseStage.add_imu)
IMU_TRACKERS = ("track-imu",)
# A tracker's update solves its frame's ML fix (lps.pose.tracking): the method of the same stage that solves
# it too (same points, noise, constraints) shares it (PoseStage.share_frame_fix, lps.pose.memo.shared_frame_fix)
FRAME_FIX_OF = {"track": ("ml", ("ml", None)), "track-level": ("ml-level", ("ml", {"level": True}))}
# The order a frame's methods are solved in, cheapest first (each fix is published when final, issue 15):
# the others as listed, then track-level (~6 ms a frame, lps.launcher.pose_replay), then track (~11 ms)
SOLVE_LAST = {"track-level": 1, "track": 2}


def method_spec(name: str) -> tuple[str, dict | None]:
    """(solver method, constraints) of a method name such as ``ippe`` or ``ml-level``."""
    from lps.pose import METHODS

    if name in METHOD_VARIANTS:
        return METHOD_VARIANTS[name]
    if name in TRACKERS or name in IMU_TRACKERS:
        return name, None
    if name in METHODS:
        return name, None
    from lps.errors import ConfigError

    raise ConfigError("pose.methods", f"unknown method {name!r} (known: "
                      f"{', '.join((*METHODS, *METHOD_VARIANTS, *TRACKERS, *IMU_TRACKERS))})")


@dataclass
class _Failed:
    exc: Exception


class PoseStage:
    """ImagePoints → one Fix per method (thesis §4.3). A method's last good fix is its prior.

    ``attitude``: the receiver's declared attitude (``[receivers.<id>] attitude``, a scenario's ``[receiver]
    attitude``; :data:`lps.pose._result.ATTITUDES`): "level" (default) or "free", on which the level methods
    (``aoa``, ``ml-level``, ``track-level``) answer ``no_fix`` "level method on a receiver not declared level
    (attitude = free)" (issue 14). The points' ``ImagePoint.noise_dof`` goes to the level test.
    """

    def __init__(self, cell: CellConfig, methods=("ippe", "ml"), h_ap_mm: float | None = None,
                 tracker_options: dict | None = None, attitude: str = "level"):
        from lps.pose._result import check_attitude

        self.attitude = check_attitude(attitude, "attitude")
        self.cell = cell
        self.tracker_options = dict(tracker_options or {})   # e.g. {"max_coast_s": 1.0}
        self._last_seq: int | None = None
        self.source_restarts = 0
        self.methods = list(methods)
        self.specs = {m: method_spec(m) for m in self.methods}
        self.h_ap_override = h_ap_mm
        self.priors: dict[str, object] = {}
        self.trackers: dict[str, object] = {}

    def warm_up(self, n_frames: int = 2) -> int:
        """Run a throwaway copy of this stage on ``n_frames`` synthetic frames; returns its ``ok`` fixes.

        A process's first frame pays every first call of the methods (lazy imports, OpenCV, scipy, the
        numba dispatchers' type resolution, the trackers' start): ~1.5 s in a fresh process, which
        queued and dropped the first real frames. The frames are the ideal image points (plus 1 µm of
        seeded noise) of up to six of the cell's beacons from a level receiver 2.5 m below their
        centroid; this stage's own state (priors, trackers) is untouched.
        """
        from lps.conventions import project
        from lps.qada.geometry import Intrinsics

        stage = PoseStage(self.cell, self.methods, self.h_ap_override, self.tracker_options, self.attitude)
        ids = self.cell.beacon_ids()[:6]
        b = self.cell.beacon_positions_m()[:len(ids)]
        h = float(self.h_ap_override or Intrinsics().h_ap_mm)
        t = np.array([b[:, 0].mean(), b[:, 1].mean(), b[:, 2].min() - 2.5])
        rng = np.random.default_rng(0)
        made = 0
        for k in range(int(n_frames)):
            pts = project(b, t + [0.01 * k, 0.0, 0.0], np.eye(3), h) + 1e-3 * rng.standard_normal((len(ids), 2))
            msg = pb.ImagePoints(model="linear")
            msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = "warm-up", k, k * 500_000_000
            msg.intrinsics.h_ap_mm = h
            for bid, (x, y) in zip(ids, pts):
                if np.isfinite(x) and np.isfinite(y):
                    msg.points.add(beacon_id=bid, x_mm=float(x), y_mm=float(y), cov_xx_mm2=1e-6, cov_yy_mm2=1e-6,
                                   valid=True, code=pb.IMAGE_POINT_USED, model="linear")
            made += sum(f.fix.status == pb.FIX_OK for f in stage.process(msg))
        return made

    def set_cell(self, cell: CellConfig) -> None:
        self.cell = cell
        self.priors.clear()
        for m in [m for m in self.trackers if m not in IMU_TRACKERS]:
            del self.trackers[m]
        for trk in self.imu_trackers():
            trk.reset()

    def imu_trackers(self) -> list:
        """The IMU-aided trackers of the methods, created on first use (they buffer samples before a frame)."""
        from lps.pose.imu_tracker import ImuTracker

        out = []
        for m in self.methods:
            if m in IMU_TRACKERS:
                if m not in self.trackers:
                    opts = {k: v for k, v in self.tracker_options.items()   # the options both trackers share
                            if k in ("max_coast_s", "restart_after", "max_rejected_updates")}
                    self.trackers[m] = ImuTracker(self.h_ap_override or 2.6, **opts)
                out.append(self.trackers[m])
        return out

    def add_imu(self, msg: pb.ImuSamples) -> None:
        """Buffer a receiver's IMU samples (``lps.v1.ImuSamples``) for the IMU-aided methods; a malformed
        message raises ``LpsError`` naming it."""
        from lps.world.imu import batch_from_proto

        trackers = self.imu_trackers()
        if trackers:
            batch = batch_from_proto(msg)
            for trk in trackers:
                trk.add_imu(batch)

    def process(self, msg: pb.ImagePoints, on_fix=None) -> list[MethodFix]:
        return PoseStage.process_many([(self, msg)], on_fix=None if on_fix is None else (lambda _i, mf: on_fix(mf)))[0]

    @staticmethod
    def process_many(items, errors: str = "raise", on_fix=None) -> list:
        """:meth:`process` of (stage, ImagePoints) pairs: the frames of different stages (receivers) share
        the batched refinements of every method (lps.pose.batch); a stage's own frames go in order.
        ``errors="return"``: a frame whose processing raises gets the exception in its place (the others
        are unaffected). ``on_fix(item index, MethodFix)``: called with each method's fix as soon as it is
        final (issue 15: aoa and ml-level of a round first, then each frame's other methods in turn), once
        per method and frame; the lists returned hold the same MethodFix objects."""
        from lps.pose import memo
        from lps.pose.batch import solve_frames

        if errors == "return":
            def guard(fn, *a):
                try:
                    return fn(*a)
                except Exception as exc:        # the caller counts and reports it
                    return _Failed(exc)
        else:
            def guard(fn, *a):
                return fn(*a)

        rounds: list[list[int]] = []
        seen: dict[int, int] = {}
        for i, (st, _) in enumerate(items):
            r = seen.get(id(st), 0)
            seen[id(st)] = r + 1
            if r == len(rounds):
                rounds.append([])
            rounds[r].append(i)
        out: list = [None] * len(items)
        for idx in rounds:
            jobs = {i: guard(items[i][0]._begin, items[i][1], None if on_fix is None else
                             (lambda mf, i=i: on_fix(i, mf))) for i in idx}
            for i, j in jobs.items():
                if isinstance(j, _Failed):
                    out[i] = j.exc
            ok = [i for i in idx if not isinstance(jobs[i], _Failed)]
            pre = PoseStage._level_batch(items, jobs, ok, errors) if PoseStage.level_batch else {}
            for i, got in pre.items():
                for m in (m for m in items[i][0].methods if m in got):
                    jobs[i]["memo"][(memo.RESULT_TAG, m)] = got[m]      # for the trackers (FRAME_FIX_OF)
                    if on_fix is not None:                               # the cheapest fixes out first
                        items[i][0]._done(items[i][1], jobs[i], m, got[m])
            res = guard(solve_frames, [(jobs[i]["memo"], jobs[i]["fns"]) for i in ok])
            if isinstance(res, _Failed):   # find the frame that raises: each alone
                res = [guard(solve_frames, [(jobs[i]["memo"], jobs[i]["fns"])]) for i in ok]
                res = [r if isinstance(r, _Failed) else r[0] for r in res]
            for i, r in zip(ok, res):
                if i in pre and not isinstance(r, _Failed):
                    r = {**r, **pre[i]}
                r = r if isinstance(r, _Failed) else guard(items[i][0]._finish, items[i][1], jobs[i], r)
                out[i] = r.exc if isinstance(r, _Failed) else r
        return out

    # aoa and ml-level of every frame of a round solved together (lps.pose.batch.solve_level_frames); False:
    # each frame's lps.pose.solve (the reference, the same answers)
    level_batch = True

    level_batch_failures = 0     # batches whose vectorised solve raised (errors="return": solved frame by frame)

    share_frame_fix = True     # trackers take the frame's ml / ml-level fix (FRAME_FIX_OF); False: solve their own

    def _frame_fix(self, m: str, h_ap: float, trk, results=None):
        """The frame's fix that tracker ``m`` may share (FRAME_FIX_OF), from ``results`` or the frame memo."""
        from lps.pose import memo

        partner = FRAME_FIX_OF.get(m)
        if (not self.share_frame_fix or partner is None or self.specs.get(partner[0]) != partner[1]
                or trk is None or trk.h_ap_mm != float(h_ap)):
            return None
        return results.get(partner[0]) if results is not None else memo.result_of(partner[0])

    @staticmethod
    def _level_batch(items, jobs, idx, errors: str = "raise") -> dict:
        """aoa / ml-level of the frames ``idx`` of a round, vectorised: {item index: {method: result}}; the
        methods taken are removed from the jobs' closures (the rest, and the frames the batch leaves to
        lps.pose.solve, run as before). With ``errors="return"`` a batch that raises is counted
        (``level_batch_failures``) and its frames go through lps.pose.solve one by one."""
        from lps.pose.batch import solve_level_frames

        groups: dict = {}
        for i in idx:
            st, job = items[i][0], jobs[i]
            if ("ml-level" not in job["fns"] or st.specs.get("ml-level") != ("ml", {"level": True})
                    or st.attitude != "level"):     # (not declared level: solve() answers no_fix at once)
                continue
            key = (float(job["h_ap"]), job["beacons"].shape, job["beacons"].tobytes())
            groups.setdefault(key, []).append(i)
        out: dict = {}
        for (h, _, _), g in groups.items():
            aoa = all("aoa" in jobs[i]["fns"] and items[i][0].specs.get("aoa") == ("aoa", None) for i in g)
            try:
                ml, ao = solve_level_frames(jobs[g[0]]["beacons"], np.array([jobs[i]["pts"] for i in g]), h,
                                            np.array([jobs[i]["cov"] for i in g]),
                                            [items[i][0].priors.get("ml-level") for i in g],
                                            [items[i][0].priors.get("aoa") for i in g], aoa=aoa,
                                            visibility=[jobs[i].get("vis") for i in g],
                                            noise_dof=np.array([jobs[i]["nu"] for i in g]))
            except Exception:     # noqa: BLE001 - the frames go through lps.pose.solve, which reports
                if errors != "return":
                    raise
                PoseStage.level_batch_failures += 1
                continue
            for i, rm, ra in zip(g, ml, ao):
                got = {m: r for m, r in (("ml-level", rm), ("aoa", ra)) if r is not None}
                for m in got:
                    del jobs[i]["fns"][m]
                if got:
                    out[i] = got
        return out

    def _done(self, msg: pb.ImagePoints, job: dict, m: str, result) -> MethodFix:
        """Method ``m``'s MethodFix of this frame (made once; its prior kept), handed to the job's ``on_fix``."""
        mf = job["done"].get(m)
        if mf is None:
            fix = fix_to_proto(result, m)
            copy_frame(fix.frame, msg.frame)
            if result.used is not None:
                fix.beacons_used.extend(b for b, u in zip(job["ids"], result.used) if u)
            if result.status in ("ok", "ambiguous"):
                self.priors[m] = result
            mf = job["done"][m] = MethodFix(m, fix, result)
            if job["on_fix"] is not None:
                job["on_fix"](mf)
        return mf

    def _begin(self, msg: pb.ImagePoints, on_fix=None) -> dict:
        from lps.pose import memo, solve

        ids = self.cell.beacon_ids()
        index = {b: i for i, b in enumerate(ids)}
        pts = np.full((len(ids), 2), np.nan)
        cov = np.tile(np.eye(2) * 1e-6, (len(ids), 1, 1))
        nu = np.zeros(len(ids))      # the noise estimate's degrees of freedom per point (0: unknown)
        for ip in msg.points:
            i = index.get(ip.beacon_id)
            if i is None or not ip.valid:
                continue
            pts[i] = (ip.x_mm, ip.y_mm)
            nu[i] = ip.noise_dof
            cxx, cxy, cyy = ip.cov_xx_mm2, ip.cov_xy_mm2, ip.cov_yy_mm2
            # finite, positive definite (the 2 x 2 determinant written out: no array per point)
            if math.isfinite(cxx) and math.isfinite(cxy) and math.isfinite(cyy) and cxx > 0 and cxx * cyy - cxy * cxy > 0:
                cov[i] = ((cxx, cxy), (cxy, cyy))
        h_ap = self.h_ap_override or msg.intrinsics.h_ap_mm or 2.6
        beacons = self.cell.beacon_positions_m()
        seq = int(msg.frame.frame_seq)
        if self._last_seq is not None and seq < self._last_seq:
            # the source restarted (its frame counter went back): old tracks and priors are not this run's
            self.source_restarts += 1
            self.priors.clear()
            for trk in self.trackers.values():
                trk.reset()
        self._last_seq = seq
        vis = _visibility(msg, ids, h_ap)    # what the gated-out beacons say (lps.pose.visibility)
        fns = {}
        job = dict(memo={}, fns=fns, ids=ids, pts=pts, cov=cov, h_ap=h_ap, beacons=beacons, done={}, on_fix=on_fix,
                   vis=vis, nu=nu)
        att = self.attitude

        def final(m, r):     # a method's final answer (not a collect pass' provisional one) goes out now
            if on_fix is not None and not memo.collecting():
                self._done(msg, job, m, r[1] if m in TRACKERS else r)
            return r

        for m in sorted(self.methods, key=lambda m: SOLVE_LAST.get(m, 0)):
            solver, constraints = self.specs[m]
            if solver not in TRACKERS and solver not in IMU_TRACKERS:
                fns[m] = (lambda solver=solver, constraints=constraints, prior=self.priors.get(m), m=m:
                          final(m, memo.store_result(m, solve(beacons, pts, h_ap, method=solver, sigma_mm=cov,
                                                              prior=prior, constraints=constraints,
                                                              visibility=vis, attitude=att, noise_dof=nu))))
            elif m in TRACKERS and m in self.trackers:
                # a tracker's update solves an ml fix near its pose (its process noise, its start; track's honest
                # widening): run it on a copy in the batched passes, from the second (its refinement joins the
                # others), and keep the copy that finished — the tracker's state after exactly one update
                def update_copy(m=m, t_s=msg.frame.acq_time_ns * 1e-9):
                    trk = copy.deepcopy(self.trackers[m])
                    return final(m, (trk, trk.update(t_s, beacons, pts, cov, frame_fix=self._frame_fix(m, h_ap, trk),
                                                     noise_dof=nu)))

                update_copy.first_pass = 2
                fns[m] = update_copy
        # the methods of this frame share its closed forms and likelihood analyses (lps.pose.memo)
        return job

    def _finish(self, msg: pb.ImagePoints, job: dict, results: dict) -> list[MethodFix]:
        from lps.pose import memo

        ids, pts, cov, h_ap, beacons = (job[k] for k in ("ids", "pts", "cov", "h_ap", "beacons"))
        out = []
        with memo.use(job["memo"]):
            for m in sorted(self.methods, key=lambda m: SOLVE_LAST.get(m, 0)):     # cheapest first
                solver, constraints = self.specs[m]
                if solver in IMU_TRACKERS:
                    self.imu_trackers()
                    trk = self.trackers[m]
                    trk.h_ap_mm = float(h_ap)
                    result = trk.update(int(msg.frame.acq_time_ns), beacons, pts, cov)
                elif solver in TRACKERS and m in results:
                    self.trackers[m], result = results[m]
                elif solver in TRACKERS:
                    from lps.pose.tracking import PoseTracker

                    trk = self.trackers.get(m)
                    if trk is None:
                        trk = self.trackers[m] = PoseTracker(h_ap, level=(m == "track-level"), attitude=self.attitude,
                                                             **self.tracker_options)
                    result = trk.update(msg.frame.acq_time_ns * 1e-9, beacons, pts, cov,
                                        frame_fix=self._frame_fix(m, h_ap, trk, results), noise_dof=job["nu"])
                else:
                    result = results[m]
                out.append(self._done(msg, job, m, result))
        return sorted(out, key=lambda mf: self.methods.index(mf.method))
