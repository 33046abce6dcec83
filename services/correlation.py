"""Correlation: raw frames → correlation peaks and ratios per beacon (thesis §4.1, Eqs. 4.3-4.4).

One process per receiver. The bank is built from the cell configuration (codes, shifts, carrier)
and rebuilt when beacon control publishes a new version. Correlation functions are published,
decimated, for the viewer (``[correlation] trace_rate_hz``).
"""

from __future__ import annotations

import time

import numpy as np

from lps.acquisition.frame import RawFrameData
from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.bus.service import Service, service_main
from lps.config import reject_unknown, take
from lps.correlation import CorrelationBank, detect
from lps.msg import pb
from services._common import cell_id, copy_frame, fetch_cell


class CorrelationService(Service):
    """Correlate each raw frame with every beacon's code and publish the peaks."""

    name = "correlation"

    @classmethod
    def default_instance(cls, dep) -> str:
        return dep.receivers[0] if dep.receivers else "rx0"

    def setup(self) -> None:
        t = self.deployment.table("correlation")
        reject_unknown(t, {"trace_rate_hz", "search_halfwidth", "min_snr_db", "min_psr_db"}, "correlation")
        self.trace_period_s = 1.0 / take(t, "trace_rate_hz", float, 2.0, where="correlation")
        self.halfwidth = take(t, "search_halfwidth", int, None, where="correlation")
        self.detect_kwargs = {}
        for k in ("min_snr_db", "min_psr_db"):
            if k in t:
                self.detect_kwargs[k] = take(t, k, float, where="correlation")
        self._build(fetch_cell(self))
        self.subscribe(keys.raw(self.instance), pb.RawFrame, self.on_raw)
        self.subscribe(keys.cell_config(cell_id(self)), pb.CellConfig, self.on_cell)
        self.peaks_pub = self.publisher(keys.peaks(self.instance), pb.CorrelationPeaks)
        self.traces_pub = self.publisher(keys.traces(self.instance), pb.CorrelationTraces)
        self.next_trace = 0.0
        self.detected: dict[str, bool] = {}

    def _build(self, cell: CellConfig) -> None:
        self.cell = cell
        self.bank = CorrelationBank(cell.waveforms(), cell.frame_samples, expected_lags=cell.expected_lags(),
                                    search_halfwidth=self.halfwidth)

    def on_cell(self, msg: pb.CellConfig, _rec) -> None:
        if msg.version != self.cell.version:
            self._build(CellConfig.from_proto(msg))
            self.event(f"cell configuration version {msg.version} loaded")

    def on_raw(self, msg: pb.RawFrame, _rec) -> None:
        frame = RawFrameData.from_proto(msg)
        t0 = time.perf_counter()
        volts = frame.volts()
        n = self.cell.frame_samples
        if volts.shape[1] < n:  # a short frame still correlates: pad, and say so in the quality record
            volts = np.pad(volts, ((0, 0), (0, n - volts.shape[1])))
        elif volts.shape[1] > n:
            volts = volts[:, :n]
        result = self.bank.correlate(volts)
        peaks = detect(result, self.cell.beacon_ids(), expected_lags=self.cell.expected_lags(),
                       saturated=frame.saturation(), **self.detect_kwargs)
        self.gauges["correlation_ms"] = (time.perf_counter() - t0) * 1e3
        out = pb.CorrelationPeaks(cell_version=self.cell.version)
        copy_frame(out.frame, msg.frame)
        for p in peaks:
            out.peaks.append(p.to_proto())
            if self.detected.get(p.beacon_id, True) != p.detected:
                self.event(f"beacon {p.beacon_id} {'back' if p.detected else 'lost'}"
                           + ("" if p.detected else f": {p.reason}"), pb.EVENT_INFO if p.detected else pb.EVENT_WARNING)
            self.detected[p.beacon_id] = p.detected
        self.publish(self.peaks_pub, out)
        now = time.monotonic()
        if now >= self.next_trace:
            self.next_trace = now + self.trace_period_s
            tr = result.to_traces_proto(self.cell.beacon_ids())
            copy_frame(tr.frame, msg.frame)
            self.publish(self.traces_pub, tr)


def main(argv=None) -> int:
    return service_main(CorrelationService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
