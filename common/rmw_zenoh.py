"""rmw_zenoh's wire format, spoken without a ROS install: keys, attachments, liveliness tokens, CDR.

ROS 2 nodes on ``rmw_zenoh_cpp`` put each topic's samples on the Zenoh key
``<domain_id>/<topic without its leading '/'>/<DDS type name>/<type hash>``, for example
``0/gp4_a1/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3...``, the payload the
message in CDR (little-endian, with its 4-byte encapsulation header) and an attachment of three
zenoh-ext serialized values: the sequence number (int64 LE), the source timestamp (int64 LE, ns)
and the writer's GID (a 16-byte array, which zenoh-ext writes as a sequence: its length 16 as a
LEB128 byte, then the bytes) — 33 bytes in all. A service is a queryable on the same key layout,
named by the service type (``std_srvs::srv::dds_::Trigger_``); a call is a query carrying the
request's CDR and an attachment of the same form, answered by a reply with the response's CDR.

Every entity announces itself with a liveliness token
``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
followed, for all but nodes, by ``/<topic>/<type>/<type hash>/<qos>``; every '/' inside a name is
written '%' (the root namespace and enclave become '%'). The GID is the XXH3-128 of the token's
key (low 64 bits first). ``ros2 topic list`` builds its graph from these tokens.

The type hashes are REP-2011's RIHS01 (sha256 over the type description), computed here with
``rosbags``; the service hashes are built from the request, response and event messages as rosidl
does (see :func:`type_hash` for the one field where rosbags and rosidl disagree). The tests check
them against hashes published from real ROS 2 installs.

Pure: no zenoh import (the node adapters open sessions); ``rosbags`` and ``xxhash`` load on first
use, so a host that never talks to ROS never imports them. Malformed input raises
:class:`RosWireError` naming what was wrong; nothing here logs.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal

from common.errors import DecodeError

__all__ = [
    "RosWireError", "Attachment", "DEFAULT_QOS", "JOINT_STATE", "BOOL", "STRING", "DIAGNOSTIC_STATUS",
    "DIAGNOSTIC_ARRAY", "TRIGGER", "dds_type_name", "type_hash", "topic_key", "mangle", "liveliness_key",
    "entity_gid", "serialize", "deserialize", "typestore", "trigger_request", "trigger_response",
    "EntityKind", "BRIDGE_NODE", "bridge_topic", "message", "stamp",
]

JOINT_STATE = "sensor_msgs/msg/JointState"
BOOL = "std_msgs/msg/Bool"
STRING = "std_msgs/msg/String"
DIAGNOSTIC_STATUS = "diagnostic_msgs/msg/DiagnosticStatus"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TRIGGER = "std_srvs/srv/Trigger"

# The QoS part of a token for ROS 2's default profile (reliable, volatile, keep last 10): rmw_zenoh
# writes only the fields that differ from its own defaults, and the depth 10 does.
DEFAULT_QOS = "::,10:,:,:,,"

EntityKind = Literal["NN", "MP", "MS", "SS", "SC"]

# The ROS node name of plcsafe's bridge (in each robot's namespace); deploy/acl.py allows its tokens.
BRIDGE_NODE = "plcsafe_bridge"

_ATTACHMENT = struct.Struct("<qqB16s")
_GID_BYTES = 16


class RosWireError(DecodeError):
    """A sample that is not what rmw_zenoh would have written (attachment, CDR, type)."""


# --------------------------------------------------------------------------- types and hashes


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_`` (rmw's wire name)."""
    pkg, kind, name = _split_type(ros_type)
    return f"{pkg}::{kind}::dds_::{name}_"


