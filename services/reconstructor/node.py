"""The reconstructor's Zenoh node: frames and joints in; clouds, the map and the static map out.

Subscribes to every sensor's ``sensor/<id>/frame`` (a bounded FIFO: a frame dropped by the
bus or the inbox leaves a gap, and the sweep it belonged to is discarded, never merged) and
every robot's joints (to cut the robots out of the static map). On each completed sweep it
publishes that sensor's registered ``Cloud`` on ``sensor/<id>/cloud``, the merged map on
``map`` (BULK) and the ``StaticMap`` on ``map/static`` (STATE), and writes the map as PLY when
asked. The static map is re-published every ``republish_s`` so late-joining drivers get it,
the latest clouds and the map every ``map_republish_s``.

Not on the safety path: a bad message or a failing sweep is logged, counted and dropped, and
the node carries on. Liveliness: ``alive/reconstructor/<id>``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from common.bus import BULK, STATE, Bus, Shutdown, ZenohOptions, now_ns
from common.config import Cell
from common.messages import Cloud, Frame, JointState
from services.reconstructor.pipeline import Reconstructor, SweepResult, write_ply

log = logging.getLogger("plcsafe.reconstructor")

SERVICE = "reconstructor"
FRAME_QUEUE = 8192  # frames held per sensor between loop turns (a sweep step every ~20 frames)


@dataclass(frozen=True)
class NodeOptions:
    """How the node publishes (the pipeline's own settings come as Reconstructor kwargs)."""

    out_ply: str | None = None
    republish_s: float = 2.0  # the static map: drivers that join late need it
    map_republish_s: float = 10.0  # the clouds and merged map, for late-joining viewers (BULK may drop them)
    period_s: float = 0.2


class ReconstructorNode:
    """Adapter between the bus and :class:`Reconstructor` (one instance per process)."""

    def __init__(self, cell: Cell, bus: Bus, rec: Reconstructor, options: NodeOptions):
        self.cell, self.bus, self.rec, self.options = cell, bus, rec, options
        keys = cell.keys
        self.frame_subs = {bus.subscribe(keys.frame(s.id), depth=FRAME_QUEUE).name: s.id for s in cell.sensors}
        self.joint_subs = {bus.subscribe(keys.joints(r.id), depth=64).name: r.id for r in cell.robots}
        self.cloud_pubs = {s.id: bus.publisher(keys.cloud(s.id), BULK) for s in cell.sensors}
        self.map_pub = bus.publisher(keys.map, BULK)
        self.static_pub = bus.publisher(keys.static_map, STATE)
        self.seq = 0
        self.ignored = 0
        self._last_static = 0.0
        self._last_map = time.monotonic()
        self._last_warn = 0.0

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def step(self, timeout_s: float) -> None:
        """One turn of the loop: drain the inbox, process, publish."""
        for item in self.bus.poll(timeout_s):
            if item.message is None:
                continue  # decode errors are counted and logged by the bus
            msg = item.message
            try:
                if isinstance(msg, Frame) and item.sub.name in self.frame_subs:
                    result = self.rec.add_frame(msg, now_ns())
                    if result is not None:
                        self.publish(result)
                elif isinstance(msg, JointState) and item.sub.name in self.joint_subs:
                    self._joints(msg)
                else:
                    self.ignored += 1
            except Exception:  # never let one message stop the service
                log.exception("dropped a %s on %s", type(msg).__name__, item.key)
        self.rec.poll(now_ns())
        if time.monotonic() - self._last_static >= self.options.republish_s:
            self.publish_static()
        if self.rec.latest and time.monotonic() - self._last_map >= self.options.map_republish_s:
            self.republish()

    def _joints(self, msg: JointState) -> None:
        model = self.cell.robot_models.get(msg.robot)
        if model is None:
            self.ignored += 1
            return
        try:
            q = model.check_joints(msg.names, msg.position)
        except ValueError as exc:
            t = time.monotonic()
            if t - self._last_warn > 5.0:
                self._last_warn = t
                log.warning("%s: joints ignored: %s", msg.robot, exc)
            return
        self.rec.add_joints(msg.robot, msg.stamp_ns, q)

    def publish(self, result: SweepResult) -> None:
        """Publish a processed sweep: its cloud, the merged map, the static map, the PLY."""
        self._put_cloud(result)
        pts, inten = self.publish_map(result.sweep_id)
        self.publish_static()
        if self.options.out_ply:
            try:
                write_ply(self.options.out_ply, pts, inten)
            except OSError as exc:
                log.warning("could not write %s: %s", self.options.out_ply, exc)

    def _put_cloud(self, result: SweepResult) -> None:
        reg = result.registration
        self.cloud_pubs[result.sensor].put(Cloud(
            stamp_ns=now_ns(), seq=self._next_seq(), source=result.sensor,
            points_world=result.points_world.astype(np.float32), intensities=result.intensities.astype(np.float32),
            world_from_sensor=result.world_from_sensor, fitness=reg.fitness if reg else 0.0,
            rmse_m=reg.rmse_m if reg else 0.0, sweep_id=result.sweep_id,
        ))

    def republish(self) -> None:
        """Every sensor's latest cloud and the merged map again (late joiners; BULK may drop)."""
        for result in self.rec.latest.values():
            self._put_cloud(result)
        self.publish_map(max(r.sweep_id for r in self.rec.latest.values()))

    def publish_map(self, sweep_id: int = -1) -> tuple[np.ndarray, np.ndarray]:
        """Publish the merged map; returns its points and intensities."""
        self._last_map = time.monotonic()
        pts, inten = self.rec.map_points()
        self.map_pub.put(Cloud(
            stamp_ns=now_ns(), seq=self._next_seq(), source="map",
            points_world=pts.astype(np.float32), intensities=inten.astype(np.float32), sweep_id=sweep_id,
        ))
        return pts, inten

    def publish_static(self) -> None:
        self._last_static = time.monotonic()
        msg = self.rec.static_map_message(now_ns(), self._next_seq())
        if len(msg.occupied_world):
            self.static_pub.put(msg)


def run(cell: Cell, opts: ZenohOptions, node_id: str, shutdown: Shutdown, options: NodeOptions, **pipeline_kwargs: object) -> int:
    """Run the reconstructor until shutdown; returns the exit code."""
    rec = Reconstructor(cell, **pipeline_kwargs)  # type: ignore[arg-type]
    if rec.static_model is not None:
        rec.static_model.tree  # noqa: B018 - build the model's k-d tree before going live
    with Bus(opts, cell.keys, SERVICE, node_id, shutdown=shutdown) as bus:
        node = ReconstructorNode(cell, bus, rec, options)
        log.info("reconstructor %s up: sensors %s, robots %s", node_id, rec.sensors, [r.id for r in cell.robots])
        while not shutdown.is_set():
            node.step(options.period_s)
        log.info("reconstructor %s down: %s", node_id, rec.counters())
    return 0
