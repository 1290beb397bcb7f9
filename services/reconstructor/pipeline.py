"""The reconstructor's whole pipeline as one pure object: frames and joints in, clouds out.

Per sensor: complete sweeps (``SweepAssembler``) are merged per pixel (``merge_sweep``),
taken to world through the sensor's current pose, filtered (voxel down-sampling, statistical
outlier removal) and registered to the static model (``register_to_model``); an accepted
registration refines the pose used for that sensor's next sweeps and random frames. The
registered cloud, with the robots cut out, feeds the static map (``StaticMapBuilder``).
Random-curtain returns accumulate in a rolling voxel map between sweeps.

The node calls this; tests and the benchmark call it directly. Never imports zenoh.
"""

from __future__ import annotations

import bisect
import logging
import time
from dataclasses import dataclass

import numpy as np

from common.config import Cell, SensorConfig
from common.messages import Frame, StaticMap
from common.sensor import SensorModel
from services.reconstructor.core import (
    Refine,
    SweepAssembler,
    VoxelAccumulator,
    frame_points_sensor,
    merge_sweep,
    points_to_world,
    transform,
)
from services.reconstructor.register import Registration, StaticModel, filter_cloud, register_to_model, remove_outliers
from services.reconstructor.staticmap import StaticMapBuilder, robot_clear

log = logging.getLogger("plcsafe.reconstructor")


def model_at_resolution(cfg: SensorConfig, rows: int, cols: int) -> SensorModel:
    """The sensor's geometry at the resolution its frames arrive in (decimated frames keep
    pixel centres consistent: c' = (c + 0.5)/f - 0.5)."""
    k = cfg.intrinsics
    if (rows, cols) == (k.height, k.width):
        return SensorModel.from_config(cfg)
    fx_s, fy_s = cols / k.width, rows / k.height
    intr = k.model_copy(update=dict(
        fx=k.fx * fx_s, fy=k.fy * fy_s, cx=(k.cx + 0.5) * fx_s - 0.5, cy=(k.cy + 0.5) * fy_s - 0.5, width=cols, height=rows,
    ))
    return SensorModel.from_config(cfg.model_copy(update=dict(intrinsics=intr)))


@dataclass(frozen=True)
class SweepResult:
    """One sensor's processed sweep."""

    sensor: str
    sweep_id: int
    points_world: np.ndarray  # (N, 3) filtered, registered
    intensities: np.ndarray  # (N,)
    registration: Registration | None
    world_from_sensor: np.ndarray  # (4, 4) the pose the cloud is in
    raw_points: int
    merge_s: float
    icp_s: float


