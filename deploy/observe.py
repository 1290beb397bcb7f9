"""Watching a running cell from the outside: a Zenoh session that records what the services
publish (for ``deploy.report``) and keeps a live view of it (rich).

It subscribes like any tool would (``plcsafe echo`` style) and never talks back to the
services. Hits are attributed to actors with the simulator's ground truth (``sim/world``),
which only a simulated cell has; so are the instant an actor first reaches a fixed planar
curtain (the planar column's plane), and the instants its surface comes into the lit slab of
the curtain a sensor is imaging (``CurtainSlab``, ``curtain_entries``: the paper's instant,
the object entering the curtain, for planar and dynamic curtains alike).
"""

from __future__ import annotations

import bisect
import dataclasses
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
        # for the instants actors entered the curtains in force (``curtain_entries``, at exit)
        self._world_log: list[tuple[int, list[Shape]]] = []
        self._frames: dict[str, list[tuple[int, int]]] = {}  # sensor -> (capture_ns, curtain_seq)
        self._curtain_ranges: dict[str, dict[int, tuple[np.ndarray, np.ndarray, list[str]]]] = {}  # sensor -> seq -> ranges, owners, robots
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
            self.bus.close()  # first: nothing queues up while the entries are found
        start = time.monotonic()
        self.rec.curtain_entries = self.curtain_entries()
        if self.bus is not None:  # a live run; a replayed one (lockstep) reports nothing of this machine's time
            self.rec.notes.append(f"observer: the actors' entries into the curtains (ground truth) found in {time.monotonic() - start:.1f} s after the run")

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
            self.rec.world_stamps_ns.append(msg.sim_time_ns)
            if not self._world_log or msg.sim_time_ns > self._world_log[-1][0]:  # in time order (a late or repeated one is left out)
                self._world_log.append((msg.sim_time_ns, list(msg.shapes)))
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
            self._frames.setdefault(msg.sensor, []).append((msg.capture_ns, msg.curtain_seq))
            self._pending.append((msg, recv_ns))
            self._attribute_pending()
        elif isinstance(msg, SafetyCurtain):
            if self.rec.sensor_modes.get(msg.sensor) == "planar" and msg.sensor not in self._planes:
                plane = _Plane.of(self._sensor_model(msg.sensor), msg.ranges_m)
                if plane is not None:
                    self._planes[msg.sensor] = plane
            self._curtain_ranges.setdefault(msg.sensor, {})[msg.seq] = (np.asarray(msg.ranges_m), np.asarray(msg.owners), list(msg.robots))
            self.rec.curtains.setdefault(msg.sensor, []).append(
                CurtainRecord(msg.stamp_ns, msg.plan_ns, msg.feasible, msg.margin_m, list(msg.flagged_robots),
                              msg.stamp_ns - min(msg.joint_stamps_ns) if msg.joint_stamps_ns and min(msg.joint_stamps_ns) > 0 else 0))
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

    def curtain_entries(self) -> dict[str, dict[str, list[int]]]:
        """Per sensor and actor: the instants the actor's surface came into the lit slab of the
        curtain that sensor was imaging (module function ``curtain_entries``), from everything
        recorded so far. A frame's curtain is in force from its exposure's start (mid-exposure
        ``capture_ns`` minus half a frame period) to the next frame's. Per robot, the same for
        the columns the robot owns goes into ``rec.robot_curtain_entries``."""
        out: dict[str, dict[str, list[int]]] = {}
        for sensor, frames in self._frames.items():
            model = SensorModel.from_config(self.cell.sensor(sensor))
            half_ns = int(0.5 * model.frame_period_s * 1e9)
            starts = sorted((c - half_ns, seq) for c, seq in frames)
            times = [t for t, _ in self._world_log]
            curtains = self._curtain_ranges.get(sensor, {})
            slabs: dict[int, dict[str, CurtainSlab]] = {}

            def slabs_of(seq: int, curtains=curtains, slabs=slabs, model=model) -> dict[str, CurtainSlab]:
                if seq not in slabs:
                    got = curtains.get(seq)
                    if got is None or got[0].shape != (model.width,) or got[1].shape != (model.width,):
                        slabs[seq] = {}
                    else:
                        ranges, owners, robots = got
                        slabs[seq] = {"": CurtainSlab.of(model, ranges)} | {
                            "robot:" + r: CurtainSlab.of(model, ranges, owners == i) for i, r in enumerate(robots) if (owners == i).any()}
                return slabs[seq]

            found: dict[str, dict[str, list[int]]] = {}
            for actor, lo, hi in self._entry_windows():
                i, j = bisect.bisect_left(times, lo), bisect.bisect_right(times, hi)
                worlds = [(t, [sh for sh in shapes if sh.owner == actor]) for t, shapes in self._world_log[i:j]]
                for key, per_actor in curtain_entries_by(worlds, starts, slabs_of, prime=True).items():
                    for a, ts in per_actor.items():
                        found.setdefault(key, {}).setdefault(a, []).extend(ts)
            out[sensor] = found.get("", {})
            self.rec.robot_curtain_entries[sensor] = {k.removeprefix("robot:"): v for k, v in found.items() if k.startswith("robot:")}
        return out

    def _entry_windows(self) -> list[tuple[str, int, int]]:
        """``(actor, from_ns, to_ns)``: where an actor's entries into a curtain can time a trial
        (``report.curtain_trials``): from CURTAIN_LEAD_S (+ 0.5 s) before each of its ground-truth
        intrusions (zone entries, planar curtains reached) to MATCH_WINDOW_S after; overlapping
        ones merged. Searching only there keeps the search to seconds of a run's minutes."""
        from deploy.report import CURTAIN_LEAD_S, MATCH_WINDOW_S

        events = [(ev.actor, ev.intrusion_ns) for ev in self.rec.intrusions]
        events += [(a, t) for crossings in self.rec.plane_crossings.values() for a, t in crossings.items()]
        out: list[tuple[str, int, int]] = []
        for actor, t in sorted(events):
            lo, hi = t - int((CURTAIN_LEAD_S + 0.5) * 1e9), t + int(MATCH_WINDOW_S * 1e9)
            if out and out[-1][0] == actor and lo <= out[-1][2]:
                out[-1] = (actor, out[-1][1], max(out[-1][2], hi))
            else:
                out.append((actor, lo, hi))
        return out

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
        return interpolated_shapes(before.sim_time_ns, before.shapes, after.sim_time_ns, after.shapes, t_ns)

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
        masks = attributed(det.points_world, self._shapes_at(det.capture_ns)) if det.points_world.shape[0] else {}
        owners = np.asarray(det.owners)
        robots = {o: sorted({det.robots[i] for i in np.unique(owners[m]) if 0 <= i < len(det.robots)}) for o, m in masks.items()
                  } if owners.shape[0] == det.points_world.shape[0] else {}
        self.rec.detections.setdefault(det.sensor, []).append(DetectionRecord(
            det.capture_ns, recv_ns, int(det.points_world.shape[0]), {o: int(m.sum()) for o, m in masks.items()}, det.curtain_age_ns,
            det.healthy, det.stamp_ns, robots))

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


