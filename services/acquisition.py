"""Acquisition: raw frames (and, in simulation, the truth) of the receivers.

Source ``sim`` (default): the optical world simulator and front end run here, one frame per sync
period (or per emission in back-to-back mode), for every simulated receiver this process is given:
the one named by its instance (one process per receiver), or, for ``main`` / ``r<i>`` of
``[deployment] replicas.acquisition = N``, every N-th receiver of the deployment in name order
starting at the i-th (a fixed share: the frames of a receiver come from one process, so its
``frame_seq`` and AGC state never restart). Every process starts its frames on the cell's sync grid
(:func:`sync_start_ns`: the multiples of the frame period since the Unix epoch), so the receivers of all
replicas are acquired on the same syncs; ``frame_seq`` counts each receiver's frames from its process'
first (0, 1, 2, … without gaps). Source ``serial``: a real STM32-style board, or
the pty emulator, over pyserial (``[acquisition] source = "serial"``, ``port = "/dev/ttyACM0"``).
"""

from __future__ import annotations

import time

from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.errors import ConfigError
from lps.msg import pb
from services._common import default_stage_instance, fetch_cell


def sync_start_ns(now_ns: int, period_s: float) -> int:
    """The first sync of the cell at or after ``now_ns``: the cell's syncs are the multiples of the frame period
    since the Unix epoch, so every acquisition process (the replicas of the stage, or one per receiver) puts
    its frames on the same syncs whenever it starts, as receivers under one beacon controller do."""
    period_ns = int(round(float(period_s) * 1e9))
    if period_ns <= 0:
        raise ConfigError("cell.sync.period_s", f"the frame period must be positive, got {period_s!r} s")
    return -(-int(now_ns) // period_ns) * period_ns


class AcquisitionService(Service):
    """Publish a receiver's raw frames (simulated or from a serial board)."""

    name = "acquisition"

    @classmethod
    def default_instance(cls, dep) -> str:
        return default_stage_instance(dep, cls.name)

    def receivers_served(self) -> list[str]:
        """The simulated receivers of this process (see the module docstring)."""
        rxs = sorted(self.deployment.receivers)
        if self.instance in rxs:
            return [self.instance]
        from lps.config import stage_instances

        insts = stage_instances(self.deployment, self.name)
        if self.instance not in insts:
            raise ConfigError("--instance", f"acquisition instance {self.instance!r} is neither a receiver nor one of "
                              f"the replicas {insts} of the deployment")
        i, n = insts.index(self.instance), len(insts)
        return rxs[i::n]

    def setup(self) -> None:
        t = self.deployment.table("acquisition")
        reject_unknown(t, {"source", "port", "baudrate", "start_wait_s", "max_frames", "imu"}, "acquisition")
        self.source_kind = take(t, "source", str, "sim", where="acquisition")
        self.max_frames = take(t, "max_frames", int, None, where="acquisition")
        self.cell = fetch_cell(self)
        self.k = 0
        if self.source_kind == "sim":
            from lps.acquisition.sim_source import SimulatedReceiver, target_truth_to_proto, truth_to_proto

            self._truth_to_proto = truth_to_proto
            self._target_truth_to_proto = target_truth_to_proto

            receivers = self.deployment.table("receivers")
            served = self.receivers_served()
            if not served:
                raise ConfigError("receivers", f"acquisition/{self.instance} has no simulated receiver to serve")
            for rx in served:
                if rx not in receivers:
                    raise ConfigError(f"receivers.{rx}", "no such simulated receiver in the deployment")
            # a moving target's truth (centralized LPS) comes from one receiver only: the first, in name
            # order, whose table lists it (every receiver simulates the same target motion)
            listing = {rid: tb.get("targets", []) for rid, tb in receivers.items() if isinstance(tb, dict)}
            self.sims = []
            self.imu_pubs = {}       # receivers with an IMU: their lps.v1.ImuSamples publisher (issue 18)
            for rx in served:
                sim = SimulatedReceiver.from_config(receivers[rx], self.cell, receiver_id=rx,
                                                    source=str(self.deployment.path),
                                                    targets=self.deployment.table("targets"))
                target_pubs = {
                    tid: self.publisher(keys.target_truth(tid), pb.GroundTruth) for tid in sim.targets
                    if min(rid for rid, ts in listing.items() if isinstance(ts, list) and tid in ts) == rx}
                if sim.imu is not None:
                    self.imu_pubs[rx] = self.publisher(keys.imu(rx), pb.ImuSamples)
                self.sims.append((rx, sim, self.publisher(keys.raw(rx), pb.RawFrame),
                                  self.publisher(keys.truth(rx), pb.GroundTruth), target_pubs))
            periods = {sim.frame_period_s for _rx, sim, *_ in self.sims}
            if len(periods) > 1:
                raise ConfigError("receivers", f"receivers of one acquisition process must share the frame period, "
                                  f"got {sorted(periods)}")
            self.sim = self.sims[0][1]
            self.raw_pub = self.sims[0][2]
            self.frame_period_s = self.sim.frame_period_s
            # The loop calls tick() again as soon as a frame is out: frame k+1 is simulated while frame k+1 is
            # being "acquired" and held until its window ends (below). A tick every frame period instead would
            # keep for good any lag the first frames took (start-up, a CPU hiccup): the loop lets a periodic
            # tick catch up by one period at most, so the simulator never got back onto the sync grid.
            self.tick_period_s = min(0.005, self.frame_period_s / 10)
            self.gauges["receivers"] = float(len(self.sims))
            from lps.acquisition.sim_source import warm_up      # compile/load the simulator's kernels before frame 0

            self.gauges["kernels_warm_up_s"] = warm_up()
        elif self.source_kind == "serial":
            self.raw_pub = self.publisher(keys.raw(self.instance), pb.RawFrame)
            from lps.acquisition.serial_source import SerialReceiver

            port = take(t, "port", str, None, where="acquisition", required=True)
            self.serial = SerialReceiver(port, self.instance, baudrate=take(t, "baudrate", int, 2_000_000,
                                                                             where="acquisition"))
            self.serial_imu = None     # [acquisition.imu]: the board's IMU (spec and mount) -> lps.v1.ImuSamples
            if "imu" in t:
                from lps.world.imu import ImuMount, ImuSpec

                it = dict(take(t, "imu", dict, {}, where="acquisition"))
                mount = ImuMount.from_dict(it.pop("mount", None), "acquisition.imu.mount")
                self.serial_imu = (ImuSpec.from_dict(it, "acquisition.imu"), mount,
                                   self.publisher(keys.imu(self.instance), pb.ImuSamples))
            self.tick_period_s = 0.01
        else:
            raise ConfigError("acquisition.source", f"expected 'sim' or 'serial', got {self.source_kind!r}")
        # Nothing is lost at start-up: the chain's subscribers start first; wait until one matches.
        self.raw_pub.wait_for_subscribers(take(t, "start_wait_s", float, 10.0, where="acquisition"))
        if self.source_kind == "sim":
            for _rx, _sim, raw_pub, *_ in self.sims[1:]:
                raw_pub.wait_for_subscribers(take(t, "start_wait_s", float, 10.0, where="acquisition"))
            self._t_setup_end = time.perf_counter()

    def _start_on_sync(self) -> None:
        # At the first tick, not at the end of setup: what the service does in between (its liveliness token,
        # its first events) must not become a lag of every frame (frame 0 came out up to 0.5 s late).
        t0 = sync_start_ns(time.time_ns(), self.frame_period_s)
        for _rx, sim, *_ in self.sims:  # frame k is acquired at start + k * period (one sync for the cell)
            sim.start_time_ns = t0
        self.gauges["sync_start_s"] = t0 * 1e-9
        self.gauges["setup_to_first_tick_ms"] = (time.perf_counter() - self._t_setup_end) * 1e3

    def tick(self, now_s: float) -> None:
        if self.max_frames is not None and self.k >= self.max_frames:
            return
        if self.source_kind == "sim":
            if self.k == 0:
                self._start_on_sync()
            # Every frame, in order (the simulated AGC runs frame after frame: skipping ahead would cost every
            # skipped frame anyway). A simulator slower than the sync falls behind the clock: ``lag_ms`` says
            # by how much after the frame's end, when a board would have sent it (it is in the fix latency too,
            # which starts at the frame's acquisition time).
            k = self.k
            self.k += 1
            c0 = time.thread_time()
            try:      # the simulator's batch API: every receiver's frame k in one vectorised call
                from lps.acquisition.sim_source import simulate_frames
            except ImportError:
                frames = [sim.frame(k) for _rx, sim, *_ in self.sims]
            else:
                frames = simulate_frames([(sim, k) for _rx, sim, *_ in self.sims])
            c1 = time.thread_time()      # this thread's CPU: simulating, then encoding and publishing
            self.gauges["simulate_cpu_s"] = self.gauges.get("simulate_cpu_s", 0.0) + (c1 - c0)
            # A board can send a frame only once its last sample is taken: hold the frames until the end of
            # the acquisition window (acq_time + n_samples / f_s), so that the latency measured from
            # acq_time means what it would on hardware (docs/architecture.md, "Latency").
            end_ns = max(f.acq_time_ns + round(f.samples.shape[-1] * 1e9 / f.sample_rate_hz) for f, _t in frames)
            early_s = (end_ns - time.time_ns()) * 1e-9
            self.gauges["ready_before_end_ms"] = early_s * 1e3     # > 0: the simulator was that much ahead
            self.gauges["frame_duration_ms"] = (end_ns - frames[0][0].acq_time_ns) * 1e-6
            if early_s > 0 and self._stop.wait(early_s):
                return      # stopped before the window ended: that frame was never fully acquired
            for (rx, sim, raw_pub, truth_pub, target_pubs), (frame, truth) in zip(self.sims, frames):
                frame.cell_version = self.cell.version
                if rx in self.imu_pubs:    # the period's IMU samples first: the pose stage needs them by the frame
                    from lps.world.imu import batch_to_proto

                    self.publish(self.imu_pubs[rx], batch_to_proto(sim.imu_batch(frame.frame_seq), rx,
                                                                   frame.frame_seq, frame.acq_time_ns))
                self.publish(raw_pub, frame.to_proto())
                self.publish(truth_pub, self._truth_to_proto(truth))
                if target_pubs:
                    for tid, (position, R) in sim.target_truth(frame.frame_seq).items():
                        if tid in target_pubs:
                            self.publish(target_pubs[tid], self._target_truth_to_proto(truth, position, R))
                self.frames_out += 1
                self.gauges["lag_ms"] = (time.time_ns() - end_ns) * 1e-6     # behind a board (0: in time)
                if len(self.sims) == 1:
                    self.gauges.update({f"gain_{i}": float(g) for i, g in enumerate(frame.gains)})
            self.gauges["publish_cpu_s"] = self.gauges.get("publish_cpu_s", 0.0) + (time.thread_time() - c1)
            if k == 0:
                self.gauges["first_frame_lag_ms"] = self.gauges.get("lag_ms", 0.0)
        else:
            frames = self.serial.poll(timeout=0.005)
            imu = self.serial.poll_imu()
            if self.serial_imu is not None:
                from lps.world.imu import ImuBatch, batch_to_proto

                spec, mount, pub = self.serial_imu
                for seq, t, g, a in imu:
                    self.publish(pub, batch_to_proto(ImuBatch(t, g, a, 0, spec, mount), self.instance, seq, int(t[-1])))
            for frame in frames:
                self.k += 1
                self.frames_out += 1
                self.publish(self.raw_pub, frame.to_proto())
            for k, v in self.serial.stats.items():
                self.gauges[k] = float(v)

    def teardown(self) -> None:
        if getattr(self, "source_kind", None) == "sim" and self.frames_out:
            g = self.gauges
            self.event(f"simulated {self.frames_out} receiver frames of {len(self.sims)} receivers: CPU per receiver "
                       f"frame {1e3 * g.get('simulate_cpu_s', 0.0) / self.frames_out:.3f} ms simulating, "
                       f"{1e3 * g.get('publish_cpu_s', 0.0) / self.frames_out:.3f} ms encoding and publishing "
                       f"(the service thread; zenoh's own threads not included); ended {g.get('lag_ms', 0.0):.0f} ms "
                       f"behind the sync")
        if self.source_kind == "serial" and getattr(self, "serial", None) is not None:
            self.serial.close()


def main(argv=None) -> int:
    return service_main(AcquisitionService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
