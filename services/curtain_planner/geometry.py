"""2D geometry of a safety curtain: hulls in the sensor x-z plane and exact ray casts against
their Minkowski sum with a disc (the hull "grown" by the margin).

The grown hull ``H ⊕ D(m)`` of a convex polygon H is bounded by the edges of H pushed out by
m along their outward normals and by arcs of radius m around H's vertices. A ray from the
sensor origin that starts outside it first meets it on that boundary, so its entry range is
the smallest positive hit over the offset edge segments and the full vertex circles (every
point of either lies in the grown hull, and the boundary is covered by them): exact, with no
discretised arcs. Everything is vectorised over columns x (edges + vertices).

Pure numpy; the planner's hot path. Never imports zenoh.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

__all__ = ["hull_xz", "grown_entry_ranges", "cast_grown_hulls", "columns_meeting", "distance_to_polygon"]


def hull_xz(points_xz: np.ndarray) -> np.ndarray:
    """Convex hull (V, 2) float64 of points (N, 2), vertices counter-clockwise (Qhull via scipy).

    Qhull runs without facet merging ("Q0"): on the planner's point sets (many nearly
    cocircular samples) its default merging made a few hulls in a hundred take 1-8 ms instead
    of ~60 µs, for the same vertices. If Qhull reports a precision problem without merging,
    the default options run instead."""
    try:
        hull = ConvexHull(points_xz, qhull_options="Q0")
    except QhullError:
        hull = ConvexHull(points_xz)
    return points_xz[hull.vertices]


def _edges(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit tangents (V, 2), outward normals (V, 2) and lengths (V,) of a ccw polygon's edges."""
    edge = np.roll(vertices, -1, axis=0) - vertices
    length = np.hypot(edge[:, 0], edge[:, 1])
    tangent = edge / length[:, None]
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)  # right of a ccw edge = outside
    return tangent, normal, length


def distance_to_polygon(point: np.ndarray, vertices: np.ndarray) -> float:
    """Euclidean distance from a point (2,) to a convex ccw polygon (V, 2); 0 inside."""
    tangent, normal, length = _edges(vertices)
    rel = point[None, :] - vertices
    if np.all(np.einsum("ij,ij->i", rel, normal) <= 0.0):
        return 0.0
    s = np.clip(np.einsum("ij,ij->i", rel, tangent), 0.0, length)
    foot = vertices + tangent * s[:, None]
    return float(np.min(np.hypot(point[0] - foot[:, 0], point[1] - foot[:, 1])))


def grown_entry_ranges(dirs_xz: np.ndarray, vertices: np.ndarray, margin_m: float) -> np.ndarray | None:
    """Entry range (W,) of each ray t·d (d unit, (W, 2)) into the hull grown by margin_m; inf on a miss.

    Returns None when the sensor origin itself lies in the grown hull (no ray can enter it)."""
    edge = np.roll(vertices, -1, axis=0) - vertices
    length = np.hypot(edge[:, 0], edge[:, 1])
    tangent = edge / length[:, None]
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)  # right of a ccw edge = outside
    # Offset edges that face the origin (h < 0): rays enter through them, never exit. The
    # origin is outside the mitred offset polygon iff one faces it; outside that, it is
    # outside the (smaller) rounded one too. Inside it, decide exactly.
    h = np.einsum("ij,ij->i", normal, vertices) + margin_m
    face = np.flatnonzero(h < 0.0)
    if len(face) == 0 and distance_to_polygon(np.zeros(2), vertices) <= margin_m:
        return None
    n, u, L, hf = normal[face], tangent[face], length[face], h[face]
    start = vertices[face] + margin_m * n  # offset segment starts, (E, 2)
    nd = dirs_xz @ n.T  # (W, E); an entering ray has nd < 0, then t = h / nd > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = hf / nd
    # along-edge coordinate of the hit, u·(t d - start), must lie on the offset segment
    s = t * (dirs_xz @ u.T) - np.einsum("ij,ij->i", u, start)
    t[(nd >= 0.0) | (s < 0.0) | (s > L)] = np.inf
    best = t.min(axis=1) if len(face) else np.full(len(dirs_xz), np.inf)
    if margin_m > 0.0:
        v = vertices
        b = dirs_xz @ v.T  # (W, V)
        disc = b * b - (np.einsum("ij,ij->i", v, v) - margin_m * margin_m)
        with np.errstate(invalid="ignore"):
            tc = b - np.sqrt(disc)
        tc[(disc < 0.0) | (b <= 0.0)] = np.inf
        np.minimum(best, tc.min(axis=1), out=best)
    return best


