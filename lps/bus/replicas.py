"""Which replica of a stage serves which receiver: rendezvous hashing over the live replicas.

Every replica of a stage (``pose/r0``, ``pose/r1``, … on any host of the zenoh network) holds a
liveliness token ``lps/v1/alive/<stage>/<instance>`` and watches the tokens of its peers. Each
receiver goes to the live replica with the highest score ``h(replica, receiver)`` (highest random
weight, Thaler & Ravishankar 1998): every replica computes the same assignment from the same set,
with nothing in between; when a replica's token goes (its process died, or its session's lease
expired), only its receivers move, each to its next-highest replica, and when it comes back they
move back. zenoh drops the token of a process whose TCP session closes at once; a host that
vanishes is noticed when the session lease expires (``transport/link/tx/lease`` in the zenoh
config, 10 s by default).
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Iterable

import zenoh

from lps.bus import keys


def score(replica: str, receiver: str) -> int:
    """The rendezvous weight of (replica, receiver): 64 bits of BLAKE2b, the same on every host."""
    return int.from_bytes(hashlib.blake2b(f"{replica}\x00{receiver}".encode(), digest_size=8).digest(), "big")


def owner(receiver: str, replicas: Iterable[str]) -> str | None:
    """The replica serving ``receiver`` among ``replicas`` (None when there is none)."""
    best = None
    for r in replicas:
        s = (score(r, receiver), r)
        if best is None or s > best:
            best = s
    return None if best is None else best[1]


def assignment(receivers: Iterable[str], replicas: Iterable[str]) -> dict[str, list[str]]:
    """Receivers per replica (every replica listed, possibly with none)."""
    reps = sorted(set(replicas))
    out: dict[str, list[str]] = {r: [] for r in reps}
    for rx in sorted(set(receivers)):
        o = owner(rx, reps)
        if o is not None:
            out[o].append(rx)
    return out


class ReplicaSet:
    """The live replicas of one stage, from their liveliness tokens.

    ``on_change(replicas)`` is called (on a zenoh thread) with the new set whenever a token of
    the stage appears or goes; ``exclude`` drops instances that are not replicas (e.g. the
    receiver-named instances of the one-process-per-receiver layout).
    """

    def __init__(self, session: zenoh.Session, service: str, me: str,
                 on_change: Callable[[frozenset[str]], None], exclude: Callable[[str], bool] = lambda _i: False):
        self.service = service
        self.me = me
        self._on_change = on_change
        self._exclude = exclude
        self._lock = threading.Lock()
        self._live: set[str] = {me}
        prefix = keys.alive(service, "")
        self._prefix = prefix
        self._sub = session.liveliness().declare_subscriber(keys.alive(service, "*"), self._on_sample, history=True)

    @property
    def live(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._live)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if not key.startswith(self._prefix):
            return
        inst = key[len(self._prefix):]
        if not inst or "/" in inst or self._exclude(inst):
            return
        with self._lock:
            before = set(self._live)
            if sample.kind == zenoh.SampleKind.DELETE:
                if inst != self.me:         # our own token: we are alive as long as this runs
                    self._live.discard(inst)
            else:
                self._live.add(inst)
            now = frozenset(self._live)
        if now != before:
            self._on_change(now)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
