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
from lps.pipeline import PoseStage, method_spec
from services._common import cell_id, fetch_cell


def pose_in_frame(fix: pb.Fix, R: np.ndarray) -> PoseInFrame:
    """The fix as a foxglove pose in the world frame (quaternion of the receiver-to-world R)."""
    out = PoseInFrame(frame_id="world")
    out.timestamp.FromNanoseconds(int(fix.frame.acq_time_ns))
    out.pose.position.x, out.pose.position.y, out.pose.position.z = fix.position_m.x, fix.position_m.y, fix.position_m.z
    q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
    out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z, out.pose.orientation.w = map(float, q)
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
        methods = take(t, "methods", list, ["aoa", "ml-level", "ml"], where="pose")
        for i, m in enumerate(methods):
            if not isinstance(m, str):
                raise ConfigError(f"pose.methods[{i}]", f"expected a method name, got {m!r}")
            method_spec(m)
        primary = take(t, "primary", str, None, where="pose")
        if primary is not None and primary not in methods:
            raise ConfigError("pose.primary", f"{primary!r} is not one of pose.methods {methods}")
        self.stage = PoseStage(fetch_cell(self), methods, take(t, "h_ap_mm", float, None, where="pose"))
        self.subscribe(keys.image_points(self.instance), pb.ImagePoints, self.on_image_points)
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        self.fix_pubs = {m: self.publisher(keys.fix(self.instance, m), pb.Fix) for m in methods}
        self.pose_pubs = {m: self.publisher(keys.pose(self.instance, m), PoseInFrame) for m in methods}
        self.last_status: dict[str, int] = {}

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if msg.version != self.stage.cell.version:
            self.stage.set_cell(CellConfig.from_proto(msg))

    def on_image_points(self, msg: pb.ImagePoints, _rec) -> None:
        for mf in self.stage.process(msg):
            self.publish(self.fix_pubs[mf.method], mf.fix)
            if mf.result.status in ("ok", "ambiguous"):
                self.publish(self.pose_pubs[mf.method], pose_in_frame(mf.fix, mf.result.R))
            if self.last_status.get(mf.method) != mf.fix.status:
                ok = mf.fix.status == pb.FIX_OK
                self.event(f"{mf.method}: {mf.result.status}" + (f" ({mf.result.reason})" if mf.result.reason else ""),
                           pb.EVENT_INFO if ok else pb.EVENT_WARNING)
            self.last_status[mf.method] = mf.fix.status


def main(argv=None) -> int:
    return service_main(PoseService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
