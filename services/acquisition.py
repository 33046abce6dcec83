"""Acquisition: one process per receiver, publishing raw frames (and, in simulation, the truth).

Source ``sim`` (default): the optical world simulator and front end run here, one frame per sync
period (or per emission in back-to-back mode). Source ``serial``: a real STM32-style board, or
the pty emulator, over pyserial (``[acquisition] source = "serial"``, ``port = "/dev/ttyACM0"``).
"""

from __future__ import annotations

import time

from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from services._common import fetch_cell


class AcquisitionService(Service):
    """Publish a receiver's raw frames (simulated or from a serial board)."""

    name = "acquisition"

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = self.deployment.table("acquisition")
        reject_unknown(t, {"source", "port", "baudrate", "start_wait_s", "max_frames"}, "acquisition")
        self.source_kind = take(t, "source", str, "sim", where="acquisition")
        self.max_frames = take(t, "max_frames", int, None, where="acquisition")
        self.cell = fetch_cell(self)
        self.raw_pub = self.publisher(keys.raw(self.instance), pb.RawFrame)
        self.k = 0
        if self.source_kind == "sim":
            from lps.acquisition.sim_source import SimulatedReceiver, target_truth_to_proto, truth_to_proto

            self._truth_to_proto = truth_to_proto
            self._target_truth_to_proto = target_truth_to_proto

            receivers = self.deployment.table("receivers")
            if self.instance not in receivers:
                raise ConfigError(f"receivers.{self.instance}", "no such simulated receiver in the deployment")
            self.sim = SimulatedReceiver.from_config(receivers[self.instance], self.cell, receiver_id=self.instance,
                                                     source=str(self.deployment.path),
                                                     targets=self.deployment.table("targets"))
            self.truth_pub = self.publisher(keys.truth(self.instance), pb.GroundTruth)
            # a moving target's truth (centralized LPS) comes from one receiver only: the first, in name
            # order, whose table lists it (every receiver simulates the same target motion)
            listing = {rid: tb.get("targets", []) for rid, tb in receivers.items() if isinstance(tb, dict)}
            self.target_truth_pubs = {
                tid: self.publisher(keys.target_truth(tid), pb.GroundTruth) for tid in self.sim.targets
                if min(rid for rid, ts in listing.items() if isinstance(ts, list) and tid in ts) == self.instance}
            self.tick_period_s = self.sim.frame_period_s
        elif self.source_kind == "serial":
            from lps.acquisition.serial_source import SerialReceiver

            port = take(t, "port", str, None, where="acquisition", required=True)
            self.serial = SerialReceiver(port, self.instance, baudrate=take(t, "baudrate", int, 2_000_000,
                                                                             where="acquisition"))
            self.tick_period_s = 0.01
        else:
            raise ConfigError("acquisition.source", f"expected 'sim' or 'serial', got {self.source_kind!r}")
        # Nothing is lost at start-up: the chain's subscribers start first; wait until one matches.
        self.raw_pub.wait_for_subscribers(take(t, "start_wait_s", float, 10.0, where="acquisition"))
        if self.source_kind == "sim":
            self.sim.start_time_ns = time.time_ns()  # frame k is acquired at start + k * period

    def tick(self, now_s: float) -> None:
        if self.max_frames is not None and self.k >= self.max_frames:
            return
        if self.source_kind == "sim":
            frame, truth = self.sim.frame(self.k)
            self.k += 1
            frame.cell_version = self.cell.version
            self.publish(self.raw_pub, frame.to_proto())
            self.publish(self.truth_pub, self._truth_to_proto(truth))
            if self.target_truth_pubs:
                for tid, (position, R) in self.sim.target_truth(frame.frame_seq).items():
                    if tid in self.target_truth_pubs:
                        self.publish(self.target_truth_pubs[tid], self._target_truth_to_proto(truth, position, R))
            self.gauges.update({f"gain_{i}": float(g) for i, g in enumerate(frame.gains)})
        else:
            for frame in self.serial.poll(timeout=0.005):
                self.k += 1
                self.publish(self.raw_pub, frame.to_proto())
            for k, v in self.serial.stats.items():
                self.gauges[k] = float(v)

    def teardown(self) -> None:
        if self.source_kind == "serial" and getattr(self, "serial", None) is not None:
            self.serial.close()


def main(argv=None) -> int:
    return service_main(AcquisitionService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
