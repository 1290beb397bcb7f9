"""The stop arbiter on the node runtime: what it listens to, when it beats, permits first.

:class:`ArbiterService` wraps :class:`services.stop_arbiter.core.Arbiter` for
:func:`common.runtime.run`. Every sample goes to the core as it arrives (detections ahead of
what arrived with them); any permit that changed is published before anything else (no file
I/O, no logging on that path). Incidents go to a writer thread that appends them to the log
(fsync) and only then publishes them, so a slow disk never stalls the loop or the heartbeat.
The heartbeat publishes every robot's permit at ``permit_rate_hz`` (SAFETY), the state goes
out on change and at ~2 Hz (SNAPSHOT: the next one replaces it).

A message of the wrong type, or naming another sensor or robot than its key, is refused by the
runtime before the core sees it and reaches :meth:`ArbiterService.on_invalid`: a decode error
on that key, which on a safety key stops the robots concerned.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Optional

from common.config import Cell
from common.messages import Detection, Health, JointState, ResetRequest, RobotStatus, SafetyCurtain
from common.runtime import Input, Liveliness, Outputs, QoS, Service, Timer, WallClock
from common.signing import KeyDir, open_cell_keys
from services.stop_arbiter.core import WATCHED_SERVICES, Actions, Arbiter
from services.stop_arbiter.incidents import IncidentLog, IncidentWriter, alive_path, read_alive, write_alive

log = logging.getLogger("plcsafe.stop_arbiter")

__all__ = ["SERVICE", "STATE_PERIOD_S", "ArbiterService"]

SERVICE = "stop_arbiter"
STATE_PERIOD_S = 0.5
SWITCH_INTERVAL_S = 0.0005
MAX_LATENCY_SAMPLES = 100_000


class ArbiterService(Service):
    """The arbiter's declarations and the thin handling of its :class:`Actions`."""

    name = SERVICE

    def __init__(self, cell: Cell, *, node_id: str = "main", incident_log: Optional[str | Path] = None,
                 mapping_tolerance_m: Optional[float] = None, start_ns: Optional[int] = None, signing_keys: Optional[KeyDir] = None):
        """``signing_keys``: the cell's signing keys (default: opened from the cell, development
        keys for a simulated cell without any)."""
        self.cell, self.keys, self.node_id = cell, cell.keys, node_id
        self.path = Path(incident_log or cell.safety.incident_log)
        extra: dict = {} if mapping_tolerance_m is None else {"mapping_tolerance_m": mapping_tolerance_m}
        signing_keys = signing_keys or open_cell_keys(cell, log.warning)
        extra.update(signer=signing_keys, operators=signing_keys.operator_keys())
        self.ilog = IncidentLog(self.path)  # opened now: an unwritable log refuses to start
        self.alive_file = alive_path(self.path)
        self.previous = read_alive(self.alive_file)  # the previous run's last alive record, before this one replaces it
        self._running: list[str] | None = None  # the permitted robots in the last alive record queued
        self.arbiter = Arbiter(cell, WallClock().now_ns() if start_ns is None else start_ns, arbiter_id=node_id, **extra)
        self.internal_ms: list[float] = []  # receipt of the input -> stop permit handed to the transport
        self.writer: IncidentWriter | None = None

    # ------------------------------------------------------------------ declarations

    def inputs(self) -> list[Input | Liveliness]:
        keys, a = self.keys, self.arbiter
        ins: list[Input | Liveliness] = []
        for s in self.cell.sensors:
            own = ("sensor", s.id)
            ins.append(Input(keys.detections(s.id), Detection, self._on(a.on_detection), first=True, owner=own))
            ins.append(Input(keys.health(s.id), Health, self._on(a.on_health), owner=own))
            # latest-value streams: after a stall only the newest curtain and joints matter
            # (every Detection counts towards a debounce run, so those stay FIFO); an
            # interleaved sensor sends one curtain per robot per frame: the newest of each
            ins.append(Input(keys.curtain(s.id), SafetyCurtain, self._on(a.on_curtain), depth=s.turns, owner=own))
        for r in self.cell.robots:
            own = ("robot", r.id)
            ins.append(Input(keys.joints(r.id), JointState, self._on(a.on_joints), depth=1, owner=own))
            ins.append(Input(keys.status(r.id), RobotStatus, self._on(a.on_status), owner=own))
        ins.append(Input(keys.arbiter_reset, ResetRequest, self._on(a.on_reset)))
        ins += [Liveliness(keys.alive_of(service), self._on_alive) for service in WATCHED_SERVICES]
        return ins

    def timers(self) -> list[Timer]:
        return [Timer(self._beat, period_s=1.0 / self.cell.safety.permit_rate_hz, name="heartbeat"),
                Timer(self._state, period_s=STATE_PERIOD_S, name="state")]

    # ------------------------------------------------------------------ hooks

    def start(self, now_ns: int) -> Outputs:
        self.writer = IncidentWriter(self.ilog, lambda inc: self.ctx.publish(self.keys.arbiter_incident, inc, QoS.STATE))
        # Zenoh's callback threads need the GIL to enqueue a sample; with the default 5 ms switch
        # interval a sample arriving while the loop computes waits up to 5 ms for it.
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        log.info("stop arbiter %s up: %d robots, %d sensors, incidents -> %s", self.node_id, len(self.cell.robots), len(self.cell.sensors), self.path)
        prev = self.previous
        unclean = prev is not None and not prev.get("clean")
        self.writer.submit_record({"event": "arbiter_start", "stamp_ns": now_ns, "arbiter_id": self.node_id, "pid": os.getpid(),
                                   "previous_exit": None if prev is None else ("unclean" if unclean else "clean"),
                                   **({"previous": prev} if unclean else {})})
        if unclean:
            acts = self.arbiter.on_unclean_restart(prev, now_ns)
            log.warning("the previous arbiter run (pid %s) ended without a clean exit, last known alive %.1f s ago; robots permitted then: %s",
                        prev.get("pid"), (now_ns - int(prev.get("alive_ns", 0))) / 1e9, ", ".join(prev.get("running", [])) or "none")
            for incident in acts.incidents:
                self.writer.submit(incident, "stop")  # on disk, then on the bus
        self._alive(now_ns)
        return []  # the heartbeat and state timers fire at start

    def advance(self, now_ns: int) -> Outputs:
        return self._actions(self.arbiter.check_stall(now_ns).extend(self.arbiter.tick(now_ns)))

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        return self._actions(self.arbiter.check_stall(now_ns).extend(self.arbiter.on_decode_error(key, now_ns, reason)), now_ns)

    def stop(self, now_ns: int) -> Outputs:
        """Withdraw every permit explicitly (the robots would stop on their timeout anyway),
        then drain the incident writer."""
        outs: Outputs = []
        for r in self.cell.robots:  # signed as withdrawn (a copy with allowed flipped would not verify)
            outs.append((self.keys.permit(r.id), self.arbiter.permit(r.id, now_ns, withdraw="arbiter shutting down"), QoS.SAFETY))
        outs.append(self._close)
        return outs

    def summary(self) -> str:
        if not self.internal_ms:
            return f"stop arbiter {self.node_id} down"
        lat = sorted(self.internal_ms)
        return (f"stops: {len(lat)}; input received -> stop permit sent: p50 {lat[len(lat) // 2]:.2f} ms, "
                f"p99 {lat[min(len(lat) - 1, int(0.99 * len(lat)))]:.2f} ms, max {lat[-1]:.2f} ms")

    # ------------------------------------------------------------------ internals

    def _on(self, handler):
        # a stall is noticed before the event: its stops go out ahead of whatever the event does
        return lambda msg, now_ns: self._actions(self.arbiter.check_stall(now_ns).extend(handler(msg, now_ns)), now_ns)

    def _on_alive(self, key: str, alive: bool, now_ns: int) -> Outputs:
        parsed = self.keys.parse_alive(key)
        stalled = self.arbiter.check_stall(now_ns)
        return self._actions(stalled if parsed is None else stalled.extend(self.arbiter.on_liveliness(parsed[0], parsed[1], alive, now_ns)))

    def _alive_record(self, now_ns: int, clean: bool = False) -> dict:
        return {"arbiter_id": self.node_id, "pid": os.getpid(), "started_ns": self.arbiter.started_ns, "alive_ns": now_ns,
                "running": self.arbiter.running(), "clean": clean}

    def _alive(self, now_ns: int) -> None:
        """Queue the alive record (every state period, and when the permitted robots change)."""
        if self.writer is not None:
            record = self._alive_record(now_ns)
            self._running = record["running"]
            self.writer.submit_alive(self.alive_file, record)

    def _beat(self, now_ns: int) -> Outputs:
        return [(self.keys.permit(p.robot), p, QoS.SAFETY) for p in self.arbiter.permits(now_ns)]

    def _state(self, now_ns: int) -> Outputs:
        self._alive(now_ns)
        return [(self.keys.arbiter_state, self.arbiter.state_message(now_ns), QoS.SNAPSHOT)]

    def _actions(self, acts: Actions, recv_ns: int = 0) -> Outputs:
        """Permits first; then, once they went out, incidents (stamped with the instant the
        permits were handed to the transport), replies, state."""
        if not acts:
            return []
        handed: list[int] = []
        outs: Outputs = [lambda t: handed.append(t) or []]  # runs just before the first put
        outs += [(self.keys.permit(p.robot), p, QoS.SAFETY) for p in acts.permits]
        outs.append(lambda sent_ns: self._after_permits(acts, recv_ns, handed[0], sent_ns))
        return outs

    def _after_permits(self, acts: Actions, recv_ns: int, handed_ns: int, sent_ns: int) -> Outputs:
        stopped = {p.robot for p in acts.permits}
        if recv_ns and any(i.robot_stopped_ns == 0 for i in acts.incidents) and len(self.internal_ms) < MAX_LATENCY_SAMPLES:
            self.internal_ms.append((sent_ns - recv_ns) / 1e6)
        for permit in acts.permits:
            if permit.allowed:
                log.info("%s resumed", permit.robot)
        if acts.permits and self.arbiter.running() != self._running:
            self._alive(sent_ns)
        for incident in acts.incidents:
            if incident.robot_stopped_ns == 0:
                if incident.robot in stopped:
                    incident = self.arbiter.set_withdrawn(incident.incident_id, handed_ns) or incident
                event = "stop"
                log.warning("%s stopped: %s", incident.robot, incident.detail)
            else:
                event = "stopped"
            self.writer.submit(incident, event)  # type: ignore[union-attr]  # on disk first, then on the bus
        for record in acts.records:
            self.writer.submit_record(record)  # type: ignore[union-attr]  # who reset what, on disk
        outs: Outputs = []
        for reply in acts.replies:
            outs.append((self.keys.arbiter_reset_reply, reply, QoS.STATE))
            log.info("reset %s by %s: %s (%s)", reply.robot, reply.operator, "accepted" if reply.accepted else "refused", reply.reason)
        if acts.state_changed:
            outs.append((self.keys.arbiter_state, self.arbiter.state_message(sent_ns), QoS.SNAPSHOT))
        return outs

    def _close(self, now_ns: int) -> Outputs:
        """Drain the log, then mark this run's alive record clean (a run that never gets here
        is found unclean by the next start)."""
        if self.writer is not None:
            self.writer.submit_record({"event": "arbiter_exit", "stamp_ns": now_ns, "arbiter_id": self.node_id, "pid": os.getpid()})
            self.writer.close()
            self.writer = None
            try:
                write_alive(self.alive_file, self._alive_record(now_ns, clean=True))
            except OSError as exc:
                log.error("alive record %s: could not mark the exit clean: %s (the next start reports an unclean exit)", self.alive_file, exc)
        self.ilog.__exit__(None, None, None)
        return []
