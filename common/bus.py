"""The Zenoh bus every service uses: session flags, QoS presets, an inbox, liveliness, shutdown.

- ``add_zenoh_args`` / ``zenoh_config``: the standard flags (``--mode``, ``--connect``,
  ``--listen``, ``--config FILE`` (JSON5), ``--no-multicast-scouting``, ``--cfg KEY:VALUE``,
  ``--tls DIR``: mTLS with the identity ``plcsafe certs`` wrote, see ``common/tls.py``).
- ``SAFETY``/``STATE``/``SNAPSHOT``/``BULK``: QoS presets. Safety messages go REAL_TIME,
  express, BLOCK; snapshots (a state the next sample replaces) INTERACTIVE_HIGH with DROP;
  bulk images and clouds DATA with DROP, so a big payload never delays a stop.
- ``Bus``: a context manager around one session. Subscriptions never run service logic in
  Zenoh's callback thread: the callback only appends the raw sample to the ``Inbox``, and the
  service loop drains it and decodes (never block inside a callback).
- ``Shutdown``: SIGINT/SIGTERM set a flag and wake the inbox, so the loop exits and the
  session is closed by ``with`` (a session left open with callback subscribers hangs exit).

A session does not survive fork: start service processes with spawn or as subprocesses.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Collection, Iterator

import zenoh

from common.errors import DecodeError
from common.keys import Keys
from common.messages import Message, decode, encode
from common.tls import identity_settings

log = logging.getLogger("plcsafe.bus")

# Safety links notice a frozen peer after this lease (Zenoh's default is 10 s).
DEFAULT_LEASE_MS = 1000

SAFETY: dict[str, Any] = {
    "priority": zenoh.Priority.REAL_TIME,
    "express": True,
    "congestion_control": zenoh.CongestionControl.BLOCK,
}
STATE: dict[str, Any] = {
    "priority": zenoh.Priority.INTERACTIVE_HIGH,
    "express": False,
    "congestion_control": zenoh.CongestionControl.BLOCK,
}
# A state whose next sample replaces the last (world states, the arbiter's state, the static
# map): DROP, so a stalled subscriber cannot push back through the router onto its publisher.
SNAPSHOT: dict[str, Any] = {
    "priority": zenoh.Priority.INTERACTIVE_HIGH,
    "express": False,
    "congestion_control": zenoh.CongestionControl.DROP,
}
BULK: dict[str, Any] = {
    "priority": zenoh.Priority.DATA,
    "express": False,
    "congestion_control": zenoh.CongestionControl.DROP,
}


from common.clock import TEST_CLOCK_ENV, now_ns  # noqa: E402,F401  (the wall clock of every stamp)


# --------------------------------------------------------------------------- config


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the standard Zenoh flags shared by every plcsafe command."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=None, help="session mode (default: client when --connect is given, else peer)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--config", dest="zenoh_config", default=None, metavar="FILE", help="Zenoh JSON5 configuration file")
    g.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast scouting")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="set a Zenoh config key to a JSON5 value, e.g. --cfg 'transport/link/tx/lease:500' (repeatable)")
    g.add_argument("--tls", dest="tls_dir", default=None, metavar="DIR", help="identity directory from 'plcsafe certs issue': TLS with client certificates on every link (endpoints tls/HOST:PORT); a router also enforces the cell's access control")
    return parser


@dataclass(frozen=True)
class ZenohOptions:
    """The standard flags, as typed values (what ``zenoh_config`` needs)."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    no_multicast_scouting: bool = False
    cfg: tuple[str, ...] = ()
    tls_dir: str | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ZenohOptions":
        return cls(
            mode=args.mode,
            connect=tuple(args.connect),
            listen=tuple(args.listen),
            config_file=args.zenoh_config,
            no_multicast_scouting=args.no_multicast_scouting,
            cfg=tuple(args.cfg),
            tls_dir=getattr(args, "tls_dir", None),
        )

    def to_argv(self) -> list[str]:
        """The same options as command-line flags (to start a child service)."""
        argv: list[str] = []
        if self.mode:
            argv += ["--mode", self.mode]
        for e in self.connect:
            argv += ["--connect", e]
        for e in self.listen:
            argv += ["--listen", e]
        if self.config_file:
            argv += ["--config", self.config_file]
        if self.no_multicast_scouting:
            argv.append("--no-multicast-scouting")
        for c in self.cfg:
            argv += ["--cfg", c]
        if self.tls_dir:
            argv += ["--tls", self.tls_dir]
        return argv


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for local routers in tests and demos)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(port: int, *, mode: str = "client", tls_dir: str | None = None) -> ZenohOptions:
    """Options for a session on a local router at 127.0.0.1:port, scouting off (tests, demo);
    with ``tls_dir`` (an identity directory) over TLS."""
    endpoint = f"{'tls' if tls_dir else 'tcp'}/127.0.0.1:{port}"
    if mode == "router":
        return ZenohOptions(mode="router", listen=(endpoint,), no_multicast_scouting=True, tls_dir=tls_dir)
    return ZenohOptions(mode=mode, connect=(endpoint,), no_multicast_scouting=True, tls_dir=tls_dir)


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """Build a zenoh.Config from the standard options. An option zenoh refuses (--config file,
    --mode, --connect, --listen, --cfg) raises ValueError naming it."""

    def insert(option: str, key: str, value: str) -> None:
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh.ZError
            raise ValueError(f"{option}: zenoh rejected it: {exc}") from None

    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    except Exception as exc:  # zenoh.ZError: unreadable or invalid
        raise ValueError(f"--config {opts.config_file}: {exc}") from None
    mode = opts.mode or ("client" if opts.connect else "peer")
    insert(f"--mode {mode}", "mode", json.dumps(mode))
    if opts.connect:
        insert(f"--connect {' '.join(opts.connect)}", "connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        insert(f"--listen {' '.join(opts.listen)}", "listen/endpoints", json.dumps(list(opts.listen)))
    if opts.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if opts.tls_dir:
        for key, value in identity_settings(opts.tls_dir, mode).items():
            insert(f"--tls {opts.tls_dir}", key, value if isinstance(value, str) else json.dumps(value))
    overridden = set()
    for item in opts.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg {item!r}: expected KEY:VALUE with a JSON5 value")
        insert(f"--cfg {item!r}", key, value)
        overridden.add(key)
    if "transport/link/tx/lease" not in overridden:
        conf.insert_json5("transport/link/tx/lease", str(DEFAULT_LEASE_MS))
    return conf


# --------------------------------------------------------------------------- shutdown


class Shutdown:
    """A stop flag set by SIGINT/SIGTERM (installed only from the main thread)."""

    def __init__(self, install: bool = True):
        self._event = threading.Event()
        self._wakers: list[Any] = []
        if install and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: Any) -> None:
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        self.set()

    def set(self) -> None:
        self._event.set()
        for wake in self._wakers:
            wake()

    def add_waker(self, wake: Any) -> None:
        self._wakers.append(wake)

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float) -> bool:
        return self._event.wait(timeout_s)


