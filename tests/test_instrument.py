"""Tests of deploy.instrument: the paper's score by hand, the searches against each other,
layout validation, the command line and the plot."""

from __future__ import annotations

import itertools
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deploy.instrument import bench, cli, core
from deploy.instrument.layout import LAYOUT_DIR, LayoutError, layout_path, load_layout, parse_layout, to_problem

TINY = LAYOUT_DIR / "tiny.toml"


def square(cx: float, cy: float, half: float = 0.5) -> list[list[float]]:
    return [[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]]


def line_problem(robots, *, occlusion=False, fov_deg=60.0, range_m=8.0):
    """4 x 4 m cell, grid x, y in {0, 2, 4}, headings every 90 deg (0 faces +x)."""
    return core.make_problem(robots, (4.0, 4.0), math.radians(fov_deg), range_m, (3, 3, 4), occlusion=occlusion)


# --------------------------------------------------------------------------- score by hand


def test_one_robot_one_plc_scores_the_subtended_angle():
    # PLC at (0, 2) facing +x; the robot's near edge x = 2, y in [1.5, 2.5] is 2 m away.
    problem = line_problem([[[2.0, 1.5], [3.0, 1.5], [3.0, 2.5], [2.0, 2.5]]])
    west = core.pose_index(problem, 0, 1, 0)
    expected = 2.0 * math.atan(0.5 / 2.0)
    assert core.score_paper(problem, [west]) == pytest.approx(expected, rel=1e-12)
    tables = core.precompute(problem)
    assert core.score_batch(problem, tables, np.array([[west]]))[0] == core.score_paper(problem, [west])
    cov = core.coverage(problem, tables, [west])
    assert cov.observed_mask.tolist() == [0b1001]  # corners 0 and 3, the west edge
    assert cov.corners_visible == 2 and cov.visible_pct == 50.0


def test_two_plcs_on_opposite_sides_earn_the_full_robot_bonus():
    problem = line_problem([[[2.0, 1.5], [3.0, 1.5], [3.0, 2.5], [2.0, 2.5]]])
    west = core.pose_index(problem, 0, 1, 0)  # (0, 2) facing +x
    east = core.pose_index(problem, 2, 1, 2)  # (4, 2) facing -x: near edge 1 m away
    expected = 2.0 * math.atan(0.25) + 2.0 * math.atan(0.5) + 10.0
    assert core.score_paper(problem, [west, east]) == pytest.approx(expected, rel=1e-12)
    # The same PLC twice adds nothing: its corners are already observed.
    assert core.score_paper(problem, [west, west]) == core.score_paper(problem, [west])
    tables = core.precompute(problem)
    cov = core.coverage(problem, tables, [west, east])
    assert cov.robots_fully_observed == 1 and cov.visible_pct == 100.0
    assert cov.angle_sum_rad == pytest.approx(expected - 10.0, rel=1e-12)


def test_field_of_view_range_and_footprint_limit_what_a_plc_sees():
    robot = [[2.0, 1.5], [3.0, 1.5], [3.0, 2.5], [2.0, 2.5]]
    west_facing_away = (0, 1, 2)  # (0, 2) facing -x
    assert core.score_paper(line_problem([robot]), [core.pose_index(line_problem([robot]), *west_facing_away)]) == 0.0
    # Corners at +-14 deg fall outside a 20 deg fan (half-angle 10 deg).
    narrow = line_problem([robot], fov_deg=20.0)
    assert core.score_paper(narrow, [core.pose_index(narrow, 0, 1, 0)]) == 0.0
    short = line_problem([robot], range_m=2.0)  # near corners sqrt(4.25) m away
    assert core.score_paper(short, [core.pose_index(short, 0, 1, 0)]) == 0.0
    # A PLC standing on a robot's footprint sees nothing, not even the other robot.
    on_robot = line_problem([square(2.0, 2.0, 0.3), robot[:]])
    assert core.score_paper(on_robot, [core.pose_index(on_robot, 1, 1, 0)]) == 0.0
    tables = core.precompute(on_robot)
    assert not tables.in_view[core.pose_index(on_robot, 1, 1, 0)].any()


