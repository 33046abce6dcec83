"""Bounded work per message (lps.bus.limits): absurd sizes are refused at decode, before any work."""

from __future__ import annotations

import time

import pytest

from lps.beacons.cell import CellConfig, default_cell
from lps.bus import limits
from lps.bus.limits import LimitError, check
from lps.msg import pb


def _huge_cell(n_beacons=1000) -> pb.CellConfig:
    msg = default_cell().to_proto()
    template = msg.beacons[0]
    for i in range(n_beacons - len(msg.beacons)):
        b = msg.beacons.add()
        b.CopyFrom(template)
        b.id = f"X{i}"
    return msg


def test_thousand_beacon_cell_refused_fast():
    msg = _huge_cell()
    t0 = time.perf_counter()
    with pytest.raises(LimitError, match=r"CellConfig.beacons has 1000 entries, more than the limit 64"):
        CellConfig.from_proto(msg)
    dt = time.perf_counter() - t0
    print(f"1000-beacon CellConfig refused in {dt * 1e3:.2f} ms")
    assert dt < 1.0


def test_default_cell_and_messages_within_limits():
    cell = default_cell()
    assert CellConfig.from_proto(cell.to_proto()).beacons == cell.beacons
    raw = pb.RawFrame(n_channels=3, n_samples=11510, samples=b"\x00" * (3 * 11510 * 2))
    raw.gains.extend([1.0, 1.0, 1.0])
    check(raw)


@pytest.mark.parametrize("msg, field", [
    (pb.RawFrame(n_samples=limits.MAX_SAMPLES_PER_CHANNEL + 1), "RawFrame.n_samples"),
    (pb.RawFrame(n_channels=100), "RawFrame.n_channels"),
    (pb.CellConfig(code_length=10 ** 6), "CellConfig.code_length"),
    (pb.Fix(method="m" * 10_000), "Fix.method"),
    (pb.Event(text="e" * 5000), "Event.text"),
    (pb.Fix(covariance=[0.0] * 37), "Fix.covariance"),
])
def test_each_bound_names_its_field(msg, field):
    with pytest.raises(LimitError, match=field.replace(".", r"\.")):
        check(msg)


def test_nested_and_repeated_bounds():
    ip = pb.ImagePoints()
    for i in range(limits.MAX_BEACONS + 1):
        ip.points.add(beacon_id=f"B{i}")
    with pytest.raises(LimitError, match="ImagePoints.points has 65 entries"):
        check(ip)
    cell = pb.CellConfig()
    cell.codes.add().chips.extend([1] * (limits.MAX_CODE_LENGTH + 1))
    with pytest.raises(LimitError, match=r"CellConfig.codes\[0\].chips has 4096 entries"):
        check(cell)
    st = pb.ServiceStatus()
    for i in range(limits.MAX_MAP_ENTRIES + 1):
        st.gauges[f"g{i}"] = 1.0
    with pytest.raises(LimitError, match="ServiceStatus.gauges"):
        check(st)
    peaks = pb.CorrelationPeaks()
    peaks.peaks.add(beacon_id="B" * 200)
    with pytest.raises(LimitError, match=r"CorrelationPeaks.peaks\[0\].beacon_id has 200 characters"):
        check(peaks)


def test_limits_follow_the_code_families():
    from lps.codes import FAMILIES, family_lengths, family_size

    assert limits.MAX_CODE_LENGTH == max(max(family_lengths(f)) for f in FAMILIES)
    assert limits.MAX_CODES == max(family_size(f, n) for f in FAMILIES for n in family_lengths(f))
    assert limits.MAX_BEACONS == limits.MAX_CODES


def test_size_skip_never_hides_an_excess():
    """check() skips fields that cannot exceed their limit within the message's byte size; one entry or
    character over any limit is still caught, at the payload size decode_sample passes."""
    raw = pb.RawFrame()
    raw.gains.extend([1.0] * (limits.MAX_CHANNELS + 1))
    peaks = pb.CorrelationPeaks()
    peaks.peaks.add(beacon_id="B" * (limits.MAX_ID_CHARS + 1))
    ip = pb.ImagePoints()
    for i in range(limits.MAX_BEACONS + 1):
        ip.points.add()
    for msg, field in ((raw, "RawFrame.gains"), (peaks, r"CorrelationPeaks.peaks\[0\].beacon_id"),
                       (ip, "ImagePoints.points")):
        with pytest.raises(LimitError, match=field):
            check(msg, n_bytes=len(msg.SerializeToString()))
