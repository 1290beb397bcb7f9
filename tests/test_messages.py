"""The wire codec: every message type round-trips; each class of bad input raises its typed
error naming the field, and nothing else ever escapes ``decode``."""

from __future__ import annotations

import math
from typing import get_args

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import messages as m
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

ids = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=12)
ns = st.integers(0, 2**62)
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
pos = st.floats(0, 1e6, allow_nan=False, allow_infinity=False)
key_ids = st.text(alphabet="0123456789abcdef", min_size=16, max_size=16)
devices = st.sampled_from(["sim", "replay", "hardware"])


def arr(draw, dtype, shape, *, nan=False):
    dt = np.dtype(dtype)
    if dt.kind == "f":
        elems = st.floats(-1e6, 1e6, allow_infinity=False, width=8 * dt.itemsize)
        if nan:
            elems = st.one_of(elems, st.just(math.nan))
    elif dt.kind == "u":
        elems = st.integers(0, np.iinfo(dt).max)
    else:
        elems = st.integers(np.iinfo(dt).min, np.iinfo(dt).max)
    n = int(np.prod(shape))
    return np.array(draw(st.lists(elems, min_size=n, max_size=n)), dtype=dt).reshape(shape)


def owners(draw, n, n_robots):
    return np.array(draw(st.lists(st.integers(-1, n_robots - 1), min_size=n, max_size=n)), dtype="<i2")


