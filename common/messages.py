"""Every message plcsafe puts on the wire, declared once, and the one codec for all of them.

Each message is a frozen pydantic model with a versioned ``SCHEMA`` string
(``plcsafe/<Type>@<version>``) and the envelope fields ``stamp_ns`` (wall clock, ns) and
``seq``. On the wire a message is a msgpack map holding ``schema`` and every field; numpy
arrays travel as ``{"dtype": "<f4", "shape": [..], "data": <bin>}`` (little-endian, C order).

``encode(msg) -> bytes`` and ``decode(bytes) -> msg`` are the only codec. ``decode`` is
strict and raises only :class:`common.errors.DecodeError` subclasses naming the field.
``docs/protocol.md`` documents these models; ``tests/test_protocol_doc.py`` keeps the two
in agreement. This module must never import zenoh: the codec is pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Literal, Optional, get_args

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    WrapValidator,
    model_validator,
)

from common.errors import (
    ArrayDtypeError,
    ArrayShapeError,
    DecodeError,
    FieldTypeError,
    MalformedPayload,
    NonFiniteError,
    PayloadTooLarge,
    UnknownSchema,
)

__all__ = [
    "Message",
    "JointState",
    "RobotStatus",
    "Permit",
    "SafetyCurtain",
    "Detection",
    "Health",
    "Frame",
    "RawFrame",
    "Cloud",
    "StaticMap",
    "SensorPoseEstimate",
    "ArbiterState",
    "Incident",
    "ResetRequest",
    "ResetReply",
    "Shape",
    "WorldState",
    "IntrusionEvent",
    "StopCause",
    "StopCauseName",
    "REGISTRY",
    "MAX_PAYLOAD_BYTES",
    "encode",
    "decode",
    "to_jsonable",
    "json_schema",
]

# Hard ceiling for any payload, checked before unpacking; each type may set a lower one.
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
_SAFETY_MAX_BYTES = 2 * 1024 * 1024


# --------------------------------------------------------------------------- arrays


@dataclass(frozen=True)
class _ArraySpec:
    dtype: str  # numpy dtype string, little-endian, e.g. "<f4"
    shape: tuple[int | None, ...]  # None = any length on that axis
    finite: bool  # reject NaN/inf
    np_dtype: np.dtype = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype))


class _ArrayError(ValueError):
    """Carries a typed decode error out through pydantic's validation."""

    def __init__(self, error_cls: type[DecodeError], reason: str, field: str | None = None):
        self.error_cls, self.reason, self.field = error_cls, reason, field
        super().__init__(reason)


def _check_array(spec: _ArraySpec, arr: np.ndarray) -> np.ndarray:
    if arr.ndim != len(spec.shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, spec.shape)
    ):
        want = "[" + ", ".join("N" if s is None else str(s) for s in spec.shape) + "]"
        raise _ArrayError(ArrayShapeError, f"expected shape {want}, got {list(arr.shape)}")
    if spec.finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise _ArrayError(NonFiniteError, "NaN or inf not allowed")
    arr.flags.writeable = False  # frozen models hold immutable arrays
    return arr


def _array_validator(spec: _ArraySpec):
    def validate(value: Any, handler: Any, info: Any) -> np.ndarray:
        if type(value) is np.ndarray and info.context is _FAST_CHECKED:
            return value  # checked by _fast_array already (decode's fast path)
        if isinstance(value, dict):  # wire form: strict about dtype
            if set(value) != {"dtype", "shape", "data"}:
                raise _ArrayError(FieldTypeError, "array must be a map of dtype, shape, data")
            dtype, shape, data = value["dtype"], value["shape"], value["data"]
            if not isinstance(dtype, str) or not isinstance(data, (bytes, bytearray)):
                raise _ArrayError(FieldTypeError, "array dtype must be str and data bytes")
            if dtype != spec.dtype:
                raise _ArrayError(ArrayDtypeError, f"expected dtype {spec.dtype}, got {dtype}")
            if not isinstance(shape, (list, tuple)) or not all(
                isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
            ):
                raise _ArrayError(FieldTypeError, "array shape must be a list of ints >= 0")
            count = math.prod(shape)
            if count * np.dtype(dtype).itemsize != len(data):
                raise _ArrayError(
                    ArrayShapeError, f"shape {list(shape)} does not match {len(data)} data bytes"
                )
            arr = np.frombuffer(bytes(data), dtype=np.dtype(dtype)).reshape(shape)
            return _check_array(spec, arr)
        if isinstance(value, np.ndarray) or isinstance(value, (list, tuple)):
            # Python-side construction: convert, but never silently from a wider kind.
            src = np.asarray(value)
            want = np.dtype(spec.dtype)
            if src.size and not np.can_cast(src.dtype, want, casting="same_kind"):
                raise _ArrayError(ArrayDtypeError, f"cannot convert {src.dtype} to {spec.dtype}")
            arr = np.array(src, dtype=want, order="C", copy=True)
            return _check_array(spec, arr)
        raise _ArrayError(FieldTypeError, f"expected an array, got {type(value).__name__}")

    validate.spec = spec  # type: ignore[attr-defined]  # read by _array_fields
    return validate


