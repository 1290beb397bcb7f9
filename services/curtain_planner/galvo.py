"""Make a curtain followable by the galvo, only ever pulling control points towards the sensor.

The mirror limits are on the beam angle θ_c of each column (``SensorModel.laser_angles_rad``):
adjacent steps |Δθ| <= v (velocity) and changes of step |Δ²θ| <= a (acceleration). θ grows
monotonically with the range along the column's ray, so "towards the sensor" is "lower θ",
and any θ' <= θ keeps the control point between the sensor and the hull's entry point, never
inside a hull. Within each chain of lit columns (NaN = laser off breaks the chain):

1. Lipschitz envelope: θ <- min_k (θ_k + v·|c - k|), the greatest minorant with |Δθ| <= v
   (two cumulative minima).
2. Valleys (Δ²θ > a, e.g. where a ramp meets a hull's silhouette): at each such column, a
   parabola of curvature a tangent between the two slopes and capped at slope ±v is laid
   under the curve and the curve takes the minimum. A minimum of sequences with Δ² <= a and
   |Δ| <= v keeps both, so this removes every valley without breaking step 1. A chain with
   more than a couple of dozen valleys instead gets one forward pass capping each step at
   the previous step + a (linear time, a little less tight).
3. Peaks (Δ²θ < -a, e.g. where two robots' curtains meet): the greatest minorant with
   Δ²θ >= -a, i.e. the lower convex envelope of θ + a·c²/2, minus a·c²/2 (a vectorised
   pass that drops points above their neighbours' chord until none is; Qhull as a fallback). It keeps
   |Δθ| <= v and never raises Δ²θ at the columns it keeps, so it adds no valley.

The limits are applied with a small slack so that rounding the result to float32 (towards
the sensor) stays feasible. Columns whose point lies outside the laser's fan: a point beyond
+half-FOV is pulled in to the fan's edge (towards the sensor); one beyond -half-FOV cannot
be lit by pulling in and is switched off (NaN), as are points pulled behind the laser.

Pure numpy/scipy; never imports zenoh.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from common.sensor import SensorModel

__all__ = ["make_feasible", "feasible_angles"]

_SLACK = 1e-3  # fraction of each limit kept in reserve for float32 rounding


def _segments(finite: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    edges = np.diff(np.concatenate(([0], finite.view(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), stops.tolist()))


def _lipschitz(theta: np.ndarray, v: float) -> np.ndarray:
    c = np.arange(len(theta), dtype=np.float64) * v
    out = np.minimum.accumulate(theta - c) + c  # forward: θ'_c <= θ'_{c-1} + v
    out = (np.minimum.accumulate((out + c)[::-1]))[::-1] - c  # backward
    return out


def _valleys(theta: np.ndarray, v: float, a: float) -> np.ndarray:
    step = np.diff(theta)
    curv = np.diff(step)
    bad = np.flatnonzero(curv > a) + 1  # column indices of the valleys
    if len(bad) == 0:
        return theta
    if len(bad) > _MAX_PARABOLAS:  # a ragged chain: the (K, W) parabolas would cost more
        return _rise_limit(theta, v, a)
    n = len(theta)
    s0 = 0.5 * (step[bad - 1] + step[bad])  # (K,) slope of each tangent parabola
    k = np.arange(n, dtype=np.float64)[None, :] - bad[:, None]  # (K, W) offset from the valley
    # Step from column c to c+1 of the parabola through (c0, θ_c0) with slope s0 at c0:
    # s0 + a·(k + 1/2), capped to ±v; summed from c0 outwards.
    steps = np.clip(s0[:, None] + a * (k + 0.5), -v, v)
    right = np.where(k >= 0, steps, 0.0)
    left = np.where(k < 0, steps, 0.0)
    # P(c) - θ_c0 = sum of steps from c0 to c (right) or minus the steps from c to c0 (left).
    # (right steps are zero before c0, so the exclusive cumulative sum is zero at c0)
    cum_right = np.cumsum(right, axis=1) - right
    cum_left = np.cumsum(left[:, ::-1], axis=1)[:, ::-1]
    offset = np.where(k >= 0, cum_right, -cum_left)
    parabolas = theta[bad][:, None] + offset
    return np.minimum(theta, parabolas.min(axis=0))


_MAX_PARABOLAS = 24


def _rise_limit(theta: np.ndarray, v: float, a: float) -> np.ndarray:
    """One forward pass capping every step at min(v, previous step + a): afterwards Δ²θ <= a
    and Δθ <= v everywhere, and (the input being v-Lipschitz) Δθ >= -v still. Less tight than
    the tangent parabolas (it lowers only the rising side of a valley) but linear in the chain
    length; used when a chain has too many valleys for those."""
    t = theta.tolist()
    for c in range(2, len(t)):
        cap = t[c - 1] + min(v, t[c - 1] - t[c - 2] + a)
        if t[c] > cap:
            t[c] = cap
    return np.array(t)


def _lower_hull(y: np.ndarray) -> np.ndarray | None:
    """Indices of the lower convex hull of the points (c, y_c), c = 0..n-1 (None if it takes
    too many passes). Each pass drops, all at once, every point lying above the chord of its
    current neighbours: such a point is no hull vertex of the current set, so dropping it
    leaves the hull unchanged; when none is left, the remaining points are the hull."""
    n = len(y)
    if n <= 2:
        return np.arange(n)
    tol = 1e-12 * (1.0 + float(np.max(np.abs(y))))
    # first pass on the evenly spaced points: a point above the chord between the points s
    # columns either side (the mean of the two) is no hull vertex; strides 1, 2, 4, ... clear
    # wide concave stretches at once instead of one layer per pass
    keep = np.ones(n, dtype=bool)
    stride = 1
    while 2 * stride < n and stride <= 32:
        keep[stride:-stride] &= 2.0 * y[stride:-stride] <= y[: -2 * stride] + y[2 * stride :] + 2.0 * tol
        stride *= 2
    idx = np.flatnonzero(keep)
    for _ in range(_MAX_PASSES):
        if len(idx) <= 2:
            return idx
        xl, xm, xr = idx[:-2], idx[1:-1], idx[2:]
        yl = y[xl]
        above = y[xm] > yl + (y[xr] - yl) * ((xm - xl) / (xr - xl)) + tol
        if not above.any():
            return idx
        keep = np.ones(len(idx), dtype=bool)
        keep[1:-1] = ~above
        idx = idx[keep]
    return None


_MAX_PASSES = 64
_LIFT: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}


def _lift(n: int, a: float) -> tuple[np.ndarray, np.ndarray]:
    """(c, a·(c - centre)²/2) for a chain of n columns, built once per length."""
    got = _LIFT.get((n, a))
    if got is None:
        c = np.arange(n, dtype=np.float64)
        got = _LIFT[(n, a)] = (c, 0.5 * a * (c - 0.5 * (n - 1)) ** 2)  # centred, for conditioning
    return got


def _peaks(theta: np.ndarray, a: float, curv: np.ndarray | None = None) -> np.ndarray:
    n = len(theta)
    if n < 3:
        return theta
    if curv is None:
        curv = np.diff(theta, 2)
    if not (curv < -a).any():
        return theta
    c, lift = _lift(n, a)
    y = theta + lift
    lower = _lower_hull(y)
    if lower is None:  # pathological input: let Qhull do it
        pts = np.column_stack([c, y])
        try:
            hull = ConvexHull(pts)
        except Exception:  # collinear lifted points: already convex
            return theta
        vertices = hull.vertices  # counter-clockwise: from the leftmost, the lower chain first
        start = int(np.argmin(pts[vertices, 0]))
        ordered = np.roll(vertices, -start)
        lower = ordered[: int(np.argmax(pts[ordered, 0])) + 1]
    envelope = np.interp(c, c[lower], y[lower]) - lift
    return np.minimum(theta, envelope)


def feasible_angles(theta: np.ndarray, max_step_rad: float, max_step_change_rad: float) -> np.ndarray:
    """Lower a chain of beam angles (no NaN) until |Δθ| <= max_step and |Δ²θ| <= max_step_change."""
    v = max_step_rad * (1.0 - _SLACK)
    a = max_step_change_rad * (1.0 - _SLACK)
    step = np.diff(theta)
    curv = np.diff(step)
    out, changed = theta, False
    if (np.abs(step) > v).any():  # the envelope is the identity on a chain within the limit
        out, changed = _lipschitz(theta, v), True
    if changed or (curv > a).any():
        out, changed = _valleys(out, v, a), True
    return _peaks(out, a, None if changed else curv)


def _violations(theta: np.ndarray, v: float, a: float) -> bool:
    """Any step or change of step beyond the limits (NaN columns break the chain)."""
    step = np.diff(theta)
    if (np.abs(step) > v).any():
        return True
    return bool((np.abs(np.diff(step)) > a).any())


def make_feasible(sensor: SensorModel, ranges_m: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray]:
    """(ranges (W,), feasible, lit (W,) bool) for planned ranges (W,) float64 (NaN = off).

    The result is never further from the sensor than the input, column by column; ``lit``
    is False where a column has no control point (off, or could not be lit)."""
    dx, dz = sensor.column_dirs_xz[:, 0], sensor.column_dirs_xz[:, 1]
    b = sensor.baseline_m
    v, a = sensor.max_step_rad, sensor.max_step_change_rad
    theta = np.arctan2(ranges_m * dx - b, ranges_m * dz)
    half = sensor.laser_half_fov_rad
    clamped = theta > half
    changed = bool(clamped.any())
    if changed:
        theta[clamped] = half
    with np.errstate(invalid="ignore"):
        off = theta < -half
    if off.any():
        theta[off] = np.nan
        changed = True
    if _violations(theta, v, a):
        changed = True
        for start, stop in _segments(np.isfinite(theta)):
            if stop - start >= 2:
                theta[start:stop] = feasible_angles(theta[start:stop], v, a)
        with np.errstate(invalid="ignore"):
            theta[theta < -half] = np.nan
    if changed:
        cos, sin = np.cos(theta), np.sin(theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = b * cos / (dx * cos - dz * sin)
            out[~(out > 0.0)] = np.nan
            out = np.where(out > ranges_m, ranges_m, out)  # rounding only: never further out
    else:
        out = ranges_m.copy()
    feasible = not _violations(theta, v * (1.0 + 1e-9), a * (1.0 + 1e-9))
    return out, feasible, np.isfinite(out)