def interpolated_shapes(t0_ns: int, shapes0: list[Shape], t1_ns: int, shapes1: list[Shape], t_ns: int) -> list[Shape]:
    """The shapes at t_ns between two snapshots (t0_ns <= t_ns <= t1_ns): positions moved
    linearly, each attitude that of the nearer snapshot; the nearer snapshot's shapes as they are
    when an actor came or went between them."""
    a, b = list(shapes0), list(shapes1)
    if [(x.owner, x.kind) for x in a] != [(x.owner, x.kind) for x in b] or t1_ns <= t0_ns:
        return a if t_ns - t0_ns <= t1_ns - t_ns else b
    f = (t_ns - t0_ns) / (t1_ns - t0_ns)
    out = []
    for x, y in zip(a, b):
        pose = np.array(x.world_from_shape if f < 0.5 else y.world_from_shape, dtype=np.float64)  # the nearer attitude
        pose[:3, 3] = (1.0 - f) * x.world_from_shape[:3, 3] + f * y.world_from_shape[:3, 3]
        out.append(x.model_copy(update={"world_from_shape": pose}))
    return out


# --------------------------------------------------------------------------- the paper's instant
#
# The paper times its latency from the object entering the curtain. Ground truth for it: the
# first instant an actor's surface is inside the lit slab of the curtain the sensor was imaging
# then, one definition for planar and dynamic curtains (``CurtainSlab``). Geometry only: the
# laser's shadows and the camera's occlusions, which decide whether the sensor *sees* the
# object, are the latency's business, not the instant's.

SURFACE_SPACING_M = 0.01  # surface samples this far apart (small shapes: hands, thrown objects)
SURFACE_MAX_POINTS = 1000  # ... or fewer, further apart, on a large shape (a person's torso: ~4 cm)
ENTRY_REFINE_NS = 200_000  # an entry is bisected between two world snapshots down to this


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    return np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / step)) + 1))


