"""``plcsafe instrument-cell``: place N PLCs per workstation of a cell, scored in 3D by the
fraction of each robot's protective boundary that some sensor's curtain meets first.

The layout search (``core``) scores 2D footprints by their corners. A PLC images one curtain
surface per camera column, the entry of the column's ray into the robot's grown hull, so what
matters for a cell is which way into the protective zone crosses a curtain before the zone.
This module scores that with the planner itself: for a robot, ``rays`` are straight reaches
from every azimuth around its base (``REACH_START_M`` out, at ``REACH_HEIGHTS_M``) at a random
point of its envelope at a random instant of its program, as the coverage bench draws them;
each meets the protective zone (the ISO 13855 distance from the arm) at one point of its
boundary. A sensor *sees* that boundary point when, with the pair planned at that instant
(``CurtainPlanner.plan``), a point of the ray before the zone lies on the sensor's curtain:
in the image, in a lit column (inside the laser fan and range), within the curtain's half
thickness at its depth plus the forearm's radius of the column's planned range; within the
arbiter's mapping reach of the robot (the curtain's margin + position uncertainty + mapping
tolerance + sampling error, to the robot's prism, as ``Arbiter.threatened``); and not hidden
from the camera by another arm or a table. This is stricter than the bench's ``in_time``,
which also counts a stop issued inside the zone when the moving arm is at rest before the
hand reaches it. The score of a set of sensors is the fraction of each
robot's boundary points seen by at least one.

Candidates are ceiling mounts (the workstation's current sensor's height) on a grid around
each workstation, each aimed at the pair's centre or at one of its arms (camera x horizontal,
as the testbed's mounts), and kept only when, over the program, no column the pair owns comes within
``EDGE_GUARD_COLUMNS`` of the image's edges or the reference sheet and nothing is flagged (the check of
``tests/test_coverage.py``). N per workstation are picked greedily for the worst robot of the
pair, then improved by swaps. The proposal is written into a copy of the cell (tomlkit: the
rest of the file and its comments stay as written; the workstation's sensors are replaced by
the placed ones, with the first sensor's device settings).

Measured in closed loop (``plcsafe bench coverage``, docs/experiments.md) the testbed proposals
are worse than the hand-placed mounts: the proxy has no detection model (the hand's pixels and
return at range), so it does not yet rank mounts as the bench does.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit
from scipy.spatial import ConvexHull

from common.config import Cell, SensorConfig, load_cell
from common.safety import curtain_half_thickness_m
from deploy.calibrate.cellfile import rpy_deg_from_matrix, with_sensor_pose
from services.curtain_planner.core import CurtainPlan, JointSample, planners_for
from services.stop_arbiter.core import DEFAULT_MAPPING_TOLERANCE_M
from services.testbed_sim.core import build_trajectory, protective_distance_m

REACH_START_M = 2.0  # as the coverage bench's reaches (lab.approaches)
REACH_HEIGHTS_M = (0.4, 1.9)
RAY_STEP_M = 0.01
PHASE_STEP_S = 0.1  # the program's instants checked and planned (as tests/test_coverage.py checks them)
EDGE_GUARD_COLUMNS = 8  # the pair's columns keep this far from the image's edges and the sheet between the instants
AIM_Z_M = 1.0  # the testbed's mounts aim at their pair 0.3 m over the table
HAND_RADIUS_M = 0.04  # the hand and forearm's radius about the ray
OCCLUDER_RADIUS_M = 0.05  # a collision sample this close to the camera's ray hides the point
MAPPINGS = ("prism", "hull3d")
_HULL_DIRECTIONS = np.stack([np.cos(a := np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)), np.sin(a)], axis=1)  # as the arbiter's prism


def aim_pose(mount_xyz: np.ndarray, aim_xyz: np.ndarray) -> np.ndarray:
    """world_from_sensor (4, 4) of a sensor at mount_xyz looking at aim_xyz, its x axis (the
    baseline, image columns) horizontal and its y axis (image rows) pointing down."""
    z = np.asarray(aim_xyz, float) - np.asarray(mount_xyz, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, mount_xyz
    return pose


@dataclass
class Rays:
    """Reaches at one robot: (n, K, 3) points from the start to the target (padded with the
    target), the phase index of each, and the index of its first point in the zone."""

    robot: str
    points: np.ndarray
    phase: np.ndarray
    k_zone: np.ndarray


class Workstation:
    """One workstation's robots, program instants and boundary rays; scores candidate sensors."""

    def __init__(self, cell: Cell, robots: list[str], rays_per_robot: int, seed: int):
        self.cell, self.robots = cell, robots
        models = cell.robot_models
        self.trajs = {r: build_trajectory(models[r]) for r in robots}
        period = self.trajs[robots[0]].period_s
        self.phases_s = np.arange(0.0, period, PHASE_STEP_S)
        self.joints: list[dict[str, JointSample]] = []
        self.samples: list[dict[str, np.ndarray]] = []  # per phase, per robot: collision points (world)
        for t in self.phases_s:
            j, s = {}, {}
            for k, r in enumerate(robots):  # the pair half a period apart, as the simulator runs it
                q, dq = self.trajs[r].sample(t + k * self.trajs[r].period_s / len(robots))
                j[r] = JointSample(models[r].joint_names, q, dq, 0)
                s[r] = models[r].collision_points_in_world(q, cell.robot(r).world_from_base)
            self.joints.append(j)
            self.samples.append(s)
        self.rays = [self._rays(r, rays_per_robot, seed) for r in robots]
        self.sampling_error = {r: models[r].sampling_error_m for r in robots}
        # the other workstations' arms hide what is behind them too (at rest, at the program's start)
        self.elsewhere = np.concatenate([models[r.id].collision_points_in_world(build_trajectory(models[r.id]).sample(0.0)[0], r.world_from_base)
                                         for r in cell.robots if r.id not in robots] or [np.empty((0, 3))])
        self.boxes = [(b.world_from_box, np.asarray(b.size_m)) for b in cell.static.boxes]

    def _rays(self, robot: str, count: int, seed: int) -> Rays:
        base = np.asarray(self.cell.robot(robot).base_xyz_m, float)
        s_m = protective_distance_m(self.cell, robot)
        n_steps = int(math.ceil((REACH_START_M + 1.5) / RAY_STEP_M))
        pts, phase, kz = [], [], []
        for i in range(count):
            rng = np.random.default_rng([seed, self.robots.index(robot), i])
            az = math.radians(rng.uniform(0.0, 360.0))
            p = int(rng.integers(len(self.phases_s)))
            samples = self.samples[p][robot]
            target = samples[int(rng.integers(len(samples)))]
            start = np.array([base[0] + REACH_START_M * math.cos(az), base[1] + REACH_START_M * math.sin(az), rng.uniform(*REACH_HEIGHTS_M)])
            n = max(2, int(math.ceil(np.linalg.norm(target - start) / RAY_STEP_M)) + 1)
            line = start + np.linspace(0.0, 1.0, n)[:, None] * (target - start)
            d = np.min(np.linalg.norm(line[:, None, :] - samples[None, :, :], axis=2), axis=1)
            inside = np.flatnonzero(d <= s_m)
            if not len(inside):
                continue
            padded = np.empty((n_steps, 3))
            padded[:n], padded[n:] = line[:n_steps], target
            pts.append(padded)
            phase.append(p)
            kz.append(int(inside[0]))
        return Rays(robot, np.array(pts), np.array(phase), np.array(kz))

    def plans(self, cell: Cell, sensor_id: str, *, check: bool = True) -> list[dict[str, CurtainPlan]] | None:
        """At every program instant, per robot the sensor guards, the plan of the curtain that
        holds it (the sensor's one curtain, or on an interleaved sensor the robot's own:
        ``planners_for``, as the planner service plans them); or (with ``check``) None when the
        program does not fit its image (a pair's column near the image edge or the reference
        sheet, or flagged)."""
        planners = planners_for(cell, sensor_id)
        a, b = cell.sensor(sensor_id).reference.columns
        out = []
        for j in self.joints:
            by_robot = {}
            for planner in planners:
                plan = planner.plan(j, 0, target_capture_ns=0)
                owned = plan.owners >= 0
                g = EDGE_GUARD_COLUMNS
                if check and (plan.flagged or owned[:g].any() or owned[-g:].any() or owned[max(0, a - g):b + g].any() or not owned.any()):
                    return None
                by_robot.update({r: plan for r in plan.robots})
            out.append(by_robot)
        return out

    def seen(self, cfg: SensorConfig, plans: list[dict[str, CurtainPlan]], *, mapping: str = "prism") -> list[np.ndarray]:
        """Per robot, (n,) bool: the boundary point of each ray seen first by this sensor (none
        of a robot it does not guard). ``mapping``: a hit maps to the robot by the arbiter's
        prism distance (``prism``) or by its distance to the 3D convex hull of the robot's
        collision samples (``hull3d``, an alternative measured in docs/experiments.md)."""
        if mapping not in MAPPINGS:
            raise ValueError(f"mapping {mapping!r}: one of {MAPPINGS}")
        k = cfg.intrinsics
        sfw = np.linalg.inv(cfg.world_from_sensor)
        cam = cfg.world_from_sensor[:3, 3]
        out = []
        for rays in self.rays:
            seen = np.zeros(len(rays.k_zone), dtype=bool)
            out.append(seen)
            if rays.robot not in cfg.guards:
                continue
            for p in np.unique(rays.phase):
                idx = np.flatnonzero(rays.phase == p)
                plan = plans[p][rays.robot]
                world = rays.points[idx]
                s = world @ sfw[:3, :3].T + sfw[:3, 3]
                zc = s[..., 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    u = k.fx * s[..., 0] / zc + k.cx
                    v = k.fy * s[..., 1] / zc + k.cy
                ok = (zc > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
                col = np.clip(np.nan_to_num(u, nan=0.0), 0, k.width - 1).astype(np.int64)
                rng = plan.ranges_m[col]
                ok &= np.isfinite(rng)
                band = curtain_half_thickness_m(zc, math.radians(cfg.divergence_deg), cfg.baseline_m) + HAND_RADIUS_M
                cross = ok & (np.abs(np.hypot(s[..., 0], zc) - np.where(ok, rng, 0.0)) <= band)
                steps = np.arange(cross.shape[1])[None, :]
                cross &= steps <= rays.k_zone[idx][:, None]
                reach = plan.margin_m + self.cell.safety.position_uncertainty_m + DEFAULT_MAPPING_TOLERANCE_M
                mine = self.samples[p][rays.robot]
                others = np.concatenate([self.samples[p][r] for r in self.robots if r != rays.robot] + [self.elsewhere])
                body = mine @ sfw[:3, :3].T + sfw[:3, 3]
                support = (body[:, [0, 2]] @ _HULL_DIRECTIONS.T).max(axis=0)
                y_lo, y_hi = body[:, 1].min(), body[:, 1].max()
                facets = ConvexHull(mine).equations if mapping == "hull3d" else None  # (F, 4): n . x + d <= 0 inside
                for row, ray in enumerate(idx):
                    for kk in np.flatnonzero(cross[row]):
                        if facets is None:
                            x = s[row, kk]
                            across = max(float((x[[0, 2]] @ _HULL_DIRECTIONS.T - support).max()), 0.0)
                            along = max(y_lo - x[1], x[1] - y_hi, 0.0)
                            distance = math.hypot(across, along)
                        else:  # the largest facet distance: a lower bound of the distance to the hull, as the prism's
                            distance = max(float((facets[:, :3] @ world[row, kk] + facets[:, 3]).max()), 0.0)
                        if distance > reach + self.sampling_error[rays.robot] or self._hidden(cam, world[row, kk], others):
                            continue
                        seen[ray] = True
                        break
        return out

    def _hidden(self, cam: np.ndarray, x: np.ndarray, occluders: np.ndarray) -> bool:
        d = x - cam
        length = float(np.linalg.norm(d))
        d = d / length
        if len(occluders):
            rel = occluders - cam
            t = rel @ d
            near = (t > 0) & (t < length - OCCLUDER_RADIUS_M)
            if near.any() and np.min(np.linalg.norm(rel[near] - t[near, None] * d, axis=1)) < OCCLUDER_RADIUS_M:
                return True
        for wfb, size in self.boxes:  # slab test in the box's frame
            bfw = np.linalg.inv(wfb)
            o = bfw[:3, :3] @ cam + bfw[:3, 3]
            r = bfw[:3, :3] @ d
            with np.errstate(divide="ignore"):
                t1, t2 = (-size / 2 - o) / r, (size / 2 - o) / r
            lo, hi = np.max(np.minimum(t1, t2)), np.min(np.maximum(t1, t2))
            if lo <= hi and hi > 0 and lo < length - 1e-3:
                return True
        return False


def interleaved_misfits(ws: Workstation, cell: Cell, sensor_id: str, *, edges: bool = True) -> list[tuple[float, str, str]]:
    """Where the sensor's curtains, interleaved between its robots (``Cell.with_interleave``: each
    robot's own grown hull at its share of the frames, hence a larger margin), do not fit its
    image over the program: (instant s, robot, why) for each instant at which a robot's plan is
    flagged or owns a planned column within ``EDGE_GUARD_COLUMNS`` of the reference sheet (the
    driver reports such a robot ``uncovered``: the sheet hides what is behind it; the arbiter
    stops the robot) or (with ``edges``) of the image's edges (its hull runs out of the image:
    coverage lost, but nothing the driver reports). Empty: it fits."""
    il = Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[s for s in cell.doc.sensors if s.id == sensor_id]))).with_interleave()
    a, b = cell.sensor(sensor_id).reference.columns
    g = EDGE_GUARD_COLUMNS
    out = []
    for t, by_robot in zip(ws.phases_s, ws.plans(il, sensor_id, check=False)):
        for robot, plan in by_robot.items():
            owned = plan.owners >= 0
            planned = owned & np.isfinite(plan.ranges_m)
            why = ("flagged: " + "; ".join(plan.flagged.values()) if plan.flagged else
                   "on the reference sheet" if planned[max(0, a - g):b + g].any() else
                   "at the image's edge" if edges and (owned[:g].any() or owned[-g:].any()) else None)
            if why is not None:
                out.append((round(float(t), 3), robot, why))
    return out


