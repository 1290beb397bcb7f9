"""The testbed_sim node: drives :class:`SimCore` from the wall clock and speaks Zenoh.

Subscribes to every robot's permit (FIFO: no permit is skipped) and publishes, per robot,
``JointState`` at the joint rate (SAFETY QoS: joints feed the safety curtain) and
``RobotStatus`` on every mode change and at the status rate (STATE), plus the ground truth:
``WorldState`` on ``sim/world`` at the world rate and each ``IntrusionEvent`` on
``sim/intrusion`` (STATE, BLOCK). Simulated time is the wall clock in ns, so ``sim_time_ns``
and every stamp compare directly with the other services' stamps.

Only permits the robot's verifier accepts count (signed by a key of the cell's keys directory,
for this robot, newer than the last, not expired: common.signing). A permit that fails to
decode, is not a Permit, or is refused is counted, logged (rate-limited) and treated as no
permit: the robot stops. Never blocks in a Zenoh callback
(the Bus inbox does the hand-over); exits within a second of SIGTERM.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from common.realtime import settle_heap
from common.bus import SAFETY, STATE, Bus, Shutdown, ZenohOptions, now_ns
from common.config import Cell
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


class _Ticker:
    """Fixed-rate deadlines that never pile up: after a stall it resumes from now."""

    def __init__(self, rate_hz: float, start_ns: int):
        self.period_ns = int(round(1e9 / rate_hz))
        self.next_ns = start_ns

    def due(self, t_ns: int) -> bool:
        if t_ns < self.next_ns:
            return False
        self.next_ns += self.period_ns
        if self.next_ns <= t_ns:
            self.next_ns = t_ns + self.period_ns
        return True


def run(cell: Cell, scenario: Scenario, zopts: ZenohOptions, options: SimOptions, *, node_id: str = "main", shutdown: Shutdown | None = None,
        trusted: Trusted | None = None) -> int:
    """Run the simulated cell until shutdown (or options.duration_s). Returns an exit code.
    ``trusted``: the arbiter's permit keys (default: the cell's keys directory, followed live)."""
    shutdown = shutdown or Shutdown(install=False)
    keys = cell.keys
    for r in cell.robots:  # solve the programs' IK before going on the bus
        build_trajectory(cell.robot_models[r.id])
    rejected = 0
    trusted = trusted if trusted is not None else open_cell_keys(cell, log.warning).permit_keys()
    with Bus(zopts, keys, SERVICE, node_id, shutdown=shutdown) as bus:
        permit_subs = {rid: bus.subscribe(keys.permit(rid), name=rid) for rid in (r.id for r in cell.robots)}
        robot_of = {id(sub): rid for rid, sub in permit_subs.items()}
        joint_pubs = {rid: bus.publisher(keys.joints(rid), SAFETY) for rid in permit_subs}
        status_pubs = {rid: bus.publisher(keys.status(rid), STATE) for rid in permit_subs}
        world_pub = bus.publisher(keys.sim_world, STATE)
        intrusion_pub = bus.publisher(keys.sim_intrusion, STATE)

        start_ns = now_ns()
        core = SimCore(
            cell, scenario, options.seed, start_ns=start_ns, speed_scale=options.speed_scale,
            permit_timeout_s=options.permit_timeout_s, repeat=options.repeat,
            trusted=trusted,
        )
        settle_heap()
        log.info(
            "simulating cell %r, scenario %r (seed %d, %d actors), %d robots; joints %.0f Hz, world %.0f Hz; permit timeout %.3f s",
            cell.name, scenario.name, core.seed, len(scenario.actors), len(core.robots),
            options.joint_rate_hz, options.world_rate_hz, core.robots[core.robot_ids[0]].permit_timeout_ns / 1e9,
        )
        joints_tick = _Ticker(options.joint_rate_hz, start_ns)
        world_tick = _Ticker(options.world_rate_hz, start_ns)
        status_tick = _Ticker(options.status_rate_hz, start_ns)
        seq_joints = {rid: 0 for rid in core.robot_ids}
        seq_status = {rid: 0 for rid in core.robot_ids}
        published_mode = {rid: None for rid in core.robot_ids}
        seq_world = 0
        end_ns = start_ns + int(options.duration_s * 1e9) if options.duration_s else None

        while not shutdown.is_set():
            t = now_ns()
            if end_ns is not None and t >= end_ns:
                break
            deadlines = [joints_tick.next_ns, world_tick.next_ns, status_tick.next_ns]
            lapse = core.next_deadline_ns()
            if lapse is not None:
                deadlines.append(lapse)
            if end_ns is not None:
                deadlines.append(end_ns)
            timeout_s = max(0.0, (min(deadlines) - t) / 1e9)
            for item in bus.poll(timeout_s):
                rid = robot_of.get(id(item.sub))
                if rid is None:
                    continue
                if item.error is not None:  # already counted and logged by the bus
                    rejected += 1
                    core.on_bad_permit(rid, item.recv_ns)
                elif not core.on_permit(rid, item.message, item.recv_ns):
                    rejected += 1  # the robot's verifier counted and logged why
            t = now_ns()
            for ev in core.step(t):
                intrusion_pub.put(ev)
                log.info("intrusion: actor %s entered the protective zone of %s at %+.3f s", ev.actor, ev.robot, (ev.intrusion_ns - start_ns) / 1e9)
            status_due = status_tick.due(t)
            for rid, rc in core.robots.items():
                if status_due or rc.mode != published_mode[rid]:
                    if rc.mode != published_mode[rid]:
                        log.info("robot %s: %s", rid, rc.mode)
                    status_pubs[rid].put(core.robot_status(rid, seq_status[rid]))
                    seq_status[rid] += 1
                    published_mode[rid] = rc.mode
            if joints_tick.due(t):
                for rid in core.robot_ids:
                    joint_pubs[rid].put(core.joint_state(rid, seq_joints[rid]))
                    seq_joints[rid] += 1
            if world_tick.due(t):
                world_pub.put(core.world_state(seq_world))
                seq_world += 1
        log.info(
            "stopped after %.1f s: %d world states, %d intrusion events, %d permit messages rejected %s",
            (now_ns() - start_ns) / 1e9, seq_world, len(core.intrusions), rejected, core.refused_permits(),
        )
    return 0
