"""Shared support for the stop-arbiter tests: cell variants, real messages, a simulated clock.

Not a test module of its own (it holds no tests); it lives under the ``test_arbiter`` name
because the arbiter's test files are the only test files its author owns.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Iterable, Optional

import numpy as np

from common.config import Cell, load_cell
from common.messages import Detection, Health, JointState, ResetRequest, RobotStatus, SafetyCurtain
from common.signing import KeyDir, Keyring, SigningKey, next_seq, sign_reset
from services.stop_arbiter.core import WATCHED_SERVICES, Actions, Arbiter, default_margin_m

T0 = 1_800_000_000_000_000_000
HOME = np.zeros(6)


@lru_cache(maxsize=None)
def base_cell() -> Cell:
    cell = load_cell("testbed")
    cell.robot_models  # noqa: B018 - load once, shared by every variant
    return cell


def cell_variant(robots: Optional[dict[str, dict]] = None, *, simulated: bool = True, **safety) -> Cell:
    """The testbed cell with some safety fields (and per-robot overrides) replaced; with
    ``simulated=False`` a cell that does not declare itself simulated (a real cell)."""
    base = base_cell()
    doc = base.doc
    new_robots = [r.model_copy(update=(robots or {}).get(r.id, {})) for r in doc.robots]
    doc = doc.model_copy(update={"safety": doc.safety.model_copy(update=safety), "robots": new_robots,
                                 "cell": doc.cell.model_copy(update={"simulated": simulated})})
    cell = Cell(base.path, doc)
    cell.__dict__["robot_models"] = base.robot_models
    return cell


def tool_point(robot: str, offset=(0.0, 0.0, 0.0), q=HOME) -> np.ndarray:
    """The world position of a robot's tool flange (plus an offset), m."""
    cell = base_cell()
    pose = cell.robot_models[robot].frame_in_world(q, "tool0", cell.robot(robot).world_from_base)
    return pose[:3, 3] + np.asarray(offset)


def distance(robot: str, points, q=HOME) -> np.ndarray:
    cell = base_cell()
    return cell.robot_models[robot].distance_to_surface(np.atleast_2d(points), q, cell.robot(robot).world_from_base)


