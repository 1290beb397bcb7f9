"""The curtain planner's pure core: joint states in, one safety curtain per sensor frame out.

Per frame (DESIGN section 4, the paper's Section IV-B), for each guarded robot with valid,
fresh joints: predict its pose at the expected capture instant (latency compensation), run
forward kinematics (Pinocchio) to the samples on its collision primitives, move them to the
sensor frame, drop y, take the 2D convex hull, grow it by the robot's protective margin
(``common.safety``) and cast every camera column's ray against it exactly (compiled, kernels.py). Each
column takes the nearest entry over all robots (its owner); columns that meet no hull take
the configured fallback. The galvo stage (galvo.py) then only ever pulls control points
towards the sensor until the mirror can follow them.

A robot whose joints are missing, stale, invalid (NaN, out of limits, unknown names) or whose
grown hull contains the sensor gets no hull and is listed in ``flagged``: the arbiter stops
it. Nothing here ever reuses an old pose.

Everything that can be built once (sensor model, robot models, fallback ranges, column
angles) is built in the constructor; ``plan`` allocates only its per-frame arrays. Never
imports zenoh.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import numpy as np

from common.config import Cell
from common.messages import Permit, SafetyCurtain
from common.robot import JOINT_LIMIT_TOLERANCE_RAD, JointError, RobotModel
from common.safety import MarginBreakdown, ResponseTimes, protective_margin, response_times
from common.sensor import SensorModel
from common.kinematics import Chain, extreme_point_index
from services.curtain_planner.kernels import PREDICT_OK, beam_angles, plan_curtain, predict_joints

__all__ = [
    "Fallback",
    "JointSample",
    "GuardedRobot",
    "PlannerOptions",
    "CurtainPlan",
    "CurtainPlanner",
    "static_fallback_ranges",
    "cell_floor_ranges",
    "planners_for",
    "to_float32_conservative",
    "curtain_message",
]

Fallback = Literal["off", "fixed", "floor"]
# A held robot's zone is swept in shells only once its fastest point moves slower than this
# (m/s, the planner's own bound from the joints): a Permit can never take the protective
# curtain from a robot that moves.
ZONE_CHECK_REST_MPS = 0.02


@dataclass(frozen=True)
class JointSample:
    """A robot's joint state as the core needs it (from a JointState message)."""

    names: tuple[str, ...]
    position_rad: np.ndarray  # (n,)
    velocity_rad_s: np.ndarray  # (n,)
    stamp_ns: int


@dataclass(frozen=True, eq=False)
class GuardedRobot:
    """One robot a sensor guards: its model, base pose and response times (built once)."""

    robot_id: str
    model: RobotModel
    world_from_base: np.ndarray  # (4, 4)
    times: ResponseTimes


@dataclass(frozen=True)
class PlannerOptions:
    """How the planner behaves beyond the cell's safety section."""

    fallback: Fallback = "floor"
    fallback_range_m: float = 3.0  # for fallback = "fixed"
    joint_timeout_s: float = 0.1
    capture_lead_s: float = 0.0  # target capture = now + this
    human_speed_mps: float = 1.6
    intrusion_allowance_m: float = 0.0
    position_uncertainty_m: float = 0.02
    fixed_margin_m: float | None = None  # None = computed margin
    galvo: bool = True
    flag_unlit: bool = False  # flag a robot when some of its columns lie outside the laser fan
    zone_check_shells: int = 0  # safety.zone_check_shells: shells per held robot's zone check, 0 = none
    turns: int = 1  # the sensor's safety slots per turn of one curtain (SensorConfig.turns): interleaved, its guards

    @classmethod
    def from_cell(cls, cell: Cell, frame_period_s: float, **overrides: object) -> "PlannerOptions":
        """Options from a cell's safety section; the capture lead is planning + transport +
        half a frame (the mid-exposure of the next frame)."""
        s = cell.safety
        base = dict(
            joint_timeout_s=s.joint_timeout_s,
            capture_lead_s=s.planning_s + s.transport_s + 0.5 * frame_period_s,
            human_speed_mps=s.human_speed_mps,
            intrusion_allowance_m=s.intrusion_allowance_m,
            position_uncertainty_m=s.position_uncertainty_m,
            fixed_margin_m=s.fixed_margin_m if s.margin_mode == "fixed" else None,
            zone_check_shells=s.zone_check_shells,
        )
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]