def refit_interleaved(cell: Cell, ws: Workstation, sensor_id: str, *, reach_m: float = 1.0, step_m: float = 0.25,
                      strict: bool = True) -> tuple[SensorConfig, list[float], list[float]]:
    """A mount for the sensor whose interleaved curtains fit (``interleaved_misfits``) and whose
    pair curtain fits too (``Workstation.plans``, so the cell still runs without interleaving):
    the current mount when it fits; else, of the ceiling mounts within ``reach_m`` of it on a
    ``step_m`` grid at its height, aimed within 0.3 m of the pair's centre (0.8-1.2 m high),
    that fit, the nearest one whose interleaved curtains, with the workstation's other
    sensors', see as much of every robot's boundary as the current mount's do (the closed loop
    favours mounts near the arms: docs/experiments.md), or, when none does, the one that sees
    the most. Returns (its config, the boundary seen per robot with it, with the current mount). ``strict=False`` asks only what the driver reports
    (``interleaved_misfits`` without ``edges``), not the pair's curtain: a cell for interleaved
    curtains only. ValueError when no candidate fits."""
    src = cell.sensor(sensor_id)
    own = [s.id for s in cell.sensors if set(ws.robots) & set(s.guards) and s.id != sensor_id]
    il = cell.with_interleave()
    others = [Candidate(v, "", ws.seen(v, ws.plans(il, v.id, check=False))) for v in il.sensors if v.id in own]

    def seen(cfg: SensorConfig) -> list[float]:
        tri = Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[cfg]))).with_interleave()
        return fractions([Candidate(v, "", ws.seen(v, ws.plans(tri, v.id, check=False))) for v in tri.sensors] + others, len(ws.robots))

    def fits(cfg: SensorConfig) -> bool:
        trial = Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[cfg])))
        return not interleaved_misfits(ws, trial, cfg.id, edges=strict) and (not strict or ws.plans(trial, cfg.id) is not None)

    current = seen(src)
    if fits(src):
        return src, current, current
    w, h = cell.doc.cell.size_m
    centre = np.mean([cell.robot(r).base_xyz_m for r in ws.robots], axis=0)
    x0, y0, z0 = src.xyz_m
    found: list[tuple[float, tuple[float, float], SensorConfig, list[float]]] = []
    offsets = np.arange(-reach_m, reach_m + 1e-9, step_m)
    for dx in offsets:
        for dy in offsets:
            x, y = x0 + dx, y0 + dy
            if not (0.3 <= x <= w - 0.3 and 0.3 <= y <= h - 0.3):
                continue
            for ax in (-0.3, 0.0, 0.3):
                for ay in (-0.3, 0.0, 0.3):
                    for az in (0.8, AIM_Z_M, 1.2):
                        pose = aim_pose(np.array([x, y, z0]), np.array([centre[0] + ax, centre[1] + ay, az]))
                        cfg = src.model_copy(update=dict(xyz_m=(round(float(x), 4) + 0.0, round(float(y), 4) + 0.0, z0),
                                                         rpy_deg=tuple(round(v, 2) + 0.0 for v in rpy_deg_from_matrix(pose[:3, :3]))))
                        if fits(cfg):
                            f = seen(cfg)
                            found.append((round(math.hypot(dx, dy), 6), _key(f), cfg, f))
    if not found:
        raise ValueError(f"sensor {sensor_id}: no mount within {reach_m} m fits its interleaved curtains")
    keep = [c for c in found if all(a >= b for a, b in zip(c[3], current))]  # no robot sees less
    best = min(keep, key=lambda c: (c[0], tuple(-v for v in c[1]))) if keep else max(found, key=lambda c: c[1])
    return best[2], best[3], current


