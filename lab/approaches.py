"""Seeded approaches to a robot and their outcome in the closed loop, judged on ground truth.

An approach is one intruder coming at one robot from an azimuth around its base, run in
lockstep (``lab.lockstep``) over a short window: ``WARMUP_S`` for the cell to start (the
arbiter's start-up, then the robots' acceleration to full speed), then the intruder, until the
outcome is known. Kinds:

- ``reach``: a hand and forearm (``services.testbed_sim.actors.Reach``) from ``REACH_START_M``
  (horizontal, from the robot's base: outside the robot's grown hull) at a height in
  ``REACH_HEIGHTS_M``, straight at a random point of the robot's envelope (a random collision
  sample of the robot at a random instant of its program), at the ISO 13855 speed K: 2.0 m/s
  where the separation distance S <= 0.5 m, else 1.6 m/s; it holds 0.5 s there and retracts.
  A reach is physical (``physical_reach``): its forearm and upper arm pass through no table
  and no other robot's envelope; one that would is re-drawn at the same azimuth;
- ``walk_in``: a whole person (``Person``) walking at K straight at the robot's base from up to
  ``WALK_START_M`` (clear of the tables), stopping where the torso meets a table (or at
  ``WALK_CLOSEST_M``), standing there ``WALK_DWELL_S`` and walking back;
- ``stress``: a reach at 2.0 m/s whatever S.

The robots' programs start at a random phase. Outcomes, from the simulator's ground truth (the
intruder's surface against the robot's collision geometry, ``SimCore.clearance_m``, at every step
of the simulator, 2.5-10 ms apart):

- ``in_time``: a stop was issued while the intruder was in the robot's protective zone (or
  before), and the robot was at rest before the intruder's surface reached the robot's (or it
  never did);
- ``late``: stopped, but the intruder touched the moving robot first;
- ``missed``: no stop while the intruder was in the zone;
- ``restarted``: stopped (in time or late), then moving again while the intruder was still in
  the zone: the arbiter resumed a robot whose intruder stood behind its curtain, unseen. After
  the rest the approach runs on until the intruder has left the zone (the reach retracts, the
  walker walks back) or the robot moves again;
- ``no_intrusion`` (never entered the zone: a table in the way) and ``not_running`` (the robot
  was not moving when the intruder set off) are counted apart and left out of the percentages.

A stop of a robot is *false* when the intruder came within its protective distance neither
during the window nor on the rest of its path (measured against the robot where it stands at
the end); ``within_speed_margin`` says whether it came within the margin the planner grew that
robot's hull by (the protective distance plus the robot's own speed term, ISO/TS 15066 SSM).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from common.config import Cell
from common.messages import Incident, Message
from lab.lockstep import Delays, Lockstep
from services.testbed_sim.actors import Reach
from services.testbed_sim.core import build_trajectory, protective_distance_m
from services.testbed_sim.scenario import _clear_of_boxes, parse_scenario

WARMUP_S = 0.8  # arbiter start-up (10 clear frames) + the robots' 0.5 s acceleration
REACH_START_M = 2.0
REACH_HEIGHTS_M = (0.4, 1.9)
REACH_HOLD_S = 0.5
WALK_START_M = 3.0
WALK_CLOSEST_M = 0.55
WALK_DWELL_S = 1.0
TABLE_CLEARANCE_M = 0.05  # a walker stops this far from a table
STRESS_SPEED_MPS = 2.0
REST_TAIL_S = 0.05  # run on this long after the robot came to rest and the intruder left the zone
KINDS = ("reach", "walk_in", "stress")
# A reach's bodies (services.testbed_sim.actors.Reach): the forearm with the hand, then the upper arm behind it.
ARM_RADIUS_M = max(Reach.FOREARM[0], Reach.UPPER_ARM[0])
ARM_TRAIL_M = 2 * Reach.FOREARM[0] + Reach.FOREARM[1] + 2 * Reach.UPPER_ARM[0] + Reach.UPPER_ARM[1]  # tip to the upper arm's end
PATH_STEP_M = 0.01
ENVELOPE_STEP_S = 0.01  # another robot's program sampled this often for its envelope
SAMPLE_GAP_M = 0.10  # a point within d of a robot's surface is within d + this of one of its surface samples (measured: <= 0.091 m for the GP4)
MAX_DRAWS = 1000


def iso13855_speed_mps(separation_m: float) -> float:
    """ISO 13855 approach speed K: 2.0 m/s where S <= 0.5 m, else 1.6 m/s."""
    return 2.0 if separation_m <= 0.5 else 1.6


@dataclass(frozen=True)
class Approach:
    """One seeded approach (world frame, m)."""

    robot: str
    kind: str
    index: int
    azimuth_deg: float  # direction of the start seen from the robot's base, from +x
    speed_mps: float
    start_m: tuple[float, float, float]  # the hand's start, or the walker's (z = 0)
    target_m: tuple[float, float, float]  # the envelope point aimed at, or the walker's stop (z = 0)
    path_offset_s: float  # the robots' programs shifted by this
    separation_m: float  # the robot's protective distance S (the zone of the ground truth)
    seed: int
    rejected: int = 0  # draws at this azimuth thrown away before this one: not physical (``physical_reach``)

    def scenario(self):
        actor: dict[str, Any]
        if self.kind == "walk_in":
            actor = {"id": "intruder", "kind": "person", "start_s": WARMUP_S, "path_m": [list(self.start_m[:2]), list(self.target_m[:2]), list(self.start_m[:2])],
                     "dwell_s": [0.0, WALK_DWELL_S, 0.0], "speed_mps": self.speed_mps, "vanish_at_end": True}
        else:
            actor = {"id": "intruder", "kind": "reach", "start_s": WARMUP_S, "from_m": list(self.start_m), "target_m": list(self.target_m),
                     "speed_mps": self.speed_mps, "stop_short_m": 0.0, "hold_s": REACH_HOLD_S}
        travel = math.dist(self.start_m, self.target_m) / self.speed_mps
        return parse_scenario({
            "name": f"{self.kind}-{self.robot}-{self.index:03d}", "seed": self.seed,
            "duration_s": round(WARMUP_S + 2 * travel + (WALK_DWELL_S if self.kind == "walk_in" else REACH_HOLD_S) + 0.1, 6),
            "intrusion": {"protective_distance_m": self.separation_m}, "actors": [actor],
        })


def _walk_path(cell: Cell, base_xy: np.ndarray, u: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(start, stop) of a straight walk at the base along -u: the start as far out as
    WALK_START_M allows clear of the tables, the stop where the torso first meets one."""
    clear = radius_m + TABLE_CLEARANCE_M
    dists = np.arange(WALK_START_M, WALK_CLOSEST_M - 1e-9, -0.01)
    ok = np.array([_clear_of_boxes((base_xy + d * u)[None], cell, clear) for d in dists])
    first = int(np.argmax(ok)) if ok.any() else len(dists) - 1
    stop = first
    while stop + 1 < len(dists) and ok[stop + 1]:
        stop += 1
    return base_xy + dists[first] * u, base_xy + dists[stop] * u