def test_a_robot_hides_the_one_behind_it_only_with_occlusion():
    front, back = square(1.5, 2.0), square(3.5, 2.0)
    for occlusion in (False, True):
        problem = line_problem([front, back], occlusion=occlusion)
        west = core.pose_index(problem, 0, 1, 0)
        tables = core.precompute(problem)
        assert bool(tables.in_view[west, 1]) is (not occlusion)
        assert tables.in_view[west, 0]
        # Coverage is honest either way: the back robot is hidden, the front shows its near edge.
        assert tables.visible_mask[west].tolist() == [0b1001, 0]
        assert tables.visible_mask_no_occlusion[west].tolist() == [0b1001, 0b1001]
        assert core.score_batch(problem, tables, np.array([[west]]))[0] == core.score_paper(problem, [west])


def test_a_ray_grazing_a_corner_is_not_hidden_but_one_along_a_diagonal_is():
    box = np.array(square(2.0, 2.0), dtype=float)  # corners (1.5,1.5) .. (2.5,2.5)
    assert not core._segment_hidden_by(0.0, 0.0, 1.0, 3.0, box)  # misses it
    assert not core._segment_hidden_by(0.5, 2.5, 3.5, 2.5, box)  # slides along the top edge
    assert core._segment_hidden_by(0.0, 0.0, 3.0, 3.0, box)  # through two opposite corners
    assert core._segment_hidden_by(0.0, 2.0, 4.0, 2.0, box)


# --------------------------------------------------------------------------- searches agree


@st.composite
def problems(draw, max_robots=3):
    """Random layouts: rotated rectangles in a 6 x 6 m cell on a small grid."""
    n = draw(st.integers(1, max_robots))
    robots = []
    for _ in range(n):
        cx, cy = draw(st.floats(1.0, 5.0)), draw(st.floats(1.0, 5.0))
        w, h = draw(st.floats(0.3, 1.2)), draw(st.floats(0.3, 1.2))
        yaw = draw(st.floats(0.0, math.pi))
        c, s = math.cos(yaw), math.sin(yaw)
        robots.append([[cx + c * x - s * y, cy + s * x + c * y] for x, y in [(-w, -h), (w, -h), (w, h), (-w, h)]])
    fov = math.radians(draw(st.sampled_from([40.0, 60.8, 120.0])))
    steps = (draw(st.integers(2, 6)), draw(st.integers(2, 6)), draw(st.integers(1, 8)))
    return core.make_problem(robots, (6.0, 6.0), fov, draw(st.sampled_from([3.0, 8.0])), steps, occlusion=draw(st.booleans()))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problem=problems(), n_plcs=st.integers(1, 3), seed=st.integers(0, 2**32 - 1))
def test_fast_gives_the_paper_result_bit_for_bit(problem, n_plcs, seed):
    paper = core.search_paper(problem, n_plcs, 300, seed)
    fast = core.search_fast(problem, core.precompute(problem), n_plcs, 300, seed)
    assert fast.score == paper.score  # exact, not approximate
    assert fast.pose_indices.tolist() == paper.pose_indices.tolist()


def test_fast_matches_paper_on_the_three_robot_layout_across_batches():
    problem = to_problem(load_layout(LAYOUT_DIR / "three.toml"), grid_steps=(20, 20, 20))
    n = core.SAMPLE_BATCH + 2000  # spans two batches of the shared sampler
    paper = core.search_paper(problem, 2, n, seed=3)
    fast = core.search_fast(problem, core.precompute(problem), 2, n, seed=3)
    assert (fast.score, fast.pose_indices.tolist()) == (paper.score, paper.pose_indices.tolist())
    assert paper.score > 10.0  # it found a configuration that fully observes a robot


