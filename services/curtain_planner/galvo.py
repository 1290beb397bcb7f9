"""Make a curtain followable by the galvo, only ever pulling control points towards the sensor.

The mirror limits are on the beam angle θ_c of each column (``SensorModel.laser_angles_rad``):
adjacent steps |Δθ| <= v (velocity) and changes of step |Δ²θ| <= a (acceleration). θ grows
monotonically with the range along the column's ray, so "towards the sensor" is "lower θ",
and any θ' <= θ keeps the control point between the sensor and the hull's entry point, never
inside a hull. Within each chain of lit columns (NaN = laser off breaks the chain):

1. Lipschitz envelope: θ <- min_k (θ_k + v·|c - k|), the greatest minorant with |Δθ| <= v
   (a forward and a backward pass).
2. Valleys (Δ²θ > a, e.g. where a ramp meets a hull's silhouette): at each such column, a
   parabola of curvature a tangent between the two slopes and capped at slope ±v is laid
   under the curve and the curve takes the minimum. A minimum of sequences with Δ² <= a and
   |Δ| <= v keeps both, so this removes every valley without breaking step 1. A chain with
   more than a couple of dozen valleys instead gets one forward pass capping each step at
   the previous step + a (linear time, a little less tight).
3. Peaks (Δ²θ < -a, e.g. where two robots' curtains meet): the greatest minorant with
   Δ²θ >= -a, i.e. the lower convex envelope of θ + a·c²/2, minus a·c²/2 (one monotone-chain
   pass). It keeps |Δθ| <= v and never raises Δ²θ at the columns it keeps, so it adds no valley.

The limits are applied with a small slack so that rounding the result to float32 (towards
the sensor) stays feasible. Columns whose point lies outside the laser's fan: a point beyond
+half-FOV is pulled in to the fan's edge (towards the sensor); one beyond -half-FOV cannot
be lit by pulling in and is switched off (NaN), as are points pulled behind the laser.

The planner brings the fallback columns beside the robots' runs down to meet them before this
stage (``kernels._join_runs``), so that a run starts without a step to lower across;
:func:`make_feasible` takes the ranges as they are.

The stage itself is compiled (``kernels.make_feasible_angles``, run inside the planner's
per-frame kernel); this module is its sensor-level entry point. Never imports zenoh.
"""

from __future__ import annotations

import numpy as np

from common.sensor import SensorModel
from services.curtain_planner.kernels import beam_angles, make_feasible_angles

__all__ = ["make_feasible"]


def make_feasible(sensor: SensorModel, ranges_m: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray]:
    """(ranges (W,), feasible, lit (W,) bool) for planned ranges (W,) float64 (NaN = off).

    The result is never further from the sensor than the input, column by column; ``lit``
    is False where a column has no control point (off, or could not be lit)."""
    ranges = np.ascontiguousarray(ranges_m, dtype=np.float64)
    out = np.empty_like(ranges)
    theta = np.empty_like(ranges)
    beam_angles(ranges, sensor.column_dirs_xz, sensor.baseline_m, theta)
    feasible = make_feasible_angles(
        ranges, theta, sensor.column_dirs_xz, sensor.baseline_m, sensor.laser_half_fov_rad,
        sensor.max_step_rad, sensor.max_step_change_rad, out,
    )
    return out, bool(feasible), np.isfinite(out)
