"""The planner's per-frame hot path, compiled with numba: joint prediction, hulls, ray casts, galvo.

Each frame, for each guarded robot, ``common.kinematics`` runs the compiled kinematic chain
(read from the robot's Pinocchio model once, and checked against it), puts every collision
sample in the sensor's x-z plane and bounds the speed of any sample; then
:func:`plan_curtain` takes the convex hull of each robot's extreme samples (Andrew's monotone
chain), casts every camera column's ray against the hulls grown by their margins (exact:
offset edges and vertex arcs), takes the nearest entry and its owner, fills the rest with the
fallback and runs the galvo stage (only ever lowering beam angles). The geometry is the one the
numpy/Qhull reference (``tests/reference/planner_geometry.py``) and the pure-Python baseline
(``lab/bench/naive_planner.py``) implement; the tests hold the three to each other.

Why compiled: the same steps as numpy array code cost ~0.8 ms per frame, nearly all of it
per-call overhead of small arrays (a hull has ~20 vertices, a frame 512 columns); as loops
compiled once (``cache=True``: on disk after the first run) they cost a few tens of µs.

Never imports zenoh.
"""

from __future__ import annotations

import math

import numba
import numpy as np


__all__ = ["predict_joints", "plan_curtain", "hull_ccw", "lower_hull", "cast_hulls", "beam_angles", "feasible_angles", "make_feasible_angles"]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

_GALVO_SLACK = 1e-3  # fraction of each mirror limit kept in reserve for float32 rounding
_MAX_PARABOLAS = 24  # more valleys in a chain than this: one linear pass instead


# --------------------------------------------------------------------------- inputs

PREDICT_OK, PREDICT_POSITION, PREDICT_VELOCITY = 0, 1, 2


@_jit
def predict_joints(position, velocity, lower, upper, tolerance, dt, out):
    """q at dt seconds after the sample, clipped to the limits, into ``out``; returns
    PREDICT_OK, or PREDICT_POSITION for a position that is not finite or beyond a limit by more
    than ``tolerance``, or PREDICT_VELOCITY for a velocity that is not finite (the caller then
    asks the robot model why, for the message)."""
    for a in range(len(position)):
        q = position[a]
        if not (math.isfinite(q) and lower[a] - tolerance <= q <= upper[a] + tolerance):
            return PREDICT_POSITION
        if not math.isfinite(velocity[a]):
            return PREDICT_VELOCITY
        out[a] = min(max(q + velocity[a] * dt, lower[a]), upper[a])
    return PREDICT_OK


# --------------------------------------------------------------------------- hulls


@_jit
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


_OCTANTS = np.array([[math.cos(k * math.pi / 4.0), math.sin(k * math.pi / 4.0)] for k in range(8)])


@_jit
def _interior_filter(points):
    """Indices of the points not strictly inside the polygon of the extreme points in eight
    directions (Akl-Toussaint): those can be no hull vertex, and most samples are."""
    n = len(points)
    keep = np.empty(n, dtype=np.int64)
    ext = np.empty((8, 2))
    for d in range(8):
        best = -np.inf
        for p in range(n):
            value = points[p, 0] * _OCTANTS[d, 0] + points[p, 1] * _OCTANTS[d, 1]
            if value > best:
                best = value
                ext[d, 0], ext[d, 1] = points[p, 0], points[p, 1]
    distinct = 0
    for d in range(8):
        e = (d + 1) % 8
        if ext[d, 0] != ext[e, 0] or ext[d, 1] != ext[e, 1]:
            distinct += 1
    k = 0
    for p in range(n):
        inside = distinct >= 3
        if inside:
            for d in range(8):
                e = (d + 1) % 8
                if ext[d, 0] == ext[e, 0] and ext[d, 1] == ext[e, 1]:
                    continue
                if _cross(ext[d, 0], ext[d, 1], ext[e, 0], ext[e, 1], points[p, 0], points[p, 1]) <= 0.0:
                    inside = False
                    break
        if not inside:
            keep[k] = p
            k += 1
    return keep[:k]


