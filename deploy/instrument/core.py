"""Where to mount the PLCs: geometry, the paper's coverage score and four searches over it.

The model is the paper's top-down view (Section IV-A, Algorithm 1): robots are convex
4-vertex polygons fixed in the world, each PLC is a 2D pose ``(x, y, theta)`` on a discrete
grid with a field of view (a fan of half-angle ``fov/2`` and radius ``range_m``).

Score of a configuration of M poses (the paper's Algorithm 1, one reading made explicit):

* PLCs are processed in ascending grid-index order. Algorithm 1 leaves the order open, and
  the score depends on it when two PLCs see the same two corners of a robot (only the first
  one's angle counts); fixing it makes the score a function of the set of poses, so
  ``exhaustive`` over combinations is exact ground truth for the random searches.
* A robot is *in the field of view* of a PLC when both of its two corners closest to the
  PLC lie inside the fan and within range (and, with occlusion on, neither is hidden behind
  any robot polygon). A PLC placed on or inside a robot's footprint sees nothing.
* For each robot in view, if either of those two corners is not yet observed by an earlier
  PLC, the angle they subtend at the PLC is added and both are marked observed.
* After all PLCs, ``full_robot_bonus`` (10 in the paper) is added once per robot whose four
  corners are all observed.

Coverage is reported under three measures (see ``Coverage``):

* *observed*, the paper's: the share of robot corners Algorithm 1's model marks observed
  (the two closest corners of every robot in some PLC's view). This is what the paper
  reports as coverage, and what ``plcsafe instrument`` and the bench call coverage.
* *line of sight*: corners some PLC can really see: inside a fan, within range, not hidden
  by the robot's own body and not behind another robot (whether or not the score ignores
  occlusion).
* *in fan*: inside a fan and within range, every body taken as transparent (an upper bound
  of the other two, not a physical quantity).

Three objectives can be maximised: ``paper`` (Algorithm 1's score), ``observed`` (the
observed corner count) and ``visible`` (the line-of-sight corner count); the last two break
ties by the paper score. ``max_corners`` finds the exact grid optimum of any corner count.

This module is pure: numpy and ``math`` only, no file, terminal or plot I/O. Progress is
reported through an optional callback. The scalar ``score_paper`` path and the vectorised
tables are written with the same floating-point operations in the same order, so ``paper``
and ``fast`` agree bit for bit.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

# Samples are drawn in fixed-size batches by every random method: numpy's bounded-integer
# generator buffers 32-bit halves within one call, so the stream depends on the chunking.
SAMPLE_BATCH = 65536
FULL_MASK = 0b1111
OBJECTIVES = ("paper", "observed", "visible")
_POPCOUNT = np.array([bin(m).count("1") for m in range(16)], dtype=np.int64)

Progress = Callable[[int, int], None]
"""Progress callback ``(done, total)``; the core never prints."""


class InstrumentError(ValueError):
    """A problem or search request that cannot be evaluated (bad shapes, bad counts)."""


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class Problem:
    """Immutable instrumentation problem: robots, PLC field of view, pose grid, score rules.

    Attributes:
        robots_xy_m: (R, 4, 2) float64 robot corners in the world frame, counter-clockwise.
        cell_size_m: (width, height) of the cell; the world frame has its origin at a corner.
        fov_rad: full horizontal field-of-view angle of a PLC, in (0, pi).
        range_m: maximum distance at which a PLC still sees a corner.
        x_m, y_m: (nx,), (ny,) grid positions, cell boundary included.
        theta_rad: (nt,) grid headings over [0, 2 pi); 0 faces +x, counter-clockwise.
        cos_theta, sin_theta: (nt,) tables of the headings, shared by every evaluation path.
        full_robot_bonus: added once per robot whose four corners are all observed.
        occlusion: if True, a corner hidden behind a robot polygon is not in view.
        objective: "paper" (Algorithm 1's score), "observed" (corners Algorithm 1 marks
            observed) or "visible" (corners in line of sight); the last two break ties by
            the paper score (see ``score_batch``).
    """

    robots_xy_m: np.ndarray
    cell_size_m: tuple[float, float]
    fov_rad: float
    range_m: float
    x_m: np.ndarray
    y_m: np.ndarray
    theta_rad: np.ndarray
    cos_theta: np.ndarray
    sin_theta: np.ndarray
    full_robot_bonus: float = 10.0
    occlusion: bool = False
    objective: str = "paper"

    @property
    def n_robots(self) -> int:
        """Number of robots R."""
        return int(self.robots_xy_m.shape[0])

    @property
    def n_poses(self) -> int:
        """Number of grid poses P = nx * ny * nt."""
        return int(self.x_m.size * self.y_m.size * self.theta_rad.size)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """(nx, ny, nt)."""
        return (int(self.x_m.size), int(self.y_m.size), int(self.theta_rad.size))

    @property
    def tan_half_fov(self) -> float:
        """tan(fov/2), the fan test's slope."""
        return math.tan(self.fov_rad / 2.0)


