"""What a service declares to the runtime, and what it hands back: no Zenoh, no threads.

A service is a pure core behind a small class that says what it listens to and when it wakes:

- :class:`Input`: a key, the message type expected on it, how many samples wait (``depth=None``
  queues every one; a number keeps only the newest), whether it jumps the queue (``first``),
  and the handler ``on(msg, now_ns) -> Outputs``. A sample that fails to decode, has the wrong
  type or names another owner than its key (``owner=("robot", "r1")``) never reaches the
  handler: the runtime counts it, logs it (rate-limited) and calls ``on_invalid``.
- :class:`Liveliness`: liveliness tokens under a key; ``on(key, alive, now_ns)``.
- :class:`Timer`: a fixed period (``period_s``, never piling up after a stall) or a deadline the
  service computes (``next_ns() -> int | None``); ``on(now_ns) -> Outputs``.

:data:`Outputs` is an ordered list of ``(key, message, QoS)``; the runtime publishes them in
that order as soon as the handler returns, so "permits first" is just "put the permits first".
An item may also be a callable ``f(now_ns) -> Outputs``, run once everything before it was
handed to the transport (what the arbiter needs to stamp an incident with the time its stop
permit went out).

``now_ns`` is always passed in: the time a sample arrived, or the time a timer fired. The same
service runs on the wall clock over Zenoh and on a virtual clock in memory.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Union

__all__ = [
    "QoS", "Input", "Liveliness", "Timer", "Outputs", "Context", "Service", "RateLimitedLog",
    "message_owner_mismatch",
]


class QoS(enum.Enum):
    """Publication classes. Each has its own sender, so none waits behind another.

    - ``SAFETY``: highest priority, express, BLOCK; published on the service's own thread the
      moment the handler returns (permits, detections, curtains, joints).
    - ``STATE``: BLOCK on the wire, sent by a thread of its own from a bounded queue; when that
      queue is full (a subscriber or link stalled for long) the oldest waiting sample is dropped
      and counted. Health, statuses, incidents, replies.
    - ``SNAPSHOT``: a state whose next sample replaces the last (world states, the arbiter's
      state, the static map): DROP on the wire too, so a stalled subscriber cannot push back
      through the router onto the publisher's link.
    - ``BULK``: low priority, DROP (frames, clouds, maps).
    """

    SAFETY = "safety"
    STATE = "state"
    SNAPSHOT = "snapshot"
    BULK = "bulk"


Out = tuple[str, Any, QoS]
Outputs = list[Union[Out, Callable[[int], "Outputs"]]]

Handler = Callable[[Any, int], Outputs]


@dataclass(frozen=True, eq=False)
class Input:
    """One subscription of a service (see the module docstring)."""

    key: str
    type: type | tuple[type, ...]
    on: Handler
    depth: int | None = None
    first: bool = False
    owner: tuple[str, str] | None = None  # (field, value) every message on the key must carry


@dataclass(frozen=True, eq=False)
class Liveliness:
    """Liveliness tokens under ``key`` (a key expression; history included)."""

    key: str
    on: Callable[[str, bool, int], Outputs]


@dataclass(eq=False)
class Timer:
    """A periodic timer (``period_s``) or a service-computed deadline (``next_ns``).

    A periodic timer fires at start and then every period; after a stall it resumes from now
    instead of firing the missed periods in a burst."""

    on: Callable[[int], Outputs]
    period_s: float | None = None
    next_ns: Callable[[], int | None] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if (self.period_s is None) == (self.next_ns is None):
            raise ValueError("a Timer needs exactly one of period_s and next_ns")
        if self.period_s is not None and not self.period_s > 0:
            raise ValueError(f"Timer period_s must be > 0, got {self.period_s}")


class Context(Protocol):
    """What the runtime gives a service once it is attached."""

    node_id: str

    def now_ns(self) -> int:
        """The runtime's clock (wall or virtual), for a stamp taken after slow work."""

    def publish(self, key: str, msg: Any, qos: QoS) -> None:
        """Publish from any thread (a writer thread's incidents); safe to call concurrently."""

    def request_stop(self) -> None:
        """Leave the loop after this turn (a run of N frames, a simulation of D seconds)."""

    def bus(self) -> Any:
        """The transport's :class:`common.bus.Bus` (its ``session`` and ``inbox.wake``), or None on
        a transport without one (memory). Only for a service that also speaks a protocol that is
        not plcsafe's on the same session (the simulator's ROS 2 robots, rmw_zenoh): it declares
        its own entities in ``start``, its callbacks only queue and ``inbox.wake()`` the loop, it
        takes what they queued in ``advance`` and undeclares them in ``stop``. Everything plcsafe
        goes through inputs and outputs as usual."""


