"""Ultrasonic LPS (simulated, thesis §6.3.1): one process per receiver, publishing ``lps.v1.Fix``
with method ``"us"`` on ``lps/v1/rx/<rx>/fix/us`` once per sync period.

Each epoch simulates the ULPS (:mod:`lps.fusion.ultrasonic`: Kasami-255 beacons at the room's corners,
8-bit MEMS microphone, matched filter) at the receiver's true position on its trajectory (the
``[receivers.<rx>]`` table: a fixed ``position_m`` or a ``trajectory``, e.g. ``kind = "robot"``), and
trilaterates (:func:`lps.fusion.experiment.ultrasonic_fix`, with the integrity check).

Staying in step with the optical acquisition
---------------------------------------------
In the thesis one IR sync burst starts both the IR and the US emissions and acquisitions (§6.3.1), so
epoch k of both systems is one instant. Here both simulators derive the receiver's position from
``(acq_time - start)`` on the same trajectory, with frame k at ``start + k * period``:

* ``time_base = "acquisition"`` (the default when the deployment runs a simulated ``acquisition``
  for this receiver): the service listens to that receiver's ``GroundTruth`` and takes the
  acquisition's start from it, ``start = acq_time_ns - round(frame_seq * period * 1e9)``; its epoch k
  then has exactly the acquisition's ``frame_seq`` and ``acq_time_ns`` (the same integers), so the
  fusion pairs IR and US fixes by ``FrameRef.acq_time_ns``. Until the first truth arrives it publishes
  nothing; when the acquisition restarts (a new start) it re-locks and says so in an Event.
* ``time_base = "own"`` (no optical acquisition for this receiver): its own start, and it also
  publishes the ``GroundTruth`` of every epoch.

The period is the cell's frame period (``[cell.sync] period_s``, 0.5 s; one repetition when
``back_to_back``). Epoch k is published once the wall clock passes ``acq_time + latency_s`` (the
12.24 ms emission plus the flight time). Running late by more than ``max_catch_up`` epochs skips to
the present (counted).

Configuration ``[ultrasonic]``: ``time_base`` ("auto" | "acquisition" | "own"), ``known_z``
(trilaterate at the trajectory's height), ``max_residual_m`` (integrity check, default 0.05 m),
``latency_s`` (0.03), ``max_catch_up`` (4), and the ULPS keys of
:func:`lps.fusion.experiment.us_system_from_dict` (``seed``, ``room_size_m``, ``beacons_m``, ``snr_db``,
``temperature_c``, ``blockage_probability``, ...).
"""

from __future__ import annotations

import time

import numpy as np

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import take
from lps.conventions import euler_from_rotation
from lps.errors import ConfigError
from lps.fusion.experiment import ultrasonic_fix, us_system_from_dict
from lps.msg import pb
from lps.world.trajectory import trajectory_from_dict

_OWN_KEYS = {"time_base", "known_z", "max_residual_m", "latency_s", "max_catch_up"}
TIME_BASES = ("auto", "acquisition", "own")


def frame_period_s(deployment) -> float:
    """The optical acquisition's frame period from the deployment's ``[cell]`` (0.5 s by default)."""
    table = deployment.table("cell")
    if not table:
        from lps import constants as K

        return float(K.SYNC_PERIOD_S)
    cell = CellConfig.from_dict(table, source=str(deployment.path))
    if cell.sync.back_to_back:
        return cell.repetition_samples / float(cell.carrier.sample_rate_hz)
    return float(cell.sync.period_s)


def receiver_trajectory(deployment, rx: str):
    """The receiver's true trajectory from ``[receivers.<rx>]`` (``trajectory`` or a fixed pose)."""
    where = f"receivers.{rx}"
    receivers = deployment.table("receivers")
    if rx not in receivers:
        raise ConfigError(where, "no such receiver in the deployment (the ULPS needs its trajectory)")
    d = receivers[rx]
    if "trajectory" in d:
        return trajectory_from_dict(d["trajectory"], f"{where}.trajectory", str(deployment.path))
    if "position_m" not in d:
        raise ConfigError(f"{where}.position_m", "missing: give position_m or a trajectory table")
    static = {"kind": "static", "position_m": d["position_m"]}
    for key in ("rotation_deg", "rotation_rad"):
        if key in d:
            static[key] = d[key]
    return trajectory_from_dict(static, where, str(deployment.path))


def fix_message(fix, rx: str, k: int, acq_time_ns: int) -> pb.Fix:
    """A trilateration result as ``lps.v1.Fix`` (method "us"; covariance 6x6 with the position block
    only: the ULPS estimates no rotation, its rows are zero)."""
    msg = pb.Fix(method="us", reason=fix.reason or "", target_id=rx)
    msg.frame.receiver_id, msg.frame.frame_seq, msg.frame.acq_time_ns = rx, int(k), int(acq_time_ns)
    if fix.status == "ok":
        msg.status = pb.FIX_OK
        msg.position_m.x, msg.position_m.y, msg.position_m.z = (float(v) for v in fix.position_m)
        cov = np.zeros((6, 6))
        cov[:3, :3] = fix.covariance
        msg.covariance.extend(float(v) for v in cov.ravel())
    else:
        msg.status = pb.FIX_NO_FIX
    return msg


