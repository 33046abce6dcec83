"""Centralized pose (thesis ch. 5): every fixed receiver's image points → each target's LEDs and pose.

Subscribes to ``lps/v1/rx/<rx>/image_points`` of the receivers of ``[centralized] receivers`` (default: every
receiver whose table lists ``targets``), groups the messages of one acquisition by ``frame_seq`` (the sync beacon
starts every receiver's frame k at once), and for each target of ``[targets]`` runs the methods of
``[centralized] methods`` (``lse``, ``nlse``, ``ekf``: :func:`lps.centralized.solve_target`; the EKF tracks).
Each answer is an ``lps.v1.Fix`` with ``target_id`` on ``lps/v1/target/<target>/fix/<method>`` (the ``primary``
method also on ``lps/v1/target/<target>/fix``) and a ``foxglove.PoseInFrame``. A group is solved when all
receivers have reported, or ``max_wait_s`` after its first message with the receivers that did (a later message of a solved frame is
dropped and counted in the ``late`` gauge). Receiver poses are
the known places of their ``[receivers.<rx>]`` tables; intrinsics come with the image points.

TOML::

    [centralized]
    receivers = ["rxA", "rxB", "rxC", "rxD"]
    methods = ["lse", "nlse", "ekf"]
    primary = "ekf"
    max_wait_s = 2.0
    max_sigma_m = 0.1        # LSE singularity guard (lps.centralized.lse)
"""

from __future__ import annotations

import time

from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from scipy.spatial.transform import Rotation

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.centralized import METHODS, RatioEKF, solve_target
from lps.centralized.lse import FixedReceiver, observations_from_image_points
from lps.centralized.nlse import layout_distances
from lps.centralized.world import targets_from_config
from lps.config import reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from lps.qada.geometry import Intrinsics
from services._common import cell_id, fetch_cell

_STATUS = {"ok": pb.FIX_OK, "no_fix": pb.FIX_NO_FIX, "ambiguous": pb.FIX_AMBIGUOUS, "invalid": pb.FIX_INVALID}