@dataclass
class Candidate:
    config: SensorConfig
    aim: str
    seen: list[np.ndarray]  # per robot of the workstation


def candidates(cell: Cell, ws: Workstation, template: SensorConfig, grid_m: float, ring_m: tuple[float, float], prefix: str) -> list[Candidate]:
    """Every ceiling mount on the grid around the workstation, aimed at the pair's centre or at
    an arm, that keeps the program in its image; with what each sees."""
    w, h = cell.doc.cell.size_m
    bases = {r: np.asarray(cell.robot(r).base_xyz_m, float) for r in ws.robots}
    centre = np.mean(list(bases.values()), axis=0)
    aims = {"pair": np.array([centre[0], centre[1], AIM_Z_M]), **{r: np.array([b[0], b[1], AIM_Z_M]) for r, b in bases.items()}}
    z = template.xyz_m[2]
    out = []
    n = 0
    for x in np.arange(0.3, w - 0.3 + 1e-9, grid_m):
        for y in np.arange(0.3, h - 0.3 + 1e-9, grid_m):
            if not ring_m[0] <= math.hypot(x - centre[0], y - centre[1]) <= ring_m[1]:
                continue
            for name, aim in aims.items():
                pose = aim_pose(np.array([x, y, z]), aim)
                cfg = template.model_copy(update=dict(id=f"{prefix}-cand{n}", xyz_m=(round(float(x), 4), round(float(y), 4), z),
                                                      rpy_deg=tuple(round(v, 4) + 0.0 for v in rpy_deg_from_matrix(pose[:3, :3]))))
                n += 1
                trial = Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[*cell.doc.sensors, cfg])))
                plans = ws.plans(trial, cfg.id)
                if plans is not None:
                    out.append(Candidate(cfg, name, ws.seen(cfg, plans)))
    return out


