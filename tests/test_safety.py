"""The safety arithmetic (common.safety) against the standards' worked numbers, and the one
formula each service uses: the planner's, the arbiter's and the simulator's margins agree."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import load_cell
from common.messages import Shape
from common.safety import (
    ResponseTimes,
    curtain_half_thickness_m,
    curtain_thickness_m,
    debounce_window_frames,
    protective_margin,
    response_times,
    stationary_margin_m,
)
from common.sensor import SensorModel
from common.shapes import distance_to_shape
from services.stop_arbiter.core import default_margin_m
from services.testbed_sim.core import protective_distance_m

CELL = load_cell("testbed")


def iso13855_c_m(resolution_m: float) -> float:
    """ISO 13855's intrusion allowance for an ESPE of detection capability d <= 40 mm: 8·(d - 14 mm)."""
    return 8.0 * (resolution_m - 0.014)


@pytest.mark.parametrize(
    "k_mps, t_s, d_m, expected_m",
    [
        (2.0, 0.10, 0.014, 0.200),  # a 14 mm curtain, T = 100 ms: S = 2000·0.1 + 0 = 200 mm
        (2.0, 0.30, 0.030, 0.728),  # 30 mm, T = 300 ms: S = 2000·0.3 + 8·16 = 728 mm (> 500 mm ...)
        (1.6, 0.30, 0.030, 0.608),  # ... so K = 1600 mm/s: S = 1600·0.3 + 128 = 608 mm (>= 500 mm: kept)
        (1.6, 0.25, 0.040, 0.608),  # 40 mm, T = 250 ms: 1600·0.25 + 8·26 = 608 mm
    ],
)
def test_the_stationary_term_is_iso13855_s_equals_k_t_plus_c(k_mps, t_s, d_m, expected_m):
    times = ResponseTimes(reaction_s=t_s / 3, stopping_s=t_s * 2 / 3, frame_period_s=1 / 60)
    margin = protective_margin(times, human_speed_mps=k_mps, robot_speed_mps=0.0, intrusion_allowance_m=iso13855_c_m(d_m))
    assert margin.iso13855_m == pytest.approx(expected_m, abs=1e-12)
    assert margin.total_m == pytest.approx(expected_m, abs=1e-12)  # no robot motion, no uncertainty


def test_a_moving_robot_adds_iso_ts_15066_s_r_s_s_and_z():
    # S_p = S_h + S_r + S_s + C + Z: v_h = 1.6 m/s, T_r = 0.1 s, T_s = 0.3 s, v_r = 0.5 m/s, C = 0.1 m,
    # Z = 20 mm position + 5 mm sampling + v_r·(1/50 s frame) = 35 mm
    times = ResponseTimes(reaction_s=0.1, stopping_s=0.3, frame_period_s=0.02)
    m = protective_margin(times, human_speed_mps=1.6, robot_speed_mps=0.5, intrusion_allowance_m=0.1, position_uncertainty_m=0.02, sampling_error_m=0.005)
    assert (m.human_m, m.robot_reaction_m, m.robot_stopping_m) == pytest.approx((0.64, 0.05, 0.15), abs=1e-12)
    assert m.uncertainty_m == pytest.approx(0.035, abs=1e-12)
    assert m.total_m == pytest.approx(0.64 + 0.05 + 0.15 + 0.1 + 0.035, abs=1e-12)
    assert protective_margin(times, human_speed_mps=1.6, robot_speed_mps=0.5, fixed_margin_m=0.3).total_m == 0.3


def test_response_time_is_the_debounce_window_plus_planning_transport_and_stopping():
    s = CELL.safety
    for robot in CELL.robots:
        frames = 1 if CELL.strict(robot.id) else CELL.debounce_frames(robot.id) + 1
        t = response_times(CELL, robot.id, 1 / 60)
        assert t.reaction_s == pytest.approx(frames / 60 + s.planning_s + s.transport_s)
        assert t.total_s == pytest.approx(t.reaction_s + CELL.stopping_time_s(robot.id))


