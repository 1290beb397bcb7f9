"""``plcsafe bench instrument``: time the searches and measure coverage on the paper's settings.

Measures, never hard-codes: every figure below comes from running the searches now.

* ``paper_1e4_s``: Algorithm 1 as written, 10^4 samples, three robots, 50 x 50 x 20, 2 PLCs.
* ``fast_1e6_s``: the same score vectorised, 10^6 samples (pose tables included).
* ``exhaustive_10x10x20_m2_s``: every pair of poses on the 10 x 10 x 20 grid (tables included).
* ``anneal_s``, ``anneal_score``, ``exhaustive_score``: annealing vs ground truth on that grid.
* ``coverage``: percent of robot corners covered *as the paper reports it* (the corners
  Algorithm 1's model marks observed: the two closest corners of every robot in a PLC's fan
  and range) on the paper's four layouts with 2, 2, 3 and 4 PLCs, found by ``anneal`` on the
  50 x 50 x 20 grid with the ``observed`` objective (that count, paper score as tie-break).

Supporting figures:

* ``coverage_line_of_sight``: corners a sensor would really see (fan, range, not hidden by
  the robot's own body or another robot), maximised by ``anneal`` with the ``visible``
  objective.
* ``coverage_grid_max``: the exact optimum on the 50 x 50 x 20 grid (``core.max_corners``)
  under each measure: ``observed``, ``line_of_sight``, ``no_occlusion`` (other robots
  transparent, the own body still hides) and ``in_fan`` (fan and range only). A paper figure
  above ``coverage_grid_max.observed`` cannot be reached on that layout with that fan.
* ``coverage_paper``: the paper's figures, ``coverage_paper_corners`` the same as corner
  counts (67 % = 16/24, 86 % = 24/28), ``coverage_meets_paper``: ``coverage`` reaches them.
* For the configuration that maximises Algorithm 1's score instead: its line-of-sight
  coverage ``coverage_of_paper_score``, the corners it observes ``coverage_observed`` and
  ``coverage_no_occlusion``.
* ``coverage_anneal_s``: time of the ``observed`` run per layout, pose tables included.
* ``coverage_fan_needed_deg``: per layout, the narrowest fan (whole degrees, 10 to 120) at
  which the exact grid optimum of the paper's measure reaches the paper's figure; ``None``
  if not even 120 deg does. The layouts use the laser's 40 deg.
* ``coverage_alternatives``: the exact grid optimum of the paper's measure on the
  reconstructions of a paper layout that are bundled but not used for its figure
  (``octagon8_vertex``: the octagon turned 22.5 deg), with the paper's PLC count.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from deploy.instrument import core
from deploy.instrument.layout import Layout, layout_path, load_layout, to_problem

# The paper's Fig. 5: layout -> number of PLCs it used (and the coverage it reported, %).
PAPER_COVERAGE = {
    "grid": ("grid6", 2, 67.0),
    "staggered": ("staggered6", 2, 100.0),
    "random": ("random7", 3, 86.0),
    "octagon": ("octagon8", 4, 87.5),
}
SEED = 0
# Annealing budgets: 1/20 of exhaustive's 2,001,000 on the small grid; on the 50 x 50 x 20
# layouts the paper's own budget of 10^6 samples, per objective.
ANNEAL_SMALL_EVALUATIONS = 100_000
ANNEAL_COVERAGE_EVALUATIONS = 1_000_000
# Bundled reconstructions not used for the paper's figure -> the figure they reconstruct.
ALTERNATIVES = {"octagon8_vertex": "octagon"}
FAN_SEARCH_DEG = (10, 120)


def _timed(fn, *args, **kwargs) -> tuple[Any, float]:
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def _observed_optimum(layout: Layout, n_plcs: int, fov_deg: float | None = None) -> int:
    """Exact grid optimum of the paper's measure (corners observed) with n_plcs PLCs."""
    if fov_deg is not None:
        layout = layout.model_copy(update={"plc": layout.plc.model_copy(update={"fov_deg": float(fov_deg)})})
    problem = to_problem(layout)
    return core.max_corners(core.precompute(problem).observed_mask(), n_plcs)[0]


