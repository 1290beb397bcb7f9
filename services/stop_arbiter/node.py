"""The stop arbiter's Zenoh adapter: subscribe, decode, feed the core, publish permits first.

One loop drives :class:`services.stop_arbiter.core.Arbiter` from ``bus.poll`` with a timeout
of at most one heartbeat period. Every item is handed to the core as it is decoded, and any
permit that changed is published before anything else happens (no file I/O, no logging on
that path). Incidents go to a writer thread that appends them to the log (fsync) and only
then publishes them, so a slow disk never stalls the loop or the heartbeat. The heartbeat publishes every robot's permit at ``permit_rate_hz`` with ``valid_until_ns = now +
permit_validity_s`` on the SAFETY QoS, and the state goes out on change and at ~2 Hz.

A message of the wrong type, or naming another sensor or robot than its key, counts as a
decode error on that key: on a safety key that stops the robots concerned.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from common.realtime import settle_heap
from common.bus import SAFETY, STATE, Bus, Received, Shutdown, ZenohOptions, now_ns
from common.config import Cell
from common.messages import Detection, Health, JointState, Message, ResetRequest, RobotStatus, SafetyCurtain
from common.signing import KeyDir, open_cell_keys
from services.stop_arbiter.core import WATCHED_SERVICES, Actions, Arbiter
from services.stop_arbiter.incidents import IncidentLog, IncidentWriter

log = logging.getLogger("plcsafe.stop_arbiter")

__all__ = ["SERVICE", "STATE_PERIOD_S", "run_arbiter"]

SERVICE = "stop_arbiter"
STATE_PERIOD_S = 0.5
SWITCH_INTERVAL_S = 0.0005


@dataclass(frozen=True)
class _Route:
    kind: str  # detections | health | curtain | joints | status | reset
    ident: str  # sensor or robot id ('' for reset)
    type: type[Message]


def run_arbiter(
    cell: Cell,
    opts: ZenohOptions,
    *,
    node_id: str = "main",
    incident_log: Optional[str | Path] = None,
    shutdown: Optional[Shutdown] = None,
    mapping_tolerance_m: Optional[float] = None,
    ready: Optional[threading.Event] = None,
    signing_keys: Optional[KeyDir] = None,
) -> int:
    """Run the arbiter until shutdown; returns the exit code. ``signing_keys``: the cell's signing keys
    (default: opened from the cell, development keys for a simulated cell without any)."""
    shutdown = shutdown or Shutdown(install=False)
    # Zenoh's callback threads need the GIL to enqueue a sample; with the default 5 ms switch
    # interval a sample arriving while the loop computes waits up to 5 ms for it.
    sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
    keys = cell.keys
    path = Path(incident_log or cell.safety.incident_log)
    extra = {} if mapping_tolerance_m is None else {"mapping_tolerance_m": mapping_tolerance_m}
    signing_keys = signing_keys or open_cell_keys(cell, log.warning)
    extra.update(signer=signing_keys, operators=signing_keys.operator_keys())
    with IncidentLog(path) as ilog, Bus(opts, keys, SERVICE, node_id, shutdown=shutdown) as bus:
        arbiter = Arbiter(cell, now_ns(), arbiter_id=node_id, **extra)
        permit_pubs = {r.id: bus.publisher(keys.permit(r.id), SAFETY) for r in cell.robots}
        state_pub = bus.publisher(keys.arbiter_state, STATE)
        incident_pub = bus.publisher(keys.arbiter_incident, STATE)
        reply_pub = bus.publisher(keys.arbiter_reset_reply, STATE)
        writer = IncidentWriter(ilog, incident_pub.put)

        routes: dict[Any, _Route] = {}
        for s in cell.sensors:
            routes[bus.subscribe(keys.detections(s.id))] = _Route("detections", s.id, Detection)
            routes[bus.subscribe(keys.health(s.id))] = _Route("health", s.id, Health)
            # Latest-value streams: after a stall only the newest curtain and joints matter
            # (every Detection counts towards a debounce run, so those stay FIFO).
            routes[bus.subscribe(keys.curtain(s.id), depth=1)] = _Route("curtain", s.id, SafetyCurtain)
        for r in cell.robots:
            routes[bus.subscribe(keys.joints(r.id), depth=1)] = _Route("joints", r.id, JointState)
            routes[bus.subscribe(keys.status(r.id))] = _Route("status", r.id, RobotStatus)
        routes[bus.subscribe(keys.arbiter_reset)] = _Route("reset", "", ResetRequest)
        for service in WATCHED_SERVICES:
            bus.watch_liveliness(keys.alive_of(service))
        # the stop path first: of what arrived together, detections are handled before the rest
        detection_subs = [sub for sub, route in routes.items() if route.kind == "detections"]

        settle_heap()
        handlers = {
            "detections": arbiter.on_detection,
            "health": arbiter.on_health,
            "curtain": arbiter.on_curtain,
            "joints": arbiter.on_joints,
            "status": arbiter.on_status,
            "reset": arbiter.on_reset,
        }

        def dispatch(item: Received) -> Actions:
            if item.alive is not None:
                parsed = keys.parse_alive(item.key)
                if parsed is None:
                    return Actions()
                return arbiter.on_liveliness(parsed[0], parsed[1], item.alive, item.recv_ns)
            route = routes.get(item.sub)
            if route is None:
                return Actions()
            if item.error is not None:
                return arbiter.on_decode_error(item.key, item.recv_ns, str(item.error))
            msg = item.message
            name = getattr(msg, "sensor", None) if route.kind in ("detections", "health", "curtain") else getattr(msg, "robot", None)
            if not isinstance(msg, route.type) or (route.kind != "reset" and name != route.ident):
                bus.decode_log.record(item.key, _WrongMessage(route, msg))
                return arbiter.on_decode_error(item.key, item.recv_ns, f"expected {route.type.__name__} of {route.ident}, got {type(msg).__name__}")
            return handlers[route.kind](msg, item.recv_ns)

        internal_ms: list[float] = []  # receipt of the input -> stop permit handed to zenoh

        def handle(acts: Actions, recv_ns: int = 0) -> None:
            published: dict[str, int] = {}
            for permit in acts.permits:  # the latency-critical step: nothing before it
                permit_pubs[permit.robot].put(permit)
                published[permit.robot] = now_ns()
            if recv_ns and any(i.robot_stopped_ns == 0 for i in acts.incidents) and len(internal_ms) < 100_000:
                internal_ms.append((now_ns() - recv_ns) / 1e6)
            for permit in acts.permits:
                if permit.allowed:
                    log.info("%s resumed", permit.robot)
            for incident in acts.incidents:
                if incident.robot_stopped_ns == 0:
                    t = published.get(incident.robot)
                    incident = (arbiter.set_withdrawn(incident.incident_id, t) if t else None) or incident
                    event = "stop"
                    log.warning("%s stopped: %s", incident.robot, incident.detail)
                else:
                    event = "stopped"
                writer.submit(incident, event)  # on disk first, then on the bus (writer thread)
            for record in acts.records:
                writer.submit_record(record)  # who reset what, on disk
            for reply in acts.replies:
                reply_pub.put(reply)
                log.info("reset %s by %s: %s (%s)", reply.robot, reply.operator, "accepted" if reply.accepted else "refused", reply.reason)
            if acts.state_changed:
                state_pub.put(arbiter.state_message(now_ns()))

        period_s = 1.0 / cell.safety.permit_rate_hz
        for permit in arbiter.permits(now_ns()):
            permit_pubs[permit.robot].put(permit)
        state_pub.put(arbiter.state_message(now_ns()))
        next_beat = time.monotonic() + period_s
        next_state = time.monotonic() + STATE_PERIOD_S
        log.info("stop arbiter %s up: %d robots, %d sensors, incidents -> %s", node_id, len(cell.robots), len(cell.sensors), path)
        if ready is not None:
            ready.set()
        try:
            while not shutdown.is_set():
                for item in bus.poll(max(0.0, next_beat - time.monotonic()), first=detection_subs):
                    acts = dispatch(item)
                    if acts:
                        handle(acts, item.recv_ns)
                acts = arbiter.tick(now_ns())
                if acts:
                    handle(acts)
                t = time.monotonic()
                if t >= next_beat:
                    stamp = now_ns()
                    for permit in arbiter.permits(stamp):
                        permit_pubs[permit.robot].put(permit)
                    next_beat += period_s
                    if next_beat < t:  # fell behind (the machine stalled): beat from now on
                        next_beat = t + period_s
                if t >= next_state:
                    state_pub.put(arbiter.state_message(now_ns()))
                    next_state = t + STATE_PERIOD_S
        finally:
            # Leaving (or failing): withdraw every permit explicitly, then drain the incident
            # writer. The robots would stop on their permit timeout anyway.
            stamp = now_ns()
            for robot_id, pub in permit_pubs.items():
                pub.put(arbiter.permit(robot_id, stamp, withdraw="arbiter shutting down"))
            writer.close()
        if internal_ms:
            lat = sorted(internal_ms)
            log.info("stops: %d; input received -> stop permit sent: p50 %.2f ms, p99 %.2f ms, max %.2f ms",
                     len(lat), lat[len(lat) // 2], lat[min(len(lat) - 1, int(0.99 * len(lat)))], lat[-1])
        log.info("stop arbiter %s down", node_id)
    return 0


class _WrongMessage(Exception):
    """A well-formed message that does not belong on its key (for the decode log)."""

    def __init__(self, route: _Route, msg: Any):
        self.field = "schema" if not isinstance(msg, route.type) else ("sensor" if route.kind in ("detections", "health", "curtain") else "robot")
        super().__init__(f"expected {route.type.__name__} of {route.ident!r}, got {type(msg).__name__}")
