"""``plcsafe record`` and ``plcsafe play``: a cell's traffic to MCAP files and back onto a bus.

Recording. A subscriber on a key expression (default: the whole cell) takes every message, its
wire bytes unchanged, into an MCAP file: one channel per key (topic = the key; message encoding
``msgpack``), whose schema record is the message's schema string (``plcsafe/<Type>@<v>``) with
the JSON Schema of its wire form (``common.messages.json_schema``); log time = its receipt (the
router's arrival timestamp), publish time = its ``stamp_ns``, sequence = its ``seq``. Files are
chunked and compressed (lz4 by default; zstd on request) and end with MCAP's summary and
chunk/message indexes, so a reader seeks straight to a time or topic of an hour-long file. ``--max-size-mb`` / ``--max-duration-s``
rotate to ``<stem>-0000.mcap``, ``<stem>-0001.mcap``, ...; every file is complete on its own.

``--incidents DIR`` keeps the last ``--before-s`` seconds in a ring buffer and writes, for each
stop the arbiter reports (an ``Incident`` with a new id), one file holding ``--before-s`` seconds
before and ``--after-s`` seconds after it: the recording a safety engineer attaches to the
incident report. It runs alone or beside a continuous recording (one subscription feeds both).

The recorder is a subscriber like any other, and with BLOCK congestion control a subscriber that
falls behind stalls the publishers (docs/protocol.md, "Congestion"), so nothing of it runs in
the receive path: the samples wait in the subscriber's ring on Zenoh's side (no Python callback,
so no wait for the interpreter lock), and a writer thread takes them, peeks each message's
schema and stamps (the first three entries of its msgpack map, not a full decode), compresses
and writes. When the writer falls more than ``--queue-samples`` messages behind, the oldest are
dropped and counted (from the messages' seq numbers), never the bus held up. Under
``--realtime-priority`` the receiving threads run under SCHED_FIFO and the writer thread at
normal scheduling. The messages, losses and the longest lag are logged every 10 s and stored
in each file's ``recorder`` metadata record.

Playing. ``plcsafe play FILE...`` republishes the messages of one or more recordings (rotated
files, incident files) in log-time order at their recorded pace (``--rate`` scales it, 0 = as
fast as possible), from ``--start`` seconds in, optionally only the keys under ``--keys``; each
with the QoS its publisher uses and its bytes and stamps unchanged, so a tool listening (the
demo's observer, a viewer) sees the run as it happened. Play into a router of its own, never
into a live cell: the permits and curtains of a recording would command its robots.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import os
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import msgpack

from common.errors import DecodeError
from common import messages as msgs
from common.messages import REGISTRY, Incident, decode, json_schema

log = logging.getLogger("plcsafe.record")

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
CHUNK_BYTES = 2 << 20
STATS_PERIOD_S = 10.0
# The QoS each message type is published with (by its service): play uses the same.
# (From the classes: the schema strings carry versions, which a copied literal would miss.)
_BULK_SCHEMAS = {c.SCHEMA for c in (msgs.Frame, msgs.RawFrame, msgs.Cloud)}
_SAFETY_SCHEMAS = {c.SCHEMA for c in (msgs.JointState, msgs.SafetyCurtain, msgs.Detection, msgs.Permit, msgs.ResetRequest, msgs.ResetReply)}


def peek(payload: bytes) -> tuple[str | None, int, int]:
    """(schema, stamp_ns, seq) of a wire payload from the first entries of its map (the codec
    writes schema, stamp_ns and seq first), without unpacking the rest; (None, 0, 0) when the
    payload is not a plcsafe message."""
    up = msgpack.Unpacker(raw=False, strict_map_key=True)
    up.feed(payload[:512])
    out: dict[str, Any] = {}
    try:
        n = up.read_map_header()
        for _ in range(min(n, 3)):
            k = up.unpack()
            v = up.unpack()
            if isinstance(k, str):
                out[k] = v
    except Exception:  # truncated at 512 bytes, or not msgpack
        try:
            raw = msgpack.unpackb(payload, raw=False)
            out = raw if isinstance(raw, dict) else {}
        except Exception:
            return None, 0, 0
    schema, stamp, seq = out.get("schema"), out.get("stamp_ns"), out.get("seq")
    if not isinstance(schema, str):
        return None, 0, 0
    ok = lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 64  # noqa: E731
    return schema, stamp if ok(stamp) else 0, seq if ok(seq) else 0


@dataclass
class Entry:
    """One received message, as the writer thread handles it."""

    key: str
    recv_ns: int
    data: bytes
    schema: str | None = None
    stamp_ns: int = 0
    seq: int = 0


# --------------------------------------------------------------------------- writing


class McapFile:
    """One MCAP file being written: schemas and channels registered on first use."""

    def __init__(self, path: Path, *, compression: str = "lz4", metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=kind)
        self._w.start(profile="plcsafe", library="plcsafe record")
        if metadata:
            self._w.add_metadata("plcsafe", dict(metadata))
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str | None], int] = {}
        self.messages = 0
        self.first_log_ns: int | None = None
        self._flushed = 0  # file size when a chunk was last written out
        self._open_chunk = 0  # message bytes since (uncompressed)

    def _schema_id(self, schema: str | None) -> int:
        if schema is None or schema not in REGISTRY:
            return 0  # not a plcsafe message: recorded without a schema (still worth keeping)
        sid = self._schemas.get(schema)
        if sid is None:
            data = json.dumps(json_schema(REGISTRY[schema]), separators=(",", ":")).encode()
            sid = self._schemas[schema] = self._w.register_schema(schema, SCHEMA_ENCODING, data)
        return sid

    def write(self, e: Entry) -> None:
        cid = self._channels.get((e.key, e.schema))
        if cid is None:
            cid = self._channels[(e.key, e.schema)] = self._w.register_channel(e.key, MESSAGE_ENCODING, self._schema_id(e.schema))
        self._w.add_message(cid, e.recv_ns, e.data, e.stamp_ns, e.seq & 0xFFFFFFFF)
        self.messages += 1
        tell = self._f.tell()
        if tell != self._flushed:
            self._flushed, self._open_chunk = tell, 0
        else:
            self._open_chunk += len(e.data)
        if self.first_log_ns is None:
            self.first_log_ns = e.recv_ns

    @property
    def size_bytes(self) -> int:
        """Bytes in the file, counting the chunk still open at its uncompressed size."""
        return self._flushed + self._open_chunk

    def close(self, stats: dict[str, Any] | None = None) -> None:
        if stats:
            self._w.add_metadata("recorder", {k: v if isinstance(v, str) else json.dumps(v) for k, v in stats.items()})
        self._w.finish()
        self._f.close()


class RotatingRecording:
    """The continuous recording: one file, or a series rotated by size or duration."""

    def __init__(self, path: Path, *, max_bytes: int | None = None, max_s: float | None = None,
                 compression: str = "lz4", metadata: dict[str, str] | None = None,
                 stats: Callable[[], dict[str, Any]] | None = None):
        self.base, self.max_bytes, self.max_s = path, max_bytes, max_s
        self.compression, self.metadata, self.stats = compression, dict(metadata or {}), stats
        self.files: list[Path] = []
        self._cur: McapFile | None = None

    def _path(self) -> Path:
        if self.max_bytes is None and self.max_s is None:
            return self.base
        return self.base.with_name(f"{self.base.stem}-{len(self.files):04d}{self.base.suffix or '.mcap'}")

    def write(self, e: Entry) -> None:
        cur = self._cur
        if cur is not None and cur.messages and (
                (self.max_bytes is not None and cur.size_bytes >= self.max_bytes)
                or (self.max_s is not None and e.recv_ns - cur.first_log_ns >= self.max_s * 1e9)):
            self._close_current()
            cur = None
        if cur is None:
            path = self._path()
            cur = self._cur = McapFile(path, compression=self.compression, metadata=self.metadata)
            self.files.append(path)
            log.info("recording to %s", path)
        cur.write(e)

    def _close_current(self) -> None:
        if self._cur is not None:
            self._cur.close(self.stats() if self.stats else None)
            self._cur = None

    def tick(self, now_ns: int) -> None:
        pass

    def close(self) -> None:
        self._close_current()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:48] or "x"


@dataclass
class _Open:
    incident_id: str
    end_ns: int
    file: McapFile


class IncidentRecordings:
    """A ring buffer of the last ``before_s`` and one file per incident (see the module
    docstring). The window is measured on receive times around the incident's permit
    withdrawal (its stamp when that is not known)."""

    def __init__(self, out_dir: Path, *, before_s: float = 10.0, after_s: float = 5.0, max_ring_bytes: int = 512 << 20,
                 compression: str = "lz4", metadata: dict[str, str] | None = None,
                 stats: Callable[[], dict[str, Any]] | None = None):
        self.out_dir, self.before_ns, self.after_ns = out_dir, int(before_s * 1e9), int(after_s * 1e9)
        self.max_ring_bytes, self.compression, self.metadata, self.stats = max_ring_bytes, compression, dict(metadata or {}), stats
        self._ring: deque[Entry] = deque()
        self._ring_bytes = 0
        self._open: list[_Open] = []
        self._seen: set[str] = set()
        self.files: list[Path] = []

    def write(self, e: Entry) -> None:
        self.tick(e.recv_ns)
        for o in self._open:
            o.file.write(e)
        self._ring.append(e)
        self._ring_bytes += len(e.data)
        while self._ring and (self._ring[0].recv_ns < e.recv_ns - self.before_ns or self._ring_bytes > self.max_ring_bytes):
            self._ring_bytes -= len(self._ring.popleft().data)
        if e.schema == Incident.SCHEMA:
            try:
                inc = decode(e.data)
            except DecodeError:
                return  # counted by whoever consumes it; a recording keeps the bytes anyway
            if isinstance(inc, Incident) and inc.incident_id not in self._seen:
                self._seen.add(inc.incident_id)
                self._start(inc, e)

    def _start(self, inc: Incident, e: Entry) -> None:
        t0 = inc.permit_withdrawn_ns or inc.stamp_ns or e.recv_ns
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(t0 / 1e9))
        path = self.out_dir / f"incident-{stamp}-{_slug(inc.robot)}-{_slug(inc.cause)}.mcap"
        n = 1
        while path.exists() or path in self.files:
            path = self.out_dir / f"incident-{stamp}-{_slug(inc.robot)}-{_slug(inc.cause)}-{n}.mcap"
            n += 1
        meta = {**self.metadata, "incident_id": inc.incident_id, "robot": inc.robot, "cause": inc.cause, "sensor": inc.sensor,
                "incident_ns": str(t0), "before_s": str(self.before_ns / 1e9), "after_s": str(self.after_ns / 1e9)}
        f = McapFile(path, compression=self.compression, metadata=meta)
        for old in self._ring:
            if old.recv_ns >= t0 - self.before_ns:
                f.write(old)
        self._open.append(_Open(inc.incident_id, t0 + self.after_ns, f))
        self.files.append(path)
        log.info("incident %s (%s, %s): recording %s", inc.incident_id, inc.robot, inc.cause, path)

    def tick(self, now_ns: int) -> None:
        for o in [o for o in self._open if now_ns > o.end_ns]:
            o.file.close(self.stats() if self.stats else None)
            self._open.remove(o)
            log.info("incident %s: wrote %s (%d messages)", o.incident_id, o.file.path, o.file.messages)

    def close(self) -> None:
        for o in self._open:
            o.file.close(self.stats() if self.stats else None)
        self._open.clear()


# --------------------------------------------------------------------------- the recorder


@dataclass
class RecorderStats:
    received: int = 0  # messages taken from the subscriber's queue (all written unless the writer failed)
    written: int = 0
    seq_gaps: int = 0  # messages missing between two of one key's seq numbers: lost to a full ring, dropped on a
    # bulk (DROP) key, or skipped by the publisher's own numbering (a restart)
    gaps_by_key: dict[str, int] = field(default_factory=dict)
    not_plcsafe: int = 0
    bytes_received: int = 0
    max_lag_ms: float = 0.0  # longest time from the router's receipt of a message to its write

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "gaps_by_key": dict(self.gaps_by_key)}


class Recorder:
    """Subscribes to ``key`` on an open Zenoh session and feeds the sinks from a writer thread.

    The samples wait in the subscriber's own queue on Zenoh's side (a ring of ``queue_samples``):
    receiving takes no Python callback and so never waits for the interpreter lock the writer
    holds; the link to the router is drained however busy the writer is, and when the ring is
    full the oldest sample goes (counted from the seq numbers as ``seq_gaps``). The log time is
    the router's timestamp of the message's arrival (Zenoh stamps what a router forwards), else
    the time the writer took it. A process under SCHED_FIFO (``--realtime-priority``) keeps its
    Zenoh threads there and runs the writer thread at normal scheduling: receiving is never
    starved by the cell, writing never starves it."""

    def __init__(self, session: Any, key: str, sinks: list[Any], *, queue_samples: int = 1 << 16):
        self.session, self.key, self.sinks, self.queue_samples = session, key, sinks, queue_samples
        self.stats = RecorderStats()
        self._sub: Any = None
        self._stop = threading.Event()
        self._last_seq: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> "Recorder":
        import zenoh

        self._sub = self.session.declare_subscriber(self.key, zenoh.handlers.RingChannel(self.queue_samples))
        self._thread.start()
        return self

    def _take(self, sample: Any) -> None:
        ts = sample.timestamp
        recv_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else time.time_ns()  # ns since 1970
        data = sample.payload.to_bytes()
        key = str(sample.key_expr)
        st = self.stats
        st.received += 1
        st.bytes_received += len(data)
        schema, stamp, seq = peek(data)
        if schema is None:
            st.not_plcsafe += 1
        else:
            last = self._last_seq.get(key)
            cls = REGISTRY.get(schema)
            if last is not None and seq > last + 1 and (cls is None or cls.SEQ_STEP_ONE):
                st.seq_gaps += seq - last - 1
                st.gaps_by_key[key] = st.gaps_by_key.get(key, 0) + seq - last - 1
            self._last_seq[key] = seq
        e = Entry(key, recv_ns, data, schema, stamp, seq)
        for s in self.sinks:
            s.write(e)
        st.written += 1
        lag_ms = (time.time_ns() - recv_ns) / 1e6
        if lag_ms > st.max_lag_ms:
            st.max_lag_ms = round(lag_ms, 2)

    def _run(self) -> None:
        if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) == os.SCHED_FIFO:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # this thread only (Linux)
        last_log, last_count = time.monotonic(), 0
        try:
            while True:
                sample = self._sub.try_recv()
                if sample is not None:
                    self._take(sample)
                    continue
                for s in self.sinks:
                    s.tick(time.time_ns())
                if self._stop.is_set():
                    break  # stopping, and the queue is empty
                t = time.monotonic()
                if t - last_log >= STATS_PERIOD_S:
                    st = self.stats
                    log.info("recorder: %.0f msg/s, %d written, %d lost (seq gaps), lag max %.1f ms",
                             (st.written - last_count) / (t - last_log), st.written, st.seq_gaps, st.max_lag_ms)
                    last_log, last_count = t, st.written
                self._stop.wait(0.005)
        except BaseException as exc:  # a full disk: say so; the bus is not held up (the ring drops)
            self.error = exc
            log.exception("recorder: the writer failed; nothing more is written")

    def stop(self) -> RecorderStats:
        """Write what is queued, undeclare the subscriber, close every file."""
        self._stop.set()
        self._thread.join()
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        for s in self.sinks:
            try:
                s.close()
            except Exception:
                log.exception("recorder: closing %s failed", s)
        return self.stats


def record_main(argv: list[str]) -> int:
    """``plcsafe record``: write a cell's traffic to MCAP until SIGINT/SIGTERM."""
    from common.bus import Bus, Shutdown
    from common.cli import UsageError, add_common_args, service_main, setup_logging, zenoh_options
    from common.config import load_cell
    from common.realtime import apply_realtime

    @service_main
    def main(argv: list[str]) -> int:
        ap = argparse.ArgumentParser(prog="plcsafe record", description="Record every message under a key expression to MCAP (docs/recording.md).")
        ap.add_argument("--cell", default="testbed", help="cell TOML file or name (its key prefix is the default key)")
        ap.add_argument("--key", default=None, help="key expression to record (default: the whole cell, '<prefix>/**')")
        ap.add_argument("--out", default=None, metavar="FILE", help="continuous recording (.mcap)")
        ap.add_argument("--max-size-mb", type=float, default=None, help="rotate the continuous recording past this size")
        ap.add_argument("--max-duration-s", type=float, default=None, help="rotate the continuous recording after this long")
        ap.add_argument("--incidents", default=None, metavar="DIR", help="write one file per incident into DIR")
        ap.add_argument("--before-s", type=float, default=10.0, help="--incidents: seconds before the stop (default 10)")
        ap.add_argument("--after-s", type=float, default=5.0, help="--incidents: seconds after the stop (default 5)")
        ap.add_argument("--compression", choices=("lz4", "zstd", "none"), default="lz4",
                        help="chunk compression (default lz4: about half zstd's CPU for 1.5x its size, measured on a demo run)")
        ap.add_argument("--queue-samples", type=int, default=1 << 16, help="messages waiting to be written before the oldest are dropped (and counted) rather than hold up the bus (default 65536)")
        ap.add_argument("--id", default="main", help="instance id (liveliness alive/recorder/<id>)")
        ap.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: until SIGINT/SIGTERM)")
        add_common_args(ap)
        args = ap.parse_args(argv)
        setup_logging(args.log_level)
        if not args.out and not args.incidents:
            raise UsageError("give --out FILE, --incidents DIR or both")
        if args.queue_samples < 1:
            raise UsageError(f"--queue-samples {args.queue_samples}: must be >= 1")
        for name in ("max_size_mb", "max_duration_s", "before_s", "after_s", "duration_s"):
            v = getattr(args, name)
            if v is not None and not v > 0 and not (name in ("before_s", "after_s") and v == 0):
                raise UsageError(f"--{name.replace('_', '-')} {v}: must be > 0")
        cell = load_cell(args.cell)
        key = args.key or cell.keys.everything
        opts = zenoh_options(args)
        shutdown = Shutdown()
        apply_realtime(args.realtime_priority, "recorder")  # before the session: its threads inherit it
        with Bus(opts, cell.keys, "recorder", args.id, shutdown=shutdown) as bus:
            recorder = start_recorder(bus.session, key, out=Path(args.out) if args.out else None,
                                      incidents=Path(args.incidents) if args.incidents else None,
                                      max_bytes=int(args.max_size_mb * 1e6) if args.max_size_mb else None,
                                      max_s=args.max_duration_s, before_s=args.before_s, after_s=args.after_s,
                                      compression=args.compression, queue_samples=args.queue_samples,
                                      metadata={"cell": cell.name, "prefix": cell.keys.prefix})
            log.info("recording %s to %s", key, " and ".join(str(p) for p in (args.out, args.incidents) if p))
            deadline = time.monotonic() + args.duration_s if args.duration_s else None
            while not shutdown.wait(0.2):
                if recorder.error is not None:
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
            stats = recorder.stop()
        log.info("recorder stopped: %s", json.dumps(stats.as_dict()))
        return 1 if recorder.error is not None else 0

    return main(argv)