# The validation context of decode's fast path: only decode passes it (checked by identity), so
# an ndarray skips the array validator only when _fast_array produced it.
_FAST_CHECKED: dict[str, str] = {"arrays": "checked by _fast_array"}


def _fast_array(spec: _ArraySpec, value: Any) -> np.ndarray | None:
    """The wire form of an array in its usual case, checked in a few steps: the read-only array,
    or None for anything else (then the generic validator decides, with its typed error).

    Accepts only what :func:`_array_validator` accepts, giving the same array: a map of exactly
    dtype (the spec's), shape (a list of non-negative ints matching the spec) and data (bytes
    of that size), finite where the spec says so."""
    if type(value) is not dict or len(value) != 3:
        return None
    dtype, shape, data = value.get("dtype"), value.get("shape"), value.get("data")
    if type(dtype) is not str or dtype != spec.dtype or type(data) is not bytes or type(shape) is not list or len(shape) != len(spec.shape):
        return None
    count = 1
    for got, want in zip(shape, spec.shape):
        if type(got) is not int or got < 0 or (want is not None and got != want):
            return None
        count *= got
    np_dtype = spec.np_dtype
    if count * np_dtype.itemsize != len(data):
        return None
    arr = np.frombuffer(data, dtype=np_dtype)
    if len(shape) != 1:
        arr = arr.reshape(shape)
    if spec.finite and np_dtype.kind == "f" and not np.isfinite(arr).all():
        return None
    arr.flags.writeable = False
    return arr


def _array_fields(cls: type[BaseModel]) -> tuple[tuple[str, _ArraySpec], ...]:
    """(field name, spec) of every Array field of a model."""
    return tuple(
        (name, meta.func.spec)
        for name, info in cls.model_fields.items()
        for meta in info.metadata
        if isinstance(meta, WrapValidator) and hasattr(meta.func, "spec")
    )