class CentralizedService(Service):
    """Fuse the fixed receivers' image points into each target's pose."""

    name = "centralized"

    def setup(self) -> None:
        dep = self.deployment
        t = dep.table("centralized")
        reject_unknown(t, {"receivers", "methods", "primary", "max_wait_s", "max_sigma_m"}, "centralized")
        recv_tables = dep.table("receivers")
        default_rx = [r for r, d in recv_tables.items() if isinstance(d, dict) and d.get("targets")]
        self.rx_ids = list(take(t, "receivers", list, default_rx, where="centralized"))
        if len(self.rx_ids) < 2:
            raise ConfigError("centralized.receivers", f"needs at least two fixed receivers, got {self.rx_ids}")
        self.methods = list(take(t, "methods", list, ["lse", "nlse", "ekf"], where="centralized"))
        for i, m in enumerate(self.methods):
            if m not in METHODS:
                raise ConfigError(f"centralized.methods[{i}]", f"unknown method {m!r} (known: {', '.join(METHODS)})")
        self.primary = take(t, "primary", str, self.methods[-1], where="centralized")
        if self.primary not in self.methods:
            raise ConfigError("centralized.primary", f"{self.primary!r} is not one of the methods {self.methods}")
        self.max_wait_s = take(t, "max_wait_s", float, 2.0, where="centralized")
        self.max_sigma_m = take(t, "max_sigma_m", float, 0.1, where="centralized")
        self.receivers = {rid: FixedReceiver.from_dict(rid, recv_tables.get(rid), str(dep.path)) for rid in self.rx_ids}
        self.set_cell(fetch_cell(self))
        for rid in self.rx_ids:
            self.subscribe(keys.image_points(rid), pb.ImagePoints, self.on_image_points)
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        self.fix_pubs, self.pose_pubs, self.primary_pubs = {}, {}, {}
        for tid in self.targets:
            keys.check_id("targets", tid)
            self.primary_pubs[tid] = self.publisher(keys.target_fix(tid), pb.Fix)
            for m in self.methods:
                self.fix_pubs[tid, m] = self.publisher(keys.target_fix(tid, m), pb.Fix)
                self.pose_pubs[tid, m] = self.publisher(keys.target_pose(tid, m), PoseInFrame)
        self.pending: dict[int, tuple[float, dict]] = {}
        self.solved_upto = -1
        self.last_status: dict = {}
        self.tick_period_s = 0.1
        self.gauges["groups"] = 0.0

    def set_cell(self, cell: CellConfig) -> None:
        self.cell = cell
        self.targets = targets_from_config(self.deployment.table("targets"), cell, str(self.deployment.path))
        if not self.targets:
            raise ConfigError("targets", "the centralized service needs at least one [targets.<id>] table")
        self.trackers = {tid: RatioEKF(list(self.receivers.values()), layout_distances(tg.layout_m))
                         for tid, tg in self.targets.items()}

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if msg.version != self.cell.version:
            self.set_cell(CellConfig.from_proto(msg))

    def on_image_points(self, msg: pb.ImagePoints, _rec) -> None:
        seq = int(msg.frame.frame_seq)
        if seq <= self.solved_upto:            # its frame was solved without it: too late
            self.gauges["late"] = self.gauges.get("late", 0.0) + 1
            return
        first, group = self.pending.setdefault(seq, (time.monotonic(), {}))
        group[msg.frame.receiver_id] = msg
        if all(r in group for r in self.rx_ids):
            self.solve(self.pending.pop(seq)[1], seq)

    def tick(self, now_s: float) -> None:
        now = time.monotonic()
        for seq in sorted(self.pending):
            first, group = self.pending[seq]
            if now - first >= self.max_wait_s:
                self.pending.pop(seq)
                self.solve(group, seq)

    def _receivers(self, group: dict) -> list[FixedReceiver]:
        out = []
        for rid in self.rx_ids:
            rx = self.receivers[rid]
            msg = group.get(rid)
            if msg is not None and msg.intrinsics.h_ap_mm > 0:
                intr = Intrinsics.from_proto(msg.intrinsics)
                if intr != rx.intrinsics:
                    rx = self.receivers[rid] = FixedReceiver(rid, rx.position_m, rx.R, intr)
                    for tr in self.trackers.values():
                        tr.receivers = [self.receivers[r] for r in self.rx_ids]
            out.append(rx)
        return out

    def solve(self, group: dict, seq: int) -> None:
        self.solved_upto = max(self.solved_upto, seq)
        receivers = self._receivers(group)
        ref = next(iter(group.values()))
        t_s = ref.frame.acq_time_ns * 1e-9
        self.gauges["groups"] += 1
        for tid, tg in self.targets.items():
            obs = observations_from_image_points(group, self.rx_ids, tg.beacon_ids)
            for m in self.methods:
                f = solve_target(m, obs, receivers, tg.layout_m, max_sigma_m=self.max_sigma_m,
                                 tracker=self.trackers[tid] if m == "ekf" else None, t_s=t_s)
                fix = pb.Fix(method=m, target_id=tid, status=_STATUS[f.status], reason=f.reason)
                fix.frame.receiver_id = "centralized"
                fix.frame.frame_seq, fix.frame.acq_time_ns = ref.frame.frame_seq, ref.frame.acq_time_ns
                fix.beacons_used.extend(b for b, ok in zip(tg.beacon_ids, f.led_ok) if ok)
                if f.status == "ok":
                    p, R = f.pose.position_m, f.pose.R
                    fix.position_m.x, fix.position_m.y, fix.position_m.z = map(float, p)
                    fix.rotation_rad.x, fix.rotation_rad.y, fix.rotation_rad.z = map(float, f.pose.rotation_rad)
                    fix.residual_rms_mm = float(f.pose.rms_m * 1e3)
                    pose = PoseInFrame(frame_id="world")
                    pose.timestamp.FromNanoseconds(int(ref.frame.acq_time_ns))
                    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = map(float, p)
                    q = Rotation.from_matrix(R).as_quat()
                    o = pose.pose.orientation
                    o.x, o.y, o.z, o.w = map(float, q)
                    self.publish(self.pose_pubs[tid, m], pose)
                self.publish(self.fix_pubs[tid, m], fix)
                if m == self.primary:
                    self.publish(self.primary_pubs[tid], fix)
                if self.last_status.get((tid, m)) != f.status:
                    self.event(f"{tid} {m}: {f.status}" + (f" ({f.reason})" if f.reason else ""),
                               pb.EVENT_INFO if f.status == "ok" else pb.EVENT_WARNING)
                self.last_status[tid, m] = f.status
                self.gauges[f"{tid}_{m}_ok"] = float(f.status == "ok")


def main(argv=None) -> int:
    return service_main(CentralizedService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