def reach_skeleton(start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(K, 3) points, ``PATH_STEP_M`` apart, of the axis the reach's forearm and upper arm
    (``Reach``) sweep from start to target: from ``ARM_TRAIL_M`` behind the start (the upper
    arm's end when the hand sets off) to the target; every body of the reach lies within
    ``ARM_RADIUS_M`` of it throughout."""
    start, target = np.asarray(start, dtype=np.float64), np.asarray(target, dtype=np.float64)
    d = (target - start) / np.linalg.norm(target - start)
    back = start - ARM_TRAIL_M * d
    n = max(2, int(math.ceil(np.linalg.norm(target - back) / PATH_STEP_M)) + 1)
    return back + np.linspace(0.0, 1.0, n)[:, None] * (target - back)


def box_distance_m(points: np.ndarray, cell: Cell) -> np.ndarray:
    """(K,) smallest distance from each point to the cell's static boxes (3D; <= 0 inside one)."""
    out = np.full(len(points), np.inf)
    for box in cell.static.boxes:
        pose = box.world_from_box
        local = (points - pose[:3, 3]) @ pose[:3, :3]
        excess = np.abs(local) - 0.5 * np.asarray(box.size_m)
        outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
        out = np.minimum(out, np.where(outside > 0.0, outside, excess.max(axis=1)))
    return out


class Envelopes:
    """The other robots' envelopes: where each robot's collision geometry is over its whole
    program (``ENVELOPE_STEP_S`` apart), whatever the phase the run gives it. ``clear`` tells
    whether points come closer than a distance to any of them (exact, ``distance_to_surface``,
    at the instants a k-d tree of the surface samples says they might)."""

    def __init__(self, cell: Cell, robots: list[str]):
        from scipy.spatial import cKDTree

        self.cell, self.robots = cell, robots
        self.qs: dict[str, np.ndarray] = {}
        self.trees = {}
        self.n_points: dict[str, int] = {}
        for rid in robots:
            model, wfb = cell.robot_models[rid], cell.robot(rid).world_from_base
            traj = build_trajectory(model)
            self.qs[rid] = traj.sample_many(np.arange(0.0, traj.period_s, ENVELOPE_STEP_S))
            pts = model.collision_points_in_world(self.qs[rid], wfb)  # (B, P, 3)
            self.n_points[rid] = pts.shape[1]
            self.trees[rid] = cKDTree(pts.reshape(-1, 3))

    def clear(self, points: np.ndarray, distance_m: float) -> bool:
        for rid in self.robots:
            tree = self.trees[rid]
            if tree.query(points, distance_upper_bound=distance_m)[0].min() <= distance_m:
                return False  # a surface sample itself is that close
            hits = tree.query_ball_point(points, distance_m + SAMPLE_GAP_M)
            lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
            if not lengths.any():
                continue
            instant = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]) // self.n_points[rid]
            pairs = np.unique(instant * len(points) + np.repeat(np.arange(len(points)), lengths))  # (instant, point) that may be that close
            instant, k = np.divmod(pairs, len(points))
            starts = np.flatnonzero(np.r_[True, instant[1:] != instant[:-1]])
            model, wfb = self.cell.robot_models[rid], self.cell.robot(rid).world_from_base
            for lo, hi in zip(starts, np.r_[starts[1:], len(pairs)]):
                if model.distance_to_surface(points[k[lo:hi]], self.qs[rid][instant[lo]], wfb).min() <= distance_m:
                    return False
        return True


