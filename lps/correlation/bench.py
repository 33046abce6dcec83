"""``lps bench``: per-stage timings of the receiver processing for the thesis' default frame.

The frame: LS-1151 codes, M = 10 samples per carrier period, 4 beacons shifted by 10 samples,
3 channels of ``CellConfig.frame_samples`` samples (``lps.beacons.cell.default_cell``), simulated by
``lps.acquisition.sim_source.SimulatedReceiver`` (SNR 10 dB, no multipath) or, without it, built
here from the cell's emission. Stages, each the median over ``--frames`` frames:

* ``correlation`` — ``CorrelationBank.correlate`` with the bank's own choice of path (both paths
  are also timed: ``correlation_direct``, ``correlation_fft``);
* ``peaks`` — ``lps.correlation.peaks.detect``;
* ``image_points`` — the linear model (``lps.image_points``; Eq. 4.39 from ``lps.qada.geometry``
  while that module has no estimator yet);
* ``pose`` — ``lps.pose.solve(..., method="ippe")`` when available;
* ``fleet_stages`` — the correlation and image-point stages as their services run them, CPU per receiver
  frame on ``deploy/fleet.toml``'s traffic (``lps.correlation.stage_bench``).

``per_frame_ms`` is the median of the per-frame sum correlation + peaks + image points.
``baseline_ms`` is the plain approach measured in the same run: ``scipy.signal.correlate(channel,
waveform, mode="full")`` (method "auto") of each of the 3 channels with each of the 4 waveforms;
``speedup = baseline_ms / per_frame_ms``. The pipeline, the two correlation paths and the baseline
each run in their own pass over the same frames (a pass never starts with caches the previous
stage flushed). Everything runs on one thread: OMP/OpenBLAS/MKL thread
counts are set to 1 before numpy is imported when that is still possible, else at run time with
threadpoolctl (if installed) or by calling the loaded OpenBLAS/MKL's ``set_num_threads`` through
ctypes (restored afterwards); scipy.fft uses ``workers=1``. The JSON's ``threads`` says which.
"""

from __future__ import annotations

import os
import sys

if "numpy" not in sys.modules:  # only effective before numpy loads its BLAS
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse
import contextlib
import json
import time

import numpy as np
import scipy.signal

from lps.correlation.bank import CorrelationBank
from lps.correlation.peaks import detect
from lps.errors import ConfigError, LpsError

__all__ = ["main", "run"]


@contextlib.contextmanager
def _blas_one_thread():
    """Set every loaded OpenBLAS/MKL to one thread (ctypes), restoring the count afterwards."""
    from lps.correlation.bank import blas_thread_setters

    restore = []
    for setter, getter in blas_thread_setters():
        before = int(getter()) if getter is not None else None
        setter(1)
        restore.append((setter, before))
    try:
        yield bool(restore)
    finally:
        for setter, before in restore:
            if before:
                setter(before)


def _thread_limit():
    """A context limiting BLAS/OpenMP pools to one thread, and how it was done."""
    try:
        from threadpoolctl import threadpool_limits

        return threadpool_limits(1), "threadpoolctl"
    except ImportError:
        pass
    if all(os.environ.get(v) == "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")):
        return contextlib.nullcontext(), "env"
    return _blas_one_thread(), "ctypes"


def _frames(cell, n_frames: int, seed: int):
    """(volts (3, n) float32, saturated (3,)) per frame, and where they came from."""
    try:
        from lps.acquisition.sim_source import SimulatedReceiver
        from lps.world.trajectory import StaticPose
    except ImportError:
        SimulatedReceiver = None
    if SimulatedReceiver is not None:
        rx = SimulatedReceiver(cell, "bench", StaticPose([1.1, 0.9, 0.0], [0.0, 0.0, 0.3]),
                               world={"multipath": False}, seed=seed)
        out = []
        for k in range(n_frames):
            raw, _ = rx.frame(k)
            out.append((raw.volts(), np.asarray(raw.saturated, dtype=bool)))
        return out, "SimulatedReceiver"
    from lps.beacons.emission import cell_emission

    rng = np.random.default_rng(seed)
    em = cell_emission(cell, cell.frame_samples)
    amp = np.array([1.0, 0.8, 0.6, 0.9]) * 1e-2
    p = np.array([[0.3, -0.2], [0.25, 0.3], [-0.3, 0.3], [-0.2, -0.25]])
    clean = np.stack([amp @ em, (amp * p[:, 0]) @ em, (amp * p[:, 1]) @ em])
    sigma = np.sqrt(np.mean(clean[0] ** 2) / 10.0)          # SNR 10 dB on v_sum
    return [((clean + sigma * rng.standard_normal(clean.shape)).astype(np.float32), np.zeros(3, bool))
            for _ in range(n_frames)], "synthetic"


