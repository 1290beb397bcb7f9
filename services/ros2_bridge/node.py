"""The ROS 2 bridge's Zenoh adapter: one session, both worlds, :class:`BridgeCore` in between.

On the ROS side (rmw_zenoh's wire format, common/rmw_zenoh.py) it subscribes to the robot's
JointState topic, declares a publisher per output topic, and announces itself as rmw_zenoh
does — a node token (``NN``, node ``plcsafe_bridge`` in the robot's namespace), a subscription
token (``MS``), a publisher token per output (``MP``) and a client token (``SC``) per service
it calls — so ``ros2 topic list`` / ``ros2 node list`` on the same router see it. Every ROS
sample it puts carries the attachment (sequence number per publisher, source timestamp, the
entity's GID). Service calls are queries with the Trigger request's CDR and an attachment.

On the plcsafe side it is the robot's bridge (liveliness ``alive/robot_bridge/<robot>``, the
``bridge.<robot>`` identity of the access control): it publishes ``robot/<r>/joints`` (SAFETY,
as the simulator) and ``robot/<r>/status`` (STATE), and reads the robot's permit (FIFO; verified by the core before it becomes a ROS ``true``), the
arbiter's state (newest) and incidents (FIFO).

Zenoh callbacks only append to a deque and wake the loop (never block in a callback); the loop
hands everything to the core and publishes what it returns, joints first.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Optional

from common import rmw_zenoh as rz
from common.bus import SAFETY, STATE, Bus, Shutdown, ZenohOptions, now_ns
from common.config import Cell
from common.messages import ArbiterState, Incident
from common.rmw_node import RmwNode
from common.signing import Trusted, open_cell_keys
from services.ros2_bridge.core import NODE_NAME, BridgeConfig, BridgeCore, Outputs

log = logging.getLogger("plcsafe.ros2_bridge")

__all__ = ["SERVICE", "run_bridge", "RosEndpoints"]

SERVICE = "robot_bridge"  # the bridge role's liveliness token (deploy/acl.py)
JOINT_QUEUE = 64  # ROS samples waiting for the loop; finite differences need each one
LOG_PERIOD_S = 5.0


class RosEndpoints:
    """The bridge's ROS node: the joints subscription, a publisher per output, a client per
    service. Callbacks append to ``joints`` / ``replies`` and ``wake`` the loop."""

    def __init__(self, session: Any, config: BridgeConfig, wake: Any):
        self.config, self.wake = config, wake
        self.joints: deque = deque(maxlen=JOINT_QUEUE)
        self.replies: deque = deque()
        self.node = RmwNode(session, config.domain_id, config.namespace, NODE_NAME)

        def on_joints(recv_ns: int, payload: bytes, attachment: Optional[bytes]) -> None:
            self.joints.append((recv_ns, payload, attachment))
            wake()

        self.node.subscribe(config.joints_topic, rz.JOINT_STATE, on_joints)
        self.pubs = {  # the permit is a stop signal: SAFETY, as the plcsafe permit
            topic: self.node.publisher(topic, ros_type, SAFETY if topic == config.permit_topic else STATE)
            for topic, ros_type in config.outputs()
        }
        self.clients = {s: self.node.client(s, rz.TRIGGER) for s in (config.stop_service, config.enable_service) if s}

    def call(self, call_id: int, service: str, timeout_s: float) -> None:
        """Send a Trigger request; its outcome arrives in ``replies`` as (call_id, cdr, error)."""

        def on_reply(cdr: Optional[bytes], error: Optional[str]) -> None:
            self.replies.append((call_id, cdr, error))
            self.wake()

        def on_done() -> None:
            self.replies.append((call_id, None, "no service answered"))
            self.wake()

        self.clients[service].call(rz.trigger_request(), on_reply, on_done, timeout_s)


def run_bridge(cell: Cell, robot_id: str, opts: ZenohOptions, *, shutdown: Optional[Shutdown] = None,
               ready: Optional[threading.Event] = None, trusted: Optional[Trusted] = None) -> int:
    """Bridge one ROS 2 robot until shutdown; returns the exit code. ``trusted``: the arbiter's
    permit keys (default: the cell's keys directory, followed live)."""
    shutdown = shutdown or Shutdown(install=False)
    config = BridgeConfig.from_cell(cell, robot_id)
    trusted = trusted if trusted is not None else open_cell_keys(cell, log.warning).permit_keys()
    core = BridgeCore(config, cell.keys, cell.robot_models[robot_id], trusted=trusted)
    keys = cell.keys
    logged: dict[str, tuple[int, float]] = {}

    with Bus(opts, keys, SERVICE, robot_id, shutdown=shutdown) as bus:
        permit_sub = bus.subscribe(keys.permit(robot_id), name="permit")
        state_sub = bus.subscribe(keys.arbiter_state, name="state", depth=1)
        incident_sub = bus.subscribe(keys.arbiter_incident, name="incident")
        joints_pub = bus.publisher(keys.joints(robot_id), SAFETY)
        status_pub = bus.publisher(keys.status(robot_id), STATE)
        ros = RosEndpoints(bus.session, config, bus.inbox.wake)
        log.info("bridging robot %s: ROS %s (domain %d) -> %s; permit -> %s%s", robot_id, config.joints_topic,
                 config.domain_id, keys.joints(robot_id), config.permit_topic,
                 f"; stop/enable services {config.stop_service or '-'} / {config.enable_service or '-'}")

        def emit(out: Outputs) -> None:
            for js in out.joints:
                joints_pub.put(js)
            for st in out.status:
                status_pub.put(st)
            for sample in out.ros:
                ros.pubs[sample.topic].put(sample.msg)
            for call in out.calls:
                log.info("robot %s: calling %s service %s", robot_id, call.kind, call.service)
                ros.call(call.call_id, call.service, config.service_timeout_ns / 1e9)
            for fault in out.faults:
                log.error("%s", fault)

        def report_errors() -> None:
            t = time.monotonic()
            for cause, n in core.errors.items():
                last_n, last_t = logged.get(cause, (0, -1e9))
                if n != last_n and t - last_t >= LOG_PERIOD_S:
                    logged[cause] = (n, t)
                    log.warning("robot %s: dropped %d ROS/plcsafe inputs so far as %s (no joints published for them: the watchdogs stop the robot)", robot_id, n, cause)

        try:
            if ready is not None:
                ready.set()
            while not shutdown.is_set():
                deadline = core.next_deadline_ns()
                timeout_s = 0.1 if deadline is None else min(0.1, max(0.0, (deadline - now_ns()) / 1e9))
                for item in bus.poll(timeout_s, first=(permit_sub,)):
                    t = item.recv_ns
                    if item.sub is permit_sub:
                        emit(core.on_permit(item.message, t) if item.error is None else core.on_bad_permit(t))
                    elif item.sub is state_sub and isinstance(item.message, ArbiterState):
                        emit(core.on_arbiter_state(item.message, t))
                    elif item.sub is incident_sub and isinstance(item.message, Incident):
                        emit(core.on_incident(item.message, t))
                while ros.joints:
                    recv_ns, payload, attachment = ros.joints.popleft()
                    emit(core.on_ros_joints(payload, attachment, recv_ns))
                while ros.replies:
                    call_id, cdr, error = ros.replies.popleft()
                    emit(core.on_service_reply(call_id, cdr, error, now_ns()))
                emit(core.on_tick(now_ns()))
                report_errors()
        finally:
            ros.node.close()
            log.info("robot %s: %d ROS joint samples received, %d published, dropped %s, %d sequence gaps; calls ok %d, failed %d",
                     robot_id, core.counters["received"], core.counters["published"], core.errors or "none",
                     core.seq_gaps, core.calls_ok, core.calls_failed)
    return 0