@_jit
def hull_ccw(points, out):
    """Convex hull of points (N, 2) into ``out`` (>= N + 1, 2), counter-clockwise from the
    lowest-x point, collinear points dropped (Andrew's monotone chain, after dropping the
    points inside the eight-direction extreme polygon); returns the vertex count (1 for
    coincident points, 2 for collinear ones, 0 for none)."""
    if len(points) == 0:
        return 0
    candidates = _interior_filter(points)
    n = len(candidates)
    order = candidates[np.argsort(points[candidates, 1], kind="mergesort")]
    order = order[np.argsort(points[order, 0], kind="mergesort")]
    k = 0
    for idx in order:  # lower chain
        px, pz = points[idx, 0], points[idx, 1]
        while k >= 2 and _cross(out[k - 2, 0], out[k - 2, 1], out[k - 1, 0], out[k - 1, 1], px, pz) <= 0.0:
            k -= 1
        out[k, 0], out[k, 1] = px, pz
        k += 1
    lower = k + 1
    for i in range(n - 2, -1, -1):  # upper chain
        idx = order[i]
        px, pz = points[idx, 0], points[idx, 1]
        while k >= lower and _cross(out[k - 2, 0], out[k - 2, 1], out[k - 1, 0], out[k - 1, 1], px, pz) <= 0.0:
            k -= 1
        out[k, 0], out[k, 1] = px, pz
        k += 1
    k -= 1  # the first point closes the loop
    if k == 2 and out[0, 0] == out[1, 0] and out[0, 1] == out[1, 1]:
        k = 1
    return max(k, 1)


@_jit
def lower_hull(y):
    """Indices of the lower convex hull of the points (c, y_c), c = 0..n-1, left to right."""
    n = len(y)
    idx = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(n):
        while k >= 2 and _cross(float(idx[k - 2]), y[idx[k - 2]], float(idx[k - 1]), y[idx[k - 1]], float(c), y[c]) <= 0.0:
            k -= 1
        idx[k] = c
        k += 1
    return idx[:k]


# --------------------------------------------------------------------------- ray casts


@_jit
def _origin_within(vertices, count, margin):
    """Whether the sensor origin lies within distance ``margin`` of the ccw polygon (a point
    or a segment when ``count`` < 3: only the distance decides)."""
    inside = count >= 3
    best = np.inf
    for k in range(count):
        ax, az = vertices[k, 0], vertices[k, 1]
        nxt = (k + 1) % count
        ex, ez = vertices[nxt, 0] - ax, vertices[nxt, 1] - az
        length = math.sqrt(ex * ex + ez * ez)
        ux, uz = (ex / length, ez / length) if length > 0.0 else (0.0, 0.0)
        # outward normal (uz, -ux); origin relative to the vertex is (-ax, -az)
        if -ax * uz + az * ux > 0.0:
            inside = False
        s = min(max(-ax * ux - az * uz, 0.0), length)
        fx, fz = ax + ux * s, az + uz * s
        best = min(best, math.sqrt(fx * fx + fz * fz))
    return inside or best <= margin


_SPAN_SLACK = 1e-9  # rad added to each piece's angular span (a superset costs nothing but a test)


@_jit
def _edge_hit(dx, dz, vx, vz, nx, nz, ux, uz, length, h, m):
    """Range at which the ray t·(dx, dz) enters through the edge from v pushed out by m·n
    (facing the origin: h = n.v + m < 0), inf if it passes beside it."""
    nd = nx * dx + nz * dz
    if nd >= 0.0:
        return np.inf
    t = h / nd
    s = t * (ux * dx + uz * dz) - (ux * (vx + m * nx) + uz * (vz + m * nz))
    return t if 0.0 <= s <= length else np.inf


@_jit
def _arc_hit(dx, dz, vx, vz, m):
    """Range at which the ray t·(dx, dz) enters the disc of radius m around v, inf on a miss."""
    b = vx * dx + vz * dz
    if b <= 0.0:
        return np.inf
    disc = b * b - (vx * vx + vz * vz - m * m)
    return b - math.sqrt(disc) if disc >= 0.0 else np.inf


@_jit
def _in_cone(x, z, ax, az, bx, bz):
    """Whether direction (x, z) lies in the cone from (ax, az) counter-clockwise to (bx, bz)."""
    return ax * z - az * x >= 0.0 and x * bz - z * bx >= 0.0