def fan_needed_deg(layout: Layout, n_plcs: int, corners: int) -> int | None:
    """Narrowest whole-degree fan in FAN_SEARCH_DEG whose grid optimum observes ``corners``.

    Bisection is exact here: widening the fan only adds poses' robots to the view (the fan
    test is monotone in the half angle) and never changes which two corners are closest, so
    the optimum never falls as the fan widens.
    """
    lo, hi = FAN_SEARCH_DEG
    if _observed_optimum(layout, n_plcs, hi) < corners:
        return None
    while lo < hi:
        mid = (lo + hi) // 2
        if _observed_optimum(layout, n_plcs, mid) >= corners:
            hi = mid
        else:
            lo = mid + 1
    return lo


def measure() -> dict[str, Any]:
    """Run every benchmark once; returns the figures (seconds, scores, percentages)."""
    three = load_layout(layout_path("three"))
    big = to_problem(three, grid_steps=(50, 50, 20))
    paper, paper_s = _timed(core.search_paper, big, 2, 10_000, SEED)

    def fast_run(n: int) -> core.SearchResult:
        return core.search_fast(big, core.precompute(big), 2, n, SEED)

    fast_small = fast_run(10_000)
    fast, fast_s = _timed(fast_run, 1_000_000)

    small = to_problem(three, grid_steps=(10, 10, 20))

    def exhaustive_run() -> core.SearchResult:
        return core.search_exhaustive(small, core.precompute(small), 2)

    def anneal_run() -> core.SearchResult:
        return core.search_anneal(small, core.precompute(small), 2, SEED, evaluations=ANNEAL_SMALL_EVALUATIONS)

    exhaustive, exhaustive_s = _timed(exhaustive_run)
    anneal, anneal_s = _timed(anneal_run)

    # Coverage of the best configuration under each objective, from one set of pose tables
    # per layout (the tables do not depend on the objective).
    coverage: dict[str, float] = {}
    line_of_sight: dict[str, float] = {}
    grid_max: dict[str, dict[str, float]] = {m: {} for m in ("observed", "line_of_sight", "no_occlusion", "in_fan")}
    coverage_paper_score: dict[str, float] = {}
    coverage_observed: dict[str, float] = {}
    coverage_no_occlusion: dict[str, float] = {}
    coverage_s: dict[str, float] = {}
    target_corners: dict[str, str] = {}
    meets: dict[str, bool] = {}
    fan_needed: dict[str, int | None] = {}
    for key, (name, n_plcs, paper_pct) in PAPER_COVERAGE.items():
        layout = load_layout(layout_path(name))
        start = time.perf_counter()
        tables = core.precompute(to_problem(layout))
        for objective in ("observed", "visible", "paper"):
            problem = to_problem(layout, objective=objective)
            result = core.search_anneal(problem, tables, n_plcs, SEED, evaluations=ANNEAL_COVERAGE_EVALUATIONS)
            cov = core.coverage(problem, tables, result.pose_indices)
            if objective == "observed":
                coverage_s[key] = time.perf_counter() - start
                coverage[key] = cov.observed_pct
                need = round(paper_pct / 100.0 * cov.corners_total)
                target_corners[key] = f"{need}/{cov.corners_total}"
                meets[key] = cov.corners_observed >= need
            elif objective == "visible":
                line_of_sight[key] = cov.visible_pct
            else:
                coverage_paper_score[key] = cov.visible_pct
                coverage_observed[key] = cov.observed_pct
                coverage_no_occlusion[key] = cov.visible_no_occlusion_pct
        measures = {
            "observed": tables.observed_mask(),
            "line_of_sight": tables.visible_mask,
            "no_occlusion": tables.visible_mask_no_occlusion,
            "in_fan": tables.fan_mask,
        }
        for measure, masks in measures.items():
            grid_max[measure][key] = 100.0 * core.max_corners(masks, n_plcs)[0] / (4 * len(layout.robots))
        fan_needed[key] = fan_needed_deg(layout, n_plcs, round(paper_pct / 100.0 * 4 * len(layout.robots)))
    alternatives = {}
    for name, key in ALTERNATIVES.items():
        layout = load_layout(layout_path(name))
        alternatives[name] = 100.0 * _observed_optimum(layout, PAPER_COVERAGE[key][1]) / (4 * len(layout.robots))

    return {
        "paper_1e4_s": paper_s,
        "fast_1e6_s": fast_s,
        "exhaustive_10x10x20_m2_s": exhaustive_s,
        "anneal_s": anneal_s,
        "anneal_score": anneal.score,
        "exhaustive_score": exhaustive.score,
        "coverage": coverage,
        # Supporting figures: checks and the other readings of coverage.
        "paper_1e4_score": paper.score,
        "fast_matches_paper_1e4": bool(
            paper.score == fast_small.score and paper.pose_indices.tolist() == fast_small.pose_indices.tolist()
        ),
        "fast_1e6_score": fast.score,
        "anneal_evaluations": anneal.evaluations,
        "exhaustive_evaluations": exhaustive.evaluations,
        "coverage_line_of_sight": line_of_sight,
        "coverage_grid_max": grid_max,
        "coverage_paper": {key: pct for key, (_, _, pct) in PAPER_COVERAGE.items()},
        "coverage_paper_corners": target_corners,
        "coverage_meets_paper": meets,
        "coverage_of_paper_score": coverage_paper_score,
        "coverage_observed": coverage_observed,
        "coverage_no_occlusion": coverage_no_occlusion,
        "coverage_anneal_s": coverage_s,
        "coverage_fan_needed_deg": fan_needed,
        "coverage_alternatives": alternatives,
    }


