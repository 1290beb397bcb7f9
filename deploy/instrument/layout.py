"""Layout files for ``plcsafe instrument``: read TOML, validate it, build the core Problem.

A layout gives the cell, the robots' top-down footprints, the PLC field of view and the pose
grid (see docs/instrumentation.md for the format). Angles are degrees here, at the config
boundary, and radians everywhere past ``to_problem``. Every error names the file, the field,
the value and what was expected; this module never searches or plots.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from deploy.instrument import core


class LayoutError(ValueError):
    """A layout file that cannot be used; the message says where and how to fix it."""

    def __init__(self, path: str | Path, field: str, value: Any, expected: str) -> None:
        self.path, self.field, self.value, self.expected = str(path), field, value, expected
        super().__init__(f"{path}: {field} = {value!r}: {expected}")


_STRICT = ConfigDict(extra="forbid", frozen=True)
Point = tuple[float, float]


class CellSpec(BaseModel):
    """The cell: a rectangle with the world origin at one corner, x along its width."""

    model_config = _STRICT
    name: str = ""
    size_m: tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]]


class PlcSpec(BaseModel):
    """A PLC's horizontal field of view (full angle, degrees), useful range and mount height."""

    model_config = _STRICT
    fov_deg: Annotated[float, Field(gt=0, lt=180)] = 40.0
    range_m: Annotated[float, Field(gt=0)] = 8.0
    # The search is 2D; the height only goes into the emitted sensor pose (xyz_m).
    mount_height_m: Annotated[float, Field(ge=0)] = 1.2


class GridSpec(BaseModel):
    """Pose grid: x and y steps across the cell (boundary included), theta over [0, 360)."""

    model_config = _STRICT
    x_steps: Annotated[int, Field(ge=1)] = 50
    y_steps: Annotated[int, Field(ge=1)] = 50
    theta_steps: Annotated[int, Field(ge=1)] = 20


class ScoreSpec(BaseModel):
    """Score rules: what is maximised, the bonus per fully observed robot, occlusion."""

    model_config = _STRICT
    objective: Literal["paper", "observed", "visible"] = "paper"
    full_robot_bonus: Annotated[float, Field(ge=0)] = 10.0
    occlusion: bool = False


class RobotSpec(BaseModel):
    """One robot: an id and its footprint's four corners in the world frame, metres."""

    model_config = _STRICT
    id: Annotated[str, Field(min_length=1)]
    corners_xy_m: Annotated[list[Point], Field(min_length=4, max_length=4)]


class Layout(BaseModel):
    """A whole layout file."""

    model_config = _STRICT
    cell: CellSpec
    plc: PlcSpec = PlcSpec()
    grid: GridSpec = GridSpec()
    score: ScoreSpec = ScoreSpec()
    robots: Annotated[list[RobotSpec], Field(min_length=1)]


def _field_name(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _lookup(data: Any, loc: tuple[Any, ...]) -> Any:
    for part in loc:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def parse_layout(data: dict[str, Any], path: str | Path = "<layout>") -> Layout:
    """Validate a parsed TOML document; raises LayoutError naming the first bad field."""
    try:
        layout = Layout.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        value = err.get("input") if err["type"] != "missing" else "(missing)"
        if err["type"] == "missing" and loc and isinstance(loc[-1], int):
            # A short tuple such as size_m = [8]: show the whole list, not the missing item.
            need = loc[-1] + 1
            loc, value = loc[:-1], _lookup(data, loc[:-1])
            err = {**err, "msg": f"a list with at least {need} items, got {len(value)}"}
        if err["type"] == "extra_forbidden":
            expected = "unknown field; see docs/instrumentation.md for the layout format"
        else:
            expected = f"expected: {err['msg'].lower()}"
        raise LayoutError(path, _field_name(loc), value if value is not None else _lookup(data, loc), expected) from None
    width_m, height_m = layout.cell.size_m
    seen: set[str] = set()
    for i, robot in enumerate(layout.robots):
        field = f"robots[{i}]"
        if robot.id in seen:
            raise LayoutError(path, f"{field}.id", robot.id, "robot ids must be unique")
        seen.add(robot.id)
        corners = robot.corners_xy_m
        for x, y in corners:
            if not (0.0 <= x <= width_m and 0.0 <= y <= height_m):
                raise LayoutError(
                    path,
                    f"{field}.corners_xy_m",
                    [list(c) for c in corners],
                    f"corners inside the {width_m:g} x {height_m:g} m cell (0 <= x <= {width_m:g}, 0 <= y <= {height_m:g})",
                )
        try:
            core.make_problem([corners], (width_m, height_m), 1.0, 1.0, (1, 1, 1))
        except core.InstrumentError:
            raise LayoutError(
                path,
                f"{field}.corners_xy_m",
                [list(c) for c in corners],
                "four corners of a convex polygon with non-zero area, in order around it",
            ) from None
    return layout


def load_layout(path: str | Path) -> Layout:
    """Read and validate a layout TOML file; raises LayoutError."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LayoutError(path, "(file)", str(path), "an existing layout TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise LayoutError(path, "(syntax)", str(exc), "valid TOML") from None
    return parse_layout(data, path)


def to_problem(
    layout: Layout,
    *,
    grid_steps: tuple[int, int, int] | None = None,
    occlusion: bool | None = None,
    objective: str | None = None,
) -> core.Problem:
    """Build the core Problem of a layout; optionally override its grid, occlusion, objective."""
    steps = grid_steps or (layout.grid.x_steps, layout.grid.y_steps, layout.grid.theta_steps)
    return core.make_problem(
        [r.corners_xy_m for r in layout.robots],
        layout.cell.size_m,
        math.radians(layout.plc.fov_deg),
        layout.plc.range_m,
        steps,
        full_robot_bonus=layout.score.full_robot_bonus,
        occlusion=layout.score.occlusion if occlusion is None else occlusion,
        objective=objective or layout.score.objective,
    )


LAYOUT_DIR = Path(__file__).resolve().parent.parent / "layouts"


def layout_path(name: str) -> Path:
    """Path of a bundled layout by stem (``three``, ``grid6``, ...) or a path as given."""
    candidate = LAYOUT_DIR / f"{name}.toml"
    return candidate if candidate.exists() else Path(name)