@_jit
def _arc_span(vx, vz, m, ax, az, bx, bz):
    """Angular span (lo, hi), seen from the origin, of the arc v + m·ν for ν in the cone of
    normals from (ax, az) to (bx, bz): its two ends, and a point where a ray from the origin is
    tangent to the circle when the arc contains one (v lies in z > m, so no angle wraps)."""
    a0 = math.atan2(vx + m * ax, vz + m * az)
    a1 = math.atan2(vx + m * bx, vz + m * bz)
    lo, hi = min(a0, a1), max(a0, a1)
    d = math.sqrt(vx * vx + vz * vz)
    beta = math.acos(min(1.0, m / d))  # the tangent points: -v/|v| turned by ±beta
    cos_b, sin_b = math.cos(beta), math.sin(beta)
    ux, uz = -vx / d, -vz / d
    for sign in (-1.0, 1.0):
        tx, tz = ux * cos_b - sign * uz * sin_b, sign * ux * sin_b + uz * cos_b
        if _in_cone(tx, tz, ax, az, bx, bz):
            a = math.atan2(vx + m * tx, vz + m * tz)
            lo, hi = min(lo, a), max(hi, a)
    return lo, hi


@_jit
def cast_hulls(dirs, angles, hulls, counts, margins, entry):
    """Entry ranges into each hull grown by its margin, for every column's ray from the origin.

    ``dirs`` (W, 2) unit rays with increasing ``angles`` (W,) = atan2(x, z); ``hulls`` (R, H, 2)
    ccw vertices, ``counts`` (R,) how many of each row are used (0 = no hull); ``entry`` (R, W)
    is filled with inf on a miss. Returns (R,) bool: the origin itself lies in that grown hull
    (its row then stays inf: no ray can enter it).

    The grown hull's boundary is covered by the edges pushed out by m and the full circles of
    radius m around the vertices; only pieces facing the origin can be entered: offset edges
    with h = n.v + m < 0 and arcs whose lowest support value over their cone of normals is
    negative. Each piece is cast only over the columns whose angle lies within its span."""
    n_hulls, width = entry.shape
    entry[:] = np.inf
    inside = np.zeros(n_hulls, dtype=np.bool_)
    for i in range(n_hulls):
        count = counts[i]
        if count == 0:
            continue
        v = hulls[i]
        m = margins[i]
        nx = np.empty(count)
        nz = np.empty(count)
        ux = np.empty(count)
        uz = np.empty(count)
        length = np.empty(count)
        h = np.empty(count)
        any_face = False
        for k in range(count):
            nxt = (k + 1) % count
            ex, ez = v[nxt, 0] - v[k, 0], v[nxt, 1] - v[k, 1]
            length[k] = math.sqrt(ex * ex + ez * ez)
            scale = 1.0 / max(length[k], 1e-300)
            ux[k], uz[k] = ex * scale, ez * scale
            nx[k], nz[k] = uz[k], -ux[k]  # right of a ccw edge = outside
            h[k] = nx[k] * v[k, 0] + nz[k] * v[k, 1] + m
            # an edge shorter than 1 nm has no direction to trust; the arcs at its ends cover it
            if h[k] < 0.0 and length[k] > 1e-9:
                any_face = True
        if not any_face and _origin_within(v, count, m):
            inside[i] = True
            continue
        # which vertex arcs face the origin: normals from the previous edge's to the next's
        arc = np.zeros(count, dtype=np.bool_)
        all_columns = False
        for k in range(count):
            prv = (k - 1) % count
            vx, vz = v[k, 0], v[k, 1]
            dist = math.sqrt(vx * vx + vz * vz)
            if _in_cone(-vx, -vz, nx[prv], nz[prv], nx[k], nz[k]):  # the arc's normals include -v/|v|
                lowest = -dist + m
            else:
                lowest = min(nx[prv] * vx + nz[prv] * vz, h[k] - m) + m
            arc[k] = lowest < 0.0 and m > 0.0
            if vz <= m:  # a disc reaches z <= 0: angles could wrap, cast every column
                all_columns = True
        if all_columns:  # column by column over every piece
            for c in range(width):
                best = np.inf
                for k in range(count):
                    if h[k] < 0.0 and length[k] > 1e-9:
                        best = min(best, _edge_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], nx[k], nz[k], ux[k], uz[k], length[k], h[k], m))
                    if arc[k]:
                        best = min(best, _arc_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], m))
                entry[i, c] = best
            continue
        # piece by piece over the columns within its angular span (all of it in z > 0): each
        # column meets only the few pieces it can see, not all of them
        for k in range(count):
            if h[k] < 0.0 and length[k] > 1e-9:
                nxt = (k + 1) % count
                a0 = math.atan2(v[k, 0] + m * nx[k], v[k, 1] + m * nz[k])
                a1 = math.atan2(v[nxt, 0] + m * nx[k], v[nxt, 1] + m * nz[k])
                start = np.searchsorted(angles, min(a0, a1) - _SPAN_SLACK, side="left")
                stop = np.searchsorted(angles, max(a0, a1) + _SPAN_SLACK, side="right")
                for c in range(start, stop):
                    t = _edge_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], nx[k], nz[k], ux[k], uz[k], length[k], h[k], m)
                    if t < entry[i, c]:
                        entry[i, c] = t
            if arc[k]:
                prv = (k - 1) % count
                lo, hi = _arc_span(v[k, 0], v[k, 1], m, nx[prv], nz[prv], nx[k], nz[k])
                start = np.searchsorted(angles, lo - _SPAN_SLACK, side="left")
                stop = np.searchsorted(angles, hi + _SPAN_SLACK, side="right")
                for c in range(start, stop):
                    t = _arc_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], m)
                    if t < entry[i, c]:
                        entry[i, c] = t
    return inside


