"""Cell configuration: one TOML file per cell, validated once into immutable objects.

The file gives the key prefix, the robots (URDF, base pose, joint names), the sensors (pose,
intrinsics, laser and galvo limits, frame rate, guarded robots), the static geometry and the
safety parameters. Degrees appear only here, at the boundary, and are named ``*_deg``;
everything past ``load_cell`` is SI and radians. An invalid file raises ConfigError naming
the file, the field, the value and what was expected.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator, model_validator

from common.errors import ConfigError
from common.keys import Keys, check_id, default_prefix
from common.tomlfile import config_error, field_path, read_toml

if TYPE_CHECKING:  # Pinocchio loads only when a robot model is first asked for
    from common.robot import RobotModel

CELLS_DIR = Path(__file__).resolve().parent.parent / "deploy" / "cells"
BUILTIN_URDFS = {"gp4": Path(__file__).resolve().parent / "urdf" / "gp4.urdf"}


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


Vec3 = tuple[float, float, float]


def _pose(xyz_m: Vec3, rpy_deg: Vec3) -> np.ndarray:
    """world_from_x (4,4) from a translation and roll-pitch-yaw in degrees (URDF convention)."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rot = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = xyz_m
    return out


class CellSection(_Strict):
    name: str
    prefix: Optional[str] = None
    size_m: tuple[float, float] = Field(description="cell extent in world x and y, m")
    simulated: StrictBool = Field(False, description="true only for a cell whose robots and sensors are simulated (the testbed)")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_id("cell", v)

    @field_validator("size_m")
    @classmethod
    def _size(cls, v: tuple[float, float]) -> tuple[float, float]:
        if min(v) <= 0:
            raise ValueError("both extents must be > 0")
        return v


class SafetySection(_Strict):
    """Safety parameters; per-robot overrides live on the robot."""

    debounce_frames: int = Field(4, ge=0, le=30, description="stop after more than K consecutive frames with hits (camera frames: an interleaved robot trips after ceil(K / n) + 1 of its own, common.safety.debounce_window_frames)")
    strict: bool = Field(False, description="stop on the first frame with a hit")
    human_speed_mps: float = Field(1.6, gt=0, le=3.0, description="ISO 13855 approach speed K")
    robot_stopping_time_s: float = Field(0.28, gt=0, le=5.0, description="robot's stop time from STOP to rest")
    planning_s: float = Field(0.002, ge=0, le=1.0, description="budget for planning a curtain")
    transport_s: float = Field(0.005, ge=0, le=1.0, description="budget for bus transport, detection to permit")
    intrusion_allowance_m: float = Field(0.0, ge=0, le=1.0, description="ISO 13855 C (reach-through), m")
    position_uncertainty_m: float = Field(0.02, ge=0, le=0.5, description="calibration and encoder uncertainty, m")
    pose_adopt_max_m: float = Field(0.02, ge=0, le=0.5, description="a reconstructor pose refinement moving a sensor further than this from the cell file's pose is a health fault, not adopted, m")
    pose_adopt_max_deg: float = Field(0.5, ge=0, le=10.0, description="... or turning it more than this, degrees")
    margin_mode: Literal["computed", "fixed"] = "computed"
    fixed_margin_m: float = Field(0.30, ge=0, le=3.0, description="margin when margin_mode = fixed (paper: 0.30)")
    permit_rate_hz: float = Field(50.0, ge=50.0, le=1000.0)
    permit_validity_s: float = Field(0.06, gt=0, le=1.0, description="valid_until_ns = stamp + this")
    permit_timeout_s: float = Field(0.1, gt=0, le=1.0, description="robot side: stop when no valid permit for this long")
    detection_deadline_frames: float = Field(3.0, ge=1.0, le=60.0, description="stop when a guard's detections are older than this many frame periods")
    curtain_max_age_s: float = Field(0.1, gt=0, le=2.0, description="a curtain older than this at capture is stale")
    joint_timeout_s: float = Field(0.1, gt=0, le=2.0, description="joints older than this are stale")
    resume: Literal["auto", "manual"] = "auto"
    resume_clear_frames: int = Field(10, ge=1, le=600)
    zone_check_shells: int = Field(0, ge=0, le=16, description=(
        "before a robot held for an intrusion resumes, its planners image its protective zone as this many nested shells "
        "(its hull grown from just clear of its own surface up towards its margin in n steps, one per frame) and every one must come back clear from each "
        "guarding sensor that images them: a hand that crossed the curtain and holds behind it is seen; 0 = off (the paper's)"))
    incident_log: str = Field("run/incidents.jsonl", description="JSON-lines incident log, relative to the working directory")


_ROS_NAME = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")


def _ros_name(field: str, v: str) -> str:
    if not _ROS_NAME.match(v):
        raise ValueError(f"{field} must be an absolute ROS 2 name like /gp4_a1/joint_states (letters, digits, '_'; each part starting with a letter or '_'), got {v!r}")
    return v