def start_recorder(session: Any, key: str, *, out: Path | None = None, incidents: Path | None = None,
                   max_bytes: int | None = None, max_s: float | None = None, before_s: float = 10.0, after_s: float = 5.0,
                   compression: str = "lz4", queue_samples: int = 1 << 16, metadata: dict[str, str] | None = None) -> Recorder:
    """A started Recorder on session writing a continuous recording (out) and/or incident files."""
    sinks: list[Any] = []
    meta = {"key_expr": key, "started_ns": str(time.time_ns()), **(metadata or {})}
    rec = Recorder(session, key, sinks, queue_samples=queue_samples)
    stats = rec.stats.as_dict
    if out is not None:
        sinks.append(RotatingRecording(out, max_bytes=max_bytes, max_s=max_s, compression=compression, metadata=meta, stats=stats))
    if incidents is not None:
        sinks.append(IncidentRecordings(incidents, before_s=before_s, after_s=after_s, compression=compression, metadata=meta, stats=stats))
    return rec.start()


# --------------------------------------------------------------------------- reading and playing


@dataclass(frozen=True)
class Played:
    topic: str
    schema: str
    log_ns: int
    publish_ns: int
    data: bytes


def recording_span(paths: Iterable[Path]) -> tuple[int, int]:
    """(first, last) log time over the files, from their summaries."""
    from mcap.reader import make_reader

    lo, hi = None, None
    for p in paths:
        with open(p, "rb") as f:
            st = make_reader(f).get_summary().statistics
        if st is not None and st.message_count:
            lo = st.message_start_time if lo is None else min(lo, st.message_start_time)
            hi = st.message_end_time if hi is None else max(hi, st.message_end_time)
    if lo is None:
        raise ValueError(f"no messages in {', '.join(map(str, paths))}")
    return lo, hi


