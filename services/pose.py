"""Pose: image points → the receiver's position and rotation (thesis §4.3), several methods side
by side (``[pose] methods``), each published as ``lps.v1.Fix`` and as ``foxglove.PoseInFrame``.

A method's previous fix is its prior (it picks between the two IPPE solutions). Fewer than three
usable beacons or a degenerate geometry give a ``no_fix`` with the reason — never a NaN.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from scipy.spatial.transform import Rotation

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from lps.pose import METHODS, solve
from services._common import cell_id, copy_frame, fetch_cell

_STATUS = {"ok": pb.FIX_OK, "no_fix": pb.FIX_NO_FIX, "ambiguous": pb.FIX_AMBIGUOUS, "invalid": pb.FIX_INVALID}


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
    return msg


def pose_in_frame(fix: pb.Fix, R: np.ndarray) -> PoseInFrame:
    out = PoseInFrame(frame_id="world")
    out.timestamp.FromNanoseconds(int(fix.frame.acq_time_ns))
    out.pose.position.x, out.pose.position.y, out.pose.position.z = fix.position_m.x, fix.position_m.y, fix.position_m.z
    qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
    out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z, out.pose.orientation.w = qx, qy, qz, qw
    return out


class PoseService(Service):
    """Solve each frame's image points for the receiver pose with every configured method."""

    name = "pose"

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = self.deployment.table("pose")
        reject_unknown(t, {"methods", "primary", "h_ap_mm"}, "pose")
        self.methods = take(t, "methods", list, ["ippe", "ml"], where="pose")
        for i, m in enumerate(self.methods):
            if m not in METHODS:
                raise ConfigError(f"pose.methods[{i}]", f"unknown method {m!r} (known: {', '.join(METHODS)})")
        self.h_ap_override = take(t, "h_ap_mm", float, None, where="pose")
        self.cell: CellConfig = fetch_cell(self)
        self.subscribe(keys.image_points(self.instance), pb.ImagePoints, self.on_image_points)
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        self.fix_pubs = {m: self.publisher(keys.fix(self.instance, m), pb.Fix) for m in self.methods}
        self.pose_pubs = {m: self.publisher(keys.pose(self.instance, m), PoseInFrame) for m in self.methods}
        self.priors: dict[str, object] = {}
        self.last_status: dict[str, int] = {}

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if msg.version != self.cell.version:
            self.cell = CellConfig.from_proto(msg)
            self.priors.clear()

    def on_image_points(self, msg: pb.ImagePoints, _rec) -> None:
        ids = self.cell.beacon_ids()
        index = {b: i for i, b in enumerate(ids)}
        pts = np.full((len(ids), 2), np.nan)
        cov = np.tile(np.eye(2) * 1e-4, (len(ids), 1, 1))
        for ip in msg.points:
            i = index.get(ip.beacon_id)
            if i is None or not ip.valid:
                continue
            pts[i] = (ip.x_mm, ip.y_mm)
            c = np.array([[ip.cov_xx_mm2, ip.cov_xy_mm2], [ip.cov_xy_mm2, ip.cov_yy_mm2]])
            if np.all(np.isfinite(c)) and np.linalg.det(c) > 0:
                cov[i] = c
        h_ap = self.h_ap_override or msg.intrinsics.h_ap_mm or 2.6
        beacons = self.cell.beacon_positions_m()
        for m in self.methods:
            result = solve(beacons, pts, h_ap, method=m, sigma_mm=cov, prior=self.priors.get(m))
            fix = fix_to_proto(result, m)
            copy_frame(fix.frame, msg.frame)
            fix.beacons_used.extend(b for b, u in zip(ids, result.used) if u) if result.used is not None else None
            self.publish(self.fix_pubs[m], fix)
            if result.status in ("ok", "ambiguous"):
                self.priors[m] = result
                self.publish(self.pose_pubs[m], pose_in_frame(fix, result.R))
            if self.last_status.get(m) != fix.status:
                level = pb.EVENT_INFO if fix.status == pb.FIX_OK else pb.EVENT_WARNING
                self.event(f"{m}: {result.status}" + (f" ({result.reason})" if result.reason else ""), level)
            self.last_status[m] = fix.status


def main(argv=None) -> int:
    return service_main(PoseService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