class Ros2Config(_Strict):
    """How a robot on ROS 2 (rmw_zenoh) joins: its JointState topic, the names its controller
    uses, and its stop path (docs/ros2_bridge.md). ROS names are absolute ('/gp4_a1/...')."""

    topic: str = Field(description="the robot's sensor_msgs/msg/JointState topic")
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID")
    namespace: Optional[str] = Field(None, description="where the bridge puts the permit and state topics (default: the topic's parent)")
    joint_names: dict[str, str] = Field(default_factory=dict, description="ROS joint name -> URDF joint name (names not listed are taken as the URDF's)")
    stop_service: str = Field("", description="std_srvs/srv/Trigger service called when the permit is withdrawn ('' = none)")
    enable_service: str = Field("", description="std_srvs/srv/Trigger service called when the permit is granted again ('' = none)")
    service_timeout_s: float = Field(0.5, gt=0, le=10.0)

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        return _ros_name("topic", v)

    @field_validator("namespace", "stop_service", "enable_service")
    @classmethod
    def _names(cls, v: Optional[str], info) -> Optional[str]:
        return v if not v else _ros_name(info.field_name, v)

    @field_validator("joint_names")
    @classmethod
    def _mapping(cls, v: dict[str, str]) -> dict[str, str]:
        targets = list(v.values())
        if len(set(targets)) != len(targets):
            raise ValueError(f"two ROS joints map to one URDF joint: {v}")
        return v

    @property
    def ros_namespace(self) -> str:
        """The namespace of the bridge's topics for this robot."""
        return self.namespace or (self.topic.rsplit("/", 1)[0] or "/")


class SigningSection(_Strict):
    """Where the cell's signing keys live (docs/security.md)."""

    keys_dir: Optional[str] = Field(None, min_length=1, description="keys directory, relative to the cell file; "
                                    "unset: development keys in run/keys (simulated cells only)")


class RobotConfig(_Strict):
    id: str
    urdf: str = Field("gp4", description="a built-in model name (gp4) or a path relative to the cell file")
    base_xyz_m: Vec3
    base_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    joint_names: Optional[list[str]] = None
    workstation: str = ""
    stopping_time_s: Optional[float] = Field(None, gt=0, le=5.0)
    debounce_frames: Optional[int] = Field(None, ge=0, le=30)
    strict: Optional[bool] = None
    resume: Optional[Literal["auto", "manual"]] = None
    home_deg: Optional[list[float]] = None
    source: Literal["plcsafe", "ros2"] = Field("plcsafe", description="who publishes the joints: a plcsafe controller (or the simulator), or a ROS 2 node through plcsafe ros2-bridge")
    ros2: Optional[Ros2Config] = None

    @model_validator(mode="after")
    def _source(self) -> "RobotConfig":
        if self.source == "ros2" and self.ros2 is None:
            raise _RefError("ros2", None, 'source = "ros2" needs a [robots.ros2] table with at least topic')
        if self.source != "ros2" and self.ros2 is not None:
            raise _RefError("source", self.source, 'a robot with a ros2 table says source = "ros2"')
        return self

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        return check_id("robot", v)

    @property
    def world_from_base(self) -> np.ndarray:
        return _pose(self.base_xyz_m, self.base_rpy_deg)


