"""The closed loop in virtual time: simulator, planners, drivers and arbiter as their cores in one
process, one camera slot at a time, with modelled delays instead of this machine's.

``Lockstep(cell, scenario, ...)`` builds the services' own cores exactly as their processes do
(``SimCore``, ``CurtainPlanner``, ``DriverCore`` over a ``SimDevice``, the arbiter's ``Arbiter``)
and drives them from an event queue in virtual ns. Every message one service sends another is
encoded and decoded with ``common.messages`` (as on the wire) and arrives after a modelled
delay; no wall clock is read anywhere on the path, so a run depends on the geometry, the
schedule, the debounce and the delays only, and the same scenario and seed give the same run,
bit for bit. The live processes and this loop share one code path (the cores); only the clock
differs (DESIGN section 7).

Who does what, as the processes do it:

- the simulator publishes every robot's JointState at ``joint_rate_hz`` (to the planners
  guarding it and the arbiter), its RobotStatus on every mode change and at ``status_rate_hz``
  (arbiter), and a WorldState at ``world_rate_hz`` (to the recorder, as the live observer
  gets it); a permit reaching it is handed to ``SimCore.on_permit`` at its arrival time, and a
  robot comes to rest along its path within its stopping time (0.28 s in the testbed);
- each planner plans at its sensor's frame rate (ticks half a frame after the camera's slot
  boundaries) from the joints that had arrived, and its curtain leaves ``planning`` later; an
  interleaved sensor's planner node plans one curtain per guarded robot each tick
  (``planners_for``), each sent as its own message, one ``planning`` after the other;
- each driver submits slot ``[S, S + P)`` at ``S`` with the curtain that had arrived by then
  (the driver node's rule: the latest curtain before the exposure begins; interleaved, the
  latest of the slot's turn's robot, ``DriverCore``'s own round robin) and receives it at
  ``S + P`` from a ``SimDevice`` that holds the simulator's world at the slot's start and end
  (the device is the physical world: it sees the true scene, not a message); its Detection
  leaves ``frame_work`` after the slot's end;
- the arbiter handles each message at its arrival, checks its deadlines after every message and
  at its heartbeat (``permit_rate_hz``), publishes every permit at the heartbeat and a changed
  one ``arbitration`` after the input that changed it.

Each delay is drawn per message from a log-normal distribution with the given median and 99th
percentile (seeded; ``Delays``); the defaults are the live benches' figures (docs/lockstep.md).
Sweep frames are not sent anywhere (no reconstructor runs here); so the static map is empty.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Iterable

import numpy as np

from common.config import Cell
from common.messages import (
    Detection,
    Health,
    JointState,
    Message,
    Permit,
    RobotStatus,
    SafetyCurtain,
    decode,
    encode,
)
from common.sensor import SensorModel
from common.signing import SigningKey
from services.curtain_planner.core import CurtainPlanner, JointSample, planners_for
from services.curtain_planner.node import curtain_message
from services.curtain_planner.planar import FixedPlanar
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.sim import SimDevice
from services.stop_arbiter.core import WATCHED_SERVICES, Actions, Arbiter
from services.stop_arbiter.node import STATE_PERIOD_S
from services.testbed_sim.core import SimCore
from services.testbed_sim.scenario import Scenario

__all__ = ["Delay", "Delays", "Lockstep"]

_NS = 1_000_000_000
_Z99 = 2.3263478740408408  # the standard normal's 99th percentile
HEALTH_PERIOD_S = 1.0  # the driver node's Health period


@dataclass(frozen=True)
class Delay:
    """A delay drawn per message: log-normal with this median and 99th percentile (ms)."""

    median_ms: float
    p99_ms: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.median_ms) and math.isfinite(self.p99_ms) and 0 <= self.median_ms <= self.p99_ms):
            raise ValueError(f"a delay needs 0 <= median <= p99 (ms), got {self.median_ms} / {self.p99_ms}")

    def sample_ns(self, rng: np.random.Generator) -> int:
        if self.median_ms == 0:
            return 0
        sigma = math.log(self.p99_ms / self.median_ms) / _Z99
        return int(round(self.median_ms * 1e6 * math.exp(sigma * rng.standard_normal())))

    @classmethod
    def parse(cls, text: str) -> "Delay":
        """``"MEDIAN/P99"`` in ms, or one number for a fixed delay."""
        med, _, p99 = text.partition("/")
        return cls(float(med), float(p99 or med))


@dataclass(frozen=True)
class Delays:
    """The modelled delays (ms). Defaults from the live benches on the 2-core development
    machine (docs/lockstep.md says which): the planner's plan (``plcsafe bench planner``: p50
    0.07-0.14 ms, p99 0.19-0.40 ms), one hop through the router (``plcsafe bench arbiter``'s
    legs: p50 0.26-0.91 ms, p98 0.6-1.7 ms, p99 with the VM's stalls 2-4 ms), the driver's
    frame work from the end of a slot's exposure to its Detection (driver rate log at
    decimation 2: 8.5-11 ms mean; 15-17 ms at full resolution), and the arbiter's receipt ->
    permit sent (p50 0.74-1.1 ms, p99 1.8-2.5 ms)."""

    planning: Delay = Delay(0.08, 0.21)
    transport: Delay = Delay(0.5, 3.0)
    frame_work: Delay = Delay(9.0, 17.0)
    arbitration: Delay = Delay(0.75, 2.2)

    def describe(self) -> dict[str, dict[str, float]]:
        """``{"planning": {"median_ms", "p99_ms"}, ...}``"""
        return {k: asdict(getattr(self, k)) for k in self.__dataclass_fields__}

    def with_overrides(self, items: Iterable[str]) -> "Delays":
        """``["transport=0.5/3", ...]`` applied over these delays; ValueError naming a bad one."""
        out = self
        for item in items:
            name, sep, value = item.partition("=")
            if not sep or name not in self.__dataclass_fields__:
                raise ValueError(f"--delay {item!r}: expected NAME=MEDIAN/P99 with NAME one of {list(self.__dataclass_fields__)}")
            out = replace(out, **{name: Delay.parse(value)})
        return out


@dataclass(order=True)
class _Event:
    t_ns: int
    seq: int
    fn: Callable[..., None] = field(compare=False)
    args: tuple = field(compare=False, default=())


@dataclass
class _SensorLoop:
    """One sensor's planner and driver with the state their nodes keep."""

    id: str
    planners: list[CurtainPlanner]  # one, or one per guarded robot (interleaved)
    driver: DriverCore
    device: SimDevice
    period_ns: int
    planar: FixedPlanar | None = None
    latest: dict[str, JointSample | str | None] = field(default_factory=dict)
    arrived: list[tuple[int, SafetyCurtain]] = field(default_factory=list)  # (arrival, curtain) not yet loaded
    curtain_seq: int = 0
    margins_m: dict[str, float] = field(default_factory=dict)  # per robot, the margin of the last plan
    last_health_ns: int = -(1 << 62)
    last_published_ns: int = 0
    slot: int = 0  # the next slot to submit