# --------------------------------------------------------------------------- galvo


@_jit
def _lipschitz(theta, v):
    """The greatest minorant with |Δθ| <= v: θ_c <- min_k θ_k + v |c - k| (two passes)."""
    n = len(theta)
    out = theta.copy()
    for c in range(1, n):
        out[c] = min(out[c], out[c - 1] + v)
    for c in range(n - 2, -1, -1):
        out[c] = min(out[c], out[c + 1] + v)
    return out


@_jit
def _valleys(theta, v, a):
    """Remove every Δ²θ > a: at each such column, a parabola of curvature a tangent between the
    two slopes and capped at slope ±v is laid under the curve, which takes the minimum (a
    minimum of sequences with Δ² <= a and |Δ| <= v keeps both). More than a couple of dozen
    valleys: one forward pass capping each step at the previous step + a instead."""
    n = len(theta)
    bad = np.empty(n, dtype=np.int64)
    k_bad = 0
    for c in range(1, n - 1):
        if theta[c + 1] - 2.0 * theta[c] + theta[c - 1] > a:
            bad[k_bad] = c
            k_bad += 1
    if k_bad == 0:
        return theta
    out = theta.copy()
    if k_bad > _MAX_PARABOLAS:
        for c in range(2, n):
            cap = out[c - 1] + min(v, out[c - 1] - out[c - 2] + a)
            if out[c] > cap:
                out[c] = cap
        return out
    for b in range(k_bad):
        c0 = bad[b]
        s0 = 0.5 * (theta[c0] - theta[c0 - 1] + theta[c0 + 1] - theta[c0])
        value = theta[c0]
        for c in range(c0 + 1, n):  # rightwards: the step from c-1 to c
            value += min(max(s0 + a * (c - 1 - c0 + 0.5), -v), v)
            if value < out[c]:
                out[c] = value
        value = theta[c0]
        for c in range(c0 - 1, -1, -1):  # leftwards: minus the step from c to c+1
            value -= min(max(s0 + a * (c - c0 + 0.5), -v), v)
            if value < out[c]:
                out[c] = value
    return out


@_jit
def _peaks(theta, a):
    """The greatest minorant with Δ²θ >= -a: the lower convex envelope of θ + a·c²/2, minus
    a·c²/2. Keeps |Δθ| <= v and adds no valley."""
    n = len(theta)
    if n < 3:
        return theta
    found = False
    for c in range(1, n - 1):
        if theta[c + 1] - 2.0 * theta[c] + theta[c - 1] < -a:
            found = True
            break
    if not found:
        return theta
    centre = 0.5 * (n - 1)
    lift = np.empty(n)
    y = np.empty(n)
    for c in range(n):
        lift[c] = 0.5 * a * (c - centre) ** 2  # centred, for conditioning
        y[c] = theta[c] + lift[c]
    idx = lower_hull(y)
    out = theta.copy()
    for k in range(len(idx) - 1):
        c0, c1 = idx[k], idx[k + 1]
        for c in range(c0 + 1, c1):
            envelope = y[c0] + (y[c1] - y[c0]) * ((c - c0) / (c1 - c0)) - lift[c]
            if envelope < out[c]:
                out[c] = envelope
    return out


