"""The incident log: one JSON line per stop event, on disk before anyone hears of it.

Semantics (documented in docs/stop_arbiter.md):

- When a robot is stopped, a ``"event": "stop"`` line holds the complete Incident as known
  then (robot, cause, sensor, first-hit capture, detection, permit-withdrawn times, hit
  points); ``robot_stopped_ns`` is 0.
- When the robot reports ``stopped``, a ``"event": "stopped"`` line repeats the record with
  the same ``incident_id`` and ``robot_stopped_ns`` filled in. It supersedes the first line.
- Every reset request answered, authenticated or not, is a ``"event": "reset"`` line: robot,
  operator, the key id that signed it, accepted and the reason (who reset what). Readers of
  incidents skip these lines (they carry no ``incident_id``); :func:`read_resets` reads them.

Every line is written with one ``write`` call and ``fsync``-ed before the Incident is
published on the bus (by :class:`IncidentWriter`, on its own thread so that a slow disk never
stalls the safety loop), so a SIGKILL at any moment after a publication leaves the record on
disk. A crash during a write can leave a torn last line; :func:`read_incidents` skips it.
While the disk refuses a line (full), the writer holds it in memory and retries, and the
Incident is published without waiting: then, and only then, a published Incident may not be on
disk yet (it is written when space returns, or logged as LOST when the arbiter exits first).

Beside the log, the arbiter keeps its **alive record** (``<log>.alive``, :func:`alive_path`): one
JSON object, rewritten in place by the writer thread every state period and whenever the set
of permitted robots changes: ``arbiter_id``, ``pid``, ``started_ns``, ``alive_ns`` (when it was
written), ``running`` (the robots permitted then) and ``clean`` (true only once a clean exit
has drained the log). A started arbiter that finds the record not clean knows its previous
run died (SIGKILL, a crash, power lost) and logs the stops that death caused
(docs/stop_arbiter.md, "Incidents"). The log itself gets an ``arbiter_start`` line at every start
and an ``arbiter_exit`` line at a clean exit.

This module never imports zenoh.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Callable

from common.messages import Incident, ResetReply, to_jsonable

log = logging.getLogger("plcsafe.stop_arbiter.incidents")

REMIND_S = 30.0  # a disk that keeps failing is logged again this often

__all__ = ["IncidentLog", "IncidentWriter", "alive_path", "incident_record", "read_alive", "read_incidents", "read_lines", "read_resets",
           "reset_record", "write_alive"]

_ALIVE = "alive"  # a queue item of the writer: replace the alive record (not held on failure)


def alive_path(log_path: str | Path) -> Path:
    """The alive record beside an incident log."""
    p = Path(log_path)
    return p.with_name(p.name + ".alive")


ALIVE_BYTES = 4096  # the alive record is rewritten in place, padded to this size


def write_alive(path: str | Path, record: dict[str, Any]) -> None:
    """Rewrite the alive record in place: one ``pwrite`` at offset 0, padded with spaces to
    ``ALIVE_BYTES``, so that the file keeps the one block it got at its first write (no block is
    freed and taken again: a full disk neither takes the record away nor gets a block from it).
    Not fsync-ed: it survives the death of the process, which is what it is for; after a power
    loss it may be older (conservative: it is the last time known alive) or torn (unreadable:
    :func:`read_alive` says so)."""
    data = json.dumps(record, separators=(",", ":")).encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        data += b" " * (max(ALIVE_BYTES, os.fstat(fd).st_size) - len(data))  # over all of an older, longer record
        os.pwrite(fd, data, 0)
    finally:
        os.close(fd)


def read_alive(path: str | Path) -> dict[str, Any] | None:
    """The alive record, or None when there is none (a first start) or it cannot be read."""
    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable alive record (%s): the previous run's end is unknown", path, exc)
        return None
    return record if isinstance(record, dict) else None


def incident_record(incident: Incident, event: str) -> dict[str, Any]:
    """The JSON object of one log line."""
    return {"event": event, **to_jsonable(incident, max_array=1 << 20)}


class IncidentLog:
    """Append-only JSON-lines file, fsync-ed per record."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.written = 0
        self._torn = False  # a failed write left a partial line at the end
        self._terminate_torn_line()

    def _terminate_torn_line(self) -> None:
        """After a crash in the middle of a write, end the torn line so the next record starts
        on a line of its own (read_lines then skips just the torn one)."""
        size = os.fstat(self._fd).st_size
        if size == 0:
            return
        with open(self.path, "rb") as f:
            f.seek(size - 1)
            if f.read(1) != b"\n":
                os.write(self._fd, b"\n")
                os.fsync(self._fd)
                log.warning("%s: the last line was torn (a crash mid-write?); it is skipped when read", self.path)

    def append(self, incident: Incident, event: str) -> None:
        """Write one incident line and make it durable (one write, then fsync)."""
        self.append_record(incident_record(incident, event))

    def append_record(self, record: dict[str, Any]) -> None:
        """Write one JSON line and make it durable (one write, then fsync). An OSError (a full
        disk) may leave part of the line written: the next append first ends that torn line."""
        line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
        if self._torn:
            line = b"\n" + line
        view = memoryview(line)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError:
            self._torn = self._torn or len(view) < len(line)
            raise
        self._torn = False
        self.written += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "IncidentLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class IncidentWriter:
    """Writes incident lines on its own thread, then hands each incident to ``on_written``.

    fsync can take tens of milliseconds on an SD card; done on the safety loop it would stall
    the permit heartbeat (and every other robot's stops) for that long. The writer keeps the
    promise of the log instead: ``on_written`` (the bus publication) runs only once the line
    is on disk. Lines are written in submission order. ``close()`` drains the queue.

    A line that cannot be written (a full disk, an I/O error) is kept in memory, in order, and
    written again every ``retry_s`` and before any later line, until it is on disk; meanwhile
    the incident is published anyway (the stop happened; the operator must hear of it), and
    ``unwritten`` counts the lines held. At ``close()`` whatever still cannot be written is
    logged as lost, line by line.
    """

    def __init__(self, log: IncidentLog, on_written: Callable[[Incident], None], *, retry_s: float = 0.5):
        self.log, self._on_written, self.retry_s = log, on_written, retry_s
        self._queue: queue.Queue = queue.Queue()
        self._pending: list[tuple[Incident | None, Any]] = []  # not yet on disk, in submission order (None: a record)
        self._failing_since: float | None = None
        self._reminded = 0.0
        self._alive_failed = -REMIND_S
        self._retry_at = 0.0  # when the held lines are tried again at the latest
        self._thread = threading.Thread(target=self._run, name="incident-writer", daemon=True)
        self._thread.start()

    @property
    def unwritten(self) -> int:
        return len(self._pending)

    def submit(self, incident: Incident, event: str) -> None:
        """Queue one line (never blocks the caller)."""
        self._queue.put((incident, event))

    def submit_record(self, record: dict[str, Any]) -> None:
        """Queue one non-incident line (a reset record), written in order, published by nobody."""
        self._queue.put((None, record))

    def submit_alive(self, path: Path, record: dict[str, Any]) -> None:
        """Queue a replacement of the alive record (a failure is logged, never held: the next one
        replaces it)."""
        self._queue.put((_ALIVE, (path, record)))

    def _flush(self) -> bool:
        """Write the held lines in order; False when one still fails (the rest stay held). A
        failing disk is logged when it starts failing, every ``REMIND_S`` while it fails, and
        when the held lines are on disk again."""
        while self._pending:
            incident, event = self._pending[0]
            try:
                if incident is None:
                    self.log.append_record(event)  # a reset record: event is the line
                else:
                    self.log.append(incident, event)
            except OSError as exc:
                now = time.monotonic()
                if self._failing_since is None or now - self._reminded >= REMIND_S:
                    log.error("incident log %s: write failed: %s (%d record(s) held in memory, retried every %g s)",
                              self.log.path, exc, len(self._pending), self.retry_s)
                    self._reminded = now
                if self._failing_since is None:
                    self._failing_since = now
                self._retry_at = now + self.retry_s
                return False
            self._pending.pop(0)
        if self._failing_since is not None:
            log.warning("incident log %s: the held records are written (the disk failed for %.1f s)", self.log.path,
                        time.monotonic() - self._failing_since)
            self._failing_since = None
        return True

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=self.retry_s if self._pending else None)
            except queue.Empty:
                self._flush()
                continue
            if item is None:
                if not self._flush():
                    for incident, event in self._pending:
                        if incident is None:
                            log.error("incident log %s: LOST record %s: could not be written", self.log.path, event)
                        else:
                            log.error("incident log %s: LOST %s line of incident %s (%s, %s): could not be written",
                                      self.log.path, event, incident.incident_id, incident.robot, incident.cause)
                return
            if item[0] is _ALIVE:
                try:
                    write_alive(*item[1])
                except OSError as exc:
                    now = time.monotonic()
                    if now - self._alive_failed >= REMIND_S:
                        log.error("alive record %s: write failed: %s", item[1][0], exc)
                        self._alive_failed = now
                if self._pending and time.monotonic() >= self._retry_at:
                    self._flush()  # these items come as often as the retry would: retry here too
                continue
            self._pending.append(item)
            self._flush()
            if item[0] is None:
                continue  # a record, not an incident: nothing to publish
            try:
                self._on_written(item[0])
            except Exception:  # a closing session must not kill the writer before the queue drains
                log.exception("incident %s: publication failed", item[0].incident_id)

    def close(self, timeout_s: float = 5.0) -> None:
        """Write everything queued (held lines get one last try), then stop the thread."""
        self._queue.put(None)
        self._thread.join(timeout_s)