class Reconstructor:
    """Frames and joint states in; per-sensor clouds, the merged map and the static map out."""

    def __init__(
        self,
        cell: Cell,
        *,
        refine: Refine = "centroid",
        cloud_voxel_m: float = 0.01,
        map_voxel_m: float = 0.02,
        static_voxel_m: float = 0.03,
        robot_clearance_m: float = 0.10,
        learn_sweeps: int = 2,
        min_sweeps: int = 2,
        register: bool = True,
        sweep_timeout_s: float = 5.0,
        max_missing: int = 2,
        random_voxel_m: float = 0.03,
        random_half_life_s: float = 60.0,
        joint_window_s: float = 60.0,
        static_frame: str = "calibrated",
        method: str = "auto",
    ):
        self.cell = cell
        self.refine = refine
        self.cloud_voxel_m = cloud_voxel_m
        self.map_voxel_m = map_voxel_m
        self.robot_clearance_m = robot_clearance_m
        self.register = register
        self.joint_window_s = joint_window_s
        if static_frame not in ("calibrated", "refined"):
            raise ValueError(f"static_frame must be calibrated or refined, got {static_frame!r}")
        self.static_frame = static_frame
        self.method = method
        self.sensors = [s.id for s in cell.sensors]
        self.assemblers = {s: SweepAssembler(s, timeout_s=sweep_timeout_s, max_missing=max_missing) for s in self.sensors}
        self.calibrated = {s.id: s.world_from_sensor for s in cell.sensors}
        self.poses = dict(self.calibrated)
        self.static_model = StaticModel(cell) if register else None
        self.static_map = StaticMapBuilder(static_voxel_m, learn_sweeps=learn_sweeps, min_sweeps=min_sweeps)
        self.random = VoxelAccumulator(random_voxel_m, half_life_s=random_half_life_s)
        self.latest: dict[str, SweepResult] = {}
        self.errors = 0
        self._models: dict[tuple[str, int, int], SensorModel] = {}
        self._joints: dict[str, tuple[list[int], list[np.ndarray]]] = {r.id: ([], []) for r in cell.robots}

    # ------------------------------------------------------------------ inputs

    def model(self, sensor: str, rows: int, cols: int) -> SensorModel:
        key = (sensor, rows, cols)
        m = self._models.get(key)
        if m is None:
            m = self._models[key] = model_at_resolution(self.cell.sensor(sensor), rows, cols)
        return m

    def add_joints(self, robot: str, stamp_ns: int, position: np.ndarray) -> None:
        """Record a robot's joint state (used to cut the robot out of the static map)."""
        if robot not in self._joints:
            return
        ts, qs = self._joints[robot]
        if ts and stamp_ns < ts[-1]:
            return
        ts.append(int(stamp_ns))
        qs.append(np.asarray(position, dtype=np.float64))
        cut = bisect.bisect_left(ts, stamp_ns - int(self.joint_window_s * 1e9))
        if cut:
            del ts[:cut], qs[:cut]

    def joint_samples(self, t0_ns: int, t1_ns: int, max_samples: int = 16) -> dict[str, list[np.ndarray]]:
        """Joint states of each robot seen in [t0, t1] (plus the last before t0), subsampled."""
        out = {}
        for rid, (ts, qs) in self._joints.items():
            a = max(0, bisect.bisect_left(ts, t0_ns) - 1)
            b = bisect.bisect_right(ts, t1_ns)
            sel = qs[a:b]
            if len(sel) > max_samples:
                idx = np.linspace(0, len(sel) - 1, max_samples).round().astype(int)
                sel = [sel[i] for i in idx]
            out[rid] = sel
        return out

    def poll(self, now_ns: int) -> None:
        """Time out partial sweeps."""
        for a in self.assemblers.values():
            a.poll(now_ns)

    def add_frame(self, frame: Frame, now_ns: int) -> SweepResult | None:
        """Take one frame; return the processed sweep it completes, if any. Never raises on a
        bad frame: it is logged, counted and dropped."""
        try:
            if frame.sensor not in self.assemblers:
                return None
            if frame.kind == "random":
                self._add_random(frame)
                return None
            sweep = self.assemblers[frame.sensor].add(frame, now_ns)
            if sweep is None:
                return None
            return self.process_sweep(sweep.sensor, sweep.sweep_id, sweep.frames)
        except Exception:  # degrade gracefully: one bad frame or sweep must not stop the service
            self.errors += 1
            log.exception("%s: frame %s dropped", frame.sensor, frame.frame_seq)
            return None

    def _add_random(self, frame: Frame) -> None:
        m = self.model(frame.sensor, frame.rows, frame.cols)
        pts, inten = frame_points_sensor(m, frame)
        if len(pts):
            self.random.add(points_to_world(pts, self.poses[frame.sensor]), inten, frame.capture_ns)

    # ------------------------------------------------------------------ processing

    def process_sweep(self, sensor: str, sweep_id: int, frames: tuple[Frame, ...] | list[Frame]) -> SweepResult:
        """Merge, back-project, filter, register and record one complete sweep."""
        m = self.model(sensor, frames[0].rows, frames[0].cols)
        t0 = time.perf_counter()
        merged = merge_sweep(m, frames, refine=self.refine)
        initial = self.poses[sensor]
        pts = points_to_world(merged.points_sensor, initial)
        merge_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        voxelised, vi = filter_cloud(pts, merged.intensity, voxel_m=self.cloud_voxel_m, nb_neighbors=0)
        fp, fi = remove_outliers(voxelised, vi)
        reg = None
        pose = initial
        if self.register and self.static_model is not None:
            reg = register_to_model(sensor, voxelised, initial, self.static_model, method=self.method)
            if reg.accepted:
                pose = reg.world_from_sensor
                fp = transform(fp, reg.correction)
                self.poses[sensor] = pose
        icp_s = time.perf_counter() - t1
        result = SweepResult(sensor, sweep_id, fp, fi, reg, pose, len(pts), merge_s, icp_s)
        self.latest[sensor] = result
        # The drivers compute their hit points through the calibrated pose of the cell file, so
        # the static map is built in that frame (whatever error the calibration has, the map
        # shares it and still lines up with the drivers' points); static_frame="refined" uses
        # the registered pose instead, for drivers that adopt the refined poses.
        if self.static_frame == "calibrated" and pose is not self.calibrated[sensor]:
            back = self.calibrated[sensor] @ np.linalg.inv(pose)
            static_pts = transform(fp, back)
        else:
            static_pts = fp
        # robots are cut out where they really are: in the registered cloud
        clear = robot_clear(self.cell, fp, self.joint_samples(frames[0].capture_ns, frames[-1].capture_ns), self.robot_clearance_m)
        self.static_map.add_sweep(sensor, sweep_id, static_pts[clear])
        if reg is not None:
            log.info(
                "%s: sweep %d: %d points, merge %.3f s, registration %.3f s, fitness %.3f, rmse %.4f m, refinement %.4f m / %.3f deg%s",
                sensor, sweep_id, len(fp), merge_s, icp_s, reg.fitness, reg.rmse_m, reg.translation_m, reg.rotation_deg,
                "" if reg.accepted else f" (rejected: {reg.reason})",
            )
        return result

    # ------------------------------------------------------------------ outputs

    def map_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The merged map: every sensor's latest registered sweep plus the random-curtain
        returns, voxel down-sampled: (N, 3), (N,)."""
        pts = [r.points_world for r in self.latest.values()]
        inten = [r.intensities for r in self.latest.values()]
        rp, ri = self.random.points()
        pts.append(rp)
        inten.append(ri)
        allp = np.concatenate(pts) if pts else np.zeros((0, 3))
        alli = np.concatenate(inten) if inten else np.zeros(0)
        if len(allp) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        return filter_cloud(allp, alli, voxel_m=self.map_voxel_m, nb_neighbors=0)

    def static_map_message(self, stamp_ns: int, seq: int) -> StaticMap:
        return self.static_map.message(stamp_ns, seq)

    def counters(self) -> dict:
        """Sweep and frame counters per sensor (completed, discarded by reason, ignored)."""
        return {
            s: {"completed": a.completed, "merged_with_missing": a.merged_with_missing, "discarded": dict(a.discarded), "ignored": dict(a.ignored)}
            for s, a in self.assemblers.items()
        } | {"errors": self.errors}


def write_ply(path: str, points: np.ndarray, intensities: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY with x, y, z (float32) and intensity (float32)."""
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    inten = np.zeros(len(pts), dtype="<f4") if intensities is None else np.asarray(intensities, dtype="<f4")
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = pts[:, 0], pts[:, 1], pts[:, 2], inten
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment plcsafe reconstructor map (world frame, m)\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
    import os

    os.replace(tmp, path)