@settings(max_examples=25, deadline=None)
@given(problem=problems(), data=st.data())
def test_score_does_not_depend_on_plc_order_and_batch_equals_scalar(problem, data):
    poses = data.draw(st.lists(st.integers(0, problem.n_poses - 1), min_size=1, max_size=4))
    tables = core.precompute(problem)
    perms = np.array(list(itertools.permutations(poses)))
    scores = core.score_batch(problem, tables, perms)
    assert np.all(scores == scores[0])
    assert scores[0] == core.score_paper(problem, poses)
    cov = core.coverage(problem, tables, poses)
    # Honest visibility never exceeds the transparent-robot count. With occlusion the score
    # only counts corners truly visible; without it, it may count a corner behind the robot's
    # own body (hypothesis found one: a thin rectangle seen from beside its long edge).
    assert np.all(cov.visible_mask & ~cov.visible_mask_no_occlusion == 0)
    if problem.occlusion:
        assert np.all(cov.observed_mask & ~cov.visible_mask == 0)
    assert 0.0 <= cov.visible_pct <= cov.visible_no_occlusion_pct <= 100.0
    assert cov.angle_sum_rad + problem.full_robot_bonus * cov.robots_fully_observed == pytest.approx(scores[0], abs=1e-9)


def naive_best(problem: core.Problem, n_plcs: int) -> tuple[float, list[int]]:
    """Best multiset by a plain loop over the scalar, geometry-only score."""
    best_score, best = -math.inf, None
    for combo in itertools.combinations_with_replacement(range(problem.n_poses), n_plcs):
        score = core.score_paper(problem, combo)
        if score > best_score:
            best_score, best = score, list(combo)
    return best_score, best


@pytest.mark.parametrize("occlusion", [False, True])
def test_exhaustive_equals_a_naive_loop_over_all_pairs(occlusion):
    problem = to_problem(load_layout(TINY), occlusion=occlusion)
    result = core.search_exhaustive(problem, core.precompute(problem), 2)
    score, poses = naive_best(problem, 2)
    assert result.score == score and result.pose_indices.tolist() == poses
    assert result.evaluations == problem.n_poses * (problem.n_poses + 1) // 2
    assert score > 10.0  # the tiny layout admits a fully observed robot


def test_exhaustive_equals_a_naive_loop_over_all_triples():
    problem = to_problem(load_layout(TINY), grid_steps=(3, 3, 4))
    result = core.search_exhaustive(problem, core.precompute(problem), 3)
    assert (result.score, result.pose_indices.tolist()) == naive_best(problem, 3)


def test_exhaustive_is_at_least_every_random_sample():
    problem = to_problem(load_layout(TINY))
    tables = core.precompute(problem)
    best = core.search_exhaustive(problem, tables, 2).score
    assert core.search_fast(problem, tables, 2, 20_000, seed=1).score <= best


def test_anneal_reaches_the_exhaustive_optimum_with_far_fewer_evaluations():
    problem = to_problem(load_layout(LAYOUT_DIR / "three.toml"), grid_steps=(10, 10, 20))
    tables = core.precompute(problem)
    truth = core.search_exhaustive(problem, tables, 2)
    found = core.search_anneal(problem, tables, 2, seed=0, evaluations=100_000)
    assert found.score == pytest.approx(truth.score, abs=1e-12)
    assert core.score_paper(problem, found.pose_indices) == found.score
    assert found.evaluations < truth.evaluations / 10


def test_anneal_on_the_tiny_layout_matches_exhaustive_for_three_plcs():
    problem = to_problem(load_layout(TINY), grid_steps=(3, 3, 4))
    tables = core.precompute(problem)
    truth = core.search_exhaustive(problem, tables, 3)
    assert core.search_anneal(problem, tables, 3, seed=5, evaluations=5000).score == pytest.approx(truth.score, abs=1e-12)


def test_visible_objective_counts_corners_truly_seen():
    # From (0, 0) looking at 45 deg, a box in front shows its near corner and both silhouette
    # corners; the far corner is behind the box's own body.
    box = [[2.0, 1.5], [3.0, 1.5], [3.0, 2.5], [2.0, 2.5]]
    problem = core.make_problem([box], (4.0, 4.0), math.radians(60.0), 8.0, (3, 3, 8), objective="visible")
    corner = core.pose_index(problem, 0, 0, 1)
    tables = core.precompute(problem)
    assert tables.visible_mask[corner].tolist() == [0b1011]
    score = core.score_batch(problem, tables, np.array([[corner]]))[0]
    assert math.floor(score) == 3 and score - 3 == pytest.approx(core.score_paper(problem, [corner]) / (math.pi + 10.0 + 1.0))
    with pytest.raises(core.InstrumentError, match="Algorithm 1 only"):
        core.search_paper(problem, 1, 10, 0)


