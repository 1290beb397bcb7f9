"""The safety arithmetic, in one place: separation distances and the curtain's thickness.

The planner grows each robot's hull by :func:`protective_margin`, the arbiter maps hits to
robots with :func:`stationary_margin_m` until a curtain reports its margin, and the simulator
aims and times its approaches with it; the planner, the driver, the arbiter and the
reconstructor all take a curtain's thickness from :func:`curtain_half_thickness_m`. Nothing
else computes these: change a formula here and every service follows.

**Separation distance.** ISO 13855 gives the minimum distance of a protective device from a
hazard for a person approaching at speed K during the system's response time T:
``S = K·T + C``. ISO/TS 15066 (speed and separation monitoring) adds the robot's own motion and
the uncertainties: ``S_p = S_h + S_r + S_s + C + Z_d + Z_r``. Here, per robot:

- ``T_r`` (reaction) = frame period x (debounce + 1) + planning + transport: the time from a
  person crossing the curtain to the stop being issued (the debounce window of K frames plus
  the frame that trips, the curtain's planning and the bus hops). On an interleaved sensor
  (n robots' curtains in turn) the frame period is the robot's own (n camera frames) and its
  debounce window ``ceil(K / n)`` of its frames (:func:`debounce_window_frames`): the same K
  camera frames of persisting hits, not n times as long;
- ``T_s`` = the robot's stopping time (STOP issued -> at rest), from the cell config;
- ``S_h = K·(T_r + T_s)``: the person's approach (ISO 13855's K·T);
- ``S_r = v_r·T_r`` and ``S_s = v_r·T_s``: the robot's own travel towards the person, with
  ``v_r`` the bound on the speed of any point of its collision geometry at the planned pose
  (``RobotModel.point_velocity_bound_mps``). ``S_s`` takes no credit for braking (constant
  speed through the stop), which over-estimates ISO/TS 15066's integral of the braking curve;
- ``Z = position uncertainty + sampling error of the hull + v_r x one frame period``: encoder
  and calibration error, the gap between the sampled points' hull and the true primitives,
  and the robot's motion between the predicted capture instant and the end of the frame that
  images the curtain (the curtain is swept column by column over a frame period);
- ``C`` = the configured intrusion allowance (reach-through).

For a stationary robot the margin is ISO 13855's ``K·T + C`` plus ``Z``. ``margin_mode =
"fixed"`` replaces all of this by ``fixed_margin_m`` (the paper's code used 0.30 m).

**Curtain thickness.** The lit slab around a curtain point at depth z is
``2·δ·(z² + b²)/b`` thick (δ the laser's divergence, b the baseline; about 4 cm at 2 m for
δ = 0.055°, b = 0.2 m): a hit anywhere in it is the curtain's.

Pure arithmetic: no zenoh, no state. :func:`curtain_half_thickness_m` is plain arithmetic on
purpose, so that the arbiter's compiled kernel compiles this very function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Cell

__all__ = [
    "ResponseTimes",
    "MarginBreakdown",
    "debounce_window_frames",
    "response_times",
    "protective_margin",
    "stationary_margin_m",
    "curtain_half_thickness_m",
    "curtain_thickness_m",
]


@dataclass(frozen=True)
class ResponseTimes:
    """The timing terms of one robot's margin, s."""

    reaction_s: float  # T_r: crossing -> stop issued
    stopping_s: float  # T_s: stop issued -> at rest
    frame_period_s: float

    @property
    def total_s(self) -> float:
        """ISO 13855's T = T_r + T_s."""
        return self.reaction_s + self.stopping_s


@dataclass(frozen=True)
class MarginBreakdown:
    """Every term of a margin, m; ``total_m`` is what the hull is grown by."""

    human_m: float  # S_h = K·T
    intrusion_m: float  # C
    robot_reaction_m: float  # S_r = v_r·T_r
    robot_stopping_m: float  # S_s = v_r·T_s
    uncertainty_m: float  # Z: position + sampling + v_r·frame
    robot_speed_mps: float  # v_r
    fixed: bool = False

    @property
    def iso13855_m(self) -> float:
        """ISO 13855's S = K·T + C."""
        return self.human_m + self.intrusion_m

    @property
    def total_m(self) -> float:
        return self.human_m + self.intrusion_m + self.robot_reaction_m + self.robot_stopping_m + self.uncertainty_m