@dataclass
class CurtainPlan:
    """One planned curtain and how it was made."""

    ranges_m: np.ndarray  # (W,) float64, NaN = laser off
    owners: np.ndarray  # (W,) int16, index into robots, -1 none
    robots: tuple[str, ...]
    joint_stamps_ns: list[int]  # per robot, the stamp of the sample used; 0 when flagged on input
    margins: list[MarginBreakdown | None]  # per robot, None when flagged before the margin
    feasible: bool
    target_capture_ns: int
    flagged: dict[str, str]  # robot -> reason
    plan_ns: int
    raw_ranges_m: np.ndarray  # (W,) before the galvo stage
    hulls_xz: list[np.ndarray | None] = field(default_factory=list)  # per robot, ccw vertices
    points_xz: list[np.ndarray | None] = field(default_factory=list)  # per robot, every collision point in x-z
    unlit_columns: int = 0
    shells: list[int] = field(default_factory=list)  # per robot: -1 protective, k shell k of its zone check; empty = no zone check
    reported_margin_m: float | None = None  # set when the imaged curtain lies farther out than the hulls' margin (planar)

    @property
    def margin_m(self) -> float:
        """The largest margin any hull was grown by (0 when no robot was planned), or how far out
        the imaged curtain really lies when that is more (fixed planar curtains)."""
        if self.reported_margin_m is not None:
            return self.reported_margin_m
        return max((m.total_m for m in self.margins if m is not None), default=0.0)

    @property
    def flagged_robots(self) -> list[str]:
        return [r for r in self.robots if r in self.flagged]