def columns_meeting(column_angles_rad: np.ndarray, hulls: list[np.ndarray], margins_m: list[float]) -> slice:
    """The slice of columns whose rays can meet any of the grown hulls.

    ``column_angles_rad`` (W,) increasing: atan2(x, z) of each ray. A ray tangent to a grown
    hull touches it on a vertex arc, so the hulls' angular span is that of the discs of radius
    m around their vertices. Every column when a disc reaches z <= 0 (angles could wrap)."""
    vertices = np.concatenate(hulls)
    margin = np.repeat(np.asarray(margins_m, dtype=np.float64), [len(h) for h in hulls])
    if np.any(vertices[:, 1] <= margin):
        return slice(0, len(column_angles_rad))
    dist = np.sqrt((vertices * vertices).sum(axis=1))
    angle = np.arctan2(vertices[:, 0], vertices[:, 1])
    half = np.arcsin(np.minimum(1.0, margin / dist))
    lo = np.searchsorted(column_angles_rad, np.min(angle - half), side="left")
    hi = np.searchsorted(column_angles_rad, np.max(angle + half), side="right")
    return slice(int(lo), int(hi))


def cast_grown_hulls(dirs_xz: np.ndarray, hulls: list[np.ndarray], margins_m: list[float]) -> tuple[np.ndarray, list[bool]]:
    """Entry ranges (R, W) of every ray into each of R grown hulls (inf on a miss), and per hull
    whether the sensor origin lies inside it (its row is then all inf).

    The computation of :func:`grown_entry_ranges`, batched over the hulls and laid out
    (pieces, columns) so that every reduction runs along contiguous memory. Only the pieces
    that face the origin can be entered: offset edges with h = n·v + m < 0, and vertex arcs
    whose lowest support value over their cone of normals, min ν·v + m, is negative (the
    minimum is -|v| + m when the cone contains -v/|v|, else at one of the two edge normals)."""
    sizes = [len(h) for h in hulls]
    vertices = np.concatenate(hulls)
    offsets = np.concatenate(([0], np.cumsum(sizes)))
    nxt = np.arange(len(vertices)) + 1
    nxt[offsets[1:] - 1] = offsets[:-1]  # each hull's last vertex wraps to its first
    prv = np.empty_like(nxt)
    prv[nxt] = np.arange(len(vertices))
    margin = np.repeat(np.asarray(margins_m, dtype=np.float64), sizes)
    edge = vertices[nxt] - vertices
    length = np.sqrt((edge * edge).sum(axis=1))
    tangent = edge / np.maximum(length, 1e-300)[:, None]
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    nv = (normal * vertices).sum(axis=1)
    h = nv + margin  # edge k runs from vertex k to nxt[k]
    # an edge shorter than 1 nm has no direction to trust; the arcs at its ends cover it
    face = (h < 0.0) & (length > 1e-9)
    inside = [False] * len(hulls)
    for i in range(len(hulls)):
        if not face[offsets[i]:offsets[i + 1]].any():
            inside[i] = distance_to_polygon(np.zeros(2), hulls[i]) <= margins_m[i]
    # vertex arcs: normals from the previous edge's to the next edge's (counter-clockwise)
    n_in, n_out = normal[prv], normal
    back = -vertices
    contains = (n_in[:, 0] * back[:, 1] - n_in[:, 1] * back[:, 0] >= 0.0) & (back[:, 0] * n_out[:, 1] - back[:, 1] * n_out[:, 0] >= 0.0)
    lowest = np.where(contains, -np.sqrt((vertices * vertices).sum(axis=1)), np.minimum((n_in * vertices).sum(axis=1), nv)) + margin
    arc = (lowest < 0.0) & (margin > 0.0)
    out = np.full((len(hulls), len(dirs_xz)), np.inf)
    dirs_t = dirs_xz.T
    # pieces are in robot order: robot i's facing edges / arcs are one contiguous block each
    face_end = np.cumsum([np.count_nonzero(face[offsets[i]:offsets[i + 1]]) for i in range(len(hulls))])
    arc_end = np.cumsum([np.count_nonzero(arc[offsets[i]:offsets[i + 1]]) for i in range(len(hulls))])
    if face_end[-1]:
        n, u, L, hf, m = normal[face], tangent[face], length[face], h[face], margin[face]
        start = vertices[face] + m[:, None] * n
        nd = n @ dirs_t  # (E, W); entering rays have nd < 0, t = h / nd > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = hf[:, None] / nd
        s = t * (u @ dirs_t) - (u * start).sum(axis=1)[:, None]
        t = np.where((nd < 0.0) & (s >= 0.0) & (s <= L[:, None]), t, np.inf)
        lo = 0
        for i, hi in enumerate(face_end.tolist()):
            if hi > lo:
                np.minimum(out[i], t[lo:hi].min(axis=0), out=out[i])
            lo = hi
    if arc_end[-1]:
        v, m = vertices[arc], margin[arc]
        b = v @ dirs_t  # (V, W)
        disc = b * b - ((v * v).sum(axis=1) - m * m)[:, None]
        tc = np.where((disc >= 0.0) & (b > 0.0), b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        lo = 0
        for i, hi in enumerate(arc_end.tolist()):
            if hi > lo:
                np.minimum(out[i], tc[lo:hi].min(axis=0), out=out[i])
            lo = hi
    for i in range(len(hulls)):
        if inside[i]:
            out[i] = np.inf
    return out, inside

