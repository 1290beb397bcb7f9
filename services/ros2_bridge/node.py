"""The ROS 2 bridge on the node runtime: one session, both worlds, :class:`BridgeCore` in between.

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

:class:`BridgeService` is what :func:`common.runtime.run` runs. The plcsafe side is declared
as usual (inputs, outputs); the ROS side lives on the runtime's own session (``ctx.bus()``,
docs/architecture.md): declared in ``start``, its callbacks only append to a deque and wake the
loop (never block in a callback), ``advance`` hands what they queued to the core, ``stop``
undeclares it. Every output goes out in the core's order: joints, status, then the ROS samples
and service calls.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any, Optional

from common import rmw_zenoh as rz
from common.bus import SAFETY, STATE
from common.config import Cell
from common.messages import ArbiterState, Incident, Permit
from common.rmw_node import RmwNode
from common.runtime import Input, Liveliness, Outputs, QoS, Service, Timer
from common.signing import Trusted, open_cell_keys
from services.ros2_bridge.core import NODE_NAME, BridgeConfig, BridgeCore
from services.ros2_bridge.core import Outputs as CoreOutputs

log = logging.getLogger("plcsafe.ros2_bridge")

__all__ = ["SERVICE", "BridgeService", "RosEndpoints"]

SERVICE = "robot_bridge"  # the bridge role's liveliness token (deploy/acl.py)
JOINT_QUEUE = 64  # ROS samples waiting for the loop; finite differences need each one
LOG_PERIOD_S = 5.0  # how often the dropped inputs are reported (when their count changed)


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


class BridgeService(Service):
    """One ROS 2 robot's bridge: its permit, the arbiter's state and incidents in; its joints and
    status out; the ROS side through :class:`RosEndpoints` (see the module docstring)."""

    name = SERVICE

    def __init__(self, cell: Cell, robot_id: str, *, trusted: Optional[Trusted] = None):
        """``trusted``: the arbiter's permit keys (default: the cell's keys directory, followed live)."""
        self.cell, self.keys, self.robot, self.node_id = cell, cell.keys, robot_id, robot_id
        self.config = BridgeConfig.from_cell(cell, robot_id)
        trusted = trusted if trusted is not None else open_cell_keys(cell, log.warning).permit_keys()
        self.core = BridgeCore(self.config, cell.keys, cell.robot_models[robot_id], trusted=trusted)
        self.ros: Optional[RosEndpoints] = None
        self._logged: dict[str, int] = {}

    def inputs(self) -> list[Input | Liveliness]:
        k, core = self.keys, self.core
        return [
            # FIFO and first: no permit is skipped, none waits behind joints
            Input(k.permit(self.robot), Permit, lambda m, t: self._out(core.on_permit(m, t)), first=True),
            Input(k.arbiter_state, ArbiterState, lambda m, t: self._out(core.on_arbiter_state(m, t)), depth=1),
            Input(k.arbiter_incident, Incident, lambda m, t: self._out(core.on_incident(m, t))),
        ]

    def timers(self) -> list[Timer]:
        return [
            # wake when a permit lapses, a call times out, a stop is due again or the status is
            Timer(lambda t: [], next_ns=self.core.next_deadline_ns, name="bridge deadlines"),
            Timer(self._report_errors, period_s=LOG_PERIOD_S, name="error report"),
        ]

    def start(self, now_ns: int) -> Outputs:
        bus = self.ctx.bus()
        if bus is None:
            raise RuntimeError("the ROS 2 bridge speaks rmw_zenoh on the runtime's Zenoh session, and this transport has none")
        c = self.config
        self.ros = RosEndpoints(bus.session, c, bus.inbox.wake)
        log.info("bridging robot %s: ROS %s (domain %d) -> %s; permit -> %s; stop/enable services %s / %s", self.robot, c.joints_topic,
                 c.domain_id, self.keys.joints(self.robot), c.permit_topic, c.stop_service or "-", c.enable_service or "-")
        return []

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        if inp.key == self.keys.permit(self.robot):  # counted and logged by the runtime: no permit, false
            return self._out(self.core.on_bad_permit(now_ns))
        return []

    def advance(self, now_ns: int) -> Outputs:
        ros, core = self.ros, self.core
        outs: Outputs = []
        if ros is None:
            return outs
        while ros.joints:
            recv_ns, payload, attachment = ros.joints.popleft()
            outs += self._out(core.on_ros_joints(payload, attachment, recv_ns))
        while ros.replies:
            call_id, cdr, error = ros.replies.popleft()
            outs += self._out(core.on_service_reply(call_id, cdr, error, now_ns))
        return outs + self._out(core.on_tick(now_ns))

    def stop(self, now_ns: int) -> Outputs:
        if self.ros is not None:
            self.ros.node.close()
            self.ros = None
        return []

    def summary(self) -> str:
        c = self.core
        return (f"robot {self.robot}: {c.counters['received']} ROS joint samples received, {c.counters['published']} published, "
                f"dropped {c.errors or 'none'}, {c.seq_gaps} sequence gaps; calls ok {c.calls_ok}, failed {c.calls_failed}")

    # ------------------------------------------------------------------ internals

    def _out(self, out: CoreOutputs) -> Outputs:
        """The core's outputs in its order: plcsafe joints and status, then (once those went out)
        the ROS samples, service calls and fault lines."""
        k = self.keys
        outs: Outputs = [(k.joints(self.robot), js, QoS.SAFETY) for js in out.joints]
        outs += [(k.status(self.robot), st, QoS.STATE) for st in out.status]
        if out.ros or out.calls or out.faults:
            outs.append(lambda now_ns: self._ros_side(out))
        return outs

    def _ros_side(self, out: CoreOutputs) -> Outputs:
        ros = self.ros
        if ros is None:  # stopped already
            return []
        for sample in out.ros:
            ros.pubs[sample.topic].put(sample.msg)
        for call in out.calls:
            log.info("robot %s: calling %s service %s", self.robot, call.kind, call.service)
            ros.call(call.call_id, call.service, self.config.service_timeout_ns / 1e9)
        for fault in out.faults:
            log.error("%s", fault)
        return []

    def _report_errors(self, now_ns: int) -> Outputs:
        for cause, n in self.core.errors.items():
            if n != self._logged.get(cause, 0):
                self._logged[cause] = n
                if cause.startswith("permit_"):
                    log.warning("robot %s: %d permits refused so far as %s (each one a false on the ROS side)", self.robot, n, cause[7:])
                else:
                    log.warning("robot %s: dropped %d ROS joint samples so far as %s (no joints published for them: the watchdogs stop the robot)",
                                self.robot, n, cause)
        return []