def read_recording(paths: Iterable[Path], *, keys: list[str] | None = None, start_ns: int | None = None) -> Iterator[Played]:
    """The messages of one or more recordings merged in log-time order (those on topics under
    one of the key expressions ``keys``, from ``start_ns`` on)."""
    import zenoh
    from mcap.reader import make_reader

    files = [open(p, "rb") for p in paths]
    try:
        iters = []
        exprs = [zenoh.KeyExpr(k) for k in keys] if keys else None
        for f in files:
            reader = make_reader(f)
            summary = reader.get_summary()
            topics = sorted({c.topic for c in summary.channels.values()}) if summary else []
            if exprs is not None:
                topics = [t for t in topics if any(k.intersects(zenoh.KeyExpr(t)) for k in exprs)]
            if not topics:
                continue
            iters.append(((m.log_time, i, Played(c.topic, s.name if s else "", m.log_time, m.publish_time, m.data))
                          for i, (s, c, m) in enumerate(reader.iter_messages(topics=topics, starting_at=start_ns, log_time_order=True))))
        for _t, _i, played in heapq.merge(*iters, key=lambda x: (x[0], x[1])):
            yield played
    finally:
        for f in files:
            f.close()


@dataclass
class PlayStats:
    messages: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)
    behind_max_ms: float = 0.0  # how far publication ever lagged the recorded pace


