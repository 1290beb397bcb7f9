"""The stop arbiter's decisions: per-robot permits, debounced intrusion stops, watchdogs, resume.

Pure logic. :class:`Arbiter` is fed typed events, each with the time it was received
(``on_detection(det, now_ns)``, ``on_health``, ``on_curtain``, ``on_joints``, ``on_status``,
``on_liveliness``, ``on_decode_error``, ``on_reset``, ``tick`` for deadlines) and returns
:class:`Actions`: permits that changed (publish them at once), incidents to log and publish,
reset replies, and whether the per-robot state changed. Time is always passed in, so every
watchdog is testable without sleeping. This module never imports zenoh and never touches a file.

Fail closed. A robot is permitted only while the arbiter can vouch for it: every sensor
guarding it sends fresh, healthy safety frames imaged on a fresh curtain that covers the
robot, the sensor's driver and planner are alive, the robot's joints are fresh and valid,
no message on one of its safety keys failed to decode, and no debounced intrusion is active.
In a cell that does not declare itself simulated, only a hardware device vouches: a sensor
whose Detection or Health names a simulated (or replayed) device holds its robots stopped.
Each failed condition is a *cause*; a robot with any cause is stopped.

An interleaved sensor (``SensorConfig.interleave``, n guarded robots) images one robot's curtain
per safety slot, in turn: its frame vouches only for the robot its curtain was planned for
(``Detection.robots``, exactly one guarded robot; anything else is a malformed message:
counted, logged, and a ``decode_error`` stop of the sensor's robots). Robot r's clear-frame run
on the sensor advances on frames of r's curtain only, and a frame of the mate's curtain never
resets r's hit run: only r's own curtain, planned around r, can show that nothing crossed it.
A hit on the mate's curtain still threatens r when it lies within r's reach (its prism, as on
any sensor): a person there is within r's protective distance whichever curtain imaged them, and
ignoring it would be less conservative than the same sensor not interleaved (the hand that
crossed r's own curtain within fewer than K + 1 of r's frames is then often still seen on the
mate's: measured, docs/stop_arbiter.md). r's safety-frame deadline and its default margin count
r's frame period (n camera frames; ``safety_gap_frames(schedule, n)``), and the curtain's
reported margin is r's. A missed slot still resets every guard's clear run and carries every
guard's hit run on (it vouches for no one, whoever's turn it was). At start-up every
input is missing, so every robot starts stopped; under manual-reset policy a (re)started
arbiter additionally waits for an accepted reset (restart interlock).

State machine per robot::

    RUNNING --cause--> STOPPING (permit withdrawn; one Incident) --status 'stopped'--> STOPPED
    STOPPING/STOPPED --no cause, N clear frames per guard, [reset accepted]--> RUNNING

A robot resumes from STOPPING without a 'stopped' status only once its stopping time plus the
permit timeout has passed since the withdrawal (a robot that reports no status must have
stopped by then, as its own permit timeout forces it to).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, NamedTuple, Optional

import numpy as np

from common.config import Cell
from common.messages import (
    ArbiterState,
    Detection,
    Health,
    Incident,
    JointState,
    Permit,
    ResetReply,
    ResetRequest,
    RobotStatus,
    SafetyCurtain,
    StopCause,
)
from common.kinematics import Chain
from common.robot import RobotModel
from common.safety import curtain_half_thickness_m, debounce_window_frames, stationary_margin_m
from common.runtime.api import RateLimitedLog
from common.sensor import SensorModel
from common.signing import Keyring, ResetVerifier, SigningKey, Trusted, next_seq, sign_permit
from services.stop_arbiter.incidents import reset_record
from services.stop_arbiter.kernels import hit_threats

log = logging.getLogger("plcsafe.stop_arbiter")

__all__ = [
    "RUNNING",
    "STOPPING",
    "STOPPED",
    "WATCHED_SERVICES",
    "MAX_INCIDENT_POINTS",
    "Actions",
    "Cause",
    "CauseKey",
    "Arbiter",
    "default_margin_m",
    "safety_gap_frames",
]

RUNNING, STOPPING, STOPPED = "RUNNING", "STOPPING", "STOPPED"

# Directions of the support lines that circumscribe a robot's projected hull (see
# ``_footprint_at``): 64 lines exceed the hull by at most ~2.5 % of an edge's length.
_HULL_ANGLES = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
_HULL_DIRECTIONS = np.stack([np.cos(_HULL_ANGLES), np.sin(_HULL_ANGLES)], axis=1)  # (64, 2) unit

# The per-sensor services whose liveliness tokens a guarded robot depends on.
WATCHED_SERVICES = ("plc_driver", "curtain_planner")

# Hit points kept in one incident record (the count is always in ``detail``).
MAX_INCIDENT_POINTS = 256

# Slack added to the protective distance when mapping hits to robots: the robot moved between
# the pose the curtain was planned for and the joints the arbiter holds, and the planner's
# hull is of sampled points (see ``Arbiter.threatened``).
DEFAULT_MAPPING_TOLERANCE_M = 0.10


def default_margin_m(cell: Cell, robot_id: str, frame_period_s: float, turns: int = 1) -> float:
    """Protective distance (m) used for hit mapping until a sensor's curtain reports its margin.

    ``fixed_margin_m`` when ``margin_mode = "fixed"``; otherwise ISO 13855's ``K·T + C`` for a
    stationary robot plus the position uncertainty, with ``T`` = the debounce window
    (``common.safety.debounce_window_frames``: K + 1 frames, one when strict, ceil(K / n) + 1
    of the robot's own on a sensor interleaving n) + planning + transport + the robot's
    stopping time.
    """
    return stationary_margin_m(cell, robot_id, frame_period_s, turns)


def safety_gap_frames(schedule: Iterable[str], turns: int = 1) -> int:
    """Longest interval between one robot's safety frames, in frames, of a cyclic schedule whose
    safety slots take ``turns`` robots' curtains in turn (1: every safety slot is every robot's),
    plus one for the reference check the driver inserts once per period (it delays one safety
    frame by one frame and takes no turn)."""
    kinds = list(schedule) * turns  # after this many cycles the turns repeat
    n = len(kinds)
    idx = [i for i, k in enumerate(kinds) if k == "safety"]
    m = len(idx)
    gaps = [((idx[(j + turns) % m] - i - 1) % n) + 1 for j, i in enumerate(idx)]
    return max(gaps) + 1


class CauseKey(NamedTuple):
    """Where a robot keeps one cause: its kind, the sensor concerned ('' when none) and, where one
    sensor can raise the same kind two ways, which: the service whose liveliness token went
    away, the key that failed to decode, or whether a Health message or a Detection reported the
    fault (each cleared only by its own kind of message)."""

    kind: StopCause
    sensor: str = ""
    source: str = ""


@dataclass
class Cause:
    """One reason a robot may not move."""

    kind: StopCause  # Incident.cause
    sensor: str  # the sensor concerned ('' when none)
    detail: str
    since_ns: int
    first_hit_capture_ns: int = 0
    points_world: Optional[np.ndarray] = None

    def text(self) -> str:
        where = f" ({self.sensor})" if self.sensor else ""
        return f"{self.kind}{where}: {self.detail}" if self.detail else f"{self.kind}{where}"


@dataclass
class Actions:
    """What an event asks the adapter to do, in this order: publish ``permits`` at once, then
    log and publish ``incidents``, write ``records`` (reset lines) to the incident log,
    publish ``replies``, and publish the state if ``state_changed``."""

    permits: list[Permit] = field(default_factory=list)
    incidents: list[Incident] = field(default_factory=list)
    replies: list[ResetReply] = field(default_factory=list)
    state_changed: bool = False
    records: list[dict] = field(default_factory=list)

    def extend(self, other: "Actions") -> "Actions":
        self.permits += other.permits
        self.incidents += other.incidents
        self.replies += other.replies
        self.records += other.records
        self.state_changed |= other.state_changed
        return self

    def __bool__(self) -> bool:
        return bool(self.permits or self.incidents or self.replies or self.records or self.state_changed)


@dataclass
class _Run:
    """Consecutive safety frames of one sensor for one robot."""

    limit: int  # consecutive hit frames that trip (common.safety.debounce_window_frames)
    hits: int = 0
    clear: int = 0
    first_capture_ns: int = 0
    zone_checked: bool = False  # this sensor's curtains carry zone-check shells (SafetyCurtain.shells)
    shells: set[int] = field(default_factory=set)  # the shells of the robot's zone imaged clear since its last hit or stop


@dataclass
class _Sensor:
    id: str
    guards: tuple[str, ...]
    model: SensorModel
    frame_period_s: float
    deadline_ns: int
    safety_deadline_ns: int
    keys: dict[str, str]  # detections/health/curtain -> key
    turns: int = 1  # safety slots per turn of one robot (len(guards) when interleaved)
    last_detection_ns: Optional[int] = None
    last_capture_ns: int = -1
    last_safety_ns: dict[str, int] = field(default_factory=dict)  # per guarded robot, its last safety frame
    missed: int = 0  # Detections of slots the sensor did not image
    margin_m: dict[str, float] = field(default_factory=dict)  # per guarded robot, the latest curtain's margin
    alive: dict[str, bool] = field(default_factory=lambda: {s: False for s in WATCHED_SERVICES})
    rot_t: np.ndarray = field(init=False)  # world point @ rot_t + trans = point in the sensor frame
    trans: np.ndarray = field(init=False)
    planes_scratch: np.ndarray = field(init=False)  # (guards, D, 3): the guarded robots' support lines

    def __post_init__(self) -> None:
        sensor_from_world = self.model.sensor_from_world
        self.rot_t = np.ascontiguousarray(sensor_from_world[:3, :3].T)
        self.trans = np.ascontiguousarray(sensor_from_world[:3, 3])
        self.planes_scratch = np.zeros((len(self.guards), len(_HULL_DIRECTIONS), 3))


@dataclass
class _Robot:
    id: str
    guards: tuple[str, ...]
    policy: str
    stopping_time_s: float
    model: RobotModel
    chain: Chain
    world_from_base: np.ndarray
    joints_key: str
    default_margin_m: dict[str, float]
    state: str = STOPPING
    withdrawn_ns: int = 0
    needs_reset: bool = False
    causes: dict[CauseKey, Cause] = field(default_factory=dict)
    runs: dict[str, _Run] = field(default_factory=dict)
    q: Optional[np.ndarray] = None
    joints_ns: Optional[int] = None
    joints_stamp_ns: int = -1
    incident: Optional[Incident] = None
    seq: int = 0
    footprint: dict[str, tuple] = field(default_factory=dict)  # sensor -> (joints_ns, (y_min, y_max, hull planes))

    @property
    def allowed(self) -> bool:
        return self.state == RUNNING


def _footprint_at(robot: _Robot, sensor: _Sensor, q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The robot in the sensor frame at q: its y extent and the edge lines (D, 3)
    ``(n_x, n_z, -h)`` of the polygon circumscribing the convex hull of its x-z projection
    (``n . p - h <= 0`` inside, ``|n| = 1``): the support lines in D fixed directions. It
    contains the hull (a superset: conservative) and costs one small matrix product instead of
    a Qhull call on the stop path. The extreme samples span the same hull as all of them."""
    chain = robot.chain
    body = np.empty((len(chain.extreme), 3))
    chain.geometry(q, np.zeros_like(q), robot.world_from_base, sensor.rot_t, sensor.trans, np.empty((len(chain.points_local), 3)), body)
    support = (body[:, [0, 2]] @ _HULL_DIRECTIONS.T).max(axis=0)  # (D,)
    planes = np.column_stack([_HULL_DIRECTIONS, -support])
    return float(body[:, 1].min()), float(body[:, 1].max()), planes