def _image_points_fn(intr):
    """Linear image-point estimator (p (N, 2), cov (N, 2, 2)) -> estimate, and its name."""
    try:
        from lps.image_points import estimate_image_points
    except ImportError:
        estimate_image_points = None
    if estimate_image_points is not None:
        def run_linear(p, cov):
            return estimate_image_points(p, intr, model="linear", cov_p=cov)

        return run_linear, "lps.image_points.estimate_image_points(model='linear')"
    from lps.qada.geometry import image_point_from_spot_centre, linear_gain_mm

    g = linear_gain_mm(intr.side_mm, 0.0)

    def run_eq_4_39(p, cov):
        return image_point_from_spot_centre(-g * p, intr)

    return run_eq_4_39, "lps.qada.geometry (Eq. 4.39)"


def _median_ms(times) -> float:
    return float(np.median(np.asarray(times)) * 1e3)


def run(n_frames: int = 50, seed: int = 0) -> dict:
    """Time every stage on ``n_frames`` frames; the dict ``lps bench --json`` prints."""
    if n_frames < 1:
        raise ConfigError("frames", f"must be >= 1, got {n_frames}")
    from lps.beacons.cell import default_cell
    from lps.qada.geometry import Intrinsics

    cell = default_cell()
    waveforms = cell.waveforms()
    ids = cell.beacon_ids()
    frames, source = _frames(cell, n_frames, seed)
    intr = Intrinsics()
    image_points, ip_impl = _image_points_fn(intr)
    try:
        from lps.pose import solve
    except ImportError:
        solve = None
    beacons_m = cell.beacon_positions_m()

    limit, how = _thread_limit()
    with limit as pinned:
        if how == "ctypes" and not pinned:
            how = "none"
        t0 = time.perf_counter()
        bank = CorrelationBank(waveforms, cell.frame_samples, expected_lags=cell.expected_lags())
        setup_ms = (time.perf_counter() - t0) * 1e3
        for volts, _ in frames[:3]:   # warm-up: caches, FFT plans, lazy imports
            bank.correlate(volts, "direct"), bank.correlate(volts, "fft")
        st = {k: [] for k in ("correlation", "peaks", "image_points", "pose", "correlation_direct",
                              "correlation_fft", "baseline")}
        per_frame, n_detected, ip_errors, pose_in = [], [], [], []
        for volts, sat in frames:
            t = time.perf_counter()
            res = bank.correlate(volts)
            t1 = time.perf_counter()
            peaks = detect(res, ids, saturated=sat)
            t2 = time.perf_counter()
            p = np.array([[pk.p_x, pk.p_y] if pk.detected else [np.nan, np.nan] for pk in peaks])
            cov = np.array([[[pk.sigma_p_x**2 if pk.detected else 0.0, pk.cov_p_xy],
                             [pk.cov_p_xy, pk.sigma_p_y**2 if pk.detected else 0.0]] for pk in peaks])
            try:
                u = image_points(p, cov)
            except (LpsError, ValueError) as exc:  # report, don't kill the benchmark
                ip_errors.append(f"{type(exc).__name__}: {exc}")
                u = None
            t3 = time.perf_counter()
            st["correlation"].append(t1 - t)
            st["peaks"].append(t2 - t1)
            st["image_points"].append(t3 - t2)
            per_frame.append(t3 - t)
            n_detected.append(sum(pk.detected for pk in peaks))
            if solve is not None and u is not None:
                if hasattr(u, "u_mm"):   # lps.image_points.ImagePointEstimate: NaN rows = missing
                    uu = np.where(np.asarray(u.valid, bool)[:, None], np.asarray(u.u_mm, float), np.nan)
                else:
                    uu = np.asarray(u, dtype=float)
                if uu.shape == (len(ids), 2):
                    t = time.perf_counter()
                    solve(beacons_m, uu, intr.h_ap_mm, method="ippe")
                    st["pose"].append(time.perf_counter() - t)
                    cc = np.asarray(getattr(u, "cov_mm2", np.broadcast_to(np.eye(2) * 1e-6, (len(ids), 2, 2))), float)
                    ok = np.all(np.isfinite(uu), axis=1) & np.all(np.isfinite(cc.reshape(len(ids), -1)), axis=1)
                    pose_in.append((uu, np.where(ok[:, None, None], cc, np.eye(2) * 1e-6)))
        # Each comparison in its own pass over the frames, so no stage runs with caches another
        # one has just flushed (the baseline's transforms are megabytes).
        for meth in ("direct", "fft"):
            for volts, _ in frames:
                t = time.perf_counter()
                bank.correlate(volts, meth)
                st[f"correlation_{meth}"].append(time.perf_counter() - t)
        for volts, _ in frames:
            t = time.perf_counter()
            for c in range(3):
                for k in range(waveforms.shape[0]):
                    scipy.signal.correlate(volts[c], waveforms[k], mode="full")
            st["baseline"].append(time.perf_counter() - t)

        pose_ms = _pose_timings(beacons_m, intr.h_ap_mm, pose_in) if solve is not None and pose_in else {}

    stages = {k: _median_ms(st[k]) for k in ("correlation", "peaks", "image_points", "pose") if st[k]}
    per_frame_ms = _median_ms(per_frame)
    baseline_ms = _median_ms(st["baseline"])
    out = {
        "per_frame_ms": per_frame_ms,
        "baseline_ms": baseline_ms,
        "speedup": baseline_ms / per_frame_ms,
        "stages": stages,
        "n_frames": int(n_frames),
        "frame_source": source,
        "n_samples": int(cell.frame_samples),
        "waveform_samples": int(waveforms.shape[1]),
        "n_beacons": int(waveforms.shape[0]),
        "method": bank.method,
        "lags_searched": int(bank.lags.size),
        "lag_range": [int(bank.lags[0]), int(bank.lags[-1])],
        "correlation_direct_ms": _median_ms(st["correlation_direct"]),
        "correlation_fft_ms": _median_ms(st["correlation_fft"]),
        "bank_setup_ms": setup_ms,
        "image_points_impl": ip_impl,
        "pose_method": "ippe" if st["pose"] else None,
        "pose_ms_per_frame": pose_ms,
        "detected_median": float(np.median(n_detected)),
        "threads": how,
    }
    if ip_errors:
        out["image_points_error"] = ip_errors[0]
    # the simulator's and the recorder's costs (lps.acquisition.sim_bench, lps.recording.bench), same run
    from lps.acquisition.sim_bench import simulator_costs
    from lps.correlation.stage_bench import stage_costs
    from lps.recording.bench import recorder_costs

    with _thread_limit()[0]:
        out.update(simulator_costs(n_frames, seed=seed))
        out["recorder_us_per_message"] = recorder_costs(max(50, 10 * n_frames), seed=seed)
        out["fleet_stages"] = stage_costs(n_ticks=max(2, n_frames // 2))   # deploy/fleet.toml's traffic
    return out


def _pose_timings(beacons_m, h_ap_mm: float, frames: list) -> dict:
    """Mean CPU ms per frame of every pose method on the bench's image points (median of 3 passes)."""
    from lps.pose import solve, solve_batch

    P = np.array([f[0] for f in frames])
    C = np.array([f[1] for f in frames])
    out = {}
    runs = [(m, lambda m=m: [solve(beacons_m, P[i], h_ap_mm, method=m, sigma_mm=C[i]) for i in range(len(P))])
            for m in ("aoa", "ippe", "epnp", "sqpnp", "rpnp")]
    runs += [("ml-level", lambda: [solve(beacons_m, P[i], h_ap_mm, "ml", C[i], constraints={"level": True})
                                   for i in range(len(P))]),
             ("ml", lambda: [solve(beacons_m, P[i], h_ap_mm, "ml", C[i]) for i in range(len(P))])]
    for cov in ("honest", "laplace"):
        runs += [(f"ml-level batch ({cov})", lambda cov=cov: solve_batch(beacons_m, P, h_ap_mm, "ml", C,
                                                                         {"level": True}, covariance=cov)),
                 (f"ml batch ({cov})", lambda cov=cov: solve_batch(beacons_m, P, h_ap_mm, "ml", C, covariance=cov))]
    def default_six(batched: bool):
        # the default deployment's six methods on every frame, as PoseStage runs them: one frame memo
        # (lps.pose.memo) shares the closed forms and likelihood analyses between them; batched: their
        # refinements solved together in passes (lps.pose.batch, PoseStage.process_many)
        from lps.pose import memo
        from lps.pose.batch import solve_frames
        from lps.pose.tracking import PoseTracker

        trk = {lv: PoseTracker(h_ap_mm, level=lv) for lv in (False, True)}
        prior: dict = {}
        for i in range(len(P)):
            m: dict = {}
            fns = {m_ + str(cons): (lambda m_=m_, cons=cons, pr=prior.get(m_ + str(cons)):
                                    solve(beacons_m, P[i], h_ap_mm, m_, C[i], prior=pr, constraints=cons))
                   for m_, cons in (("aoa", None), ("ml", {"level": True}), ("ml", None), ("ippe", None))}
            if batched:
                res = solve_frames([(m, fns)])[0]
            else:
                with memo.use(m):
                    res = {k: fn() for k, fn in fns.items()}
            for k, r in res.items():
                if r.has_pose:
                    prior[k] = r
            with memo.use(m):
                for lv in (False, True):
                    trk[lv].update(0.05 * i, beacons_m, P[i], C[i])

    runs.append(("default six (memo)", lambda: default_six(False)))
    runs.append(("default six (batched)", lambda: default_six(True)))
    from lps.pose import fast, warm_up

    warm_up()   # the compiled kernels' first call (a service pays it at start, lps.pose.warm_up)
    ref = {}
    for backend, res in (("numba", out), ("numpy", ref)):
        # the compiled kernels (lps.pose._kernels) and their numpy reference (lps.pose.fast, backend="numpy")
        fast.BACKEND = backend
        try:
            for name, fn in runs:
                ts = []
                for _ in range(3):   # CPU time of this process: what a pose process spends, whatever else runs
                    t = time.process_time()
                    fn()
                    ts.append((time.process_time() - t) / len(P))
                res[name] = float(np.median(ts) * 1e3)
        finally:
            fast.BACKEND = "numba"
    out["numpy reference"] = ref
    return out


def _text(r: dict) -> str:
    lines = [(f"lps bench: {r['n_beacons']} beacons, {r['waveform_samples']}-sample waveforms, "
              f"{r['n_samples']}-sample frames ({r['frame_source']}), median of {r['n_frames']} frames, "
              f"threads pinned: {r['threads']}"),
             (f"  correlation path: {r['method']} over {r['lags_searched']} lags {r['lag_range']} "
              f"(direct {r['correlation_direct_ms']:.3f} ms, fft {r['correlation_fft_ms']:.3f} ms)")]
    for name, ms in r["stages"].items():
        lines.append(f"  {name:<13} {ms:8.3f} ms")
    lines.append(f"  per frame     {r['per_frame_ms']:8.3f} ms  (correlation + peaks + image points)")
    lines.append(f"  baseline      {r['baseline_ms']:8.3f} ms  (scipy.signal.correlate, 3 channels x "
                 f"{r['n_beacons']} waveforms, mode='full')")
    lines.append(f"  speedup       {r['speedup']:8.1f} x")
    if "simulator_ms" in r:
        lines.append(f"  simulator     {r['simulator_ms']:8.3f} ms per receiver frame  (batch of "
                     f"{r['simulator_batch_receivers']}: {r['simulator_batch_ms']:.3f} ms; reference path "
                     f"{r['simulator_reference_ms']:.3f} ms)"
                     + (f"; with first reflections {r['simulator_multipath_ms']:.3f} ms" if "simulator_multipath_ms" in r
                        else ""))
        rc = r["recorder_us_per_message"]
        lines.append(f"  recorder      {rc['fix']:8.1f} us per Fix, {rc['raw_frame']:.1f} us per raw frame "
                     f"({rc['raw_frame_every_10']:.1f} us at raw_frames = \"every:10\")")
    if "fleet_stages" in r:
        fs = r["fleet_stages"]
        parts = ", ".join(f"{k} {v:.3f}" for k, v in fs["correlation_parts_ms"].items())
        lines.append(f"  fleet stages  correlation {fs['correlation_ms']:.3f} ms, image points {fs['image_points_ms']:.3f} ms "
                     f"CPU per receiver frame (deploy/fleet.toml, {fs['stage_bench_receivers']} receivers, batches of "
                     f"{fs['stage_bench_batch']}; correlation: {parts})")
    if r.get("pose_ms_per_frame"):
        lines.append("  pose, CPU ms per frame (with the image points' covariances; 'batch': lps.pose.solve_batch"
                     " over all frames at once):")
        ref = r["pose_ms_per_frame"].get("numpy reference", {})
        lines.append(f"    {'':<24} {'compiled':>11} {'numpy ref':>11} {'ratio':>6}")
        for name, ms in r["pose_ms_per_frame"].items():
            if name == "numpy reference":
                continue
            rm = ref.get(name)
            tail = f" {rm:8.3f} ms {rm / ms:6.1f}" if rm else ""
            lines.append(f"    {name:<24} {ms:8.3f} ms{tail}")
    if "image_points_error" in r:
        lines.append(f"  note: image points failed: {r['image_points_error']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lps bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--frames", type=int, default=50, help="frames to take the medians over (default 50)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed of the simulated frames")
    args = ap.parse_args(argv)
    result = run(args.frames, args.seed)
    print(json.dumps(result, indent=2) if args.json else _text(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
