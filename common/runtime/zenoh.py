"""The runtime's Zenoh transport: a :class:`common.bus.Bus` plus one sender per QoS class.

Two sessions: the Bus's (liveliness, every subscription, SAFETY publications) and one for
everything else that is published. A router forwards what arrives on one link in order, and
waits up to 50 ms (Zenoh's ``max_wait_before_drop_fragments``) for a stalled subscriber's queue
before it drops a fragmented DROP message: on one shared link, the safety messages behind a big
state would wait with it (measured by ``plcsafe bench congestion``).

A ``put`` with BLOCK congestion control waits while the link or a subscriber behind the router
cannot take more (measured: up to 259 ms with one slow subscriber on a 300 KB state key, see
docs/protocol.md). So no class ever waits behind another:

- SAFETY is put on the service's own thread, the moment the handler returns;
- STATE, SNAPSHOT and BULK are each handed to a sender thread of their own through a bounded
  queue. A full queue drops its oldest sample (counted, logged every 5 s): the loop, and with it
  the safety publications, never blocks. STATE keeps BLOCK on the wire (a short congestion
  loses nothing); SNAPSHOT and BULK are DROP on the wire as well, since their next sample
  replaces the last and a stalled subscriber must not push back through the router.

Messages are encoded on the thread that puts them, so a big state never costs the loop its
encoding either. Thread-safe: a service's writer thread may publish too.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Iterator

import zenoh

from common.bus import BULK, SAFETY, SNAPSHOT, STATE, Bus, Publisher, Received, Shutdown, ZenohOptions, zenoh_config
from common.runtime.api import Input, Liveliness, QoS, RateLimitedLog
from common.runtime.loop import Delivery

log = logging.getLogger("plcsafe.runtime")

__all__ = ["ZenohTransport", "QUEUE_LIMITS", "PRESETS"]

PRESETS: dict[QoS, dict[str, Any]] = {QoS.SAFETY: SAFETY, QoS.STATE: STATE, QoS.SNAPSHOT: SNAPSHOT, QoS.BULK: BULK}
# samples waiting per sender before the oldest is dropped (a few seconds of every service's rate)
QUEUE_LIMITS: dict[QoS, int] = {QoS.STATE: 512, QoS.SNAPSHOT: 64, QoS.BULK: 64}
CLOSE_DRAIN_S = 2.0  # how long close waits for the senders to empty their queues


class _Sender:
    """A thread that puts what is queued for one QoS class, in order."""

    def __init__(self, qos: QoS, limit: int, on_drop: Any):
        self.qos, self.limit, self._on_drop = qos, limit, on_drop
        self._queue: deque[tuple[Publisher, Any]] = deque()
        self._cv = threading.Condition()
        self._closing = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name=f"plcsafe-send-{qos.value}", daemon=True)
        self._thread.start()

    def submit(self, pub: Publisher, msg: Any) -> None:
        with self._cv:
            if len(self._queue) >= self.limit:
                old_pub, _ = self._queue.popleft()
                self._on_drop(old_pub.key, self.qos)
            self._queue.append((pub, msg))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    self._cv.wait()
                if not self._queue:
                    return
                pub, msg = self._queue.popleft()
                self._busy = True
            try:
                pub.put(msg)
            except Exception as exc:  # the session closed under us, or zenoh refused: count, go on
                self._on_drop(pub.key, self.qos, exc)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def drain(self, timeout_s: float) -> bool:
        """Wait until everything queued was put; True when it was."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def close(self) -> None:
        with self._cv:
            self._closing = True
            self._queue.clear()
            self._cv.notify_all()
        self._thread.join(1.0)


