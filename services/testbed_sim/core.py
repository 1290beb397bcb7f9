"""The simulated cell as a pure, deterministic stepper: robot controllers that obey permits,
looping pick-and-place trajectories, actors, and intrusion ground truth.

``SimCore(cell, scenario, seed)`` holds the whole simulated world; ``step(t_ns)`` advances it
to an absolute simulated time and ``advance(dt_s)`` by an interval, so tests and benchmarks run
faster than real time with no network, and the node drives it from the wall clock. Nothing
here reads a clock, a file or the network: the same scenario, seed, step times and permits
give the same world, bit for bit.

Robots. Each arm follows a looping pick-and-place program in joint space (minimum-jerk
segments between waypoints solved once by inverse kinematics), parameterised by a path
parameter s (seconds of nominal motion) with rate ds/dt in [0, speed_scale]. A robot behaves
like one wired to a safety input: it moves only while it holds a permit with ``allowed`` and
``valid_until_ns`` in the future, received no longer than ``permit_timeout_s`` ago, and that
permit passed the robot's :class:`common.signing.PermitVerifier` (signed by a trusted arbiter
key, for this robot, newer than the last one accepted, not expired). Without one (stop permit,
expiry, timeout, a refused or malformed permit, or start-up) ds/dt falls to 0 at a
constant rate, reaching rest along its path within the stopping time (exactly the stopping
time from full speed); with one again it accelerates back over ``resume_s``. Expiries are
resolved at their exact instant, not at the next step.

Intrusions. An actor enters a robot's protective zone when any of its shapes comes within
the robot's protective distance of the robot's collision geometry. That distance is the
curtain planner's stationary margin (ISO 13855 S = K T + C plus the position uncertainty,
``common.safety.stationary_margin_m``) at the slowest frame period of the robot's guards, or
the scenario's override. The entry instant is
refined by bisection between steps. One event per entry; after the actor has left by
``rearm_m`` more it can enter (and be reported) again.

This module never imports zenoh. (The trust set of permit keys it is given may read key files:
the node passes the cell's KeyDir; lockstep runs and tests pass a fixed Keyring.)
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
from scipy.optimize import least_squares

from common.config import Cell
from common.messages import IntrusionEvent, JointState, Permit, RobotStatus, WorldState
from common.safety import stationary_margin_m
from common.signing import Keyring, PermitVerifier, Trusted
from services.testbed_sim import actors as act
from services.testbed_sim.scenario import PersonSpec, ReachSpec, Scenario, ThrowSpec

__all__ = [
    "PickPlaceProgram",
    "DEFAULT_PROGRAM",
    "LoopTrajectory",
    "RobotController",
    "SimCore",
    "build_trajectory",
    "protective_distance_m",
]

log = logging.getLogger("plcsafe.testbed_sim")

Mode = Literal["moving", "stopping", "stopped"]
Vec3 = tuple[float, float, float]
_NS = 1_000_000_000


# --------------------------------------------------------------------------- trajectories


@dataclass(frozen=True)
class PickPlaceProgram:
    """A pick-and-place loop in the robot's base frame, tool pointing down (m, s).

    home -> above pick -> pick (dwell) -> above pick -> above place -> place (dwell) ->
    above place -> home. The default keeps the two facing arms of a testbed workstation in
    two lanes of their shared table; run half a period apart they stay > 0.15 m apart.
    """

    home_m: Vec3 = (0.25, 0.05, 0.40)
    pick_m: Vec3 = (0.22, 0.32, 0.07)
    place_m: Vec3 = (0.36, 0.12, 0.07)
    lift_m: float = 0.13
    move_s: float = 1.0
    approach_s: float = 0.5
    dwell_s: float = 0.3
    tool_frame: str = "tool0"

    def targets(self) -> list[tuple[np.ndarray, float]]:
        """(tool target in base (3,), duration of the segment that leaves it), per waypoint."""
        up = np.array([0.0, 0.0, self.lift_m])
        home, pick, place = (np.array(p, dtype=np.float64) for p in (self.home_m, self.pick_m, self.place_m))
        return [
            (home, self.move_s),
            (pick + up, self.approach_s),
            (pick, self.dwell_s),
            (pick, self.approach_s),
            (pick + up, self.move_s),
            (place + up, self.approach_s),
            (place, self.dwell_s),
            (place, self.approach_s),
            (place + up, self.move_s),
        ]


DEFAULT_PROGRAM = PickPlaceProgram()


class LoopTrajectory:
    """A closed loop of joint waypoints joined by minimum-jerk segments (zero velocity and
    acceleration at every waypoint), so every joint stays between its waypoint values: the
    loop respects the joint limits whenever the waypoints do."""

    def __init__(self, waypoints: np.ndarray, durations_s: Sequence[float]):
        """waypoints (N, n) rad; durations_s (N,): segment i goes from waypoint i to i+1 (mod N)."""
        self.waypoints = np.asarray(waypoints, dtype=np.float64)
        self.durations_s = np.asarray(durations_s, dtype=np.float64)
        if self.waypoints.ndim != 2 or self.durations_s.shape != (len(self.waypoints),):
            raise ValueError(f"waypoints must be (N, n) with one duration each, got {self.waypoints.shape}, {self.durations_s.shape}")
        if (self.durations_s <= 0).any():
            raise ValueError("segment durations must be > 0")
        self._starts = np.concatenate([[0.0], np.cumsum(self.durations_s)])
        self.period_s = float(self._starts[-1])
        self._delta = np.roll(self.waypoints, -1, axis=0) - self.waypoints

    def peak_rate_rad_s(self) -> np.ndarray:
        """Per joint, the largest |dq/ds| on the loop (min-jerk peaks at 1.875 x the mean)."""
        return (1.875 * np.abs(self._delta) / self.durations_s[:, None]).max(axis=0)

    def sample(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """(q (n,), dq/ds (n,)) at path parameter s (s, taken modulo the period)."""
        s = s % self.period_s
        i = min(int(np.searchsorted(self._starts, s, side="right")) - 1, len(self.durations_s) - 1)
        d = self.durations_s[i]
        tau = (s - self._starts[i]) / d
        blend = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        rate = 30.0 * tau * tau * (1.0 - tau) ** 2 / d
        return self.waypoints[i] + self._delta[i] * blend, self._delta[i] * rate

    def sample_many(self, s: np.ndarray) -> np.ndarray:
        """q (K, n) at path parameters s (K,)."""
        return np.array([self.sample(float(x))[0] for x in np.asarray(s).ravel()])


def _solve_tool_down(model, target_base: np.ndarray, seed: np.ndarray, frame: str) -> np.ndarray:
    down = np.array([0.0, 0.0, -1.0])

    def residual(q: np.ndarray, weight: float) -> np.ndarray:
        pose = model.frame_in_base(q, frame)
        return np.concatenate([pose[:3, 3] - target_base, 0.2 * (pose[:3, 2] - down), weight * (q - seed)])

    lo, hi = model.lower_rad + 1e-3, model.upper_rad - 1e-3
    x0 = np.clip(seed, lo, hi)
    q = least_squares(residual, x0, bounds=(lo, hi), args=(0.01,)).x
    q = least_squares(residual, q, bounds=(lo, hi), args=(1e-4,)).x  # polish near the regularised one
    pose = model.frame_in_base(q, frame)
    err = float(np.linalg.norm(pose[:3, 3] - target_base))
    tilt = float(np.linalg.norm(pose[:3, 2] - down))
    if err > 0.005 or tilt > 0.05:
        raise ValueError(
            f"robot model {model.name!r}: no tool-down pose reaches {np.round(target_base, 3).tolist()} m in the base frame "
            f"(position error {err:.3f} m, tilt {tilt:.3f}); move the program's waypoints within reach"
        )
    return q


_TRAJECTORY_CACHE: dict[tuple[int, PickPlaceProgram], LoopTrajectory] = {}


def build_trajectory(model, program: PickPlaceProgram = DEFAULT_PROGRAM) -> LoopTrajectory:
    """The program's loop for a robot model, each waypoint solved by IK (cached per model)."""
    key = (id(model), program)
    traj = _TRAJECTORY_CACHE.get(key)
    if traj is not None:
        return traj
    n = len(model.joint_names)
    seed = np.zeros(n)
    if n == 6:  # a 6-axis arm with its tool over the table in front of it: a good start for IK
        seed = np.array([0.0, 0.3, 0.3, 0.0, -1.6, 0.0])
    qs, durations = [], []
    for target, duration in program.targets():
        seed = _solve_tool_down(model, target, seed, program.tool_frame)
        qs.append(seed)
        durations.append(duration)
    traj = LoopTrajectory(np.array(qs), durations)
    _TRAJECTORY_CACHE[key] = traj
    return traj


