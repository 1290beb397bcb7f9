"""The incident log: one JSON line per stop event, on disk before anyone hears of it.

Semantics (documented in docs/stop_arbiter.md):

- When a robot is stopped, a ``"event": "stop"`` line holds the complete Incident as known
  then (robot, cause, sensor, first-hit capture, detection, permit-withdrawn times, hit
  points); ``robot_stopped_ns`` is 0.
- When the robot reports ``stopped``, a ``"event": "stopped"`` line repeats the record with
  the same ``incident_id`` and ``robot_stopped_ns`` filled in. It supersedes the first line.

Every line is written with one ``write`` call, flushed and ``fsync``-ed before the Incident is
published on the bus, so a SIGKILL at any moment after a publication leaves the record on
disk. A crash during a write can leave a torn last line; :func:`read_incidents` skips it.
This module never imports zenoh.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from common.messages import Incident, to_jsonable

log = logging.getLogger("plcsafe.stop_arbiter.incidents")

__all__ = ["IncidentLog", "incident_record", "read_incidents", "read_lines"]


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

    def append(self, incident: Incident, event: str) -> None:
        """Write one line and make it durable (one write, then fsync)."""
        line = (json.dumps(incident_record(incident, event), separators=(",", ":")) + "\n").encode()
        view = memoryview(line)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self.written += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "IncidentLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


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


def read_incidents(path: str | Path) -> dict[str, dict[str, Any]]:
    """One record per stop, by incident_id: the latest line of each (a 'stopped' update wins)."""
    merged: dict[str, dict[str, Any]] = {}
    for record in read_lines(path):
        merged[record["incident_id"]] = record
    return merged
