"""The cell as Rerun entities: ``CellView`` takes decoded messages and logs what
``deploy.view.geometry`` makes of them, decimated so that the view never falls behind the cell.

Entities (world frame z up, metres; the timeline ``stamp`` is the messages' own wall clock):

- ``world/static/{floor,boxes}`` the cell's static geometry; ``world/map`` and
  ``world/clouds/<sensor>`` the reconstructor's clouds; ``world/static_map`` its voxels
- ``world/robots/<robot>/{cylinders,spheres,boxes}`` collision geometry at the joint states,
  in the robot's colour, red while the arbiter holds it stopped
- ``world/sensors/<sensor>`` the PLC's pose; ``.../camera`` its pinhole (the frustum);
  ``.../curtain`` the lit surface of the robots' columns in the sensor frame, coloured by
  owner, red while stopped; ``.../fallback`` where the fallback columns' sheet meets the floor
- ``world/hits/<sensor>`` the hits of the latest Detection, coloured by the robot they map to;
  ``world/incidents/<robot>`` the hits that tripped the latest stop of a robot
- ``world/actors`` the simulator's ground-truth actors (simulated cells only)
- ``state/<robot>`` the arbiter state as a level (0 running, 1 stopping, 2 stopped);
  ``events`` stops, resumes, intrusions and sensor faults as a text log
- ``metrics/plan_ms/<sensor>``, ``metrics/curtain_hz/<sensor>``, ``metrics/frame_hz/<sensor>``
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.config import Cell
from common.messages import (
    ArbiterState,
    Cloud,
    Detection,
    Health,
    Incident,
    IntrusionEvent,
    JointState,
    SafetyCurtain,
    StaticMap,
    WorldState,
)
from common.sensor import SensorModel
from deploy.view import geometry as geo

TIMELINE = "stamp"
# How far a hit may lie from a robot's geometry and still be drawn as that robot's: the margin
# of the sensor's latest curtain (what the planner grew the hulls by) plus this slack for half
# a curtain thickness and the hull filling the arm's concavities; HIT_REACH_M before any curtain.
HIT_SLACK_M = 0.25
HIT_REACH_M = 1.0
CAMERA_PLANE_M = 0.4  # where the frustum's image plane is drawn, m from the sensor
HIT_RADIUS_M = 0.05  # drawn larger than they are, so that a single hit shows from across the cell
CURTAIN_ALPHA = 110  # of 255: the curtain surfaces are translucent, so the robots show through


def blueprint(cell: Cell) -> rrb.Blueprint:
    """The first screen: the cell in 3D (seen from its open long side) beside the arbiter states,
    the planners' latency, the curtain and frame rates and the event log."""
    sx, sy = cell.doc.cell.size_m
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="cell", origin="world", eye_controls=rrb.EyeControls3D(
                position=[sx / 2, -0.45 * sy, 0.9 * max(sx, sy)], look_target=[sx / 2, 0.5 * sy, 0.5], eye_up=[0, 0, 1])),
            rrb.Vertical(
                rrb.TimeSeriesView(name="arbiter state (0 running, 1 stopping, 2 stopped)", origin="state"),
                rrb.TimeSeriesView(name="planner latency, ms", origin="metrics/plan_ms"),
                rrb.TimeSeriesView(name="curtains/s", origin="metrics/curtain_hz"),
                rrb.TimeSeriesView(name="frames/s", origin="metrics/frame_hz"),
                rrb.TextLogView(name="events", origin="events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _stamp(rec: rr.RecordingStream, t_ns: int) -> None:
    rec.set_time(TIMELINE, timestamp=np.datetime64(int(t_ns), "ns"))


@dataclass
class _Gate:
    """Lets one message through per period (by the messages' stamps)."""

    period_ns: int
    last_ns: dict[str, int] = field(default_factory=dict)

    def open(self, key: str, t_ns: int) -> bool:
        last = self.last_ns.get(key)
        if last is not None and 0 <= t_ns - last < self.period_ns:
            return False
        self.last_ns[key] = t_ns
        return True


class CellView:
    """Logs one cell's messages to a Rerun recording stream. Geometry and drawing run on the
    caller's thread (the view's loop), never in a Zenoh callback."""

    def __init__(self, cell: Cell, rec: rr.RecordingStream, *, max_rate_hz: float = 15.0):
        self.cell, self.rec = cell, rec
        self.models = cell.robot_models
        self.robot_index = {r.id: i for i, r in enumerate(cell.robots)}
        self.bases = {r.id: r.world_from_base for r in cell.robots}
        self.sensors = {s.id: SensorModel.from_config(s) for s in cell.sensors}
        self.gate = _Gate(int(1e9 / max_rate_hz))
        self.states: dict[str, str] = {}
        self.joints: dict[str, np.ndarray] = {}
        self._joint_stamp: dict[str, int] = {}
        self._curtains: dict[str, SafetyCurtain] = {}
        self._had_hits: dict[str, bool] = {}
        self._curtain_rate = {s: geo.SeqRate() for s in self.sensors}
        self._frame_rate = {s: geo.SeqRate() for s in self.sensors}
        self._faults: dict[str, str | None] = {}
        self.logged = 0  # messages that produced a log call (the rest were decimated)

    # ------------------------------------------------------------------ static

    def log_static(self) -> None:
        """The cell frame, floor, static boxes, sensor poses and pinholes (static data)."""
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        sx, sy = self.cell.doc.cell.size_m
        z = self.cell.static.floor_z_m
        rec.log("world/static/floor", rr.LineStrips3D([[[0, 0, z], [sx, 0, z], [sx, sy, z], [0, sy, z], [0, 0, z]]],
                                                      colors=[(120, 120, 120)], radii=0.01), static=True)
        boxes = self.cell.static.boxes
        if boxes:
            rec.log("world/static/boxes", rr.Boxes3D(
                centers=[b.center_xyz_m for b in boxes], sizes=[b.size_m for b in boxes],
                quaternions=[rr.Quaternion(xyzw=q) for q in geo.quats_xyzw(np.array([b.world_from_box[:3, :3] for b in boxes]))],
                colors=[(170, 150, 120, 90)], fill_mode="solid", labels=[b.id for b in boxes], show_labels=False), static=True)
        for sid, s in self.sensors.items():
            wfs = s.world_from_sensor
            rec.log(f"world/sensors/{sid}", rr.Transform3D(translation=wfs[:3, 3], mat3x3=wfs[:3, :3]), static=True)
            rec.log(f"world/sensors/{sid}/camera", rr.Pinhole(
                focal_length=[s.fx, s.fy], principal_point=[s.cx, s.cy], width=s.width, height=s.height,
                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=CAMERA_PLANE_M), static=True)

    # ------------------------------------------------------------------ messages

    def on_message(self, msg: Any) -> bool:
        """Log what one message shows (or nothing, when decimated); True when something was logged."""
        handler = _HANDLERS.get(type(msg))
        done = bool(handler and handler(self, msg))
        self.logged += done
        return done

    def _joints(self, msg: JointState) -> bool:
        if msg.robot not in self.models or msg.stamp_ns < self._joint_stamp.get(msg.robot, -1):
            return False
        self.joints[msg.robot] = np.asarray(msg.position, dtype=np.float64)
        self._joint_stamp[msg.robot] = msg.stamp_ns
        if not self.gate.open(f"joints/{msg.robot}", msg.stamp_ns):
            return False
        _stamp(self.rec, msg.stamp_ns)
        self._log_robot(msg.robot)
        return True

    def _log_robot(self, robot: str) -> None:
        q = self.joints.get(robot)
        if q is None:
            return
        prims = geo.robot_primitives(self.models[robot], q, self.bases[robot])
        rgb = geo.state_rgb(geo.robot_rgb(self.robot_index[robot]), self.states.get(robot))
        base = f"world/robots/{robot}"
        if len(prims.cylinder_radii_m):
            self.rec.log(f"{base}/cylinders", rr.Cylinders3D(
                lengths=prims.cylinder_lengths_m, radii=prims.cylinder_radii_m, centers=prims.cylinder_centers_world,
                quaternions=[rr.Quaternion(xyzw=q) for q in prims.cylinder_quats_xyzw], colors=[rgb], fill_mode="solid"))
        if len(prims.sphere_radii_m):
            self.rec.log(f"{base}/spheres", rr.Ellipsoids3D(
                radii=prims.sphere_radii_m, centers=prims.sphere_centers_world, colors=[rgb], fill_mode="solid"))
        if len(prims.box_half_sizes_m):
            self.rec.log(f"{base}/boxes", rr.Boxes3D(
                half_sizes=prims.box_half_sizes_m, centers=prims.box_centers_world,
                quaternions=[rr.Quaternion(xyzw=q) for q in prims.box_quats_xyzw], colors=[rgb], fill_mode="solid"))

    def _curtain(self, msg: SafetyCurtain) -> bool:
        sensor = self.sensors.get(msg.sensor)
        if sensor is None or msg.ranges_m.shape != (sensor.width,):
            return False
        self._curtains[msg.sensor] = msg
        rate = self._curtain_rate[msg.sensor].add(msg.stamp_ns, msg.seq)
        if not self.gate.open(f"curtain/{msg.sensor}", msg.stamp_ns):
            return False
        _stamp(self.rec, msg.stamp_ns)
        self._log_curtain(msg)
        self.rec.log(f"metrics/plan_ms/{msg.sensor}", rr.Scalars(msg.plan_ns / 1e6))
        if rate is not None:
            self.rec.log(f"metrics/curtain_hz/{msg.sensor}", rr.Scalars(round(rate, 1)))
        return True

    def _log_curtain(self, msg: SafetyCurtain) -> None:
        surface = geo.curtain_surface(self.sensors[msg.sensor], msg.ranges_m, msg.owners, floor_z_m=self.cell.static.floor_z_m)
        colors = geo.curtain_vertex_colors(surface, list(msg.robots), self.robot_index, self.states)
        # the robots' columns as a translucent surface; the fallback's (no owner) only where its
        # sheet meets the floor, or its tall planes would hide the cell
        owned = surface.triangles[surface.vertex_owners[surface.triangles[:, 0]] >= 0] if len(surface.triangles) else surface.triangles
        path = f"world/sensors/{msg.sensor}/curtain"
        if len(owned):
            self.rec.log(path, rr.Mesh3D(vertex_positions=surface.vertices_sensor, triangle_indices=owned,
                                         vertex_colors=colors, albedo_factor=[255, 255, 255, CURTAIN_ALPHA]))
        else:  # no robot's columns (the planner has no joints yet, or flagged every robot)
            self.rec.log(path, rr.Clear(recursive=False))
        feet = surface.vertices_sensor[1::2][surface.owners < 0]
        self.rec.log(f"world/sensors/{msg.sensor}/fallback", rr.Points3D(feet, colors=[geo.UNOWNED_RGB], radii=0.01))

    def _detection(self, msg: Detection) -> bool:
        if msg.sensor not in self.sensors:
            return False
        rate = self._frame_rate[msg.sensor].add(msg.capture_ns, msg.frame_seq)
        hits = msg.points_world.shape[0] > 0
        logged = False
        # every frame with hits is drawn (they are what the view is for); an empty one only to
        # clear the last hits, and for the frame rate at the decimated rate
        if hits or self._had_hits.get(msg.sensor, False):
            _stamp(self.rec, msg.capture_ns)
            self._log_hits(msg)
            logged = True
        self._had_hits[msg.sensor] = hits
        if rate is not None and self.gate.open(f"frames/{msg.sensor}", msg.capture_ns):
            _stamp(self.rec, msg.capture_ns)
            self.rec.log(f"metrics/frame_hz/{msg.sensor}", rr.Scalars(round(rate, 1)))
            logged = True
        return logged

    def _log_hits(self, msg: Detection) -> None:
        # the robots this sensor guards, as the arbiter; as far out as the curtain they drew
        names = [r for r in msg.robots if r in self.models]
        curtain = self._curtains.get(msg.sensor)
        reach = curtain.margin_m + HIT_SLACK_M if curtain is not None else HIT_REACH_M
        mapped = geo.map_hits(msg.points_world, {r: self.models[r] for r in names}, self.joints, self.bases, reach)
        palette = np.array([geo.robot_rgb(self.robot_index[r]) for r in names] + [geo.UNOWNED_RGB], dtype=np.uint8)
        colors = palette[np.where(mapped >= 0, mapped, len(names))]
        labels = [names[m] if m >= 0 else "no robot near" for m in mapped]
        self.rec.log(f"world/hits/{msg.sensor}", rr.Points3D(msg.points_world, colors=colors, radii=HIT_RADIUS_M, labels=labels,
                                                            show_labels=False))

    def _state(self, msg: ArbiterState) -> bool:
        _stamp(self.rec, msg.stamp_ns)
        for robot, state, cause in zip(msg.robots, msg.states, msg.causes):
            old = self.states.get(robot)
            self.states[robot] = state
            if robot not in self.robot_index:
                continue
            self._log_robot_state(robot)
            if old is not None and old != state:
                level = "INFO" if state == "RUNNING" else "WARN"
                self.rec.log("events", rr.TextLog(f"{robot} {old} -> {state}" + (f": {cause}" if cause else ""), level=level))
                self._log_robot(robot)  # recoloured at once, not at the next decimated joint state
                for sid, curtain in self._curtains.items():
                    if robot in curtain.robots:
                        self._log_curtain(curtain)
        return True

    def _log_robot_state(self, robot: str) -> None:
        level = geo.STATE_LEVEL.get(self.states.get(robot, "STOPPED"), 2.0)
        self.rec.log(f"state/{robot}", rr.Scalars(level))

    def _incident(self, msg: Incident) -> bool:
        _stamp(self.rec, msg.permit_withdrawn_ns or msg.stamp_ns)
        event = "stopped" if msg.robot_stopped_ns else "STOP"
        self.rec.log("events", rr.TextLog(f"{event} {msg.robot}: {msg.cause} ({msg.sensor}) {msg.detail}".strip(), level="ERROR"))
        if msg.hit_points_world.shape[0]:
            rgb = geo.robot_rgb(self.robot_index.get(msg.robot, 0))
            self.rec.log(f"world/incidents/{msg.robot}", rr.Points3D(msg.hit_points_world, colors=[rgb], radii=1.5 * HIT_RADIUS_M))
        return True

    def _intrusion(self, msg: IntrusionEvent) -> bool:
        _stamp(self.rec, msg.intrusion_ns)
        self.rec.log("events", rr.TextLog(f"ground truth: {msg.actor} entered the zone of {msg.robot}", level="DEBUG"))
        return True

    def _health(self, msg: Health) -> bool:
        if self._faults.get(msg.sensor, "unseen") == msg.fault:
            return False
        self._faults[msg.sensor] = msg.fault
        _stamp(self.rec, msg.stamp_ns)
        self.rec.log("events", rr.TextLog(f"{msg.sensor}: " + (f"fault: {msg.fault}" if msg.fault else "healthy"),
                                          level="ERROR" if msg.fault else "INFO"))
        return True

    def _cloud(self, msg: Cloud) -> bool:
        path = "world/map" if msg.source == "map" else f"world/clouds/{msg.source}"
        if not self.gate.open(path, msg.stamp_ns):
            return False
        _stamp(self.rec, msg.stamp_ns)
        grey = np.clip(60 + 195 * np.asarray(msg.intensities, dtype=np.float64), 0, 255).astype(np.uint8)
        self.rec.log(path, rr.Points3D(msg.points_world, colors=np.stack([grey] * 3, axis=1), radii=0.01))
        return True

    def _static_map(self, msg: StaticMap) -> bool:
        _stamp(self.rec, msg.stamp_ns)
        self.rec.log("world/static_map", rr.Points3D(msg.occupied_world, colors=[(90, 90, 160)], radii=msg.voxel_m / 2))
        return True

    def _world(self, msg: WorldState) -> bool:
        if not msg.shapes and not self.gate.last_ns.get("actors"):
            return False
        if not self.gate.open("actors", msg.sim_time_ns):
            return False
        _stamp(self.rec, msg.sim_time_ns)
        spheres = [s for s in msg.shapes if s.kind == "sphere"]
        rods = [s for s in msg.shapes if s.kind in ("capsule", "cylinder")]
        boxes = [s for s in msg.shapes if s.kind == "box"]
        color = (200, 60, 200)

        def quats(shapes):
            return [rr.Quaternion(xyzw=q) for q in geo.quats_xyzw(np.array([np.asarray(s.world_from_shape)[:3, :3] for s in shapes]).reshape(-1, 3, 3))]

        def centres(shapes):
            return np.array([np.asarray(s.world_from_shape)[:3, 3] for s in shapes]).reshape(-1, 3)

        self.rec.log("world/actors/spheres", rr.Ellipsoids3D(radii=[s.size_m[0] for s in spheres], centers=centres(spheres),
                                                              colors=[color], fill_mode="solid", labels=[s.owner for s in spheres]))
        # a capsule or cylinder of length L is centred on its origin; a Rerun capsule starts at its translation
        starts = [np.asarray(s.world_from_shape)[:3, 3] - np.asarray(s.world_from_shape)[:3, 2] * s.size_m[1] / 2 for s in rods]
        self.rec.log("world/actors/rods", rr.Capsules3D(lengths=[s.size_m[1] for s in rods], radii=[s.size_m[0] for s in rods],
                                                        translations=np.array(starts).reshape(-1, 3), quaternions=quats(rods),
                                                        colors=[color], fill_mode="solid", labels=[s.owner for s in rods]))
        self.rec.log("world/actors/boxes", rr.Boxes3D(sizes=[s.size_m for s in boxes], centers=centres(boxes), quaternions=quats(boxes),
                                                      colors=[color], fill_mode="solid", labels=[s.owner for s in boxes]))
        return True


_HANDLERS = {
    JointState: CellView._joints,
    SafetyCurtain: CellView._curtain,
    Detection: CellView._detection,
    ArbiterState: CellView._state,
    Incident: CellView._incident,
    IntrusionEvent: CellView._intrusion,
    Health: CellView._health,
    Cloud: CellView._cloud,
    StaticMap: CellView._static_map,
    WorldState: CellView._world,
}