def _split_type(ros_type: str) -> tuple[str, str, str]:
    parts = ros_type.split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv") or not all(parts):
        raise ValueError(f"ROS type {ros_type!r}: expected <package>/msg/<Name> or <package>/srv/<Name>")
    return parts[0], parts[1], parts[2]


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store, with std_srvs/srv/Trigger's request and response added."""
    from rosbags.interfaces import Nodetype
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    request, response = f"{TRIGGER}_Request", f"{TRIGGER}_Response"
    store.register({
        request: ([], []),  # an empty request: CDR and hash both see one uint8 member
        response: ([], [("success", (Nodetype.BASE, ("bool", 0))), ("message", (Nodetype.BASE, ("string", 0)))]),
    })
    return store


@lru_cache(maxsize=None)
def type_hash(ros_type: str) -> str:
    """The RIHS01 type hash of a message or service type (REP-2011), e.g. ``RIHS01_a13e...``.

    A service's description is a type with fields ``request_message``, ``response_message`` and
    ``event_message`` (``<Srv>_Event``: ``service_msgs/msg/ServiceEventInfo info``, bounded
    sequences of at most one request and one response). ``ServiceEventInfo.client_gid`` is
    ``char[16]`` in its .msg file, and a .msg ``char`` is rosidl's uint8; rosbags hashes it as a
    char, so the hash is computed on a copy of the store where it is uint8 (the published
    ``std_srvs/srv/Trigger`` hash, checked in the tests, comes out only that way)."""
    _pkg, kind, _name = _split_type(ros_type)
    store = typestore()
    if kind == "msg":
        return store.hash_rihs01(ros_type)
    from rosbags.interfaces import Nodetype
    from rosbags.typesys import Stores, get_typestore

    copy = get_typestore(Stores.ROS2_JAZZY)
    info = "service_msgs/msg/ServiceEventInfo"
    consts, fields = copy.fielddefs[info]
    copy.fielddefs[info] = (consts, [
        (n, (Nodetype.ARRAY, ((Nodetype.BASE, ("uint8", 0)), _GID_BYTES))) if n == "client_gid" else (n, d) for n, d in fields
    ])
    request, response, event = f"{ros_type}_Request", f"{ros_type}_Response", f"{ros_type}_Event"
    if request not in store.fielddefs or response not in store.fielddefs:
        raise ValueError(f"service type {ros_type!r} is not known (known: {TRIGGER})")
    copy.register({
        request: store.fielddefs[request],
        response: store.fielddefs[response],
        event: ([], [
            ("info", (Nodetype.NAME, info)),
            ("request", (Nodetype.SEQUENCE, ((Nodetype.NAME, request), 1))),
            ("response", (Nodetype.SEQUENCE, ((Nodetype.NAME, response), 1))),
        ]),
        ros_type: ([], [
            ("request_message", (Nodetype.NAME, request)),
            ("response_message", (Nodetype.NAME, response)),
            ("event_message", (Nodetype.NAME, event)),
        ]),
    })
    return copy.hash_rihs01(ros_type)


# --------------------------------------------------------------------------- keys


def bridge_topic(namespace: str, leaf: str) -> str:
    """A topic plcsafe's bridge publishes for a robot: ``<namespace>/plcsafe/<leaf>``
    (leaf: permit, permit_reason, state, incident; docs/ros2_bridge.md)."""
    return f"{namespace.rstrip('/')}/plcsafe/{leaf}"


def _check_name(what: str, name: str) -> str:
    """A fully qualified ROS name: starts with '/', no empty, wildcard or trailing part."""
    if not isinstance(name, str) or not name.startswith("/") or name.endswith("/") and name != "/" or "//" in name:
        raise ValueError(f"ROS {what} {name!r}: expected an absolute name like /gp4_a1/joint_states")
    if any(c in name for c in "*$#?% "):
        raise ValueError(f"ROS {what} {name!r}: may not contain '*', '$', '#', '?', '%' or spaces")
    return name


def topic_key(domain_id: int, name: str, ros_type: str) -> str:
    """The Zenoh key of a topic or service: ``<domain>/<name without '/'>/<dds type>/<hash>``."""
    if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
        raise ValueError(f"ROS domain id {domain_id!r}: expected an integer 0..232")
    _check_name("name", name)
    return f"{domain_id}/{name.strip('/')}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def mangle(name: str) -> str:
    """A name as a single token chunk: every '/' becomes '%' (so '/' alone is '%')."""
    return name.replace("/", "%")


