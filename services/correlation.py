"""Correlation: raw frames → correlation peaks and ratios per beacon (thesis §4.1, Eqs. 4.3-4.4).

One process serves many receivers (every receiver of the deployment, or its share among the
replicas of the stage: ``Service.serve_receivers``); the bank, the same for every receiver of the cell,
is built once from the cell configuration (codes, shifts, carrier) and rebuilt when beacon control
publishes a new version. Correlation functions are published,
decimated, for the viewer (``[correlation] trace_rate_hz``).
"""

from __future__ import annotations

import time

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.msg import pb
from lps.pipeline import CorrelationStage, copy_frame
from services._common import cell_id, default_stage_instance, fetch_cell


class CorrelationService(Service):
    """Correlate each raw frame with every beacon's code and publish the peaks."""

    name = "correlation"
    BATCH_FRAMES = 20    # frames per correlation pass (one fleet tick): detect_many's cost per frame falls with the
                         # frames of a pass up to ~20 (lps.correlation.peaks.DETECT_CHUNK_FRAMES); the bank's is flat

    @classmethod
    def default_instance(cls, dep) -> str:
        return default_stage_instance(dep, cls.name)

    def setup(self) -> None:
        t = self.deployment.table("correlation")
        reject_unknown(t, {"trace_rate_hz", "search_halfwidth", "min_snr_db", "min_psr_db", "ratio", "lobe_halfwidth",
                           "mai"}, "correlation")
        self.trace_period_s = 1.0 / take(t, "trace_rate_hz", float, 2.0, where="correlation")
        self.options = {"search_halfwidth": take(t, "search_halfwidth", int, None, where="correlation")}
        for k in ("min_snr_db", "min_psr_db"):
            if k in t:
                self.options[k] = take(t, k, float, where="correlation")
        from lps.correlation.peaks import check_ratio

        self.options["ratio"] = check_ratio(take(t, "ratio", str, "peak", where="correlation"))
        self.options["lobe_halfwidth"] = take(t, "lobe_halfwidth", int, 2, where="correlation")
        self.options["mai"] = take(t, "mai", str, "joint", where="correlation")
        self.options["frontend"] = (self.deployment.table("receivers").get(self.instance) or {}).get("frontend")
        cell = fetch_cell(self)
        self.site_corr = None
        if getattr(self, "site", None) is not None:   # a site: the bank follows each receiver (lps.site.bank)
            from lps.site.bank import BankSelector, SiteCorrelation
            from lps.site.plan import PlanOptions

            selector = BankSelector(self.site, PlanOptions.from_dict(self.deployment.table("plan"), str(self.deployment.path)))
            self.site_corr = SiteCorrelation(self.site, selector, **self.options)
            pose = self.deployment.table("pose")
            self.fix_method = pose.get("primary") or (pose.get("methods") or ["ml-level"])[0]
            self.stage = self.site_corr.stage(selector.search_banks()[0])
            for c in self.site.cells:                  # each cell's new versions (SiteCorrelation.update_cell)
                self.subscribe(keys.cell_config(c.cell_id), pb.CellConfig, self.on_site_cell)
        else:
            self.stage = CorrelationStage(cell, **self.options)
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        self.rx_subs: dict = {}
        self.fix_subs: dict = {}
        self.next_trace: dict[str, float] = {}
        self.detected: dict[tuple[str, str], bool] = {}
        self.serve_receivers(self.assign, self.release)

    def assign(self, rx: str) -> None:
        self.rx_subs[rx] = self.subscribe(keys.raw(rx), pb.RawFrame, self.on_batch, realtime=True,
                                          batch=True)
        self.next_trace[rx] = 0.0
        if self.site_corr is not None:
            self.fix_subs[rx] = self.subscribe(keys.fix(rx, self.fix_method), pb.Fix, self.on_fix)

    def release(self, rx: str) -> None:
        self.unsubscribe(self.rx_subs.pop(rx))
        if rx in self.fix_subs:
            self.unsubscribe(self.fix_subs.pop(rx))

    def on_fix(self, msg: pb.Fix, rec) -> None:
        if msg.status == pb.FIX_OK:
            p = msg.position_m
            self.site_corr.on_fix(rec.key.split("/")[3], (p.x, p.y, p.z), msg.frame.acq_time_ns * 1e-9)

    def on_site_cell(self, msg: pb.CellConfig, rec) -> None:
        """A site's cell republished: a new version rebuilds the banks (a refused one is counted, the site kept)."""
        from lps.errors import LpsError

        try:
            if self.site_corr.update_cell(CellConfig.from_proto(msg).validate()):
                self.site = self.site_corr.site
                self.stage = self.site_corr.stage(self.site_corr.selector.search_banks()[0])
                self.event(f"cell {msg.cell_id} configuration version {msg.version} loaded (site banks rebuilt)")
        except LpsError as exc:
            self.count_error("invalid", f"{rec.key}: {exc}")

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if self.site_corr is not None:                 # a site follows its cells (on_site_cell)
            return
        if msg.version != self.stage.cell.version:
            self.stage = CorrelationStage(CellConfig.from_proto(msg), **self.options)
            self.event(f"cell configuration version {msg.version} loaded")

    def on_batch(self, items) -> None:
        """Every raw frame waiting at this wake-up (a sync tick brings one per receiver), correlated
        ``BATCH_FRAMES`` at a time in one pass (``CorrelationStage.process_many``), each pass' peaks published
        together: the next stage gets them in bursts, and so can vectorise across the receivers
        (``ImagePointStage.process_many``)."""
        todo = []
        for msg, rec in items:
            rx = rec.key.split("/")[3]        # lps/v1/rx/<rx>/raw: the key, not the payload, names the receiver
            if rx in self.rx_subs:            # (not handed over while it waited)
                todo.append((rx, msg, rec))
        if self.site_corr is not None:        # a site: each receiver's bank follows its own fix
            for rx, msg, _rec in todo:
                self._site_frame(rx, msg)
            return
        for i in range(0, len(todo), self.BATCH_FRAMES):
            self._correlate_chunk(todo[i:i + self.BATCH_FRAMES])

    def _site_frame(self, rx: str, msg: pb.RawFrame) -> None:
        """One frame of a site receiver, correlated with the bank of the cells in its range."""
        out, result, peaks, bank = self.site_corr.process(rx, msg, msg.frame.acq_time_ns * 1e-9)
        self.gauges["correlation_ms"] = self.site_corr.last_ms
        self.gauges["full_searches"] = self.site_corr.searches
        self.publish(self.pub_for(keys.peaks(rx), pb.CorrelationPeaks), out)
        self.frames_out += 1
        self._after(rx, msg, result, peaks, self.site_corr.stage(bank))

    def _correlate_chunk(self, todo) -> None:
        """Correlate some frames in one pass, publish their peaks, then their events and traces."""
        self.heartbeat()                      # a long batch must not look like a hung process
        try:
            done = [(rx, msg, *res) for (rx, msg, _rec), res in
                    zip(todo, self.stage.process_many([m for _rx, m, _rec in todo]))]
        except Exception:                     # a bad frame among them: frame by frame, each error counted
            from lps.errors import LpsError

            done = []
            for rx, msg, rec in todo:
                self.heartbeat()
                try:
                    done.append((rx, msg, *self.stage.process(msg)))
                except Exception as exc:
                    self.count_error("invalid" if isinstance(exc, LpsError) else "core",
                                     f"{rec.key}: {type(exc).__name__}: {exc}")
        self.gauges["correlation_ms"] = self.stage.last_ms
        for rx, _msg, out, _result, _peaks in done:
            self.publish(self.pub_for(keys.peaks(rx), pb.CorrelationPeaks), out)
            self.frames_out += 1
        for rx, msg, _out, result, peaks in done:
            self._after(rx, msg, result, peaks, self.stage)

    def on_raw(self, msg: pb.RawFrame, rec) -> None:
        """One frame (the batch handler's work for a batch of one)."""
        self.on_batch([(msg, rec)])

    def _after(self, rx: str, msg: pb.RawFrame, result, peaks, stage) -> None:
        """Beacon lost/back events and the decimated traces of one frame."""
        for p in peaks:  # a beacon lost or back is a status change worth a log line
            if self.detected.get((rx, p.beacon_id), True) != p.detected:
                self.event(f"{rx}: beacon {p.beacon_id} " + ("back" if p.detected else f"lost: {p.reason}"),
                           pb.EVENT_INFO if p.detected else pb.EVENT_WARNING)
            self.detected[(rx, p.beacon_id)] = p.detected
        now = time.monotonic()
        if now >= self.next_trace.get(rx, 0.0):
            self.next_trace[rx] = now + self.trace_period_s
            traces = result.to_traces_proto(stage.cell.beacon_ids())
            copy_frame(traces.frame, msg.frame)
            self.publish(self.pub_for(keys.traces(rx), pb.CorrelationTraces), traces)

def main(argv=None) -> int:
    return service_main(CorrelationService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
