"""Watching a running cell from the outside: a Zenoh session that records what the services
publish (for ``deploy.report``) and keeps a live view of it (rich).

It subscribes like any tool would (``plcsafe echo`` style) and never talks back to the
services. Hits are attributed to actors with the simulator's ground truth (``sim/world``),
which only a simulated cell has; so is the instant an actor first reaches a fixed planar
curtain (the paper's "intrusion" for its planar latency column).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.bus import Bus, ZenohOptions
from common.config import Cell
from common.messages import (
    ArbiterState,
    Detection,
    Health,
    Incident,
    IntrusionEvent,
    RobotStatus,
    SafetyCurtain,
    Shape,
    WorldState,
)
from common.sensor import SensorModel
from common.shapes import bounding_radius, nearest_owner, support
from deploy.report import CurtainRecord, DetectionRecord, Recording, StopScene
from deploy.view import geometry as geo

# A hit lies on an actor when it is within this distance of the actor's surface: the curtain
# is up to ~0.2 m thick at the far end of the sweep range, and the hit point is the sheet's
# centre, so it can sit half a thickness from the surface.
ATTRIBUTION_M = 0.12
# Waiting Detections are recorded without the world of their capture time only once the
# Detections run this far ahead of the world snapshots (the simulator has stopped).
WORLD_SILENCE_S = 3.0


@dataclass(frozen=True)
class _Plane:
    """A fixed planar curtain as imaged: the slab of its thickness around sensor depth d, over
    the lit columns' angles and the camera's rows (ground truth of "the object reached it")."""

    sensor: SensorModel
    depth_m: float
    half_thickness_m: float
    angle_lo: float
    angle_hi: float
    slope_lo: float
    slope_hi: float

    @classmethod
    def of(cls, sensor: SensorModel, ranges_m: np.ndarray) -> "_Plane | None":
        ranges = np.asarray(ranges_m, dtype=np.float64)
        lit = np.isfinite(ranges)
        if not lit.any():
            return None
        depth = float(np.median(ranges[lit] * sensor.column_dirs_xz[lit, 1]))
        angles = np.arctan2(sensor.column_dirs_xz[lit, 0], sensor.column_dirs_xz[lit, 1])
        return cls(sensor, depth, 0.5 * float(sensor.thickness_m(depth)), float(angles.min()), float(angles.max()),
                   float(sensor.row_slopes.min()), float(sensor.row_slopes.max()))

    def touches(self, shape: Shape) -> bool:
        """Whether the shape reaches into the slab, with its centre within the curtain's extent."""
        axis = self.sensor.world_from_sensor[:3, 2]  # the sensor's viewing direction, in world
        origin = float(self.sensor.world_from_sensor[:3, 3] @ axis)
        far = support(shape, axis) - origin  # the shape's extent in sensor depth
        near = -support(shape, -axis) - origin
        if far < self.depth_m - self.half_thickness_m or near > self.depth_m + self.half_thickness_m:
            return False
        x, y, z = self.sensor.to_sensor(np.asarray(shape.world_from_shape)[:3, 3][None])[0]
        return z > 0 and self.angle_lo <= math.atan2(x, z) <= self.angle_hi and self.slope_lo <= y / z <= self.slope_hi