# --------------------------------------------------------------------------- inbox


@dataclass
class Received:
    """One sample taken from the inbox: a decoded message, or the decode error."""

    sub: "Subscription"
    key: str
    recv_ns: int
    message: Message | None = None
    error: DecodeError | None = None
    alive: bool | None = None  # liveliness samples: True = token appeared, False = gone
    payload: bytes | None = None  # raw subscriptions only: the undecoded bytes


@dataclass(eq=False)
class Subscription:
    """One key's queue in the inbox. ``depth=None`` is a FIFO; a number keeps only the newest."""

    name: str
    key: str
    depth: int | None
    queue: deque = field(default_factory=deque)
    raw: bool = False
    received: int = 0
    errors: int = 0


class Inbox:
    """Where Zenoh callbacks leave samples for the service loop (one condition to wait on)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._counter = itertools.count()
        self._pending = 0
        self.subs: list[Subscription] = []

    def add(self, name: str, key: str, depth: int | None, *, raw: bool = False) -> Subscription:
        sub = Subscription(name, key, depth, deque(maxlen=depth), raw)
        self.subs.append(sub)
        return sub

    def push(self, sub: Subscription, item: tuple[Any, ...]) -> None:
        """Called from Zenoh's thread: append and wake, nothing else."""
        with self._cv:
            sub.queue.append((next(self._counter), *item))
            self._pending += 1
            self._cv.notify()

    def wake(self) -> None:
        with self._cv:
            self._pending += 1
            self._cv.notify_all()

    def wait(self, timeout_s: float) -> list[tuple[Subscription, tuple[Any, ...]]]:
        """Wait up to timeout_s for samples; return all queued ones in arrival order."""
        with self._cv:
            if self._pending == 0:
                self._cv.wait(timeout_s)
            self._pending = 0
            items = []
            for sub in self.subs:
                while sub.queue:
                    items.append((sub, sub.queue.popleft()))
        items.sort(key=lambda it: it[1][0])
        return items


class DecodeLog:
    """Counts decode failures per (key, cause) and logs each cause at most every 5 s."""

    def __init__(self, period_s: float = 5.0):
        self.counts: dict[tuple[str, str], int] = {}
        self._last: dict[tuple[str, str], float] = {}
        self._period_s = period_s

    def record(self, key: str, err: DecodeError) -> None:
        cause = (key, f"{type(err).__name__}:{err.field}")
        self.counts[cause] = self.counts.get(cause, 0) + 1
        t = time.monotonic()
        if t - self._last.get(cause, -1e9) >= self._period_s:
            self._last[cause] = t
            log.warning("dropped malformed message on %s (%d so far): %s", key, self.counts[cause], err)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


