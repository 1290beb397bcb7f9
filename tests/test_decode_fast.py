"""The Detection's fast decode path against the generic one: the same message for every payload
the generic path accepts, the same typed error (class, field, reason) for every one it rejects.

Payloads are valid Detections with random mutations: array maps with wrong dtypes, shapes, data
lengths, NaN/inf, extra or missing keys, non-map values; scalar fields of other types or out of
range; missing and extra fields; owners outside the robots; rows that disagree."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import messages as m
from common.errors import DecodeError

ARRAYS = dict(m._FAST_DECODE[m.Detection])
ids = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=8)
anything = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=6),
    st.binary(max_size=12), st.lists(st.integers(-2, 4), max_size=3), st.lists(ids, max_size=3),
    st.dictionaries(st.sampled_from(["dtype", "shape", "data", "x"]), st.integers(0, 3), max_size=4),
)


def float_values(draw, n, dtype):
    specials = st.sampled_from([math.nan, math.inf, -math.inf, 3.0e38, -0.0])
    plain = st.floats(-10, 10, width=32)
    elems = st.one_of(plain, plain, plain, specials) if draw(st.integers(0, 5)) == 0 else plain  # now and then a NaN/inf
    return np.array(draw(st.lists(elems, min_size=n, max_size=n)), dtype=dtype)


@st.composite
def detection_payloads(draw):
    k = draw(st.integers(0, 5))
    robots = draw(st.lists(ids, min_size=0, max_size=3))
    wide = draw(st.integers(0, 5)) == 0  # now and then an owner outside [-1, len(robots))
    owners = draw(st.lists(st.integers(-2 if wide else -1, len(robots) if wide else len(robots) - 1), min_size=k, max_size=k))
    raw = {
        "schema": m.Detection.SCHEMA, "stamp_ns": draw(st.integers(0, 2**62)), "seq": draw(st.integers(0, 2**40)),
        "sensor": draw(ids), "frame_seq": draw(st.integers(0, 99)), "curtain_seq": draw(st.integers(-1, 99)),
        "capture_ns": draw(st.integers(0, 2**62)), "kind": draw(st.sampled_from(["safety", "random", "sweep", "reference"])),
        "points_world": _wire(float_values(draw, 3 * k, "<f4").reshape(k, 3)),
        "intensities": _wire(float_values(draw, k, "<f4")),
        "owners": _wire(np.array(owners, dtype="<i2")),
        "robots": robots, "curtain_age_ns": draw(st.integers(0, 2**40)), "healthy": draw(st.booleans()),
    }
    if draw(st.booleans()):
        raw["galvo_clamped"] = draw(st.booleans())
    if draw(st.booleans()):
        raw["uncovered_robots"] = draw(st.lists(ids, max_size=2))
    for _ in range(draw(st.integers(0, 3))):
        mutate = draw(st.sampled_from(["array", "array", "array", "scalar", "delete", "extra"]))
        if mutate == "array":
            name = draw(st.sampled_from(sorted(ARRAYS)))
            raw[name] = _mutated_array(draw, raw.get(name))
        elif mutate == "scalar":
            raw[draw(st.sampled_from(sorted(set(raw) - {"schema"})))] = draw(anything)
        elif mutate == "delete":
            raw.pop(draw(st.sampled_from(sorted(set(raw) - {"schema"}))), None)
        else:
            raw[draw(st.sampled_from(["bogus", "extra_field"]))] = draw(anything)
    return raw


def _wire(arr: np.ndarray) -> dict:
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def _mutated_array(draw, wire):
    if not (isinstance(wire, dict) and {"dtype", "shape", "data"} <= set(wire)):
        return draw(anything)  # mutated before: replace it
    wire = dict(wire)
    what = draw(st.sampled_from(["dtype", "shape", "data", "key", "value", "nonfinite"]))
    if what == "dtype":
        wire["dtype"] = draw(st.sampled_from(["<f4", "<f8", ">f4", "=f4", "<i2", ">i2", "<i4", "|u1", "f4", 4, None]))
    elif what == "shape":
        shape = list(wire["shape"]) if isinstance(wire["shape"], (list, tuple)) else []  # a replaced map's shape may be anything
        wire["shape"] = draw(st.one_of(
            st.just(shape[::-1]), st.just(shape + [1]), st.just(shape[:-1]),
            st.lists(st.one_of(st.integers(-2, 6), st.booleans(), st.floats(0, 3)), max_size=3),
            st.just(tuple(shape)), st.just(str(shape)),
        ))
    elif what == "data":
        data = wire["data"] if isinstance(wire["data"], bytes) else b"\0\0\0\0"
        wire["data"] = draw(st.one_of(st.just(data[:-1]), st.just(data + b"\0"), st.just(data * 2), st.just(data.decode("latin-1")), st.binary(max_size=24)))
    elif what == "key":
        if draw(st.booleans()):
            wire.pop(draw(st.sampled_from(["dtype", "shape", "data"])))
        else:
            wire["extra"] = 1
    elif what == "value":
        return draw(anything)
    else:
        ok = wire["dtype"] in ("<f4", ">f4") and isinstance(wire["data"], bytes) and len(wire["data"]) % 4 == 0
        arr = np.frombuffer(wire["data"], dtype=np.dtype(wire["dtype"])).copy() if ok else None
        if arr is not None and arr.size:
            arr[draw(st.integers(0, arr.size - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
            wire["data"] = arr.tobytes()
    return wire


def outcome(decoder, payload: bytes):
    """('ok', wire bytes of the message, arrays read-only) or ('error', class, field, reason)."""
    try:
        msg = decoder(payload)
    except DecodeError as exc:
        return ("error", type(exc), exc.field, exc.reason)
    arrays_frozen = all(not getattr(msg, name).flags.writeable for name in ARRAYS)
    return ("ok", type(msg), m.encode(msg), arrays_frozen)


def generic_decode(payload: bytes):
    """decode with the fast path switched off: the reference."""
    return m.decode(payload, fast=False)


@settings(max_examples=300, deadline=None)
@given(detection_payloads())
def test_the_fast_path_gives_the_generic_paths_message_or_error(raw):
    payload = msgpack.packb(raw, use_bin_type=True)
    fast, generic = outcome(m.decode, payload), outcome(generic_decode, payload)
    assert fast == generic
    if fast[0] == "ok":
        assert fast[3]  # frozen models hold read-only arrays


@settings(max_examples=300, deadline=None)
@given(detection_payloads(), st.sampled_from(sorted(ARRAYS)))
def test_an_array_the_fast_check_accepts_is_the_one_the_generic_validator_gives(raw, name):
    value, spec = raw.get(name), ARRAYS[name]
    fast = m._fast_array(spec, value)
    try:
        generic = m._array_validator(spec)(value, None, _NoContext())
    except ValueError:
        generic = None
    if fast is not None:
        assert generic is not None and generic.dtype == fast.dtype and generic.shape == fast.shape
        assert generic.tobytes() == fast.tobytes() and not fast.flags.writeable


class _NoContext:
    context = None


def test_valid_detections_take_the_fast_path(monkeypatch):
    det = m.Detection(stamp_ns=1, seq=1, sensor="plc-blue", device="sim", frame_seq=3, curtain_seq=2, capture_ns=1, kind="safety",
                      points_world=np.ones((4, 3)), intensities=np.full(4, 0.5), owners=[0, -1, 0, 0], robots=["gp4-a1"],
                      curtain_age_ns=5, healthy=True)
    calls, checked = [], []
    monkeypatch.setattr(m, "_decode_generic", lambda cls, raw: calls.append(cls))
    check_array = m._check_array
    monkeypatch.setattr(m, "_check_array", lambda spec, arr: checked.append(spec) or check_array(spec, arr))
    out = m.decode(m.encode(det))
    assert not calls and isinstance(out, m.Detection) and m.encode(out) == m.encode(det)
    assert not checked  # the arrays skipped the wrap validator: the fast-path context reached it
    bad = msgpack.unpackb(m.encode(det), raw=False)
    bad["intensities"]["shape"] = [5]
    m.decode(msgpack.packb(bad, use_bin_type=True))
    assert calls == [m.Detection]  # anything unusual goes the generic way, for its typed error


@pytest.mark.parametrize("name", sorted(ARRAYS))
def test_a_python_side_array_never_skips_the_generic_validator(name):
    raw = msgpack.unpackb(m.encode(m.Detection(stamp_ns=1, seq=1, sensor="s", device="sim", frame_seq=0, curtain_seq=0, capture_ns=0, kind="safety",
                                               points_world=np.zeros((1, 3)), intensities=[0.5], owners=[0], robots=["r"],
                                               curtain_age_ns=0, healthy=True)), raw=False)
    raw.pop("schema")
    raw[name] = np.array([[math.nan] * 3]) if name == "points_world" else np.array([math.nan] if name == "intensities" else [7], dtype="<f4" if name == "intensities" else "<i2")
    with pytest.raises(ValueError):  # pydantic's ValidationError or the model's own check
        m.Detection.model_validate(raw)  # no fast-path context: NaN and out-of-range owners are refused


def test_the_decode_bench_runs_both_paths_and_prints_the_probe(capsys):
    from lab.bench import decode as bench

    assert bench.main(["--hits", "8", "--rounds", "1", "--number", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["hits"] == 8 and result["fast_us"] > 0 and result["generic_us"] > 0
    assert result["probe"]["iterations"] == 3_000_000
