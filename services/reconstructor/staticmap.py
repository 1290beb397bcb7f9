"""The static-scene model fed back to the drivers: voxel occupancy of what never moves.

The drivers discount a safety-frame return that lies within a voxel (plus the slab's
half-thickness) of an occupied voxel (``services.plc_driver.detect.static_mask_from_map``),
so the safety curtain's foot on a table or the floor stops lighting up without hand-made
masks. Because a voxel in this map makes the drivers blind there, what goes in is guarded:

- **Robots are cut out.** Voxels within ``robot_clearance_m`` of any robot's geometry at any
  joint state seen during the sweep (``RobotModel.distance_to_surface``) are never static;
  the robots move during sweeps and their returns must stay detections.
- **Learn, then freeze.** A sensor's candidate set is learned from its first
  ``learn_sweeps`` complete sweeps: voxels seen in at least ``min_sweeps`` of them. After
  that no voxel is ever added (a person standing still through later sweeps must not become
  scenery); restarting the reconstructor re-learns (commission it on an empty cell).
- **Kept only while still seen.** A learned voxel stays active only while it was seen in at
  least one of the sensor's last ``history`` sweeps, so a removed table stops masking.

Pure numpy, never imports zenoh.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from common.config import Cell
from common.messages import StaticMap
from services.reconstructor.core import voxel_centres, voxel_keys


def robot_clear(
    cell: Cell,
    points_world: np.ndarray,
    joint_samples: dict[str, list[np.ndarray]],
    clearance_m: float,
) -> np.ndarray:
    """(N,) bool: the point is farther than clearance_m from every robot at every sampled
    joint state. A robot with no joint sample is treated as able to be anywhere in its reach
    (a sphere around its base of the arm's length + clearance)."""
    keep = np.ones(len(points_world), dtype=bool)
    for r in cell.robots:
        model = cell.robot_models[r.id]
        base = r.world_from_base
        reach = float(np.max(np.linalg.norm(model.collision_points_in_world(np.zeros(len(model.joint_names)), np.eye(4)), axis=1)))
        d_base = np.linalg.norm(points_world - base[:3, 3], axis=1)
        near = np.flatnonzero(keep & (d_base < reach + clearance_m + 0.05))
        if not len(near):
            continue
        samples = joint_samples.get(r.id) or []
        if not samples:
            keep[near] = False
            continue
        for q in samples:
            d = model.distance_to_surface(points_world[near], q, base)
            bad = d < clearance_m
            keep[near[bad]] = False
            near = near[~bad]
            if not len(near):
                break
    return keep


@dataclass
class _SensorHistory:
    learned: np.ndarray | None = None  # sorted voxel keys, None while learning
    learning: list[np.ndarray] = field(default_factory=list)
    recent: deque = field(default_factory=deque)
    sweeps: list[int] = field(default_factory=list)


class StaticMapBuilder:
    """Per-sensor learned and recent voxel sets, combined into one StaticMap."""

    def __init__(self, voxel_m: float = 0.03, *, learn_sweeps: int = 2, min_sweeps: int = 2, history: int = 3):
        if not 1 <= min_sweeps <= learn_sweeps:
            raise ValueError(f"need 1 <= min_sweeps ({min_sweeps}) <= learn_sweeps ({learn_sweeps})")
        self.voxel_m = voxel_m
        self.learn_sweeps = learn_sweeps
        self.min_sweeps = min_sweeps
        self.history = history
        self._sensors: dict[str, _SensorHistory] = {}

    def add_sweep(self, sensor: str, sweep_id: int, points_world: np.ndarray) -> None:
        """Record a sensor's registered sweep cloud (robots already cut out)."""
        keys = np.unique(voxel_keys(np.asarray(points_world, dtype=np.float64), self.voxel_m)) if len(points_world) else np.zeros(0, np.int64)
        h = self._sensors.setdefault(sensor, _SensorHistory(recent=deque(maxlen=self.history)))
        h.recent.append(keys)
        h.sweeps = (h.sweeps + [sweep_id])[-self.history :]
        if h.learned is None:
            h.learning.append(keys)
            if len(h.learning) >= self.learn_sweeps:
                allk = np.concatenate(h.learning)
                uniq, counts = np.unique(allk, return_counts=True)
                h.learned = uniq[counts >= self.min_sweeps]
                h.learning = []

    def learned(self, sensor: str) -> bool:
        h = self._sensors.get(sensor)
        return h is not None and h.learned is not None

    def occupied_keys(self) -> np.ndarray:
        """Active voxels over all sensors: learned and seen in one of the recent sweeps."""
        out = []
        for h in self._sensors.values():
            if h.learned is None or not h.recent:
                continue
            recent = np.unique(np.concatenate(list(h.recent)))
            out.append(h.learned[np.isin(h.learned, recent, assume_unique=True)])
        return np.unique(np.concatenate(out)) if out else np.zeros(0, dtype=np.int64)

    def message(self, stamp_ns: int, seq: int) -> StaticMap:
        """The StaticMap to publish now."""
        keys = self.occupied_keys()
        sweeps = sorted({s for h in self._sensors.values() for s in h.sweeps})
        return StaticMap(
            stamp_ns=stamp_ns,
            seq=seq,
            voxel_m=self.voxel_m,
            occupied_world=voxel_centres(keys, self.voxel_m).astype(np.float32),
            source_sweeps=sweeps,
        )
