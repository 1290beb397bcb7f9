"""``plcsafe bench instrument``: time the searches and measure coverage on the paper's settings.

Measures, never hard-codes: every figure below comes from running the searches now.

* ``paper_1e4_s``: Algorithm 1 as written, 10^4 samples, three robots, 50 x 50 x 20, 2 PLCs.
* ``fast_1e6_s``: the same score vectorised, 10^6 samples (pose tables included).
* ``exhaustive_10x10x20_m2_s``: every pair of poses on the 10 x 10 x 20 grid (tables included).
* ``anneal_s``, ``anneal_score``, ``exhaustive_score``: annealing vs ground truth on that grid.
* ``coverage``: percent of robot corners visible (fan, range, line of sight) on the paper's
  four layouts with 2, 2, 3 and 4 PLCs, found by ``anneal`` on the 50 x 50 x 20 grid with
  the coverage objective. ``coverage_of_paper_score`` is the same measure for the
  configuration that maximises Algorithm 1's score; ``coverage_observed`` counts the corners
  that score marked observed and ``coverage_no_occlusion`` treats robots as transparent.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from deploy.instrument import core
from deploy.instrument.layout import layout_path, load_layout, to_problem

# The paper's Fig. 5: layout -> number of PLCs it used (and the coverage it reported, %).
PAPER_COVERAGE = {
    "grid": ("grid6", 2, 67.0),
    "staggered": ("staggered6", 2, 100.0),
    "random": ("random7", 3, 86.0),
    "octagon": ("octagon8", 4, 87.5),
}
SEED = 0
# Annealing budgets: 1/20 of exhaustive's 2,001,000 on the small grid; on the 50 x 50 x 20
# layouts the paper's own budget of 10^6 samples.
ANNEAL_SMALL_EVALUATIONS = 100_000
ANNEAL_COVERAGE_EVALUATIONS = 1_000_000


def _timed(fn, *args, **kwargs) -> tuple[Any, float]:
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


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

    # Coverage, honestly measured (line of sight), of the best configuration under each
    # objective: "coverage" maximises it directly, "paper" maximises Algorithm 1's score.
    coverage: dict[str, float] = {}
    coverage_paper_score: dict[str, float] = {}
    coverage_observed: dict[str, float] = {}
    coverage_no_occlusion: dict[str, float] = {}
    coverage_s: dict[str, float] = {}
    for key, (name, n_plcs, _) in PAPER_COVERAGE.items():
        layout = load_layout(layout_path(name))
        for objective in ("coverage", "paper"):
            problem = to_problem(layout, objective=objective)
            start = time.perf_counter()
            tables = core.precompute(problem)
            result = core.search_anneal(problem, tables, n_plcs, SEED, evaluations=ANNEAL_COVERAGE_EVALUATIONS)
            cov = core.coverage(problem, tables, result.pose_indices)
            if objective == "coverage":
                coverage_s[key] = time.perf_counter() - start
                coverage[key] = cov.visible_pct
            else:
                coverage_paper_score[key] = cov.visible_pct
                coverage_observed[key] = cov.observed_pct
                coverage_no_occlusion[key] = cov.visible_no_occlusion_pct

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
        "coverage_of_paper_score": coverage_paper_score,
        "coverage_observed": coverage_observed,
        "coverage_no_occlusion": coverage_no_occlusion,
        "coverage_anneal_s": coverage_s,
        "coverage_paper": {key: pct for key, (_, _, pct) in PAPER_COVERAGE.items()},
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
    print("coverage, % of robot corners visible [paper's figure]:")
    print("              coverage objective | paper objective: visible, score-counted, if transparent")
    for key in PAPER_COVERAGE:
        print(
            f"  {key:<10} {figures['coverage'][key]:6.1f} [{figures['coverage_paper'][key]:5.1f}]"
            f"      | {figures['coverage_of_paper_score'][key]:6.1f} {figures['coverage_observed'][key]:6.1f}"
            f" {figures['coverage_no_occlusion'][key]:6.1f}"
        )
    return 0
