"""A ROS 2 node as rmw_zenoh puts it on Zenoh, on an open session: tokens, publishers, subscribers,
service clients and servers (the wire format itself is common/rmw_zenoh.py).

:class:`RmwNode` declares the node's liveliness token (``NN``) and one per entity (``MP``,
``MS``, ``SC``, ``SS``); each publisher stamps its samples with rmw_zenoh's attachment
(sequence number, source timestamp, the entity's GID). Callbacks given to ``subscribe`` and
``serve`` run in Zenoh's thread: they must only hand the sample over (append to a deque, wake
a loop), never block. Used by the ROS 2 bridge and by the simulator's ROS robots.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Optional

import zenoh

from common import rmw_zenoh as rz
from common.bus import STATE

__all__ = ["RmwNode", "RmwPublisher", "RmwClient", "reply"]


class RmwPublisher:
    """One topic's publisher: ``put(msg)`` serializes to CDR and attaches rmw_zenoh's attachment."""

    def __init__(self, pub: Any, ros_type: str, gid: bytes):
        self._pub, self.ros_type, self.gid = pub, ros_type, gid
        self.sent = 0

    def put(self, msg: Any, *, stamp_ns: Optional[int] = None) -> None:
        self.put_cdr(rz.serialize(self.ros_type, msg), stamp_ns=stamp_ns)

    def put_cdr(self, cdr: bytes, *, stamp_ns: Optional[int] = None) -> None:
        """Put an already serialized sample (also what a test uses to send a malformed one)."""
        att = rz.Attachment(self.sent, time.time_ns() if stamp_ns is None else stamp_ns, self.gid)
        self._pub.put(cdr, attachment=att.encode())
        self.sent += 1


class RmwNode:
    """A ROS 2 node ``<namespace>/<name>`` in a domain, on a session (see the module docstring)."""

    def __init__(self, session: Any, domain_id: int, namespace: str, name: str):
        self.session, self.domain_id, self.namespace, self.name = session, domain_id, namespace, name
        self.zid = str(session.zid())
        self._entities: list[Any] = []
        self.tokens: list[str] = []
        self._next_id = 1
        self._token("NN")

    def _token(self, kind: rz.EntityKind, topic: Optional[str] = None, ros_type: Optional[str] = None) -> str:
        entity_id = 0 if kind == "NN" else self._next_id
        if kind != "NN":
            self._next_id += 1
        key = rz.liveliness_key(self.domain_id, self.zid, 0, entity_id, kind, self.namespace, self.name, topic, ros_type)
        self._entities.append(self.session.liveliness().declare_token(key))
        self.tokens.append(key)
        return key

    def key(self, topic: str, ros_type: str) -> str:
        return rz.topic_key(self.domain_id, topic, ros_type)

    def publisher(self, topic: str, ros_type: str, qos: dict[str, Any] = STATE) -> RmwPublisher:
        pub = self.session.declare_publisher(self.key(topic, ros_type), **qos)
        self._entities.append(pub)
        return RmwPublisher(pub, ros_type, rz.entity_gid(self._token("MP", topic, ros_type)))

    def subscribe(self, topic: str, ros_type: str, on_sample: Callable[[int, bytes, Optional[bytes]], None]) -> None:
        """``on_sample(recv_ns, payload, attachment)`` for every sample (in Zenoh's thread)."""

        def callback(sample: Any) -> None:
            att = sample.attachment
            on_sample(time.time_ns(), sample.payload.to_bytes(), att.to_bytes() if att is not None else None)

        self._entities.append(self.session.declare_subscriber(self.key(topic, ros_type), callback))
        self._token("MS", topic, ros_type)

    def client(self, service: str, ros_type: str) -> "RmwClient":
        return RmwClient(self.session, self.key(service, ros_type), rz.entity_gid(self._token("SC", service, ros_type)))

    def serve(self, service: str, ros_type: str, on_query: Callable[[Any], None]) -> None:
        """A service server (a complete queryable, as rmw_zenoh declares one: clients query with
        target ALL_COMPLETE): ``on_query(query)`` in Zenoh's thread; answer with :func:`reply`."""
        self._entities.append(self.session.declare_queryable(self.key(service, ros_type), on_query, complete=True))
        self._token("SS", service, ros_type)

    def close(self) -> None:
        """Undeclare every entity and token (idempotent; the session stays open)."""
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # gone with the session already
                pass
        self._entities.clear()


class RmwClient:
    """A service client: ``call(request_cdr, on_reply, on_done, timeout_s)`` sends one query."""

    def __init__(self, session: Any, key: str, gid: bytes):
        self.session, self.key, self.gid = session, key, gid
        self.sent = 0

    def call(self, request_cdr: bytes, on_reply: Callable[[Optional[bytes], Optional[str]], None],
             on_done: Callable[[], None], timeout_s: float) -> None:
        """``on_reply(response_cdr, None)`` or ``on_reply(None, error)`` per reply, then ``on_done()``
        (both in Zenoh's thread)."""

        def reply(r: Any) -> None:
            if r.ok is not None:
                on_reply(r.ok.payload.to_bytes(), None)
            else:
                on_reply(None, f"error reply: {r.err.payload.to_bytes()[:200]!r}")

        self.session.get(
            self.key, zenoh.handlers.Callback(reply, on_done), payload=request_cdr,
            attachment=rz.Attachment(self.sent, time.time_ns(), self.gid).encode(),
            target=zenoh.QueryTarget.ALL_COMPLETE, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s,
        )
        self.sent += 1


def reply(query: Any, response_cdr: bytes) -> None:
    """Answer a service query as rmw_zenoh does: the response's CDR with an attachment carrying
    the request's sequence number and the client's GID (from the query's attachment)."""
    try:
        req = rz.Attachment.decode(query.attachment.to_bytes() if query.attachment is not None else None)
    except rz.RosWireError:
        req = rz.Attachment(0, 0, bytes(16))
    query.reply(query.key_expr, response_cdr, attachment=rz.Attachment(req.sequence_number, time.time_ns(), req.gid).encode())