class IntrinsicsConfig(_Strict):
    """Pinhole intrinsics of the NIR camera at the configured resolution (pixels)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(gt=1, le=4096, description="columns")
    height: int = Field(gt=1, le=4096, description="rows")


class ReferenceConfig(_Strict):
    """The white reference sheet for the eye-safety check (paper V-A)."""

    range_m: float = Field(0.25, gt=0.05, le=2.0, description="sheet distance along the optical axis")
    columns: tuple[int, int] = Field((488, 512), description="column span the sheet covers [start, stop); must be columns the laser reaches at range_m")
    expected_intensity: float = Field(0.0, ge=0, description="expected mean return; 0 = learn at start-up")
    tolerance: float = Field(0.25, gt=0, lt=1, description="relative deviation that counts as a fault")
    period_s: float = Field(1.0, gt=0, le=10.0)


class SensorConfig(_Strict):
    id: str
    xyz_m: Vec3 = Field(description="sensor origin (camera centre) in world, m")
    rpy_deg: Vec3 = Field(description="world_from_sensor roll-pitch-yaw, degrees")
    intrinsics: IntrinsicsConfig
    baseline_m: float = Field(0.20, gt=0, le=1.0)
    laser_fov_deg: float = Field(40.0, gt=0, le=120.0)
    divergence_deg: float = Field(0.055, gt=0, le=1.0)
    galvo_max_velocity_deg_s: float = Field(25000.0, gt=0)
    galvo_max_accel_deg_s2: float = Field(3.0e7, gt=0)
    fps: float = Field(60.0, gt=0, le=240.0)
    max_range_m: float = Field(8.0, gt=0.5, le=30.0)
    guards: list[str] = Field(min_length=1, description="robots this sensor guards")
    schedule: list[Literal["safety", "random", "sweep", "reference"]] = Field(
        default_factory=lambda: ["safety", "safety", "safety", "sweep"],
        description="repeating pattern of curtain kinds (the reference check is inserted once per period)",
    )
    sweep_min_m: float = Field(2.0, gt=0)
    sweep_max_m: float = Field(4.0, gt=0)
    sweep_step_m: float = Field(0.01, gt=0)
    noise_floor: float = Field(0.05, gt=0, lt=1, description="intensity threshold for a return")
    reference: ReferenceConfig = ReferenceConfig()
    interleave: StrictBool = Field(False, description="image one curtain per guarded robot, in turn, on the safety slots "
                                   "(each robot's own grown hull; each robot's frame period is len(guards) x the camera's)")

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        return check_id("sensor", v)

    @model_validator(mode="after")
    def _sweep(self) -> "SensorConfig":
        if self.sweep_max_m <= self.sweep_min_m:
            raise ValueError(f"sweep_max_m ({self.sweep_max_m}) must exceed sweep_min_m ({self.sweep_min_m})")
        if "safety" not in self.schedule:
            raise ValueError("schedule must contain at least one 'safety' frame")
        return self

    @property
    def world_from_sensor(self) -> np.ndarray:
        return _pose(self.xyz_m, self.rpy_deg)

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.fps

    @property
    def turns(self) -> int:
        """Safety slots per turn of one guarded robot: len(guards) when interleaved, else 1 (every
        safety slot images every guarded robot)."""
        return len(self.guards) if self.interleave else 1

    @property
    def robot_frame_period_s(self) -> float:
        """The period of one guarded robot's safety frames as the margins and deadlines count it:
        the camera's frame period x :attr:`turns` (the schedule's non-safety slots are counted
        by the arbiter's safety-gap deadline, not here, as without interleaving)."""
        return self.frame_period_s * self.turns


class BoxConfig(_Strict):
    id: str
    center_xyz_m: Vec3
    size_m: Vec3
    yaw_deg: float = 0.0
    reflectance: float = Field(0.6, ge=0, le=1)

    @field_validator("size_m")
    @classmethod
    def _size(cls, v: Vec3) -> Vec3:
        if min(v) <= 0:
            raise ValueError("all extents must be > 0")
        return v

    @property
    def world_from_box(self) -> np.ndarray:
        return _pose(self.center_xyz_m, (0.0, 0.0, self.yaw_deg))


class StaticSection(_Strict):
    floor_z_m: float = 0.0
    floor_reflectance: float = Field(0.4, ge=0, le=1)
    boxes: list[BoxConfig] = Field(default_factory=list)


class CellFile(_Strict):
    """The TOML document as written."""

    cell: CellSection
    safety: SafetySection = SafetySection()
    signing: SigningSection = SigningSection()
    robots: list[RobotConfig] = Field(min_length=1)
    sensors: list[SensorConfig] = Field(min_length=1)
    static: StaticSection = StaticSection()

    @model_validator(mode="after")
    def _references(self) -> "CellFile":
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        sids = [s.id for s in self.sensors]
        if len(set(sids)) != len(sids):
            raise ValueError(f"sensor ids must be unique, got {sids}")
        for i, s in enumerate(self.sensors):
            for j, g in enumerate(s.guards):
                if g not in ids:
                    raise _RefError(f"sensors.{i}.guards.{j}", g, f"a robot id of this cell, one of {ids}")
        return self


class _RefError(ValueError):
    def __init__(self, field: str, value: object, expected: str):
        self.field, self.value, self.expected = field, value, expected
        super().__init__(expected)