def fractions(chosen: list[Candidate], n_robots: int) -> list[float]:
    out = []
    for i in range(n_robots):
        seen = np.logical_or.reduce([c.seen[i] for c in chosen]) if chosen else np.zeros(0, bool)
        out.append(float(seen.mean()) if len(seen) else 0.0)
    return out


def _key(f: list[float]) -> tuple[float, float]:
    return (min(f), sum(f))


def select(cands: list[Candidate], n: int, n_robots: int) -> list[Candidate]:
    """n candidates: greedily for the worst robot (then the mean), then single swaps while any helps."""
    chosen: list[Candidate] = []
    for _ in range(n):
        chosen.append(max((c for c in cands if c not in chosen), key=lambda c: _key(fractions([*chosen, c], n_robots))))
    improved = True
    while improved:
        improved = False
        best = _key(fractions(chosen, n_robots))
        for i in range(n):
            for c in cands:
                if c in chosen:
                    continue
                trial = [*chosen[:i], c, *chosen[i + 1:]]
                k = _key(fractions(trial, n_robots))
                if k > best:
                    chosen, best, improved = trial, k, True
    return chosen


def write_cell(cell: Cell, placed: dict[str, list[SensorConfig]], out: Path, name: str, note: str) -> str:
    """The cell file's text with each workstation's sensors replaced by the placed ones (their
    first sensor's table, comments dropped, with the new id and pose); validated, then written."""
    doc = tomlkit.parse(Path(cell.path).read_text(encoding="utf-8"))
    sensors = doc["sensors"]
    tables = list(sensors)
    replaced = {s.id for cfgs in placed.values() for s in cfgs}
    keep, new = [], []
    for ws, cfgs in placed.items():
        robots = {r.id for r in cell.robots if r.workstation == ws}
        mine = [t for t in tables if robots & set(t["guards"])]
        template = mine[0]
        for cfg in cfgs:
            t = tomlkit.table()
            for key, value in template.unwrap().items():  # the template's values without its comments
                if isinstance(value, dict):
                    inline = tomlkit.inline_table()
                    inline.update(value)
                    value = inline
                t[key] = value
            t["id"], t["xyz_m"], t["rpy_deg"] = cfg.id, list(cfg.xyz_m), list(cfg.rpy_deg)
            new.append(t)
    placed_ws_robots = {r.id for r in cell.robots if r.workstation in placed}
    keep = [t for t in tables if not (placed_ws_robots & set(t["guards"])) and t["id"] not in replaced]
    aot = tomlkit.aot()
    for t in [*keep, *new]:
        aot.append(t)
    doc["sensors"] = aot
    doc["cell"]["name"] = name
    doc["cell"]["prefix"] = f"plcsafe/{name.replace('-', '')}"
    text = "".join(f"# {line}\n".replace("# \n", "#\n") for line in note.splitlines()) + tomlkit.dumps(doc)
    out.write_text(text, encoding="utf-8")
    load_cell(out)  # the project's loader must accept it
    return text


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe instrument-cell", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--per-workstation", type=int, required=True, help="PLCs per workstation")
    ap.add_argument("--rays", type=int, default=120, help="boundary points (reaches) per robot, default 120")
    ap.add_argument("--seed", type=int, default=7, help="of the rays (default 7: not the coverage bench's seed 1)")
    ap.add_argument("--grid", type=float, default=0.35, help="candidate mount grid step, m")
    ap.add_argument("--ring", type=float, nargs=2, default=(1.6, 4.2), metavar=("MIN", "MAX"), help="mounts this far from the workstation's centre, m")
    ap.add_argument("--out", default=None, help="write the proposal into this cell file (a copy of --cell)")
    ap.add_argument("--name", default=None, help="the new cell's name (default: the file's stem)")
    ap.add_argument("--current", action="store_true", help="only score the cell's own sensors and exit")
    ap.add_argument("--interleave", action="store_true", help="with --current: interleave = true on every sensor guarding two or more robots (one curtain per robot, in turn)")
    ap.add_argument("--mapping", choices=MAPPINGS, default="prism", help="with --current: how a hit maps to a robot (default: the arbiter's prism)")
    ap.add_argument("--loose", action="store_true",
                    help="with --refit-interleaved: fit only what the driver reports uncovered (the sheet, flagged), not the image's edges nor the pair's curtain")
    ap.add_argument("--refit-interleaved", action="store_true",
                    help="move each sensor whose curtains, interleaved between its robots, do not fit its image to the nearest mount that fits and sees as much (with --out: written there)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.refit_interleaved:
        return _refit_main(args)
    if args.per_workstation < 1 and not args.current:
        ap.error("--per-workstation must be >= 1")
    if (args.interleave or args.mapping != "prism") and not args.current:
        ap.error("--interleave and --mapping score a cell's own sensors: give --current")
    cell = load_cell(args.cell)
    scored = cell.with_interleave() if args.interleave else cell
    t0 = time.monotonic()
    report: dict[str, Any] = {"cell": str(cell.path), "per_workstation": args.per_workstation, "rays_per_robot": args.rays, "seed": args.seed,
                              "interleave": args.interleave, "mapping": args.mapping}
    placed: dict[str, list[SensorConfig]] = {}
    wss = sorted({r.workstation for r in cell.robots if r.workstation is not None})
    for wsid in wss:
        robots = [r.id for r in cell.robots if r.workstation == wsid]
        ws = Workstation(cell, robots, args.rays, args.seed)
        own = [s for s in scored.sensors if set(robots) & set(s.guards)]
        current = []
        for s in own:
            current.append(Candidate(s, "as configured", ws.seen(s, ws.plans(scored, s.id, check=False), mapping=args.mapping)))
        entry: dict[str, Any] = {"robots": robots, "rays": [len(r.k_zone) for r in ws.rays],
                                 "current": {"sensors": [s.id for s in own], "seen": dict(zip(robots, (round(f, 4) for f in fractions(current, len(robots)))))}}
        if not args.current:
            prefix = own[0].id if own else f"plc-{wsid.lower()}"
            cands = candidates(cell, ws, own[0], args.grid, tuple(args.ring), prefix)
            chosen = select(cands, args.per_workstation, len(robots))
            cfgs = [c.config.model_copy(update=dict(id=prefix if i == 0 else f"{prefix}-{i + 1}")) for i, c in enumerate(chosen)]
            placed[wsid] = cfgs
            steps = [dict(zip(robots, (round(f, 4) for f in fractions(chosen[:i + 1], len(robots))))) for i in range(len(chosen))]
            entry.update(candidates=len(cands), placed=[{"id": c.id, "xyz_m": list(c.xyz_m), "rpy_deg": list(c.rpy_deg), "aim": ch.aim, "seen_cumulative": st}
                                                        for c, ch, st in zip(cfgs, chosen, steps)])
        report[wsid] = entry
    report["elapsed_s"] = round(time.monotonic() - t0, 1)
    if args.out and placed:
        out = Path(args.out)
        name = args.name or out.stem
        lines = [f"{name}: {cell.name} with {args.per_workstation} PLC(s) per workstation placed by",
                 f"plcsafe instrument-cell --cell {args.cell} --per-workstation {args.per_workstation} --rays {args.rays} --seed {args.seed} --grid {args.grid} --ring {args.ring[0]} {args.ring[1]}",
                 "(deploy/instrument/cellplace.py; docs/instrumentation.md): the fraction of each robot's protective boundary",
                 "some curtain meets first, per robot:"]
        for wsid in placed:
            lines.append(f"  workstation {wsid}: " + ", ".join(f"{p['id']} ({p['aim']})" for p in report[wsid]["placed"])
                         + " -> " + ", ".join(f"{r} {100 * v:.0f} %" for r, v in report[wsid]["placed"][-1]["seen_cumulative"].items()))
        lines.append(f"The rest is {Path(cell.path).name} as written (its comments on the sensors describe its own mounts, not these).")
        write_cell(cell, placed, out, name, "\n".join(lines))
        report["written"] = str(out)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for wsid in wss:
            e = report[wsid]
            print(f"workstation {wsid}: current {e['current']['sensors']} sees {e['current']['seen']}")
            for p in e.get("placed", []):
                print(f"  {p['id']}: xyz_m {p['xyz_m']} rpy_deg {p['rpy_deg']} aimed at {p['aim']} -> {p['seen_cumulative']}")
            if "candidates" in e:
                print(f"  ({e['candidates']} candidate mounts kept the program in view)")
        print(f"{report['elapsed_s']} s" + (f"; wrote {report['written']}" if "written" in report else ""))
    return 0


def _refit_main(args: argparse.Namespace) -> int:
    """``--refit-interleaved``: every sensor of every workstation in the file's order, each
    refitted with the ones before it already moved; the poses written into a copy of the cell
    (``with_sensor_pose``: the rest of the file, comments included, as written)."""
    cell = load_cell(args.cell)
    t0 = time.monotonic()
    report: dict[str, Any] = {"cell": str(cell.path), "rays_per_robot": args.rays, "seed": args.seed, "loose": args.loose, "sensors": []}
    for wsid in sorted({r.workstation for r in cell.robots if r.workstation is not None}):
        robots = [r.id for r in cell.robots if r.workstation == wsid]
        ws = Workstation(cell, robots, args.rays, args.seed)
        for sid in [s.id for s in cell.sensors if set(robots) & set(s.guards)]:
            misfits = interleaved_misfits(ws, cell, sid, edges=not args.loose)
            cfg, seen, before = refit_interleaved(cell, ws, sid, strict=not args.loose)
            cell = Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[cfg if s.id == sid else s for s in cell.doc.sensors])))
            report["sensors"].append({"id": sid, "workstation": wsid, "misfits_before": len(misfits),
                                      "xyz_m": list(cfg.xyz_m), "rpy_deg": list(cfg.rpy_deg), "seen_before": dict(zip(robots, (round(v, 4) for v in before))),
                                      "seen": dict(zip(robots, (round(v, 4) for v in seen)))})
    report["elapsed_s"] = round(time.monotonic() - t0, 1)
    if args.out:
        text = Path(cell.path).read_text(encoding="utf-8")
        for s in report["sensors"]:
            if s["misfits_before"]:
                text = with_sensor_pose(text, s["id"], cell.sensor(s["id"]).world_from_sensor, path=str(cell.path))
        out = Path(args.out)
        out.write_text(text, encoding="utf-8")
        load_cell(out)
        report["written"] = str(out)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for s in report["sensors"]:
            what = f"moved to xyz_m {s['xyz_m']} rpy_deg {s['rpy_deg']}" if s["misfits_before"] else "fits as mounted"
            print(f"{s['id']}: {s['misfits_before']} program instants misfit interleaved; {what}; boundary seen {s['seen_before']} -> {s['seen']}")
        print(f"{report['elapsed_s']} s" + (f"; wrote {report['written']}" if "written" in report else ""))
    return 0


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