_SURFACE_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def surface_samples_local(kind: str, size_m: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points covering the surface of a shape in its own frame (the conventions of
    ``common.shapes``) and their (N, 3) outward unit normals; SURFACE_SPACING_M apart or as far
    as SURFACE_MAX_POINTS allows, edges and corners included. Cached per kind and size."""
    key = (kind, tuple(float(v) for v in size_m))
    got = _SURFACE_CACHE.get(key)
    if got is not None:
        return got
    r, length, _ = key[1]
    if kind == "sphere":
        area = 4 * math.pi * r * r
    elif kind in ("capsule", "cylinder"):
        area = 2 * math.pi * r * length + (4 * math.pi * r * r if kind == "capsule" else 2 * math.pi * r * r)
    else:
        a, b, c = key[1]
        area = 2 * (a * b + b * c + a * c)
    step = max(SURFACE_SPACING_M, math.sqrt(area / SURFACE_MAX_POINTS))
    if kind == "sphere":
        normals = _fibonacci_sphere(max(32, int(area / step**2)))
        pts = r * normals
    elif kind in ("capsule", "cylinder"):
        half = length / 2.0
        ang = np.linspace(0.0, 2 * math.pi, max(8, int(math.ceil(2 * math.pi * r / step))), endpoint=False)
        zz = _grid(-half, half, step)
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
        side_n = np.tile(ring, (zz.size, 1))
        side = r * side_n + np.repeat(zz, ang.size)[:, None] * [0.0, 0.0, 1.0]
        if kind == "capsule":
            ball = _fibonacci_sphere(max(32, int(4 * math.pi * r * r / step**2)))
            top, bottom = ball[ball[:, 2] >= 0], ball[ball[:, 2] < 0]
            ends_n = np.concatenate([top, bottom])
            ends = np.concatenate([r * top + [0, 0, half], r * bottom - [0, 0, half]])
        else:
            disk = np.concatenate([np.zeros((1, 2))] + [
                rr * np.stack([np.cos(t), np.sin(t)], 1) for rr in _grid(0.0, r, step)[1:]
                for t in [np.linspace(0, 2 * math.pi, max(8, int(2 * math.pi * rr / step)), endpoint=False)]])
            ends = np.concatenate([np.c_[disk, np.full(len(disk), half)], np.c_[disk, np.full(len(disk), -half)]])
            ends_n = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(disk), 1)), np.tile([0.0, 0.0, -1.0], (len(disk), 1))])
        pts, normals = np.concatenate([side, ends]), np.concatenate([side_n, ends_n])
    else:  # box: a grid on each face
        half_e = np.asarray(key[1]) / 2.0
        faces, face_n = [], []
        for axis in range(3):
            u, v = [k for k in range(3) if k != axis]
            gu, gv = np.meshgrid(_grid(-half_e[u], half_e[u], step), _grid(-half_e[v], half_e[v], step), indexing="ij")
            for sign in (-1.0, 1.0):
                f = np.zeros((gu.size, 3))
                f[:, u], f[:, v], f[:, axis] = gu.ravel(), gv.ravel(), sign * half_e[axis]
                faces.append(f)
                n = np.zeros((gu.size, 3))
                n[:, axis] = sign
                face_n.append(n)
        pts, normals = np.concatenate(faces), np.concatenate(face_n)
    pts, normals = np.ascontiguousarray(pts, dtype=np.float64), np.ascontiguousarray(normals, dtype=np.float64)
    pts.setflags(write=False)
    normals.setflags(write=False)
    _SURFACE_CACHE[key] = (pts, normals)
    return pts, normals


def surface_samples(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points covering the shape's surface and their outward normals (world)."""
    pose = np.asarray(shape.world_from_shape, dtype=np.float64)
    pts, normals = surface_samples_local(shape.kind, tuple(shape.size_m))
    return pts @ pose[:3, :3].T + pose[:3, 3], normals @ pose[:3, :3].T


@dataclass(frozen=True, eq=False)
class CurtainSlab:
    """The lit slab of one curtain as a sensor images it: in each column c whose control point
    the laser reaches, the depths ``z_c +- thickness(z_c)/2`` (``SensorModel.thickness_m``, as
    the simulated device lights them) along every camera row. Between two columns the centre
    depth is interpolated, as the galvo sweeps the sheet continuously."""

    model: SensorModel
    depth_m: np.ndarray  # (W,) centre depth per column, NaN where the laser is off
    run: np.ndarray  # (W,) id of the contiguous run of lit columns each column belongs to
    near_m: float  # the slab's depth extent over every lit column
    far_m: float
    near_col_m: np.ndarray = dataclasses.field(repr=False)  # (W,) the slab's near and far depth per column (NaN unlit)
    far_col_m: np.ndarray = dataclasses.field(repr=False)

    @classmethod
    def of(cls, model: SensorModel, ranges_m: np.ndarray, columns: np.ndarray | None = None) -> "CurtainSlab":
        """The slab of a curtain of (W,) ranges (NaN = laser off) on a sensor of that width; of
        its columns where the (W,) bool mask columns is set only, when given (a robot's own)."""
        ranges = np.asarray(ranges_m, dtype=np.float64)
        if ranges.shape != (model.width,):
            raise ValueError(f"ranges_m must have shape ({model.width},), got {ranges.shape}")
        lit = np.isfinite(ranges) & model.in_laser_fov(np.nan_to_num(ranges, nan=1.0))
        if columns is not None:
            lit &= np.asarray(columns, dtype=bool)
        depth = np.where(lit, model.depth_m(np.nan_to_num(ranges, nan=1.0)), np.nan)
        half = 0.5 * model.thickness_m(depth)
        run = np.cumsum(~lit)
        near = float(np.nanmin(depth - half)) if lit.any() else math.inf
        far = float(np.nanmax(depth + half)) if lit.any() else -math.inf
        return cls(model, depth, run, near, far, depth - half, depth + half)

    def contains_points(self, points_world: np.ndarray, normals_world: np.ndarray | None = None) -> bool:
        """Whether the surface of a convex body, sampled by the (N, 3) points, reaches into the
        slab: a sample inside it, or samples on both sides of its centre sheet within one run of
        lit columns (the surface, connected, then crosses the sheet there). With the samples'
        outward normals (N, 3), only the part of the surface that faces both the laser and the
        camera counts: the rest lies in the body's own shadow, or out of the camera's sight, and
        no sensor could see it however far into the slab it reaches."""
        return self.holds(image_samples(self.model, points_world, normals_world))

    def holds(self, samples: tuple[np.ndarray, np.ndarray]) -> bool:
        """``contains_points`` on samples already projected by ``image_samples``."""
        u, z = samples
        if not u.size or self.near_m > self.far_m:
            return False
        m = self.model
        i0 = np.minimum(np.floor(u).astype(np.intp), m.width - 2)
        f = u - i0
        zc = (1.0 - f) * self.depth_m[i0] + f * self.depth_m[i0 + 1]
        lit = np.isfinite(zc)
        if not lit.any():
            return False
        d = z[lit] - zc[lit]
        if np.any(np.abs(d) < 0.5 * m.thickness_m(zc[lit])):
            return True
        run = self.run[i0[lit]]
        return bool(np.intersect1d(run[d < 0], run[d > 0]).size)

    def reaches(self, shape: Shape) -> bool:
        """Whether the shape's bounding sphere can reach the slab (a cheap test first): it overlaps
        the slab's depth extent over the columns the sphere spans (over every column when the
        sphere reaches the camera's plane)."""
        x, _, z = self.model.to_sensor(np.asarray(shape.world_from_shape, dtype=np.float64)[:3, 3][None])[0]
        r = bounding_radius(shape)
        if z + r < self.near_m or z - r > self.far_m:
            return False
        if z - r <= 1e-3:
            return True
        m = self.model
        lo = int(max(0.0, math.floor(m.fx * min((x - r) / (z - r), (x - r) / (z + r)) + m.cx)))
        hi = int(min(m.width - 1.0, math.ceil(m.fx * max((x + r) / (z - r), (x + r) / (z + r)) + m.cx)))
        if lo > hi:
            return False
        near, far = self.near_col_m[lo:hi + 1], self.far_col_m[lo:hi + 1]
        lit = np.isfinite(near)
        return bool(lit.any() and np.min(near[lit]) <= z + r and np.max(far[lit]) >= z - r)

    def contains(self, shape: Shape, *, hidden_too: bool = False) -> bool:
        """Whether the shape's surface that faces the laser and the camera reaches into the slab
        (any of its surface with hidden_too; see ``contains_points``)."""
        if not self.reaches(shape):
            return False
        pts, normals = surface_samples(shape)
        return self.contains_points(pts, None if hidden_too else normals)


def image_samples(model: SensorModel, points_world: np.ndarray, normals_world: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples (N, 3) in the camera's image: ``(u, z)``, the column coordinate (clipped
    to 0..W-1) and depth of those inside the image (and, with normals, facing both the laser
    and the camera; see ``CurtainSlab.contains_points``)."""
    m = model
    p = m.to_sensor(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))
    if normals_world is not None:
        n = np.asarray(normals_world, dtype=np.float64).reshape(-1, 3) @ m.world_from_sensor[:3, :3]
        laser = np.array([m.baseline_m, 0.0, 0.0])
        p = p[(np.einsum("ij,ij->i", n, -p) > 0) & (np.einsum("ij,ij->i", n, laser - p) > 0)]
    p = p[p[:, 2] > 1e-6]
    z = p[:, 2]
    u = m.fx * p[:, 0] / z + m.cx
    v = m.fy * p[:, 1] / z + m.cy
    seen = (u >= -0.5) & (u <= m.width - 0.5) & (v >= -0.5) & (v <= m.height - 0.5)
    return np.clip(u[seen], 0.0, m.width - 1.0), z[seen]


def curtain_entries(worlds: list[tuple[int, list[Shape]]], frames: list[tuple[int, int]], slab_of, *,
                    hidden_too: bool = False) -> dict[str, list[int]]:
    """Per actor: every instant (ns) its surface came into the lit slab of the curtain in force
    (first one first), from world snapshots ``(t_ns, shapes)`` in time order.

    The curtain in force at t is that of the latest frame started at or before t (``frames``:
    ``(start_ns, curtain_seq)`` in time order); ``slab_of(curtain_seq)`` gives its CurtainSlab or
    None (no curtain: nothing is lit). An entry between two snapshots is bisected on the shapes
    moved between them, to ENTRY_REFINE_NS. Only the surface facing the laser and the camera
    counts (``CurtainSlab.contains``) unless hidden_too."""
    def slabs_of(seq: int) -> dict[str, CurtainSlab]:
        slab = slab_of(seq)
        return {} if slab is None else {"": slab}

    return curtain_entries_by(worlds, frames, slabs_of, hidden_too=hidden_too).get("", {})


def curtain_entries_by(worlds: list[tuple[int, list[Shape]]], frames: list[tuple[int, int]], slabs_of, *,
                       hidden_too: bool = False, prime: bool = False) -> dict[str, dict[str, list[int]]]:
    """``curtain_entries`` for several slabs of each curtain at once (its whole lit slab, each
    robot's columns): ``slabs_of(curtain_seq)`` gives ``{key: CurtainSlab}``; returns
    ``{key: {actor: [instants]}}``. Each shape is projected into the image once per instant.
    With prime, what is inside at the first snapshot is not an entry (it may have come in
    before it: a window of a longer run)."""
    starts = [s for s, _ in frames]
    empty: dict[str, CurtainSlab] = {}

    def inside(t_ns: int, shapes: list[Shape]) -> set[tuple[str, str]]:
        k = bisect.bisect_right(starts, t_ns) - 1
        slabs = slabs_of(frames[k][1]) if k >= 0 else empty
        found = set()
        for sh in shapes:
            near = [(key, slab) for key, slab in slabs.items() if slab.reaches(sh)]
            if not near:
                continue
            pts, normals = surface_samples(sh)
            samples = image_samples(near[0][1].model, pts, None if hidden_too else normals)
            found |= {(key, sh.owner) for key, slab in near if slab.holds(samples)}
        return found

    out: dict[str, dict[str, list[int]]] = {}
    prev_t, prev_shapes, prev_in = None, [], set()
    for n, (t_ns, shapes) in enumerate(worlds):
        now_in = inside(t_ns, shapes) if shapes else set()
        for key, actor in (now_in - prev_in) if not (prime and n == 0) else ():
            lo, hi = prev_t, t_ns
            if lo is not None and any(sh.owner == actor for sh in prev_shapes):
                while hi - lo > ENTRY_REFINE_NS:
                    mid = (lo + hi) // 2
                    mid_shapes = [sh for sh in interpolated_shapes(prev_t, prev_shapes, t_ns, shapes, mid) if sh.owner == actor]
                    if (key, actor) in inside(mid, mid_shapes):
                        hi = mid
                    else:
                        lo = mid
            out.setdefault(key, {}).setdefault(actor, []).append(hi)
        prev_t, prev_shapes, prev_in = t_ns, shapes, now_in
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