def play(paths: list[Path], session: Any, *, rate: float = 1.0, start_s: float = 0.0, keys: list[str] | None = None,
         stop: threading.Event | None = None, wait_subscribers: list[str] | None = None, wait_timeout_s: float = 10.0) -> PlayStats:
    """Republish recordings on session (see the module docstring). ``wait_subscribers``: key
    expressions whose played topics must have a matching subscriber before playing starts
    (TimeoutError after wait_timeout_s)."""
    import zenoh

    from common.bus import BULK, SAFETY, STATE

    first, _last = recording_span(paths)
    start_ns = first + int(start_s * 1e9)
    stats = PlayStats()
    pubs: dict[str, Any] = {}
    encodings: dict[str, Any] = {}

    def publisher(topic: str, schema: str) -> Any:
        pub = pubs.get(topic)
        if pub is None:
            qos = BULK if schema in _BULK_SCHEMAS else SAFETY if schema in _SAFETY_SCHEMAS else STATE
            pub = pubs[topic] = session.declare_publisher(topic, **qos)
        return pub

    if wait_subscribers:
        from mcap.reader import make_reader

        exprs = [zenoh.KeyExpr(k) for k in wait_subscribers]
        want = set()
        for p in paths:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
                for c in summary.channels.values():
                    if any(k.intersects(zenoh.KeyExpr(c.topic)) for k in exprs):
                        want.add(c.topic)
                        publisher(c.topic, summary.schemas[c.schema_id].name if c.schema_id else "")
        deadline = time.monotonic() + wait_timeout_s
        while not all(pubs[t].matching_status.matching for t in want):
            if time.monotonic() > deadline:
                missing = sorted(t for t in want if not pubs[t].matching_status.matching)
                raise TimeoutError(f"no subscriber on {missing} after {wait_timeout_s} s")
            time.sleep(0.02)
    t0 = time.monotonic()
    base: int | None = None
    try:
        for m in read_recording(paths, keys=keys, start_ns=start_ns):
            if stop is not None and stop.is_set():
                break
            if base is None:
                base = m.log_ns
            if rate > 0:
                due = t0 + (m.log_ns - base) / 1e9 / rate
                wait = due - time.monotonic()
                if wait > 0:
                    if stop is not None:
                        if stop.wait(wait):
                            break
                    else:
                        time.sleep(wait)
                else:
                    stats.behind_max_ms = max(stats.behind_max_ms, -wait * 1e3)
            enc = encodings.get(m.schema)
            if enc is None:
                enc = encodings[m.schema] = zenoh.Encoding("application/msgpack").with_schema(m.schema) if m.schema else zenoh.Encoding("application/msgpack")
            publisher(m.topic, m.schema).put(m.data, encoding=enc)
            stats.messages += 1
            stats.by_topic[m.topic] = stats.by_topic.get(m.topic, 0) + 1
    finally:
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
    stats.behind_max_ms = round(stats.behind_max_ms, 1)
    return stats


