"""Generates the reference part of docs/protocol.md from the message models, so the document
and the code cannot drift apart (tests/test_protocol_doc.py fails when they do).

``python -m common.protocol_doc --write`` regenerates the section between the markers
``<!-- BEGIN GENERATED -->`` and ``<!-- END GENERATED -->``; the prose around it is kept.
"""

from __future__ import annotations

import argparse
import sys
import typing
from pathlib import Path

from common.messages import REGISTRY, Message, Shape

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
BEGIN, END = "<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->"

# key (under the cell prefix) -> (message type, publisher, QoS, rate)
KEYS: list[tuple[str, str, str, str, str]] = [
    ("robot/<robot>/joints", "JointState", "robot bridge / testbed_sim", "safety", "40 Hz (configurable)"),
    ("robot/<robot>/status", "RobotStatus", "robot bridge / testbed_sim", "state", "on change + 10 Hz"),
    ("robot/<robot>/permit", "Permit", "stop_arbiter", "safety", ">= 50 Hz heartbeat + at once on change"),
    ("sensor/<sensor>/curtain", "SafetyCurtain", "curtain_planner", "safety", "camera rate (60 Hz)"),
    ("sensor/<sensor>/detections", "Detection", "plc_driver", "safety", "every safety frame (the sensor's heartbeat)"),
    ("sensor/<sensor>/health", "Health", "plc_driver", "state", "1 Hz + on change"),
    ("sensor/<sensor>/frame", "Frame", "plc_driver", "bulk", "every sweep/random frame; decimated images ~1 Hz"),
    ("sensor/<sensor>/raw", "RawFrame", "plc_driver --publish-raw", "bulk", "every frame (for recordings and the replay device)"),
    ("sensor/<sensor>/cloud", "Cloud", "reconstructor", "bulk", "per sweep"),
    ("sensor/<sensor>/pose", "SensorPoseEstimate", "reconstructor", "state", "per sweep of the sensor or of one overlapping it"),
    ("map", "Cloud", "reconstructor", "bulk", "per registration"),
    ("map/static", "StaticMap", "reconstructor", "snapshot", "per registration + periodic"),
    ("arbiter/state", "ArbiterState", "stop_arbiter", "snapshot", "on change + 2 Hz"),
    ("arbiter/incident", "Incident", "stop_arbiter", "state", "per stop (+ update when stopped)"),
    ("arbiter/reset", "ResetRequest", "plcsafe reset", "safety", "on operator request"),
    ("arbiter/reset/reply", "ResetReply", "stop_arbiter", "safety", "per request"),
    ("sim/world", "WorldState", "testbed_sim", "snapshot", ">= 100 Hz"),
    ("sim/intrusion", "IntrusionEvent", "testbed_sim", "state", "per intrusion (ground truth)"),
    ("alive/<service>/<id>", "(liveliness token)", "every service", "-", "-"),
]

QOS = {
    "safety": "priority REAL_TIME, express, congestion BLOCK",
    "state": "priority INTERACTIVE_HIGH, congestion BLOCK",
    "snapshot": "priority INTERACTIVE_HIGH, congestion DROP (the next sample replaces a lost one)",
    "bulk": "priority DATA, congestion DROP",
}


def _type_name(annotation: typing.Any, extra: dict | None) -> str:
    if extra and "x-array" in extra:
        a = extra["x-array"]
        shape = ", ".join("N" if s is None else str(s) for s in a["shape"])
        return f"array {a['dtype']}[{shape}]" + ("" if a["finite"] else " (NaN allowed)")
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Literal:
        return " \\| ".join(repr(a).replace("'", '"') for a in args)
    if origin is typing.Union:
        parts = [_type_name(a, _array_extra(a)) for a in args if a is not type(None)]
        return " \\| ".join(parts) + " or null"
    if origin is list:
        return f"list[{_type_name(args[0], _array_extra(args[0]))}]"
    if origin is tuple:
        return "[" + ", ".join(_type_name(a, None) for a in args) + "]"
    return getattr(annotation, "__name__", str(annotation))


def _array_extra(annotation: typing.Any) -> dict | None:
    for meta in getattr(annotation, "__metadata__", ()):
        extra = getattr(meta, "json_schema_extra", None)
        if isinstance(extra, dict) and "x-array" in extra:
            return extra
    return None


def _fields_table(cls: type) -> list[str]:
    rows = ["| field | type | meaning |", "|---|---|---|"]
    if issubclass(cls, Message):
        rows.append('| `schema` | str | `"' + cls.SCHEMA + '"` |')
    for name, info in cls.model_fields.items():
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else None
        ann = info.annotation
        if extra is None:
            for meta in info.metadata:
                e = getattr(meta, "json_schema_extra", None)
                if isinstance(e, dict):
                    extra = e
        desc = (info.description or "").replace("|", "\\|")
        default = "" if info.is_required() else " (optional)"
        rows.append(f"| `{name}` | {_type_name(ann, extra)}{default} | {desc} |")
    return rows


def _doc(cls: type) -> str:
    """A model's docstring as one paragraph."""
    return (cls.__doc__ or "").strip().replace("\n    ", " ")


def generate() -> str:
    """The generated reference section (markdown)."""
    out = [BEGIN, "", "## Keys", "", "All keys are under the cell prefix (default `plcsafe/<cell>`).", "",
           "| key | message | publisher | QoS | rate |", "|---|---|---|---|---|"]
    for key, msg, pub, qos, rate in KEYS:
        out.append(f"| `{key}` | {msg} | {pub} | {qos} | {rate} |")
    out += ["", "QoS presets (`common/bus.py`):", ""]
    out += [f"- **{k}**: {v}" for k, v in QOS.items()]
    out += ["", "## Messages", ""]
    for schema, cls in REGISTRY.items():
        out += [f"### {cls.__name__} (`{schema}`)", "", _doc(cls), ""]
        out += _fields_table(cls)
        out.append("")
    out += ["### Shape (inside WorldState)", "", _doc(Shape), ""]
    out += _fields_table(Shape)
    out += ["", END]
    return "\n".join(out)


def current_section(text: str) -> str:
    """The generated section as it stands in a document."""
    start, end = text.index(BEGIN), text.index(END) + len(END)
    return text[start:end]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m common.protocol_doc", description=__doc__)
    ap.add_argument("--write", action="store_true", help="rewrite the generated section of docs/protocol.md")
    args = ap.parse_args(argv)
    text = DOC.read_text()
    fresh = generate()
    if args.write:
        DOC.write_text(text.replace(current_section(text), fresh))
        return 0
    if current_section(text) != fresh:
        print("docs/protocol.md is out of date: run python -m common.protocol_doc --write", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