def make_problem(
    robots_xy_m: np.ndarray | Sequence,
    cell_size_m: tuple[float, float],
    fov_rad: float,
    range_m: float,
    grid_steps: tuple[int, int, int],
    *,
    full_robot_bonus: float = 10.0,
    occlusion: bool = False,
    objective: str = "paper",
) -> Problem:
    """Build a Problem from robot corners (R, 4, 2) in metres and grid steps (nx, ny, nt).

    Corners are reordered counter-clockwise; robots must be convex with non-zero area. x and
    y steps span the cell including both boundaries; theta steps split [0, 2 pi) evenly.
    """
    robots = np.asarray(robots_xy_m, dtype=np.float64)
    if robots.ndim != 3 or robots.shape[1:] != (4, 2) or robots.shape[0] < 1:
        raise InstrumentError(f"robots_xy_m must be (R, 4, 2) with R >= 1, got {robots.shape}")
    if not 0.0 < fov_rad < math.pi:
        raise InstrumentError(f"fov_rad must be in (0, pi), got {fov_rad}")
    if objective not in OBJECTIVES:
        raise InstrumentError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if not range_m > 0.0:
        raise InstrumentError(f"range_m must be > 0, got {range_m}")
    nx, ny, nt = (int(s) for s in grid_steps)
    if nx < 1 or ny < 1 or nt < 1:
        raise InstrumentError(f"grid steps must be >= 1, got {grid_steps}")
    width_m, height_m = (float(v) for v in cell_size_m)
    ccw = np.empty_like(robots)
    for r, quad in enumerate(robots):
        area2 = _signed_area2(quad)
        if abs(area2) < 1e-12:
            raise InstrumentError(f"robot {r} has zero area: {quad.tolist()}")
        ccw[r] = quad if area2 > 0 else quad[::-1]
        if not _is_convex_ccw(ccw[r]):
            raise InstrumentError(f"robot {r} is not a convex polygon: {quad.tolist()}")
    x_m = np.linspace(0.0, width_m, nx) if nx > 1 else np.array([width_m / 2.0])
    y_m = np.linspace(0.0, height_m, ny) if ny > 1 else np.array([height_m / 2.0])
    theta = np.array([2.0 * math.pi * k / nt for k in range(nt)])
    ccw.setflags(write=False)
    for arr in (x_m, y_m, theta):
        arr.setflags(write=False)
    cos_t = np.array([math.cos(t) for t in theta.tolist()])
    sin_t = np.array([math.sin(t) for t in theta.tolist()])
    cos_t.setflags(write=False)
    sin_t.setflags(write=False)
    return Problem(
        robots_xy_m=ccw,
        cell_size_m=(width_m, height_m),
        fov_rad=float(fov_rad),
        range_m=float(range_m),
        x_m=x_m,
        y_m=y_m,
        theta_rad=theta,
        cos_theta=cos_t,
        sin_theta=sin_t,
        full_robot_bonus=float(full_robot_bonus),
        occlusion=bool(occlusion),
        objective=objective,
    )


