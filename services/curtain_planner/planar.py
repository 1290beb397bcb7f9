"""Fixed planar curtains: the paper's baseline for its latency table ("fixed planar curtains").

A plane of constant depth, fixed once: at a configured depth, or at the front of the first
dynamic envelope planned (its nearest control point over the robots' columns), so that the
robots work behind it. The dynamic plan still runs every frame underneath, for its flags: a
robot whose joints go stale is flagged on the planar curtain too (fail closed).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from common.sensor import SensorModel
from services.curtain_planner.core import CurtainPlan


class FixedPlanar:
    """Turns each dynamic plan into the same fixed planar curtain."""

    def __init__(self, sensor: SensorModel, depth_m: float | None = None):
        self.sensor = sensor
        self.depth_m = depth_m
        self.ranges_m: np.ndarray | None = None
        self.owners: np.ndarray | None = None

    def _fix(self, plan: CurtainPlan) -> bool:
        depth = self.depth_m
        if depth is None:
            owned = (plan.owners >= 0) & np.isfinite(plan.raw_ranges_m)
            if plan.flagged or not owned.any():
                return False  # wait for a complete plan to place the plane in front of
            depth = float(np.min(self.sensor.depth_m(plan.raw_ranges_m)[owned]))
        ranges = depth / self.sensor.column_dirs_xz[:, 1]
        ranges = np.where(self.sensor.in_laser_fov(ranges), ranges, np.nan)
        self.depth_m, self.ranges_m = depth, ranges
        self.owners = np.where(np.isfinite(ranges), plan.owners, -1).astype(np.int16)
        return True

    def apply(self, plan: CurtainPlan) -> CurtainPlan:
        """The planar curtain carrying the dynamic plan's flags and stamps."""
        if self.ranges_m is None and not self._fix(plan):
            off = np.full_like(plan.ranges_m, np.nan)
            flagged = dict(plan.flagged) or {r: "planar curtain not placed yet" for r in plan.robots}
            return dataclasses.replace(plan, ranges_m=off, flagged=flagged, shells=[])
        assert self.ranges_m is not None and self.owners is not None
        # The plane lies in front of this frame's envelope by (envelope range - plane range) along
        # each of the robots' columns: a hit on it is at most that much farther from a robot than
        # the margin. Reporting that as the curtain's margin lets the arbiter map such hits to the
        # robot, as the paper's planar curtains stop on any return.
        both = (plan.owners >= 0) & np.isfinite(plan.raw_ranges_m) & np.isfinite(self.ranges_m)
        ahead = float(np.max(plan.raw_ranges_m[both] - self.ranges_m[both], initial=0.0))
        return dataclasses.replace(plan, ranges_m=self.ranges_m.copy(), owners=self.owners.copy(),
                                   feasible=self.sensor.galvo_feasible(self.ranges_m),
                                   reported_margin_m=plan.margin_m + max(0.0, ahead), shells=[])  # a fixed plane sweeps no zone
