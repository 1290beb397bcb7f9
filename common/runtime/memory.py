"""An in-memory transport and a lockstep driver: the same services, a virtual clock, no Zenoh.

:class:`MemoryBus` stands for the router: every :class:`MemoryTransport` on it sees what the
others publish on the keys it declared (wildcards ``*`` and ``**`` as in Zenoh), encoded and
decoded by the real codec, delivered with the virtual time of publication, and the liveliness
tokens of the services on it. :func:`lockstep` turns every runtime at the current virtual time
until nothing is left to deliver, then moves the clock to the earliest timer deadline.

Delivery is immediate and lossless; a model of link delay belongs to the caller (DESIGN §7:
the lockstep loop adds its modelled delays on top of this).
"""

from __future__ import annotations

import functools
import threading
from collections import deque
from typing import Any, Iterable

from common.errors import DecodeError
from common.messages import decode, encode
from common.runtime.api import Input, Liveliness, QoS
from common.runtime.loop import Clock, Delivery, Runtime, VirtualClock

__all__ = ["MemoryBus", "MemoryTransport", "key_matches", "lockstep"]


@functools.lru_cache(maxsize=4096)
def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style matching of a concrete key against an expression with ``*`` and ``**``."""
    p, k = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and (p[i] == "*" or p[i] == k[j]) and match(i + 1, j + 1)

    return match(0, 0)


class MemoryBus:
    """The shared medium of several in-memory transports (one process, one clock)."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.transports: list["MemoryTransport"] = []
        self.tokens: set[str] = set()
        self._lock = threading.Lock()

    def put(self, key: str, payload: bytes) -> None:
        now = self.clock.now_ns()
        for t in list(self.transports):
            t._offer(key, now, payload=payload)

    def token(self, key: str, alive: bool) -> None:
        (self.tokens.add if alive else self.tokens.discard)(key)
        now = self.clock.now_ns()
        for t in list(self.transports):
            t._offer(key, now, alive=alive)


class MemoryTransport:
    """A transport on a :class:`MemoryBus` (the same contract as the Zenoh one)."""

    def __init__(self, bus: MemoryBus, keys: Any):
        self.bus, self.keys = bus, keys
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._subs: list[tuple[Input | Liveliness, deque]] = []
        self._seq = 0
        self._token: str | None = None
        self._lock = threading.Lock()

    def open(self, service: str, node_id: str) -> None:
        self.bus.transports.append(self)
        self._token = self.keys.alive(service, node_id)
        self.bus.token(self._token, True)

    def close(self) -> None:
        if self in self.bus.transports:
            self.bus.transports.remove(self)
        if self._token is not None:
            self.bus.token(self._token, False)
            self._token = None

    def subscribe(self, inp: Input) -> None:
        self._subs.append((inp, deque(maxlen=inp.depth)))

    def watch(self, liv: Liveliness) -> None:
        q: deque = deque()
        self._subs.append((liv, q))
        now = self.bus.clock.now_ns()
        for key in sorted(self.bus.tokens):  # history, as Zenoh's liveliness subscriber gives it
            if key_matches(liv.key, key):
                q.append(self._item(key, now, None, True))

    def _item(self, key: str, now: int, payload: bytes | None, alive: bool | None) -> tuple:
        self._seq += 1
        return (self._seq, key, now, payload, alive)

    def _offer(self, key: str, now: int, *, payload: bytes | None = None, alive: bool | None = None) -> None:
        with self._lock:
            for inp, q in self._subs:
                if isinstance(inp, Liveliness) != (alive is not None):
                    continue
                if key_matches(inp.key, key):
                    q.append(self._item(key, now, payload, alive))

    def pending(self) -> bool:
        return any(q for _, q in self._subs)

    def wait(self, timeout_s: float) -> list[Delivery]:
        """What is queued, in arrival order, ``first`` inputs ahead (never waits: time is virtual)."""
        with self._lock:
            items = [(inp, q.popleft()) for inp, q in self._subs for _ in range(len(q))]
        items.sort(key=lambda it: (not getattr(it[0], "first", False), it[1][0]))
        out = []
        for inp, (_seq, key, now, payload, alive) in items:
            if alive is not None:
                out.append(Delivery(inp, key, now, alive=alive))
                continue
            try:
                out.append(Delivery(inp, key, now, message=decode(payload)))
            except DecodeError as err:
                out.append(Delivery(inp, key, now, error=str(err)))
        return out

    def publish(self, key: str, msg: Any, qos: QoS) -> None:
        payload = encode(msg)
        with self._lock:
            self.sent[key] = self.sent.get(key, 0) + 1
        self.bus.put(key, payload)


def lockstep(runtimes: Iterable[Runtime], clock: VirtualClock, until_ns: int) -> None:
    """Drive runtimes on a :class:`MemoryBus` in virtual time until ``until_ns`` (inclusive).

    At each instant every runtime turns until no sample is left to deliver; then the clock
    moves to the earliest timer deadline of any of them (or ends)."""
    rts = list(runtimes)
    while True:
        for _ in range(1000):  # a bound on ping-pong within one instant
            for rt in rts:
                rt.turn(rt.transport.wait(0.0))
            if not any(rt.transport.pending() for rt in rts):  # type: ignore[attr-defined]
                break
        else:
            raise RuntimeError(f"services kept messaging each other at t={clock.now_ns()} ns without time passing")
        if any(rt.stop_requested for rt in rts):
            return
        deadlines = [d for d in (rt.next_deadline_ns() for rt in rts) if d is not None]
        now = clock.now_ns()
        nxt = min(deadlines) if deadlines else None
        if nxt is None or nxt > until_ns:
            return
        clock.set(max(now, nxt))
        if nxt <= now:  # a deadline in the past that did not fire: step 1 ns so time moves
            clock.set(now + 1)
