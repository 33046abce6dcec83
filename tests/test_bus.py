"""Real zenoh sessions between real processes on 127.0.0.1: typed round trips, liveliness, queries."""

import subprocess
import sys
import time

from lps.bus import keys
from lps.bus.typed import decode_sample
from lps.errors import DecodeError
from lps.msg import pb

PUBLISHER = r"""
import sys, time
from lps.bus.session import open_peer
from lps.bus.typed import TypedPublisher
from lps.msg import pb
s = open_peer()
pub = TypedPublisher(s, "lps/v1/rx/rx9/fix/ml", pb.Fix, "test/pub")
tok = s.liveliness().declare_token("lps/v1/alive/test/pub")
assert pub.wait_for_subscribers(10), "no subscriber"
for i in range(50):
    pub.put(pb.Fix(method="ml", reason=str(i)))
time.sleep(1.0)
s.close()
"""


def test_typed_round_trip_between_processes(router):
    session, _ = router
    got = []
    sub = session.declare_subscriber("lps/v1/rx/*/fix/*", lambda s: got.append(decode_sample(s, pb.Fix)))
    alive = []
    live = session.liveliness().declare_subscriber("lps/v1/alive/**", lambda s: alive.append((str(s.key_expr), s.kind)))
    proc = subprocess.run([sys.executable, "-c", PUBLISHER], timeout=60, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    time.sleep(0.3)
    assert [r.msg.reason for r in got] == [str(i) for i in range(50)]
    seqs = [r.msg.header.topic_seq for r in got]
    assert seqs == list(range(50))                       # contiguous: nothing lost at start-up
    assert {r.msg.header.epoch for r in got} and got[0].msg.header.source == "test/pub"
    assert got[0].encoding == "application/protobuf;lps.v1.Fix"
    # the token appeared and disappeared with the process (health)
    kinds = [k for key, k in alive if key == "lps/v1/alive/test/pub"]
    assert len(kinds) == 2 and str(kinds[0]) != str(kinds[1])
    sub.undeclare()
    live.undeclare()


def test_decode_rejects_wrong_type_and_garbage(router):
    session, endpoint = router
    from lps.bus.session import open_peer

    peer = open_peer(connect=[endpoint])
    errors = []

    def on(sample):
        try:
            decode_sample(sample, pb.RawFrame)
        except DecodeError as exc:
            errors.append(str(exc))

    session.declare_subscriber("lps/v1/rx/x/raw", on)
    time.sleep(0.3)
    import zenoh

    peer.put("lps/v1/rx/x/raw", pb.Fix(method="ml").SerializeToString(),
             encoding=zenoh.Encoding("application/protobuf;lps.v1.Fix"))
    peer.put("lps/v1/rx/x/raw", b"\xff\xff\xff", encoding=zenoh.Encoding("application/protobuf;lps.v1.RawFrame"))
    peer.put("lps/v1/rx/x/raw", b"{}", encoding=zenoh.Encoding("application/json"))
    time.sleep(0.5)
    peer.close()
    assert len(errors) == 3
    assert "expected lps.v1.RawFrame" in errors[0]
    assert "do not decode" in errors[1]
    assert "names no protobuf message type" in errors[2]


def test_keys_are_versioned_and_ids_checked():
    assert keys.raw("rx0") == "lps/v1/rx/rx0/raw"
    assert keys.fix("rx0", "ml") == "lps/v1/rx/rx0/fix/ml"
    import pytest

    from lps.errors import ConfigError

    with pytest.raises(ConfigError):
        keys.check_id("instance", "rx/0")
