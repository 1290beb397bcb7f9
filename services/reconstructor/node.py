"""The reconstructor on the node runtime: frames and joints in; clouds, the map and the static map out.

Subscribes to every sensor's ``sensor/<id>/frame`` (a bounded FIFO: a frame dropped by the
bus or the inbox leaves a gap, and the sweep it belonged to is discarded, never merged) and
every robot's joints (to cut the robots out of the static map). On each completed sweep it
publishes every sensor's refined pose as a ``SensorPoseEstimate`` on ``sensor/<id>/pose`` (STATE),
that sensor's registered ``Cloud`` on ``sensor/<id>/cloud``, the merged map on
``map`` (BULK) and the ``StaticMap`` on ``map/static`` (SNAPSHOT), and writes the map as PLY when
asked. The static map is re-published every ``republish_s`` so late-joining drivers get it,
the poses, the latest clouds and the map every ``map_republish_s``.

Not on the safety path: a bad message or a failing sweep is logged, counted and dropped, and
the node carries on. Liveliness: ``alive/reconstructor/<id>``. :class:`ReconstructorService` is
what :func:`common.runtime.run` runs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common.config import Cell
from common.runtime import Input, Liveliness, Outputs, QoS, RateLimitedLog, Service, Timer
from common.messages import Cloud, Frame, JointState, SensorPoseEstimate
from services.reconstructor.pipeline import PoseEstimate, Reconstructor, SweepResult, write_ply

log = logging.getLogger("plcsafe.reconstructor")

SERVICE = "reconstructor"
FRAME_QUEUE = 8192  # frames held per sensor between loop turns (a sweep step every ~20 frames)


@dataclass(frozen=True)
class NodeOptions:
    """How the node publishes (the pipeline's own settings come as Reconstructor kwargs)."""

    out_ply: str | None = None
    republish_s: float = 2.0  # the static map: drivers that join late need it
    map_republish_s: float = 10.0  # the clouds and merged map, for late-joining viewers (BULK may drop them)


class ReconstructorService(Service):
    """The reconstructor's declarations around :class:`Reconstructor` (one instance per process)."""

    name = SERVICE

    def __init__(self, cell: Cell, rec: Reconstructor, options: NodeOptions = NodeOptions(), *, node_id: str = "main"):
        self.cell, self.keys, self.rec, self.options, self.node_id = cell, cell.keys, rec, options, node_id
        self.seq = 0
        self.ignored = 0
        self.failed = 0
        self._next_static_ns = 0  # at start
        self._next_map_ns: int | None = None  # once there is a map
        self._warn = RateLimitedLog(log)

    def inputs(self) -> list[Input | Liveliness]:
        k = self.keys
        return [*(Input(k.frame(s.id), Frame, self._frame, depth=FRAME_QUEUE) for s in self.cell.sensors),
                *(Input(k.joints(r.id), JointState, self._joints, depth=64) for r in self.cell.robots)]

    def timers(self) -> list[Timer]:
        return [Timer(lambda t: self.publish_static(), next_ns=lambda: self._next_static_ns, name="static map"),
                Timer(lambda t: self.republish(), next_ns=lambda: self._next_map_ns, name="map")]

    def start(self, now_ns: int) -> Outputs:
        if self.rec.static_model is not None:
            self.rec.static_model.tree  # noqa: B018 - build the model's k-d tree before going live
        log.info("reconstructor %s up: sensors %s, robots %s", self.node_id, self.rec.sensors, [r.id for r in self.cell.robots])
        return []

    def advance(self, now_ns: int) -> Outputs:
        self.rec.poll(now_ns)
        return []

    def summary(self) -> str:
        return f"{self.rec.counters()}, {self.ignored} ignored, {self.failed} failed"

    # ------------------------------------------------------------------ handlers

    def _frame(self, msg: Frame, now_ns: int) -> Outputs:
        try:
            result = self.rec.add_frame(msg, now_ns)
        except Exception:  # off the safety path: one bad frame never stops the service
            self.failed += 1
            log.exception("dropped a frame of %s", msg.sensor)
            return []
        return [] if result is None else self.publish(result)

    def _joints(self, msg: JointState, now_ns: int) -> Outputs:
        model = self.cell.robot_models.get(msg.robot)
        if model is None:
            self.ignored += 1
            return []
        try:
            q = model.check_joints(msg.names, msg.position)
        except ValueError as exc:
            self._warn.warning(f"joints:{msg.robot}", now_ns, "%s: joints ignored: %s", msg.robot, exc)
            return []
        self.rec.add_joints(msg.robot, msg.stamp_ns, q)
        return []

    # ------------------------------------------------------------------ outputs

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def publish(self, result: SweepResult) -> Outputs:
        """A processed sweep: its cloud, the merged map, the static map; the PLY if asked."""
        pts, inten = self.rec.map_points()
        outs = [*self.publish_poses(), self._cloud(result), *self.publish_map(result.sweep_id, (pts, inten)), *self.publish_static()]
        if self.options.out_ply:
            try:
                write_ply(self.options.out_ply, pts, inten)
            except OSError as exc:
                log.warning("could not write %s: %s", self.options.out_ply, exc)
        return outs

    def _cloud(self, result: SweepResult):
        reg = result.registration
        return (self.keys.cloud(result.sensor), Cloud(
            stamp_ns=self.ctx.now_ns(), seq=self._next_seq(), source=result.sensor,
            points_world=result.points_world.astype(np.float32), intensities=result.intensities.astype(np.float32),
            world_from_sensor=result.world_from_sensor, fitness=reg.fitness if reg else 0.0,
            rmse_m=reg.rmse_m if reg else 0.0, sweep_id=result.sweep_id,
        ), QoS.BULK)

    def republish(self) -> Outputs:
        """Every sensor's latest cloud and the merged map again (late joiners; BULK may drop)."""
        if not self.rec.latest:
            return []
        outs = [*self.publish_poses(), *(self._cloud(r) for r in self.rec.latest.values())]
        return outs + self.publish_map(max(r.sweep_id for r in self.rec.latest.values()))

    def publish_poses(self) -> Outputs:
        """Every sensor's refined pose (STATE: the drivers judge and adopt them)."""
        return [(self.keys.pose(e.sensor), self.pose_message(e), QoS.STATE) for e in self.rec.estimates.values()]

    def pose_message(self, e: PoseEstimate) -> SensorPoseEstimate:
        return SensorPoseEstimate(
            stamp_ns=self.ctx.now_ns(), seq=self._next_seq(), sensor=e.sensor, sweep_id=e.sweep_id,
            world_from_sensor=e.world_from_sensor, calibrated_world_from_sensor=self.rec.calibrated[e.sensor],
            translation_m=e.translation_m, rotation_deg=e.rotation_deg, fitness=min(1.0, e.fitness), rmse_m=e.rmse_m,
            constraints=list(e.constraints), constraint_fitness=list(e.constraint_fitness),
        )

    def publish_map(self, sweep_id: int = -1, points: tuple[np.ndarray, np.ndarray] | None = None) -> Outputs:
        """The merged map (``points``: its points and intensities if already at hand), and when
        to send it again."""
        now = self.ctx.now_ns()
        self._next_map_ns = now + int(self.options.map_republish_s * 1e9)
        pts, inten = points if points is not None else self.rec.map_points()
        return [(self.keys.map, Cloud(
            stamp_ns=now, seq=self._next_seq(), source="map",
            points_world=pts.astype(np.float32), intensities=inten.astype(np.float32), sweep_id=sweep_id,
        ), QoS.BULK)]

    def publish_static(self) -> Outputs:
        """The static map, if it has anything yet (SNAPSHOT: the next replaces a lost one)."""
        now = self.ctx.now_ns()
        self._next_static_ns = now + int(self.options.republish_s * 1e9)
        msg = self.rec.static_map_message(now, self._next_seq())
        return [(self.keys.static_map, msg, QoS.SNAPSHOT)] if len(msg.occupied_world) else []