def _plc_poses(problem: core.Problem, poses):
    """(x, y, cos, sin) of each flat pose index, skipping PLCs placed inside a robot."""
    _, ny, nt = problem.grid_shape
    for pose in poses:
        ix, iy, it = pose // (ny * nt), (pose // nt) % ny, pose % nt
        px, py = float(problem.x_m[ix]), float(problem.y_m[iy])
        if not any(core._point_in_robot(px, py, q) for q in problem.robots_xy_m):
            yield px, py, float(problem.cos_theta[it]), float(problem.sin_theta[it])


def naive_visible_corners(problem: core.Problem, poses) -> int:
    """Corners seen by any PLC, from the scalar geometry helpers: fan, range, line of sight."""
    seen = set()
    for px, py, c, s in _plc_poses(problem, poses):
        for r, quad in enumerate(problem.robots_xy_m):
            for k, (cx, cy) in enumerate(quad.tolist()):
                if core._corner_in_fan(problem, cx - px, cy - py, c, s) and not any(
                    core._segment_hidden_by(px, py, cx, cy, q) for q in problem.robots_xy_m
                ):
                    seen.add((r, k))
    return len(seen)


def test_exhaustive_visible_objective_equals_a_naive_count():
    problem = to_problem(load_layout(TINY), grid_steps=(4, 4, 6), objective="visible")
    tables = core.precompute(problem)
    result = core.search_exhaustive(problem, tables, 2)
    combos = list(itertools.combinations_with_replacement(range(problem.n_poses), 2))
    best_count = max(naive_visible_corners(problem, combo) for combo in combos)
    assert math.floor(result.score) == best_count == core.coverage(problem, tables, result.pose_indices).corners_visible
    anneal = core.search_anneal(problem, tables, 2, seed=0, evaluations=4000)
    assert anneal.score == pytest.approx(result.score, abs=1e-12)


def test_observed_objective_counts_the_corners_algorithm_1_marks_observed():
    # A 1 x 1 m box; from (0, 2) looking along +x its two closest corners are the left edge,
    # from (4, 2) looking along -x the right edge: 2 corners each, all 4 together, and the
    # two PLCs' angles plus the bonus as the tie-break.
    box = [[2.0, 1.5], [3.0, 1.5], [3.0, 2.5], [2.0, 2.5]]
    problem = core.make_problem([box], (4.0, 4.0), math.radians(60.0), 8.0, (3, 3, 8), objective="observed")
    west, east = core.pose_index(problem, 0, 1, 0), core.pose_index(problem, 2, 1, 4)
    tables = core.precompute(problem)
    west_angle = 2.0 * math.atan2(0.5, 2.0)  # the 1 m edge seen square-on from 2 m
    east_angle = 2.0 * math.atan2(0.5, 1.0)  # and from 1 m
    bound = 2 * math.pi + 10.0 + 1.0  # 2 PLCs x 1 robot x pi + 1 bonus, plus one
    alone, both = core.score_batch(problem, tables, np.array([[west, west], [west, east]]))
    assert alone == pytest.approx(2 + west_angle / bound, abs=1e-12)
    assert both == pytest.approx(4 + (west_angle + east_angle + 10.0) / bound, abs=1e-12)
    assert core.score_paper(problem, [west, east]) == pytest.approx(west_angle + east_angle + 10.0, abs=1e-12)
    assert core.coverage(problem, tables, [west, east]).corners_observed == 4


def naive_observed_corners(problem: core.Problem, poses) -> int:
    """Corners Algorithm 1 marks observed, from the scalar helpers: two closest per robot in view."""
    seen = set()
    for px, py, c, s in _plc_poses(problem, poses):
        for r in range(problem.n_robots):
            in_view, mask, _ = core._robot_view(problem, px, py, c, s, r)
            seen |= {(r, k) for k in range(4) if in_view and mask >> k & 1}
    return len(seen)