def physical_reach(cell: Cell, start: np.ndarray, target: np.ndarray, envelopes: Envelopes) -> str | None:
    """Why a straight reach from start to target is not physical (None: it is): its forearm
    or upper arm would pass through a static box (a table: a hand comes over a table top, not
    through it) or through another robot's envelope (the mate arm's, a moving arm's)."""
    axis = reach_skeleton(start, target)
    if (box_distance_m(axis, cell) <= ARM_RADIUS_M).any():
        return "table"
    if not envelopes.clear(axis, ARM_RADIUS_M):
        return "robot"
    return None


def make_approaches(cell: Cell, robot: str, kind: str, count: int, seed: int, *, separation_m: float | None = None) -> list[Approach]:
    """``count`` approaches of one kind to a robot; the same arguments give the same approaches.
    ``separation_m`` (default: the cell's protective distance of the robot) sets the zone and K.

    The azimuth is drawn first, once per approach; a reach that is not physical
    (``physical_reach``) is re-drawn at the same azimuth (its height, target, instant and
    program offset), from the same seeded stream, up to ``MAX_DRAWS`` times: the azimuths stay
    uniform and the count stays ``count``; ``Approach.rejected`` counts the draws thrown away."""
    models = cell.robot_models
    rcfg = cell.robot(robot)
    wfb = rcfg.world_from_base
    traj = build_trajectory(models[robot])
    s_m = protective_distance_m(cell, robot) if separation_m is None else separation_m
    k = STRESS_SPEED_MPS if kind == "stress" else iso13855_speed_mps(s_m)
    base = np.asarray(rcfg.base_xyz_m, dtype=np.float64)
    envelopes = None if kind == "walk_in" else Envelopes(cell, [r.id for r in cell.robots if r.id != robot])
    out = []
    for i in range(count):
        rng = np.random.default_rng([seed, [r.id for r in cell.robots].index(robot), KINDS.index(kind), i])
        az = float(rng.uniform(0.0, 360.0))
        u = np.array([math.cos(math.radians(az)), math.sin(math.radians(az))])
        for rejected in range(MAX_DRAWS):
            q = traj.sample(float(rng.uniform(0.0, traj.period_s)))[0]
            pts = models[robot].collision_points_in_world(q, wfb)
            target = pts[int(rng.integers(len(pts)))]
            offset = float(rng.uniform(0.0, traj.period_s))
            if kind == "walk_in":
                start, stop = _walk_path(cell, base[:2], u, 0.18)
                start3, target3 = (float(start[0]), float(start[1]), 0.0), (float(stop[0]), float(stop[1]), 0.0)
                break
            h = float(rng.uniform(*REACH_HEIGHTS_M))
            xy = base[:2] + REACH_START_M * u
            start3, target3 = (float(xy[0]), float(xy[1]), h), tuple(float(v) for v in target)
            if physical_reach(cell, np.array(start3), np.array(target3), envelopes) is None:  # type: ignore[arg-type]
                break
        else:
            raise ValueError(f"{kind} {i} at {robot} from {az:.1f} deg: no physical reach in {MAX_DRAWS} draws")
        out.append(Approach(robot, kind, i, az, k, start3, target3, offset, s_m, int(seed * 100_003 + i), rejected))
    return out