class Service:
    """Base of every service's runtime class: declarations, hooks, all optional but ``inputs``.

    ``name`` is the liveliness service name (``alive/<name>/<node_id>``)."""

    name: str = ""
    node_id: str = "main"
    keys: Any = None  # the cell's common.keys.Keys (the liveliness token's prefix)
    ctx: Context

    def attach(self, ctx: Context) -> None:
        """Called once by the runtime before anything else."""
        self.ctx = ctx

    def inputs(self) -> list[Input | Liveliness]:
        return []

    def timers(self) -> list[Timer]:
        return []

    def start(self, now_ns: int) -> Outputs:
        """First publications, once every input is declared (before readiness)."""
        return []

    def advance(self, now_ns: int) -> Outputs:
        """Once per loop turn, after that turn's samples and before its timers: time moves on
        (the arbiter's watchdogs, the simulator's physics step)."""
        return []

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        """A sample on ``inp`` that could not be used (already counted and logged)."""
        return []

    def stop(self, now_ns: int) -> Outputs:
        """Last publications on the way out (also on an exception); release resources."""
        return []

    def summary(self) -> str:
        """One line for the log when the service stops."""
        return ""


def message_owner_mismatch(inp: Input, msg: Any) -> str | None:
    """Why ``msg`` does not belong on ``inp`` (wrong type, or naming another owner), or None."""
    if not isinstance(msg, inp.type):
        names = inp.type.__name__ if isinstance(inp.type, type) else "/".join(t.__name__ for t in inp.type)
        return f"expected {names}, got {type(msg).__name__}"
    if inp.owner is not None:
        attr, want = inp.owner
        got = getattr(msg, attr, None)
        if got != want:
            return f"expected {type(msg).__name__} of {want!r}, got {type(msg).__name__} of {got!r}"
    return None


@dataclass
class RateLimitedLog:
    """Logs each cause at most once per period; counts every occurrence. Time is passed in.

    ``warning(cause, now_ns, msg, *args)`` logs when the cause was last logged ``period_s``
    ago (or never); ``changed(cause, value, ...)`` logs only when the cause's value changes
    (a flag reason that repeats every frame)."""

    logger: logging.Logger
    period_s: float = 5.0
    counts: dict[str, int] = field(default_factory=dict)
    _last_ns: dict[str, int] = field(default_factory=dict)
    _values: dict[str, Any] = field(default_factory=dict)

    def due(self, cause: str, now_ns: int) -> bool:
        """Count one occurrence; True when it should be logged now."""
        self.counts[cause] = self.counts.get(cause, 0) + 1
        last = self._last_ns.get(cause)
        if last is None or now_ns - last >= self.period_s * 1e9:
            self._last_ns[cause] = now_ns
            return True
        return False

    def log(self, level: int, cause: str, now_ns: int, msg: str, *args: object) -> None:
        if self.due(cause, now_ns):
            self.logger.log(level, msg, *args)

    def warning(self, cause: str, now_ns: int, msg: str, *args: object) -> None:
        self.log(logging.WARNING, cause, now_ns, msg, *args)

    def info(self, cause: str, now_ns: int, msg: str, *args: object) -> None:
        self.log(logging.INFO, cause, now_ns, msg, *args)

    def changed(self, cause: str, value: Any) -> bool:
        """True (once) when ``value`` differs from the last one seen for ``cause``."""
        if cause in self._values and self._values[cause] == value:
            return False
        self._values[cause] = value
        return True