class Observer:
    """Records one run of a cell and summarises it for a live view."""

    def __init__(self, cell: Cell, opts: ZenohOptions, *, sensor_modes: dict[str, str] | None = None,
                 actor_kinds: dict[str, str] | None = None):
        self.cell, self.opts = cell, opts
        self.rec = Recording(
            sensor_modes=dict(sensor_modes or {s.id: "dynamic" for s in cell.sensors}),
            guards={s.id: list(s.guards) for s in cell.sensors},
            actor_kinds=dict(actor_kinds or {}),
        )
        self._worlds: deque[WorldState] = deque(maxlen=120)
        # Detections wait for the world snapshot of their capture time before their hits are
        # attributed to actors: on a loaded machine the world arrives after the Detection, and
        # the latest snapshot then shows a walker 10-20 cm from where the frame saw him.
        self._pending: deque[tuple[Detection, int]] = deque()
        self._planes: dict[str, _Plane] = {}  # planar sensors, once their curtain is seen
        self._window_end_ns = 0  # set by catch_up
        self.health: dict[str, Health] = {}
        self.state: dict[str, tuple[str, str]] = {}
        self.events: deque[str] = deque(maxlen=10)
        self.bus: Bus | None = None
        # for the picture of the cell at each intrusion stop: the curtains of the last ~2 s, and
        # the stops waiting for the world snapshot of their instant
        self._recent_curtains: dict[str, deque[SafetyCurtain]] = {s.id: deque(maxlen=120) for s in cell.sensors}
        self._stops_waiting: list[Incident] = []
        self._sensor_models: dict[str, SensorModel] = {}

    def __enter__(self) -> "Observer":
        keys = self.cell.keys
        self.bus = Bus(self.opts, keys, "observer", f"demo-{int(time.time())}").__enter__()
        b = self.bus
        b.subscribe(keys.sim_world)
        b.subscribe(keys.sim_intrusion)
        b.subscribe(keys.arbiter_state)
        b.subscribe(keys.arbiter_incident)
        for s in self.cell.sensors:
            b.subscribe(keys.detections(s.id))
            b.subscribe(keys.curtain(s.id))
            b.subscribe(keys.health(s.id))
        for r in self.cell.robots:
            b.subscribe(keys.status(r.id))
        self.rec.started_ns = time.time_ns()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._attribute_pending(flush=True)
        self._take_stop_scenes(flush=True)
        self.rec.ended_ns = self._window_end_ns or time.time_ns()
        if self.bus is not None:
            self.bus.close()

    # ------------------------------------------------------------------ recording

    def pump(self, timeout_s: float) -> None:
        """Take what arrived (waiting up to timeout_s) into the recording."""
        assert self.bus is not None
        for item in self.bus.poll(timeout_s):
            if item.message is not None:
                self.record(item.message, item.recv_ns)

    def catch_up(self, until_ns: int, timeout_s: float = 60.0) -> float | None:
        """Keep taking what arrives until the world snapshots taken in have reached until_ns
        (wall clock): the observer, at normal priority beside the SCHED_FIFO services, can fall
        seconds behind, and without this the end of a run would be missing from its record.
        Returns how long it took (s), or None if timeout_s passed first or no world ever came."""
        self._window_end_ns = until_ns  # the record ends here, however long catching up takes
        start = time.monotonic()
        while self._worlds and self._worlds[-1].sim_time_ns < until_ns:
            if time.monotonic() - start > timeout_s:
                return None
            self.pump(0.1)
        return time.monotonic() - start if self._worlds else None

    def record(self, msg: Any, recv_ns: int) -> None:
        """Take one message, received at recv_ns, into the recording. Times come from the
        messages' own stamps (this machine's wall clock, like the services'), not from when the
        observer got them: the observer shares the machine, and after a stall of its own a
        second of messages arrives at once (an arbiter state stamped before an intrusion but
        received after it would make a stopped robot look running)."""
        if isinstance(msg, WorldState):
            self._worlds.append(msg)
            self._attribute_pending()
            self._take_stop_scenes()
            for sh in msg.shapes:
                self.rec.actor_kinds.setdefault(sh.owner, "other")
            for sensor_id, plane in self._planes.items():
                crossed = self.rec.plane_crossings.setdefault(sensor_id, {})
                for sh in msg.shapes:
                    if sh.owner not in crossed and plane.touches(sh):
                        crossed[sh.owner] = msg.sim_time_ns
        elif isinstance(msg, Detection):
            self._pending.append((msg, recv_ns))
            self._attribute_pending()
        elif isinstance(msg, SafetyCurtain):
            if self.rec.sensor_modes.get(msg.sensor) == "planar" and msg.sensor not in self._planes:
                plane = _Plane.of(self._sensor_model(msg.sensor), msg.ranges_m)
                if plane is not None:
                    self._planes[msg.sensor] = plane
            self.rec.curtains.setdefault(msg.sensor, []).append(
                CurtainRecord(msg.stamp_ns, msg.plan_ns, msg.feasible, msg.margin_m, list(msg.flagged_robots)))
            if msg.sensor in self._recent_curtains:
                self._recent_curtains[msg.sensor].append(msg)
        elif isinstance(msg, IntrusionEvent):
            self.rec.intrusions.append(msg)
            self.events.append(f"{_clock(msg.intrusion_ns)} {msg.actor} entered the zone of {msg.robot}")
        elif isinstance(msg, Incident):
            first = msg.incident_id not in self.rec.incidents
            self.rec.incidents[msg.incident_id] = msg
            if first:
                self.events.append(f"{_clock(msg.permit_withdrawn_ns)} STOP {msg.robot}: {msg.cause} ({msg.sensor})")
                if msg.cause == "intrusion" and msg.permit_withdrawn_ns:
                    self._stops_waiting.append(msg)
                    self._take_stop_scenes()
        elif isinstance(msg, ArbiterState):
            new = dict(zip(msg.robots, msg.states))
            for r, s in new.items():
                old = self.state.get(r, ("", ""))[0]
                if old and old != s and s == "RUNNING":
                    self.events.append(f"{_clock(msg.stamp_ns)} {r} resumed")
            self.state = {r: (s, c) for r, s, c in zip(msg.robots, msg.states, msg.causes)}
            self.rec.states.append((msg.stamp_ns, new))
        elif isinstance(msg, RobotStatus):
            self.rec.statuses.setdefault(msg.robot, []).append((msg.stamp_ns, msg.mode, msg.speed_mps))
        elif isinstance(msg, Health):
            self.health[msg.sensor] = msg

    def _take_stop_scenes(self, flush: bool = False) -> None:
        """Picture the waiting intrusion stops whose instant the world snapshots have reached
        (all of them when flush, with the nearest snapshot there is)."""
        if not self._stops_waiting or not self._worlds:
            return
        newest = self._worlds[-1].sim_time_ns
        for inc in [i for i in self._stops_waiting if flush or i.permit_withdrawn_ns <= newest]:
            self._stops_waiting.remove(inc)
            try:
                self.rec.stop_scenes[inc.incident_id] = self._stop_scene(inc)
            except (KeyError, ValueError) as exc:  # a robot or sensor this cell does not have: no picture
                self.events.append(f"no picture of the stop of {inc.robot}: {exc}")

    def _stop_scene(self, inc: Incident) -> StopScene:
        """The cell at an intrusion stop's permit withdrawal: the robots at the joints of the
        nearest world snapshot, the curtains in force, the hits that tripped it, the actors."""
        t = inc.permit_withdrawn_ns
        world = min(self._worlds, key=lambda w: abs(w.sim_time_ns - t))
        states = {}
        for stamp, st in self.rec.states:
            if stamp <= t:
                states = st
        states = {**states, inc.robot: "STOPPING" if states.get(inc.robot) != "STOPPED" else "STOPPED"}
        index = {r.id: i for i, r in enumerate(self.cell.robots)}
        robots = []
        for rid, q in zip(world.robots, world.positions):
            if rid in index:
                rgb = geo.state_rgb(geo.robot_rgb(index[rid]), states.get(rid))
                robots.append((rid, rgb, geo.robot_primitives(self.cell.robot_models[rid], np.asarray(q), self.cell.robot(rid).world_from_base)))
        curtains, sensors = [], []
        for sid, recent in self._recent_curtains.items():
            model = self._sensor_model(sid)
            origin = model.world_from_sensor[:3, 3].copy()
            sensors.append((sid, origin, model.to_world(geo.frustum_corners_sensor(model, 1.0))))
            before = [c for c in recent if c.stamp_ns <= t]
            cur = before[-1] if before else (recent[0] if recent else None)
            if cur is None:
                continue
            surf = geo.curtain_surface(model, cur.ranges_m, cur.owners, floor_z_m=self.cell.static.floor_z_m)
            rgb = geo.curtain_vertex_colors(surf, list(cur.robots), index, states)
            curtains.append((sid, model.to_world(surf.vertices_sensor), surf.triangles, rgb))
        return StopScene(
            incident_id=inc.incident_id, robot=inc.robot, sensor=inc.sensor, t_ns=t,
            focus_world=self.cell.robot(inc.robot).world_from_base[:3, 3].copy(), robots=robots, curtains=curtains, sensors=sensors,
            hits_world=np.asarray(inc.hit_points_world, dtype=np.float64), hit_rgb=geo.robot_rgb(index.get(inc.robot, 0)),
            actors=self._shapes_at(t), boxes=[(np.asarray(b.center_xyz_m), np.asarray(b.size_m)) for b in self.cell.static.boxes],
            floor_m=tuple(self.cell.doc.cell.size_m))

    def _sensor_model(self, sensor_id: str) -> SensorModel:
        model = self._sensor_models.get(sensor_id)
        if model is None:
            model = self._sensor_models[sensor_id] = SensorModel.from_config(self.cell.sensor(sensor_id))
        return model

    def _shapes_at(self, t_ns: int) -> list[Shape]:
        """The actors' shapes at t_ns: moved linearly between the two world snapshots that bracket
        it (the simulator publishes at up to 100 Hz and skips ticks under load: a thrown object
        flies 4-12 cm between two snapshots), else those of the nearest snapshot."""
        if not self._worlds:
            return []
        before = max((w for w in self._worlds if w.sim_time_ns <= t_ns), key=lambda w: w.sim_time_ns, default=None)
        after = min((w for w in self._worlds if w.sim_time_ns > t_ns), key=lambda w: w.sim_time_ns, default=None)
        if before is None or after is None:
            return list(min(self._worlds, key=lambda w: abs(w.sim_time_ns - t_ns)).shapes)
        a, b = list(before.shapes), list(after.shapes)
        if [(x.owner, x.kind) for x in a] != [(x.owner, x.kind) for x in b]:  # an actor came or went
            return a if t_ns - before.sim_time_ns <= after.sim_time_ns - t_ns else b
        f = (t_ns - before.sim_time_ns) / (after.sim_time_ns - before.sim_time_ns)
        out = []
        for x, y in zip(a, b):
            pose = np.array(x.world_from_shape if f < 0.5 else y.world_from_shape, dtype=np.float64)  # the nearer attitude
            pose[:3, 3] = (1.0 - f) * x.world_from_shape[:3, 3] + f * y.world_from_shape[:3, 3]
            out.append(x.model_copy(update={"world_from_shape": pose}))
        return out

    def _attribute_pending(self, flush: bool = False) -> None:
        """Record the waiting Detections whose capture time the world snapshots have reached;
        all of them when flush, or once the Detections run WORLD_SILENCE_S ahead of the world
        snapshots (the simulator is gone: they are recorded with the nearest world there is).

        Waiting on the world stream itself, not on a Detection's age or the wall clock: under
        load the world snapshots (state priority) queue behind the Detections (real-time
        priority) for up to a second, and the observer itself, at normal priority beside the
        SCHED_FIFO services, falls seconds behind; a thrown object attributed with a snapshot
        from 60-180 ms before its frame lies 0.3-0.7 m from its own hits."""
        newest = self._worlds[-1].sim_time_ns if self._worlds else -1
        silent = bool(self._pending) and self._pending[-1][0].capture_ns - newest > WORLD_SILENCE_S * 1e9
        while self._pending:
            det, recv_ns = self._pending[0]
            if not (flush or silent or det.capture_ns <= newest):
                break
            self._pending.popleft()
            self._on_detection(det, recv_ns)

    def _on_detection(self, det: Detection, recv_ns: int) -> None:
        actor_hits = ({o: int(m.sum()) for o, m in attributed(det.points_world, self._shapes_at(det.capture_ns)).items()}
                      if det.points_world.shape[0] else {})
        self.rec.detections.setdefault(det.sensor, []).append(DetectionRecord(
            det.capture_ns, recv_ns, int(det.points_world.shape[0]), actor_hits, det.curtain_age_ns, det.healthy, det.stamp_ns))

    # ------------------------------------------------------------------ live view

    def _recent_rate(self, stamps: list[int], window_s: float = 2.0) -> float:
        if not stamps:
            return 0.0
        hi = stamps[-1]
        recent = [t for t in stamps[-400:] if hi - t <= window_s * 1e9]
        return (len(recent) - 1) / window_s if len(recent) > 1 else 0.0

    def renderable(self, title: str) -> Any:
        """A rich renderable of the cell's state right now."""
        from rich.console import Group
        from rich.table import Table

        robots = Table(title="robots", expand=True)
        for col in ("robot", "arbiter", "robot mode", "speed m/s", "cause"):
            robots.add_column(col)
        for r in self.cell.robots:
            st, cause = self.state.get(r.id, ("-", ""))
            status = self.rec.statuses.get(r.id)
            mode, speed = (status[-1][1], f"{status[-1][2]:.2f}") if status else ("-", "-")
            style = {"RUNNING": "green", "STOPPING": "yellow", "STOPPED": "red"}.get(st, "")
            robots.add_row(r.id, f"[{style}]{st}[/]" if style else st, mode, speed, cause[:70])
        sensors = Table(title="sensors", expand=True)
        for col in ("sensor", "mode", "curtains/s", "safety frames/s", "plan ms p50", "hits (2 s)", "health"):
            sensors.add_column(col)
        for s in self.cell.sensors:
            cur = self.rec.curtains.get(s.id, [])
            det = self.rec.detections.get(s.id, [])
            plan = np.median([c.plan_ns for c in cur[-120:]]) / 1e6 if cur else float("nan")
            hits = sum(d.hits for d in det[-120:] if det and det[-1].capture_ns - d.capture_ns <= 2e9)
            h = self.health.get(s.id)
            health = "-" if h is None else ("ok" if h.fault is None else f"[red]{h.fault}[/]")
            sensors.add_row(s.id, self.rec.sensor_modes.get(s.id, "dynamic"), f"{self._recent_rate([c.stamp_ns for c in cur]):.1f}",
                            f"{self._recent_rate([d.capture_ns for d in det]):.1f}", f"{plan:.2f}", str(hits), health)
        events = Table(title="events", expand=True, show_header=False)
        events.add_column("event")
        for e in list(self.events)[-8:]:
            events.add_row(e)
        return Group(f"[bold]{title}[/]", robots, sensors, events)


