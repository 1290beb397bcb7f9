"""The reconstructor's whole pipeline as one pure object: frames and joints in, clouds out.

Per sensor: complete sweeps (``SweepAssembler``) are merged per pixel (``merge_sweep``),
taken to world through the sensor's current pose, filtered (voxel down-sampling, statistical
outlier removal) and registered to the static model (``register_to_model``) and to every other sensor's latest
sweep where the two overlap (``pairwise.register_pair``); the constraints combine into each
sensor's refined pose (``pairwise.combine``), used for its next sweeps and random frames and
published as a ``SensorPoseEstimate``. The registered cloud, with the robots cut out, feeds the
static map (``StaticMapBuilder``).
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
from common.pose import pose_delta
from services.reconstructor.pairwise import ModelConstraint, PairRegistration, combine, model_information, register_pair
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


def swept_inside(model: SensorModel, points_sensor: np.ndarray, frames: tuple[Frame, ...] | list[Frame]) -> np.ndarray:
    """(K,) bool: the merged point lies at least the slab's half-thickness inside the sweep's
    first and last curtain depths. A surface nearer an end is lit by part of its slab profile
    only, and the centroid of a cut profile is pulled inwards: such points lay 1-3 cm below the
    floor where two testbed sensors' sweeps overlap (their far ends), and tilted a pairwise
    registration by 0.4 deg."""
    dz = model.column_dirs_xz[:, 1]
    ends = [float(np.nanmedian(np.asarray(f.ranges_m, dtype=np.float64) * dz)) for f in (frames[0], frames[-1])]
    lo, hi = min(ends), max(ends)
    z = points_sensor[:, 2]
    half = 0.5 * model.thickness_m(z)
    return (z - half >= lo) & (z + half <= hi)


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
    icp_s: float  # filtering, registration to the model and to the overlapping sensors, combination
    pairs_s: float = 0.0  # of which the pairwise registrations


@dataclass(frozen=True)
class PoseEstimate:
    """A sensor's refined pose (what ``SensorPoseEstimate`` carries)."""

    sensor: str
    sweep_id: int  # the sensor's own sweep it was last refined with (-1: only through a pair so far)
    world_from_sensor: np.ndarray  # (4, 4)
    translation_m: float  # from the calibrated pose
    rotation_deg: float
    fitness: float  # the sensor's last registration to the model
    rmse_m: float
    constraints: tuple[str, ...]  # "model", "pair:<other>"
    constraint_fitness: tuple[float, ...]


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
        static_frame: str = "refined",
        method: str = "auto",
        pairwise: bool = True,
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
        self.pairwise = pairwise
        self.sensors = [s.id for s in cell.sensors]
        self.assemblers = {s: SweepAssembler(s, timeout_s=sweep_timeout_s, max_missing=max_missing) for s in self.sensors}
        self.calibrated = {s.id: s.world_from_sensor for s in cell.sensors}
        self.poses = dict(self.calibrated)
        self.static_model = StaticModel(cell) if register else None
        self.static_map = StaticMapBuilder(static_voxel_m, learn_sweeps=learn_sweeps, min_sweeps=min_sweeps)
        self.random = VoxelAccumulator(random_voxel_m, half_life_s=random_half_life_s)
        self.latest: dict[str, SweepResult] = {}
        self.estimates: dict[str, PoseEstimate] = {}  # per sensor, its refined pose
        self.pairs: dict[tuple[str, str], PairRegistration] = {}  # the last registration of each pair
        self.pair_excluded: dict[tuple[str, str], str] = {}  # accepted pairs the combination left out, and why
        self._model: dict[str, ModelConstraint] = {}  # each sensor's last accepted model registration
        self._pair_clouds: dict[str, np.ndarray] = {}  # each sensor's last sweep through its calibrated pose, robots cut out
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
        """Merge, back-project, filter, register (to the model and to the overlapping sensors)
        and record one complete sweep."""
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
        joints = self.joint_samples(frames[0].capture_ns, frames[-1].capture_ns)
        moved = np.eye(4)  # initial world -> registered world
        if self.register and self.static_model is not None:
            reg = register_to_model(sensor, voxelised, initial, self.static_model, method=self.method)
            if reg.accepted:
                moved = reg.correction
                self._model[sensor] = ModelConstraint(
                    reg.world_from_sensor @ np.linalg.inv(self.calibrated[sensor]),
                    model_information(transform(voxelised, reg.correction), self.static_model), reg.fitness)
            else:
                self._model.pop(sensor, None)  # the last one described another sweep
        # robots are cut out where they really are: in the registered cloud
        t2 = time.perf_counter()
        clear = robot_clear(self.cell, transform(fp, moved), joints, self.robot_clearance_m)
        clear_s = time.perf_counter() - t2
        pairs_s = 0.0
        if reg is not None:
            if self.pairwise:
                # the pairwise input: the sweep through the calibrated pose, robots cut out
                # (they move between two sensors' sweeps), without the surfaces at either end of
                # the sweep's depths
                inner = swept_inside(m, transform(fp, np.linalg.inv(initial)), frames)
                self._pair_clouds[sensor] = transform(fp[clear & inner], self.calibrated[sensor] @ np.linalg.inv(initial))
                t3 = time.perf_counter()
                self._register_pairs(sensor)
                pairs_s = time.perf_counter() - t3
            refined = self._combine(sensor, sweep_id, reg)
            pose = initial if refined is None else refined
            fp = transform(fp, pose @ np.linalg.inv(initial))
        icp_s = time.perf_counter() - t1 - clear_s
        result = SweepResult(sensor, sweep_id, fp, fi, reg, pose, len(pts), merge_s, icp_s, pairs_s)
        self.latest[sensor] = result
        # The drivers take their hits to world through the pose they adopted (the refined one,
        # within the cell's bound; common.pose), so the static map is built in that frame by
        # default; static_frame="calibrated" uses the cell file's pose instead, for drivers that
        # do not adopt refinements.
        if self.static_frame == "calibrated" and pose is not self.calibrated[sensor]:
            back = self.calibrated[sensor] @ np.linalg.inv(pose)
            static_pts = transform(fp, back)
        else:
            static_pts = fp
        self.static_map.add_sweep(sensor, sweep_id, static_pts[clear])
        if reg is not None:
            log.info(
                "%s: sweep %d: %d points, merge %.3f s, registration %.3f s, fitness %.3f, rmse %.4f m, refinement %.4f m / %.3f deg%s",
                sensor, sweep_id, len(fp), merge_s, icp_s, reg.fitness, reg.rmse_m, reg.translation_m, reg.rotation_deg,
                "" if reg.accepted else f" (rejected: {reg.reason})",
            )
        return result

    def _register_pairs(self, sensor: str) -> None:
        """Register the sensor's new cloud with every other sensor's latest (the source is the
        one of the smaller id, so each pair is one constraint), from the relative pose their
        model registrations give (identity where one has none)."""
        for other, cloud in self._pair_clouds.items():
            if other == sensor:
                continue
            src, tgt = sorted((sensor, other))
            ms, mt = self._model.get(src), self._model.get(tgt)
            init = np.linalg.inv(mt.correction) @ ms.correction if ms is not None and mt is not None else np.eye(4)
            pair = register_pair(src, tgt, self._pair_clouds[src], self._pair_clouds[tgt], init=init)
            self.pairs[(src, tgt)] = pair
            if pair.accepted:
                log.info("%s -> %s: pairwise registration: overlap %.0f%%, fitness %.3f, rmse %.4f m, %d points",
                         src, tgt, 100 * pair.overlap, pair.fitness, pair.rmse_m, pair.n_points)
            else:
                log.debug("%s -> %s: no pairwise constraint: %s", src, tgt, pair.reason)

    def _combine(self, sensor: str, sweep_id: int, reg: Registration | None) -> np.ndarray | None:
        """Combine the model and pairwise constraints into every reachable sensor's refined
        pose (``pairwise.combine``); update the poses and the estimates; the sensor's new pose."""
        corrections, excluded = combine(self.sensors, self._model, list(self.pairs.values()))
        for key, why in excluded.items():
            if self.pair_excluded.get(key) is None:
                log.warning("%s -> %s: pairwise registration left out: %s", *key, why)
        self.pair_excluded = excluded
        pairs = [p for k, p in self.pairs.items() if p.accepted and k not in excluded]
        for s, x in corrections.items():
            pose = x @ self.calibrated[s]
            self.poses[s] = pose
            mine = [p for p in pairs if s in (p.source, p.target)]
            cons = (["model"] if s in self._model else []) + [f"pair:{p.target if p.source == s else p.source}" for p in mine]
            fit = ([self._model[s].fitness] if s in self._model else []) + [p.fitness for p in mine]
            prev = self.estimates.get(s)
            if s == sensor and reg is not None:
                fitness, rmse = reg.fitness, reg.rmse_m
            else:
                fitness, rmse = (prev.fitness, prev.rmse_m) if prev is not None else (0.0, 0.0)
            t, r = pose_delta(pose, self.calibrated[s])
            self.estimates[s] = PoseEstimate(s, sweep_id if s == sensor else (prev.sweep_id if prev else -1), pose, t, r, fitness, rmse, tuple(cons), tuple(fit))
        return self.poses[sensor] if sensor in corrections else None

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