@pytest.mark.parametrize("k, turns, strict, expected", [
    (4, 1, False, 5), (4, 2, False, 3), (4, 3, False, 3), (4, 4, False, 2), (5, 2, False, 4), (1, 2, False, 2),
    (0, 2, False, 1), (4, 2, True, 1),
])
def test_an_interleaved_robots_debounce_window_spans_the_same_k_camera_frames(tmp_path, k, turns, strict, expected):
    """K + 1 frames without interleaving; ceil(K / n) + 1 of the robot's own frames when n
    robots' curtains take the safety slots in turn; one when strict or K = 0."""
    path = tmp_path / "k.toml"
    text = CELL.path.read_text().replace("debounce_frames = 4", f"debounce_frames = {k}").replace("strict = false", f"strict = {str(strict).lower()}")
    path.write_text(text)
    cell = load_cell(str(path))
    assert cell.debounce_frames("gp4-a1") == k and cell.strict("gp4-a1") == strict
    assert debounce_window_frames(cell, "gp4-a1", turns) == expected
    t = response_times(cell, "gp4-a1", turns / 60, turns)
    assert t.reaction_s == pytest.approx(expected * turns / 60 + cell.safety.planning_s + cell.safety.transport_s)


def test_planner_arbiter_and_simulator_share_one_stationary_margin():
    s = CELL.safety
    for robot in CELL.robots:
        guards = [CELL.sensor(g) for g in CELL.guards_of(robot.id)]
        period_s = max(g.frame_period_s for g in guards)
        by_hand = s.human_speed_mps * response_times(CELL, robot.id, period_s).total_s + s.intrusion_allowance_m + s.position_uncertainty_m
        margin = stationary_margin_m(CELL, robot.id, period_s)
        assert margin == pytest.approx(by_hand, abs=1e-12)
        assert default_margin_m(CELL, robot.id, period_s) == margin
        assert protective_distance_m(CELL, robot.id) == margin
        at_rest = protective_margin(response_times(CELL, robot.id, period_s), human_speed_mps=s.human_speed_mps, robot_speed_mps=0.0,
                                    intrusion_allowance_m=s.intrusion_allowance_m, position_uncertainty_m=s.position_uncertainty_m)
        assert at_rest.total_m == margin  # the planner's margin for a robot at rest, sampled exactly


def test_fixed_mode_is_the_fixed_margin_everywhere(tmp_path):
    path = tmp_path / "fixed.toml"
    path.write_text(CELL.path.read_text().replace('margin_mode = "computed"', 'margin_mode = "fixed"'))
    cell = load_cell(path)
    for robot in cell.robots:
        assert stationary_margin_m(cell, robot.id, 1 / 60) == cell.safety.fixed_margin_m
        assert default_margin_m(cell, robot.id, 1 / 60) == protective_distance_m(cell, robot.id) == cell.safety.fixed_margin_m


def test_curtain_thickness_is_about_4_cm_at_2_m():
    # 2·δ·(z² + b²)/b with δ = 0.055°, b = 0.2 m, z = 2 m: 2·9.599e-4·4.04/0.2 = 38.8 mm
    assert float(curtain_thickness_m(2.0, math.radians(0.055), 0.2)) == pytest.approx(0.03878, abs=1e-5)
    model = SensorModel.from_config(CELL.sensors[0])
    depths = np.linspace(0.2, 6.0, 7)
    np.testing.assert_array_equal(model.thickness_m(depths), curtain_thickness_m(depths, model.divergence_rad, model.baseline_m))


_compiled_half = numba.njit(curtain_half_thickness_m)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 20.0), st.floats(1e-5, 1e-2), st.floats(0.05, 1.0))
def test_the_compiled_half_thickness_is_the_numpy_one(z, divergence, baseline):
    assert _compiled_half(z, divergence, baseline) == float(curtain_thickness_m(z, divergence, baseline)) / 2.0


def test_a_robot_primitive_and_the_same_world_shape_are_at_one_signed_distance():
    model = CELL.robot_models["gp4-a1"]
    robot = next(r for r in CELL.robots if r.id == "gp4-a1")
    q = np.array([0.3, 0.2, -0.1, 0.4, -0.8, 0.5])
    rng = np.random.default_rng(3)
    points = rng.uniform([-0.5, -1.0, 0.0], [1.5, 1.0, 1.5], (200, 3))
    per_primitive = model.distances_to_primitives(points, q, robot.world_from_base)
    for row, (prim, pose) in zip(per_primitive, model.primitive_poses_in_world(q, robot.world_from_base)):
        size = list(prim.size_m) if prim.kind == "box" else [prim.radius_m, prim.length_m if prim.kind == "cylinder" else 0.0, 0.0]
        shape = Shape(owner="gp4-a1", kind=prim.kind, world_from_shape=pose, size_m=size, reflectance=0.5)
        np.testing.assert_allclose(row, distance_to_shape(points, shape), atol=1e-12)