class UltrasonicService(Service):
    """Simulate the ultrasonic LPS along a receiver's trajectory and publish its fixes."""

    name = "ultrasonic"
    tick_period_s = 0.02

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = dict(self.deployment.table("ultrasonic"))
        own = {k: t.pop(k) for k in list(t) if k in _OWN_KEYS}
        base = take(own, "time_base", str, "auto", where="ultrasonic")
        if base not in TIME_BASES:
            raise ConfigError("ultrasonic.time_base", f"expected one of {TIME_BASES}, got {base!r}")
        if base == "auto":
            acq = self.deployment.table("acquisition")
            simulated = any(svc == "acquisition" for svc, _inst in self.deployment.services) and acq.get("source", "sim") == "sim"
            base = "acquisition" if simulated else "own"
        self.time_base = base
        self.known_z = take(own, "known_z", bool, False, where="ultrasonic")
        self.max_residual_m = take(own, "max_residual_m", float, 0.05, where="ultrasonic")
        self.latency_ns = round(take(own, "latency_s", float, 0.03, where="ultrasonic") * 1e9)
        self.max_catch_up = take(own, "max_catch_up", int, 4, where="ultrasonic")
        self.us = us_system_from_dict(t, seed=0)
        self.trajectory = receiver_trajectory(self.deployment, self.instance)
        self.period_s = frame_period_s(self.deployment)
        self.fix_pub = self.publisher(keys.us_fix(self.instance), pb.Fix)
        self.truth_pub = None
        self.start_ns: int | None = None
        self.k = 0
        self.counts = {"epochs": 0, "fixes": 0, "no_fix": 0, "skipped": 0, "relocks": 0}
        if self.time_base == "acquisition":
            self.subscribe(keys.truth(self.instance), pb.GroundTruth, self.on_truth)
        else:
            self.truth_pub = self.publisher(keys.truth(self.instance), pb.GroundTruth)
        self.gauges.update(period_s=self.period_s, own_time_base=float(self.time_base == "own"), locked=0.0)

    def _epoch_ns(self, k: int) -> int:
        return self.start_ns + round(k * self.period_s * 1e9)

    def on_truth(self, msg: pb.GroundTruth, _rec) -> None:
        start = int(msg.frame.acq_time_ns) - round(int(msg.frame.frame_seq) * self.period_s * 1e9)
        if self.start_ns is not None and abs(start - self.start_ns) <= 1_000_000:
            return
        relock = self.start_ns is not None
        self.start_ns = start
        self.k = int(msg.frame.frame_seq)      # this frame's epoch is due: produce it on the next tick
        self.gauges["locked"] = 1.0
        if relock:
            self.counts["relocks"] += 1
        self.event(("re-locked" if relock else "locked") + f" to the acquisition's time base at frame "
                   f"{msg.frame.frame_seq} (period {self.period_s} s)")

    def tick(self, now_s: float) -> None:
        if self.start_ns is None:
            if self.time_base != "own":
                return
            self.start_ns = time.time_ns()
            self.gauges["locked"] = 1.0
        now_ns = time.time_ns()
        due = (now_ns - self.latency_ns - self.start_ns) / (self.period_s * 1e9)
        if due < self.k:
            return
        behind = int(np.floor(due)) - self.k + 1
        if behind > self.max_catch_up:
            self.counts["skipped"] += behind - 1
            self.k = int(np.floor(due))
        while self._epoch_ns(self.k) + self.latency_ns <= now_ns:
            self.produce(self.k)
            self.k += 1
        self.gauges.update({k: float(v) for k, v in self.counts.items()})
        if self.counts["epochs"]:
            self.gauges["fix_rate"] = self.counts["fixes"] / self.counts["epochs"]

    def produce(self, k: int) -> None:
        t_s = k * self.period_s
        acq_ns = self._epoch_ns(k)
        position = np.asarray(self.trajectory.position_m(t_s), dtype=float)
        fix = ultrasonic_fix(self.us, position, k, known_z=float(position[2]) if self.known_z else None,
                             max_residual_m=self.max_residual_m)
        self.publish(self.fix_pub, fix_message(fix, self.instance, k, acq_ns))
        self.counts["epochs"] += 1
        self.counts["fixes" if fix.status == "ok" else "no_fix"] += 1
        if self.truth_pub is not None:
            truth = pb.GroundTruth()
            truth.frame.receiver_id, truth.frame.frame_seq, truth.frame.acq_time_ns = self.instance, k, acq_ns
            truth.position_m.x, truth.position_m.y, truth.position_m.z = (float(v) for v in position)
            ang = euler_from_rotation(np.asarray(self.trajectory.R(t_s), dtype=float))
            truth.rotation_rad.x, truth.rotation_rad.y, truth.rotation_rad.z = (float(v) for v in ang)
            self.publish(self.truth_pub, truth)


def main(argv=None) -> int:
    return service_main(UltrasonicService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
