"""The curtain planner's thin adapter: joint streams in, one SafetyCurtain per frame out.

One process per sensor. It keeps the latest JointState of each robot the sensor guards
(depth-1 subscriptions), and on a timer at the sensor's frame rate asks the core for a curtain
and publishes it on ``keys.curtain(sensor)`` with SAFETY QoS. A malformed joint message, or one
for the wrong robot, replaces that robot's input with "invalid" until a good one arrives: the
core flags the robot and the arbiter stops it (never a silently old curtain). Staleness is the
core's decision, from the joint stamp and the runtime's clock. :class:`PlannerService` is what
:func:`common.runtime.run` runs.

An interleaved sensor (``interleave = true``) has one planner per guarded robot
(``core.planners_for``): each tick publishes each robot's curtain on the same key, one message
each, ``SafetyCurtain.robots`` naming whose it is; the driver keeps the latest of each and
images them in turn.

Liveliness: ``alive/curtain_planner/<id>`` (the id defaults to the sensor id).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from common.config import Cell
from common.runtime import Input, Liveliness, Outputs, QoS, RateLimitedLog, Service, Timer
from common.messages import JointState, Permit, SensorPoseEstimate
from common.pose import PoseBound
from services.curtain_planner.core import CurtainPlan, CurtainPlanner, JointSample, cell_floor_ranges, curtain_message
from services.curtain_planner.planar import FixedPlanar

log = logging.getLogger("plcsafe.curtain_planner")

SERVICE = "curtain_planner"


@dataclass(frozen=True)
class NodeOptions:
    """How the node runs (the planner's own options go to the core)."""

    rate_hz: float | None = None  # None = the sensor's fps
    node_id: str | None = None  # None = the sensor id
    planar: FixedPlanar | None = None  # fixed planar curtains instead of dynamic ones


class PlannerService(Service):
    """The planner's declarations: the guarded robots' joints in, a curtain per frame out."""

    name = SERVICE

    def __init__(self, cell: Cell, sensor_id: str, planner: CurtainPlanner | Sequence[CurtainPlanner], options: NodeOptions = NodeOptions()):
        """``planner``: the sensor's planner, or its planners (``core.planners_for``: one per
        guarded robot on an interleaved sensor), each planned and published every tick."""
        self.planners = [planner] if isinstance(planner, CurtainPlanner) else list(planner)
        self.cell, self.keys, self.sensor_id, self.planner, self.options = cell, cell.keys, sensor_id, self.planners[0], options
        self.node_id = options.node_id or sensor_id
        self.period_s = 1.0 / (options.rate_hz or self.planner.sensor.fps)
        self.robot_ids = tuple(r for p in self.planners for r in p.robot_ids)
        self.latest: dict[str, JointSample | str | None] = {r: None for r in self.robot_ids}
        self.seq = 0
        self.robot_of_key = {self.keys.joints(r): r for r in self.robot_ids}
        self.permit_keys = {self.keys.permit(r) for r in self.robot_ids}
        self._flags = RateLimitedLog(log)
        self.pose_bound = PoseBound.from_cell(cell, sensor_id)
        self.poses_rejected = 0

    def inputs(self) -> list[Input | Liveliness]:
        # the permits say which robots the arbiter holds: their zones are swept in shells
        # (CurtainPlanner.set_held; a fixed planar curtain sweeps nothing)
        checks = [] if self.options.planar is not None or not self.planner.options.zone_check_shells else [
            Input(self.keys.permit(r), Permit, self._permit_of(r), depth=1) for r in self.robot_ids]
        return [*(Input(self.keys.joints(r), JointState, self._joints_of(r), depth=1, owner=("robot", r)) for r in self.robot_ids),
                Input(self.keys.pose(self.sensor_id), SensorPoseEstimate, self._pose, depth=4), *checks]

    def timers(self) -> list[Timer]:
        return [Timer(self._plan, period_s=self.period_s, name="frame")]

    def start(self, now_ns: int) -> Outputs:
        log.info("planning curtains of %s for %s at %.1f Hz on %s", self.sensor_id, ", ".join(self.robot_ids), 1.0 / self.period_s, self.keys.curtain(self.sensor_id))
        return []

    def _permit_of(self, robot: str):
        """Not verified here: only the arbiter may put permits (the router's access control),
        and a permit can only make the planner sweep the zone of a robot at rest by its joints,
        which delays a resume and never causes one (CurtainPlanner.on_permit)."""
        def on(msg: Permit, now_ns: int) -> Outputs:
            for planner in self.planners:  # (each takes only its own robots)
                planner.on_permit(robot, msg)
            return []

        return on

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        if inp.key in self.permit_keys:
            return []  # the planner's view of the robot stays as it was (the runtime logged why)
        if inp.key == self.keys.pose(self.sensor_id):
            self.poses_rejected += 1  # the pose in use stays (the runtime logged why)
            return []
        # "invalid" until a good one arrives: the core flags the robot, the arbiter stops it
        self.latest[self.robot_of_key[inp.key]] = f"unusable joint message on {key}: {reason}"
        return []

    def summary(self) -> str:
        return f"curtain planner of {self.sensor_id} stopped after {self.seq} curtains"

    def _joints_of(self, robot: str):
        def on(msg: JointState, now_ns: int) -> Outputs:
            self.latest[robot] = JointSample(tuple(msg.names), msg.position, msg.velocity, msg.stamp_ns)
            return []

        return on

    def _pose(self, msg: SensorPoseEstimate, now_ns: int) -> Outputs:
        """The reconstructor's refined pose of the sensor (``common.pose``): within the cell's
        bound, the curtains are planned through it from the next frame on; beyond it, or after
        such a one, the pose in use stays (the driver reports the health fault that stops the
        robots); a malformed one is counted and dropped."""
        verdict = self.pose_bound.judge(msg)
        if verdict.kind == "invalid":
            self.poses_rejected += 1
            log.warning("pose estimate seq %d dropped (%d so far): %s", msg.seq, self.poses_rejected, verdict.reason)
        elif verdict.kind in ("fault", "latched"):
            log.error("pose estimate of sweep %d not adopted: %s", msg.sweep_id, verdict.reason)
        elif not np.array_equal(msg.world_from_sensor, self.planner.sensor.world_from_sensor):  # (not the same one re-published)
            floor = cell_floor_ranges(self.cell, self.planner.sensor.with_pose(msg.world_from_sensor))
            for planner in self.planners:
                planner.adopt_pose(msg.world_from_sensor, floor)
            log.info("planning through the refined pose of sweep %d: %.1f mm / %.3f deg from the cell file's (from %s)",
                     msg.sweep_id, verdict.translation_m * 1e3, verdict.rotation_deg, ", ".join(msg.constraints))
        return []

    def _plan(self, now_ns: int) -> Outputs:
        out: Outputs = []
        for planner in self.planners:
            plan = planner.plan(self.latest, now_ns)
            if self.options.planar is not None:
                plan = self.options.planar.apply(plan)
            msg = curtain_message(self.sensor_id, plan, self.seq, self.ctx.now_ns())
            self.seq += 1
            out += [(self.keys.curtain(self.sensor_id), msg, QoS.SAFETY), lambda t, plan=plan: self._log_flags(plan)]
        return out

    def _log_flags(self, plan: CurtainPlan) -> Outputs:
        """A robot's flag reason when it changes, not every frame (reasons carry ages: compare
        their leading words only)."""
        for rid in plan.robots:
            reason = plan.flagged.get(rid)
            if self._flags.changed(rid, None if reason is None else reason.split(":")[0]):
                if reason is None:
                    log.info("robot %s: curtain planned", rid)
                else:
                    log.warning("robot %s flagged: %s", rid, reason)
        return []