@st.composite
def messages(draw, cls):
    base = {"stamp_ns": draw(ns), "seq": draw(st.integers(0, 2**40))}
    k, w = draw(st.integers(0, 6)), draw(st.integers(1, 8))
    robots = draw(st.lists(ids, min_size=1, max_size=3))
    if cls is m.JointState:
        n = draw(st.integers(0, 7))
        kw = dict(robot=draw(ids), names=draw(st.lists(ids, min_size=n, max_size=n)),
                  position=arr(draw, "<f8", (n,)), velocity=arr(draw, "<f8", (n,)))
    elif cls is m.RobotStatus:
        kw = dict(robot=draw(ids), mode=draw(st.sampled_from(["moving", "stopping", "stopped", "fault"])), speed_mps=draw(pos))
    elif cls is m.Permit:
        kw = dict(robot=draw(ids), allowed=draw(st.booleans()), reason=draw(st.text(max_size=20)), valid_until_ns=draw(ns),
                  key_id=draw(key_ids), signature=draw(st.binary(min_size=64, max_size=64)))
    elif cls is m.SafetyCurtain:
        kw = dict(sensor=draw(ids), ranges_m=arr(draw, "<f4", (w,), nan=True), owners=owners(draw, w, len(robots)),
                  robots=robots, joint_stamps_ns=[draw(ns) for _ in robots], margin_m=draw(pos),
                  plan_ns=draw(ns), feasible=draw(st.booleans()), target_capture_ns=draw(ns),
                  flagged_robots=draw(st.lists(st.sampled_from(robots), max_size=2)))
    elif cls is m.Detection:
        kw = dict(sensor=draw(ids), device=draw(devices), frame_seq=draw(ns), curtain_seq=draw(st.integers(-1, 2**40)), capture_ns=draw(ns),
                  kind=draw(st.sampled_from(["safety", "random", "sweep", "reference"])),
                  points_world=arr(draw, "<f4", (k, 3)), intensities=arr(draw, "<f4", (k,)),
                  owners=owners(draw, k, len(robots)), robots=robots, curtain_age_ns=draw(ns),
                  healthy=draw(st.booleans()), galvo_clamped=draw(st.booleans()))
    elif cls is m.Health:
        kw = dict(sensor=draw(ids), device=draw(devices), laser_on=draw(st.booleans()), laser_ok=draw(st.booleans()), galvo_ok=draw(st.booleans()),
                  last_reference_ns=draw(ns), fault=draw(st.one_of(st.none(), st.text(max_size=30))), reference_intensity=draw(pos),
                  pose_offset_m=draw(pos), pose_offset_deg=draw(pos))
    elif cls is m.Frame:
        kw = dict(sensor=draw(ids), frame_seq=draw(ns), capture_ns=draw(ns), kind="sweep", rows=draw(st.integers(1, 9)), cols=w,
                  ranges_m=arr(draw, "<f4", (w,), nan=True), pixel_rows=arr(draw, "<u2", (k,)), pixel_cols=arr(draw, "<u2", (k,)),
                  pixel_intensities=arr(draw, "<f4", (k,)), sweep_id=draw(st.integers(-1, 99)), sweep_index=draw(st.integers(-1, 99)),
                  sweep_size=draw(st.integers(0, 99)), image=draw(st.one_of(st.none(), st.just(np.zeros((2, 3), "<f4")))))
    elif cls is m.RawFrame:
        rows, kind = draw(st.integers(1, 9)), draw(st.sampled_from(["safety", "random", "sweep", "reference"]))
        a = draw(st.integers(0, w - 1))
        b = draw(st.integers(a + 1, w))
        kw = dict(sensor=draw(ids), frame_seq=draw(ns), kind=kind, start_ns=draw(ns), capture_ns=draw(ns),
                  column_time_s=draw(st.floats(1e-6, 1e-3)), rows=rows, cols=w,
                  commanded_ranges_m=arr(draw, "<f8", (w,), nan=True), imaged_ranges_m=arr(draw, "<f8", (w,), nan=True),
                  clamped=draw(st.booleans()), laser_on=draw(st.booleans()), laser_power=draw(st.floats(0, 1)),
                  threshold=draw(st.floats(0, 1)), pixel_rows=np.array(draw(st.lists(st.integers(0, rows - 1), min_size=k, max_size=k)), "<u2"),
                  pixel_cols=np.array(draw(st.lists(st.integers(0, w - 1), min_size=k, max_size=k)), "<u2"),
                  pixel_intensities=arr(draw, "<f4", (k,)), reference_columns=[a, b],
                  reference_strip=draw(st.one_of(st.none(), st.just(np.zeros((rows, b - a), "<f4")))))
    elif cls is m.Cloud:
        kw = dict(source=draw(ids), points_world=arr(draw, "<f4", (k, 3)), intensities=arr(draw, "<f4", (k,)),
                  world_from_sensor=draw(st.one_of(st.none(), st.just(np.eye(4)))), fitness=draw(pos), rmse_m=draw(pos))
    elif cls is m.StaticMap:
        kw = dict(voxel_m=draw(st.floats(0.001, 1.0)), occupied_world=arr(draw, "<f4", (k, 3)), source_sweeps=draw(st.lists(st.integers(0, 99), max_size=3)))
    elif cls is m.SensorPoseEstimate:
        cons = draw(st.lists(st.sampled_from(["model", "pair:a", "pair:b"]), max_size=3))
        kw = dict(sensor=draw(ids), sweep_id=draw(st.integers(-1, 99)), world_from_sensor=arr(draw, "<f8", (4, 4)),
                  calibrated_world_from_sensor=np.eye(4), translation_m=draw(pos), rotation_deg=draw(pos),
                  fitness=draw(st.floats(0, 1)), rmse_m=draw(pos), constraints=cons, constraint_fitness=[draw(st.floats(0, 1)) for _ in cons])
    elif cls is m.ArbiterState:
        kw = dict(robots=robots, states=[draw(st.sampled_from(["RUNNING", "STOPPING", "STOPPED"])) for _ in robots],
                  causes=[draw(st.text(max_size=10)) for _ in robots])
    elif cls is m.Incident:
        kw = dict(incident_id=draw(ids), robot=draw(ids), cause="intrusion", sensor=draw(ids), first_hit_capture_ns=draw(ns),
                  detection_ns=draw(ns), permit_withdrawn_ns=draw(ns), robot_stopped_ns=draw(ns), hit_points_world=arr(draw, "<f4", (k, 3)))
    elif cls is m.ResetRequest:
        kw = dict(robot=draw(ids), operator=draw(ids), key_id=draw(key_ids), signature=draw(st.binary(min_size=64, max_size=64)))
    elif cls is m.ResetReply:
        kw = dict(robot=draw(ids), operator=draw(ids), accepted=draw(st.booleans()), reason=draw(st.text(max_size=20)))
    elif cls is m.WorldState:
        shapes = [m.Shape(owner=draw(ids), kind=draw(st.sampled_from(["box", "sphere", "capsule", "cylinder"])),
                          world_from_shape=np.eye(4), size_m=[draw(pos) for _ in range(3)], reflectance=draw(st.floats(0, 1)))
                  for _ in range(draw(st.integers(0, 3)))]
        kw = dict(sim_time_ns=draw(ns), robots=robots, positions=[arr(draw, "<f8", (6,)) for _ in robots], shapes=shapes)
    elif cls is m.IntrusionEvent:
        kw = dict(actor=draw(ids), robot=draw(ids), intrusion_ns=draw(ns), point_world=[draw(finite) for _ in range(3)])
    else:  # pragma: no cover - the registry test below catches a type without a strategy
        raise AssertionError(f"no strategy for {cls.__name__}")
    return cls(**base, **kw)