def liveliness_key(
    domain_id: int, zid: str, node_id: int, entity_id: int, kind: EntityKind, namespace: str, node: str,
    name: str | None = None, ros_type: str | None = None, *, enclave: str = "/", qos: str = DEFAULT_QOS,
) -> str:
    """An entity's rmw_zenoh liveliness token key (a node's when ``name`` is None)."""
    _check_name("namespace", namespace)
    parts = ["@ros2_lv", str(domain_id), zid, str(node_id), str(entity_id), kind, mangle(enclave), mangle(namespace), node]
    if kind == "NN":
        if name is not None:
            raise ValueError("a node token has no topic")
    else:
        if name is None or ros_type is None:
            raise ValueError(f"a {kind} token needs a topic or service name and its type")
        _check_name("name", name)
        parts += [mangle(name), dds_type_name(ros_type), type_hash(ros_type), qos]
    return "/".join(parts)


def entity_gid(token_key: str) -> bytes:
    """An entity's 16-byte GID as rmw_zenoh derives it: XXH3-128 of its token key, low half first."""
    import xxhash

    value = xxhash.xxh3_128_intdigest(token_key.encode())
    return struct.pack("<QQ", value & 0xFFFFFFFFFFFFFFFF, value >> 64)


# --------------------------------------------------------------------------- attachment


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample, query and reply."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != _GID_BYTES:
            raise ValueError(f"a GID has {_GID_BYTES} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp_ns, _GID_BYTES, self.gid)

    @classmethod
    def decode(cls, data: bytes | None) -> "Attachment":
        """Parse an attachment; RosWireError for a missing, short, long or mis-sized one."""
        if data is None:
            raise RosWireError("attachment", "no attachment (rmw_zenoh always sends one)")
        if len(data) != _ATTACHMENT.size:
            raise RosWireError("attachment", f"{len(data)} bytes, expected {_ATTACHMENT.size}")
        seq, stamp, n, gid = _ATTACHMENT.unpack(data)
        if n != _GID_BYTES:
            raise RosWireError("attachment", f"GID length {n}, expected {_GID_BYTES}")
        if seq < 0 or stamp < 0:
            raise RosWireError("attachment", f"negative sequence number {seq} or timestamp {stamp}")
        return cls(seq, stamp, gid)


# --------------------------------------------------------------------------- CDR


def serialize(ros_type: str, msg: Any) -> bytes:
    """A rosbags message object as CDR bytes (little-endian, with the encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, ros_type))


def deserialize(ros_type: str, data: bytes) -> Any:
    """CDR bytes as a rosbags message object; RosWireError for anything malformed."""
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise RosWireError("cdr", f"not a CDR encapsulation header: {bytes(data[:4]).hex() or 'empty'}")
    try:
        return typestore().deserialize_cdr(data, ros_type)
    except Exception as exc:  # rosbags raises struct.error, IndexError, UnicodeDecodeError, ...
        raise RosWireError("cdr", f"{ros_type}: {type(exc).__name__}: {exc}") from None


def message(ros_type: str, **fields: Any) -> Any:
    """A rosbags message object of a type (``message(BOOL, data=True)``)."""
    return typestore().types[ros_type](**fields)


def stamp(ns: int) -> Any:
    """A builtin_interfaces/msg/Time of a wall-clock time in ns."""
    return message("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def trigger_request() -> bytes:
    """The CDR of an (empty) std_srvs/srv/Trigger request."""
    return serialize(f"{TRIGGER}_Request", message(f"{TRIGGER}_Request", structure_needs_at_least_one_member=0))


def trigger_response(success: bool, text: str) -> bytes:
    """The CDR of a std_srvs/srv/Trigger response."""
    return serialize(f"{TRIGGER}_Response", message(f"{TRIGGER}_Response", success=success, message=text))
