"""``plcsafe instrument``: find where to mount M PLCs in a layout and print the poses.

Parses the command line, loads the layout, runs one search from ``core``, prints the poses
as ``[[sensors]]`` TOML for the cell config (or JSON), and optionally writes a plot. The
progress bar goes to stderr and only when stderr is a terminal and ``--json`` is not given.
All geometry and scoring lives in ``core``; this module only does I/O.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from deploy.instrument import core
from deploy.instrument.layout import LayoutError, load_layout, to_problem

METHODS = ("paper", "fast", "anneal", "exhaustive")
DEFAULT_ITERS = {"paper": 10_000, "fast": 1_000_000, "anneal": 300_000}
# Beyond this many configurations exhaustive takes minutes; ask for a smaller grid instead.
MAX_EXHAUSTIVE = 200_000_000


@contextmanager
def progress_bar(label: str, enabled: bool) -> Iterator[core.Progress | None]:
    """Yield a core progress callback drawing a rich bar with ETA on stderr, or None."""
    if not enabled:
        yield None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


def run_search(
    problem: core.Problem,
    method: str,
    n_plcs: int,
    iters: int,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[core.SearchResult, core.PoseTables]:
    """Run one search method; returns its result and the pose tables (for coverage)."""
    tables = core.precompute(problem)
    if method == "paper":
        result = core.search_paper(problem, n_plcs, iters, seed, progress)
    elif method == "fast":
        result = core.search_fast(problem, tables, n_plcs, iters, seed, progress)
    elif method == "anneal":
        result = core.search_anneal(problem, tables, n_plcs, seed, evaluations=iters, progress=progress)
    elif method == "exhaustive":
        result = core.search_exhaustive(problem, tables, n_plcs, progress)
    else:
        raise core.InstrumentError(f"unknown method {method!r}; one of {', '.join(METHODS)}")
    return result, tables


def sensors_of(
    problem: core.Problem,
    result: core.SearchResult,
    cov: core.Coverage,
    robot_ids: list[str],
    mount_height_m: float,
) -> list[dict[str, Any]]:
    """The found poses as cell-config sensor entries (degrees at this boundary).

    ``xyz_m`` and ``rpy_deg`` follow the cell config (world_from_sensor, URDF roll-pitch-yaw,
    optical axis = sensor z): a PLC looking horizontally along heading theta has roll -90 deg
    (sensor y points down) and yaw theta - 90 deg. ``guards`` lists the robots it sees.
    """
    poses = core.world_poses(problem, result.pose_indices)
    cells = core.pose_cells(problem, result.pose_indices)
    out = []
    for j, ((x, y, theta), cell) in enumerate(zip(poses.tolist(), cells.tolist())):
        yaw_deg = math.degrees(theta)
        out.append(
            {
                "id": f"plc{j + 1}",
                "world_xy_m": [round(x, 4), round(y, 4)],
                "yaw_deg": round(yaw_deg, 4),
                "xyz_m": [round(x, 4), round(y, 4), round(mount_height_m, 4)],
                "rpy_deg": [-90.0, 0.0, round((yaw_deg - 90.0) % 360.0, 4)],
                "guards": [robot_ids[r] for r in range(problem.n_robots) if cov.per_plc_visible[j, r]],
                "grid_cell": cell,
            }
        )
    return out


def summary_of(problem: core.Problem, result: core.SearchResult, cov: core.Coverage) -> dict[str, Any]:
    """Score breakdown and coverage figures of a result, as plain JSON-ready values.

    ``coverage_pct`` is the paper's measure (corners Algorithm 1 marks observed);
    ``coverage_line_of_sight_pct`` the corners a sensor would really see.
    """
    return {
        "score": result.score,
        "angle_sum_rad": cov.angle_sum_rad,
        "robots_fully_observed": cov.robots_fully_observed,
        "robots_fully_visible": cov.robots_fully_visible,
        "coverage_pct": cov.observed_pct,
        "corners_observed": cov.corners_observed,
        "coverage_line_of_sight_pct": cov.visible_pct,
        "corners_visible": cov.corners_visible,
        "coverage_no_occlusion_pct": cov.visible_no_occlusion_pct,
        "coverage_in_fan_pct": cov.in_fan_pct,
        "corners_total": cov.corners_total,
        "evaluations": result.evaluations,
    }


def toml_snippet(
    problem: core.Problem, result: core.SearchResult, cov: core.Coverage, sensors: list[dict[str, Any]], header: str
) -> str:
    """The poses as ``[[sensors]]`` tables ready to paste into a cell config."""
    paper = f"{cov.angle_sum_rad:.4f} rad subtended + {problem.full_robot_bonus:g} x {cov.robots_fully_observed} fully observed robots"
    if problem.objective == "paper":
        score_line = f"# score {result.score:.4f} = {paper}"
    else:
        count = cov.corners_observed if problem.objective == "observed" else cov.corners_visible
        what = "corners observed" if problem.objective == "observed" else "corners in line of sight"
        score_line = f"# score {result.score:.4f} = {count} {what} + tie-break by the paper score ({paper})"
    lines = [
        f"# {header}",
        score_line,
        f"# coverage {cov.observed_pct:.1f} % of robot corners observed, as the paper reports it"
        f" ({cov.corners_observed}/{cov.corners_total}: the two closest corners of each robot in a PLC's fan)",
        f"# line of sight {cov.visible_pct:.1f} % ({cov.corners_visible}/{cov.corners_total},"
        f" {cov.robots_fully_visible} robots on all four);"
        f" {cov.visible_no_occlusion_pct:.1f} % if robots did not hide each other",
        "# world frame: origin at the cell's lower-left corner; yaw_deg counter-clockwise from +x.",
        "# Add each sensor's intrinsics and device settings from its calibration (see deploy/cells/).",
    ]
    for sensor in sensors:
        x, y, z = sensor["xyz_m"]
        roll, pitch, yaw = sensor["rpy_deg"]
        wx, wy = sensor["world_xy_m"]
        guards = ", ".join(f'"{g}"' for g in sensor["guards"])
        lines += [
            "",
            "[[sensors]]",
            f'id = "{sensor["id"]}"',
            f"xyz_m = [{x:.4f}, {y:.4f}, {z:.4f}]",
            f"rpy_deg = [{roll:.1f}, {pitch:.1f}, {yaw:.4f}]  # looking horizontally at yaw_deg {sensor['yaw_deg']:.4f}",
            f"guards = [{guards}]",
            f"# 2D pose: world_xy_m = [{wx:.4f}, {wy:.4f}], yaw_deg = {sensor['yaw_deg']:.4f}",
        ]
    return "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plcsafe instrument", description=__doc__.splitlines()[0])
    p.add_argument("layout", type=Path, help="layout TOML file (see docs/instrumentation.md)")
    p.add_argument("--plcs", type=int, required=True, metavar="M", help="number of PLCs to place")
    p.add_argument("--method", choices=METHODS, default="anneal", help="search method (default: anneal)")
    p.add_argument(
        "--iters",
        type=int,
        metavar="N",
        help="samples for paper/fast, annealing evaluations for anneal (default: 1e4, 1e6, 3e5);"
        " ignored by exhaustive",
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default: 0)")
    p.add_argument("--grid", type=int, nargs=3, metavar=("NX", "NY", "NT"), help="override the layout's pose grid")
    p.add_argument(
        "--occlusion",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="let robots hide corners behind them in the score (default: the layout's [score] occlusion)",
    )
    p.add_argument(
        "--objective",
        choices=core.OBJECTIVES,
        help="maximise the paper's score, the corners it observes (the paper's coverage) or the corners in"
        " line of sight, the last two with the paper's score breaking ties (default: the layout's [score] objective)",
    )
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="write a top-down plot of the result")
    p.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    return p


def main(argv: list[str]) -> int:
    """Entry point of ``plcsafe instrument``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        layout = load_layout(args.layout)
        grid_steps = tuple(args.grid) if args.grid else None
        problem = to_problem(layout, grid_steps=grid_steps, occlusion=args.occlusion, objective=args.objective)
    except (LayoutError, core.InstrumentError) as exc:
        print(f"plcsafe instrument: {exc}", file=sys.stderr)
        return 2
    if args.method == "paper" and problem.objective != "paper":
        print("plcsafe instrument: --method paper runs Algorithm 1 as written; use --objective paper", file=sys.stderr)
        return 2
    if args.plcs < 1:
        print(f"plcsafe instrument: --plcs {args.plcs}: expected at least 1 PLC", file=sys.stderr)
        return 2
    iters = args.iters if args.iters is not None else DEFAULT_ITERS.get(args.method, 0)
    if args.method != "exhaustive" and iters < 1:
        print(f"plcsafe instrument: --iters {iters}: expected at least 1", file=sys.stderr)
        return 2
    if args.method == "exhaustive":
        count = core.n_exhaustive(problem.n_poses, args.plcs)
        if count > MAX_EXHAUSTIVE:
            print(
                f"plcsafe instrument: exhaustive would score {count:.3g} configurations of {args.plcs} PLCs on"
                f" {problem.n_poses} poses (limit {MAX_EXHAUSTIVE:.0e}); use a coarser --grid or --method anneal",
                file=sys.stderr,
            )
            return 2
    show = not args.json and sys.stderr.isatty()
    start = time.perf_counter()
    with progress_bar(f"{args.method} search", show) as progress:
        result, tables = run_search(problem, args.method, args.plcs, iters, args.seed, progress)
    elapsed_s = time.perf_counter() - start
    cov = core.coverage(problem, tables, result.pose_indices)
    sensors = sensors_of(problem, result, cov, [r.id for r in layout.robots], layout.plc.mount_height_m)
    nx, ny, nt = problem.grid_shape
    header = (
        f"plcsafe instrument {args.layout} --plcs {args.plcs} --method {args.method}"
        + (f" --iters {iters}" if args.method != "exhaustive" else "")
        + f" --seed {args.seed} --objective {problem.objective}"
        + f"  (grid {nx} x {ny} x {nt}, {result.evaluations} evaluations, {elapsed_s:.2f} s)"
    )
    if args.plot:
        from deploy.instrument import plot

        name = layout.cell.name or args.layout.stem
        title = (
            f"{name}: {args.method}, {args.plcs} PLCs, score {result.score:.2f},"
            f" coverage {cov.observed_pct:.0f} % (line of sight {cov.visible_pct:.0f} %)"
        )
        ids = [r.id for r in layout.robots]
        plot.write_plot(args.plot, problem, result.pose_indices, cov, title=title, robot_ids=ids)
    if args.json:
        out = {
            "layout": str(args.layout),
            "method": args.method,
            "plcs": args.plcs,
            "seed": args.seed,
            "iters": iters if args.method != "exhaustive" else None,
            "grid": [nx, ny, nt],
            "occlusion": problem.occlusion,
            "objective": problem.objective,
            "elapsed_s": elapsed_s,
            **summary_of(problem, result, cov),
            "sensors": sensors,
            "toml": toml_snippet(problem, result, cov, sensors, header),
            "plot": str(args.plot) if args.plot else None,
        }
        print(json.dumps(out, indent=2, default=lambda v: v.tolist() if isinstance(v, np.ndarray) else str(v)))
    else:
        print(toml_snippet(problem, result, cov, sensors, header), end="")
        if args.plot:
            print(f"# plot written to {args.plot}")
    return 0
