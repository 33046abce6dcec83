"""Image points: correlation peaks → one image point per beacon, with its covariance (§4.2).

The receiver's intrinsics come from ``[image_points] calibration = "FILE.toml"`` (what
``lps calibrate`` writes; a ``[receivers.<rx>]`` section per receiver, or a single ``[intrinsics]``
table), else ``[image_points.intrinsics]``, else the nominal receiver. They are served on the
calibration queryable ``lps/v1/rx/<rx>/calibration``.
"""

from __future__ import annotations

import math
from pathlib import Path

from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from lps.pipeline import ImagePointStage
from lps.qada.geometry import Intrinsics, intrinsics_from_file


def load_calibration(path: Path, receiver_id: str) -> tuple[Intrinsics, str]:
    """Intrinsics of ``receiver_id`` from a calibration TOML file, and the method that produced it."""
    intr, data = intrinsics_from_file(path, receiver_id, "image_points.calibration")
    return intr, str(data.get("method", "file"))


class ImagePointsService(Service):
    """Turn correlation ratios into image points with the receiver's intrinsics."""

    name = "image_points"

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = self.deployment.table("image_points")
        reject_unknown(t, {"model", "calibration", "intrinsics"}, "image_points")
        self.model = take(t, "model", str, "auto", where="image_points")
        if self.model not in ("auto", "linear", "nonlinear"):
            raise ConfigError("image_points.model", f"expected auto, linear or nonlinear, got {self.model!r}")
        method = "nominal"
        if "calibration" in t:
            self.intr, method = load_calibration(self.deployment.resolve(take(t, "calibration", str, where="image_points")),
                                                 self.instance)
        elif "intrinsics" in t:
            self.intr = Intrinsics.from_dict(take(t, "intrinsics", dict, where="image_points"),
                                             source=str(self.deployment.path))
            method = "config"
        else:
            self.intr = Intrinsics()
        self.stage = ImagePointStage(self.intr, self.model, method)
        self.stage.warm()      # the first frame of a non-linear aperture would otherwise wait for its tables
        self.calibration = pb.Calibration(receiver_id=self.instance, method=method)
        self.calibration.intrinsics.CopyFrom(self.intr.to_proto())
        self.queryable(keys.calibration(self.instance), lambda _q: self.calibration)
        self.subscribe(keys.peaks(self.instance), pb.CorrelationPeaks, self.on_peaks)
        self.pub = self.publisher(keys.image_points(self.instance), pb.ImagePoints)

    def on_peaks(self, msg: pb.CorrelationPeaks, rec) -> None:
        bad = [pk.beacon_id for pk in msg.peaks if pk.detected and not (math.isfinite(pk.p_x) and math.isfinite(pk.p_y))]
        if bad:  # still published: those beacons come out invalid, the others are used
            self.count_error("invalid", f"{rec.key}: detected beacons with non-finite ratios: {', '.join(bad)}")
        self.publish(self.pub, self.stage.process(msg))


def main(argv=None) -> int:
    return service_main(ImagePointsService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