def _signed_area2(quad: np.ndarray) -> float:
    x, y = quad[:, 0], quad[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _is_convex_ccw(quad: np.ndarray) -> bool:
    for k in range(4):
        a, b, c = quad[k], quad[(k + 1) % 4], quad[(k + 2) % 4]
        if (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) <= 0.0:
            return False
    return True


def pose_index(problem: Problem, ix: int, iy: int, it: int) -> int:
    """Flat pose index of grid cell (ix, iy, it); x-major, theta fastest."""
    _, ny, nt = problem.grid_shape
    return (ix * ny + iy) * nt + it


def pose_cells(problem: Problem, pose_indices: np.ndarray) -> np.ndarray:
    """(..., 3) int64 grid cells (ix, iy, it) of flat pose indices (...)."""
    _, ny, nt = problem.grid_shape
    idx = np.asarray(pose_indices, dtype=np.int64)
    return np.stack([idx // (ny * nt), (idx // nt) % ny, idx % nt], axis=-1)


def world_poses(problem: Problem, pose_indices: np.ndarray) -> np.ndarray:
    """(M, 3) float64 world poses (x_m, y_m, theta_rad) of M flat pose indices."""
    cells = pose_cells(problem, np.asarray(pose_indices).reshape(-1))
    return np.stack(
        [problem.x_m[cells[:, 0]], problem.y_m[cells[:, 1]], problem.theta_rad[cells[:, 2]]], axis=1
    )


# --------------------------------------------------------------------------- scalar geometry
# The scalar helpers below are the literal per-sample path used by ``paper``. The vectorised
# ``precompute`` repeats the same expressions on arrays; keep both in step.


def _point_in_robot(px: float, py: float, quad: np.ndarray) -> bool:
    """True if the point is inside or on the boundary of a CCW convex quad."""
    for k in range(4):
        qx, qy = float(quad[k, 0]), float(quad[k, 1])
        ex = float(quad[(k + 1) % 4, 0]) - qx
        ey = float(quad[(k + 1) % 4, 1]) - qy
        if ex * (py - qy) - ey * (px - qx) < 0.0:
            return False
    return True


def _segment_hidden_by(px: float, py: float, cx: float, cy: float, quad: np.ndarray) -> bool:
    """True if the segment PLC -> corner passes through the interior of a CCW convex quad.

    Separating-axis test: the segment and the quad's interior are disjoint iff one of the
    quad's edge lines or the segment's own line has both on one side (touching allowed), so
    grazing a corner does not hide, and passing exactly through two corners does.
    """
    for k in range(4):
        qx, qy = float(quad[k, 0]), float(quad[k, 1])
        ex = float(quad[(k + 1) % 4, 0]) - qx
        ey = float(quad[(k + 1) % 4, 1]) - qy
        if ex * (py - qy) - ey * (px - qx) <= 0.0 and ex * (cy - qy) - ey * (cx - qx) <= 0.0:
            return False
    sx = cx - px
    sy = cy - py
    sides = [sx * (float(quad[i, 1]) - py) - sy * (float(quad[i, 0]) - px) for i in range(4)]
    if all(s >= 0.0 for s in sides) or all(s <= 0.0 for s in sides):
        return False
    return True


def _corner_in_fan(problem: Problem, dx: float, dy: float, c: float, s: float) -> bool:
    """True if the world offset (dx, dy) PLC -> corner lies in the fan and within range."""
    u = c * dx + s * dy
    v = c * dy - s * dx
    if not u > 0.0:
        return False
    if abs(v) > u * problem.tan_half_fov:
        return False
    return dx * dx + dy * dy <= problem.range_m * problem.range_m


def _robot_view(
    problem: Problem, px: float, py: float, c: float, s: float, r: int
) -> tuple[bool, int, float]:
    """(in_view, mask of the two closest corners, angle they subtend) of robot r.

    The PLC is at (px, py) in the world with heading cosine c and sine s, not in a robot.
    """
    robots = problem.robots_xy_m
    quad = robots[r]
    offsets = [(float(quad[k, 0]) - px, float(quad[k, 1]) - py) for k in range(4)]
    d2 = [dx * dx + dy * dy for dx, dy in offsets]
    a, b = sorted(range(4), key=lambda k: (d2[k], k))[:2]
    a, b = min(a, b), max(a, b)
    mask = (1 << a) | (1 << b)
    for k in (a, b):
        dx, dy = offsets[k]
        if not _corner_in_fan(problem, dx, dy, c, s):
            return (False, mask, 0.0)
        if problem.occlusion:
            cx, cy = float(quad[k, 0]), float(quad[k, 1])
            if any(_segment_hidden_by(px, py, cx, cy, q) for q in robots):
                return (False, mask, 0.0)
    (ax, ay), (bx, by) = offsets[a], offsets[b]
    cross = ax * by - ay * bx
    dot = ax * bx + ay * by
    return (True, mask, math.atan2(abs(cross), dot))


def score_paper(problem: Problem, pose_indices: Sequence[int]) -> float:
    """Algorithm 1's score of one configuration, computed from the geometry (no tables).

    Args:
        pose_indices: M flat grid pose indices, any order (they are processed sorted).
    """
    observed = [0] * problem.n_robots
    total = 0.0
    _, ny, nt = problem.grid_shape
    for pose in sorted(int(p) for p in pose_indices):
        ix, iy, it = pose // (ny * nt), (pose // nt) % ny, pose % nt
        px, py = float(problem.x_m[ix]), float(problem.y_m[iy])
        c, s = float(problem.cos_theta[it]), float(problem.sin_theta[it])
        if any(_point_in_robot(px, py, quad) for quad in problem.robots_xy_m):
            continue  # a PLC on a robot's footprint sees nothing
        for r in range(problem.n_robots):
            in_view, mask, angle = _robot_view(problem, px, py, c, s, r)
            if in_view and mask & ~observed[r]:
                total += angle
                observed[r] |= mask
    for r in range(problem.n_robots):
        if observed[r] == FULL_MASK:
            total += problem.full_robot_bonus
    return total


# --------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class PoseTables:
    """Per-pose, per-robot quantities precomputed once for a Problem (the "data").

    Attributes:
        in_view: (P, R) bool, the robot's two closest corners are in view (score's rule).
        pair_mask: (P, R) uint8, bit k set for each of the two closest corners.
        angle_rad: (P, R) float64, angle subtended by those corners; 0 where not in view.
        visible_mask: (P, R) uint8, corners truly visible (fan, range, no body in the way).
        visible_mask_no_occlusion: (P, R) uint8, the same ignoring other robots' bodies.
        fan_mask: (P, R) uint8, corners inside the fan and within range, every body ignored.
    """

    in_view: np.ndarray
    pair_mask: np.ndarray
    angle_rad: np.ndarray
    visible_mask: np.ndarray
    visible_mask_no_occlusion: np.ndarray
    fan_mask: np.ndarray

    def observed_mask(self) -> np.ndarray:
        """(P, R) uint8: the corners Algorithm 1 marks observed from each pose alone."""
        return np.where(self.in_view, self.pair_mask, 0).astype(np.uint8)


def _hidden_table(px: np.ndarray, py: np.ndarray, robots: np.ndarray) -> np.ndarray:
    """(P, R, 4) bool: segment pose -> corner passes through some robot's interior."""
    cx = robots[None, :, :, 0]
    cy = robots[None, :, :, 1]
    pxe = px[:, None, None]
    pye = py[:, None, None]
    hidden = np.zeros((px.size, robots.shape[0], 4), dtype=bool)
    for quad in robots:
        separated = np.zeros(hidden.shape, dtype=bool)
        for k in range(4):
            qx, qy = float(quad[k, 0]), float(quad[k, 1])
            ex = float(quad[(k + 1) % 4, 0]) - qx
            ey = float(quad[(k + 1) % 4, 1]) - qy
            side_p = ex * (pye - qy) - ey * (pxe - qx) <= 0.0
            side_c = ex * (cy - qy) - ey * (cx - qx) <= 0.0
            separated |= side_p & side_c
        sx = cx - pxe
        sy = cy - pye
        sides = [sx * (float(quad[i, 1]) - pye) - sy * (float(quad[i, 0]) - pxe) for i in range(4)]
        all_pos = (sides[0] >= 0.0) & (sides[1] >= 0.0) & (sides[2] >= 0.0) & (sides[3] >= 0.0)
        all_neg = (sides[0] <= 0.0) & (sides[1] <= 0.0) & (sides[2] <= 0.0) & (sides[3] <= 0.0)
        hidden |= ~(separated | all_pos | all_neg)
    return hidden


def precompute(problem: Problem, *, chunk_poses: int = 8192) -> PoseTables:
    """Evaluate every grid pose against every robot once; see PoseTables for the shapes."""
    n_poses, n_robots = problem.n_poses, problem.n_robots
    robots = problem.robots_xy_m
    all_cells = pose_cells(problem, np.arange(n_poses))
    in_view = np.zeros((n_poses, n_robots), dtype=bool)
    pair_mask = np.zeros((n_poses, n_robots), dtype=np.uint8)
    angle = np.zeros((n_poses, n_robots), dtype=np.float64)
    visible = np.zeros((n_poses, n_robots), dtype=np.uint8)
    visible_free = np.zeros((n_poses, n_robots), dtype=np.uint8)
    fan = np.zeros((n_poses, n_robots), dtype=np.uint8)
    bits = (1 << np.arange(4)).astype(np.uint8)
    range2 = problem.range_m * problem.range_m
    tan_half = problem.tan_half_fov
    for start in range(0, n_poses, chunk_poses):
        cells = all_cells[start : start + chunk_poses]
        px = problem.x_m[cells[:, 0]]
        py = problem.y_m[cells[:, 1]]
        c = problem.cos_theta[cells[:, 2]][:, None, None]
        s = problem.sin_theta[cells[:, 2]][:, None, None]
        blind = np.zeros(px.size, dtype=bool)
        for quad in robots:
            inside = np.ones(px.size, dtype=bool)
            for k in range(4):
                qx, qy = float(quad[k, 0]), float(quad[k, 1])
                ex = float(quad[(k + 1) % 4, 0]) - qx
                ey = float(quad[(k + 1) % 4, 1]) - qy
                inside &= ~(ex * (py - qy) - ey * (px - qx) < 0.0)
            blind |= inside
        dx = robots[None, :, :, 0] - px[:, None, None]  # (p, R, 4)
        dy = robots[None, :, :, 1] - py[:, None, None]
        d2 = dx * dx + dy * dy
        u = c * dx + s * dy
        v = c * dy - s * dx
        in_fan = (u > 0.0) & ~(np.abs(v) > u * tan_half) & (d2 <= range2) & ~blind[:, None, None]
        # hidden: behind any body, the corner's own included (the far corners of a box).
        hidden = _hidden_table(px, py, robots)
        self_hidden = np.zeros_like(hidden)
        for r in range(n_robots):
            self_hidden[:, r, :] = _hidden_table(px, py, robots[r : r + 1])[:, 0, :]
        sl = slice(start, start + px.size)
        visible[sl] = np.sum(np.where(in_fan & ~hidden, bits, 0), axis=2, dtype=np.uint8)
        visible_free[sl] = np.sum(np.where(in_fan & ~self_hidden, bits, 0), axis=2, dtype=np.uint8)
        fan[sl] = np.sum(np.where(in_fan, bits, 0), axis=2, dtype=np.uint8)
        # Two closest corners, ties broken by corner index (stable), as in score_paper.
        order = np.argsort(d2, axis=2, kind="stable")
        ka = np.minimum(order[:, :, 0], order[:, :, 1])
        kb = np.maximum(order[:, :, 0], order[:, :, 1])
        take = lambda arr, k: np.take_along_axis(arr, k[:, :, None], axis=2)[:, :, 0]  # noqa: E731
        ok = take(in_fan, ka) & take(in_fan, kb)
        if problem.occlusion:
            ok &= ~take(hidden, ka) & ~take(hidden, kb)
        ax, ay = take(dx, ka), take(dy, ka)
        bx, by = take(dx, kb), take(dy, kb)
        cross = ax * by - ay * bx
        dot = ax * bx + ay * by
        # math.atan2 on every element, not np.arctan2: numpy may use a SIMD arctan2 whose
        # last bit differs from libm's, and paper/fast must agree exactly.
        ang = np.array(
            [math.atan2(abs(cr), dt) for cr, dt in zip(cross.ravel().tolist(), dot.ravel().tolist())],
            dtype=np.float64,
        ).reshape(cross.shape)
        in_view[sl] = ok
        pair_mask[sl] = ((1 << ka) | (1 << kb)).astype(np.uint8)
        angle[sl] = np.where(ok, ang, 0.0)
    for arr in (in_view, pair_mask, angle, visible, visible_free, fan):
        arr.setflags(write=False)
    return PoseTables(in_view, pair_mask, angle, visible, visible_free, fan)


@dataclass(frozen=True)
class _FlatTables:
    """PoseTables flattened to (P * R,) for gathers at ``pose * R + robot``."""

    view_mask: np.ndarray  # uint8: the pair mask where the robot is in view, else 0
    angle: np.ndarray  # float64
    visible: np.ndarray  # uint8


def _flatten(tables: PoseTables) -> _FlatTables:
    view = np.where(tables.in_view, tables.pair_mask, 0).astype(np.uint8).ravel()
    return _FlatTables(view, tables.angle_rad.ravel(), tables.visible_mask.ravel())


# --------------------------------------------------------------------------- scoring


def _check_samples(problem: Problem, samples: np.ndarray) -> np.ndarray:
    arr = np.asarray(samples)
    if arr.ndim != 2 or arr.shape[1] < 1 or not np.issubdtype(arr.dtype, np.integer):
        raise InstrumentError(f"samples must be (K, M) integer pose indices, got {arr.shape} {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= problem.n_poses):
        raise InstrumentError(f"pose indices must be in [0, {problem.n_poses}), got [{arr.min()}, {arr.max()}]")
    return arr.astype(np.int64, copy=False)


def score_batch(problem: Problem, tables: PoseTables, samples: np.ndarray) -> np.ndarray:
    """(K,) float64 scores of K configurations given as (K, M) int flat pose indices.

    With the "paper" objective: the same arithmetic, in the same order, as ``score_paper``.
    With "observed": the number of robot corners Algorithm 1 marks observed (the union of
    the two closest corners of every robot in some PLC's view: the paper's coverage), plus
    the paper score divided by an upper bound of it plus one, so the paper's score only
    breaks ties between configurations that observe equally many corners.
    With "visible": the same with the corners truly visible (fan, range, line of sight).
    Rows are sorted first (the scoring order).
    """
    samples = np.sort(_check_samples(problem, samples), axis=1)
    return _score_sorted(problem, _flatten(tables), samples)


def _score_sorted(problem: Problem, flat: _FlatTables, samples: np.ndarray) -> np.ndarray:
    n_cfg, n_plcs = samples.shape
    n_robots = problem.n_robots
    total = np.zeros(n_cfg, dtype=np.float64)
    observed = np.zeros((n_robots, n_cfg), dtype=np.uint8)
    for j in range(n_plcs):
        base = samples[:, j] * n_robots
        for r in range(n_robots):
            idx = base + r
            mask = flat.view_mask[idx]
            add = (mask & ~observed[r]) != 0
            # Adding 0.0 leaves a float unchanged, so this is the scalar loop's exact sum.
            total += np.where(add, flat.angle[idx], 0.0)
            observed[r] |= mask
    for r in range(n_robots):
        total += np.where(observed[r] == FULL_MASK, problem.full_robot_bonus, 0.0)
    if problem.objective == "paper":
        return total
    seen = np.zeros(n_cfg, dtype=np.int64)
    for r in range(n_robots):
        if problem.objective == "observed":
            union = observed[r]
        else:
            union = np.zeros(n_cfg, dtype=np.uint8)
            for j in range(n_plcs):
                union |= flat.visible[samples[:, j] * n_robots + r]
        seen += _POPCOUNT[union]
    paper_bound = n_plcs * n_robots * math.pi + n_robots * problem.full_robot_bonus
    return seen + total / (paper_bound + 1.0)


# --------------------------------------------------------------------------- searches


@dataclass(frozen=True)
class SearchResult:
    """Best configuration found by a search.

    Attributes:
        method: "paper", "fast", "exhaustive" or "anneal".
        pose_indices: (M,) int64 flat grid pose indices, ascending (the scoring order).
        score: the configuration's score (radians plus bonuses).
        evaluations: number of configurations scored.
    """

    method: str
    pose_indices: np.ndarray
    score: float
    evaluations: int


def sample_batches(n_poses: int, n_plcs: int, n_samples: int, seed: int) -> Iterator[np.ndarray]:
    """Yield the random configurations of ``paper`` and ``fast``: (b, M) int64 batches.

    Both methods draw from this one generator so that the same seed gives the same samples.
    """
    rng = np.random.default_rng(seed)
    done = 0
    while done < n_samples:
        size = min(SAMPLE_BATCH, n_samples - done)
        yield rng.integers(0, n_poses, size=(size, n_plcs), dtype=np.int64)
        done += size


def _check_counts(n_plcs: int, n_samples: int | None = None) -> None:
    if n_plcs < 1:
        raise InstrumentError(f"number of PLCs must be >= 1, got {n_plcs}")
    if n_samples is not None and n_samples < 1:
        raise InstrumentError(f"number of samples must be >= 1, got {n_samples}")


def search_paper(
    problem: Problem, n_plcs: int, n_samples: int, seed: int, progress: Progress | None = None
) -> SearchResult:
    """Algorithm 1 as written: score n uniform samples of M grid poses from the geometry."""
    _check_counts(n_plcs, n_samples)
    if problem.objective != "paper":
        raise InstrumentError(f"the paper method scores Algorithm 1 only, not the {problem.objective!r} objective")
    best_score, best = -math.inf, None
    done = 0
    for batch in sample_batches(problem.n_poses, n_plcs, n_samples, seed):
        for i, row in enumerate(batch.tolist()):
            score = score_paper(problem, row)
            if score > best_score:  # strict: the first sample of equal score is kept
                best_score, best = score, sorted(row)
            if progress and i % 1024 == 1023:
                progress(done + i + 1, n_samples)
        done += batch.shape[0]
        if progress:
            progress(done, n_samples)
    return SearchResult("paper", np.array(best, dtype=np.int64), best_score, n_samples)


def search_fast(
    problem: Problem,
    tables: PoseTables,
    n_plcs: int,
    n_samples: int,
    seed: int,
    progress: Progress | None = None,
) -> SearchResult:
    """Algorithm 1 on precomputed tables, scored in vectorised batches; same result as paper."""
    _check_counts(n_plcs, n_samples)
    flat = _flatten(tables)
    best_score, best = -math.inf, None
    done = 0
    for batch in sample_batches(problem.n_poses, n_plcs, n_samples, seed):
        batch = np.sort(batch, axis=1)
        scores = _score_sorted(problem, flat, batch)
        i = int(np.argmax(scores))  # first maximum, as the strict > of the scalar loop
        if scores[i] > best_score:
            best_score, best = float(scores[i]), batch[i].copy()
        done += batch.shape[0]
        if progress:
            progress(done, n_samples)
    return SearchResult("fast", best, best_score, n_samples)


def n_exhaustive(n_poses: int, n_plcs: int) -> int:
    """Number of multisets of M poses out of P (what ``exhaustive`` scores)."""
    return math.comb(n_poses + n_plcs - 1, n_plcs)


def search_exhaustive(
    problem: Problem, tables: PoseTables, n_plcs: int, progress: Progress | None = None
) -> SearchResult:
    """Score every multiset of M grid poses; ground truth for small grids.

    Multisets rather than combinations, because a random sample may repeat a pose. The
    first M - 1 poses are enumerated in Python and the last one is vectorised over the grid,
    scored by the same routine as ``fast`` so the two cannot drift apart.
    """
    _check_counts(n_plcs)
    n_poses = problem.n_poses
    flat = _flatten(tables)
    n_prefix = n_exhaustive(n_poses, n_plcs - 1) if n_plcs > 1 else 1
    best_score, best = -math.inf, None
    for count, prefix in enumerate(itertools.combinations_with_replacement(range(n_poses), n_plcs - 1)):
        first = prefix[-1] if prefix else 0
        samples = np.empty((n_poses - first, n_plcs), dtype=np.int64)
        samples[:, : n_plcs - 1] = prefix
        samples[:, -1] = np.arange(first, n_poses)
        scores = _score_sorted(problem, flat, samples)
        i = int(np.argmax(scores))
        if scores[i] > best_score:
            best_score, best = float(scores[i]), samples[i].copy()
        if progress and (count % 64 == 63 or count == n_prefix - 1):
            progress(count + 1, n_prefix)
    return SearchResult("exhaustive", best, best_score, n_exhaustive(n_poses, n_plcs))


def _flat(problem: Problem, cells: np.ndarray) -> np.ndarray:
    _, ny, nt = problem.grid_shape
    return (cells[..., 0] * ny + cells[..., 1]) * nt + cells[..., 2]


def search_anneal(
    problem: Problem,
    tables: PoseTables,
    n_plcs: int,
    seed: int,
    *,
    evaluations: int = 300_000,
    chains: int = 64,
    temp_start: float = 1.0,
    temp_end: float = 0.003,
    jump_prob: float = 0.05,
    step_cells: int = 2,
    polish: int = 8,
    progress: Progress | None = None,
) -> SearchResult:
    """Simulated annealing on the pose grid from random restarts, then a local polish.

    ``chains`` independent chains start from uniform random configurations and run in
    lock-step (one vectorised score per step). A move shifts one PLC by up to ``step_cells``
    grid cells in x and y and one heading step (headings wrap), or with ``jump_prob`` puts
    it anywhere; Metropolis acceptance at a temperature falling geometrically from
    ``temp_start`` to ``temp_end`` (score units: radians, a fully seen robot is worth 10).
    The best states of the ``polish`` best chains then climb: each PLC in turn moves to the
    best pose within ``step_cells`` cells, any heading, until nothing improves.
    ``evaluations`` is the annealing budget; the polish adds its own, which are counted.
    """
    _check_counts(n_plcs, evaluations)
    if chains < 1 or step_cells < 1:
        raise InstrumentError(f"chains and step_cells must be >= 1, got {chains}, {step_cells}")
    rng = np.random.default_rng(seed)
    nx, ny, nt = problem.grid_shape
    flat = _flatten(tables)

    def score(cells: np.ndarray) -> np.ndarray:
        return _score_sorted(problem, flat, np.sort(_flat(problem, cells), axis=1))

    def random_cells(shape: tuple[int, ...]) -> np.ndarray:
        return np.stack(
            [rng.integers(0, nx, shape), rng.integers(0, ny, shape), rng.integers(0, nt, shape)], axis=-1
        )

    steps = max(1, evaluations // chains - 1)
    cells = random_cells((chains, n_plcs))
    current = score(cells)
    used = chains
    chain_best, chain_best_cells = current.copy(), cells.copy()
    rows = np.arange(chains)
    for k in range(steps):
        temp = temp_start * (temp_end / temp_start) ** (k / max(1, steps - 1))
        j = rng.integers(0, n_plcs, chains)
        old = cells[rows, j]
        shift = rng.integers(-step_cells, step_cells + 1, (chains, 2))
        new = np.stack(
            [
                np.clip(old[:, 0] + shift[:, 0], 0, nx - 1),
                np.clip(old[:, 1] + shift[:, 1], 0, ny - 1),
                (old[:, 2] + rng.integers(-1, 2, chains)) % nt,
            ],
            axis=1,
        )
        jump = rng.random(chains) < jump_prob
        new[jump] = random_cells((int(jump.sum()),))
        proposal = cells.copy()
        proposal[rows, j] = new
        proposed = score(proposal)
        used += chains
        with np.errstate(over="ignore"):
            accept = (proposed >= current) | (rng.random(chains) < np.exp((proposed - current) / temp))
        cells[accept], current[accept] = proposal[accept], proposed[accept]
        better = current > chain_best
        chain_best[better], chain_best_cells[better] = current[better], cells[better]
        if progress and (k % 16 == 15 or k == steps - 1):
            progress(k + 1, steps)

    # Offsets of the polish neighbourhood: every heading, nearby positions.
    d = np.arange(-step_cells, step_cells + 1)
    offsets = np.array([(a, b) for a in d for b in d])
    best_score, best_cells = -math.inf, None
    for c in np.argsort(-chain_best, kind="stable")[:polish]:
        state, value = chain_best_cells[c].copy(), float(chain_best[c])
        improved = True
        while improved:
            improved = False
            for j in range(n_plcs):
                xy = state[j, :2] + offsets
                xy = xy[(xy[:, 0] >= 0) & (xy[:, 0] < nx) & (xy[:, 1] >= 0) & (xy[:, 1] < ny)]
                cand_cells = np.concatenate(
                    [np.repeat(xy, nt, axis=0), np.tile(np.arange(nt), len(xy))[:, None]], axis=1
                )
                cand = np.repeat(state[None], len(cand_cells), axis=0)
                cand[:, j] = cand_cells
                values = score(cand)
                used += len(cand)
                i = int(np.argmax(values))
                if values[i] > value:
                    state, value, improved = cand[i], float(values[i]), True
        if value > best_score:
            best_score, best_cells = value, state
    best = np.sort(_flat(problem, best_cells))
    return SearchResult("anneal", best.astype(np.int64), best_score, used)


# --------------------------------------------------------------------------- coverage


@dataclass(frozen=True)
class Coverage:
    """What a configuration sees, under each measure.

    Attributes:
        observed_mask: (R,) uint8, corners the score marked observed (two closest per PLC):
            the paper's measure of coverage.
        visible_mask: (R,) uint8, corners some PLC truly sees (fan, range, line of sight).
        visible_mask_no_occlusion: (R,) uint8, the same ignoring other robots' bodies.
        fan_mask: (R,) uint8, corners inside some fan and within range, bodies ignored.
        per_plc_visible: (M, R) uint8, corners each PLC truly sees (for the plot's rays).
        per_plc_pair: (M, R) uint8, the two closest corners of robots in each PLC's view.
        angle_sum_rad: the score's angle part; score = angle_sum_rad + bonus * fully observed.
    """

    observed_mask: np.ndarray
    visible_mask: np.ndarray
    visible_mask_no_occlusion: np.ndarray
    fan_mask: np.ndarray
    per_plc_visible: np.ndarray
    per_plc_pair: np.ndarray
    angle_sum_rad: float

    @property
    def corners_total(self) -> int:
        """4 R."""
        return 4 * int(self.observed_mask.size)

    @staticmethod
    def _count(masks: np.ndarray) -> int:
        return int(sum(int(m).bit_count() for m in masks.tolist()))

    @property
    def corners_observed(self) -> int:
        """Corners the score counted (the paper's coverage)."""
        return self._count(self.observed_mask)

    @property
    def corners_visible(self) -> int:
        """Corners truly seen by at least one PLC (line of sight)."""
        return self._count(self.visible_mask)

    @property
    def corners_visible_no_occlusion(self) -> int:
        """Corners seen when other robots are taken as transparent (own body still hides)."""
        return self._count(self.visible_mask_no_occlusion)

    @property
    def corners_in_fan(self) -> int:
        """Corners inside some fan and within range, every body taken as transparent."""
        return self._count(self.fan_mask)

    def _pct(self, count: int) -> float:
        return 100.0 * count / self.corners_total

    @property
    def observed_pct(self) -> float:
        """Coverage as the paper reports it: percentage of robot corners Algorithm 1 observes."""
        return self._pct(self.corners_observed)

    @property
    def visible_pct(self) -> float:
        """Line-of-sight coverage: percentage of robot corners some PLC can really see."""
        return self._pct(self.corners_visible)

    @property
    def visible_no_occlusion_pct(self) -> float:
        """Percentage of corners visible when other robots do not hide anything."""
        return self._pct(self.corners_visible_no_occlusion)

    @property
    def in_fan_pct(self) -> float:
        """Percentage of corners inside some fan and within range (no occlusion at all)."""
        return self._pct(self.corners_in_fan)

    @property
    def robots_fully_observed(self) -> int:
        """Robots that earned the bonus."""
        return int(np.sum(self.observed_mask == FULL_MASK))

    @property
    def robots_fully_visible(self) -> int:
        """Robots with all four corners truly visible."""
        return int(np.sum(self.visible_mask == FULL_MASK))


def coverage(problem: Problem, tables: PoseTables, pose_indices: Sequence[int]) -> Coverage:
    """Coverage and score breakdown of a configuration of M flat pose indices."""
    poses = np.sort(_check_samples(problem, np.asarray(pose_indices).reshape(1, -1))[0])
    n_robots = problem.n_robots
    observed = [0] * n_robots
    angle_sum = 0.0
    for pose in poses.tolist():
        for r in range(n_robots):
            mask = int(tables.pair_mask[pose, r]) if tables.in_view[pose, r] else 0
            if mask & ~observed[r]:
                angle_sum += float(tables.angle_rad[pose, r])
            observed[r] |= mask
    per_visible = tables.visible_mask[poses]
    per_pair = np.where(tables.in_view[poses], tables.pair_mask[poses], 0).astype(np.uint8)
    return Coverage(
        observed_mask=np.array(observed, dtype=np.uint8),
        visible_mask=np.bitwise_or.reduce(per_visible, axis=0),
        visible_mask_no_occlusion=np.bitwise_or.reduce(tables.visible_mask_no_occlusion[poses], axis=0),
        fan_mask=np.bitwise_or.reduce(tables.fan_mask[poses], axis=0),
        per_plc_visible=per_visible,
        per_plc_pair=per_pair,
        angle_sum_rad=angle_sum,
    )


# --------------------------------------------------------------------------- exact corner optimum


def _bits_of(masks: np.ndarray) -> list[int]:
    """(P, R) uint8 corner masks -> P Python ints with robot r's corners at bits 4r..4r+3."""
    out = np.zeros(masks.shape[0], dtype=object)
    for r in range(masks.shape[1]):
        out = out | (masks[:, r].astype(np.int64).astype(object) << (4 * r))
    return [int(v) for v in out.tolist()]


def max_corners(masks: np.ndarray, n_plcs: int) -> tuple[int, np.ndarray]:
    """Exact maximum over all M-pose configurations of the corners covered by their union.

    ``masks`` is a (P, R) uint8 table of the corners each pose covers alone under some
    measure (``PoseTables.observed_mask()``, ``visible_mask``, ``visible_mask_no_occlusion``
    or ``fan_mask``); a configuration covers the union of its poses' corners. Returns the
    count and (M,) ascending pose indices reaching it (poses may repeat).

    Exact, and fast on the paper's layouts: only poses whose corner set is not contained
    in another pose's matter (a few dozen to a few hundred of the 50,000), and a branch and
    bound over those (sets by decreasing gain; a branch is cut when the corners covered so
    far plus the largest gains left cannot beat the best found, valid because a set's gain
    only falls as more is covered) proves the optimum. The worst case is exponential in M.
    """
    _check_counts(n_plcs)
    table = np.asarray(masks)
    if table.ndim != 2 or table.dtype != np.uint8:
        raise InstrumentError(f"masks must be a (P, R) uint8 table, got {table.shape} {table.dtype}")
    bits = _bits_of(table)
    first: dict[int, int] = {}
    for pose, value in enumerate(bits):
        first.setdefault(value, pose)
    candidates = sorted(first, key=lambda v: (-v.bit_count(), first[v]))
    sets: list[int] = []
    for value in candidates:  # keep the maximal corner sets only
        if value and not any(value & ~kept == 0 for kept in sets):
            sets.append(value)
    if not sets:
        return 0, np.full(n_plcs, first.get(0, 0), dtype=np.int64)
    best_count, best_sets = -1, []
    total = 4 * table.shape[1]

    def search(pool: list[int], covered: int, chosen: list[int]) -> None:
        # Candidates by decreasing gain; branch k takes the k-th and leaves only later ones to
        # its subtree, so each set of poses is visited once and, gains only falling as more
        # is covered, no set in that subtree gains more than the k-th does here.
        nonlocal best_count, best_sets
        count = covered.bit_count()
        left = n_plcs - len(chosen)
        ranked = sorted(((sets[i] & ~covered).bit_count(), i) for i in pool)[::-1]
        ranked = [(g, i) for g, i in ranked if g > 0]
        if left == 0 or not ranked:
            if count > best_count:
                best_count, best_sets = count, list(chosen)
            return
        for k, (gain, i) in enumerate(ranked):
            if count + sum(g for g, _ in ranked[k : k + left]) <= best_count:
                break  # the bound only falls with k
            search([j for _, j in ranked[k + 1 :]], covered | sets[i], [*chosen, i])
            if best_count == total:
                return

    search(list(range(len(sets))), 0, [])
    poses = [first[sets[i]] for i in best_sets]
    poses += [poses[-1]] * (n_plcs - len(poses))  # fewer distinct sets than PLCs: repeat one
    return best_count, np.sort(np.array(poses, dtype=np.int64))
