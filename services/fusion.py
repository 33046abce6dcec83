"""Fusion: the receiver's IR fix and its US fix of the same epoch through the gated Kalman filter of
thesis §6.3.2 (:class:`lps.fusion.kalman.FusionFilter`), published as ``lps.v1.FusedFix`` on
``lps/v1/fusion/<target>/fix``.

Inputs: ``lps/v1/rx/<rx>/fix/<ir_method>`` (the pose service; ``ir_method`` defaults to
``[pose] primary``) and ``lps/v1/rx/<rx>/fix/us`` (the ultrasonic service). A Fix whose status is not
``FIX_OK`` is that input missing for its epoch.

Epochs: the two fixes of one acquisition carry the same ``FrameRef.acq_time_ns`` (one sync starts
both systems; see services/ultrasonic.py), matched within ``tolerance_ms``. An epoch is fused when
both inputs have reported, or ``pair_timeout_s`` after its first input arrived (the partner was lost);
a newer complete epoch flushes the older ones first (each publisher's fixes arrive in order), so the
filter always steps forward in acquisition time. A fix for an epoch already fused is late: dropped
and counted.

Gauges (``lps/v1/status/fusion/<instance>``): ``ir_accepted``, ``ir_rejected``, ``ir_missing``,
``us_*`` alike (the filter's counters), ``resets``, ``reinits``, ``epochs``, ``fused`` (epochs with a
fix), ``unpaired`` (fused without the partner's report), ``late``. An Event (warning) reports every
rejected outlier, reset and re-initialisation.

Configuration ``[fusion]``: ``receiver`` (default: the instance), ``target`` (default: the instance),
``ir_method``, ``pair_timeout_s`` (1.0), ``tolerance_ms`` (5.0), and the filter
(:func:`lps.fusion.experiment.fusion_config_from_dict`: ``preset = "thesis"`` or ``"cv"`` plus
FusionConfig fields, e.g. ``gate = "mahalanobis"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import take
from lps.fusion.experiment import fusion_config_from_dict
from lps.fusion.kalman import FIX_STATUSES, FusionFilter
from lps.msg import pb

_OWN_KEYS = {"receiver", "target", "ir_method", "pair_timeout_s", "tolerance_ms"}
INPUTS = ("ir", "us")


@dataclass
class InputFix:
    """What the filter takes from a Fix: position (3,) and the position covariance (3, 3) or None."""

    position_m: np.ndarray
    covariance: np.ndarray | None
    status: str = "ok"


def input_fix(msg: pb.Fix) -> InputFix | None:
    if msg.status != pb.FIX_OK:
        return None
    p = np.array([msg.position_m.x, msg.position_m.y, msg.position_m.z])
    if not np.all(np.isfinite(p)):
        return None
    cov = None
    if len(msg.covariance) == 36:
        cov = np.asarray(msg.covariance, dtype=float).reshape(6, 6)[:3, :3]
    elif len(msg.covariance) == 9:
        cov = np.asarray(msg.covariance, dtype=float).reshape(3, 3)
    return InputFix(p, cov)


@dataclass
class Epoch:
    acq_time_ns: int
    frame: pb.FrameRef
    first_seen_s: float
    fixes: dict = field(default_factory=dict)     # input -> pb.Fix

    @property
    def complete(self) -> bool:
        return all(n in self.fixes for n in INPUTS)


class FusionService(Service):
    """Fuse a receiver's IR and US fixes of each epoch with the gated Kalman filter (§6.3.2)."""

    name = "fusion"
    tick_period_s = 0.05

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = dict(self.deployment.table("fusion"))
        own = {k: t.pop(k) for k in list(t) if k in _OWN_KEYS}
        self.rx = keys.check_id("fusion.receiver", take(own, "receiver", str, self.instance, where="fusion"))
        self.target = keys.check_id("fusion.target", take(own, "target", str, self.instance, where="fusion"))
        primary = self.deployment.table("pose").get("primary", "ml-level")
        self.ir_method = take(own, "ir_method", str, primary, where="fusion")
        self.pair_timeout_s = take(own, "pair_timeout_s", float, 1.0, where="fusion")
        self.tolerance_ns = round(take(own, "tolerance_ms", float, 5.0, where="fusion") * 1e6)
        self.kf = FusionFilter(fusion_config_from_dict(t))
        self.pending: list[Epoch] = []
        self.last_fused_ns: int | None = None
        self.t0_ns: int | None = None
        self.counts = {"epochs": 0, "fused": 0, "unpaired": 0, "late": 0}
        self.pub = self.publisher(keys.fused(self.target), pb.FusedFix)
        self.subscribe(keys.fix(self.rx, self.ir_method), pb.Fix, lambda m, r: self.on_fix("ir", m))
        self.subscribe(keys.us_fix(self.rx), pb.Fix, lambda m, r: self.on_fix("us", m))
        self._update_gauges()

    # ---- pairing ---------------------------------------------------------------------------------
    def on_fix(self, name: str, msg: pb.Fix) -> None:
        t_ns = int(msg.frame.acq_time_ns)
        if self.last_fused_ns is not None and t_ns <= self.last_fused_ns + self.tolerance_ns:
            self.counts["late"] += 1
            self._update_gauges()
            return
        epoch = next((e for e in self.pending if abs(e.acq_time_ns - t_ns) <= self.tolerance_ns), None)
        if epoch is None:
            epoch = Epoch(t_ns, pb.FrameRef(), time.monotonic())
            epoch.frame.CopyFrom(msg.frame)
            self.pending.append(epoch)
            self.pending.sort(key=lambda e: e.acq_time_ns)
        if name in epoch.fixes:
            self.count_error("duplicate", f"a second {name} fix for the epoch at {t_ns} ns")
            return
        epoch.fixes[name] = msg
        if epoch.complete:
            while self.pending and self.pending[0].acq_time_ns <= epoch.acq_time_ns:
                self.fuse(self.pending.pop(0))

    def tick(self, now_s: float) -> None:
        now = time.monotonic()
        while self.pending and now - self.pending[0].first_seen_s >= self.pair_timeout_s:
            self.fuse(self.pending.pop(0))

    # ---- the filter --------------------------------------------------------------------------------
    def fuse(self, epoch: Epoch) -> None:
        if self.t0_ns is None:
            self.t0_ns = epoch.acq_time_ns
        fixes = {n: input_fix(m) for n, m in epoch.fixes.items()}
        est = self.kf.step((epoch.acq_time_ns - self.t0_ns) * 1e-9, ir_fix=fixes.get("ir"), us_fix=fixes.get("us"))
        self.last_fused_ns = epoch.acq_time_ns
        self.counts["epochs"] += 1
        if not epoch.complete:
            self.counts["unpaired"] += 1
        out = pb.FusedFix(target_id=self.target, reason=est.reason)
        out.frame.CopyFrom(epoch.frame)
        out.inputs_used.extend(est.inputs_used)
        out.inputs_rejected.extend(est.inputs_rejected)
        if est.position_m is not None and est.status in FIX_STATUSES:
            self.counts["fused"] += 1
            out.status = pb.FIX_OK
            # The filter is planar (thesis: X = (x, y)); z and its variance come from the inputs it used.
            zs = [fixes[n] for n in est.inputs_used if fixes.get(n) is not None] or \
                 [f for f in fixes.values() if f is not None]
            z = float(np.mean([f.position_m[2] for f in zs])) if zs else 0.0
            var_z = float(np.mean([f.covariance[2, 2] for f in zs if f.covariance is not None] or [0.0]))
            out.position_m.x, out.position_m.y = (float(v) for v in est.position_m[:2])
            out.position_m.z = z
            cov = np.zeros((3, 3))
            cov[:2, :2] = est.covariance[:2, :2]
            cov[2, 2] = max(var_z, 0.0)
            out.covariance.extend(float(v) for v in cov.ravel())
        else:
            out.status = pb.FIX_NO_FIX
        self.publish(self.pub, out)
        seq = epoch.frame.frame_seq
        if est.inputs_rejected:
            self.event(f"frame {seq}: rejected the {' and '.join(est.inputs_rejected)} fix as an outlier "
                       f"({est.status}: {est.reason})", pb.EVENT_WARNING)
        if est.status in ("reset", "reinit"):
            self.event(f"frame {seq}: filter {est.status}: {est.reason}", pb.EVENT_WARNING)
        self._update_gauges()

    def _update_gauges(self) -> None:
        for name, c in self.kf.counters.items():
            for k, v in c.items():
                self.gauges[f"{name}_{k}"] = float(v)
        self.gauges.update({k: float(v) for k, v in self.counts.items()})
        self.gauges["resets"] = float(self.kf.resets)
        self.gauges["reinits"] = float(self.kf.reinits)
        self.gauges["pending"] = float(len(self.pending))


def main(argv=None) -> int:
    return service_main(FusionService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