def test_observed_objective_exhaustive_anneal_and_max_corners_agree_with_a_naive_count():
    problem = to_problem(load_layout(TINY), grid_steps=(4, 4, 6), objective="observed")
    tables = core.precompute(problem)
    combos = list(itertools.combinations_with_replacement(range(problem.n_poses), 2))
    best_count = max(naive_observed_corners(problem, combo) for combo in combos)
    result = core.search_exhaustive(problem, tables, 2)
    assert math.floor(result.score) == best_count == core.coverage(problem, tables, result.pose_indices).corners_observed
    assert core.max_corners(tables.observed_mask(), 2)[0] == best_count
    anneal = core.search_anneal(problem, tables, 2, seed=0, evaluations=4000)
    assert anneal.score == pytest.approx(result.score, abs=1e-12)


@pytest.mark.parametrize("n_plcs", [1, 2, 3])
def test_max_corners_is_the_exact_optimum_of_every_measure(n_plcs):
    problem = to_problem(load_layout(TINY), grid_steps=(3, 3, 6))
    tables = core.precompute(problem)
    pc = np.array([bin(m).count("1") for m in range(16)])
    for masks in (tables.observed_mask(), tables.visible_mask, tables.visible_mask_no_occlusion, tables.fan_mask):
        naive = max(
            int(pc[np.bitwise_or.reduce(masks[list(combo)], axis=0)].sum())
            for combo in itertools.combinations_with_replacement(range(problem.n_poses), n_plcs)
        )
        count, poses = core.max_corners(masks, n_plcs)
        assert count == naive and len(poses) == n_plcs
        assert int(pc[np.bitwise_or.reduce(masks[poses], axis=0)].sum()) == count


def test_measures_are_nested_on_a_paper_layout():
    # in fan >= robots transparent to each other >= line of sight, for every pose.
    problem = to_problem(load_layout(layout_path("staggered6")), grid_steps=(10, 10, 20))
    tables = core.precompute(problem)
    assert np.all(tables.visible_mask & ~tables.visible_mask_no_occlusion == 0)
    assert np.all(tables.visible_mask_no_occlusion & ~tables.fan_mask == 0)
    assert np.all(tables.observed_mask() & ~tables.fan_mask == 0)


def _with_fan(layout, fov_deg):
    return layout.model_copy(update={"plc": layout.plc.model_copy(update={"fov_deg": fov_deg})})


def test_a_wider_fan_only_adds_to_what_the_paper_measure_observes():
    layout = load_layout(TINY)
    narrow, wide = (core.precompute(to_problem(_with_fan(layout, f))) for f in (30.0, 75.0))
    assert np.array_equal(narrow.pair_mask, wide.pair_mask)
    assert not np.any(narrow.in_view & ~wide.in_view)
    assert np.any(wide.in_view & ~narrow.in_view)


def test_fan_needed_is_the_narrowest_whole_degree_fan_reaching_the_count():
    layout = load_layout(TINY)
    full = 4 * len(layout.robots)
    optimum = {f: core.max_corners(core.precompute(to_problem(_with_fan(layout, f))).observed_mask(), 2)[0]
               for f in range(bench.FAN_SEARCH_DEG[0], bench.FAN_SEARCH_DEG[1] + 1)}
    for corners in range(1, full + 1):
        reaching = [f for f, count in optimum.items() if count >= corners]
        assert bench.fan_needed_deg(layout, 2, corners) == (min(reaching) if reaching else None)


def test_bad_requests_raise_clear_errors():
    problem = to_problem(load_layout(TINY))
    tables = core.precompute(problem)
    with pytest.raises(core.InstrumentError, match=r"\(K, M\)"):
        core.score_batch(problem, tables, np.zeros(3, dtype=int))
    with pytest.raises(core.InstrumentError, match="pose indices"):
        core.score_batch(problem, tables, np.array([[problem.n_poses]]))
    with pytest.raises(core.InstrumentError, match="PLCs"):
        core.search_fast(problem, tables, 0, 10, 0)
    with pytest.raises(core.InstrumentError, match="convex"):
        core.make_problem([[[0, 0], [2, 0], [0.5, 0.5], [0, 2]]], (4, 4), 1.0, 8.0, (2, 2, 2))