def attributed(points_world: np.ndarray, shapes: list[Shape]) -> dict[str, np.ndarray]:
    """Per actor: the mask of the points (K, 3) that lie within ATTRIBUTION_M of its surface
    (each point goes to its nearest actor)."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if not shapes or pts.shape[0] == 0:
        return {}
    # Only shapes whose bounding sphere comes within ATTRIBUTION_M of a point can hold it, and
    # a point that lies on an actor has its nearest shape among those: the same result as
    # measuring every point against every shape, at a fraction of the cost.
    centres = np.array([np.asarray(sh.world_from_shape)[:3, 3] for sh in shapes])
    reach = np.array([bounding_radius(sh) for sh in shapes]) + ATTRIBUTION_M
    close = np.linalg.norm(pts[:, None, :] - centres[None], axis=2) <= reach[None]  # (K, S)
    keep = np.flatnonzero(close.any(axis=0))
    rows = np.flatnonzero(close[:, keep].any(axis=1))
    if not rows.size:
        return {}
    owners, dist = nearest_owner(pts[rows], [shapes[i] for i in keep])
    owners = np.asarray(owners)
    near = dist <= ATTRIBUTION_M
    out = {}
    for o in dict.fromkeys(owners[near].tolist()):
        mask = np.zeros(pts.shape[0], dtype=bool)
        mask[rows] = near & (owners == o)
        out[o] = mask
    return out


def scenario_actor_kinds(path: str) -> dict[str, str]:
    """Actor id -> object class (human, hand, cap, paper_ball, lego_4x2) from a scenario file."""
    from pathlib import Path

    from common.tomlfile import read_toml

    return actor_kinds(read_toml(Path(path), "scenario TOML file"))


def actor_kinds(data: dict) -> dict[str, str]:
    """Actor id -> object class from a scenario's parsed TOML."""
    out = {}
    for a in data.get("actors", []):
        kind = a.get("kind")
        out[a["id"]] = {"person": "human", "reach": "hand"}.get(kind, a.get("object", kind or "other"))
    return out


def _clock(t_ns: int) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t_ns / 1e9)) + f".{int(t_ns % 1e9 / 1e6):03d}"