def static_fallback_ranges(sensor: SensorModel, floor_z_m: float, boxes: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Range (W,) along each column ray (in the sensor's x-z plane) to the floor or the nearest
    static box, NaN where neither lies within max_range_m.

    ``boxes``: (world_from_box (4, 4), size_m (3,)) per box."""
    origin = sensor.world_from_sensor[:3, 3]
    rot = sensor.world_from_sensor[:3, :3]
    dirs = sensor.column_dirs_xz[:, 0:1] * rot[:, 0] + sensor.column_dirs_xz[:, 1:2] * rot[:, 2]  # (W, 3) world
    best = np.full(sensor.width, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = (floor_z_m - origin[2]) / dirs[:, 2]
    best = np.where(t_floor > 0, t_floor, best)
    for world_from_box, size in boxes:
        box_rot, box_t = world_from_box[:3, :3], world_from_box[:3, 3]
        o = box_rot.T @ (origin - box_t)
        d = dirs @ box_rot  # rows: box_rot.T @ dir
        half = 0.5 * np.asarray(size, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / d
            t2 = (half - o) / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_near <= t_far) & (t_near > 0)
        best = np.where(hit & (t_near < best), t_near, best)
    return np.where(best <= sensor.max_range_m, best, np.nan)


def cell_floor_ranges(cell: Cell, sensor: SensorModel) -> np.ndarray:
    """:func:`static_fallback_ranges` of the cell's floor and boxes, seen from the sensor's pose."""
    return static_fallback_ranges(sensor, cell.static.floor_z_m, [(b.world_from_box, np.asarray(b.size_m)) for b in cell.static.boxes])


class CurtainPlanner:
    """Plans the safety curtain of one sensor. Build once (that compiles, or loads, the kernels),
    call :meth:`plan` per frame. Holds per-frame scratch buffers: one thread plans with it."""

    def __init__(self, sensor: SensorModel, robots: Sequence[GuardedRobot], options: PlannerOptions, *, floor_ranges_m: np.ndarray | None = None):
        self.robots = tuple(robots)
        self.robot_ids = tuple(r.robot_id for r in self.robots)
        self.options = options
        self._dirs = np.ascontiguousarray(sensor.column_dirs_xz)
        self._angles = np.arctan2(self._dirs[:, 0], self._dirs[:, 1])
        self._set_frame(sensor)
        # One compiled chain per robot model (renamed copies of one URDF share it).
        chains: dict[int, Chain] = {}
        for r in self.robots:
            if id(r.model.pin_model) not in chains:
                chains[id(r.model.pin_model)] = Chain.from_model(r.model, extreme_point_index(r.model))
        self._chains = [chains[id(r.model.pin_model)] for r in self.robots]
        self._max_extreme = max((len(c.extreme) for c in self._chains), default=0)
        w = sensor.width
        if options.fallback == "off":
            fallback = np.full(w, np.nan)
        elif options.fallback == "fixed":
            fallback = np.full(w, min(options.fallback_range_m, sensor.max_range_m))
        else:
            if floor_ranges_m is None:
                floor_ranges_m = static_fallback_ranges(sensor, 0.0, [])
            fallback = np.asarray(floor_ranges_m, dtype=np.float64)
            if fallback.shape != (w,):
                raise ValueError(f"floor_ranges_m must have shape ({w},), got {fallback.shape}")
        self._set_fallback(fallback)
        # per-frame scratch the kernels fill (never handed out)
        self._points = np.zeros((len(self.robots), self._max_extreme, 2))
        self._hull_buf = np.empty((len(self.robots), self._max_extreme + 1, 2))
        # the zone check: per held robot, its position in the cycle of shells (set_held)
        n = options.zone_check_shells
        cycle = [*range(n), -1] if n else []
        while cycle and math.gcd(len(cycle), options.turns) != 1:
            cycle.append(-1)  # coprime with the turns: a curtain imaged on every n-th tick still shows every shell
        self._shell_cycle = tuple(cycle)
        self._held: dict[str, int] = {}
        self._warm_up()

    def on_permit(self, robot_id: str, permit: Permit) -> None:
        """The Permit on robot_id's key: held unless it allows that very robot to run
        (:meth:`set_held`; the planner node and the lockstep hand every permit here)."""
        self.set_held(robot_id, not permit.allowed or permit.robot != robot_id)

    def set_held(self, robot_id: str, held: bool) -> None:
        """The arbiter holds the robot (its latest Permit is not allowed) or lets it run. While
        it is held and ``zone_check_shells`` > 0, each plan grows its hull by the margin of the
        next shell (:meth:`_shell_margin_m`), then by the whole margin again: frame by
        frame the curtain sweeps its protective zone, so that a hand that crossed the curtain
        and holds behind it comes back as hits, and the arbiter resumes the robot only once
        every shell was imaged clear. Only while the robot is at rest by its own joints
        (``ZONE_CHECK_REST_MPS``): a robot still stopping, or one that moves (whatever a Permit
        said), keeps its protective curtain. A Permit the planner missed leaves the protective
        curtain in place: the arbiter then sees no shells and keeps the robot held (the
        planner's view of the permits can delay a resume, never cause one)."""
        if robot_id not in self.robot_ids or not self._shell_cycle:
            return
        if held:
            self._held.setdefault(robot_id, 0)
        else:
            self._held.pop(robot_id, None)

    def _set_frame(self, sensor: SensorModel) -> None:
        self.sensor = sensor
        sfw = sensor.sensor_from_world
        self._rot_xz_t = np.ascontiguousarray(sfw[[0, 2], :3].T)  # world point @ this + trans = (x, z)
        self._trans_xz = sfw[[0, 2], 3].copy()

    def _set_fallback(self, fallback: np.ndarray) -> None:
        fallback.setflags(write=False)
        self.fallback_ranges_m = fallback  # (W,) range of a column that meets no hull
        theta = np.empty(self.sensor.width)  # and its beam angle, for the galvo stage
        beam_angles(fallback, self._dirs, self.sensor.baseline_m, theta)
        theta.setflags(write=False)
        self._fallback_theta = theta

    def adopt_pose(self, world_from_sensor: np.ndarray, floor_ranges_m: np.ndarray | None = None) -> None:
        """Plan from now on for the sensor at this pose (a refined one, within the cell's bound
        of the cell file's: ``common.pose``): the robots' hulls are taken into the sensor's frame
        through it; with ``fallback = "floor"``, ``floor_ranges_m`` (W,) is the floor fallback
        seen from there (``static_fallback_ranges``)."""
        self._set_frame(self.sensor.with_pose(world_from_sensor))
        if self.options.fallback == "floor" and floor_ranges_m is not None:
            fallback = np.array(floor_ranges_m, dtype=np.float64)
            if fallback.shape != (self.sensor.width,):
                raise ValueError(f"floor_ranges_m must have shape ({self.sensor.width},), got {fallback.shape}")
            self._set_fallback(fallback)

    def _warm_up(self) -> None:
        """Plan once with every robot at rest at its zero pose, so that the compiled kernels are
        built (or loaded from numba's disk cache) for exactly the argument types of every later
        frame now, not during the first frames: the planner is at full speed once it exists."""
        now = time.time_ns()
        joints = {}
        for r in self.robots:
            q = r.model.zero_q()
            joints[r.robot_id] = JointSample(r.model.joint_names, q, np.zeros_like(q), now)
        self.plan(joints, now)
        self._velocity_index: dict[tuple[str, tuple[str, ...]], np.ndarray] = {}

    @classmethod
    def from_cell(cls, cell: Cell, sensor_id: str, *, robot: str | None = None, **option_overrides: object) -> "CurtainPlanner":
        """The planner of one of a cell's sensors, for the robots it guards (in cell order), or
        with ``robot`` for that one alone (the curtain of its turn on an interleaved sensor:
        :func:`planners_for`).

        Each robot's margin counts the period of *its* safety frames,
        ``SensorConfig.robot_frame_period_s``: on an interleaved sensor a robot's curtain is
        imaged on every n-th safety slot (n guarded robots), so the motion between its frames
        lasts n times as long, and its debounce window is ceil(K / n) + 1 of its frames
        (``common.safety.debounce_window_frames``: the same K camera frames); the capture lead
        stays half the camera's frame (the curtain is planned for the next frame, whoever's)."""
        cfg = cell.sensor(sensor_id)
        if robot is not None and robot not in cfg.guards:
            raise ValueError(f"sensor {sensor_id} does not guard {robot!r}; it guards {list(cfg.guards)}")
        sensor = SensorModel.from_config(cfg)
        models = cell.robot_models
        robots = [
            GuardedRobot(r.id, models[r.id], r.world_from_base, response_times(cell, r.id, cfg.robot_frame_period_s, cfg.turns))
            for r in cell.robots
            if r.id in cfg.guards and (robot is None or r.id == robot)
        ]
        options = PlannerOptions.from_cell(cell, sensor.frame_period_s, **{"turns": cfg.turns, **option_overrides})
        return cls(sensor, robots, options, floor_ranges_m=cell_floor_ranges(cell, sensor))

    # ------------------------------------------------------------------ inputs

    def _velocity_in_model_order(self, robot: GuardedRobot, names: tuple[str, ...], velocity: np.ndarray) -> np.ndarray:
        if names == robot.model.joint_names:
            return velocity
        key = (robot.robot_id, names)
        index = self._velocity_index.get(key)
        if index is None:
            where = {n: i for i, n in enumerate(names)}
            index = np.array([where[n] for n in robot.model.joint_names], dtype=np.intp)
            self._velocity_index[key] = index
        return velocity[index]

    def _predict(self, robot: GuardedRobot, sample: JointSample | str | None, now_ns: int, target_ns: int) -> tuple[np.ndarray, np.ndarray] | str:
        """(q at the target capture instant, qdot) or the reason the input is unusable."""
        if sample is None:
            return "no joint state received"
        if isinstance(sample, str):  # the adapter's reason, e.g. a malformed message
            return sample
        timeout_ns = int(self.options.joint_timeout_s * 1e9)
        age_ns = now_ns - sample.stamp_ns
        if age_ns > timeout_ns:
            return f"joints stale: {age_ns / 1e6:.1f} ms old (timeout {timeout_ns / 1e6:.0f} ms)"
        if age_ns < -timeout_ns:
            return f"joints stamped {-age_ns / 1e6:.1f} ms in the future"
        model = robot.model
        dt_s = (target_ns - sample.stamp_ns) * 1e-9
        if sample.names == model.joint_names:  # the usual case: checked and predicted compiled
            # copies: a message's arrays are read-only, a type the compiled code would compile anew for
            position = np.array(sample.position_rad, dtype=np.float64)
            velocity = np.array(sample.velocity_rad_s, dtype=np.float64)
            if position.shape == velocity.shape == model.lower_rad.shape:
                q_target = np.empty(len(position))
                if predict_joints(position, velocity, model.lower_rad, model.upper_rad, JOINT_LIMIT_TOLERANCE_RAD, dt_s, q_target) == PREDICT_OK:
                    return q_target, velocity
        # otherwise (names in another order, or a bad value): the model says exactly what is wrong
        try:
            q = model.check_joints(sample.names, sample.position_rad)
        except JointError as exc:
            return f"joints invalid: {exc}"
        velocity = np.asarray(sample.velocity_rad_s, dtype=np.float64)
        if velocity.shape != (len(sample.names),) or not np.all(np.isfinite(velocity)):
            return "joint velocities missing or not finite"
        qdot = self._velocity_in_model_order(robot, tuple(sample.names), velocity)
        q_target = np.clip(q + qdot * dt_s, model.lower_rad, model.upper_rad)
        return q_target, qdot

    def _shell_margin_m(self, robot: GuardedRobot, points_xz: np.ndarray, margin_m: float, k: int) -> float:
        """The margin of shell k of n: from ``inner`` (just clear of the robot's own surface: the
        curtain's half-thickness at the robot's farthest depth, the position uncertainty and the
        sampling error, so that the shell's slab does not light the robot itself) towards the
        protective margin in n equal steps, ``inner + (margin - inner) * k / n``."""
        n = self.options.zone_check_shells
        far_z = float(points_xz[:, 1].max()) if points_xz.size else 0.0
        inner = 0.5 * float(self.sensor.thickness_m(far_z)) + self.options.position_uncertainty_m + robot.model.sampling_error_m
        inner = min(inner, margin_m)
        return inner + (margin_m - inner) * k / n

    # ------------------------------------------------------------------ plan

    def plan(self, joints: Mapping[str, JointSample | str | None], now_ns: int, *, target_capture_ns: int | None = None) -> CurtainPlan:
        """Plan the curtain for the frame captured at ``target_capture_ns`` (default: now + the
        configured capture lead). ``joints``: per guarded robot, its latest sample, or None
        (nothing received), or a string saying why its input is unusable (flagged as such).
        A robot missing from the mapping counts as None."""
        t0 = time.perf_counter_ns()
        opts = self.options
        target_ns = now_ns + int(opts.capture_lead_s * 1e9) if target_capture_ns is None else target_capture_ns
        n_robots = len(self.robots)
        flagged: dict[str, str] = {}
        stamps = [0] * n_robots
        margins: list[MarginBreakdown | None] = [None] * n_robots
        hulls: list[np.ndarray | None] = [None] * n_robots
        points_out: list[np.ndarray | None] = [None] * n_robots

        valid: list[int] = []
        qs: list[np.ndarray] = []
        qdots: list[np.ndarray] = []
        for i, robot in enumerate(self.robots):
            sample = joints.get(robot.robot_id)
            predicted = self._predict(robot, sample, now_ns, target_ns)
            if isinstance(predicted, str):
                flagged[robot.robot_id] = predicted
                continue
            stamps[i] = int(sample.stamp_ns)  # type: ignore[union-attr]
            valid.append(i)
            qs.append(predicted[0])
            qdots.append(predicted[1])

        counts = np.zeros(n_robots, dtype=np.int64)
        margin_m = np.zeros(n_robots)
        shells = [-1] * n_robots if self._shell_cycle else []
        for i, q, qdot in zip(valid, qs, qdots):
            robot, chain = self.robots[i], self._chains[i]
            xz = np.empty((len(chain.points_local), 2))
            speed = chain.geometry(q, qdot, robot.world_from_base, self._rot_xz_t, self._trans_xz, xz, self._points[i])
            points_out[i] = xz
            if not math.isfinite(speed):
                flagged[robot.robot_id] = "robot speed bound is not finite"
                continue
            margin = protective_margin(
                robot.times,
                human_speed_mps=opts.human_speed_mps,
                robot_speed_mps=0.0 if opts.fixed_margin_m is not None else speed,
                intrusion_allowance_m=opts.intrusion_allowance_m,
                position_uncertainty_m=opts.position_uncertainty_m,
                sampling_error_m=robot.model.sampling_error_m,
                fixed_margin_m=opts.fixed_margin_m,
            )
            margins[i] = margin
            counts[i] = len(chain.extreme)  # the same hull as all samples', from far fewer
            margin_m[i] = margin.total_m
            if robot.robot_id in self._held and speed < ZONE_CHECK_REST_MPS:  # held and at rest: the next shell
                k = self._held[robot.robot_id]
                self._held[robot.robot_id] = (k + 1) % len(self._shell_cycle)
                shells[i] = self._shell_cycle[k]
                if shells[i] >= 0:
                    margin_m[i] = self._shell_margin_m(robot, xz, margin.total_m, shells[i])
        sensor = self.sensor
        raw = np.empty(sensor.width)
        final = np.empty(sensor.width)
        owners = np.empty(sensor.width, dtype=np.int16)
        hull_counts, inside, unlit_of, feasible = plan_curtain(
            self._points, counts, margin_m, self._dirs, self._angles, self.fallback_ranges_m, self._fallback_theta,
            sensor.max_range_m, opts.galvo, sensor.baseline_m, sensor.laser_half_fov_rad, sensor.max_step_rad,
            sensor.max_step_change_rad, self._hull_buf, raw, final, owners,
        )
        for i in valid:
            if not counts[i]:
                continue
            if inside[i]:
                flagged[self.robot_ids[i]] = f"sensor inside the robot's grown hull (margin {margin_m[i]:.3f} m): unguardable"
            else:
                hulls[i] = self._hull_buf[i, : hull_counts[i]].copy()
            if unlit_of[i] and opts.flag_unlit:
                flagged.setdefault(self.robot_ids[i], f"{int(unlit_of[i])} of its columns outside the laser's field of view")
        unlit = int(unlit_of.sum())
        plan_ns = time.perf_counter_ns() - t0
        return CurtainPlan(
            ranges_m=final,
            owners=owners,
            robots=self.robot_ids,
            joint_stamps_ns=stamps,
            margins=margins,
            feasible=feasible,
            target_capture_ns=int(target_ns),
            flagged=flagged,
            plan_ns=plan_ns,
            raw_ranges_m=raw,
            hulls_xz=hulls,
            points_xz=points_out,
            unlit_columns=unlit,
            shells=shells,
        )


def planners_for(cell: Cell, sensor_id: str, **option_overrides: object) -> list[CurtainPlanner]:
    """Every curtain a sensor images, as its planner: one for the robots it guards, or on an
    interleaved sensor (``interleave = true``) one per guarded robot (cell order), each holding
    only that robot's grown hull: the mate arm's hull no longer hides it, and a hit on its
    curtain is that robot's alone. Each is checked as the sensor's own would be (flagged
    robots, unlit columns, the sensor inside the hull); the driver images them in turn."""
    cfg = cell.sensor(sensor_id)
    if not cfg.interleave:
        return [CurtainPlanner.from_cell(cell, sensor_id, **option_overrides)]
    return [CurtainPlanner.from_cell(cell, sensor_id, robot=r.id, **option_overrides) for r in cell.robots if r.id in cfg.guards]


def to_float32_conservative(ranges_m: np.ndarray) -> np.ndarray:
    """float64 ranges -> float32, rounded towards the sensor (never into a hull); NaN stays NaN."""
    out = ranges_m.astype(np.float32)
    up = out.astype(np.float64) > ranges_m
    if up.any():
        out[up] = np.nextafter(out[up], np.float32(0.0))
    return out


def curtain_message(sensor_id: str, plan: CurtainPlan, seq: int, stamp_ns: int) -> SafetyCurtain:
    """The wire form of a plan (ranges rounded to float32 towards the sensor)."""
    return SafetyCurtain(
        stamp_ns=stamp_ns,
        seq=seq,
        sensor=sensor_id,
        ranges_m=to_float32_conservative(plan.ranges_m),
        owners=plan.owners.astype(np.int16),
        robots=list(plan.robots),
        joint_stamps_ns=[int(s) for s in plan.joint_stamps_ns],
        margin_m=float(plan.margin_m),
        plan_ns=int(plan.plan_ns),
        feasible=bool(plan.feasible),
        target_capture_ns=int(plan.target_capture_ns),
        flagged_robots=plan.flagged_robots,
        shells=list(plan.shells),
    )