def _warm_up_hit_threats() -> None:
    """Compile (or load) the mapping kernel for a Detection's arrays (read-only, as decoded)."""
    points = np.zeros((1, 3), dtype=np.float32)
    owners = np.zeros(1, dtype=np.int16)
    points.flags.writeable = owners.flags.writeable = False
    one = np.ones(1)
    hit_threats(points, np.eye(3), np.zeros(3), 1e-3, 0.2, owners, np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.bool_),
                one, -one, one, np.zeros((1, len(_HULL_DIRECTIONS), 3)), np.empty((1, 1), dtype=np.bool_))


class Arbiter:
    """Per-robot permits for one cell. Not thread-safe: drive it from one loop.

    Args:
        cell: the loaded cell (robots, sensors and who guards whom, safety parameters).
        now_ns: the start time (wall clock, ns); every robot starts STOPPING from it.
        arbiter_id: instance id, part of every incident id.
        mapping_tolerance_m: slack added to the protective distance when mapping hits.
        signer: signs every permit: anything with ``current() -> SigningKey`` (a SigningKey, or
            a common.signing.KeyDir that follows key rotation). Default: a fresh in-memory key,
            which no robot trusts (tests read it back as ``arbiter.signer``).
        operators: the trusted operator keys for resets (default: none, every reset is refused).
    """

    def __init__(self, cell: Cell, now_ns: int, *, arbiter_id: str = "main", mapping_tolerance_m: float = DEFAULT_MAPPING_TOLERANCE_M,
                 signer: Optional[object] = None, operators: Optional[Trusted] = None, robot_body_filter: bool = True):
        self.cell = cell
        self.signer = signer if signer is not None else SigningKey.generate()
        self.resets = ResetVerifier(cell.name, operators if operators is not None else Keyring())
        self.safety = cell.safety
        self.keys = cell.keys
        self.arbiter_id = arbiter_id
        self.mapping_tolerance_m = float(mapping_tolerance_m)
        self.robot_body_filter = robot_body_filter  # hits on another robot's surface threaten no robot (threatened)
        self.started_ns = now_ns
        self._last_call_ns = now_ns  # the latest event time (check_stall)
        self._stall_ns = int(cell.safety.permit_timeout_s * 1e9)
        self._state_seq = 0
        self._reply_seq = 0
        self._incident_seq = 0
        self._ratelog = RateLimitedLog(log)  # the out-of-order and unmapped-hit lines, every 5 s at most
        self.unmapped_hits = 0  # hits that threatened no guarded robot (far from every robot)
        self.robot_body_hits = 0  # hits on another robot's own surface, no threat to the robot guarded (robot body filtering)
        self.out_of_order = 0  # detections / joints not newer than their predecessor, ignored
        self.malformed = 0  # interleaved sensors' detections / curtains naming the wrong robots

        s = self.safety
        self.sensors: dict[str, _Sensor] = {}
        for cfg in cell.sensors:
            period = cfg.frame_period_s
            self.sensors[cfg.id] = _Sensor(
                id=cfg.id,
                guards=tuple(cfg.guards),
                model=SensorModel.from_config(cfg),
                frame_period_s=period,
                turns=cfg.turns,
                deadline_ns=int(s.detection_deadline_frames * period * 1e9),
                safety_deadline_ns=int(s.detection_deadline_frames * safety_gap_frames(cfg.schedule, cfg.turns) * period * 1e9),
                keys={"detections": self.keys.detections(cfg.id), "health": self.keys.health(cfg.id), "curtain": self.keys.curtain(cfg.id)},
            )
        models = cell.robot_models
        chains: dict[int, Chain] = {}  # one per URDF (renamed copies share it)
        for rc in cell.robots:
            model = models[rc.id]
            if id(model.pin_model) not in chains:
                chains[id(model.pin_model)] = Chain.from_model(model)
        self.robots: dict[str, _Robot] = {}
        for rc in cell.robots:
            guards = tuple(cell.guards_of(rc.id))
            robot = _Robot(
                id=rc.id,
                guards=guards,
                policy=cell.resume_policy(rc.id),
                stopping_time_s=cell.stopping_time_s(rc.id),
                model=models[rc.id],
                chain=chains[id(models[rc.id].pin_model)],
                world_from_base=rc.world_from_base,
                joints_key=self.keys.joints(rc.id),
                default_margin_m={g: default_margin_m(cell, rc.id, cell.sensor(g).robot_frame_period_s, cell.sensor(g).turns) for g in guards},
                withdrawn_ns=now_ns,
                needs_reset=cell.resume_policy(rc.id) == "manual",
                runs={g: _Run(debounce_window_frames(cell, rc.id, cell.sensor(g).turns)) for g in guards},
            )
            self.robots[rc.id] = robot
            for g in guards:  # numba compiles (or loads) on first use: now, not at the first stop
                _footprint_at(robot, self.sensors[g], robot.model.zero_q())
            if not guards:
                self._set(robot, StopCause.UNGUARDED, "", "no sensor of the cell guards this robot", now_ns)
            self._set(robot, StopCause.JOINTS, "", "no joint data yet", now_ns)
        _warm_up_hit_threats()
        for sensor in self.sensors.values():
            for robot_id in sensor.guards:
                robot = self.robots[robot_id]
                self._set(robot, StopCause.STALE_DETECTIONS, sensor.id, "no detection yet", now_ns)
                self._set(robot, StopCause.NO_SAFETY_FRAMES, sensor.id, "no safety frame yet", now_ns)
                for service in WATCHED_SERVICES:
                    self._set(robot, StopCause.LIVELINESS, sensor.id, f"no {service} liveliness token yet", now_ns, source=service)
        self._key_robots: dict[str, tuple[str, ...]] = {}
        for sensor in self.sensors.values():
            for key in sensor.keys.values():
                self._key_robots[key] = sensor.guards
        for robot in self.robots.values():
            self._key_robots[robot.joints_key] = (robot.id,)

    # ------------------------------------------------------------------ queries

    def permitted(self, robot_id: str) -> bool:
        """Whether the robot currently holds a run permit."""
        return self.robots[robot_id].allowed

    def state_of(self, robot_id: str) -> str:
        return self.robots[robot_id].state

    def causes_of(self, robot_id: str) -> list[Cause]:
        """Active causes of a robot, oldest first."""
        return list(self.robots[robot_id].causes.values())

    def blocking(self, robot_id: str, now_ns: int) -> str:
        """Why the robot may not run now ('' when it may): causes, clear frames, reset, stopping."""
        robot = self.robots[robot_id]
        if robot.causes:
            return "; ".join(c.text() for c in robot.causes.values())
        short = [f"{g} {robot.runs[g].clear}/{self.safety.resume_clear_frames}" for g in robot.guards if robot.runs[g].clear < self.safety.resume_clear_frames]
        if short:
            return "waiting for clear safety frames: " + ", ".join(short)
        unchecked = self._zone_unchecked(robot)
        if unchecked:
            want = self.safety.zone_check_shells
            return "waiting for the zone check: " + ", ".join(f"{g} {len(robot.runs[g].shells & set(range(want)))}/{want} shells clear" for g in unchecked)
        if robot.state == STOPPING and not self._stop_complete(robot, now_ns):
            return "robot has not reported stopped yet"
        if robot.needs_reset:
            return "awaiting manual reset"
        return ""

    def permit(self, robot_id: str, now_ns: int, *, withdraw: str = "") -> Permit:
        """The robot's current permit, stamped now and signed (the heartbeat calls this at
        permit_rate_hz). ``withdraw``: a stop permit with that reason whatever the state (shutdown).
        Its seq grows across restarts (common.signing.next_seq)."""
        robot = self.robots[robot_id]
        robot.seq = next_seq(robot.seq, now_ns)
        allowed = robot.allowed and not withdraw
        reason = withdraw or ("running" if allowed else (self.blocking(robot_id, now_ns) or "stopping"))
        return sign_permit(
            self.signer.current(), self.cell.name,
            stamp_ns=now_ns,
            seq=robot.seq,
            robot=robot.id,
            allowed=allowed,
            reason=reason,
            valid_until_ns=now_ns + int(self.safety.permit_validity_s * 1e9),
        )

    def permits(self, now_ns: int) -> list[Permit]:
        """Every robot's permit, stamped now."""
        return [self.permit(r, now_ns) for r in self.robots]

    def state_message(self, now_ns: int) -> ArbiterState:
        """ArbiterState of every robot."""
        self._state_seq += 1
        robots = list(self.robots.values())
        return ArbiterState(
            stamp_ns=now_ns,
            seq=self._state_seq,
            robots=[r.id for r in robots],
            states=[r.state for r in robots],
            causes=["" if r.allowed else self.blocking(r.id, now_ns) for r in robots],
        )

    def set_withdrawn(self, incident_id: str, published_ns: int) -> Optional[Incident]:
        """Record when the stop permit of an open incident was actually published; returns it updated."""
        for robot in self.robots.values():
            if robot.incident is not None and robot.incident.incident_id == incident_id:
                robot.incident = robot.incident.model_copy(update={"permit_withdrawn_ns": published_ns})
                return robot.incident
        return None

    # ------------------------------------------------------------------ events

    def on_detection(self, det: Detection, now_ns: int) -> Actions:
        """One Detection of a sensor (any frame kind; hits count on safety frames only)."""
        sensor = self.sensors.get(det.sensor)
        if sensor is None:
            log.warning("detection from unknown sensor %r ignored", det.sensor)
            return Actions()
        wrong = self._wrong_robots(sensor, list(det.robots), list(det.uncovered_robots), "uncovered")
        if wrong:
            return self._malformed(sensor, "detections", f"detection frame {det.frame_seq} {wrong}", now_ns)
        if det.capture_ns <= sensor.last_capture_ns:
            # A replayed, duplicated or reordered frame vouches for nothing: it neither
            # refreshes the deadline nor counts, so a sensor sending only those goes stale.
            self.out_of_order += 1
            self._ratelog.warning("out_of_order", now_ns, "%s: detection captured at %d, not after the previous one (%d); ignored (%d so far)", det.sensor, det.capture_ns, sensor.last_capture_ns, self.out_of_order)
            return Actions()
        sensor.last_capture_ns = det.capture_ns
        if det.missed is not None:
            return self._missed(sensor, det, now_ns)
        sensor.last_detection_ns = now_ns
        robots = [self.robots[r] for r in sensor.guards]
        self._check_device(sensor, robots, det.device, "Detection", now_ns)
        for robot in robots:
            self._clear(robot, StopCause.STALE_DETECTIONS, sensor.id)
            self._clear(robot, StopCause.DECODE_ERROR, sensor.id, sensor.keys["detections"])
            if det.healthy:
                self._clear(robot, StopCause.HEALTH_FAULT, sensor.id, "detection")
                # Health is published on change only, so a corrupted one may never be followed
                # by another: a healthy Detection (the driver's own verdict) vouches instead.
                self._clear(robot, StopCause.DECODE_ERROR, sensor.id, sensor.keys["health"])
            else:
                self._set(robot, StopCause.HEALTH_FAULT, sensor.id, "detection reports the sensor unhealthy", now_ns, source="detection")
        if det.kind == "safety":
            age_s = det.curtain_age_ns / 1e9
            stale = det.curtain_seq < 0 or age_s > self.safety.curtain_max_age_s
            threatened = self.threatened(sensor.id, det, now_ns)
            # whom the frame vouches for: every guard, or on an interleaved sensor its turn's robot
            for robot in robots if sensor.turns == 1 else [self.robots[det.robots[0]]]:
                sensor.last_safety_ns[robot.id] = now_ns
                self._clear(robot, StopCause.NO_SAFETY_FRAMES, sensor.id)
                if stale:
                    detail = "frame imaged no curtain" if det.curtain_seq < 0 else f"curtain {age_s * 1e3:.0f} ms old > {self.safety.curtain_max_age_s * 1e3:.0f} ms"
                    self._set(robot, StopCause.CURTAIN_STALE, sensor.id, detail, now_ns)
                else:
                    self._clear(robot, StopCause.CURTAIN_STALE, sensor.id)
                if robot.id in det.uncovered_robots:
                    self._set(robot, StopCause.UNCOVERED, sensor.id, "frame did not cover the robot", now_ns)
                else:
                    self._clear(robot, StopCause.UNCOVERED, sensor.id)
                self._count(robot, sensor.id, det, threatened.get(robot.id), now_ns)
            if sensor.turns > 1:  # a mate within reach of a hit: a hit frame for it; no clear frame (not its curtain)
                for robot in robots:
                    if robot.id != det.robots[0] and robot.id in threatened:
                        self._count(robot, sensor.id, det, threatened[robot.id], now_ns)
        return self._evaluate(robots, now_ns)

    @staticmethod
    def _wrong_robots(sensor: _Sensor, robots: list[str], listed: list[str], what: str) -> str:
        """Why an interleaved sensor's message names the wrong robots ('' when it names one
        robot the sensor guards, and lists no other as ``what``); '' for every other sensor."""
        if sensor.turns == 1:
            return ""
        if len(robots) != 1 or robots[0] not in sensor.guards:
            return f"names robots {robots}; a message of interleaved sensor {sensor.id} names one of {list(sensor.guards)}"
        if any(r != robots[0] for r in listed):
            return f"of {robots[0]}'s curtain lists {listed} as {what}"
        return ""

    def _malformed(self, sensor: _Sensor, key: str, reason: str, now_ns: int) -> Actions:
        """A message of an interleaved sensor naming the wrong robots: counted, logged, dropped,
        and a decode_error stop of every robot the sensor guards (cleared by the next good
        message on that key, as an undecodable one)."""
        self.malformed += 1
        self._ratelog.warning("malformed", now_ns, "%s: %s; dropped, its robots stopped (%d so far)", sensor.id, reason, self.malformed)
        robots = [self.robots[r] for r in sensor.guards]
        for robot in robots:
            self._set(robot, StopCause.DECODE_ERROR, sensor.id, f"malformed message on {sensor.keys[key]}: {reason}", now_ns, source=sensor.keys[key])
        return self._evaluate(robots, now_ns)

    def _missed(self, sensor: _Sensor, det: Detection, now_ns: int) -> Actions:
        """A slot the sensor did not image vouches for nothing: the detection deadlines keep
        running from the last imaged frame (so missed slots stop the robots once they outlast
        it), no robot counts it as a clear frame, and a run of frames with hits goes on through
        it (the intrusion is presumed still there)."""
        sensor.missed += 1
        self._ratelog.warning("missed", now_ns, "%s frame %d: slot not imaged: %s (%d missed so far)", det.sensor, det.frame_seq, det.missed, sensor.missed)
        for robot_id in sensor.guards:
            run = self.robots[robot_id].runs[sensor.id]
            run.clear = 0
            if run.hits:
                run.hits += 1
        return Actions()

    def on_health(self, health: Health, now_ns: int) -> Actions:
        """A sensor's Health: a fault, or laser/galvo not ok, stops the robots it guards."""
        sensor = self.sensors.get(health.sensor)
        if sensor is None:
            log.warning("health of unknown sensor %r ignored", health.sensor)
            return Actions()
        robots = [self.robots[r] for r in sensor.guards]
        self._check_device(sensor, robots, health.device, "Health", now_ns)
        problems = []
        if health.fault:
            problems.append(health.fault)
        for flag in ("laser_on", "laser_ok", "galvo_ok"):
            if not getattr(health, flag):
                problems.append(f"{flag} = false")
        for robot in robots:
            self._clear(robot, StopCause.DECODE_ERROR, sensor.id, sensor.keys["health"])
            if problems:
                self._set(robot, StopCause.HEALTH_FAULT, sensor.id, "; ".join(problems), now_ns, source="health")
            else:
                self._clear(robot, StopCause.HEALTH_FAULT, sensor.id, "health")
        return self._evaluate(robots, now_ns)

    def on_curtain(self, curtain: SafetyCurtain, now_ns: int) -> Actions:
        """A sensor's SafetyCurtain: its margin sets the protective distance; a flagged robot has no curtain."""
        sensor = self.sensors.get(curtain.sensor)
        if sensor is None:
            log.warning("curtain of unknown sensor %r ignored", curtain.sensor)
            return Actions()
        wrong = self._wrong_robots(sensor, list(curtain.robots), list(curtain.flagged_robots), "flagged")
        if wrong:
            return self._malformed(sensor, "curtain", f"curtain seq {curtain.seq} {wrong}", now_ns)
        # whose curtain it is: every guard's, or on an interleaved sensor its one robot's
        robots = [self.robots[r] for r in (sensor.guards if sensor.turns == 1 else curtain.robots)]
        for robot in robots:
            sensor.margin_m[robot.id] = float(curtain.margin_m)
            self._clear(robot, StopCause.DECODE_ERROR, sensor.id, sensor.keys["curtain"])
            if robot.id in curtain.flagged_robots:
                self._set(robot, StopCause.CURTAIN_FLAGGED, sensor.id, "planner flagged the robot: no curtain", now_ns)
            else:
                self._clear(robot, StopCause.CURTAIN_FLAGGED, sensor.id)
        return self._evaluate(robots, now_ns)

    def on_joints(self, joints: JointState, now_ns: int) -> Actions:
        """A robot's JointState: fresh valid joints feed the hit mapping and clear the joints cause."""
        robot = self.robots.get(joints.robot)
        if robot is None:
            log.warning("joints of unknown robot %r ignored", joints.robot)
            return Actions()
        if joints.stamp_ns <= robot.joints_stamp_ns:
            self.out_of_order += 1  # reordered or replayed: not fresh input
            return Actions()
        robot.joints_stamp_ns = joints.stamp_ns
        self._clear(robot, StopCause.DECODE_ERROR, "", robot.joints_key)
        try:
            q = robot.model.check_joints(joints.names, joints.position)
        except ValueError as exc:  # JointError: unknown/missing joint, NaN, out of limits
            robot.q, robot.joints_ns = None, None
            self._set(robot, StopCause.JOINTS, "", f"invalid joints: {exc}", now_ns)
            return self._evaluate([robot], now_ns)
        age_s = (now_ns - joints.stamp_ns) / 1e9
        if age_s > self.safety.joint_timeout_s:
            self._set(robot, StopCause.JOINTS, "", f"joint message {age_s * 1e3:.0f} ms old at receipt", now_ns)
            return self._evaluate([robot], now_ns)
        robot.q, robot.joints_ns = q, now_ns
        self._clear(robot, StopCause.JOINTS)
        return self._evaluate([robot], now_ns)

    def on_status(self, status: RobotStatus, now_ns: int) -> Actions:
        """A robot's RobotStatus: 'stopped' completes STOPPING -> STOPPED and the open incident;
        'fault' (a ROS 2 bridge whose stop service call failed: the robot may not stop) holds the
        robot stopped with a health fault until a status without it arrives."""
        robot = self.robots.get(status.robot)
        if robot is None:
            return Actions()
        if status.mode == "fault":
            self._set(robot, StopCause.HEALTH_FAULT, "", "the robot reports a fault: its stop path failed, it may not stop", now_ns, source="robot_status")
            return self._evaluate([robot], now_ns)
        faulted = CauseKey(StopCause.HEALTH_FAULT, "", "robot_status") in robot.causes
        self._clear(robot, StopCause.HEALTH_FAULT, "", "robot_status")
        if status.mode != "stopped" or robot.state != STOPPING:
            return self._evaluate([robot], now_ns) if faulted else Actions()
        acts = Actions(state_changed=True)
        robot.state = STOPPED
        if robot.incident is not None:
            acts.incidents.append(robot.incident.model_copy(update={"robot_stopped_ns": status.stamp_ns}))
            robot.incident = None
        return acts.extend(self._evaluate([robot], now_ns))

    def on_liveliness(self, service: str, node_id: str, alive: bool, now_ns: int) -> Actions:
        """A liveliness token of a watched service appeared or went away."""
        sensor = self.sensors.get(node_id)
        if service not in WATCHED_SERVICES or sensor is None:
            return Actions()
        sensor.alive[service] = alive
        robots = [self.robots[r] for r in sensor.guards]
        for robot in robots:
            if alive:
                self._clear(robot, StopCause.LIVELINESS, sensor.id, service)
            else:
                self._set(robot, StopCause.LIVELINESS, sensor.id, f"{service} liveliness token gone", now_ns, source=service)
        return self._evaluate(robots, now_ns)

    def on_decode_error(self, key: str, now_ns: int, reason: str = "") -> Actions:
        """A message on a key failed to decode: on a safety key, stop the robots concerned."""
        robot_ids = self._key_robots.get(key)
        if robot_ids is None:
            return Actions()
        robots = [self.robots[r] for r in robot_ids]
        sensor = next((s.id for s in self.sensors.values() if key in s.keys.values()), "")
        for robot in robots:
            self._set(robot, StopCause.DECODE_ERROR, sensor, f"undecodable message on {key}{': ' + reason if reason else ''}", now_ns, source=key)
        return self._evaluate(robots, now_ns)

    def on_reset(self, req: ResetRequest, now_ns: int) -> Actions:
        """An operator's reset: accepted only when it is signed by that operator's trusted key
        (fresh, not replayed) and nothing blocks the robot but the interlock. Every answer is
        also a record for the incident log (who reset what, with which key)."""
        acts = self._on_reset(req, now_ns)
        acts.records += [reset_record(reply, req.key_id) for reply in acts.replies]
        return acts

    def _on_reset(self, req: ResetRequest, now_ns: int) -> Actions:
        robot = self.robots.get(req.robot)
        acts = Actions()
        forged = self.resets.check(req, now_ns)
        if forged:
            log.warning("reset of %s claiming operator %r refused: %s", req.robot, req.operator, forged)
            acts.replies.append(self._reply(req, now_ns, False, f"not authenticated: {forged}"))
            return acts
        if robot is None:
            acts.replies.append(self._reply(req, now_ns, False, f"unknown robot {req.robot!r}; robots are {list(self.robots)}"))
            return acts
        if robot.allowed:
            acts.replies.append(self._reply(req, now_ns, True, "robot already running"))
            return acts
        if robot.policy != "manual":
            acts.replies.append(self._reply(req, now_ns, False, "robot resumes automatically (resume = auto); nothing to reset"))
            return acts
        robot.needs_reset = False
        why = self.blocking(robot.id, now_ns)
        if why:
            robot.needs_reset = True
            acts.replies.append(self._reply(req, now_ns, False, why))
            return acts
        log.info("reset of %s accepted from operator %s (key %s)", robot.id, req.operator, req.key_id)
        acts.extend(self._evaluate([robot], now_ns))
        acts.replies.append(self._reply(req, now_ns, True, "reset accepted"))
        return acts

    def check_stall(self, now_ns: int) -> Actions:
        """Called with the time of every event before the event itself. A gap since the previous
        event means the arbiter itself did not run (frozen, starved of CPU) and renewed no
        permit: a permitted robot whose permit timeout plus stopping time fit in the gap has
        certainly come to rest on its own. Each such robot is stopped here with an incident of
        cause ``arbiter_stalled`` (detected now; the gap is in its detail) and resumes as after
        any stop (clear frames, its stop completed, under manual policy a reset). A shorter gap
        (longer than the permit validity) only slows the robots: they resume on the next
        permit, as the robot side does, and nothing is recorded."""
        last = self._last_call_ns
        if now_ns <= last + self._stall_ns:
            self._last_call_ns = max(last, now_ns)
            return Actions()
        self._last_call_ns = now_ns
        gap_ns = now_ns - last
        robots = [r for r in self.robots.values() if r.state == RUNNING and gap_ns > self._stall_ns + r.stopping_time_s * 1e9]
        for robot in robots:
            detail = (f"the arbiter did not run for {gap_ns / 1e6:.0f} ms (> the permit timeout + the robot's stopping time, "
                      f"{self._stall_ns / 1e6 + robot.stopping_time_s * 1e3:.0f} ms; last ran at {last} ns): no permit was renewed, "
                      "the robot came to rest on its own permit timeout")
            self._set(robot, StopCause.ARBITER_STALLED, "", detail, now_ns)
        acts = self._evaluate(robots, now_ns)
        for robot in robots:  # the stall is over once noticed; the stop stands
            self._clear(robot, StopCause.ARBITER_STALLED)
        return acts

    def on_unclean_restart(self, previous: dict, now_ns: int) -> Actions:
        """The previous run of this arbiter ended without a clean exit (killed, crashed, power
        lost): ``previous`` is its last alive record (``arbiter_id``, ``pid``, ``started_ns``,
        ``alive_ns``, ``running``: the robots it permitted then; incidents.read_alive). Each of
        those robots lost its permits when that run died and stopped on its own permit timeout:
        one incident each, of cause ``arbiter_restart``, detected now, with ``permit_withdrawn_ns``
        the last instant the previous run is known to have run (its permits lapsed at most one
        heartbeat and the permit validity later); it is completed when the robot reports stopped."""
        acts = Actions()
        alive_ns = int(previous.get("alive_ns", 0))
        for robot_id in previous.get("running", []):
            robot = self.robots.get(robot_id)
            if robot is None:
                continue
            detail = (f"the previous arbiter run ({previous.get('arbiter_id')}, pid {previous.get('pid')}) ended without a clean exit; "
                      f"last known alive {(now_ns - alive_ns) / 1e9:.1f} s before this start, when the robot was permitted: "
                      "it stopped on its own permit timeout")
            robot.incident = self._incident(robot, Cause(StopCause.ARBITER_RESTART, "", detail, now_ns), detail, now_ns, withdrawn_ns=alive_ns)
            acts.incidents.append(robot.incident)
        return acts

    def running(self) -> list[str]:
        """The robots permitted now."""
        return [r.id for r in self.robots.values() if r.allowed]

    def tick(self, now_ns: int) -> Actions:
        """Check every deadline (detections, safety frames, joints) and pending resumes."""
        for sensor in self.sensors.values():
            late = self._late(sensor.last_detection_ns, sensor.deadline_ns, now_ns)
            for robot_id in sensor.guards:
                robot = self.robots[robot_id]
                late_safety = self._late(sensor.last_safety_ns.get(robot_id), sensor.safety_deadline_ns, now_ns)
                if late is not None:
                    self._set(robot, StopCause.STALE_DETECTIONS, sensor.id, late + (f" ({sensor.missed} slots missed so far)" if sensor.missed else ""), now_ns)
                if late_safety is not None:
                    self._set(robot, StopCause.NO_SAFETY_FRAMES, sensor.id, late_safety, now_ns)
        timeout_ns = int(self.safety.joint_timeout_s * 1e9)
        for robot in self.robots.values():
            if robot.joints_ns is not None and now_ns - robot.joints_ns > timeout_ns:
                robot.q, robot.joints_ns = None, None
                self._set(robot, StopCause.JOINTS, "", f"no joint data for more than {timeout_ns / 1e6:.0f} ms", now_ns)
        return self._evaluate(self.robots.values(), now_ns)

    # ------------------------------------------------------------------ internals

    def _check_device(self, sensor: _Sensor, robots: list[_Robot], device: str, what: str, now_ns: int) -> None:
        """In a cell not declared simulated, only a hardware device vouches for its robots."""
        if self.cell.simulated or device == "hardware":
            for robot in robots:
                self._clear(robot, StopCause.SIMULATED_DEVICE, sensor.id)
            return
        detail = (f"{what} of {sensor.id} comes from a {device!r} device, and the cell is not simulated "
                  f"([cell] simulated = false in {self.cell.path.name}): only a hardware device vouches for a real cell")
        for robot in robots:
            self._set(robot, StopCause.SIMULATED_DEVICE, sensor.id, detail, now_ns)

    @staticmethod
    def _late(last_ns: Optional[int], deadline_ns: int, now_ns: int) -> Optional[str]:
        if last_ns is None:
            return None  # the start-up cause is already set
        if now_ns - last_ns > deadline_ns:
            return f"last one {(now_ns - last_ns) / 1e6:.0f} ms ago > deadline {deadline_ns / 1e6:.0f} ms"
        return None

    def _set(self, robot: _Robot, kind: StopCause, sensor: str, detail: str, now_ns: int, *, source: str = "", **extra: object) -> None:
        key = CauseKey(kind, sensor, source)
        cause = robot.causes.get(key)
        if cause is None:
            robot.causes[key] = Cause(kind, sensor, detail, now_ns, **extra)  # type: ignore[arg-type]
        else:
            cause.detail = detail
        for run in robot.runs.values():
            run.clear = 0  # frames count towards resume only once the robot is vouched for again

    @staticmethod
    def _clear(robot: _Robot, kind: StopCause, sensor: str = "", source: str = "") -> None:
        robot.causes.pop(CauseKey(kind, sensor, source), None)

    def _fresh_q(self, robot: _Robot, now_ns: int) -> Optional[np.ndarray]:
        if robot.q is None or robot.joints_ns is None:
            return None
        if now_ns - robot.joints_ns > self.safety.joint_timeout_s * 1e9:
            return None
        return robot.q

    def threatened(self, sensor_id: str, det: Detection, now_ns: int) -> dict[str, np.ndarray]:
        """Per robot guarded by the sensor, the (K,) mask of the detection's hits that threaten it
        (robots no hit threatens are absent).

        With fresh joints, a hit threatens a robot when it lies within the protective distance
        ``reach`` = curtain margin + half the curtain thickness at the hit's depth + position
        uncertainty + mapping tolerance of the robot, measured the way the curtain is built: to
        the prism swept along the sensor's y axis, over the robot's y extent, by the convex hull
        of its x-z projection (the planner grows exactly that hull by the margin). The prism
        is of the collision samples, which lie within ``RobotModel.sampling_error_m`` of the
        geometry, so that error is added to the reach; the prism then contains the robot, and
        its distance is never more than the 3D distance to the robot's geometry: every hit
        within reach of the robot in 3D threatens it. A hit on the curtain beside the robot is
        at ``margin`` from the hull but can be further from the geometry (the hull fills the
        arm's concavities). A hit far along the ruled curtain's y axis is far from the prism:
        no threat. A hit on the robot's own curtain columns within its y extent grown by
        ``reach`` threatens it as well.

        Without fresh joints, the column owner decides and a hit of a column without owner
        threatens the robot (fail closed).

        A hit on a robot's own surface is that robot, not an intruder (robot body filtering):
        it lies within half the curtain's thickness at its depth + the position uncertainty +
        that robot's sampling error of the robot's geometry at its fresh joints, and threatens
        no other robot, nor the robot itself unless the curtain was planned around it
        (``det.robots``: such a curtain lies a margin away from it, so a return from its
        surface is something touching it). An arm's curtain can pass through its mate
        (interleaved: each arm's own curtain; a held arm's zone-check shells), whose returns
        would otherwise stop or hold both. A robot without fresh joints is never filtered; the
        cost: a hand touching a robot is left to that robot's own curtain.
        """
        sensor = self.sensors[sensor_id]
        k = det.points_world.shape[0]
        if k == 0:
            return {}
        guards = sensor.guards
        n = len(guards)
        fresh = np.zeros(n, dtype=np.bool_)
        own_index = np.full(n, -1, dtype=np.int64)
        reach = np.zeros(n)
        y_min = np.zeros(n)
        y_max = np.zeros(n)
        planes = sensor.planes_scratch
        slack = self.safety.position_uncertainty_m + self.mapping_tolerance_m
        for r, robot_id in enumerate(guards):
            robot = self.robots[robot_id]
            if robot_id in det.robots:
                own_index[r] = det.robots.index(robot_id)
            if self._fresh_q(robot, now_ns) is None:
                continue
            fresh[r] = True
            margin = sensor.margin_m.get(robot_id, robot.default_margin_m[sensor.id])
            reach[r] = margin + slack + robot.model.sampling_error_m
            y_min[r], y_max[r], planes[r] = self._footprint(robot, sensor)
        masks = np.empty((n, k), dtype=np.bool_)
        model = sensor.model
        hit_threats(det.points_world, sensor.rot_t, sensor.trans, model.divergence_rad, model.baseline_m,
                    det.owners, own_index, fresh, reach, y_min, y_max, planes, masks)
        if self.robot_body_filter and masks.any():
            self._filter_robot_bodies(sensor, det, guards, masks, now_ns)
        out = {robot_id: masks[r] for r, robot_id in enumerate(guards) if masks[r].any()}
        any_mask = masks.any(axis=0)
        unmapped = int(k - any_mask.sum())
        if unmapped:
            self.unmapped_hits += unmapped
            self._ratelog.info("unmapped", now_ns, "%s frame %d: %d hit(s) far from every guarded robot, not a threat (%d so far)", det.sensor, det.frame_seq, unmapped, self.unmapped_hits)
        return out

    def _filter_robot_bodies(self, sensor: _Sensor, det: Detection, guards: tuple[str, ...], masks: np.ndarray, now_ns: int) -> None:
        """Clear, in each guard's row of masks (G, K), the hits on another robot's own surface
        (see :meth:`threatened`); counted in ``robot_body_hits``."""
        points = np.asarray(det.points_world, dtype=np.float64)
        depth = points @ sensor.rot_t[:, 2] + sensor.trans[2]
        slack = curtain_half_thickness_m(depth, sensor.model.divergence_rad, sensor.model.baseline_m) + self.safety.position_uncertainty_m
        candidates = masks.any(axis=0)
        for body in (self.robots[g] for g in guards):  # (a robot the sensor does not guard is out of every guard's reach)
            q = self._fresh_q(body, now_ns)
            if q is None:
                continue
            on = np.zeros(len(points), dtype=bool)
            on[candidates] = body.model.distance_to_surface(points[candidates], q, body.world_from_base) <= slack[candidates] + body.model.sampling_error_m
            if not on.any():
                continue
            for r, robot_id in enumerate(guards):
                if robot_id != body.id or body.id not in det.robots:  # the robot itself, on a curtain not planned around it
                    muted = masks[r] & on
                    if muted.any():
                        masks[r] &= ~on
                        self.robot_body_hits += int(muted.sum())

    def _footprint(self, robot: _Robot, sensor: _Sensor) -> tuple[float, float, np.ndarray]:
        """:func:`_footprint_at` the robot's latest joints, cached per joint message."""
        cached = robot.footprint.get(sensor.id)
        if cached is not None and cached[0] == robot.joints_ns:
            return cached[1]
        value = _footprint_at(robot, sensor, robot.q)
        robot.footprint[sensor.id] = (robot.joints_ns, value)
        return value

    def _count(self, robot: _Robot, sensor_id: str, det: Detection, mask: Optional[np.ndarray], now_ns: int) -> None:
        """Advance the debounce and clear-frame runs of one robot with one safety frame."""
        run = robot.runs[sensor_id]
        if det.shells:
            run.zone_checked = True
        if mask is not None:
            if run.hits == 0:
                run.first_capture_ns = det.capture_ns
            run.hits += 1
            run.clear = 0
            run.shells.clear()
            if run.hits >= run.limit:
                points = det.points_world[mask]
                key = CauseKey(StopCause.INTRUSION, sensor_id)
                if key not in robot.causes:
                    robot.causes[key] = Cause(
                        StopCause.INTRUSION, sensor_id,
                        f"{int(mask.sum())} hit(s) for {run.hits} consecutive frame(s)",
                        now_ns, first_hit_capture_ns=run.first_capture_ns, points_world=points[:MAX_INCIDENT_POINTS],
                    )
                    for other in robot.runs.values():
                        other.clear = 0
                else:
                    robot.causes[key].detail = f"{int(mask.sum())} hit(s) for {run.hits} consecutive frame(s)"
            return
        run.hits = 0
        if any(c.kind != StopCause.INTRUSION for c in robot.causes.values()):
            run.clear = 0
        else:
            run.clear += 1
            if det.shells and robot.id in det.robots:
                run.shells.add(det.shells[det.robots.index(robot.id)])
        n = self.safety.resume_clear_frames
        if all(r.clear >= n for r in robot.runs.values()):
            for key in [k for k in robot.causes if k.kind == StopCause.INTRUSION]:
                del robot.causes[key]

    def _zone_unchecked(self, robot: _Robot) -> list[str]:
        """The guarding sensors that image the robot's zone check and have not yet seen each of
        its shells clear since its last hit (or its stop): it may not resume before they have
        (``safety.zone_check_shells``; a sensor whose curtains carry no shells, such as a fixed
        planar one, checks nothing and is not waited for)."""
        n = self.safety.zone_check_shells
        if n == 0:
            return []
        want = set(range(n))
        return [g for g in robot.guards if robot.runs[g].zone_checked and not want <= robot.runs[g].shells]

    def _stop_complete(self, robot: _Robot, now_ns: int) -> bool:
        if robot.state == STOPPED:
            return True
        grace_ns = int((robot.stopping_time_s + self.safety.permit_timeout_s) * 1e9)
        return now_ns - robot.withdrawn_ns >= grace_ns

    def _evaluate(self, robots: Iterable[_Robot], now_ns: int) -> Actions:
        """Apply the state machine to robots after their inputs changed."""
        acts = Actions()
        n = self.safety.resume_clear_frames
        for robot in robots:
            if robot.state == RUNNING:
                if robot.causes:
                    self._stop(robot, now_ns, acts)
                continue
            if robot.causes or robot.needs_reset:
                continue
            if any(robot.runs[g].clear < n for g in robot.guards) or self._zone_unchecked(robot):
                continue
            if not self._stop_complete(robot, now_ns):
                continue
            robot.state = RUNNING
            robot.incident = None  # a stop that never reported 'stopped' stays as first logged
            acts.state_changed = True
            acts.permits.append(self.permit(robot.id, now_ns))
        return acts

    def _stop(self, robot: _Robot, now_ns: int, acts: Actions) -> None:
        cause = next(iter(robot.causes.values()))  # the first set since RUNNING: the trigger
        robot.state = STOPPING
        robot.withdrawn_ns = now_ns
        robot.needs_reset = robot.policy == "manual"
        for run in robot.runs.values():  # the zone is checked anew after every stop
            run.shells.clear()
        acts.state_changed = True
        acts.permits.append(self.permit(robot.id, now_ns))
        others = [c.text() for c in list(robot.causes.values())[1:]]
        detail = cause.text() + (f"; also: {'; '.join(others)}" if others else "")
        robot.incident = self._incident(robot, cause, detail, now_ns, withdrawn_ns=now_ns)
        acts.incidents.append(robot.incident)  # the adapter logs it, once the permit is out

    def _incident(self, robot: _Robot, cause: Cause, detail: str, now_ns: int, *, withdrawn_ns: int) -> Incident:
        self._incident_seq += 1
        points = cause.points_world if cause.points_world is not None else np.zeros((0, 3), dtype=np.float32)
        return Incident(
            stamp_ns=now_ns,
            seq=self._incident_seq,
            incident_id=f"{self.arbiter_id}-{robot.id}-{now_ns}-{self._incident_seq}",
            robot=robot.id,
            cause=cause.kind.value,
            sensor=cause.sensor,
            first_hit_capture_ns=cause.first_hit_capture_ns,
            detection_ns=cause.since_ns,
            permit_withdrawn_ns=withdrawn_ns,
            robot_stopped_ns=0,
            hit_points_world=points,
            detail=detail,
        )

    def _reply(self, req: ResetRequest, now_ns: int, accepted: bool, reason: str) -> ResetReply:
        self._reply_seq += 1
        return ResetReply(stamp_ns=now_ns, seq=self._reply_seq, robot=req.robot, operator=req.operator, accepted=accepted, reason=reason)
