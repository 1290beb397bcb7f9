"""Top-down plot of an instrumentation result, like the paper's Fig. 4 and 5.

Robots are green polygons, PLCs coloured circles with their field-of-view fans (dashed),
solid rays go to the corners each PLC truly sees, dotted rays to corners the score counted
but another robot hides, and corners nobody sees are hollow. Uses matplotlib's Agg canvas
directly (no pyplot, no global backend switch) and is imported only when a plot is asked for.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from deploy.instrument import core

ROBOT_COLOR = "#2ca02c"
PLC_COLORS = ("#d62728", "#1f77b4", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
DPI = 100


def render(
    problem: core.Problem,
    pose_indices: np.ndarray,
    cov: core.Coverage,
    *,
    title: str = "",
    robot_ids: list[str] | None = None,
) -> Any:
    """Draw a result and return the matplotlib Figure (one Axes, data in world metres).

    Args:
        pose_indices: (M,) flat grid pose indices, ascending as in ``SearchResult``.
        cov: ``core.coverage`` of those poses.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon, Rectangle, Wedge

    width_m, height_m = problem.cell_size_m
    fig = Figure(figsize=(7.0, 7.0 * height_m / width_m + 0.6), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    margin = 0.05 * max(width_m, height_m)
    ax.set_xlim(-margin, width_m + margin)
    ax.set_ylim(-margin, height_m + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    cell = Rectangle((0.0, 0.0), width_m, height_m, fill=False, edgecolor="black", linewidth=1.2)
    ax.add_patch(cell)

    poses = core.world_poses(problem, pose_indices)
    robots = problem.robots_xy_m
    for j, (x, y, theta) in enumerate(poses):
        color = PLC_COLORS[j % len(PLC_COLORS)]
        half_deg = math.degrees(problem.fov_rad) / 2.0
        fan = Wedge(
            (x, y), problem.range_m, math.degrees(theta) - half_deg, math.degrees(theta) + half_deg,
            facecolor=color, alpha=0.06, edgecolor="none",
        )
        fan_edge = Wedge(
            (x, y), problem.range_m, math.degrees(theta) - half_deg, math.degrees(theta) + half_deg,
            fill=False, edgecolor="gray", linestyle="--", linewidth=0.8,
        )
        for patch in (fan, fan_edge):
            ax.add_patch(patch)
            patch.set_clip_path(cell)
        for r in range(problem.n_robots):
            seen = int(cov.per_plc_visible[j, r])
            counted = int(cov.per_plc_pair[j, r])
            for k in range(4):
                cx, cy = robots[r, k]
                if seen >> k & 1:
                    ax.plot([x, cx], [y, cy], color=color, linewidth=1.0, alpha=0.75, zorder=2)
                elif counted >> k & 1:
                    ax.plot([x, cx], [y, cy], color=color, linewidth=0.9, linestyle=":", alpha=0.75, zorder=2)

    for r in range(problem.n_robots):
        ax.add_patch(Polygon(robots[r], closed=True, facecolor=ROBOT_COLOR, edgecolor="#145a14", alpha=0.85, zorder=3))
        centre = robots[r].mean(axis=0)
        label = robot_ids[r] if robot_ids else f"r{r + 1}"
        ax.annotate(label, centre, ha="center", va="center", fontsize=7, color="white", zorder=4)
        for k in range(4):
            cx, cy = robots[r, k]
            if int(cov.visible_mask[r]) >> k & 1:
                ax.plot(cx, cy, "o", color="#145a14", markersize=4, zorder=4)
            else:
                ax.plot(cx, cy, "o", markerfacecolor="white", markeredgecolor="black", markersize=4, zorder=4)

    for j, (x, y, _) in enumerate(poses):
        color = PLC_COLORS[j % len(PLC_COLORS)]
        ax.plot(x, y, "o", color=color, markeredgecolor="black", markersize=11, zorder=5, clip_on=False)
        ax.annotate(f"plc{j + 1}", (x, y), textcoords="offset points", xytext=(8, 8), fontsize=8, zorder=6, annotation_clip=False)

    legend = [
        Line2D([], [], color=ROBOT_COLOR, marker="s", linestyle="none", markersize=9, label="robot"),
        Line2D([], [], color=PLC_COLORS[0], marker="o", markeredgecolor="black", linestyle="none", markersize=9, label="PLC"),
        Line2D([], [], color="gray", linestyle="--", label="field of view"),
        Line2D([], [], color=PLC_COLORS[0], label="ray to a visible corner"),
        Line2D([], [], color=PLC_COLORS[0], linestyle=":", label="counted, hidden by a robot"),
        Line2D([], [], marker="o", markerfacecolor="white", markeredgecolor="black", linestyle="none", label="corner not seen"),
    ]
    ax.legend(handles=legend, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=7, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.93, bottom=0.16)
    return fig


def write_plot(
    path: str | Path,
    problem: core.Problem,
    pose_indices: np.ndarray,
    cov: core.Coverage,
    *,
    title: str = "",
    robot_ids: list[str] | None = None,
) -> Any:
    """Render a result and save it as an image (format from the suffix); returns the Figure.

    Saved at the Figure's own size and DPI, so ``ax.transData`` maps world metres to pixels.
    """
    fig = render(problem, pose_indices, cov, title=title, robot_ids=robot_ids)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return fig