class Cell:
    """A loaded cell: the validated file plus derived, immutable geometry."""

    def __init__(self, path: Path, doc: CellFile):
        self.path = path
        self.doc = doc

    @property
    def name(self) -> str:
        return self.doc.cell.name

    @property
    def keys(self) -> Keys:
        return Keys(self.doc.cell.prefix or default_prefix(self.doc.cell.name))

    @property
    def safety(self) -> SafetySection:
        return self.doc.safety

    @property
    def simulated(self) -> bool:
        """The cell declares itself simulated ([cell] simulated = true): its sensors may be simulated devices."""
        return self.doc.cell.simulated

    @property
    def robots(self) -> list[RobotConfig]:
        return self.doc.robots

    @property
    def sensors(self) -> list[SensorConfig]:
        return self.doc.sensors

    @property
    def static(self) -> StaticSection:
        return self.doc.static

    def robot(self, robot_id: str) -> RobotConfig:
        for r in self.doc.robots:
            if r.id == robot_id:
                return r
        raise KeyError(f"{self.path}: no robot {robot_id!r}; robots are {[r.id for r in self.doc.robots]}")

    def sensor(self, sensor_id: str) -> SensorConfig:
        for s in self.doc.sensors:
            if s.id == sensor_id:
                return s
        raise KeyError(f"{self.path}: no sensor {sensor_id!r}; sensors are {[s.id for s in self.doc.sensors]}")

    def with_interleave(self) -> "Cell":
        """This cell with ``interleave = true`` on every sensor guarding two or more robots (what
        ``plcsafe bench coverage --interleave`` and ``plcsafe instrument-cell --interleave`` run)."""
        sensors = [s.model_copy(update=dict(interleave=True)) if len(s.guards) >= 2 else s for s in self.doc.sensors]
        return Cell(self.path, self.doc.model_copy(update=dict(sensors=sensors)))

    def guards_of(self, robot_id: str) -> list[str]:
        """Sensors that guard a robot."""
        return [s.id for s in self.doc.sensors if robot_id in s.guards]

    def urdf_path(self, robot: RobotConfig) -> Path:
        if robot.urdf in BUILTIN_URDFS:
            return BUILTIN_URDFS[robot.urdf]
        p = (self.path.parent / robot.urdf).resolve()
        if not p.is_file():
            raise ConfigError(self.path, f"robots[{robot.id}].urdf", robot.urdf, f"a built-in model ({', '.join(BUILTIN_URDFS)}) or an existing URDF file")
        return p

    @cached_property
    def robot_models(self) -> dict[str, RobotModel]:
        """RobotModel per robot id (Pinocchio), loaded once."""
        from common.robot import RobotModel

        models: dict[str, RobotModel] = {}
        cache: dict[Path, RobotModel] = {}
        for r in self.doc.robots:
            path = self.urdf_path(r)
            if path not in cache:
                cache[path] = RobotModel.from_urdf(path)
            model = cache[path]
            if r.joint_names is not None and tuple(r.joint_names) != tuple(model.joint_names):
                raise ConfigError(self.path, f"robots[{r.id}].joint_names", r.joint_names, f"the URDF's actuated joints {list(model.joint_names)}")
            if r.ros2 is not None:
                for ros_name, urdf_name in r.ros2.joint_names.items():
                    if urdf_name not in model.joint_names:
                        raise ConfigError(self.path, f"robots[{r.id}].ros2.joint_names.{ros_name}", urdf_name, f"one of the URDF's actuated joints {list(model.joint_names)}")
            models[r.id] = model.renamed(r.id)
        return models

    def stopping_time_s(self, robot_id: str) -> float:
        r = self.robot(robot_id)
        return r.stopping_time_s if r.stopping_time_s is not None else self.safety.robot_stopping_time_s

    def debounce_frames(self, robot_id: str) -> int:
        r = self.robot(robot_id)
        return r.debounce_frames if r.debounce_frames is not None else self.safety.debounce_frames

    def strict(self, robot_id: str) -> bool:
        r = self.robot(robot_id)
        return r.strict if r.strict is not None else self.safety.strict

    def resume_policy(self, robot_id: str) -> str:
        r = self.robot(robot_id)
        return r.resume if r.resume is not None else self.safety.resume


def load_cell(path: str | Path) -> Cell:
    """Read and validate a cell TOML file. Raises ConfigError naming file, field, value, expectation."""
    path = Path(path)
    if not path.exists() and not path.suffix:
        path = CELLS_DIR / f"{path.name}.toml"
    data = read_toml(path, "cell TOML file")
    try:
        doc = CellFile.model_validate(data)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        original = (first.get("ctx") or {}).get("error")
        if isinstance(original, _RefError):  # its field is relative to the model that raised it
            loc = tuple(first.get("loc", ())) + tuple(int(x) if x.isdigit() else x for x in original.field.split("."))
            field, _ = field_path(loc, data)
            raise ConfigError(path, field, original.value, original.expected) from None
        raise config_error(path, exc, data) from None
    return Cell(path, doc)


def check_main(argv: list[str]) -> int:
    """``plcsafe check-config FILE``: validate a cell file and summarise it."""
    ap = argparse.ArgumentParser(prog="plcsafe check-config", description=check_main.__doc__)
    ap.add_argument("cell", help="cell TOML file (or the name of one in deploy/cells)")
    args = ap.parse_args(argv)
    try:
        cell = load_cell(args.cell)
        cell.robot_models  # noqa: B018 - loads and checks the URDFs
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{cell.path}: cell {cell.name!r}, prefix {cell.keys.prefix!r}, {len(cell.robots)} robots, {len(cell.sensors)} sensors: ok")
    return 0