def same(a, b) -> bool:
    """Field-by-field equality with arrays compared bitwise (NaN equals NaN)."""
    if type(a) is not type(b):
        return False
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif isinstance(x, list) and x and isinstance(x[0], (np.ndarray, m.Shape)):
            if len(x) != len(y) or not all(same(p, q) if isinstance(p, m.Shape) else p.tobytes() == q.tobytes() for p, q in zip(x, y)):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.parametrize("cls", list(m.REGISTRY.values()), ids=lambda c: c.__name__)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_round_trip(cls, data):
    msg = data.draw(messages(cls))
    back = m.decode(m.encode(msg))
    assert same(msg, back)
    assert m.encode(back) == m.encode(msg)


def _raw(msg) -> dict:
    return msgpack.unpackb(m.encode(msg), raw=False)


def _pack(raw: dict) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def _joints() -> m.JointState:
    return m.JointState(stamp_ns=1, seq=1, robot="gp4-a1", names=["a", "b"], position=[0.1, 0.2], velocity=[0.0, 0.0])


def _detection() -> m.Detection:
    return m.Detection(stamp_ns=1, seq=1, sensor="plc-blue", device="sim", frame_seq=3, curtain_seq=2, capture_ns=1, kind="safety",
                       points_world=np.zeros((2, 3)), intensities=[0.5, 0.6], owners=[0, -1], robots=["gp4-a1"],
                       curtain_age_ns=5, healthy=True)


def test_unknown_schema_names_schema():
    raw = _raw(_joints())
    raw["schema"] = "plcsafe/JointState@99"
    with pytest.raises(UnknownSchema) as e:
        m.decode(_pack(raw))
    assert e.value.field == "schema"