@_jit
def feasible_angles(theta, max_step, max_step_change):
    """Lower a chain of beam angles (no NaN) until |Δθ| <= max_step and |Δ²θ| <= max_step_change
    (with a little slack kept for float32 rounding); never raises any angle."""
    v = max_step * (1.0 - _GALVO_SLACK)
    a = max_step_change * (1.0 - _GALVO_SLACK)
    n = len(theta)
    out = theta
    for c in range(1, n):
        if abs(theta[c] - theta[c - 1]) > v:
            out = _lipschitz(theta, v)
            break
    return _peaks(_valleys(out, v, a), a)


@_jit
def _violates(theta, v, a):
    """Any step or change of step beyond the limits (NaN columns break the chain)."""
    n = len(theta)
    for c in range(1, n):
        step = theta[c] - theta[c - 1]
        if abs(step) > v:
            return True
        if c >= 2 and abs(step - (theta[c - 1] - theta[c - 2])) > a:
            return True
    return False


@_jit
def beam_angles(ranges, dirs, baseline, out):
    """The laser's beam angle (W,) for each column's control point (NaN where the range is)."""
    for c in range(len(ranges)):
        out[c] = math.atan2(ranges[c] * dirs[c, 0] - baseline, ranges[c] * dirs[c, 1])


@_jit
def _range_at_angle(theta, dx, dz, baseline):
    """Range along a column's ray (unit ``(dx, dz)``) where the laser sheet at beam angle theta
    crosses it, the laser at +baseline on x (``SensorModel.ranges_from_laser_angles`` for one
    column); <= 0, inf or NaN where the sheet does not cross it in front of the camera."""
    cos, sin = math.cos(theta), math.sin(theta)
    return baseline * cos / (dx * cos - dz * sin)


@_jit
def make_feasible_angles(ranges, theta0, dirs, baseline, half_fov, max_step, max_step_change, out):
    """Galvo stage: ``out`` (W,) ranges never further than ``ranges`` (NaN = off) whose beam
    angles (``theta0``, from :func:`beam_angles`) the mirror can follow. A point beyond
    +half-FOV is pulled in to the fan's edge; one beyond -half-FOV cannot be lit by pulling in
    and is switched off, as are points pulled behind the laser. Returns whether the result is
    feasible."""
    width = len(ranges)
    theta = np.empty(width)
    changed = False
    for c in range(width):
        t = theta0[c]
        if t > half_fov:
            t = half_fov
            changed = True
        elif t < -half_fov:
            t = np.nan
            changed = True
        theta[c] = t
    if _violates(theta, max_step, max_step_change):
        changed = True
        start = 0
        while start < width:
            if not math.isfinite(theta[start]):
                start += 1
                continue
            stop = start
            while stop < width and math.isfinite(theta[stop]):
                stop += 1
            if stop - start >= 2:
                theta[start:stop] = feasible_angles(theta[start:stop], max_step, max_step_change)
            start = stop
        for c in range(width):
            if theta[c] < -half_fov:
                theta[c] = np.nan
    for c in range(width):
        if not changed or theta[c] == theta0[c]:  # unmoved: the range it came from, exactly
            out[c] = ranges[c]
            continue
        r = _range_at_angle(theta[c], dirs[c, 0], dirs[c, 1], baseline)
        if not r > 0.0:
            r = np.nan
        elif r > ranges[c]:  # rounding only: never further out
            r = ranges[c]
        out[c] = r
    return not _violates(theta, max_step * (1.0 + 1e-9), max_step_change * (1.0 + 1e-9))


# --------------------------------------------------------------------------- one frame


JOIN_COLUMNS = 32  # fallback columns beside a robot's run that plan_curtain may bring nearer to meet it


