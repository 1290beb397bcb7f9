"""The runtime's loop: one service, one transport, one clock.

:class:`Runtime` owns everything a service used to write for itself around its core: it
declares the inputs on the transport, keeps the timers, dispatches each sample to its handler
(checking its type and owner first), publishes the outputs in order, counts what came and went,
and on the way out publishes the service's last words and closes the transport.

The loop never reads the time itself: a :class:`WallClock` (``time.time_ns``, the clock of
every stamp on the wire) drives it in production, a :class:`VirtualClock` in lockstep
simulation and tests (see :mod:`common.runtime.memory`). ``turn`` is the whole behaviour; ``run``
only waits on the transport between turns.

Never imports zenoh: :func:`run` loads the Zenoh transport when it is called.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, Iterable, Protocol

from common.clock import now_ns as wall_now_ns

from common.runtime.api import Input, Liveliness, Outputs, QoS, RateLimitedLog, Service, Timer, message_owner_mismatch

log = logging.getLogger("plcsafe.runtime")

__all__ = ["Clock", "WallClock", "VirtualClock", "Delivery", "Transport", "Runtime", "run"]

IDLE_WAIT_S = 1.0  # longest wait with no timer due (shutdown wakes the wait anyway)


class Clock(Protocol):
    def now_ns(self) -> int: ...


class WallClock:
    """The wall clock in ns, the clock of every stamp on the wire."""

    def now_ns(self) -> int:
        return wall_now_ns()  # common.clock: with the test-only offset of plcsafe bench faults


class VirtualClock:
    """A clock that moves only when told to (lockstep simulation, tests)."""

    def __init__(self, start_ns: int = 0):
        self._now = int(start_ns)

    def now_ns(self) -> int:
        return self._now

    def set(self, t_ns: int) -> None:
        if t_ns < self._now:
            raise ValueError(f"a virtual clock never goes back ({t_ns} < {self._now})")
        self._now = int(t_ns)


@dataclass
class Delivery:
    """One sample a transport hands to the loop: a message, a decode error, or a liveliness change."""

    inp: Input | Liveliness
    key: str
    recv_ns: int
    message: Any = None
    error: str | None = None
    alive: bool | None = None


class Transport(Protocol):
    """What the runtime needs of a bus (Zenoh in production, memory in lockstep)."""

    sent: dict[str, int]
    dropped: dict[str, int]

    def open(self, service: str, node_id: str) -> None: ...
    def subscribe(self, inp: Input) -> None: ...
    def watch(self, liv: Liveliness) -> None: ...
    def wait(self, timeout_s: float) -> Iterable[Delivery]: ...
    def publish(self, key: str, msg: Any, qos: QoS) -> None: ...
    def close(self) -> None: ...


class _Periodic:
    __slots__ = ("timer", "period_ns", "next_ns")

    def __init__(self, timer: Timer, start_ns: int):
        self.timer, self.period_ns, self.next_ns = timer, int(round(timer.period_s * 1e9)), start_ns  # type: ignore[operator]

    def deadline(self) -> int:
        return self.next_ns

    def fire_if_due(self, now_ns: int) -> Outputs | None:
        if now_ns < self.next_ns:
            return None
        self.next_ns += self.period_ns
        if self.next_ns <= now_ns:  # fell behind (a stall): resume from now, no burst
            self.next_ns = now_ns + self.period_ns
        return self.timer.on(now_ns)


class _Deadline:
    __slots__ = ("timer",)

    def __init__(self, timer: Timer):
        self.timer = timer

    def deadline(self) -> int | None:
        return self.timer.next_ns()  # type: ignore[misc]

    def fire_if_due(self, now_ns: int) -> Outputs | None:
        t = self.timer.next_ns()  # type: ignore[misc]
        if t is None or now_ns < t:
            return None
        return self.timer.on(now_ns)


class Runtime:
    """Runs one service on a transport and a clock; also the service's :class:`Context`.

    Use as ``with Runtime(service, transport, clock) as rt: rt.run(shutdown)`` (wall clock) or
    drive ``rt.turn(...)`` yourself (virtual clock)."""

    def __init__(self, service: Service, transport: Transport, clock: Clock | None = None):
        self.service, self.transport = service, transport
        self.clock: Clock = clock or WallClock()
        self.node_id = service.node_id
        self.received: dict[str, int] = {}
        self.invalid: dict[str, int] = {}
        self.turns = 0
        self.stop_requested = False
        self.ratelog = RateLimitedLog(logging.getLogger(f"plcsafe.{service.name}"))
        self._timers: list[_Periodic | _Deadline] = []
        self._open = False

    # ---------------------------------------------------------------- Context

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def publish(self, key: str, msg: Any, qos: QoS) -> None:
        self.transport.publish(key, msg, qos)

    def request_stop(self) -> None:
        self.stop_requested = True

    def bus(self) -> Any:
        return getattr(self.transport, "bus", None)  # ZenohTransport's Bus; memory transports have none

    # ---------------------------------------------------------------- lifetime

    def __enter__(self) -> "Runtime":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> None:
        """Open the transport, declare every input, start the timers, publish ``start``."""
        svc = self.service
        self.transport.open(svc.name, svc.node_id)
        self._open = True
        try:
            svc.attach(self)
            for inp in svc.inputs():
                if isinstance(inp, Liveliness):
                    self.transport.watch(inp)
                else:
                    self.transport.subscribe(inp)
            now = self.clock.now_ns()
            for timer in svc.timers():
                self._timers.append(_Periodic(timer, now) if timer.period_s is not None else _Deadline(timer))
            self.emit(svc.start(now))
        except BaseException:  # a service that cannot start: still close the sessions (or exit hangs)
            self.close()
            raise

    def close(self) -> None:
        """Publish the service's last outputs, close the transport, log the counters (idempotent)."""
        if not self._open:
            return
        self._open = False
        try:
            self.emit(self.service.stop(self.clock.now_ns()))
        finally:
            self.transport.close()
            extra = self.service.summary()
            log.info(
                "%s %s down after %d turns: received %s, invalid %s, sent %s, dropped %s%s",
                self.service.name, self.node_id, self.turns, _total(self.received), _total(self.invalid),
                _total(self.transport.sent), _total(self.transport.dropped), f"; {extra}" if extra else "",
            )

    # ---------------------------------------------------------------- the loop

    def next_deadline_ns(self) -> int | None:
        """The earliest timer deadline (None: no timer armed)."""
        deadlines = [d for d in (t.deadline() for t in self._timers) if d is not None]
        return min(deadlines) if deadlines else None

    def emit(self, outputs: Outputs) -> None:
        """Publish outputs in order; a callable item runs once everything before it went out."""
        for item in outputs:
            if callable(item):
                self.emit(item(self.clock.now_ns()))
            else:
                key, msg, qos = item
                self.transport.publish(key, msg, qos)

    def dispatch(self, d: Delivery) -> None:
        """Hand one sample to its handler (or to ``on_invalid``) and publish what it returns."""
        inp = d.inp
        self.received[d.key] = self.received.get(d.key, 0) + 1
        if isinstance(inp, Liveliness):
            self.emit(inp.on(d.key, bool(d.alive), d.recv_ns))
            return
        reason = d.error if d.error is not None else message_owner_mismatch(inp, d.message)
        if reason is None:
            self.emit(inp.on(d.message, d.recv_ns))
            return
        self.invalid[d.key] = self.invalid.get(d.key, 0) + 1
        if d.error is None:  # decode errors are logged by the transport already
            self.ratelog.warning(f"invalid:{d.key}", d.recv_ns, "dropped a message on %s (%d so far): %s",
                                 d.key, self.invalid[d.key], reason)
        self.emit(self.service.on_invalid(inp, d.key, reason, d.recv_ns))

    def turn(self, deliveries: Iterable[Delivery]) -> None:
        """One turn: every sample, then ``advance``, then every timer that is due."""
        self.turns += 1
        for d in deliveries:
            self.dispatch(d)
        now = self.clock.now_ns()
        self.emit(self.service.advance(now))
        for timer in self._timers:
            outs = timer.fire_if_due(now)
            if outs:
                self.emit(outs)

    def run(self, shutdown: Any = None, ready: threading.Event | None = None) -> int:
        """Turn until shutdown (a :class:`common.bus.Shutdown`) or a stop request; exit code 0."""
        if ready is not None:
            ready.set()
        while not self.stop_requested and not (shutdown is not None and shutdown.is_set()):
            deadline = self.next_deadline_ns()
            now = self.clock.now_ns()
            timeout_s = IDLE_WAIT_S if deadline is None else min(IDLE_WAIT_S, max(0.0, (deadline - now) / 1e9))
            self.turn(self.transport.wait(timeout_s))
        return 0


def _total(counts: dict[str, int]) -> int:
    return sum(counts.values())


def run(service: Service, opts: Any, *, shutdown: Any = None, ready: threading.Event | None = None) -> int:
    """The entry point of every service: run ``service`` on Zenoh (``opts``, a
    :class:`common.bus.ZenohOptions`) and the wall clock until SIGINT/SIGTERM (``shutdown``)
    or the service asks to stop; returns the exit code. ``ready`` is set once the service is
    on the bus and has published its first outputs."""
    from common.bus import Shutdown
    from common.realtime import settle_heap
    from common.runtime.zenoh import ZenohTransport

    shutdown = shutdown or Shutdown(install=False)
    transport = ZenohTransport(opts, service.keys, shutdown=shutdown)
    with Runtime(service, transport, WallClock()) as rt:
        settle_heap()  # the service's long-lived state is built: out of the collector's reach
        return rt.run(shutdown, ready)