# --------------------------------------------------------------------------- bus


class Publisher:
    """A declared publisher that encodes messages."""

    def __init__(self, pub: Any, key: str):
        self._pub, self.key = pub, key
        self.sent = 0

    def put(self, msg: Message) -> None:
        self._pub.put(encode(msg), encoding=_encoding(msg))
        self.sent += 1


_ENCODINGS: dict[str, Any] = {}


def _encoding(msg: Message) -> Any:
    enc = _ENCODINGS.get(msg.SCHEMA)
    if enc is None:
        enc = _ENCODINGS[msg.SCHEMA] = zenoh.Encoding("application/msgpack").with_schema(msg.SCHEMA)
    return enc


class Bus:
    """One Zenoh session of one service instance, with its liveliness token.

    Use as ``with Bus(opts, keys, "stop_arbiter", "main") as bus: ...``; the session and every
    subscriber are closed on exit.
    """

    def __init__(self, opts: ZenohOptions, keys: Keys, service: str, node_id: str, *, shutdown: Shutdown | None = None):
        self.opts, self.keys, self.service, self.node_id = opts, keys, service, node_id
        self.inbox = Inbox()
        self.decode_log = DecodeLog()
        self.shutdown = shutdown or Shutdown(install=False)
        self.shutdown.add_waker(self.inbox.wake)
        self.session: Any = None
        self._entities: list[Any] = []
        self._token: Any = None

    def __enter__(self) -> "Bus":
        self.session = zenoh.open(zenoh_config(self.opts))
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.service, self.node_id))
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self.session is None:
            return
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # already gone with the session: nothing to release
                pass
        self._entities.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        self.session.close()
        self.session = None

    def publisher(self, key: str, qos: dict[str, Any]) -> Publisher:
        """Declare a publisher on key with a QoS preset (SAFETY, STATE or BULK)."""
        pub = self.session.declare_publisher(key, **qos)
        self._entities.append(pub)
        return Publisher(pub, key)

    def put(self, key: str, msg: Message, qos: dict[str, Any]) -> None:
        """Publish once without a declared publisher."""
        self.session.put(key, encode(msg), encoding=_encoding(msg), **qos)

    def subscribe(self, key: str, *, name: str | None = None, depth: int | None = None, raw: bool = False) -> Subscription:
        """Subscribe to key; samples wait in the inbox (``depth`` newest kept, None = all).
        ``raw`` subscriptions yield the undecoded payload (for tools, never the safety path)."""
        sub = self.inbox.add(name or key, key, depth, raw=raw)
        inbox = self.inbox

        def on_sample(sample: Any) -> None:
            inbox.push(sub, (str(sample.key_expr), now_ns(), sample.payload.to_bytes()))

        self._entities.append(self.session.declare_subscriber(key, on_sample))
        return sub

    def watch_liveliness(self, key: str, *, name: str | None = None) -> Subscription:
        """Watch liveliness tokens under key (history included): alive True/False samples."""
        sub = self.inbox.add(name or key, key, None)
        inbox = self.inbox

        def on_token(sample: Any) -> None:
            inbox.push(sub, (str(sample.key_expr), now_ns(), sample.kind == zenoh.SampleKind.PUT))

        self._entities.append(self.session.liveliness().declare_subscriber(key, on_token, history=True))
        return sub

    def poll(self, timeout_s: float, *, first: Collection[Subscription] = ()) -> Iterator[Received]:
        """Wait up to timeout_s; yield what arrived, decoded (errors counted and logged), in
        arrival order — but what arrived on the subscriptions in ``first`` before the rest (a
        service's stop path: each is decoded and handled before, say, a joint state that
        happened to arrive just ahead of it)."""
        items = self.inbox.wait(timeout_s)
        if first and len(items) > 1:
            urgent = {id(sub) for sub in first}
            items = [it for it in items if id(it[0]) in urgent] + [it for it in items if id(it[0]) not in urgent]
        for sub, (_n, key, recv_ns, payload) in items:
            sub.received += 1
            if isinstance(payload, bool):
                yield Received(sub, key, recv_ns, alive=payload)
                continue
            if sub.raw:
                yield Received(sub, key, recv_ns, payload=payload)
                continue
            try:
                yield Received(sub, key, recv_ns, message=decode(payload))
            except DecodeError as err:
                sub.errors += 1
                self.decode_log.record(key, err)
                yield Received(sub, key, recv_ns, error=err)


def wait_for_liveliness(session: Any, key: str, timeout_s: float) -> bool:
    """Block until a liveliness token matching key exists (readiness), or timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = session.liveliness().get(key, timeout=0.5)
        for reply in replies:
            if reply.ok is not None:
                return True
        time.sleep(0.05)
    return False