# --------------------------------------------------------------------------- layouts


@pytest.mark.parametrize("name", ["three", "grid6", "staggered6", "random7", "octagon8", "octagon8_vertex", "tiny"])
def test_bundled_layouts_load(name):
    layout = load_layout(LAYOUT_DIR / f"{name}.toml")
    problem = to_problem(layout)
    assert problem.n_robots == len(layout.robots) and problem.n_poses > 0
    expected_robots = {"three": 3, "grid6": 6, "staggered6": 6, "random7": 7, "octagon8": 8, "octagon8_vertex": 8, "tiny": 2}[name]
    assert problem.n_robots == expected_robots


def _base_layout() -> dict:
    return tomllib.loads(TINY.read_text())


@pytest.mark.parametrize(
    ("edit", "field", "value", "expected"),
    [
        (lambda d: d["robots"][1].update(corners_xy_m=[[0, 0], [1, 0], [1, 1]]), "robots[1].corners_xy_m", "[[0, 0], [1, 0], [1, 1]]", "at least 4"),
        (lambda d: d["plc"].update(fov_deg=200.0), "plc.fov_deg", "200.0", "less than 180"),
        (lambda d: d["grid"].update(theta_stepz=3), "grid.theta_stepz", "3", "unknown field"),
        (lambda d: d["robots"][0].update(corners_xy_m=[[0, 0], [2, 0], [0.5, 0.5], [0, 2]]), "robots[0].corners_xy_m", "[0.5, 0.5]", "convex"),
        (lambda d: d["robots"][0].update(corners_xy_m=[[3, 3], [5, 3], [5, 4], [3, 4]]), "robots[0].corners_xy_m", "[5.0, 3.0]", "inside the 4 x 4 m cell"),
        (lambda d: d["robots"][1].update(id="a"), "robots[1].id", "'a'", "unique"),
        (lambda d: d.pop("cell"), "cell", "(missing)", "field required"),
        (lambda d: d["cell"].update(size_m=[4.0]), "cell.size_m", "[4.0]", "at least 2 items, got 1"),
    ],
)
def test_layout_errors_name_the_file_the_field_the_value_and_the_fix(edit, field, value, expected):
    data = _base_layout()
    edit(data)
    with pytest.raises(LayoutError) as info:
        parse_layout(data, "cells/bad.toml")
    message = str(info.value)
    assert message.startswith("cells/bad.toml: ")
    assert field in message and value in message and expected in message, message


