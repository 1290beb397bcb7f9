"""The arbiter's stop path, compiled with numba: which hits of a Detection threaten which robot.

:func:`hit_threats` is the geometry of ``Arbiter.threatened`` (see its docstring) in one pass
over the hits: each hit into the sensor frame, its protective distance grown by half the
curtain's thickness at its depth, its distance to each robot's prism (the x-z support lines
times the y extent), and the column-owner rules. As numpy array code the same steps cost
~20 small-array calls per robot, tens of µs hot and several times that with cold caches, on
the path from a Detection to a stop; compiled (``cache=True``: on disk after the first run)
they cost a few µs. ``tests/test_arbiter_core.py`` holds it to the numpy formulation.

Never imports zenoh.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from common.safety import curtain_half_thickness_m

__all__ = ["hit_threats"]

# The one formula of the curtain's thickness, compiled into the kernel. numba's disk cache keys
# on this file only: after changing the formula in common/safety.py, clear __pycache__.
_half_thickness_m = numba.njit(inline="always")(curtain_half_thickness_m)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def hit_threats(points_world, rot_t, trans, divergence_rad, baseline_m, owners, own_index, fresh, reach_m, y_min, y_max, planes, out):
    """Fill ``out`` (R, K) bool: hit k threatens robot r.

    points_world (K, 3) float32; ``rot_t``/``trans``: world point @ rot_t + trans = sensor frame;
    owners (K,) int16, each hit's column owner (index into the Detection's robots, -1 none);
    per robot r: ``own_index[r]`` its index in the Detection's robots (-1 absent), ``fresh[r]``
    whether its joints are fresh, ``reach_m[r]`` its protective distance before the curtain's
    half thickness, its y extent ``y_min[r]..y_max[r]`` and support lines ``planes[r]`` (D, 3)
    ``(n_x, n_z, -h)``. Without fresh joints a robot is threatened by the hits of its own columns
    and of columns without owner (fail closed); with them, by hits within reach of its prism,
    and by hits of its own columns within its y extent grown by reach."""
    n_hits = points_world.shape[0]
    n_robots = fresh.shape[0]
    n_dirs = planes.shape[1]
    for i in range(n_hits):
        px = np.float64(points_world[i, 0])
        py = np.float64(points_world[i, 1])
        pz = np.float64(points_world[i, 2])
        x = px * rot_t[0, 0] + py * rot_t[1, 0] + pz * rot_t[2, 0] + trans[0]
        y = px * rot_t[0, 1] + py * rot_t[1, 1] + pz * rot_t[2, 1] + trans[1]
        z = px * rot_t[0, 2] + py * rot_t[1, 2] + pz * rot_t[2, 2] + trans[2]
        half_thickness = _half_thickness_m(z, divergence_rad, baseline_m)
        owner = owners[i]
        for r in range(n_robots):
            own = owner >= 0 and owner == own_index[r]
            if not fresh[r]:
                out[r, i] = own or owner < 0
                continue
            reach = reach_m[r] + half_thickness
            across = 0.0
            for d in range(n_dirs):
                s = planes[r, d, 0] * x + planes[r, d, 1] * z + planes[r, d, 2]
                if s > across:
                    across = s
            along = max(y_min[r] - y, y - y_max[r], 0.0)
            if math.sqrt(across * across + along * along) <= reach:
                out[r, i] = True
            else:
                out[r, i] = own and y >= y_min[r] - reach and y <= y_max[r] + reach