@_jit
def _join_runs(theta, ranges, owners, dirs, baseline, half_fov, max_range, max_cols):
    """Bring the fallback columns (owner -1) within ``max_cols`` of a robot's run of columns
    down to meet it: to the straight line (in beam angle) from one run's edge to the next's
    between two runs, the edge's angle held before the first run and after the last, wherever
    that is nearer than the fallback (a lower angle) and meets the column's ray within
    ``max_range`` (the laser at +baseline on x); ``theta`` (W,) and ``ranges`` (W,) in place.
    Only ever towards the sensor; a column left off stays off. Returns the mask of the columns changed.

    A fallback column guards no robot. Left at the floor it can lie far out beyond a hull's
    silhouette, and the galvo stage, which may only bring a beam nearer, brings it down across
    that step with a parabola under the corner that dips into the robot's first columns, often
    past the laser fan's edge: unlit, a hole in the fence just where a hand moving across the
    columns enters (traced on testbed-8plc: plc-blue-end, gp4-a1; docs/curtain_planner.md).
    Brought down to the edge beforehand, the chain meets the run without that step; further
    than ``max_cols`` out the fallback stays where it was (a step there is lowered across in
    fallback columns, far from the run)."""
    width = len(theta)
    changed = np.zeros(width, dtype=np.bool_)
    prev = -1  # the last owned column seen
    for c in range(width + 1):
        if c < width and owners[c] < 0:
            continue
        # the fallback stretch (prev, c): between runs, before the first, or after the last
        if c - prev > 1 and (prev >= 0 or c < width):
            left = min(max(theta[prev], -half_fov), half_fov) if prev >= 0 else math.nan
            right = min(max(theta[c], -half_fov), half_fov) if c < width else math.nan
            for f in range(prev + 1, c):
                if (prev < 0 or f - prev > max_cols) and (c >= width or c - f > max_cols):
                    continue
                if prev < 0:
                    t = right
                elif c >= width:
                    t = left
                else:
                    t = left + (right - left) * (f - prev) / (c - prev)
                if not (t < theta[f]):
                    continue  # only ever nearer (and a column left off stays off)
                r = _range_at_angle(t, dirs[f, 0], dirs[f, 1], baseline)
                if 0.0 < r <= max_range:  # (not inf or NaN: the sheet misses the ray)
                    theta[f] = t
                    ranges[f] = r
                    changed[f] = True
        prev = c
    return changed


@_jit
def plan_curtain(points, counts, margins, dirs, angles, fallback, fallback_theta, max_range, galvo, baseline, half_fov, max_step, max_step_change, hulls, raw, final, owners):
    """One sensor frame from each robot's extreme samples in x-z.

    ``points`` (R, E, 2) with ``counts`` (R,) rows used (0 = no hull for that robot),
    ``margins`` (R,). Fills ``hulls`` (R, E + 1, 2) with each hull's vertices, ``raw`` (W,) the
    nearest entry over the grown hulls (clipped to ``max_range``) or the fallback (whose beam
    angles are ``fallback_theta``), ``owners`` (W,) the index of the hull met first (-1 none)
    and ``final`` (W,) after the galvo stage (or ``raw`` without it); the galvo stage starts
    from ``raw`` with the fallback columns beside the robots' runs brought down to meet them
    (:func:`_join_runs`), so ``final`` stays no further out than ``raw``.
    Returns (hull vertex counts (R,), origin inside (R,), unlit owned columns per robot (R,),
    feasible)."""
    n_robots = len(counts)
    hull_counts = np.zeros(n_robots, dtype=np.int64)
    for i in range(n_robots):
        if counts[i] > 0:
            hull_counts[i] = hull_ccw(points[i, : counts[i]], hulls[i])
    width = len(dirs)
    entry = np.empty((n_robots, width))
    inside = cast_hulls(dirs, angles, hulls, hull_counts, margins, entry)
    theta0 = np.empty(width)
    for c in range(width):
        best, owner = np.inf, -1
        for i in range(n_robots):
            if entry[i, c] < best:
                best, owner = entry[i, c], i
        owners[c] = owner
        if owner >= 0:
            raw[c] = min(best, max_range)
            theta0[c] = math.atan2(raw[c] * dirs[c, 0] - baseline, raw[c] * dirs[c, 1])
        else:
            raw[c] = fallback[c]
            theta0[c] = fallback_theta[c]
    unlit = np.zeros(n_robots, dtype=np.int64)
    feasible = True
    if galvo:
        base = raw.copy()  # raw is reported as planned; the galvo stage starts from the joined copy
        _join_runs(theta0, base, owners, dirs, baseline, half_fov, max_range, JOIN_COLUMNS)
        feasible = make_feasible_angles(base, theta0, dirs, baseline, half_fov, max_step, max_step_change, final)
        for c in range(width):
            if owners[c] >= 0 and not math.isfinite(final[c]):
                unlit[owners[c]] += 1
    else:
        final[:] = raw
    return hull_counts, inside, unlit, feasible
