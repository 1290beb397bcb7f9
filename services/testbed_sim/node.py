"""The testbed_sim on the node runtime: drives :class:`SimCore` from the runtime's clock.

Subscribes to every robot's permit (FIFO: no permit is skipped) and publishes, per robot,
``JointState`` at the joint rate (SAFETY QoS: joints feed the safety curtain) and
``RobotStatus`` on every mode change and at the status rate (STATE), plus the ground truth:
``WorldState`` on ``sim/world`` at the world rate (SNAPSHOT: the next one replaces a lost one)
and each ``IntrusionEvent`` on ``sim/intrusion`` (STATE). A robot the cell says is on ROS 2
(``source = "ros2"``) is played the rmw_zenoh way instead (services/testbed_sim/ros2.py: on the
runtime's own Zenoh session, ``ctx.bus()``). Simulated time is the wall clock in ns, so ``sim_time_ns``
and every stamp compare directly with the other services' stamps.

Only permits the robot's verifier accepts count (signed by a key of the cell's keys directory,
for this robot, newer than the last, not expired: common.signing). A permit that fails to
decode, is not a Permit, or is refused is counted, logged (rate-limited) and treated as no
permit: the robot stops. :class:`SimService` is what :func:`common.runtime.run` runs; exits
within a second of SIGTERM.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from common.config import Cell
from common.runtime import Input, Liveliness, Outputs, QoS, Service, Timer, WallClock
from common.messages import Permit
from common.signing import Trusted, open_cell_keys
from services.testbed_sim.core import SimCore, build_trajectory
from services.testbed_sim.scenario import Scenario

log = logging.getLogger("plcsafe.testbed_sim")

SERVICE = "testbed_sim"


@dataclass(frozen=True)
class SimOptions:
    """Run options of the node (CLI flags, as typed values)."""

    joint_rate_hz: float = 40.0
    world_rate_hz: float = 100.0
    status_rate_hz: float = 10.0
    permit_timeout_s: float | None = None  # None: the cell's safety.permit_timeout_s
    duration_s: float | None = None  # None: until SIGINT/SIGTERM
    speed_scale: float = 1.0
    seed: int | None = None  # None: the scenario's seed
    repeat: bool = False  # replay the scenario's actors every duration_s

    def __post_init__(self) -> None:
        for name in ("joint_rate_hz", "world_rate_hz", "status_rate_hz", "speed_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if self.permit_timeout_s is not None and not (0 < self.permit_timeout_s <= 10):
            raise ValueError(f"permit_timeout_s must be in (0, 10] s, got {self.permit_timeout_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")


class SimService(Service):
    """The simulated cell's declarations: permits in; joints, statuses, the world out."""

    name = SERVICE

    def __init__(self, cell: Cell, scenario: Scenario, options: SimOptions, *, node_id: str = "main", start_ns: int | None = None,
                 trusted: Trusted | None = None):
        """``trusted``: the arbiter's permit keys (default: the cell's keys directory, followed live)."""
        self.cell, self.keys, self.scenario, self.options, self.node_id = cell, cell.keys, scenario, options, node_id
        trusted = trusted if trusted is not None else open_cell_keys(cell, log.warning).permit_keys()
        for r in cell.robots:  # solve the programs' IK before going on the bus
            build_trajectory(cell.robot_models[r.id])
        self.start_ns = WallClock().now_ns() if start_ns is None else start_ns
        self.end_ns = self.start_ns + int(options.duration_s * 1e9) if options.duration_s else None
        self.core = SimCore(
            cell, scenario, options.seed, start_ns=self.start_ns, speed_scale=options.speed_scale,
            permit_timeout_s=options.permit_timeout_s, repeat=options.repeat,
            trusted=trusted,
        )
        self.rejected = 0
        self.seq_joints = {r.id: 0 for r in cell.robots}
        self.seq_status = {r.id: 0 for r in cell.robots}
        self.seq_world = 0
        self.published_mode: dict[str, str | None] = {r.id: None for r in cell.robots}
        self.robot_of_key = {self.keys.permit(r.id): r.id for r in cell.robots}
        # robots on ROS 2: no plcsafe permit, joints or status; their ROS side is self.ros (start)
        self.ros_ids = {r.id for r in cell.robots if r.source == "ros2"}
        self.ros = None

    def inputs(self) -> list[Input | Liveliness]:
        # FIFO: no permit is skipped
        return [Input(self.keys.permit(r.id), Permit, self._permit_of(r.id)) for r in self.cell.robots if r.id not in self.ros_ids]

    def timers(self) -> list[Timer]:
        o = self.options
        timers = [
            Timer(lambda t: self._statuses(all_robots=True), period_s=1.0 / o.status_rate_hz, name="status"),
            Timer(self._joints, period_s=1.0 / o.joint_rate_hz, name="joints"),
            Timer(self._world, period_s=1.0 / o.world_rate_hz, name="world"),
            # wake when a held permit lapses, so the robot starts to stop on time (advance steps)
            Timer(lambda t: [], next_ns=self.core.next_deadline_ns, name="permit lapse"),
        ]
        if self.end_ns is not None:
            timers.append(Timer(self._end, next_ns=lambda: self.end_ns, name="end"))
        return timers

    def start(self, now_ns: int) -> Outputs:
        o, core = self.options, self.core
        log.info(
            "simulating cell %r, scenario %r (seed %d, %d actors), %d robots; joints %.0f Hz, world %.0f Hz; permit timeout %.3f s",
            self.cell.name, self.scenario.name, core.seed, len(self.scenario.actors), len(core.robots),
            o.joint_rate_hz, o.world_rate_hz, core.robots[core.robot_ids[0]].permit_timeout_ns / 1e9,
        )
        if self.ros_ids:
            from services.testbed_sim.ros2 import Ros2Robots

            bus = self.ctx.bus()
            if bus is None:
                raise RuntimeError(f"robots {sorted(self.ros_ids)} are on ROS 2: the simulator plays them on a Zenoh session, "
                                   "and this transport has none")
            self.ros = Ros2Robots(bus.session, self.cell, bus.inbox.wake)
            log.info("robots %s speak ROS 2 (rmw_zenoh): joints on their ros2 topics, permits from their bridges", sorted(self.ros_ids))
        return []

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        self.rejected += 1  # counted and logged by the runtime; no permit: the robot stops
        self.core.on_bad_permit(self.robot_of_key[inp.key], now_ns)
        return []

    def advance(self, now_ns: int) -> Outputs:
        outs: Outputs = []
        if self.ros is not None:  # the Bools the ROS robots' bridges sent since the last turn
            self.ros.drain(self.core.on_ros_permit)
        for ev in self.core.step(now_ns):
            outs.append((self.keys.sim_intrusion, ev, QoS.STATE))
            log.info("intrusion: actor %s entered the protective zone of %s at %+.3f s", ev.actor, ev.robot, (ev.intrusion_ns - self.start_ns) / 1e9)
        return outs + self._statuses(all_robots=False)

    def stop(self, now_ns: int) -> Outputs:
        if self.ros is not None:
            self.ros.close()
            self.ros = None
        return []

    def summary(self) -> str:
        return (f"{self.seq_world} world states, {len(self.core.intrusions)} intrusion events, {self.rejected} permit messages rejected "
                f"{self.core.refused_permits()}")

    # ------------------------------------------------------------------ internals

    def _permit_of(self, robot: str):
        def on(msg: Permit, now_ns: int) -> Outputs:
            if not self.core.on_permit(robot, msg, now_ns):
                self.rejected += 1  # the robot's verifier counted and logged why; no permit: the robot stops
            return []

        return on

    def _statuses(self, *, all_robots: bool) -> Outputs:
        outs: Outputs = []
        for rid, rc in self.core.robots.items():
            if rid in self.ros_ids:  # its bridge publishes its status
                continue
            changed = rc.mode != self.published_mode[rid]
            if all_robots or changed:
                if changed:
                    log.info("robot %s: %s", rid, rc.mode)
                outs.append((self.keys.status(rid), self.core.robot_status(rid, self.seq_status[rid]), QoS.STATE))
                self.seq_status[rid] += 1
                self.published_mode[rid] = rc.mode
        return outs

    def _joints(self, now_ns: int) -> Outputs:
        outs: Outputs = []
        for rid in self.core.robot_ids:
            js = self.core.joint_state(rid, self.seq_joints[rid])
            self.seq_joints[rid] += 1
            if rid in self.ros_ids:  # as its ROS driver would: on its topic, its bridge makes it plcsafe joints
                self.ros.publish(js)  # type: ignore[union-attr]
            else:
                outs.append((self.keys.joints(rid), js, QoS.SAFETY))
        return outs

    def _world(self, now_ns: int) -> Outputs:
        # SNAPSHOT: the next world state replaces a lost one (the device keeps their history)
        msg = self.core.world_state(self.seq_world)
        self.seq_world += 1
        return [(self.keys.sim_world, msg, QoS.SNAPSHOT)]

    def _end(self, now_ns: int) -> Outputs:
        self.ctx.request_stop()
        return []