def play_main(argv: list[str]) -> int:
    """``plcsafe play FILE...``: republish recordings at their recorded pace."""
    from common.bus import Bus, Shutdown
    from common.cli import UsageError, add_common_args, service_main, setup_logging, zenoh_options
    from common.keys import Keys

    @service_main
    def main(argv: list[str]) -> int:
        ap = argparse.ArgumentParser(prog="plcsafe play", description="Republish MCAP recordings at their recorded pace (docs/recording.md).")
        ap.add_argument("files", nargs="+", type=Path, help="recordings (rotated or incident files are merged by time)")
        ap.add_argument("--rate", type=float, default=1.0, help="pace relative to the recording (default 1; 0 = as fast as possible)")
        ap.add_argument("--start", type=float, default=0.0, metavar="S", help="begin S seconds after the recording's first message")
        ap.add_argument("--keys", action="append", default=None, metavar="KEYEXPR", help="only topics under this key expression (repeatable)")
        ap.add_argument("--wait-subscriber", action="append", default=None, metavar="KEYEXPR",
                        help="first wait until the played topics under KEYEXPR have a subscriber (repeatable)")
        ap.add_argument("--wait-timeout", type=float, default=30.0, metavar="S")
        add_common_args(ap, realtime=False)
        args = ap.parse_args(argv)
        setup_logging(args.log_level)
        for p in args.files:
            if not p.is_file():
                raise UsageError(f"{p}: no such file")
        if args.rate < 0 or args.start < 0:
            raise UsageError(f"--rate {args.rate} / --start {args.start}: must be >= 0")
        try:
            first, last = recording_span(args.files)
        except Exception as exc:
            raise UsageError(f"{', '.join(map(str, args.files))}: not a readable recording ({exc})")
        opts = zenoh_options(args)
        shutdown = Shutdown()
        stop = threading.Event()
        shutdown.add_waker(stop.set)
        log.info("playing %.1f s of %s from %.1f s at rate %g", (last - first) / 1e9, ", ".join(map(str, args.files)), args.start, args.rate)
        with Bus(opts, Keys("plcsafe"), "player", f"play-{int(time.time())}", shutdown=shutdown) as bus:
            try:
                stats = play(args.files, bus.session, rate=args.rate, start_s=args.start, keys=args.keys, stop=stop,
                             wait_subscribers=args.wait_subscriber, wait_timeout_s=args.wait_timeout)
            except TimeoutError as exc:
                print(f"plcsafe play: {exc}")
                return 1
        log.info("played %d messages on %d keys (at most %.1f ms behind the recorded pace)", stats.messages, len(stats.by_topic), stats.behind_max_ms)
        return 0

    return main(argv)
