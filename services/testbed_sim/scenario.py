"""Scenarios: who enters the simulated cell, when and how; TOML files validated with pydantic.

A scenario file holds a ``seed``, a ``duration_s``, an optional ``[intrusion]`` section and a
list of ``[[actors]]``, each with a ``kind``:

- ``person``: ``path_m`` (floor waypoints [x, y], m), ``speed_mps``, optional ``dwell_s`` (one
  pause per waypoint), ``height_m``, ``radius_m``, ``reflectance``, ``vanish_at_end``.
- ``reach``: a straight arm from ``from_m`` toward ``target_m``, or toward the tool of
  ``robot`` at its home pose; ``speed_mps``, ``stop_short_m``, ``hold_s``, ``reflectance``.
- ``throw``: ``object`` (cap | paper_ball | lego_4x2) from ``origin_m`` with either
  ``velocity_mps`` or ``target_m`` + ``flight_s`` (the velocity that passes through target_m
  flight_s after release); optional ``spin_rad_s`` (random when omitted), ``reflectance``,
  ``on_contact`` (vanish | rest).

Every actor has an ``id`` and a ``start_s`` (seconds after the run starts). An invalid file
raises :class:`common.errors.ConfigError` naming the file, the field, the value and what was
expected. :func:`throw_scenario` and :func:`walk_in_scenario` generate randomised scenarios
for the accuracy benchmark (all randomness from the seed); :func:`scenario_to_toml` writes
any scenario back to a file.

This module never imports zenoh.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.config import Cell
from common.errors import ConfigError
from common.keys import check_id
from common.tomlfile import config_error, read_toml

__all__ = [
    "SCENARIOS_DIR",
    "PersonSpec",
    "ReachSpec",
    "ThrowSpec",
    "IntrusionSection",
    "Scenario",
    "load_scenario",
    "check_against_cell",
    "throw_scenario",
    "walk_in_scenario",
    "scenario_to_toml",
]

SCENARIOS_DIR = Path(__file__).resolve().parent.parent.parent / "deploy" / "scenarios"

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
ObjectKind = Literal["cap", "paper_ball", "lego_4x2"]


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class _ActorBase(_Strict):
    id: str
    start_s: float = Field(0.0, ge=0, description="seconds after the start of the run")

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        return check_id("actor", v)


class PersonSpec(_ActorBase):
    kind: Literal["person"]
    path_m: list[Vec2] = Field(min_length=2, description="floor waypoints [x, y], m")
    speed_mps: float = Field(1.4, gt=0, le=3.0)
    dwell_s: Optional[list[float]] = Field(None, description="pause at each waypoint, s")
    height_m: float = Field(1.75, gt=0.5, le=2.5)
    radius_m: float = Field(0.18, gt=0.05, le=0.5)
    reflectance: float = Field(0.45, ge=0, le=1)
    vanish_at_end: bool = False

    @model_validator(mode="after")
    def _dwell(self) -> "PersonSpec":
        if self.dwell_s is not None:
            if len(self.dwell_s) != len(self.path_m):
                raise ValueError(f"dwell_s needs one value per waypoint ({len(self.path_m)}), got {len(self.dwell_s)}")
            if min(self.dwell_s) < 0:
                raise ValueError("dwell_s values must be >= 0")
        return self


class ReachSpec(_ActorBase):
    kind: Literal["reach"]
    from_m: Vec3 = Field(description="where the hand starts (outside the zone), m")
    robot: Optional[str] = Field(None, description="reach toward this robot's tool at its home pose")
    target_m: Optional[Vec3] = Field(None, description="or toward this point, m")
    speed_mps: float = Field(0.7, gt=0, le=3.0)
    stop_short_m: float = Field(0.1, ge=0, le=2.0)
    hold_s: float = Field(0.5, ge=0, le=60.0)
    reflectance: float = Field(0.5, ge=0, le=1)

    @model_validator(mode="after")
    def _target(self) -> "ReachSpec":
        if (self.robot is None) == (self.target_m is None):
            raise ValueError("give exactly one of robot or target_m")
        return self


class ThrowSpec(_ActorBase):
    kind: Literal["throw"]
    object: ObjectKind
    origin_m: Vec3
    velocity_mps: Optional[Vec3] = None
    target_m: Optional[Vec3] = None
    flight_s: Optional[float] = Field(None, gt=0, le=5.0)
    spin_rad_s: Optional[Vec3] = Field(None, description="angular velocity, rad/s; random when omitted")
    reflectance: Optional[float] = Field(None, ge=0, le=1, description="override the object's reflectance")
    on_contact: Literal["vanish", "rest"] = "vanish"

    @model_validator(mode="after")
    def _velocity(self) -> "ThrowSpec":
        aimed = self.target_m is not None or self.flight_s is not None
        if (self.velocity_mps is None) == (not aimed) or (aimed and (self.target_m is None or self.flight_s is None)):
            raise ValueError("give either velocity_mps, or target_m together with flight_s")
        return self

    def initial_velocity_mps(self) -> np.ndarray:
        """v0 (3,): as given, or the one that passes through target_m after flight_s."""
        if self.velocity_mps is not None:
            return np.array(self.velocity_mps, dtype=np.float64)
        from services.testbed_sim.actors import GRAVITY_MPS2

        t = float(self.flight_s)
        return (np.array(self.target_m) - np.array(self.origin_m) - 0.5 * GRAVITY_MPS2 * t * t) / t


ActorSpec = Annotated[Union[PersonSpec, ReachSpec, ThrowSpec], Field(discriminator="kind")]


class IntrusionSection(_Strict):
    protective_distance_m: Optional[float] = Field(
        None, ge=0, le=5.0, description="override the computed protective distance for every robot, m"
    )
    rearm_m: float = Field(0.05, ge=0, le=1.0, description="an actor must leave by this much more before it can re-enter")


class Scenario(_Strict):
    """A validated scenario."""

    name: str = ""
    seed: int = Field(0, ge=0)
    duration_s: float = Field(gt=0, le=86400.0)
    intrusion: IntrusionSection = IntrusionSection()
    actors: list[ActorSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique(self) -> "Scenario":
        ids = [a.id for a in self.actors]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"actor ids must be unique, repeated: {dup}")
        return self


def parse_scenario(data: dict[str, Any], source: str | Path = "<scenario>") -> Scenario:
    """Validate a scenario document (a dict as read from TOML). Raises ConfigError."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        # pydantic names the union's tag ("person", ...) in the location; a bad or missing tag
        # is the 'kind' field's fault
        raise config_error(source, exc, data, skip=("person", "reach", "throw"), missing_types=("missing", "union_tag_not_found"),
                           extend_loc={"union_tag_invalid": "kind", "union_tag_not_found": "kind"}) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (a bare name is looked up in deploy/scenarios)."""
    path = Path(path)
    if not path.exists() and not path.suffix:
        path = SCENARIOS_DIR / f"{path.name}.toml"
    scenario = parse_scenario(read_toml(path, "scenario TOML file"), path)
    if not scenario.name:
        scenario = scenario.model_copy(update={"name": path.stem})
    return scenario


def check_against_cell(scenario: Scenario, cell: Cell, source: str | Path = "<scenario>") -> None:
    """Raise ConfigError if the scenario names a robot the cell does not have."""
    ids = [r.id for r in cell.robots]
    for i, actor in enumerate(scenario.actors):
        if isinstance(actor, ReachSpec) and actor.robot is not None and actor.robot not in ids:
            raise ConfigError(source, f"actors[{actor.id}].robot", actor.robot, f"a robot of cell {cell.name!r}, one of {ids}")


# --------------------------------------------------------------------------- generators


def _robot_xy(cell: Cell, robot: str) -> np.ndarray:
    return np.array(cell.robot(robot).base_xyz_m[:2], dtype=np.float64)


def _clear_of_boxes(points_xy: np.ndarray, cell: Cell, clearance_m: float) -> bool:
    """Whether every point (K, 2) is at least clearance_m (horizontally) from every static box."""
    for box in cell.static.boxes:
        pose = box.world_from_box
        local = (points_xy - pose[:2, 3]) @ pose[:2, :2]
        excess = np.abs(local) - 0.5 * np.array(box.size_m[:2])
        if (np.linalg.norm(np.maximum(excess, 0.0), axis=1) < clearance_m).any():
            return False
    return True


def throw_scenario(
    kind: ObjectKind,
    seed: int,
    *,
    cell: Cell,
    robot: str,
    count: int = 20,
    interval_s: float = 2.0,
    first_s: float = 1.0,
    distance_m: tuple[float, float] = (1.5, 2.5),
    release_height_m: tuple[float, float] = (1.0, 1.6),
    aim_radius_m: float = 0.25,
    aim_height_m: tuple[float, float] = (0.25, 0.6),
    flight_s: tuple[float, float] = (0.35, 0.6),
    other_clear_m: float = 1.5,
    azimuth_deg: tuple[float, float] = (0.0, 360.0),
) -> Scenario:
    """``count`` throws of one object kind across a robot's curtain, for an accuracy benchmark.

    Each throw starts ``distance_m`` (horizontal) from the robot's base in a random direction,
    ``release_height_m`` above the floor, and is aimed to pass through a random point within
    ``aim_radius_m`` of the robot's base axis at ``aim_height_m`` above the base, after a
    random ``flight_s``: every throw crosses the robot's protective zone and its curtain.
    Origins lie inside the cell and at least ``other_clear_m`` from every other robot's base, in
    the world azimuths ``azimuth_deg`` (degrees from +x, as seen from the robot's base): a
    sensor's ruled curtain covers the faces of the protective zone the sensor sees, so a
    benchmark of that sensor throws from its side.
    One throw every ``interval_s``. The same seed gives the same throws.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng(seed)
    base = np.array(cell.robot(robot).base_xyz_m, dtype=np.float64)
    floor = cell.static.floor_z_m
    actors: list[dict[str, Any]] = []
    others = [np.array(r.base_xyz_m[:2]) for r in cell.robots if r.id != robot]
    size = np.array(cell.doc.cell.size_m)
    for i in range(count):
        for _attempt in range(1000):  # from the aisle: inside the cell, away from the other robots
            ang = math.radians(rng.uniform(*azimuth_deg))
            dist = rng.uniform(*distance_m)
            xy = base[:2] + dist * np.array([math.cos(ang), math.sin(ang)])
            if (xy > 0.2).all() and (xy < size - 0.2).all() and all(np.linalg.norm(xy - o) >= other_clear_m for o in others):
                break
        else:
            raise ValueError(f"no throw origin {distance_m} m from {robot!r} is {other_clear_m} m clear of the other robots")
        origin = np.array([xy[0], xy[1], floor + rng.uniform(*release_height_m)])
        a_ang, a_r = rng.uniform(0, 2 * math.pi), aim_radius_m * math.sqrt(rng.uniform())
        target = np.array([base[0] + a_r * math.cos(a_ang), base[1] + a_r * math.sin(a_ang), base[2] + rng.uniform(*aim_height_m)])
        actors.append(
            {
                "id": f"{kind.replace('_', '-')}-{i:02d}",
                "kind": "throw",
                "object": kind,
                "start_s": round(first_s + i * interval_s, 6),
                "origin_m": [round(float(v), 4) for v in origin],
                "target_m": [round(float(v), 4) for v in target],
                "flight_s": round(float(rng.uniform(*flight_s)), 4),
                "spin_rad_s": [round(float(v), 3) for v in rng.normal(0.0, 8.0, size=3)],
            }
        )
    return parse_scenario(
        {
            "name": f"throw-{kind}-{robot}-seed{seed}",
            "seed": seed,
            "duration_s": round(first_s + count * interval_s, 6),
            "actors": actors,
        }
    )


def walk_in_scenario(
    seed: int,
    *,
    cell: Cell,
    robot: str,
    count: int = 20,
    interval_s: float = 6.0,
    first_s: float = 1.0,
    start_distance_m: float = 3.0,
    closest_m: tuple[float, float] = (0.65, 0.8),
    speed_mps: tuple[float, float] = (1.2, 1.6),
) -> Scenario:
    """``count`` people, one after another, walking straight at a robot from a random direction
    to ``closest_m`` from its base, pausing 0.5 s and walking back out (the benchmark's human row).
    Approaches start inside the cell, cross no static box and end 1.2 m clear of the other robots."""
    rng = np.random.default_rng(seed)
    base = _robot_xy(cell, robot)
    others = [np.array(r.base_xyz_m[:2]) for r in cell.robots if r.id != robot]
    size = np.array(cell.doc.cell.size_m)
    actors = []
    for i in range(count):
        for _attempt in range(1000):  # a straight approach from the aisle that crosses no table
            ang = rng.uniform(0, 2 * math.pi)
            u = np.array([math.cos(ang), math.sin(ang)])
            far = base + u * start_distance_m
            near = base + u * rng.uniform(*closest_m)
            path = near + np.linspace(0.0, 1.0, 40)[:, None] * (far - near)
            if (
                (far > 0.3).all() and (far < size - 0.3).all()
                and _clear_of_boxes(path, cell, 0.2)
                and all(np.linalg.norm(near - o) >= 1.2 for o in others)
            ):
                break
        else:
            raise ValueError(f"no clear straight approach to {robot!r} within {closest_m} m")
        actors.append(
            {
                "id": f"person-{i:02d}",
                "kind": "person",
                "start_s": round(first_s + i * interval_s, 6),
                "path_m": [[round(float(v), 4) for v in p] for p in (far, near, far)],
                "dwell_s": [0.0, 0.5, 0.0],
                "speed_mps": round(float(rng.uniform(*speed_mps)), 3),
                "vanish_at_end": True,
            }
        )
    return parse_scenario(
        {"name": f"walk-in-{robot}-seed{seed}", "seed": seed, "duration_s": round(first_s + count * interval_s, 6), "actors": actors}
    )


# --------------------------------------------------------------------------- writing


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def scenario_to_toml(scenario: Scenario, header: str = "") -> str:
    """A TOML document that :func:`load_scenario` reads back to the same scenario."""
    data = scenario.model_dump(mode="python", exclude_none=True)
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    for key in ("name", "seed", "duration_s"):
        lines.append(f"{key} = {_toml_value(data[key])}")
    lines.append("")
    intrusion = data.get("intrusion", {})
    if intrusion:
        lines.append("[intrusion]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in intrusion.items()]
        lines.append("")
    for actor in data["actors"]:
        lines.append("[[actors]]")
        for k in ("id", "kind"):
            lines.append(f"{k} = {_toml_value(actor[k])}")
        lines += [f"{k} = {_toml_value(v)}" for k, v in actor.items() if k not in ("id", "kind")]
        lines.append("")
    return "\n".join(lines)


# The generated benchmark scenarios kept in deploy/scenarios: (file, generator, kwargs).
GENERATED = (
    # thrown at gp4-b2 from the cell's open long side, around the direction of plc-red (which
    # hangs over that side, -64 deg from gp4-b2's base): the faces of the zone it sees
    ("throw-cap.toml", "throw", {"kind": "cap", "seed": 1, "robot": "gp4-b2", "azimuth_deg": (-105.0, -25.0), "distance_m": (1.5, 2.2)}),
    ("throw-paper-ball.toml", "throw", {"kind": "paper_ball", "seed": 2, "robot": "gp4-b2", "azimuth_deg": (-105.0, -25.0), "distance_m": (1.5, 2.2)}),
    ("throw-lego.toml", "throw", {"kind": "lego_4x2", "seed": 3, "robot": "gp4-b2", "azimuth_deg": (-105.0, -25.0), "distance_m": (1.5, 2.2)}),
    ("walk-in.toml", "walk", {"seed": 4, "robot": "gp4-a1"}),
)


def write_generated(directory: str | Path = SCENARIOS_DIR, cell_name: str = "testbed") -> list[Path]:
    """(Re)write the generated benchmark scenarios of :data:`GENERATED` into directory."""
    from common.config import load_cell

    cell = load_cell(cell_name)
    out = []
    for name, kind, kwargs in GENERATED:
        if kind == "throw":
            extra = {k: v for k, v in kwargs.items() if k not in ("kind", "seed", "robot")}
            sc = throw_scenario(kwargs["kind"], kwargs["seed"], cell=cell, robot=kwargs["robot"], **extra)
            call = (f"throw_scenario({kwargs['kind']!r}, {kwargs['seed']}, cell={cell_name!r}, robot={kwargs['robot']!r}"
                    + "".join(f", {k}={v!r}" for k, v in extra.items()) + ")")
        else:
            sc = walk_in_scenario(kwargs["seed"], cell=cell, robot=kwargs["robot"])
            call = f"walk_in_scenario({kwargs['seed']}, cell={cell_name!r}, robot={kwargs['robot']!r})"
        header = (
            f"Generated by services.testbed_sim.scenario.{call}.\n"
            "Regenerate with: python -m services.testbed_sim.scenario --write deploy/scenarios\n"
        )
        path = Path(directory) / name
        path.write_text(scenario_to_toml(sc, header))
        out.append(path)
    return out


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="validate scenario files, or write the generated benchmark scenarios")
    ap.add_argument("files", nargs="*", help="scenario files to validate")
    ap.add_argument("--write", metavar="DIR", help="write the generated scenarios into DIR")
    args = ap.parse_args()
    if args.write:
        for p in write_generated(args.write):
            print(f"wrote {p}")
    status = 0
    for f in args.files:
        try:
            sc = load_scenario(f)
            print(f"{f}: ok ({len(sc.actors)} actors, {sc.duration_s} s, seed {sc.seed})")
        except ConfigError as exc:
            print(f"error: {exc}")
            status = 1
    raise SystemExit(status)
