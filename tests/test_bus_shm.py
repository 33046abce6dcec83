"""The sessions' shared-memory pool (lps.bus.session._shm_pool): smaller than zenoh's default unless the
config file chooses its own; LPS_ZENOH_SHM_POOL_MB overrides; large messages still arrive whole through
a pool smaller than a burst (zenoh copies over the link what does not fit)."""

import json
import threading
import time

import pytest

from lps.bus import session as S
from lps.errors import ConfigError

POOL = "transport/shared_memory/transport_optimization/pool_size"


def _pool(cfg) -> int:
    return json.loads(cfg.get_json(POOL))


def test_default_pool_is_ours_for_peers_and_routers(monkeypatch):
    monkeypatch.delenv("LPS_ZENOH_SHM_POOL_MB", raising=False)
    assert _pool(S.peer_config()) == S.SHM_POOL_BYTES < S.ZENOH_DEFAULT_SHM_POOL
    assert _pool(S.router_config()) == S.SHM_POOL_BYTES


def test_a_file_that_sets_its_pool_keeps_it(tmp_path, monkeypatch):
    monkeypatch.delenv("LPS_ZENOH_SHM_POOL_MB", raising=False)
    f = tmp_path / "peer.json5"
    f.write_text('{ mode: "peer", transport: { shared_memory: { transport_optimization: { pool_size: 8388608 } } } }')
    assert _pool(S.peer_config(f)) == 8 << 20


def test_environment_overrides_and_zero_disables(monkeypatch):
    monkeypatch.setenv("LPS_ZENOH_SHM_POOL_MB", "2")
    assert _pool(S.peer_config()) == 2 << 20
    monkeypatch.setenv("LPS_ZENOH_SHM_POOL_MB", "0")
    assert json.loads(S.peer_config().get_json("transport/shared_memory/enabled")) is False
    monkeypatch.setenv("LPS_ZENOH_SHM_POOL_MB", "lots")
    with pytest.raises(ConfigError):
        S.peer_config()


def test_a_burst_larger_than_the_pool_arrives_whole(monkeypatch):
    """200 raw-frame-sized messages (14 MB) published at once through 1 MiB pools: every one arrives,
    byte for byte (what the pool cannot hold goes as a copy)."""
    monkeypatch.setenv("LPS_ZENOH_SHM_POOL_MB", "1")
    import zenoh

    ep = S.loopback_endpoint(S.free_tcp_port())
    router = S.open_router(listen=[ep])
    a, b = S.open_peer(connect=[ep]), S.open_peer(connect=[ep])
    got, done = {}, threading.Event()
    n, size = 200, 70_000

    def on(sample):
        data = sample.payload.to_bytes()
        got[data[:4]] = data
        if len(got) == n:
            done.set()

    try:
        sub = b.declare_subscriber("lps/v1/test/shm", on)
        pub = a.declare_publisher("lps/v1/test/shm", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        payloads = [i.to_bytes(4, "little") + bytes([i % 251]) * (size - 4) for i in range(n)]
        for p in payloads:
            pub.put(p)
        assert done.wait(30), f"{len(got)} of {n} arrived"
        assert all(got[p[:4]] == p for p in payloads)
        sub.undeclare()
    finally:
        for s in (a, b, router):
            s.close()