def protective_distance_m(cell: Cell, robot: str) -> float:
    """The planner's stationary protective margin for a robot, at its guards' slowest frame period."""
    guards = [cell.sensor(g) for g in cell.guards_of(robot)]
    frame_period_s = max((g.frame_period_s for g in guards), default=1.0 / 60.0)
    return stationary_margin_m(cell, robot, frame_period_s)


# --------------------------------------------------------------------------- robots


@dataclass
class ModeChange:
    t_ns: int
    mode: Mode


class RobotController:
    """One simulated robot controller: path state, permit state, and the stop/resume ramp."""

    def __init__(
        self,
        robot_id: str,
        model,
        world_from_base: np.ndarray,
        trajectory: LoopTrajectory,
        *,
        phase_s: float,
        start_ns: int,
        stopping_time_s: float,
        resume_s: float,
        permit_timeout_s: float,
        speed_scale: float,
    ) -> None:
        if not (stopping_time_s > 0 and resume_s > 0 and permit_timeout_s > 0 and speed_scale > 0):
            raise ValueError(
                f"robot {robot_id!r}: stopping_time_s, resume_s, permit_timeout_s and speed_scale must be > 0, "
                f"got {stopping_time_s}, {resume_s}, {permit_timeout_s}, {speed_scale}"
            )
        self.id = robot_id
        self.model = model
        self.world_from_base = np.asarray(world_from_base, dtype=np.float64)
        self.trajectory = trajectory
        self.stopping_time_s = stopping_time_s
        self.permit_timeout_ns = int(round(permit_timeout_s * _NS))
        self.rate_nominal = float(speed_scale)
        self.decel = self.rate_nominal / stopping_time_s
        self.accel = self.rate_nominal / resume_s
        peak = trajectory.peak_rate_rad_s() * self.rate_nominal
        over = peak > model.velocity_limit_rad_s
        if over.any():
            j = int(np.flatnonzero(over)[0])
            raise ValueError(
                f"robot {robot_id!r}: at speed_scale {speed_scale} joint {model.joint_names[j]!r} would reach "
                f"{peak[j]:.2f} rad/s, over its limit {model.velocity_limit_rad_s[j]:.2f} rad/s: lower speed_scale"
            )
        self.s = float(phase_s) % trajectory.period_s
        self.rate = 0.0  # ds/dt
        self.t_ns = int(start_ns)
        self.allowed = False
        self.expiry_ns = start_ns  # no permit held at start-up
        self.mode: Mode = "stopped"
        self.changes: deque[ModeChange] = deque([ModeChange(self.t_ns, "stopped")], maxlen=256)
        self.last_stopped_ns: int | None = start_ns
        self.permits_received = 0
        self.permits_rejected = 0

    # -- permits -----------------------------------------------------------------------------

    def permitted(self, t_ns: int | None = None) -> bool:
        """Whether the robot holds a valid permit at t_ns (default: now)."""
        return self.allowed and (self.t_ns if t_ns is None else t_ns) < self.expiry_ns

    def on_permit(self, allowed: bool, valid_until_ns: int, arrival_ns: int) -> None:
        """A permit arrived (at ``arrival_ns``, clamped to no earlier than the robot's time)."""
        self.advance(arrival_ns)
        arrival_ns = max(arrival_ns, self.t_ns)
        self.permits_received += 1
        self.allowed = bool(allowed)
        self.expiry_ns = min(int(valid_until_ns), arrival_ns + self.permit_timeout_ns) if allowed else arrival_ns
        self._update_mode(self.t_ns)

    def revoke(self, arrival_ns: int) -> None:
        """No valid permit (a malformed one arrived): stop, as on a stop permit."""
        self.advance(arrival_ns)
        self.permits_rejected += 1
        self.allowed = False
        self.expiry_ns = self.t_ns
        self._update_mode(self.t_ns)

    # -- motion ------------------------------------------------------------------------------

    def advance(self, t_ns: int) -> None:
        """Integrate the path to t_ns (no-op for a time in the past), splitting at permit expiry."""
        while self.t_ns < t_ns:
            ok = self.permitted(self.t_ns)
            t_b = min(t_ns, self.expiry_ns) if ok else t_ns
            self._integrate(ok, self.t_ns, t_b)
            self.t_ns = t_b
            self._update_mode(t_b)

    def _integrate(self, ok: bool, t0_ns: int, t1_ns: int) -> None:
        dt = (t1_ns - t0_ns) / _NS
        v, s = self.rate, self.s
        if ok:
            if v < self.rate_nominal:
                tau = min(dt, (self.rate_nominal - v) / self.accel)
                s += v * tau + 0.5 * self.accel * tau * tau
                v = self.rate_nominal if tau < dt else min(self.rate_nominal, v + self.accel * tau)
                s += v * (dt - tau)
            else:
                s += v * dt
        elif v > 0.0:
            to_rest = v / self.decel
            if to_rest <= dt:
                s += 0.5 * v * to_rest
                v = 0.0
                stopped_at = t0_ns + int(round(to_rest * _NS))
                self.last_stopped_ns = min(stopped_at, t1_ns)
            else:
                s += v * dt - 0.5 * self.decel * dt * dt
                v -= self.decel * dt
        self.rate, self.s = v, s % self.trajectory.period_s

    def _update_mode(self, t_ns: int) -> None:
        mode: Mode = "moving" if self.permitted(t_ns) else ("stopping" if self.rate > 0.0 else "stopped")
        if mode != self.mode:
            # advance() splits at a permit's expiry, so t_ns is the instant a stop begins; the
            # instant of rest was computed exactly by _integrate.
            when = self.last_stopped_ns if mode == "stopped" and self.last_stopped_ns is not None else t_ns
            self.mode = mode
            self.changes.append(ModeChange(int(when), mode))
            if mode != "stopped":
                self.last_stopped_ns = None

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(q (n,) rad, qdot (n,) rad/s) now."""
        q, dq_ds = self.trajectory.sample(self.s)
        return q, dq_ds * self.rate

    def speed_mps(self) -> float:
        """Speed of the fastest collision point now, m/s (finite difference along the path)."""
        if self.rate == 0.0:
            return 0.0
        q, qdot = self.joints()
        h = 1e-4
        p0 = self.model.collision_points_in_world(q, self.world_from_base)
        p1 = self.model.collision_points_in_world(q + qdot * h, self.world_from_base)
        return float(np.linalg.norm(p1 - p0, axis=1).max() / h)


# --------------------------------------------------------------------------- the world


@dataclass
class _ZoneState:
    inside: bool = False
    events: int = 0


@dataclass
class _ActorEntry:
    actor: object  # Person | Reach | Throw
    zones: dict[str, _ZoneState] = field(default_factory=dict)


_SKELETONS: dict[act.ShapeSpec, tuple[np.ndarray, float]] = {}


def _skeleton(spec: act.ShapeSpec) -> tuple[np.ndarray, float]:
    sk = _SKELETONS.get(spec)
    if sk is None:
        sk = _SKELETONS[spec] = act.skeleton(spec)
    return sk


class SimCore:
    """The whole simulated cell at one simulated instant. See the module docstring.

    Args:
        cell: the loaded cell (robots, safety section, static boxes).
        scenario: the validated scenario (actors, intrusion settings).
        seed: overrides ``scenario.seed`` when given.
        start_ns: simulated time of the scenario's t = 0 (the node passes the wall clock).
        speed_scale: robots' nominal path rate (1.0 = the program's timing).
        permit_timeout_s: robot side: stop when the last valid permit is older (default: the cell's).
        resume_s: time to accelerate from rest back to full speed.
        program: the pick-and-place program every robot runs.
        repeat: replay the scenario's actors every ``duration_s`` (robots carry on); an actor
            inside a zone at the wrap counts as entering again at the wrap instant.
        trusted: the arbiter's public permit keys (default: none, so every permit is refused
            and the robots stay at rest).
    """

    def __init__(
        self,
        cell: Cell,
        scenario: Scenario,
        seed: int | None = None,
        *,
        start_ns: int = 0,
        speed_scale: float = 1.0,
        permit_timeout_s: float | None = None,
        resume_s: float = 0.5,
        program: PickPlaceProgram = DEFAULT_PROGRAM,
        repeat: bool = False,
        trusted: Trusted | None = None,
    ) -> None:
        self.cell = cell
        trusted = trusted if trusted is not None else Keyring()
        self.repeat = bool(repeat)
        self._duration_ns = int(round(scenario.duration_s * _NS))
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        self.start_ns = int(start_ns)
        self.t_ns = int(start_ns)
        timeout_s = cell.safety.permit_timeout_s if permit_timeout_s is None else permit_timeout_s
        models = cell.robot_models
        # Robots of one workstation share the table: space their phases evenly over the loop.
        groups: dict[str, list[str]] = {}
        for r in cell.robots:
            groups.setdefault(r.workstation or f"solo:{r.id}", []).append(r.id)
        self.robots: dict[str, RobotController] = {}
        for r in cell.robots:
            traj = build_trajectory(models[r.id], program)
            members = groups[r.workstation or f"solo:{r.id}"]
            phase_s = traj.period_s * members.index(r.id) / len(members)
            self.robots[r.id] = RobotController(
                r.id, models[r.id], r.world_from_base, traj,
                phase_s=phase_s, start_ns=self.start_ns, stopping_time_s=cell.stopping_time_s(r.id),
                resume_s=resume_s, permit_timeout_s=timeout_s, speed_scale=speed_scale,
            )
        self.robot_ids = [r.id for r in cell.robots]
        self.verifiers = {rid: PermitVerifier(cell.name, rid, trusted) for rid in self.robot_ids}
        override = scenario.intrusion.protective_distance_m
        self.protective_m = {rid: (override if override is not None else protective_distance_m(cell, rid)) for rid in self.robot_ids}
        self.rearm_m = scenario.intrusion.rearm_m
        self._reach_m = {rid: self._reach_bound(rc) for rid, rc in self.robots.items()}
        self.home_tool_world = {
            rid: rc.model.frame_in_world(rc.trajectory.waypoints[0], program.tool_frame, rc.world_from_base)[:3, 3]
            for rid, rc in self.robots.items()
        }
        self._rng = np.random.default_rng(self.seed)
        self.actors: list[_ActorEntry] = [_ActorEntry(self._make_actor(spec), {rid: _ZoneState() for rid in self.robot_ids}) for spec in scenario.actors]
        self.intrusions: list[IntrusionEvent] = []
        self._prev_q = {rid: rc.joints()[0] for rid, rc in self.robots.items()}
        self._prev_t_ns = self.t_ns
        self._evaluate_zones(first=True)

    # -- construction ----------------------------------------------------------------------------

    @staticmethod
    def _reach_bound(rc: RobotController) -> float:
        qs = rc.trajectory.sample_many(np.linspace(0.0, rc.trajectory.period_s, 60, endpoint=False))
        pts = rc.model.collision_points_in_world(qs, rc.world_from_base)
        base = rc.world_from_base[:3, 3]
        return float(np.linalg.norm(pts - base, axis=2).max()) + 0.05

    def _make_actor(self, spec) -> object:
        floor = self.cell.static.floor_z_m
        if isinstance(spec, PersonSpec):
            return act.Person(
                spec.id, start_s=spec.start_s, path_xy_m=spec.path_m, speed_mps=spec.speed_mps, dwell_s=spec.dwell_s,
                rng=self._rng, floor_z_m=floor, height_m=spec.height_m, radius_m=spec.radius_m,
                reflectance=spec.reflectance, vanish_at_end=spec.vanish_at_end,
            )
        if isinstance(spec, ReachSpec):
            if spec.robot is not None:
                if spec.robot not in self.robots:
                    raise ValueError(f"actor {spec.id!r}: robot {spec.robot!r} is not in cell {self.cell.name!r}")
                target = self.home_tool_world[spec.robot]
            else:
                target = np.array(spec.target_m)
            return act.Reach(
                spec.id, start_s=spec.start_s, from_m=spec.from_m, target_m=target, speed_mps=spec.speed_mps,
                stop_short_m=spec.stop_short_m, hold_s=spec.hold_s, reflectance=spec.reflectance,
            )
        if isinstance(spec, ThrowSpec):
            base = act.OBJECTS[spec.object]
            obj = act.ShapeSpec(base.kind, base.size_m, base.reflectance if spec.reflectance is None else spec.reflectance)
            rotation = act.random_rotation(self._rng)
            spin = np.array(spec.spin_rad_s) if spec.spin_rad_s is not None else self._rng.normal(0.0, 8.0, size=3)
            boxes = [act.ContactBox(b.world_from_box, np.array(b.size_m)) for b in self.cell.static.boxes]
            return act.Throw(
                spec.id, start_s=spec.start_s, spec=obj, origin_m=spec.origin_m, velocity_mps=spec.initial_velocity_mps(),
                spin_rad_s=spin, initial_rotation=rotation, floor_z_m=floor, boxes=boxes, on_contact=spec.on_contact,
            )
        raise TypeError(f"unknown actor spec {type(spec).__name__}")

    # -- inputs ----------------------------------------------------------------------------------

    def on_permit(self, robot: str, permit: Permit | object, recv_ns: int) -> bool:
        """Hand a decoded message from a robot's permit key to the robot. Only a permit its
        verifier accepts counts; any other (forged, replayed, for another robot, expired, not
        a Permit) is refused and counted, and the robot stops. Returns whether it was accepted."""
        rc = self.robots[robot]
        verdict = self.verifiers[robot].accept(permit, recv_ns)
        if verdict.refused:
            rc.revoke(recv_ns)
            return False
        rc.on_permit(verdict.allowed, verdict.valid_until_ns, recv_ns)
        return True

    def on_ros_permit(self, robot: str, allowed: bool, recv_ns: int) -> None:
        """A ROS 2 robot's permit Bool (``source = "ros2"``, services/testbed_sim/ros2.py): True is
        good for the permit timeout, False stops. It carries no signature, so no verifier sees
        it: the robot's bridge verified the arbiter's signed permit before it sent True."""
        rc = self.robots[robot]
        rc.on_permit(allowed, recv_ns + rc.permit_timeout_ns, recv_ns)

    def on_bad_permit(self, robot: str, recv_ns: int) -> None:
        """A permit that failed to decode arrived for a robot: refused (counted), the robot stops."""
        self.verifiers[robot].refuse("undecodable")
        self.robots[robot].revoke(recv_ns)

    def refused_permits(self) -> dict[str, int]:
        """Refused permits of every robot, by reason (common.signing.REFUSALS)."""
        total: dict[str, int] = {}
        for v in self.verifiers.values():
            for reason, n in v.refused.items():
                total[reason] = total.get(reason, 0) + n
        return total

    # -- time ------------------------------------------------------------------------------------

    def scenario_time_s(self, t_ns: int | None = None) -> float:
        """Scenario time (s since the run's start, modulo the duration when repeating) at t_ns."""
        elapsed = (self.t_ns if t_ns is None else t_ns) - self.start_ns
        return (elapsed % self._duration_ns if self.repeat else elapsed) / _NS

    def _cycle(self, t_ns: int) -> int:
        return (t_ns - self.start_ns) // self._duration_ns if self.repeat else 0

    def step(self, t_ns: int) -> list[IntrusionEvent]:
        """Advance the world to simulated time t_ns (no-op if not later); return new intrusion events."""
        t_ns = int(t_ns)
        if t_ns <= self.t_ns:
            return []
        self._prev_q = {rid: rc.joints()[0] for rid, rc in self.robots.items()}
        self._prev_t_ns = self.t_ns
        for rc in self.robots.values():
            rc.advance(t_ns)
        wrapped = self._cycle(t_ns) != self._cycle(self.t_ns)
        self.t_ns = t_ns
        if wrapped:  # the actors start over: zones are judged afresh, without refinement
            for entry in self.actors:
                for zone in entry.zones.values():
                    zone.inside = False
            return self._evaluate_zones(first=True)
        return self._evaluate_zones()

    def advance(self, dt_s: float) -> list[IntrusionEvent]:
        """Advance by dt_s seconds of simulated time."""
        return self.step(self.t_ns + int(round(dt_s * _NS)))

    def next_deadline_ns(self) -> int | None:
        """The earliest instant a held permit lapses (when a robot will start to stop), if any."""
        deadlines = [rc.expiry_ns for rc in self.robots.values() if rc.permitted()]
        return min(deadlines) if deadlines else None

    # -- intrusion ground truth --------------------------------------------------------------------

    def _distance(self, bodies: list[act.Body], rid: str, q: np.ndarray) -> tuple[float, np.ndarray | None]:
        """Smallest distance from the bodies to robot rid at q, and the skeleton point nearest it."""
        rc = self.robots[rid]
        base = rc.world_from_base[:3, 3]
        best, best_p = math.inf, None
        for body in bodies:
            centre = body.world_from_shape[:3, 3]
            if np.linalg.norm(centre - base) - body.spec.bounding_radius_m > self._reach_m[rid] + self.protective_m[rid] + self.rearm_m:
                continue
            local, radius = _skeleton(body.spec)
            pts = local @ body.world_from_shape[:3, :3].T + centre
            d = rc.model.distance_to_surface(pts, q, rc.world_from_base) - radius
            k = int(np.argmin(d))
            if d[k] < best:
                best, best_p = float(d[k]), pts[k]
        return best, best_p

    def _evaluate_zones(self, first: bool = False) -> list[IntrusionEvent]:
        new: list[IntrusionEvent] = []
        q_now = {rid: rc.joints()[0] for rid, rc in self.robots.items()}
        for entry in self.actors:
            a = entry.actor
            bodies = a.bodies_at(self.scenario_time_s())
            if not bodies and not any(z.inside for z in entry.zones.values()):
                continue
            for rid in self.robot_ids:
                zone = entry.zones[rid]
                limit = self.protective_m[rid]
                d, p = self._distance(bodies, rid, q_now[rid])
                if zone.inside:
                    if d > limit + self.rearm_m:
                        zone.inside = False
                    continue
                if d > limit:
                    continue
                zone.inside = True
                t_in, p_in = self.t_ns, p
                if not first:
                    t_in, p_in = self._refine_entry(entry, rid, limit, p)
                zone.events += 1
                ev = IntrusionEvent(
                    stamp_ns=self.t_ns, seq=len(self.intrusions), actor=a.id, robot=rid,
                    intrusion_ns=max(0, t_in), point_world=[float(x) for x in p_in],
                )
                self.intrusions.append(ev)
                new.append(ev)
        return new

    def _refine_entry(self, entry: _ActorEntry, rid: str, limit: float, p_now: np.ndarray) -> tuple[int, np.ndarray]:
        """Bisect (prev step, now] for the first instant within limit (robot joints interpolated linearly)."""
        lo, hi = self._prev_t_ns, self.t_ns
        q0, q1 = self._prev_q[rid], self.robots[rid].joints()[0]
        span = max(1, hi - lo)
        p_hi = p_now
        while hi - lo > 1000:  # 1 us
            mid = (lo + hi) // 2
            w = (mid - self._prev_t_ns) / span
            bodies = entry.actor.bodies_at(self.scenario_time_s(mid))
            d, p = self._distance(bodies, rid, q0 + w * (q1 - q0))
            if d <= limit:
                hi, p_hi = mid, p
            else:
                lo = mid
        return hi, p_hi

    def clearance_m(self, robot: str, *, t_s: float | None = None, q: np.ndarray | None = None) -> dict[str, float]:
        """Per actor present: the distance from its surface to the robot's collision geometry
        (m; <= 0 in contact; inf when it is nowhere near), now, or with the actors at scenario
        time t_s and the robot at joints q."""
        q = self.robots[robot].joints()[0] if q is None else q
        tau = self.scenario_time_s() if t_s is None else t_s
        out = {}
        for entry in self.actors:
            bodies = entry.actor.bodies_at(tau)
            if bodies:
                out[entry.actor.id] = self._distance(bodies, robot, q)[0]
        return out

    # -- outputs ---------------------------------------------------------------------------------

    def joint_state(self, robot: str, seq: int) -> JointState:
        rc = self.robots[robot]
        q, qdot = rc.joints()
        return JointState(stamp_ns=self.t_ns, seq=seq, robot=robot, names=list(rc.model.joint_names), position=q, velocity=qdot)

    def robot_status(self, robot: str, seq: int) -> RobotStatus:
        rc = self.robots[robot]
        return RobotStatus(stamp_ns=self.t_ns, seq=seq, robot=robot, mode=rc.mode, speed_mps=rc.speed_mps())

    def bodies(self) -> list[tuple[str, act.Body]]:
        """(actor id, body) for every actor body present now."""
        tau = self.scenario_time_s()
        return [(e.actor.id, b) for e in self.actors for b in e.actor.bodies_at(tau)]

    def world_state(self, seq: int) -> WorldState:
        return WorldState(
            stamp_ns=self.t_ns, seq=seq, sim_time_ns=self.t_ns, robots=list(self.robot_ids),
            positions=[self.robots[rid].joints()[0] for rid in self.robot_ids],
            shapes=[act.to_shape(owner, body) for owner, body in self.bodies()],
        )