def main(argv: list[str]) -> int:
    """Entry point of ``plcsafe bench instrument``; prints figures, or JSON with --json."""
    parser = argparse.ArgumentParser(prog="plcsafe bench instrument", description="PLC placement search benchmarks")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = parser.parse_args(argv)
    figures = measure()
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    f = figures
    print(f"paper   10^4 samples, 50x50x20, 2 PLCs: {f['paper_1e4_s']:8.2f} s  (score {f['paper_1e4_score']:.4f})")
    print(
        f"fast    10^6 samples, 50x50x20, 2 PLCs: {f['fast_1e6_s']:8.2f} s  (score {f['fast_1e6_score']:.4f};"
        f" matches paper at 10^4: {f['fast_matches_paper_1e4']})"
    )
    print(
        f"exhaustive 10x10x20, 2 PLCs:            {f['exhaustive_10x10x20_m2_s']:8.2f} s"
        f"  (score {f['exhaustive_score']:.4f}, {f['exhaustive_evaluations']} evaluations)"
    )
    print(
        f"anneal     10x10x20, 2 PLCs:            {f['anneal_s']:8.2f} s"
        f"  (score {f['anneal_score']:.4f}, {f['anneal_evaluations']} evaluations)"
    )
    print("coverage, % of robot corners: observed as the paper reports it: anneal, exact grid optimum [paper];")
    print("  in line of sight: anneal, exact; exact optimum with robots transparent to each other; fan and range only")
    grid_max = f["coverage_grid_max"]
    for key in PAPER_COVERAGE:
        print(
            f"  {key:<10} {f['coverage'][key]:5.1f} {grid_max['observed'][key]:5.1f}"
            f" [{f['coverage_paper'][key]:5.1f} = {f['coverage_paper_corners'][key]:>5}"
            f" {'met' if f['coverage_meets_paper'][key] else 'NOT met'}]"
            f"  | {f['coverage_line_of_sight'][key]:5.1f} {grid_max['line_of_sight'][key]:5.1f}"
            f"  | {grid_max['no_occlusion'][key]:5.1f} | {grid_max['in_fan'][key]:5.1f}"
        )
    hi = FAN_SEARCH_DEG[1]
    needed = f["coverage_fan_needed_deg"]
    print(
        "narrowest fan at which the exact optimum reaches the paper's figure (the layouts use 40 deg): "
        + ", ".join(f"{key} {needed[key] if needed[key] is not None else f'> {hi}'} deg" for key in PAPER_COVERAGE)
    )
    for name, key in ALTERNATIVES.items():
        print(f"  other reconstruction {name} ({key}): exact optimum {f['coverage_alternatives'][name]:.1f} %")
    return 0