def read_lines(path: str | Path) -> list[dict[str, Any]]:
    """Every parseable line of a log, in order (a torn or corrupt line is skipped and logged)."""
    out = []
    try:
        text = Path(path).read_text(errors="replace")
    except FileNotFoundError:
        return out
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s line %d: not JSON (torn write?), skipped", path, n)
            continue
        if isinstance(record, dict) and "incident_id" in record:
            out.append(record)
    return out


def reset_record(reply: ResetReply, key_id: str) -> dict[str, Any]:
    """The JSON object of a reset line: who asked to reset what, with which key, and the answer."""
    return {"event": "reset", "stamp_ns": reply.stamp_ns, "robot": reply.robot, "operator": reply.operator,
            "key_id": key_id, "accepted": reply.accepted, "reason": reply.reason}


def read_resets(path: str | Path) -> list[dict[str, Any]]:
    """Every reset line of a log, in order."""
    out = []
    try:
        text = Path(path).read_text(errors="replace")
    except FileNotFoundError:
        return out
    for line in text.splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("event") == "reset":
            out.append(record)
    return out


def read_incidents(path: str | Path) -> dict[str, dict[str, Any]]:
    """One record per stop, by incident_id: the latest line of each (a 'stopped' update wins)."""
    merged: dict[str, dict[str, Any]] = {}
    for record in read_lines(path):
        merged[record["incident_id"]] = record
    return merged