# --------------------------------------------------------------------------- one approach


@dataclass
class _Track:
    """Ground truth per step for one approach."""

    separation: dict[str, float]  # per robot, its protective distance (the zone of the ground truth)
    started_ns: int
    t_zone: int | None = None
    t_exit: int | None = None
    t_contact: int | None = None
    t_restart: int | None = None  # the robot moving again, after its rest, with the intruder in its zone
    in_zone: bool = False  # the intruder in the approached robot's zone at the latest step
    moving_at_start: bool | None = None
    min_d: dict[str, float] = field(default_factory=dict)
    in_margin: set[str] = field(default_factory=set)  # robots the intruder came within their planned margin of
    incidents: dict[str, Incident] = field(default_factory=dict)

    def record(self, msg: Message, t_ns: int) -> None:
        if isinstance(msg, Incident):
            self.incidents[msg.incident_id] = msg


def run_approach(cell: Cell, approach: Approach, *, delays: Delays = Delays(), decimate: int = 2, planar: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run one approach in lockstep on cell; returns its outcome record."""
    scenario = approach.scenario()
    watched = [r.id for r in cell.robots if cell.guards_of(r.id)]
    track = _Track({}, int(WARMUP_S * 1e9), min_d={r: math.inf for r in watched})
    loop = Lockstep(cell, scenario, seed=approach.seed, delays=delays, decimate=decimate, planar=planar,
                    recorder=track.record, path_offset_s=approach.path_offset_s)
    track.separation = dict(loop.sim.protective_m)  # the approach's zone, for every robot alike (whatever the setup's margin)
    sim = loop.sim
    rc = sim.robots[approach.robot]
    rest: list[int] = []

    def after_step(t_ns: int) -> None:
        if t_ns >= track.started_ns and track.moving_at_start is None:
            track.moving_at_start = rc.mode == "moving"
        for rid in watched:
            d = sim.clearance_m(rid).get("intruder", math.inf)
            track.min_d[rid] = min(track.min_d[rid], d)
            if d <= max((s.margins_m.get(rid, 0.0) for s in loop.sensors.values()), default=0.0):
                track.in_margin.add(rid)
            if rid != approach.robot:
                continue
            s = track.separation[rid]
            track.in_zone = d <= s
            if track.t_zone is None and d <= s:
                track.t_zone = t_ns
            elif track.t_zone is not None and track.t_exit is None and d > s + scenario.intrusion.rearm_m:
                track.t_exit = t_ns
            if track.t_contact is None and d <= 0.0:
                track.t_contact = t_ns
            if rest and track.t_restart is None and rc.mode == "moving" and d <= s:
                track.t_restart = t_ns
        if not rest:
            rest.extend(c.t_ns for c in rc.changes if c.mode == "stopped" and c.t_ns > track.started_ns and t_ns >= c.t_ns)

    loop.after_step.append(after_step)
    end_ns = int(scenario.duration_s * 1e9)
    withdrawn = lambda: any(i.robot == approach.robot and i.permit_withdrawn_ns >= track.started_ns for i in track.incidents.values())  # noqa: E731

    def resolved() -> bool:
        if rest:  # at rest: in time or late, unless it moves again before the intruder has left
            return track.t_restart is not None or (not track.in_zone and loop.t_ns >= rest[0] + REST_TAIL_S * 1e9)
        return track.t_exit is not None and not withdrawn()  # left the zone unanswered: missed

    loop.run(end_ns, stop=resolved)
    return _outcome(cell, approach, loop, track, rest[0] if rest else None)


def _outcome(cell: Cell, approach: Approach, loop: Lockstep, track: _Track, t_rest: int | None) -> dict[str, Any]:
    stops = sorted((i for i in track.incidents.values() if i.permit_withdrawn_ns >= track.started_ns), key=lambda i: i.permit_withdrawn_ns)
    mine = [i for i in stops if i.robot == approach.robot]
    t_stop = mine[0].permit_withdrawn_ns if mine else None
    if not track.moving_at_start:
        outcome = "not_running"
    elif track.t_zone is None and (t_stop is None or track.min_d[approach.robot] > approach.separation_m) \
            and _remaining_min_distance(loop, approach.robot) > approach.separation_m:
        outcome = "no_intrusion"
    elif t_stop is None or (track.t_exit is not None and t_stop > track.t_exit):
        outcome = "missed"
    elif track.t_restart is not None:
        outcome = "restarted"
    elif t_rest is not None and (track.t_contact is None or t_rest <= track.t_contact):
        outcome = "in_time"
    else:
        outcome = "late"
    false_stops = []
    for inc in stops:
        s = track.separation[inc.robot]
        if track.min_d[inc.robot] > s and _remaining_min_distance(loop, inc.robot) > s:
            false_stops.append({"robot": inc.robot, "cause": inc.cause, "sensor": inc.sensor, "at_s": round(inc.permit_withdrawn_ns / 1e9, 4),
                                "closest_m": round(track.min_d[inc.robot], 3), "within_speed_margin": inc.robot in track.in_margin})
    ms = lambda t: None if t is None else round((t - track.started_ns) / 1e6, 2)  # noqa: E731
    return {
        **{k: v for k, v in asdict(approach).items() if k not in ("start_m", "target_m")},
        "start_m": [round(v, 4) for v in approach.start_m], "target_m": [round(v, 4) for v in approach.target_m],
        "outcome": outcome, "zone_ms": ms(track.t_zone), "contact_ms": ms(track.t_contact), "stop_ms": ms(t_stop), "rest_ms": ms(t_rest), "restart_ms": ms(track.t_restart),
        "stop_cause": mine[0].cause if mine else None, "stops": [(i.robot, i.cause) for i in stops], "false_stops": false_stops,
        "virtual_s": round(loop.t_ns / 1e9, 4),
    }


def _remaining_min_distance(loop: Lockstep, robot: str, step_s: float = 0.02) -> float:
    """The intruder's smallest distance to the robot over the rest of its path, the robot held
    where it is now (the window ends once the approached robot is at rest)."""
    sim = loop.sim
    q = sim.robots[robot].joints()[0]
    ds = [sim.clearance_m(robot, t_s=float(tau), q=q).get("intruder", math.inf)
          for tau in np.arange(sim.scenario_time_s(), sim.scenario.duration_s, step_s)]
    return min(ds, default=math.inf)