def test_wrong_field_type_names_field():
    raw = _raw(_joints())
    raw["robot"] = 7
    with pytest.raises(FieldTypeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "robot"


def test_an_incident_cause_is_one_of_the_stop_causes_on_the_wire():
    incident = m.Incident(stamp_ns=1, seq=0, incident_id="a-gp4-a1-1", robot="gp4-a1", cause=m.StopCause.HEALTH_FAULT, sensor="plc-blue",
                          first_hit_capture_ns=0, detection_ns=1, permit_withdrawn_ns=1, robot_stopped_ns=0,
                          hit_points_world=np.zeros((0, 3), np.float32))
    assert m.decode(m.encode(incident)).cause == "health_fault" == m.StopCause.HEALTH_FAULT
    assert [c.value for c in m.StopCause] == list(get_args(m.StopCauseName))
    for old in ("unhealthy", "Intrusion", ""):
        raw = _raw(incident)
        raw["cause"] = old
        with pytest.raises(FieldTypeError) as e:
            m.decode(_pack(raw))
        assert e.value.field == "cause"


def test_missing_and_extra_fields_name_them():
    raw = _raw(_joints())
    del raw["seq"]
    with pytest.raises(FieldTypeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "seq"
    raw = _raw(_joints())
    raw["bogus"] = 1
    with pytest.raises(FieldTypeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "bogus"


def test_wrong_array_dtype_names_field():
    raw = _raw(_joints())
    raw["position"] = {"dtype": "<f4", "shape": [2], "data": np.zeros(2, "<f4").tobytes()}
    with pytest.raises(ArrayDtypeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "position"


def test_wrong_array_shape_names_field():
    raw = _raw(_detection())
    raw["points_world"] = {"dtype": "<f4", "shape": [2, 2], "data": np.zeros((2, 2), "<f4").tobytes()}
    with pytest.raises(ArrayShapeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "points_world"


def test_array_data_length_mismatch_is_shape_error():
    raw = _raw(_joints())
    raw["position"]["data"] = raw["position"]["data"][:-8]
    with pytest.raises(ArrayShapeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "position"


def test_sibling_shape_disagreement_names_field():
    raw = _raw(_detection())
    raw["intensities"] = {"dtype": "<f4", "shape": [3], "data": np.zeros(3, "<f4").tobytes()}
    with pytest.raises(ArrayShapeError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "intensities"


def test_nan_in_array_names_field():
    raw = _raw(_joints())
    raw["velocity"] = {"dtype": "<f8", "shape": [2], "data": np.array([0.0, math.nan]).tobytes()}
    with pytest.raises(NonFiniteError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "velocity"


def test_inf_in_scalar_names_field():
    raw = _raw(m.RobotStatus(stamp_ns=1, seq=0, robot="r", mode="moving", speed_mps=0.5))
    raw["speed_mps"] = math.inf
    with pytest.raises(NonFiniteError) as e:
        m.decode(_pack(raw))
    assert e.value.field == "speed_mps"


def test_nan_allowed_where_it_means_laser_off():
    c = m.SafetyCurtain(stamp_ns=1, seq=0, sensor="s", ranges_m=[np.nan, 1.0], owners=[-1, 0], robots=["r"],
                        joint_stamps_ns=[1], margin_m=0.3, plan_ns=10, feasible=True)
    assert np.isnan(m.decode(m.encode(c)).ranges_m[0])


def test_oversized_payload_rejected_before_parsing():
    with pytest.raises(PayloadTooLarge) as e:
        m.decode(b"\x00" * 64, max_bytes=32)
    assert e.value.field == "<payload>"


def test_oversized_for_its_type():
    big = m.Detection(stamp_ns=1, seq=1, sensor="s", device="sim", frame_seq=0, curtain_seq=0, capture_ns=0, kind="safety",
                      points_world=np.zeros((200_000, 3)), intensities=np.zeros(200_000), owners=np.zeros(200_000, "<i2"),
                      robots=["r"], curtain_age_ns=0, healthy=True)
    with pytest.raises(PayloadTooLarge):
        m.decode(m.encode(big))


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb({"no": "schema"}), msgpack.packb({"schema": 3})])
def test_malformed_payloads(payload):
    with pytest.raises(MalformedPayload):
        m.decode(payload)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_decode_never_raises_anything_else(payload):
    try:
        m.decode(payload)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_corrupted_valid_payloads_raise_only_decode_errors(data):
    good = bytearray(m.encode(_detection()))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(good) - 1))
        good[i] = data.draw(st.integers(0, 255))
    try:
        m.decode(bytes(good))
    except DecodeError:
        pass


def test_messages_are_frozen_and_arrays_read_only():
    msg = _joints()
    with pytest.raises(Exception):
        msg.robot = "other"  # type: ignore[misc]
    with pytest.raises(ValueError):
        msg.position[0] = 3.0


def test_every_registered_type_has_a_versioned_schema():
    for schema, cls in m.REGISTRY.items():
        assert schema == cls.SCHEMA and schema.startswith("plcsafe/") and "@" in schema


def test_every_message_has_a_json_schema_of_its_wire_form():
    for schema, cls in m.REGISTRY.items():
        js = m.json_schema(cls)
        assert js["$id"] == schema and js["properties"]["schema"] == {"const": schema}
        assert set(cls.model_fields) <= set(js["properties"]) and "schema" in js["required"]
    det = m.json_schema(m.Detection)["properties"]["points_world"]
    assert det["x-array"] == {"dtype": "<f4", "shape": [None, 3], "finite": True}
    assert det["required"] == ["dtype", "shape", "data"]


def test_raw_frame_rejects_a_pixel_outside_its_image():
    kw = dict(stamp_ns=1, seq=1, sensor="s", frame_seq=1, kind="safety", start_ns=0, capture_ns=0, column_time_s=1e-5,
              rows=4, cols=3, commanded_ranges_m=np.ones(3), imaged_ranges_m=np.ones(3), clamped=False, laser_on=True,
              laser_power=1.0, threshold=0.05, pixel_rows=np.array([4], "<u2"), pixel_cols=np.array([0], "<u2"),
              pixel_intensities=np.array([0.5], "<f4"), reference_columns=[2, 3])
    with pytest.raises(ValueError):
        m.RawFrame(**kw)
    raw = _raw(m.RawFrame(**{**kw, "pixel_rows": np.array([3], "<u2")}))
    raw["pixel_cols"] = {"dtype": "<u2", "shape": [1], "data": np.array([3], "<u2").tobytes()}
    with pytest.raises(ArrayShapeError):
        m.decode(_pack(raw))


def test_json_view_summarises_large_arrays():
    det = m.Detection(stamp_ns=1, seq=1, sensor="s", device="sim", frame_seq=0, curtain_seq=0, capture_ns=0, kind="safety",
                      points_world=np.arange(300, dtype="<f4").reshape(100, 3), intensities=np.ones(100),
                      owners=np.zeros(100, "<i2"), robots=["r"], curtain_age_ns=0, healthy=True)
    view = m.to_jsonable(det)
    assert view["points_world"] == {"shape": [100, 3], "dtype": "<f4", "min": 0.0, "max": 299.0}
    small = m.to_jsonable(_joints())
    assert small["position"] == [0.1, 0.2] and small["schema"] == "plcsafe/JointState@1"
