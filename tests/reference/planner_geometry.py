"""2D geometry of a safety curtain: hulls in the sensor x-z plane and exact ray casts against
their Minkowski sum with a disc (the hull "grown" by the margin).

The grown hull ``H ⊕ D(m)`` of a convex polygon H is bounded by the edges of H pushed out by
m along their outward normals and by arcs of radius m around H's vertices. A ray from the
sensor origin that starts outside it first meets it on that boundary, so its entry range is
the smallest positive hit over the offset edge segments and the full vertex circles (every
point of either lies in the grown hull, and the boundary is covered by them): exact, with no
discretised arcs.

This is the numpy reference (Qhull for the hull, arrays over columns x pieces), used only by the
tests: the planner's per-frame path runs the same geometry compiled
(``services/curtain_planner/kernels.py``), and the tests hold the two to each other.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

__all__ = ["hull_xz", "grown_entry_ranges", "distance_to_polygon"]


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