def _array_serializer(arr: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    return {"dtype": dtype.str, "shape": list(arr.shape), "data": arr.astype(dtype).tobytes()}


def Array(dtype: str, shape: tuple[int | None, ...], *, finite: bool = True) -> Any:
    """An ndarray field of a fixed dtype and shape pattern (None = any length)."""
    spec = _ArraySpec(np.dtype(dtype).str, shape, finite)
    return Annotated[
        np.ndarray,
        WrapValidator(_array_validator(spec)),
        PlainSerializer(_array_serializer, when_used="always"),
        Field(json_schema_extra={"x-array": {"dtype": spec.dtype, "shape": list(shape), "finite": finite}}),
    ]


# --------------------------------------------------------------------------- models


class Message(BaseModel):
    """Base of every wire message: the envelope fields and the codec hooks."""

    model_config = ConfigDict(
        frozen=True, extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False
    )

    SCHEMA: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = _SAFETY_MAX_BYTES
    # seq counts up by one per message, so a gap between two is a lost message; False where seq
    # is only strictly increasing (a signed message's seq is the wall clock in ns).
    SEQ_STEP_ONE: ClassVar[bool] = True

    stamp_ns: int = Field(ge=0, description="wall-clock time of publication, ns")
    seq: int = Field(ge=0, description="per-publisher sequence number")


RobotMode = Literal["moving", "stopping", "stopped", "fault"]
FrameKind = Literal["safety", "random", "sweep", "reference"]
ArbiterRobotState = Literal["RUNNING", "STOPPING", "STOPPED"]
DeviceKind = Literal["sim", "replay", "hardware"]

# Why the arbiter stopped a robot: the strings on the wire (Incident.cause) ...
StopCauseName = Literal[
    "intrusion", "stale_detections", "no_safety_frames", "health_fault", "liveliness",
    "curtain_stale", "uncovered", "curtain_flagged", "decode_error", "joints", "unguarded",
    "simulated_device", "arbiter_stalled", "arbiter_restart",
]


class StopCause(StrEnum):
    """... and the same vocabulary in code: each member's value is its wire string, so it
    compares equal to it (``StopCause.INTRUSION == "intrusion"``) wherever a reader has the string."""

    INTRUSION = "intrusion"  # hits within a robot's protective distance for the debounce window
    STALE_DETECTIONS = "stale_detections"  # no Detection from a guarding sensor within its deadline
    NO_SAFETY_FRAMES = "no_safety_frames"  # Detections arrive, but no safety frame within its deadline
    HEALTH_FAULT = "health_fault"  # a Health fault, laser or galvo not ok, or a Detection saying unhealthy
    LIVELINESS = "liveliness"  # a guarding sensor's driver or planner liveliness token is gone
    CURTAIN_STALE = "curtain_stale"  # the safety frame imaged no curtain, or one too old
    UNCOVERED = "uncovered"  # the safety frame did not cover the robot
    CURTAIN_FLAGGED = "curtain_flagged"  # the planner flagged the robot: it has no curtain
    DECODE_ERROR = "decode_error"  # an undecodable message on one of the robot's safety keys
    JOINTS = "joints"  # no, stale or invalid joints
    UNGUARDED = "unguarded"  # no sensor of the cell guards the robot
    SIMULATED_DEVICE = "simulated_device"  # a guarding sensor's frames come from a simulated device in a real cell
    ARBITER_STALLED = "arbiter_stalled"  # the arbiter itself did not run for longer than the permit timeout + stopping time: the robot came to rest
    ARBITER_RESTART = "arbiter_restart"  # the previous arbiter run ended without a clean exit while the robot was permitted


if {c.value for c in StopCause} != set(get_args(StopCauseName)):
    raise TypeError("StopCause and StopCauseName must hold the same strings")


class JointState(Message):
    """A robot's joint positions and velocities, as its controller reports them."""

    SCHEMA: ClassVar[str] = "plcsafe/JointState@1"
    robot: str
    names: list[str]
    position: Array("<f8", (None,)) = Field(description="joint positions, rad")
    velocity: Array("<f8", (None,)) = Field(description="joint velocities, rad/s")

    @model_validator(mode="after")
    def _same_length(self) -> "JointState":
        n = len(self.names)
        if self.position.shape[0] != n:
            raise _ArrayError(ArrayShapeError, f"position has {self.position.shape[0]} values for {n} names", "position")
        if self.velocity.shape[0] != n:
            raise _ArrayError(ArrayShapeError, f"velocity has {self.velocity.shape[0]} values for {n} names", "velocity")
        return self


class RobotStatus(Message):
    """A robot's motion state, on change and at 10 Hz."""

    SCHEMA: ClassVar[str] = "plcsafe/RobotStatus@1"
    robot: str
    mode: RobotMode
    speed_mps: float = Field(ge=0, description="speed of the fastest point of the arm, m/s")


class Permit(Message):
    """Permission to move. The robot side moves only while it holds one with allowed=true
    and valid_until_ns in the future: loss of signal is a stop."""

    SCHEMA: ClassVar[str] = "plcsafe/Permit@2"
    SEQ_STEP_ONE: ClassVar[bool] = False  # seq = max(last + 1, now_ns): common.signing.next_seq
    robot: str
    allowed: bool
    reason: str = Field(description="why (not) running, for people; not signed: never act on it")
    valid_until_ns: int = Field(ge=0, description="wall clock after which this permit is void, ns")
    key_id: str = Field(pattern=r"^[0-9a-f]{16}$", description="id of the arbiter key that signed it (common.signing)")
    signature: bytes = Field(min_length=64, max_length=64, description="Ed25519 over cell, robot, allowed, valid_until_ns, seq, key_id (docs/security.md)")


class SafetyCurtain(Message):
    """One control point per camera column: the range along the column's ray in the sensor
    x-z plane (NaN = no control point, laser off) and the robot that owns the column."""

    SCHEMA: ClassVar[str] = "plcsafe/SafetyCurtain@1"
    sensor: str
    ranges_m: Array("<f4", (None,), finite=False) = Field(description="range per column, m; NaN = laser off")
    owners: Array("<i2", (None,)) = Field(description="index into robots per column, -1 = none")
    robots: list[str]
    joint_stamps_ns: list[int] = Field(description="stamp of the joint message used, per robot")
    margin_m: float = Field(ge=0, description="protective margin the hulls were grown by, m")
    plan_ns: int = Field(ge=0, description="time spent planning this curtain, ns")
    feasible: bool = Field(description="the galvo can follow this curtain as planned")
    target_capture_ns: int = Field(0, ge=0, description="capture time the robots' poses were predicted for, ns")
    flagged_robots: list[str] = Field(default_factory=list, description="robots with stale/invalid joints: no curtain, stop")
    shells: list[int] = Field(default_factory=list, description="per robot: -1 = its protective curtain, k >= 0 = shell k of its zone check (safety.zone_check_shells) while it is held; empty = a planner that does no zone check")

    @model_validator(mode="after")
    def _consistent(self) -> "SafetyCurtain":
        if self.owners.shape != self.ranges_m.shape:
            raise _ArrayError(ArrayShapeError, f"owners {list(self.owners.shape)} vs ranges_m {list(self.ranges_m.shape)}", "owners")
        if len(self.joint_stamps_ns) != len(self.robots):
            raise _ArrayError(FieldTypeError, "joint_stamps_ns must have one stamp per robot", "joint_stamps_ns")
        if self.shells and (len(self.shells) != len(self.robots) or min(self.shells) < -1):
            raise _ArrayError(FieldTypeError, "shells must be empty or one index >= -1 per robot", "shells")
        if self.owners.size and (self.owners.max() >= len(self.robots) or self.owners.min() < -1):
            raise _ArrayError(FieldTypeError, "owners index outside robots", "owners")
        return self


class Detection(Message):
    """The result of one imaged frame: hits in world with their column owners. Published on
    every safety frame, empty or not: it is also the sensor's heartbeat."""

    SCHEMA: ClassVar[str] = "plcsafe/Detection@2"
    sensor: str
    device: DeviceKind = Field(description="kind of device that imaged the frame")
    frame_seq: int = Field(ge=0)
    curtain_seq: int = Field(ge=-1, description="seq of the SafetyCurtain imaged, -1 = none")
    capture_ns: int = Field(ge=0, description="mid-exposure time of the frame, ns")
    kind: FrameKind
    points_world: Array("<f4", (None, 3)) = Field(description="hit points in world, m")
    intensities: Array("<f4", (None,)) = Field(description="hit intensities, 0..1")
    owners: Array("<i2", (None,)) = Field(description="per hit, index into robots of its column owner, -1 none")
    robots: list[str]
    curtain_age_ns: int = Field(ge=0, description="capture time minus the curtain's stamp, ns")
    healthy: bool
    galvo_clamped: bool = Field(False, description="the galvo could not follow the curtain exactly")
    uncovered_robots: list[str] = Field(default_factory=list, description="robots this frame did not guard")
    shells: list[int] = Field(default_factory=list, description="the imaged curtain's shells (SafetyCurtain.shells), per robot")
    missed: Optional[str] = Field(None, description="why the slot was not imaged (no curtain in time, the camera dropped it); the frame vouches for nothing")

    @model_validator(mode="after")
    def _consistent(self) -> "Detection":
        k = self.points_world.shape[0]
        if self.intensities.shape[0] != k or self.owners.shape[0] != k:
            raise _ArrayError(ArrayShapeError, f"points_world has {k} rows; intensities and owners must match", "intensities" if self.intensities.shape[0] != k else "owners")
        if self.owners.size and (self.owners.max() >= len(self.robots) or self.owners.min() < -1):
            raise _ArrayError(FieldTypeError, "owners index outside robots", "owners")
        if self.shells and (len(self.shells) != len(self.robots) or min(self.shells) < -1):
            raise _ArrayError(FieldTypeError, "shells must be empty or one index >= -1 per robot", "shells")
        return self


class Health(Message):
    """A sensor's self-check: laser, galvo, the last reference-sheet check."""

    SCHEMA: ClassVar[str] = "plcsafe/Health@2"
    sensor: str
    device: DeviceKind = Field(description="kind of device that checked itself")
    laser_on: bool
    laser_ok: bool
    galvo_ok: bool
    last_reference_ns: int = Field(ge=0)
    fault: Optional[str]
    reference_intensity: float = Field(0.0, ge=0, description="mean return from the reference sheet")
    pose_offset_m: float = Field(0.0, ge=0, description="how far the pose the driver adopted (SensorPoseEstimate) moves the sensor from the cell file's, m")
    pose_offset_deg: float = Field(0.0, ge=0, description="... and turns it, degrees")


class Frame(Message):
    """An imaged frame for the reconstructor and viewers: sparse pixels above the noise
    floor with their range, or a decimated full image."""

    SCHEMA: ClassVar[str] = "plcsafe/Frame@1"
    MAX_BYTES: ClassVar[int] = 32 * 1024 * 1024
    sensor: str
    frame_seq: int = Field(ge=0)
    capture_ns: int = Field(ge=0)
    kind: FrameKind
    rows: int = Field(gt=0, description="image rows of the full frame")
    cols: int = Field(gt=0, description="image columns of the full frame")
    ranges_m: Array("<f4", (None,), finite=False) = Field(description="curtain range per column as imaged, m")
    pixel_rows: Array("<u2", (None,)) = Field(description="row of each pixel above the noise floor")
    pixel_cols: Array("<u2", (None,))
    pixel_intensities: Array("<f4", (None,))
    sweep_id: int = Field(-1, ge=-1, description="sweep this frame belongs to, -1 = none")
    sweep_index: int = Field(-1, ge=-1, description="index of the frame in its sweep")
    sweep_size: int = Field(0, ge=0, description="frames in a complete sweep")
    image: Optional[Array("<f4", (None, None))] = Field(None, description="decimated full image, if sent")
    decimation: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _consistent(self) -> "Frame":
        k = self.pixel_rows.shape[0]
        if self.pixel_cols.shape[0] != k or self.pixel_intensities.shape[0] != k:
            raise _ArrayError(ArrayShapeError, "pixel_rows, pixel_cols and pixel_intensities must have one length", "pixel_cols" if self.pixel_cols.shape[0] != k else "pixel_intensities")
        if self.ranges_m.shape[0] != self.cols:
            raise _ArrayError(ArrayShapeError, f"ranges_m has {self.ranges_m.shape[0]} values for {self.cols} columns", "ranges_m")
        return self


class RawFrame(Message):
    """Every frame as the device imaged it, for recordings and the replay device: every pixel
    above the noise floor (the only ones detection looks at), the ranges commanded and imaged,
    and the reference columns in full on reference frames (the eye-safety check averages them,
    noise included). Published only when the driver runs with ``--publish-raw``."""

    SCHEMA: ClassVar[str] = "plcsafe/RawFrame@1"
    MAX_BYTES: ClassVar[int] = 32 * 1024 * 1024
    sensor: str
    frame_seq: int = Field(ge=0)
    kind: FrameKind
    start_ns: int = Field(ge=0, description="exposure start of column 0, ns")
    capture_ns: int = Field(ge=0, description="mid-exposure time, ns")
    column_time_s: float = Field(gt=0, description="rolling-shutter time per column, s")
    rows: int = Field(gt=0, description="image rows of the device")
    cols: int = Field(gt=0, description="image columns of the device")
    commanded_ranges_m: Array("<f8", (None,), finite=False) = Field(description="range per column the driver asked for, m; NaN = laser off")
    imaged_ranges_m: Array("<f8", (None,), finite=False) = Field(description="range per column where the sheet was, m; NaN = none")
    clamped: bool = Field(description="the galvo could not follow the command")
    laser_on: bool
    laser_power: float = Field(ge=0, le=1)
    threshold: float = Field(ge=0, description="the pixels sent are those above this (the noise floor)")
    pixel_rows: Array("<u2", (None,))
    pixel_cols: Array("<u2", (None,))
    pixel_intensities: Array("<f4", (None,))
    reference_columns: list[int] = Field(min_length=2, max_length=2, description="[start, stop) of the reference columns")
    reference_strip: Optional[Array("<f4", (None, None))] = Field(None, description="reference frames: the full (rows, stop - start) intensity of the reference columns")
    sweep_id: int = Field(-1, ge=-1)
    sweep_index: int = Field(-1, ge=-1)
    sweep_size: int = Field(0, ge=0)
    missed: Optional[str] = Field(None, description="why the device did not image the slot (then no pixels)")
    galvo_ok: bool = Field(True, description="the device's galvo driver reported no fault")
    interlock: Optional[str] = Field(None, description="why the device's eye-safety interlock switched the laser off, if it did")

    @model_validator(mode="after")
    def _consistent(self) -> "RawFrame":
        k = self.pixel_rows.shape[0]
        if self.pixel_cols.shape[0] != k or self.pixel_intensities.shape[0] != k:
            raise _ArrayError(ArrayShapeError, "pixel_rows, pixel_cols and pixel_intensities must have one length", "pixel_cols" if self.pixel_cols.shape[0] != k else "pixel_intensities")
        for name in ("commanded_ranges_m", "imaged_ranges_m"):
            if getattr(self, name).shape[0] != self.cols:
                raise _ArrayError(ArrayShapeError, f"{name} has {getattr(self, name).shape[0]} values for {self.cols} columns", name)
        if k and (int(self.pixel_rows.max()) >= self.rows or int(self.pixel_cols.max()) >= self.cols):
            raise _ArrayError(ArrayShapeError, f"a pixel lies outside the {self.rows} x {self.cols} image", "pixel_rows")
        a, b = self.reference_columns
        if not 0 <= a < b <= self.cols:
            raise _ArrayError(FieldTypeError, f"reference columns [{a}, {b}) outside [0, {self.cols})", "reference_columns")
        if self.reference_strip is not None and self.reference_strip.shape != (self.rows, b - a):
            raise _ArrayError(ArrayShapeError, f"reference_strip {list(self.reference_strip.shape)} vs [{self.rows}, {b - a}]", "reference_strip")
        return self


class Cloud(Message):
    """A point cloud in world: one sensor's sweep, or the registered map."""

    SCHEMA: ClassVar[str] = "plcsafe/Cloud@1"
    MAX_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES
    source: str = Field(description="sensor id, or 'map' for the merged map")
    points_world: Array("<f4", (None, 3))
    intensities: Array("<f4", (None,))
    world_from_sensor: Optional[Array("<f8", (4, 4))] = None
    fitness: float = Field(0.0, ge=0)
    rmse_m: float = Field(0.0, ge=0)
    sweep_id: int = Field(-1, ge=-1)

    @model_validator(mode="after")
    def _consistent(self) -> "Cloud":
        if self.intensities.shape[0] != self.points_world.shape[0]:
            raise _ArrayError(ArrayShapeError, "one intensity per point", "intensities")
        return self


class StaticMap(Message):
    """Voxel occupancy of the static scene, used by the drivers to discount returns it explains."""

    SCHEMA: ClassVar[str] = "plcsafe/StaticMap@1"
    MAX_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES
    voxel_m: float = Field(gt=0)
    occupied_world: Array("<f4", (None, 3)) = Field(description="centres of occupied voxels in world, m")
    source_sweeps: list[int] = Field(default_factory=list)


class SensorPoseEstimate(Message):
    """The reconstructor's refined pose of one sensor: its registration to the static model and
    to the sensors whose sweeps overlap its own, combined. Drivers and planners adopt it only
    within the cell's bound (``safety.pose_adopt_max_m`` / ``_deg``) of the cell file's pose;
    beyond it the driver reports a health fault."""

    SCHEMA: ClassVar[str] = "plcsafe/SensorPoseEstimate@1"
    sensor: str
    sweep_id: int = Field(ge=-1, description="the sensor's sweep that produced this estimate")
    world_from_sensor: Array("<f8", (4, 4)) = Field(description="refined pose")
    calibrated_world_from_sensor: Array("<f8", (4, 4)) = Field(description="the cell file's pose the refinement is relative to")
    translation_m: float = Field(ge=0, description="how far the refinement moves the sensor's origin from the calibrated pose, m")
    rotation_deg: float = Field(ge=0, description="rotation angle of the refinement, degrees")
    fitness: float = Field(ge=0, le=1, description="share of the sweep's points with a model correspondence at the refined pose")
    rmse_m: float = Field(ge=0, description="point-to-plane inlier RMSE against the static model, m")
    constraints: list[str] = Field(description="what the estimate rests on: 'model' and/or 'pair:<other sensor>'")
    constraint_fitness: list[float] = Field(description="fitness of each constraint's registration")

    @model_validator(mode="after")
    def _consistent(self) -> "SensorPoseEstimate":
        if len(self.constraint_fitness) != len(self.constraints):
            raise _ArrayError(FieldTypeError, "one fitness per constraint", "constraint_fitness")
        return self


class ArbiterState(Message):
    """Per-robot state of the stop arbiter."""

    SCHEMA: ClassVar[str] = "plcsafe/ArbiterState@1"
    robots: list[str]
    states: list[ArbiterRobotState]
    causes: list[str] = Field(description="why each robot is not running ('' when running)")

    @model_validator(mode="after")
    def _consistent(self) -> "ArbiterState":
        if not (len(self.robots) == len(self.states) == len(self.causes)):
            raise _ArrayError(FieldTypeError, "robots, states and causes must have one length", "states")
        return self


class Incident(Message):
    """One stop, with its timeline. Times are wall clock, ns; 0 = not (yet) known."""

    SCHEMA: ClassVar[str] = "plcsafe/Incident@2"
    incident_id: str
    robot: str
    cause: StopCauseName = Field(description="the cause that tripped the stop (common.messages.StopCause)")
    sensor: str
    first_hit_capture_ns: int = Field(ge=0)
    detection_ns: int = Field(ge=0)
    permit_withdrawn_ns: int = Field(ge=0)
    robot_stopped_ns: int = Field(ge=0)
    hit_points_world: Array("<f4", (None, 3))
    detail: str = ""


class ResetRequest(Message):
    """An operator's request to resume a robot under manual-reset policy."""

    SCHEMA: ClassVar[str] = "plcsafe/ResetRequest@2"
    SEQ_STEP_ONE: ClassVar[bool] = False  # seq = the stamp
    robot: str
    operator: str = Field(min_length=1)
    key_id: str = Field(pattern=r"^[0-9a-f]{16}$", description="id of the operator's key that signed it")
    signature: bytes = Field(min_length=64, max_length=64, description="Ed25519 over cell, robot, operator, stamp_ns, seq, key_id (docs/security.md)")


class ResetReply(Message):
    """The arbiter's answer to a ResetRequest."""

    SCHEMA: ClassVar[str] = "plcsafe/ResetReply@1"
    robot: str
    operator: str
    accepted: bool
    reason: str


# What free flight means in a Shape: gravity alone, world frame (z up), m/s^2.
GRAVITY_MPS2 = (0.0, 0.0, -9.81)


class Shape(BaseModel):
    """A primitive of the simulated world (ground truth). A body in free flight (a thrown
    object) also carries its velocity and how long it stays in free flight, so that a receiver
    can move it exactly to a later instant (p + v t + g t^2 / 2) when the next snapshot is late."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False)

    owner: str = Field(description="actor or robot id, or 'static'")
    kind: Literal["box", "sphere", "capsule", "cylinder"]
    world_from_shape: Array("<f8", (4, 4))
    size_m: list[float] = Field(min_length=3, max_length=3, description="box: extents; sphere: (r,0,0); capsule/cylinder: (r, length, 0) along local z")
    reflectance: float = Field(ge=0, le=1, description="NIR reflectance 0..1")
    velocity_mps: Optional[list[float]] = Field(
        None, min_length=3, max_length=3,
        description="velocity of the shape's origin, world frame, m/s, for a body in free flight (None: not given)")
    free_flight_s: float = Field(
        0.0, ge=0,
        description="how much longer the body flies under gravity alone (GRAVITY_MPS2) from this instant, s (0: not in free flight)")


class WorldState(Message):
    """Ground truth of the simulated cell for the simulated devices and benchmarks."""

    SCHEMA: ClassVar[str] = "plcsafe/WorldState@1"
    MAX_BYTES: ClassVar[int] = 8 * 1024 * 1024
    sim_time_ns: int = Field(ge=0)
    robots: list[str]
    positions: list[Array("<f8", (None,))] = Field(description="joint positions per robot, rad")
    shapes: list[Shape] = Field(description="actor shapes (robots are given by their joints)")


class IntrusionEvent(Message):
    """Ground truth: the instant an actor first entered a robot's protective zone."""

    SCHEMA: ClassVar[str] = "plcsafe/IntrusionEvent@1"
    actor: str
    robot: str
    intrusion_ns: int = Field(ge=0)
    point_world: list[float] = Field(min_length=3, max_length=3, description="where the actor entered, m")


REGISTRY: dict[str, type[Message]] = {
    cls.SCHEMA: cls
    for cls in (
        JointState, RobotStatus, Permit, SafetyCurtain, Detection, Health, Frame, RawFrame, Cloud,
        StaticMap, SensorPoseEstimate, ArbiterState, Incident, ResetRequest, ResetReply, WorldState, IntrusionEvent,
    )
}

# Messages decoded on a fast path: their arrays checked by _fast_array instead of through
# pydantic's wrap validators (the Detection is on the arbiter's stop path; the property tests
# in tests/test_decode_fast.py hold the two paths to the same messages and the same errors).
_FAST_DECODE: dict[type[Message], tuple[tuple[str, _ArraySpec], ...]] = {Detection: _array_fields(Detection)}


# --------------------------------------------------------------------------- codec


def encode(msg: Message) -> bytes:
    """Serialise a message to its msgpack wire form (schema first)."""
    body = msg.model_dump(mode="python")
    return msgpack.packb({"schema": msg.SCHEMA, **body}, use_bin_type=True)


def _field_path(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc) if loc else "<payload>"


def decode(data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_PAYLOAD_BYTES, fast: bool = True) -> Message:
    """Parse a wire payload into its message. Raises only DecodeError subclasses, each
    naming the field at fault; never returns a partially valid message.

    A Detection's arrays are checked on a fast path first (same result, same errors: anything
    unusual goes the generic way); ``fast=False`` takes the generic path only (the reference
    the tests and ``plcsafe bench decode`` compare with)."""
    if len(data) > max_bytes:
        raise PayloadTooLarge("<payload>", f"{len(data)} bytes > limit {max_bytes}")
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises many unrelated types; all mean "malformed"
        raise MalformedPayload("<payload>", f"not msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(raw, dict):
        raise MalformedPayload("<payload>", f"expected a map, got {type(raw).__name__}")
    schema = raw.pop("schema", None)
    if not isinstance(schema, str):
        raise MalformedPayload("schema", "missing or not a string")
    cls = REGISTRY.get(schema)
    if cls is None:
        raise UnknownSchema("schema", f"unknown schema {schema!r}")
    if len(data) > cls.MAX_BYTES:
        raise PayloadTooLarge("<payload>", f"{len(data)} bytes > {schema} limit {cls.MAX_BYTES}")
    arrays = _FAST_DECODE.get(cls) if fast else None
    if arrays is not None:
        msg = _decode_fast(cls, arrays, raw)
        if msg is not None:
            return msg
    return _decode_generic(cls, raw)


def _decode_generic(cls: type[Message], raw: dict[str, Any]) -> Message:
    """Validate a payload's fields through the model (every check, every typed error)."""
    try:
        return cls.model_validate(raw, strict=True)
    except ValidationError as exc:
        raise _translate(exc) from None
    except _ArrayError as exc:  # raised by a model_validator outside pydantic's wrapping
        raise exc.error_cls(exc.field or "<payload>", exc.reason) from None
    except Exception as exc:  # defensive: nothing but DecodeError may escape
        raise FieldTypeError("<payload>", f"{type(exc).__name__}: {exc}") from None


def _decode_fast(cls: type[Message], arrays: tuple[tuple[str, _ArraySpec], ...], raw: dict[str, Any]) -> Message | None:
    """The message when its arrays pass :func:`_fast_array` and the rest validates; None for
    anything else, so that the generic path names the error exactly as it always has."""
    checked = dict(raw)
    for name, spec in arrays:
        arr = _fast_array(spec, raw.get(name))
        if arr is None:
            return None
        checked[name] = arr
    try:
        return cls.model_validate(checked, strict=True, context=_FAST_CHECKED)
    except Exception:  # ValidationError or _ArrayError: the generic path gives the typed error
        return None


def _translate(exc: ValidationError) -> DecodeError:
    err = exc.errors(include_url=False)[0]
    field = _field_path(tuple(err.get("loc", ())))
    original = (err.get("ctx") or {}).get("error")
    if isinstance(original, _ArrayError):
        return original.error_cls(original.field or field, original.reason)
    kind = err.get("type", "")
    if kind == "finite_number":
        return NonFiniteError(field, "NaN or inf not allowed")
    return FieldTypeError(field, f"{err.get('msg', kind)} (got {_short(err.get('input'))})")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# --------------------------------------------------------------------------- JSON Schema


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of a message's wire form (a recording's schema record): arrays as their
    ``{dtype, shape, data}`` map, with the field's dtype and shape pattern under ``x-array``."""
    from pydantic.json_schema import GenerateJsonSchema

    class _Wire(GenerateJsonSchema):
        def is_instance_schema(self, schema: Any) -> dict[str, Any]:  # the ndarray fields
            return {"type": "object", "required": ["dtype", "shape", "data"], "properties": {
                "dtype": {"type": "string"}, "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                "data": {"type": "string", "contentEncoding": "binary", "description": "msgpack bin"}}}

    out = cls.model_json_schema(schema_generator=_Wire, mode="validation")
    out["properties"] = {"schema": {"const": cls.SCHEMA}, **out.get("properties", {})}
    out["required"] = ["schema", *out.get("required", [])]
    out["$id"] = cls.SCHEMA
    return out


# --------------------------------------------------------------------------- JSON view


def to_jsonable(msg: Message, *, max_array: int = 64) -> dict[str, Any]:
    """A JSON-friendly view of a message: arrays as lists, large arrays summarised by
    shape, dtype, min and max (for ``plcsafe echo`` and the zenoh CLI decoder)."""

    def conv(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            if value.size <= max_array:
                return [None if isinstance(v, float) and not math.isfinite(v) else v for v in value.ravel().tolist()] if value.ndim == 1 else _nested(value)
            finite = value[np.isfinite(value)] if value.dtype.kind == "f" else value
            return {
                "shape": list(value.shape),
                "dtype": value.dtype.str,
                "min": float(finite.min()) if finite.size else None,
                "max": float(finite.max()) if finite.size else None,
            }
        if isinstance(value, BaseModel):
            return {k: conv(getattr(value, k)) for k in type(value).model_fields}
        if isinstance(value, (list, tuple)):
            return [conv(v) for v in value]
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, bytes):
            return value.hex()
        return value

    out: dict[str, Any] = {"schema": msg.SCHEMA}
    out.update({k: conv(getattr(msg, k)) for k in type(msg).model_fields})
    return out


def _nested(arr: np.ndarray) -> Any:
    out = arr.tolist()

    def clean(v: Any) -> Any:
        if isinstance(v, list):
            return [clean(x) for x in v]
        return None if isinstance(v, float) and not math.isfinite(v) else v

    return clean(out)