def test_layout_file_errors(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[cell\n")
    with pytest.raises(LayoutError, match="broken.toml.*valid TOML"):
        load_layout(bad)
    with pytest.raises(LayoutError, match="an existing layout TOML file"):
        load_layout(tmp_path / "missing.toml")


# --------------------------------------------------------------------------- command line and plot


def test_cli_prints_sensor_toml_matching_its_json(tmp_path, capsys):
    args = [str(TINY), "--plcs", "2", "--method", "exhaustive"]
    assert cli.main(args) == 0
    snippet = tomllib.loads(capsys.readouterr().out)
    assert cli.main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["id"] for s in snippet["sensors"]] == ["plc1", "plc2"]
    for table, sensor in zip(snippet["sensors"], out["sensors"]):
        assert set(table) == {"id", "xyz_m", "rpy_deg", "guards"}
        assert table["xyz_m"] == pytest.approx(sensor["xyz_m"])
        assert table["rpy_deg"] == pytest.approx(sensor["rpy_deg"])
        assert table["guards"] == sensor["guards"]
    problem = to_problem(load_layout(TINY))
    truth = core.search_exhaustive(problem, core.precompute(problem), 2)
    assert out["score"] == truth.score
    assert out["coverage_pct"] == 100.0 * out["corners_observed"] / out["corners_total"]
    assert out["coverage_line_of_sight_pct"] == 100.0 * out["corners_visible"] / out["corners_total"]
    poses = core.world_poses(problem, truth.pose_indices)
    assert [s["world_xy_m"] for s in out["sensors"]] == [[round(x, 4), round(y, 4)] for x, y, _ in poses.tolist()]
    assert [s["yaw_deg"] for s in out["sensors"]] == [round(math.degrees(t), 4) for t in poses[:, 2].tolist()]


def test_cli_sensor_tables_are_valid_cell_config_sensors_looking_along_the_heading(capsys):
    config = pytest.importorskip("common.config")
    assert cli.main([str(TINY), "--plcs", "2", "--method", "exhaustive", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for table, sensor in zip(tomllib.loads(out["toml"])["sensors"], out["sensors"]):
        intrinsics = {"fx": 446.5, "fy": 446.6, "cx": 262.1, "cy": 323.4, "width": 512, "height": 640}
        cfg = config.SensorConfig(**table, intrinsics=intrinsics)
        world_from_sensor = cfg.world_from_sensor
        yaw = math.radians(sensor["yaw_deg"])
        assert world_from_sensor[:3, 2] == pytest.approx([math.cos(yaw), math.sin(yaw), 0.0], abs=1e-9)
        assert world_from_sensor[:3, 1] == pytest.approx([0.0, 0.0, -1.0], abs=1e-9)  # image rows go down
        assert world_from_sensor[:2, 3] == pytest.approx(sensor["world_xy_m"])


@pytest.mark.parametrize("method", ["paper", "fast", "anneal"])
def test_cli_methods_report_what_the_core_finds(method, capsys):
    assert cli.main([str(TINY), "--plcs", "2", "--method", method, "--iters", "3000", "--seed", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    problem = to_problem(load_layout(TINY))
    result, _ = cli.run_search(problem, method, 2, 3000, 4)
    assert out["score"] == result.score and out["evaluations"] == result.evaluations
    assert out["method"] == method and out["objective"] == "paper"


def test_cli_rejects_a_bad_layout_with_the_reason(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.read_text().replace("fov_deg = 60.0", "fov_deg = -5.0"))
    assert cli.main([str(bad), "--plcs", "2"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "plc.fov_deg" in err and "-5.0" in err
    assert cli.main([str(TINY), "--plcs", "0"]) == 2
    assert cli.main([str(TINY), "--plcs", "9", "--method", "exhaustive"]) == 2
    assert "coarser --grid" in capsys.readouterr().err


def _pixel(fig, path: Path, xy) -> np.ndarray:
    from matplotlib.image import imread

    img = imread(path)
    px, py = fig.axes[0].transData.transform(xy)
    return img[int(round(img.shape[0] - py)), int(round(px)), :3]


def test_plot_is_written_and_shows_robots_plcs_and_rays(tmp_path, capsys):
    from deploy.instrument import plot

    out = tmp_path / "tiny.png"
    assert cli.main([str(TINY), "--plcs", "2", "--method", "exhaustive", "--plot", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    problem = to_problem(load_layout(TINY))
    tables = core.precompute(problem)
    result = core.search_exhaustive(problem, tables, 2)
    cov = core.coverage(problem, tables, result.pose_indices)
    fig = plot.write_plot(tmp_path / "again.png", problem, result.pose_indices, cov, title="tiny")
    # A robot's interior is green, the PLCs are drawn in their colours at their poses.
    robot_rgb = _pixel(fig, tmp_path / "again.png", problem.robots_xy_m[0].mean(axis=0) + [0.15, 0.15])
    assert robot_rgb[1] > robot_rgb[0] + 0.2 and robot_rgb[1] > robot_rgb[2] + 0.2
    poses = core.world_poses(problem, result.pose_indices)
    for j, (x, y, _) in enumerate(poses):
        want = np.array([int(plot.PLC_COLORS[j][k : k + 2], 16) / 255 for k in (1, 3, 5)])
        assert np.abs(_pixel(fig, tmp_path / "again.png", (x, y)) - want).max() < 0.1
    # One ray per visible corner per PLC, dotted ones for counted-but-hidden corners.
    ax = fig.axes[0]
    rays = [line for line in ax.lines if len(line.get_xdata()) == 2]
    expected = sum(bin(int(m)).count("1") for m in cov.per_plc_visible.ravel())
    expected += sum(bin(int(p & ~v)).count("1") for p, v in zip(cov.per_plc_pair.ravel(), cov.per_plc_visible.ravel()))
    assert len(rays) == expected > 0
