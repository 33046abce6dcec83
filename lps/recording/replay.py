"""``lps replay FILE.mcap [--speed X | --fast]``: publish a recording back onto the bus.

Every message goes out on its recorded key with its recorded bytes and the encoding that names its
type, at the recorded pace scaled by ``--speed`` (or as fast as possible with ``--fast``). Point
services at the same bus to re-run them live on recorded data.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from lps.bus.session import open_peer
from lps.errors import LpsError
from lps.msg import ENCODING_PREFIX
from lps.recording.reader import RecordReader


def replay(path, session: zenoh.Session, speed: float | None = 1.0, topics=None, wait_s: float = 5.0) -> int:
    reader = RecordReader(path)
    pubs: dict[tuple[str, str], zenoh.Publisher] = {}
    n = 0
    t_first = None
    wall0 = time.monotonic()
    for rec in reader.records(set(topics) if topics else None):
        key = (rec.topic, rec.type_name)
        if key not in pubs:
            # BLOCK: at --fast a burst would otherwise overflow the transmission queue and be dropped
            pubs[key] = session.declare_publisher(rec.topic, encoding=zenoh.Encoding(ENCODING_PREFIX + rec.type_name),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + wait_s   # nothing lost while routes form
            while not pubs[key].matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
        if speed and t_first is not None:
            due = wall0 + (rec.log_time_ns - t_first) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if t_first is None:
            t_first = rec.log_time_ns
            wall0 = time.monotonic()
        pubs[key].put(rec.payload, encoding=zenoh.Encoding(ENCODING_PREFIX + rec.type_name))
        n += 1
    if reader.truncated:
        print(f"lps replay: {path} is cut ({reader.error}); replayed up to its last complete chunk", file=sys.stderr)
    return n


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="lps replay", description=__doc__.splitlines()[0])
    p.add_argument("recording")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    g.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--topics", nargs="*", help="only these keys")
    p.add_argument("--connect", default=None, help="zenoh endpoint (default LPS_ZENOH_CONNECT or the peer config)")
    p.add_argument("--identity", default=None, help="on a secured bus (tls/ endpoint): the identity whose "
                   "certificate to present, e.g. operator.main (LPS_CREDENTIALS or credentials/)")
    args = p.parse_args(argv)
    if not args.fast and args.speed <= 0:
        raise LpsError("--speed must be positive")
    session = open_peer(connect=[args.connect] if args.connect else None, identity=args.identity)
    try:
        n = replay(args.recording, session, None if args.fast else args.speed, args.topics)
    finally:
        session.close()
    print(f"replayed {n} messages from {args.recording}", file=sys.stderr)
    return 0
