"""Pose: image points → the receiver's position and rotation (thesis §4.3), several methods side
by side (``[pose] methods``), each published as ``lps.v1.Fix`` and as ``foxglove.PoseInFrame``
(``[pose] pose_rate_hz``: at most this many ``PoseInFrame`` per second per receiver and method, by the
frames' acquisition times, so a replay decimates alike; 0, the default: one per fix. A fleet sets it: the
``Fix`` carries the same pose, and the viewer shows a ``PoseInFrame`` only without its ``Fix`` twin).

A method's previous fix is its prior (it picks between the two IPPE solutions); the state (priors,
trackers) is per receiver, and one process serves many receivers (``Service.serve_receivers``). The
image points waiting when the loop wakes are taken as one batch: each receiver's frames in order. Fewer than three
usable beacons or a degenerate geometry give a ``no_fix`` with the reason — never a NaN.
"""

from __future__ import annotations

import time

import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import receiver_attitude, reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from lps.pipeline import IMU_TRACKERS, PoseStage, method_spec
from services._common import cell_id, default_stage_instance, fetch_cell


def quaternion_xyzw(R) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix, without building a scipy object
    (Shepperd's method: the largest of the four diagonal combinations picks the stable branch)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (tuple(map(float, row)) for row in R)
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        s = 2.0 * (1.0 + tr) ** 0.5
        x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * max(1e-300, 1.0 + m00 - m11 - m22) ** 0.5
        x, y, z, w = 0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
    elif m11 >= m22:
        s = 2.0 * max(1e-300, 1.0 + m11 - m00 - m22) ** 0.5
        x, y, z, w = (m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s
    else:
        s = 2.0 * max(1e-300, 1.0 + m22 - m00 - m11) ** 0.5
        x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s
    n = (x * x + y * y + z * z + w * w) ** 0.5
    sign = -1.0 if w < 0 else 1.0
    return sign * x / n, sign * y / n, sign * z / n, sign * w / n


def pose_in_frame(fix: pb.Fix, R: np.ndarray) -> PoseInFrame:
    """The fix as a foxglove pose in the world frame (quaternion of the receiver-to-world R)."""
    out = PoseInFrame(frame_id="world")
    out.timestamp.FromNanoseconds(int(fix.frame.acq_time_ns))
    out.pose.position.x, out.pose.position.y, out.pose.position.z = fix.position_m.x, fix.position_m.y, fix.position_m.z
    q = quaternion_xyzw(R)
    out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z, out.pose.orientation.w = q
    return out


LEVEL_METHOD_NAMES = ("aoa", "ml-level", "track-level")   # the methods that need a receiver declared level


def level_primary_on_free(primary: str | None, attitudes: dict) -> str | None:
    """The warning for a primary method that assumes a level receiver on receivers declared ``"free"``
    (issue 14: it answers ``no_fix`` on every frame there, by design), else None.

    >>> level_primary_on_free("ml-level", {"rx0": "free", "rx1": "level"})
    'pose.primary = "ml-level" assumes a level receiver: on rx0 (attitude = free) every primary fix is no_fix'
    >>> level_primary_on_free("ml", {"rx0": "free"}) is None
    True
    """
    free = sorted(rx for rx, a in attitudes.items() if a == "free")
    if primary not in LEVEL_METHOD_NAMES or not free:
        return None
    return (f'pose.primary = "{primary}" assumes a level receiver: on {", ".join(free)} (attitude = free) every '
            "primary fix is no_fix")


class PoseService(Service):
    """Solve each frame's image points for the receiver pose with every configured method."""

    name = "pose"

    @classmethod
    def default_instance(cls, dep) -> str:
        return default_stage_instance(dep, cls.name)

    def setup(self) -> None:
        t = self.deployment.table("pose")
        reject_unknown(t, {"methods", "primary", "h_ap_mm", "pose_rate_hz"}, "pose")
        methods = take(t, "methods", list, ["aoa", "ml-level", "ml"], where="pose")
        for i, m in enumerate(methods):
            if not isinstance(m, str):
                raise ConfigError(f"pose.methods[{i}]", f"expected a method name, got {m!r}")
            method_spec(m)
        primary = take(t, "primary", str, None, where="pose")
        if primary is not None and primary not in methods:
            raise ConfigError("pose.primary", f"{primary!r} is not one of pose.methods {methods}")
        from lps.config import pose_groups

        groups = pose_groups(self.deployment)   # issue 15: this process solves its group's methods only
        if groups is not None:
            if self.instance not in groups:
                raise ConfigError("deployment.pose_groups", f"instance {self.instance!r} is not a pose group "
                                  f"({', '.join(groups)})")
            methods = groups[self.instance]
        self.groups = groups
        self.methods = methods
        self.h_ap_mm = take(t, "h_ap_mm", float, None, where="pose")
        # each receiver's declared mount ([receivers.<id>] attitude, issue 14): a bad value fails here, by its key
        self.attitudes = {rx: receiver_attitude(self.deployment, rx) for rx in self.deployment.receivers}
        why = level_primary_on_free(primary, self.attitudes)
        if why:
            self.event(why, pb.EVENT_WARNING)
        rate = take(t, "pose_rate_hz", float, 0.0, where="pose")
        if not (np.isfinite(rate) and rate >= 0.0):
            raise ConfigError("pose.pose_rate_hz", f"must be a finite number >= 0, got {rate!r}")
        self.pose_period_ns = int(round(1e9 / rate)) if rate > 0 else 0
        self.next_pose_ns: dict[tuple[str, str], int] = {}   # (rx, method) -> acquisition time of the next PoseInFrame
        self.cell = fetch_cell(self)
        self.stages: dict[str, PoseStage] = {}
        self.rx_subs: dict = {}
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        for c in getattr(getattr(self, "site", None), "cells", ()):   # a site: every cell's new versions
            self.subscribe(keys.cell_config(c.cell_id), pb.CellConfig, self.on_site_cell)
        self.last_status: dict[tuple[str, str], int] = {}
        from lps.bus.service import log
        from lps.pose import warm_up  # compile/load the pose kernels now, not on the first real frame

        def stages_ready(seconds: float) -> None:
            # then the methods' own first calls, on a throwaway stage (PoseStage.warm_up)
            log.info("pose kernels ready in %.2f s", seconds)
            t0 = time.perf_counter()
            try:
                PoseStage(self.cell, self.methods, self.h_ap_mm).warm_up()
            except Exception as exc:  # noqa: BLE001 - a warm-up failure only costs the first frame's time
                log.warning("pose warm-up frames failed: %s: %s", type(exc).__name__, exc)
            else:
                log.info("pose methods warmed up in %.2f s", time.perf_counter() - t0)

        # before serving: a stage is up when it can keep its rate (kernels from the cache ~0.3 s, the
        # methods' first calls ~1-2 s; a cold numba cache compiles first, ~15 s, deploy/bootstrap.sh fills it)
        stages_ready(warm_up())
        self.serve_receivers(self.assign, self.release, every=groups is not None)

    def assign(self, rx: str) -> None:
        # a receiver taken over starts afresh: its priors and tracks were the previous replica's
        self.stages[rx] = PoseStage(self.cell, self.methods, self.h_ap_mm,
                                    attitude=self.attitudes.get(rx, receiver_attitude(self.deployment, rx)))
        self.rx_subs[rx] = self.subscribe(keys.image_points(rx), pb.ImagePoints, self.on_batch, realtime=True,
                                          batch=True)
        if any(m in IMU_TRACKERS for m in self.methods):   # track-imu: the receiver's IMU samples, every batch
            self.imu_subs = getattr(self, "imu_subs", {})
            self.imu_subs[rx] = self.subscribe(keys.imu(rx), pb.ImuSamples, self.on_imu)

    def on_imu(self, msg: pb.ImuSamples, rec) -> None:
        stage = self.stages.get(rec.key.split("/")[3])     # lps/v1/rx/<rx>/imu
        if stage is None:
            return
        try:
            stage.add_imu(msg)
        except Exception as exc:          # a malformed batch is counted; the next one is used
            from lps.errors import LpsError

            self.count_error("invalid" if isinstance(exc, LpsError) else "core", f"{rec.key}: {exc}")

    def release(self, rx: str) -> None:
        self.unsubscribe(self.rx_subs.pop(rx))
        if rx in getattr(self, "imu_subs", {}):
            self.unsubscribe(self.imu_subs.pop(rx))
        self.stages.pop(rx, None)

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if msg.version != self.cell.version:
            self.cell = CellConfig.from_proto(msg)
            for stage in self.stages.values():
                stage.set_cell(self.cell)

    def on_site_cell(self, msg: pb.CellConfig, rec) -> None:
        """A site's cell republished: a newer version replaces that cell in the site's beacons (the union of
        every cell's, ``Site.world_cell``) the receivers are solved against; an invalid one is counted and
        the site kept."""
        from lps.errors import LpsError

        held = {c.cell_id: c.version for c in self.site.cells}.get(msg.cell_id)
        if held is None or msg.version <= held:
            return
        try:
            self.site = self.site.with_cell(CellConfig.from_proto(msg).validate())
        except LpsError as exc:
            self.count_error("invalid", f"{rec.key}: {exc}")
            return
        self.cell = self.site.world_cell()
        for stage in self.stages.values():
            stage.set_cell(self.cell)
        self.event(f"cell {msg.cell_id} configuration version {msg.version} loaded (site beacons updated)")

    def on_batch(self, items) -> None:
        """The image points waiting: every receiver's frames in order, the frames of different receivers
        solved together (their refinements batched, :meth:`lps.pipeline.PoseStage.process_many`)."""
        from lps.errors import LpsError

        work = []
        for msg, rec in items:
            rx = rec.key.split("/")[3]        # lps/v1/rx/<rx>/image_points
            stage = self.stages.get(rx)
            if stage is not None:             # (a receiver handed over while it waited has none)
                work.append((rx, stage, msg, rec))
        if not work:
            return
        self.heartbeat()                      # a long batch must not look like a hung process
        failed = PoseStage.level_batch_failures

        def publish_fix(i, mf):               # each method's fix as soon as it is final (issue 15)
            self.publish(self.pub_for(keys.fix(work[i][0], mf.method), pb.Fix), mf.fix)

        fixes = PoseStage.process_many([(st, msg) for _, st, msg, _ in work], errors="return", on_fix=publish_fix)
        if PoseStage.level_batch_failures > failed:   # the frames were solved one by one: counted, said
            self.count_error("core", f"the vectorised aoa/ml-level solve of {len(work)} frames raised; "
                                     "solved frame by frame")
        for (rx, _, _, rec), mfs in zip(work, fixes):
            if isinstance(mfs, Exception):    # one bad frame must not lose the rest of the batch
                self.count_error("invalid" if isinstance(mfs, LpsError) else "core",
                                 f"{rec.key}: {type(mfs).__name__}: {mfs}")
            else:
                self.publish_fixes(rx, mfs, fixes_published=True)

    def _pose_due(self, rx: str, method: str, acq_ns: int) -> bool:
        """``[pose] pose_rate_hz``: is this fix's PoseInFrame due (by acquisition time)?"""
        if not self.pose_period_ns:
            return True
        key = (rx, method)
        due = self.next_pose_ns.get(key)
        if due is not None and acq_ns < due and acq_ns >= due - 2 * self.pose_period_ns:   # (a clock jump back: due now)
            return False
        self.next_pose_ns[key] = int(acq_ns) + self.pose_period_ns
        return True

    def on_image_points(self, rx: str, stage: PoseStage, msg: pb.ImagePoints) -> None:
        self.publish_fixes(rx, stage.process(msg))

    def publish_fixes(self, rx: str, fixes, fixes_published: bool = False) -> None:
        for mf in (() if fixes_published else fixes):   # the fixes first (their latency is the figure), then
            self.publish(self.pub_for(keys.fix(rx, mf.method), pb.Fix), mf.fix)   # the views and events
        for mf in fixes:
            if mf.result.status in ("ok", "ambiguous") and self._pose_due(rx, mf.method, mf.fix.frame.acq_time_ns):
                self.publish(self.pub_for(keys.pose(rx, mf.method), PoseInFrame), pose_in_frame(mf.fix, mf.result.R))
            if self.last_status.get((rx, mf.method)) != mf.fix.status:
                ok = mf.fix.status == pb.FIX_OK
                self.event(f"{rx} {mf.method}: {mf.result.status}" + (f" ({mf.result.reason})" if mf.result.reason else ""),
                           pb.EVENT_INFO if ok else pb.EVENT_WARNING)
            self.last_status[(rx, mf.method)] = mf.fix.status
        self.frames_out += 1


def main(argv=None) -> int:
    return service_main(PoseService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