class Lockstep:
    """The closed loop of one cell and scenario in virtual time (see the module docstring).

    Args:
        cell: the loaded cell; every sensor of it is simulated (a cell of fewer sensors, fewer).
        scenario: the validated scenario (actors, intrusion settings).
        seed: overrides the scenario's seed; also seeds the devices' noise and the delays.
        delays: the modelled delays.
        decimate: simulated image decimation (1 = the camera's full resolution).
        planar: sensors imaging fixed planar curtains (the paper's baseline) instead of dynamic ones.
        recorder: called with (message, time received) for everything the live observer would
            subscribe to (``deploy.observe.Observer.record`` fits).
        path_offset_s: shift every robot's program by this much (a random phase of the program).
    """

    def __init__(
        self,
        cell: Cell,
        scenario: Scenario,
        *,
        seed: int | None = None,
        delays: Delays = Delays(),
        decimate: int = 2,
        planar: Iterable[str] = (),
        recorder: Callable[[Message, int], None] | None = None,
        path_offset_s: float = 0.0,
        joint_rate_hz: float = 40.0,
        world_rate_hz: float = 100.0,
        status_rate_hz: float = 10.0,
    ) -> None:
        self.cell = cell
        self.delays = delays
        # the arbiter signs its permits and the simulated robots obey only those, as live
        key = SigningKey.generate()
        self.sim = SimCore(cell, scenario, seed, start_ns=0, trusted=key.keyring())
        self.seed = self.sim.seed
        for rc in self.sim.robots.values():
            rc.s = (rc.s + path_offset_s) % rc.trajectory.period_s
        self._rngs = {name: np.random.default_rng([self.seed, k]) for k, name in enumerate(Delays.__dataclass_fields__)}
        self.recorder = recorder
        self.arbiter = Arbiter(cell, 0, signer=key)
        planar = set(planar)
        self.sensors: dict[str, _SensorLoop] = {}
        for k, cfg in enumerate(cell.sensors):
            model = SensorModel.from_config(cfg)
            device = SimDevice(model, cell, seed=self.seed * 101 + k, decimate=decimate)
            planners = planners_for(cell, cfg.id)
            loop = _SensorLoop(
                cfg.id, planners, DriverCore(cell, cfg.id, device, seed=self.seed, start_ns=0), device,
                int(round(_NS / cfg.fps)), FixedPlanar(planners[0].sensor) if cfg.id in planar else None,
                latest={r: None for p in planners for r in p.robot_ids},
            )
            self.sensors[cfg.id] = loop
        self.t_ns = 0
        self._queue: list[_Event] = []
        self._seq = 0
        self._joint_seq = {rid: 0 for rid in self.sim.robot_ids}
        self._status_seq = {rid: 0 for rid in self.sim.robot_ids}
        self._published_mode: dict[str, str | None] = {rid: None for rid in self.sim.robot_ids}
        self._world_seq = 0
        self.last_world_ns = 0
        self._rest_at: dict[str, int] = {}
        self._link_ns: dict[str, int] = {}  # per link, the last arrival
        self.messages = 0
        self.after_step: list[Callable[[int], None]] = []  # called after every step of the simulator
        for sensor in self.sensors.values():  # every watched service is up from the start
            for service in WATCHED_SERVICES:
                self._act(self.arbiter.on_liveliness(service, sensor.id, True, 0), 0)
        self._every(0, int(round(_NS / joint_rate_hz)), self._publish_joints, sim=True)
        self._every(0, int(round(_NS / world_rate_hz)), self._publish_world, sim=True)
        self._every(0, int(round(_NS / status_rate_hz)), self._publish_status, sim=True)
        self._every(0, int(round(_NS / cell.safety.permit_rate_hz)), self._heartbeat)
        self._every(0, int(STATE_PERIOD_S * _NS), self._publish_state)
        for sensor in self.sensors.values():
            self._every(sensor.period_ns // 2, sensor.period_ns, self._plan, sensor)
            self._every(0, sensor.period_ns, self._slot_boundary, sensor, sim=True)

    # ------------------------------------------------------------------ the event queue

    def at(self, t_ns: int, fn: Callable[..., None], *args: Any) -> None:
        """Run fn(*args) at virtual time t_ns (never before now)."""
        self._seq += 1
        heapq.heappush(self._queue, _Event(max(int(t_ns), self.t_ns), self._seq, fn, args))

    def _every(self, first_ns: int, period_ns: int, fn: Callable[..., None], *args: Any, sim: bool = False) -> None:
        def tick(*a: Any) -> None:
            if sim:
                self._step_sim()
            fn(*a)
            self.at(self.t_ns + period_ns, tick, *a)

        self.at(first_ns, tick, *args)

    def run(self, until_ns: int, stop: Callable[[], bool] | None = None) -> int:
        """Process every event up to until_ns (or until ``stop()`` is true after an event);
        returns the virtual time reached."""
        while self._queue and self._queue[0].t_ns <= until_ns:
            ev = heapq.heappop(self._queue)
            self.t_ns = ev.t_ns
            ev.fn(*ev.args)
            if stop is not None and stop():
                return self.t_ns
        self.t_ns = until_ns
        self._step_sim()
        return self.t_ns

    def _step_sim(self) -> None:
        """Step the simulator to now: intrusion events, mode changes (a status on each). Only
        what reads or publishes the simulator's state steps it (its publications, the slot
        boundaries, the instants a robot comes to rest), as often as the live node does."""
        if self.t_ns <= self.sim.t_ns:
            return
        for ev in self.sim.step(self.t_ns):
            self._record(ev, self.t_ns)
        for rid in self.sim.robot_ids:
            self._mode_check(rid)
        for fn in self.after_step:
            fn(self.t_ns)

    def _mode_check(self, rid: str) -> None:
        rc = self.sim.robots[rid]
        if rc.mode != self._published_mode[rid]:
            self._send_status(rid)
        if rc.mode == "stopping" and rc.rate > 0:  # step again at the instant of rest
            rest = rc.t_ns + int(math.ceil(rc.rate / rc.decel * _NS)) + 1
            if self._rest_at.get(rid) != rest:
                self._rest_at[rid] = rest
                self.at(rest, self._step_sim)

    def _delay(self, kind: str) -> int:
        return getattr(self.delays, kind).sample_ns(self._rngs[kind])

    def _send(self, msg: Message, link: str, deliver: Callable[[Message, int], None], extra_ns: int = 0) -> None:
        """Put msg on the wire now (+ extra_ns of work before it): decoded at its arrival. A link
        (one publisher's key to one subscriber) delivers in order, as Zenoh does."""
        data = encode(msg)
        self.messages += 1
        arrival = max(self.t_ns + extra_ns + self._delay("transport"), self._link_ns.get(link, 0))
        self._link_ns[link] = arrival
        self.at(arrival, lambda: deliver(decode(data), self.t_ns))

    def _record(self, msg: Message, t_ns: int) -> None:
        if self.recorder is not None:
            self.recorder(msg, t_ns)

    # ------------------------------------------------------------------ the simulator

    def _publish_joints(self) -> None:
        for rid in self.sim.robot_ids:
            msg = self.sim.joint_state(rid, self._joint_seq[rid])
            self._joint_seq[rid] += 1
            for sensor in self.sensors.values():
                if rid in sensor.latest:
                    self._send(msg, f"joints/{rid}>{sensor.id}", lambda m, t, s=sensor: self._planner_joints(s, m))
            self._send(msg, f"joints/{rid}>arbiter", self._arbiter_in)

    def _publish_world(self) -> None:
        self.last_world_ns = self.t_ns
        self._record(self.sim.world_state(self._world_seq), self.t_ns)
        self._world_seq += 1

    def _publish_status(self) -> None:
        for rid in self.sim.robot_ids:
            self._send_status(rid)

    def _send_status(self, rid: str) -> None:
        msg = self.sim.robot_status(rid, self._status_seq[rid]).model_copy(update={"stamp_ns": self.t_ns})
        self._status_seq[rid] += 1
        self._published_mode[rid] = msg.mode
        self._record(msg, self.t_ns)
        self._send(msg, f"status/{rid}>arbiter", self._arbiter_in)

    def _sim_permit(self, robot: str, msg: Message, t_ns: int) -> None:
        """A message on a robot's permit key, as the simulator node takes it: anything but a
        Permit for that robot stops it."""
        if not isinstance(msg, Permit) or not self.sim.on_permit(robot, msg, t_ns):
            self.sim.on_bad_permit(robot, t_ns)
        self._mode_check(robot)  # (the robot alone has advanced to the permit's arrival)

    # ------------------------------------------------------------------ planners and drivers

    def _planner_joints(self, sensor: _SensorLoop, msg: Message) -> None:
        if isinstance(msg, JointState) and msg.robot in sensor.latest:
            sensor.latest[msg.robot] = JointSample(tuple(msg.names), msg.position, msg.velocity, msg.stamp_ns)

    def _plan(self, sensor: _SensorLoop) -> None:
        work = 0
        for planner in sensor.planners:  # the node plans them one after the other in one tick
            plan = planner.plan(sensor.latest, self.t_ns)
            if sensor.planar is not None:
                plan = sensor.planar.apply(plan)
            for rid, m in zip(plan.robots, plan.margins):
                if m is not None:
                    sensor.margins_m[rid] = m.total_m
            step = self._delay("planning")
            work += step
            plan.plan_ns = step  # the modelled planning time, not this machine's
            msg = curtain_message(sensor.id, plan, sensor.curtain_seq, self.t_ns + work)
            sensor.curtain_seq += 1
            self._record(msg, self.t_ns + work)
            self._send(msg, f"curtain/{sensor.id}>driver", lambda m, t: sensor.arrived.append((t, m)) if isinstance(m, SafetyCurtain) else None, work)
            self._send(msg, f"curtain/{sensor.id}>arbiter", self._arbiter_in, work)

    def _slot_boundary(self, sensor: _SensorLoop) -> None:
        """A slot boundary: the world of this instant to the device, the slot that ended
        received, and the slot that begins submitted with the curtain that had arrived."""
        sensor.device.set_world(self.sim.world_state(self._world_seq))
        pending = sorted(sensor.arrived, key=lambda a: a[0])
        while pending and pending[0][0] <= self.t_ns:
            sensor.driver.on_curtain(pending.pop(0)[1])
        sensor.arrived = pending
        out = sensor.driver.receive(sensor.slot - 1, self.t_ns) if sensor.slot > 0 else None
        sensor.driver.submit(sensor.slot, self.t_ns, self.t_ns)
        sensor.slot += 1
        if out is None:
            return
        # the driver works its frames one after the other: it publishes them in order
        published = max(self.t_ns + self._delay("frame_work"), sensor.last_published_ns + 1)
        sensor.last_published_ns = published
        work = published - self.t_ns
        if out.detection is not None:
            det = out.detection.model_copy(update={"stamp_ns": published})
            self._record(det, published)
            self._send(det, f"detections/{sensor.id}>arbiter", self._arbiter_in, work)
        health = out.health
        if health is None and published - sensor.last_health_ns >= HEALTH_PERIOD_S * _NS:
            health = sensor.driver.health_message(published)
        if health is not None:
            sensor.last_health_ns = published
            self._record(health, published)
            self._send(health, f"health/{sensor.id}>arbiter", self._arbiter_in, work)

    # ------------------------------------------------------------------ the arbiter

    def _arbiter_in(self, msg: Message, t_ns: int) -> None:
        a = self.arbiter
        handlers = {Detection: a.on_detection, Health: a.on_health, SafetyCurtain: a.on_curtain, JointState: a.on_joints, RobotStatus: a.on_status}
        self._act(handlers[type(msg)](msg, t_ns), t_ns)
        self._act(a.tick(t_ns), t_ns)

    def _act(self, acts: Actions, t_ns: int) -> None:
        """What the arbiter node does with Actions: permits out first (after the arbitration
        time), then the incidents with their withdrawal stamp, then the state."""
        if not acts:
            return
        out_ns = t_ns + self._delay("arbitration")
        for permit in acts.permits:
            self._publish_permit(permit, out_ns - self.t_ns)
        for incident in acts.incidents:
            if incident.robot_stopped_ns == 0:
                incident = self.arbiter.set_withdrawn(incident.incident_id, out_ns) or incident
            self._record(incident, out_ns)
        if acts.state_changed:
            self._record(self.arbiter.state_message(out_ns), out_ns)

    def _heartbeat(self) -> None:
        self._act(self.arbiter.tick(self.t_ns), self.t_ns)
        for permit in self.arbiter.permits(self.t_ns):
            self._publish_permit(permit)

    def _publish_permit(self, permit: Permit, extra_ns: int = 0) -> None:
        """To the robot, and to the planners that sweep its zone while it is held (the planner
        node's permit inputs: dynamic curtains, ``zone_check_shells`` > 0)."""
        r = permit.robot
        self._send(permit, f"permit/{r}", lambda m, t: self._sim_permit(r, m, t), extra_ns)
        for sensor in self.sensors.values():
            if r in sensor.latest and sensor.planar is None and sensor.planners[0].options.zone_check_shells:
                self._send(permit, f"permit/{r}>{sensor.id}", lambda m, t, s=sensor: self._planner_permit(s, r, m), extra_ns)

    @staticmethod
    def _planner_permit(sensor: _SensorLoop, robot: str, msg: Message) -> None:
        if isinstance(msg, Permit):
            for planner in sensor.planners:  # (each takes only its own robots)
                planner.on_permit(robot, msg)

    def _publish_state(self) -> None:
        self._record(self.arbiter.state_message(self.t_ns), self.t_ns)


# --------------------------------------------------------------------------- plcsafe lockstep


def run_observed(cell: Cell, scenario_path: str, *, seed: int | None = None, delays: Delays = Delays(), decimate: int = 2,
                 planar: Iterable[str] = (), duration_s: float | None = None, mode_names: dict[str, str] | None = None) -> tuple[Any, "Lockstep", int]:
    """Run a scenario file in lockstep with the live observer recording it; returns the
    observer (its ``rec`` is the demo's Recording), the loop and the virtual end (ns).
    ``mode_names``: what the recording calls a sensor's mode (default ``planar`` / ``dynamic``;
    the latency bench names its strict runs ``dynamic_strict``)."""
    from deploy.observe import Observer, scenario_actor_kinds
    from services.testbed_sim.scenario import check_against_cell, load_scenario

    scenario = load_scenario(scenario_path)
    check_against_cell(scenario, cell, scenario_path)
    planar = [s for s in planar if s in {c.id for c in cell.sensors}]
    modes = {s.id: ("planar" if s.id in planar else "dynamic") for s in cell.sensors} | (mode_names or {})
    obs = Observer(cell, None, sensor_modes=modes, actor_kinds=scenario_actor_kinds(str(scenario_path)))  # type: ignore[arg-type]
    loop = Lockstep(cell, scenario, seed=seed, delays=delays, decimate=decimate, planar=planar, recorder=obs.record)
    end_ns = int(round((scenario.duration_s + 2.0 if duration_s is None else duration_s) * _NS))
    loop.run(end_ns)
    obs.catch_up(loop.last_world_ns)  # the recording ends with the last world snapshot (all of them are in)
    obs.__exit__(None, None, None)  # attributes the last Detections; no bus to close
    return obs, loop, end_ns


def run_report(cell: Cell, scenario_path: str, out_dir, *, seed: int | None = None, delays: Delays = Delays(), decimate: int = 2,
               planar: Iterable[str] = (), duration_s: float | None = None) -> dict[str, Any]:
    """Run a scenario file in lockstep and write the demo's report (report.md, report.json,
    timeline.png) into out_dir; returns the report."""
    from pathlib import Path

    from deploy.report import write_report

    obs, loop, end_ns = run_observed(cell, scenario_path, seed=seed, delays=delays, decimate=decimate, planar=planar, duration_s=duration_s)
    obs.rec.notes.append(
        f"lockstep: cell {cell.name}, scenario {loop.sim.scenario.name}, seed {loop.seed}, {end_ns / _NS:.1f} s of virtual time, "
        f"simulated images decimated by {decimate}; modelled delays (median / p99 ms): "
        + ", ".join(f"{k} {v['median_ms']:g} / {v['p99_ms']:g}" for k, v in delays.describe().items())
    )
    report = write_report(obs.rec, Path(out_dir))
    report["lockstep"] = {"seed": loop.seed, "virtual_s": end_ns / _NS, "decimate": decimate, "delays_ms": delays.describe(), "messages": loop.messages}
    return report


def main(argv: list[str]) -> int:
    """``plcsafe lockstep SCENARIO``: run a scenario in the closed loop in virtual time."""
    import argparse
    import json
    from pathlib import Path

    from common.config import load_cell
    from common.errors import ConfigError
    from deploy.demo import resolve_scenario
    from deploy.report import render_markdown

    ap = argparse.ArgumentParser(prog="plcsafe lockstep", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="scenario file or name in deploy/scenarios")
    ap.add_argument("--cell", default="testbed", help="cell file or name in deploy/cells (default: testbed)")
    ap.add_argument("--seed", type=int, default=None, help="override the scenario's seed (also seeds the image noise and the delays)")
    ap.add_argument("--decimate", type=int, default=2, help="simulated image decimation (default 2, as the demo; 1 = full resolution)")
    ap.add_argument("--planar", action="append", default=[], metavar="SENSOR", help="this sensor images fixed planar curtains (repeatable)")
    ap.add_argument("--interleave", action="store_true", help="interleave = true on every sensor guarding two or more robots (one curtain per robot, in turn)")
    ap.add_argument("--delay", action="append", default=[], metavar="NAME=MEDIAN/P99",
                    help=f"override a modelled delay in ms ({', '.join(Delays.__dataclass_fields__)}); e.g. transport=0.5/3")
    ap.add_argument("--duration-s", type=float, default=None, help="virtual seconds to run (default: the scenario's duration + 2 s)")
    ap.add_argument("--out", default=None, help="report directory (default: runs/lockstep-<scenario>-seed<seed>)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON instead of markdown")
    args = ap.parse_args(argv)
    try:
        cell = load_cell(args.cell)
        cell = cell.with_interleave() if args.interleave else cell
        scenario = resolve_scenario(args.scenario)
        delays = Delays().with_overrides(args.delay)
    except (ConfigError, ValueError) as exc:
        print(f"plcsafe lockstep: error: {exc}")
        return 2
    out = Path(args.out) if args.out else Path("runs") / f"lockstep-{scenario.stem}-seed{'default' if args.seed is None else args.seed}"
    report = run_report(cell, str(scenario), out, seed=args.seed, delays=delays, decimate=args.decimate, planar=args.planar, duration_s=args.duration_s)
    print(json.dumps(report, indent=2, default=float) if args.json else render_markdown(report) + f"\nreport: {out / 'report.md'}")
    return 0
