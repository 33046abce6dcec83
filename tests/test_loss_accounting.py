"""Loss accounting from topic_seq that a forged header cannot inflate (lps.bus.sequence, Service._check_sequence)."""

from __future__ import annotations

import threading
import time

import pytest

from lps.bus.sequence import SequenceTracker
from lps.bus.service import Service
from lps.bus.session import open_peer
from lps.bus.typed import TypedPublisher
from lps.config import load_deployment
from lps.msg import pb


def test_genuine_gaps_are_counted():
    tr = SequenceTracker(queue_size=16)
    t = 0.0
    for seq in (0, 1, 2, 5, 6, 10):          # 2 + 3 missing, at 20 Hz
        t += 0.05 if seq < 5 else 0.05 * (seq - 4)
        tr.observe("k", "src", 1, seq, t)
    assert tr.missed == 5 and tr.anomalies == 0


def test_forged_jump_is_one_anomaly_and_the_genuine_numbering_goes_on():
    tr = SequenceTracker(queue_size=256)
    t = 0.0
    for seq in range(50):
        tr.observe("k", "src", 1, seq, t)
        t += 0.05
    assert tr.observe("k", "src", 1, 49 + 10**9, t) == (0, True)      # forged
    for seq in range(50, 60):                                          # genuine continues: no new count
        t += 0.05
        assert tr.observe("k", "src", 1, seq, t) == (0, False)
    t += 0.05
    assert tr.observe("k", "src", 1, 62, t) == (2, False)              # and its losses still count
    assert tr.missed == 2 and tr.anomalies == 1
    assert tr.observe("k", "src", 1, 3, t + 0.05) == (0, True)         # backwards: an anomaly too


def test_long_outage_is_a_loss_not_an_anomaly():
    """The bound grows with the time since the last message at the stream's own rate."""
    tr = SequenceTracker(queue_size=8)
    for seq in range(21):
        tr.observe("k", "src", 1, seq, seq * 0.05)                     # 20 Hz for 1 s
    assert tr.observe("k", "src", 1, 20 + 1201, 1.0 + 60.0) == (1200, False)   # 60 s outage
    assert tr.observe("k", "src", 1, 1221 + 500, 61.05) == (0, True)           # 500 in 50 ms: no


def test_local_drops_are_not_counted_again():
    tr = SequenceTracker(queue_size=4)
    tr.observe("k", "src", 1, 0, 0.0)
    for _ in range(3):
        tr.note_local_drop("k")
    assert tr.observe("k", "src", 1, 5, 0.1) == (1, False)             # 4 gone: 3 ours, 1 remote
    assert tr.local_drops == 3 and tr.missed == 1


class _Sink(Service):
    name = "sinktest"

    def setup(self) -> None:
        self.got = 0
        self.subscribe("lps/v1/rx/rx0/fix/ml", pb.Fix, self._on)

    def _on(self, msg, rec) -> None:
        self.got += 1


@pytest.fixture
def deployment(tmp_path):
    cfg = tmp_path / "d.toml"
    cfg.write_text('[deployment]\nname = "seqtest"\nservices = []\n')
    return load_deployment(cfg)


def test_forged_header_on_the_bus_is_one_anomaly(router, deployment):
    """A real service on a real zenoh bus: 40 genuine Fixes, one forged with topic_seq + 10⁹ from the same
    source and epoch, 40 more genuine with 2 lost on the way: missed 2, one seq_anomaly."""
    _, endpoint = router
    session = open_peer(connect=[endpoint])
    svc = _Sink(deployment, "main", session=session)
    runner = threading.Thread(target=svc.run, daemon=True)      # the service's own loop, off the main thread
    runner.start()
    pubs = open_peer(connect=[endpoint])
    try:
        pub = TypedPublisher(pubs, "lps/v1/rx/rx0/fix/ml", pb.Fix, "pose/rx0")
        assert pub.wait_for_subscribers(10)
        forger = TypedPublisher(pubs, "lps/v1/rx/rx0/fix/ml", pb.Fix, "pose/rx0", epoch_ns=pub.epoch_ns)
        for _ in range(40):
            pub.put(pb.Fix(method="ml"))
            time.sleep(0.005)
        forger.seq = pub.seq + 10**9
        forger.put(pb.Fix(method="ml"))
        for i in range(42):
            if i in (10, 11):
                pub.seq += 1                 # two genuine messages lost on the way
                continue
            pub.put(pb.Fix(method="ml"))
            time.sleep(0.005)
        deadline = time.monotonic() + 10
        while svc.got < 81 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        svc.stop()
        runner.join(5)
        pubs.close()
        session.close()
    assert svc.got == 81
    assert svc.errors["missed"] == 2
    assert svc.errors["seq_anomaly"] == 1