def debounce_window_frames(cell: Cell, robot_id: str, turns: int = 1) -> int:
    """Consecutive frames with hits that trip a robot's stop on a sensor whose safety slots take
    ``turns`` robots' curtains in turn (``SensorConfig.turns``; 1: every safety frame is every
    guarded robot's): ``K + 1`` (one when strict or K = 0) without interleaving, and
    ``ceil(K / turns) + 1`` of the robot's own frames with it.

    K (``debounce_frames``) is a noise filter of K camera frames: hits must persist that long
    before they stop a robot. An interleaved robot's frames come every ``turns``-th camera frame,
    so K + 1 of them would ask the hits to persist ``turns`` times as long, and the margin grows
    with it (measured on ``testbed-8plc``: 5 of a robot's frames at 28.5 Hz are 175 ms, and a
    hand crossing its curtain at 1.6 m/s stayed in the slab for 2-4 of them;
    docs/stop_arbiter.md). ``ceil(K / turns)`` frames span the same K camera frames."""
    if cell.strict(robot_id):
        return 1
    k = cell.debounce_frames(robot_id)
    if k == 0:
        return 1
    return -(-k // max(1, turns)) + 1


def response_times(cell: Cell, robot_id: str, frame_period_s: float, turns: int = 1) -> ResponseTimes:
    """The reaction and stopping times of one robot, from the cell's safety section, for
    frames of ``frame_period_s`` (the robot's own: ``SensorConfig.robot_frame_period_s``) on a
    sensor of ``turns`` (:func:`debounce_window_frames`).

    A strict robot trips on the first frame with a hit, so its debounce window is one frame."""
    safety = cell.safety
    frames = debounce_window_frames(cell, robot_id, turns)
    reaction_s = frame_period_s * frames + safety.planning_s + safety.transport_s
    return ResponseTimes(reaction_s, cell.stopping_time_s(robot_id), frame_period_s)


def protective_margin(
    times: ResponseTimes,
    *,
    human_speed_mps: float,
    robot_speed_mps: float,
    intrusion_allowance_m: float = 0.0,
    position_uncertainty_m: float = 0.0,
    sampling_error_m: float = 0.0,
    fixed_margin_m: float | None = None,
) -> MarginBreakdown:
    """The margin of one robot (see the module docstring); ``fixed_margin_m`` overrides it."""
    if fixed_margin_m is not None:
        return MarginBreakdown(0.0, 0.0, 0.0, 0.0, fixed_margin_m, robot_speed_mps, fixed=True)
    v_r = max(0.0, robot_speed_mps)
    return MarginBreakdown(
        human_m=human_speed_mps * times.total_s,
        intrusion_m=intrusion_allowance_m,
        robot_reaction_m=v_r * times.reaction_s,
        robot_stopping_m=v_r * times.stopping_s,
        uncertainty_m=position_uncertainty_m + sampling_error_m + v_r * times.frame_period_s,
        robot_speed_mps=v_r,
    )


def stationary_margin_m(cell: Cell, robot_id: str, frame_period_s: float, turns: int = 1) -> float:
    """The margin of a robot at rest (m): ISO 13855's ``K·T + C`` plus the position uncertainty,
    or ``fixed_margin_m`` when ``margin_mode = "fixed"``; ``T`` as in :func:`response_times`.

    What the arbiter maps hits with until a curtain reports its margin, and what the simulator
    takes as a robot's protective distance; the planner's margin for a robot with no speed and
    no sampling error is the same number."""
    s = cell.safety
    return protective_margin(
        response_times(cell, robot_id, frame_period_s, turns),
        human_speed_mps=s.human_speed_mps,
        robot_speed_mps=0.0,
        intrusion_allowance_m=s.intrusion_allowance_m,
        position_uncertainty_m=s.position_uncertainty_m,
        fixed_margin_m=s.fixed_margin_m if s.margin_mode == "fixed" else None,
    ).total_m


def curtain_half_thickness_m(depth_m, divergence_rad, baseline_m):
    """Half the curtain's thickness at depth z, ``δ·(z² + b²)/b`` (m), for a float or an array.

    Plain arithmetic (no numpy call), so numba compiles it into the arbiter's kernel."""
    return divergence_rad * (depth_m * depth_m + baseline_m * baseline_m) / baseline_m


def curtain_thickness_m(depth_m: np.ndarray | float, divergence_rad: float, baseline_m: float) -> np.ndarray:
    """Curtain thickness at depth z (m): ``2·δ·(z² + b²)/b``, as a float64 array."""
    return 2.0 * curtain_half_thickness_m(np.asarray(depth_m, dtype=np.float64), divergence_rad, baseline_m)