class ZenohTransport:
    """The runtime's transport over two Zenoh sessions (see the module docstring)."""

    def __init__(self, opts: ZenohOptions, keys: Any, *, shutdown: Shutdown | None = None):
        self.opts, self.keys = opts, keys
        self.shutdown = shutdown or Shutdown(install=False)
        self.bus: Bus | None = None
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._routes: dict[int, Input | Liveliness] = {}
        self._first: list[Any] = []
        self._pubs: dict[tuple[str, QoS], Publisher] = {}
        self._lock = threading.Lock()
        self._senders: dict[QoS, _Sender] = {}
        self._droplog = RateLimitedLog(log)
        self._data: Any = None  # the session of everything but SAFETY
        self._data_pubs: list[Any] = []  # its declared publishers (undeclared on close)

    # ------------------------------------------------------------------ lifetime

    def open(self, service: str, node_id: str) -> None:
        self.bus = Bus(self.opts, self.keys, service, node_id, shutdown=self.shutdown).__enter__()
        try:
            self._data = zenoh.open(zenoh_config(self.opts))
        except Exception:
            self.bus.close()
            raise
        self._senders = {q: _Sender(q, n, self._dropped) for q, n in QUEUE_LIMITS.items()}

    def close(self) -> None:
        if self.bus is None:
            return
        for sender in self._senders.values():
            if not sender.drain(CLOSE_DRAIN_S):
                log.warning("%s sender: %s s were not enough to put what was queued", sender.qos.value, CLOSE_DRAIN_S)
            sender.close()
        self._senders.clear()
        for (key, _qos), pub in self._pubs.items():
            self.sent[key] = self.sent.get(key, 0) + pub.sent
        for raw in self._data_pubs:
            try:
                raw.undeclare()
            except Exception:  # gone with its session already
                pass
        self._data_pubs.clear()
        self._data.close()
        self._data = None
        self.bus.close()
        self.bus = None

    # ------------------------------------------------------------------ inputs

    def subscribe(self, inp: Input) -> None:
        sub = self.bus.subscribe(inp.key, depth=inp.depth)  # type: ignore[union-attr]
        self._routes[id(sub)] = inp
        if inp.first:
            self._first.append(sub)

    def watch(self, liv: Liveliness) -> None:
        sub = self.bus.watch_liveliness(liv.key)  # type: ignore[union-attr]
        self._routes[id(sub)] = liv

    def wait(self, timeout_s: float) -> Iterator[Delivery]:
        """What arrived within timeout_s, decoded one at a time as the loop takes it (a safety
        sample is handled before the samples behind it are even decoded)."""
        for item in self.bus.poll(timeout_s, first=self._first):  # type: ignore[union-attr]
            inp = self._routes.get(id(item.sub))
            if inp is not None:
                yield _delivery(inp, item)

    # ------------------------------------------------------------------ outputs

    def publisher(self, key: str, qos: QoS) -> Publisher:
        """The declared publisher of (key, QoS), declared on first use."""
        pub = self._pubs.get((key, qos))
        if pub is None:
            with self._lock:
                pub = self._pubs.get((key, qos))
                if pub is None:
                    if qos is QoS.SAFETY:
                        pub = self.bus.publisher(key, SAFETY)  # type: ignore[union-attr]
                    else:
                        raw = self._data.declare_publisher(key, **PRESETS[qos])
                        self._data_pubs.append(raw)
                        pub = Publisher(raw, key)
                    self._pubs[(key, qos)] = pub
        return pub

    def publish(self, key: str, msg: Any, qos: QoS) -> None:
        pub = self.publisher(key, qos)
        if qos is QoS.SAFETY:
            pub.put(msg)
        else:
            self._senders[qos].submit(pub, msg)

    def _dropped(self, key: str, qos: QoS, exc: Exception | None = None) -> None:
        with self._lock:
            self.dropped[key] = n = self.dropped.get(key, 0) + 1
        why = f"put failed: {exc}" if exc is not None else f"the {qos.value} queue was full (a subscriber or the link stalled)"
        self._droplog.warning(f"drop:{key}", time.monotonic_ns(), "dropped a message on %s (%d so far): %s", key, n, why)


def _delivery(inp: Input | Liveliness, item: Received) -> Delivery:
    if item.alive is not None:
        return Delivery(inp, item.key, item.recv_ns, alive=item.alive)
    if item.error is not None:
        return Delivery(inp, item.key, item.recv_ns, error=str(item.error))
    return Delivery(inp, item.key, item.recv_ns, message=item.message)
