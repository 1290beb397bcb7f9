"""The curtain planner's thin adapter: joint streams in, one SafetyCurtain per frame out.

One process per sensor. It keeps the latest JointState of each robot the sensor guards
(depth-1 subscriptions), and on a timer at the sensor's frame rate asks the core for a curtain
and publishes it on ``keys.curtain(sensor)`` with SAFETY QoS. A malformed joint message, or one
for the wrong robot, replaces that robot's input with "invalid" until a good one arrives: the
core flags the robot and the arbiter stops it (never a silently old curtain). Staleness is the
core's decision, from the joint stamp and the wall clock.

Liveliness: ``alive/curtain_planner/<id>`` (the id defaults to the sensor id).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from common.realtime import settle_heap
from common.bus import SAFETY, Bus, Shutdown, ZenohOptions, now_ns
from common.config import Cell
from common.messages import JointState
from services.curtain_planner.core import CurtainPlanner, JointSample, curtain_message
from services.curtain_planner.planar import FixedPlanar

log = logging.getLogger("plcsafe.curtain_planner")

SERVICE = "curtain_planner"


@dataclass(frozen=True)
class NodeOptions:
    """How the node runs (the planner's own options go to the core)."""

    rate_hz: float | None = None  # None = the sensor's fps
    node_id: str | None = None  # None = the sensor id
    planar: FixedPlanar | None = None  # fixed planar curtains instead of dynamic ones


class _FlagLog:
    """Logs a robot's flag reason when it changes, not every frame."""

    def __init__(self) -> None:
        self._last: dict[str, str | None] = {}

    def update(self, robots: tuple[str, ...], flagged: dict[str, str]) -> None:
        for rid in robots:
            reason = flagged.get(rid)
            # reasons carry numbers (ages); compare their leading words only
            key = None if reason is None else reason.split(":")[0]
            if key != self._last.get(rid, "<unset>"):
                if reason is None:
                    log.info("robot %s: curtain planned", rid)
                else:
                    log.warning("robot %s flagged: %s", rid, reason)
            self._last[rid] = key


def run(cell: Cell, sensor_id: str, zenoh: ZenohOptions, shutdown: Shutdown, planner: CurtainPlanner, options: NodeOptions = NodeOptions()) -> int:
    """Serve one sensor's curtains until shutdown. Returns the exit code."""
    keys = cell.keys
    period_s = 1.0 / (options.rate_hz or planner.sensor.fps)
    latest: dict[str, JointSample | str | None] = {r: None for r in planner.robot_ids}
    flag_log = _FlagLog()
    with Bus(zenoh, keys, SERVICE, options.node_id or sensor_id, shutdown=shutdown) as bus:
        subs = {bus.subscribe(keys.joints(r), name=r, depth=1).name: r for r in planner.robot_ids}
        pub = bus.publisher(keys.curtain(sensor_id), SAFETY)
        settle_heap()
        log.info("planning curtains of %s for %s at %.1f Hz on %s", sensor_id, ", ".join(planner.robot_ids), 1.0 / period_s, keys.curtain(sensor_id))
        seq = 0
        next_tick = time.monotonic()
        while not shutdown.is_set():
            for item in bus.poll(max(0.0, next_tick - time.monotonic())):
                robot = subs.get(item.sub.name)
                if robot is None:
                    continue
                if item.error is not None:
                    latest[robot] = f"malformed joint message: {item.error}"
                    continue
                msg = item.message
                if not isinstance(msg, JointState) or msg.robot != robot:
                    got = type(msg).__name__ if not isinstance(msg, JointState) else f"JointState of {msg.robot!r}"
                    latest[robot] = f"unexpected message on {item.key}: {got}"
                    continue
                latest[robot] = JointSample(tuple(msg.names), msg.position, msg.velocity, msg.stamp_ns)
            if time.monotonic() < next_tick:
                continue
            plan = planner.plan(latest, now_ns())
            if options.planar is not None:
                plan = options.planar.apply(plan)
            pub.put(curtain_message(sensor_id, plan, seq, now_ns()))
            flag_log.update(plan.robots, plan.flagged)
            seq += 1
            next_tick += period_s
            if next_tick < time.monotonic() - period_s:  # fell behind (suspended?): don't burst
                next_tick = time.monotonic()
    log.info("curtain planner of %s stopped after %d curtains", sensor_id, seq)
    return 0