def projected_hull_distance(sensor: str, robot: str, points, q=HOME) -> np.ndarray:
    """Distance (K,) in the sensor's x-z plane from points to the convex hull of the robot's
    projected collision points (0 inside): where the planner grows its curtain from."""
    from scipy.spatial import ConvexHull, Delaunay

    cell = base_cell()
    model = SensorModelOf(sensor)
    body = model.to_sensor(cell.robot_models[robot].collision_points_in_world(q, cell.robot(robot).world_from_base))[:, [0, 2]]
    hull = ConvexHull(body)
    ring = body[hull.vertices]
    p = model.to_sensor(np.atleast_2d(points))[:, [0, 2]]
    inside = Delaunay(ring).find_simplex(p) >= 0
    a, b = ring, np.roll(ring, -1, axis=0)
    ab = b - a
    t = np.clip(((p[:, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    d = np.linalg.norm(p[:, None, :] - (a + t[..., None] * ab), axis=-1).min(axis=1)
    return np.where(inside, 0.0, d)


def SensorModelOf(sensor: str):
    from common.sensor import SensorModel

    return SensorModel.from_config(base_cell().sensor(sensor))


def _near_a1_only() -> np.ndarray:
    """A point close to gp4-a1 (3D) and clearly outside gp4-a2's protective zone the way
    plc-blue's curtain draws it (projected hull + reach, with 0.15 m to spare)."""
    cell = base_cell()
    reach = default_margin_m(cell, "gp4-a2", 1 / 60) + 0.05 + cell.safety.position_uncertainty_m + 0.10 + 0.15
    grid = np.stack(np.meshgrid(np.arange(1.4, 3.81, 0.1), np.arange(2.35, 3.56, 0.1), np.arange(0.8, 2.21, 0.1), indexing="ij"), -1).reshape(-1, 3)
    d_a1 = distance("gp4-a1", grid)
    ok = (d_a1 > 0.1) & (projected_hull_distance("plc-blue", "gp4-a2", grid) > reach) & (distance("gp4-a2", grid) > reach)
    if not ok.any():
        raise AssertionError("no point near gp4-a1 lies outside gp4-a2's zone on plc-blue")
    return grid[ok][np.argmin(d_a1[ok])]


# Points of the testbed used throughout (checked geometrically in test_arbiter_core).
NEAR_A1_ONLY = _near_a1_only()  # close to gp4-a1, outside gp4-a2's zone as plc-blue sees it
NEAR_BOTH_A = np.array([3.0, 2.95, 1.45])  # between the two tool flanges of workstation A


def far_along_y(sensor: str, start: np.ndarray, clearance_m: float = 1.6) -> np.ndarray:
    """A point on the ruled line through ``start`` along the sensor's y axis (where a curtain
    column extends) that is above the floor and more than ``clearance_m`` from every robot."""
    cell = base_cell()
    y_axis = cell.sensor(sensor).world_from_sensor[:3, 1]
    for d in sorted(np.arange(-4.0, 4.01, 0.1), key=abs):
        p = start + d * y_axis
        if p[2] >= 0.05 and all(distance(r.id, p)[0] > clearance_m for r in cell.robots):
            return p
    raise AssertionError(f"no point along {sensor}'s y axis through {start} clears every robot by {clearance_m} m")


FAR_ALONG_Y = far_along_y("plc-blue", NEAR_A1_ONLY)  # on gp4-a1's curtain column, far from every arm


def detection(sensor: str, seq: int, now_ns: int, points=(), owners=None, *, kind="safety", healthy=True,
              curtain_age_ns=0, curtain_seq: Optional[int] = None, uncovered: Iterable[str] = (), stamp_ns=None,
              device: str = "sim", missed: Optional[str] = None, shells: Iterable[int] = ()) -> Detection:
    cell = base_cell()
    robots = list(cell.sensor(sensor).guards)
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    own = np.zeros(len(pts), dtype=np.int16) if owners is None else np.asarray(owners, dtype=np.int16)
    return Detection(
        stamp_ns=stamp_ns or now_ns, seq=seq, sensor=sensor, device=device, frame_seq=seq,
        curtain_seq=seq if curtain_seq is None else curtain_seq, capture_ns=now_ns - 1_000_000, kind=kind,
        points_world=pts, intensities=np.full(len(pts), 0.8, dtype=np.float32), owners=own, robots=robots,
        curtain_age_ns=curtain_age_ns, healthy=healthy, uncovered_robots=list(uncovered), missed=missed, shells=list(shells),
    )


def joints(robot: str, now_ns: int, q=HOME, seq: int = 0, names=None) -> JointState:
    cell = base_cell()
    model = cell.robot_models[robot]
    q = np.asarray(q, dtype=np.float64)
    return JointState(stamp_ns=now_ns, seq=seq, robot=robot, names=list(names or model.joint_names), position=q, velocity=np.zeros(len(q)))


def health(sensor: str, now_ns: int, fault: Optional[str] = None, device: str = "sim", **flags) -> Health:
    values = {"laser_on": True, "laser_ok": True, "galvo_ok": True, **flags}
    return Health(stamp_ns=now_ns, seq=0, sensor=sensor, device=device, last_reference_ns=now_ns, fault=fault, **values)


def curtain(sensor: str, now_ns: int, margin_m: float = 0.6, flagged: Iterable[str] = ()) -> SafetyCurtain:
    cell = base_cell()
    robots = list(cell.sensor(sensor).guards)
    w = 8
    return SafetyCurtain(
        stamp_ns=now_ns, seq=0, sensor=sensor, ranges_m=np.full(w, 2.5, dtype=np.float32), owners=np.zeros(w, dtype=np.int16),
        robots=robots, joint_stamps_ns=[now_ns] * len(robots), margin_m=margin_m, plan_ns=1000, feasible=True, flagged_robots=list(flagged),
    )


def status(robot: str, now_ns: int, mode: str = "stopped") -> RobotStatus:
    return RobotStatus(stamp_ns=now_ns, seq=0, robot=robot, mode=mode, speed_mps=0.0)


@lru_cache(maxsize=None)
def operator_key(operator: str) -> SigningKey:
    """A test operator's key (trusted by OPERATORS once made)."""
    key = SigningKey.generate()
    _OPERATOR_KEYS[key.key_id] = (operator, key.public_key)
    return key


_OPERATOR_KEYS: dict = {}
OPERATORS = Keyring(_OPERATOR_KEYS)  # the trust set the Clock's arbiter is given: every operator_key()
_reset_seq = [0]


def reset(robot: str, now_ns: int, operator: str = "alice") -> ResetRequest:
    """A reset request signed by the operator's test key, with a sequence never used before."""
    _reset_seq[0] = next_seq(_reset_seq[0], now_ns)
    return sign_reset(operator_key(operator), base_cell().name, robot=robot, operator=operator, stamp_ns=now_ns, seq=_reset_seq[0])


class Clock:
    """Drives an Arbiter through simulated time: 60 Hz safety frames of every sensor, joints of
    every robot each frame, liveliness of every watched service, and a tick per frame."""

    def __init__(self, cell: Optional[Cell] = None, *, live: bool = True):
        self.cell = cell or base_cell()
        self.now = T0
        self.arbiter = Arbiter(self.cell, self.now, operators=OPERATORS)
        self.seq = 0
        self.period_ns = int(1e9 / self.cell.sensors[0].fps)
        self.log: list[Actions] = []
        self.joints_of = {r.id: HOME for r in self.cell.robots}
        self.silent_joints: set[str] = set()
        self.silent_sensors: set[str] = set()
        if live:
            for s in self.cell.sensors:
                for service in WATCHED_SERVICES:
                    self.record(self.arbiter.on_liveliness(service, s.id, True, self.now))

    def record(self, acts: Actions) -> Actions:
        self.log.append(acts)
        return acts

    def advance(self, dt_ns: int) -> Actions:
        self.now += dt_ns
        return self.record(self.arbiter.tick(self.now))

    def frame(self, hits: Optional[dict[str, np.ndarray]] = None, owners: Optional[dict[str, list]] = None, **det_kw) -> Actions:
        """One frame period: joints of every robot, a detection of every sensor, a tick."""
        acts = Actions()
        self.now += self.period_ns
        self.seq += 1
        for r in self.cell.robots:
            if r.id not in self.silent_joints:
                acts.extend(self.arbiter.on_joints(joints(r.id, self.now, self.joints_of[r.id], self.seq), self.now))
        for s in self.cell.sensors:
            if s.id in self.silent_sensors:
                continue
            pts = (hits or {}).get(s.id, ())
            own = (owners or {}).get(s.id)
            acts.extend(self.arbiter.on_detection(detection(s.id, self.seq, self.now, pts, own, **det_kw), self.now))
        acts.extend(self.arbiter.tick(self.now))
        return self.record(acts)

    def frames(self, n: int, **kw) -> Actions:
        acts = Actions()
        for _ in range(n):
            acts.extend(self.frame(**kw))
        return acts

    def report_stopped(self, robots: Optional[Iterable[str]] = None) -> Actions:
        acts = Actions()
        for r in robots or [r.id for r in self.cell.robots]:
            acts.extend(self.arbiter.on_status(status(r, self.now), self.now))
        return self.record(acts)

    def warm_up(self) -> None:
        """Bring every robot to RUNNING the way a healthy cell does."""
        self.frame()
        self.report_stopped()
        self.frames(self.cell.safety.resume_clear_frames + 1)
        for r in self.cell.robots:
            if self.cell.resume_policy(r.id) == "manual":
                self.arbiter.on_reset(reset(r.id, self.now), self.now)
        assert all(self.arbiter.permitted(r.id) for r in self.cell.robots), [self.arbiter.blocking(r.id, self.now) for r in self.cell.robots]

    def permitted(self) -> dict[str, bool]:
        return {r.id: self.arbiter.permitted(r.id) for r in self.cell.robots}

    def incidents(self) -> list:
        return [i for a in self.log for i in a.incidents]


# ------------------------------------------------------------------ on the bus

import threading  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402

import zenoh  # noqa: E402

from common.bus import SAFETY, STATE, Shutdown, ZenohOptions, now_ns, zenoh_config  # noqa: E402
from common.messages import ArbiterState, Incident, Permit, ResetReply, decode as _decode, encode as _encode  # noqa: E402


class Feeder:
    """A fake cell around an arbiter on the bus: every sensor's detections at its frame rate
    (with the hits asked for), every robot's joints, liveliness tokens of every driver and
    planner, and robot stand-ins that report 'stopped' whenever they hold no valid run permit
    (as a robot bridge must). Records permits, states, incidents and reset replies."""

    def __init__(self, cell: Cell, opts: ZenohOptions, *, rate_hz: float = 60.0, tokens: bool = True, robots: bool = True):
        self.cell, self.keys = cell, cell.keys
        self.play_robots = robots  # False: the robots are someone else's (testbed_sim)
        self.period_s = 1.0 / rate_hz
        self.session = zenoh.open(zenoh_config(opts))
        self.tokens = {}
        if tokens:
            for s in cell.sensors:
                for service in WATCHED_SERVICES:
                    self.declare_token(service, s.id)
        self.hits: dict[str, np.ndarray] = {}
        self.silent: set[str] = set()
        self.lock = threading.Lock()
        self.permits: dict[str, Permit] = {}
        self.permit_log: list[tuple[int, Permit]] = []
        self.states: list[ArbiterState] = []
        self.incidents: list[Incident] = []
        self.replies: list[ResetReply] = []
        self.stopped_at: dict[str, int] = {}
        self.statuses: list[RobotStatus] = []
        self._subs = [
            *(self.session.declare_subscriber(self.keys.status(r.id), lambda s: self._store(self.statuses, s)) for r in cell.robots),
            *(self.session.declare_subscriber(self.keys.permit(r.id), self._on_permit) for r in cell.robots),
            self.session.declare_subscriber(self.keys.arbiter_state, lambda s: self._store(self.states, s)),
            self.session.declare_subscriber(self.keys.arbiter_incident, lambda s: self._store(self.incidents, s)),
            self.session.declare_subscriber(self.keys.arbiter_reset_reply, lambda s: self._store(self.replies, s)),
        ]
        self._pubs = {s.id: self.session.declare_publisher(self.keys.detections(s.id), **SAFETY) for s in cell.sensors}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.seq = 0

    # callbacks: decode and store, nothing else
    def _on_permit(self, sample) -> None:
        msg = _decode(sample.payload.to_bytes())
        with self.lock:
            self.permits[msg.robot] = msg
            self.permit_log.append((time.time_ns(), msg))

    def _store(self, into: list, sample) -> None:
        msg = _decode(sample.payload.to_bytes())
        with self.lock:
            into.append(msg)

    def declare_token(self, service: str, sensor: str) -> None:
        self.tokens[(service, sensor)] = self.session.liveliness().declare_token(self.keys.alive(service, sensor))

    def drop_token(self, service: str, sensor: str) -> None:
        self.tokens.pop((service, sensor)).undeclare()

    def put(self, key: str, msg_or_bytes) -> None:
        payload = msg_or_bytes if isinstance(msg_or_bytes, bytes) else _encode(msg_or_bytes)
        self.session.put(key, payload, **SAFETY)

    def mode(self, robot: str) -> Optional[str]:
        """The robot's latest reported mode."""
        with self.lock:
            for st in reversed(self.statuses):
                if st.robot == robot:
                    return st.mode
        return None

    def allowed(self, robot: str) -> bool:
        """The arbiter's latest decision for the robot (its last permit's flag)."""
        with self.lock:
            p = self.permits.get(robot)
        return bool(p is not None and p.allowed)

    def holds_permit(self, robot: str) -> bool:
        with self.lock:
            p = self.permits.get(robot)
        return bool(p is not None and p.allowed and p.valid_until_ns > time.time_ns())

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.seq += 1
            t = now_ns()
            for r in self.cell.robots if self.play_robots else ():
                self.session.put(self.keys.joints(r.id), _encode(joints(r.id, t, seq=self.seq)), **SAFETY)
                moving = self.holds_permit(r.id)
                if not moving and r.id not in self.stopped_at:
                    self.stopped_at[r.id] = t
                if moving:
                    self.stopped_at.pop(r.id, None)
                self.session.put(self.keys.status(r.id), _encode(status(r.id, t, "moving" if moving else "stopped")), **STATE)
            for s in self.cell.sensors:
                if s.id in self.silent:
                    continue
                hits = self.hits.get(s.id, ())
                self._pubs[s.id].put(_encode(detection(s.id, self.seq, t, hits)))
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self) -> "Feeder":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        for sub in self._subs:
            sub.undeclare()
        for token in self.tokens.values():
            token.undeclare()
        self.session.close()

    def __enter__(self) -> "Feeder":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def arbiter_thread(cell: Cell, opts: ZenohOptions, incident_log, **kw):
    """Run the arbiter node in a thread of this process; stop it on exit."""
    from common.runtime import run
    from services.stop_arbiter.node import ArbiterService

    shutdown = Shutdown(install=False)
    ready = threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            run(ArbiterService(cell, incident_log=incident_log, **kw), opts, shutdown=shutdown, ready=ready)
        except BaseException as exc:  # surfaced by the test, never swallowed
            errors.append(exc)
            ready.set()

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    assert ready.wait(15), "arbiter did not come up"
    assert not errors, errors
    try:
        yield thread
    finally:
        shutdown.set()
        thread.join(5)
        assert not thread.is_alive(), "arbiter did not stop within 5 s"
        assert not errors, errors


def cell_file(tmp_path, *, resume: str = "auto", strict: bool = False, wide: bool = False, keys_dir=None) -> str:
    """A copy of the testbed cell file with its resume policy / strict mode replaced; ``wide``
    widens the detection and joint deadlines (fake sensors in a test process jitter);
    ``keys_dir`` sets signing.keys_dir."""
    text = base_cell().path.read_text()
    for old, new in [
        ('resume = "auto"', f'resume = "{resume}"'),
        ("strict = false", f"strict = {'true' if strict else 'false'}"),
        *([("detection_deadline_frames = 3", "detection_deadline_frames = 15"), ("joint_timeout_s = 0.1", "joint_timeout_s = 0.5")] if wide else []),
    ]:
        assert old in text, old
        text = text.replace(old, new)
    if keys_dir is not None:
        text += f'\n[signing]\nkeys_dir = "{keys_dir}"\n'
    path = tmp_path / f"cell-{resume}-{strict}.toml"
    path.write_text(text)
    return str(path)


def make_keys(tmp_path) -> "KeyDir":
    """A keys directory with one active permit key, as 'plcsafe keys init' makes it."""
    keydir = KeyDir(tmp_path / "keys")
    keydir.activate(keydir.issue_permit_key().key_id)
    return keydir
