"""Two acquisition replicas (``[deployment] replicas = { acquisition = 2 }``) as real processes on the bus: they
share the receivers (a fixed share: each receiver from one process), every receiver's frame_seq runs from 0
without gaps, and every frame of both processes is on the cell's one sync grid."""

from __future__ import annotations

import re
import time
from collections import defaultdict

from conftest import start_service, stop, wait_alive

from lps.bus import keys
from lps.bus.typed import decode_sample
from lps.msg import pb
from services.acquisition import sync_start_ns

PERIOD_S = 0.048


def test_sync_start_is_the_next_multiple_of_the_period():
    p = round(PERIOD_S * 1e9)
    for now in (0, 1, p - 1, p, 10**18 + 12345):
        t0 = sync_start_ns(now, PERIOD_S)
        assert t0 % p == 0 and now <= t0 < now + p


def test_two_acquisition_replicas_share_the_receivers_on_one_sync_grid(router, tmp_path):
    from lps.launcher.fleet_bench import fleet_config

    session, _ = router
    cfg = fleet_config(4, 1.0 / PERIOD_S, "stage", None, tmp_path)
    cfg.write_text(re.sub(r"(?m)^replicas = .*$", "replicas = { acquisition = 2 }", cfg.read_text(), count=1))
    rxs = [f"rx{i:02d}" for i in range(4)]
    raws = defaultdict(list)
    subs = [session.declare_subscriber(keys.raw(rx), lambda s: raws[(m := decode_sample(s, pb.RawFrame).msg)
                                                                    .frame.receiver_id].append(m)) for rx in rxs]
    bc = start_service("beacon_control", cfg, "cell0", tmp_path / "bc.log")
    acqs = []
    try:
        assert wait_alive(session, keys.alive("beacon_control", "cell0"), proc=bc), (tmp_path / "bc.log").read_text()
        for inst in ("r0", "r1"):
            acqs.append((inst, start_service("acquisition", cfg, inst, tmp_path / f"acq-{inst}.log")))
        for inst, proc in acqs:
            assert wait_alive(session, keys.alive("acquisition", inst), timeout_s=60, proc=proc), \
                (tmp_path / f"acq-{inst}.log").read_text()
        deadline = time.monotonic() + 60
        while min(len(raws[rx]) for rx in rxs) < 10 and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        for _inst, proc in acqs:
            stop(proc)
        stop(bc)
        for s in subs:
            s.undeclare()
    logs = "\n".join((tmp_path / f"acq-{inst}.log").read_text() for inst, _ in acqs)
    assert min(len(raws[rx]) for rx in rxs) >= 10, logs
    p = round(PERIOD_S * 1e9)
    for i, rx in enumerate(rxs):
        frames = raws[rx]
        assert {m.header.source for m in frames} == {f"acquisition/r{i % 2}"}        # rxs[i::2] of replica i
        seqs = [m.frame.frame_seq for m in frames]
        assert seqs == list(range(len(seqs))), rx                                   # from 0, no gaps
        assert all(m.frame.acq_time_ns % p == 0 for m in frames), rx                 # the cell's sync grid
        assert all(b.frame.acq_time_ns - a.frame.acq_time_ns == p for a, b in zip(frames, frames[1:]))
