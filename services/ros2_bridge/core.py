"""The ROS 2 bridge's pure core: one robot's rmw_zenoh JointState in, plcsafe messages out, and back.

- ``on_ros_joints(payload, attachment, now_ns)``: a sample from the robot's JointState topic
  (CDR + rmw_zenoh attachment) becomes a plcsafe :class:`JointState` with the URDF's joint names
  in the URDF's order, stamped with the ROS header's stamp (the attachment's source timestamp
  when the header has none). Anything malformed — attachment, CDR, lengths, a URDF joint
  missing, NaN — is counted under its cause and dropped, and nothing is published for it: the
  planner's and the arbiter's joint watchdogs turn the silence into a stop. Joints the URDF does
  not have (a gripper's) are ignored. A controller that sends no velocities gets them by finite
  difference over its last two samples (the first such sample is held back).
- ``on_permit(permit, now_ns)``: the arbiter's permit for this robot becomes a ROS
  ``std_msgs/msg/Bool`` (allowed) and a ``std_msgs/msg/String`` (the reason). The Bool carries
  no signature, so the bridge is the robot side that checks the arbiter's: only a permit its
  :class:`common.signing.PermitVerifier` accepts (signed by a trusted permit key, for this robot,
  newer than the last, not expired) can become ``true``; any other is a withdrawal (``false``,
  the reason says why, counted under ``permit_<refusal>``). An edge
  (granted -> withdrawn or back) asks for a call of the robot's stop or enable service.
  ``on_tick`` withdraws on the ROS side a permit whose ``valid_until_ns`` passed unrenewed.
- ``on_service_reply`` / ``on_tick``: a stop call that fails, times out or answers
  ``success: false`` is a fault: logged loudly by the node, counted, and the robot's
  :class:`RobotStatus` says ``fault`` until a stop call succeeds (the stop is called again every
  0.5 s or service timeout, whichever is longer) — the arbiter stops (and keeps stopped) a robot
  whose status is a fault, and its state says the robot's stop path failed.
- ``on_arbiter_state`` / ``on_incident``: this robot's arbiter state and incidents become
  ``diagnostic_msgs/msg/DiagnosticStatus`` (docs/ros2_bridge.md lists the fields).

Every ``on_*`` returns :class:`Outputs` (plcsafe messages, ROS samples, service calls), time is
always passed in. Never imports zenoh; the node publishes what it is handed, in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Optional

import numpy as np

from common import rmw_zenoh as rz
from common.config import Cell
from common.errors import ConfigError, DecodeError
from common.keys import Keys
from common.messages import ArbiterState, Incident, JointState, Permit, RobotStatus
from common.signing import PermitVerifier, Trusted

if TYPE_CHECKING:
    from common.robot import RobotModel

__all__ = ["BridgeConfig", "BridgeCore", "Outputs", "RosSample", "ServiceCall", "NODE_NAME", "MOVING_MPS"]

NODE_NAME = rz.BRIDGE_NODE
# Below this bound on the arm's fastest point the bridge reports the robot stopped.
MOVING_MPS = 0.005
STATUS_PERIOD_NS = 100_000_000  # RobotStatus at 10 Hz besides every change, as the simulator
STOP_RETRY_NS = 500_000_000  # a failed stop call is repeated at most this often
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2  # diagnostic_msgs/msg/DiagnosticStatus levels


@dataclass(frozen=True)
class BridgeConfig:
    """One robot's bridge, from the cell (immutable, built once)."""

    robot: str
    cell: str  # the cell's name: part of what the arbiter signs
    domain_id: int
    joints_topic: str
    namespace: str
    urdf_joints: tuple[str, ...]
    ros_to_urdf: dict[str, str]
    stop_service: str
    enable_service: str
    service_timeout_ns: int

    @classmethod
    def from_cell(cls, cell: Cell, robot_id: str) -> "BridgeConfig":
        """The bridge of a robot whose ``source`` is ``"ros2"``; ConfigError for any other."""
        rc = cell.robot(robot_id)
        if rc.source != "ros2" or rc.ros2 is None:
            raise ConfigError(cell.path, f"robots[{robot_id}].source", rc.source, 'a robot bridged from ROS 2 says source = "ros2" and has a ros2 table')
        ros = rc.ros2
        model = cell.robot_models[robot_id]
        return cls(
            robot=robot_id, cell=cell.name, domain_id=ros.domain_id, joints_topic=ros.topic, namespace=ros.ros_namespace,
            urdf_joints=tuple(model.joint_names), ros_to_urdf=dict(ros.joint_names),
            stop_service=ros.stop_service, enable_service=ros.enable_service,
            service_timeout_ns=int(ros.service_timeout_s * 1e9),
        )

    def topic(self, leaf: str) -> str:
        """A topic of the bridge under the robot's namespace: ``<ns>/plcsafe/<leaf>``."""
        return rz.bridge_topic(self.namespace, leaf)

    @property
    def permit_topic(self) -> str:
        return self.topic("permit")

    @property
    def reason_topic(self) -> str:
        return self.topic("permit_reason")

    @property
    def state_topic(self) -> str:
        return self.topic("state")

    @property
    def incident_topic(self) -> str:
        return self.topic("incident")

    def outputs(self) -> list[tuple[str, str]]:
        """(topic, ROS type) of everything the bridge publishes on the ROS side."""
        return [(self.permit_topic, rz.BOOL), (self.reason_topic, rz.STRING),
                (self.state_topic, rz.DIAGNOSTIC_STATUS), (self.incident_topic, rz.DIAGNOSTIC_STATUS)]

    def key(self, topic: str, ros_type: str) -> str:
        return rz.topic_key(self.domain_id, topic, ros_type)


@dataclass(frozen=True)
class RosSample:
    """A ROS sample to put: on ``topic`` (a ROS name), of ``ros_type``, the message object."""

    topic: str
    ros_type: str
    msg: Any


@dataclass(frozen=True)
class ServiceCall:
    """A std_srvs/srv/Trigger call to make: ``kind`` says why (stop on withdrawal, enable on grant)."""

    call_id: int
    kind: Literal["stop", "enable"]
    service: str


@dataclass
class Outputs:
    """What one ``on_*`` hands the node, published in this order: joints, status, ROS, calls."""

    joints: list[JointState] = field(default_factory=list)
    status: list[RobotStatus] = field(default_factory=list)
    ros: list[RosSample] = field(default_factory=list)
    calls: list[ServiceCall] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)  # to be logged at ERROR by the node

    def __bool__(self) -> bool:
        return bool(self.joints or self.status or self.ros or self.calls or self.faults)


@dataclass
class _Call:
    kind: str
    service: str
    sent_ns: int


class BridgeCore:
    """The bridge of one robot (see the module docstring)."""

    def __init__(self, config: BridgeConfig, keys: Keys, model: Optional["RobotModel"] = None, *, trusted: Trusted):
        """``trusted``: the arbiter's public permit keys (a Keyring, or the cell's KeyDir)."""
        self.config, self.keys, self.model = config, keys, model
        self.verifier = PermitVerifier(config.cell, config.robot, trusted)
        self.counters: dict[str, int] = {"received": 0, "published": 0}
        self.errors: dict[str, int] = {}
        self.seq_gaps = 0
        self._last_ros_seq: dict[bytes, int] = {}
        self._prev: Optional[tuple[int, np.ndarray]] = None  # (stamp_ns, q) for finite differences
        self._seq = 0
        self._status_seq = 0
        self._allowed: Optional[bool] = None  # the last permit as published on the ROS side
        self._valid_until_ns = 0
        self._calls: dict[int, _Call] = {}
        self._next_call = 0
        self.stop_fault: Optional[str] = None
        self._mode: Optional[str] = None
        self._speed_mps = 0.0
        self._status_due_ns = 0
        self.calls_failed = 0
        self.calls_ok = 0
        self._retry_ns = 0  # when to call a stop that failed again

    # ------------------------------------------------------------------ ROS -> plcsafe

    def _reject(self, cause: str) -> Outputs:
        self.errors[cause] = self.errors.get(cause, 0) + 1
        return Outputs()

    def on_ros_joints(self, payload: bytes, attachment: Optional[bytes], now_ns: int) -> Outputs:
        """A sample of the robot's JointState topic; see the module docstring. Never raises."""
        self.counters["received"] += 1
        try:
            att = rz.Attachment.decode(attachment)
        except DecodeError:
            return self._reject("attachment")
        last = self._last_ros_seq.get(att.gid)  # samples lost on the way (not those dropped here)
        if last is not None and att.sequence_number > last + 1:
            self.seq_gaps += att.sequence_number - last - 1
        self._last_ros_seq[att.gid] = att.sequence_number
        try:
            ros = rz.deserialize(rz.JOINT_STATE, payload)
        except DecodeError:
            return self._reject("cdr")
        names = list(ros.name)
        position = np.asarray(ros.position, dtype=np.float64)
        velocity = np.asarray(ros.velocity, dtype=np.float64)
        if position.shape != (len(names),) or velocity.shape not in ((0,), (len(names),)) or len(set(names)) != len(names):
            return self._reject("lengths")
        where = {self.config.ros_to_urdf.get(n, n): i for i, n in enumerate(names)}
        try:
            index = np.array([where[j] for j in self.config.urdf_joints], dtype=np.intp)
        except KeyError:
            return self._reject("missing_joint")
        q = position[index]
        stamp_ns = int(ros.header.stamp.sec) * 1_000_000_000 + int(ros.header.stamp.nanosec)
        if stamp_ns <= 0:
            stamp_ns = att.source_timestamp_ns
        if not np.isfinite(q).all():
            return self._reject("not_finite")
        if velocity.size:
            qdot = velocity[index]
            self._prev = (stamp_ns, q)
        else:  # no velocities sent: the finite difference over the last two samples
            prev, self._prev = self._prev, (stamp_ns, q)
            if prev is None or stamp_ns <= prev[0]:
                return self._reject("no_velocity_yet")
            qdot = (q - prev[1]) / ((stamp_ns - prev[0]) / 1e9)
        if not np.isfinite(qdot).all():
            return self._reject("not_finite")
        js = JointState(stamp_ns=stamp_ns, seq=self._seq, robot=self.config.robot,
                        names=list(self.config.urdf_joints), position=q, velocity=qdot)
        self._seq += 1
        self.counters["published"] += 1
        out = Outputs(joints=[js])
        if self.model is not None:
            try:
                self._speed_mps = self.model.point_velocity_bound_mps(q, qdot)
            except ValueError:  # out of limits: the planner flags it; the status says nothing new
                pass
            self._status(now_ns, out)
        return out

    # ------------------------------------------------------------------ status

    def _mode_now(self) -> str:
        if self.stop_fault is not None:
            return "fault"
        if self._speed_mps >= MOVING_MPS:
            return "moving" if self._allowed else "stopping"
        return "stopped"

    def _status(self, now_ns: int, out: Outputs, *, force: bool = False) -> None:
        if self.model is None and self.stop_fault is None and not force:
            return
        mode = self._mode_now()
        if mode == self._mode and now_ns < self._status_due_ns and not force:
            return
        self._mode, self._status_due_ns = mode, now_ns + STATUS_PERIOD_NS
        speed = self._speed_mps if math.isfinite(self._speed_mps) else 0.0
        out.status.append(RobotStatus(stamp_ns=now_ns, seq=self._status_seq, robot=self.config.robot, mode=mode, speed_mps=speed))
        self._status_seq += 1

    # ------------------------------------------------------------------ plcsafe -> ROS

    def on_permit(self, permit: Permit | object, now_ns: int) -> Outputs:
        """A message on this robot's permit key: ``true`` only for a permit the verifier accepts
        that allows motion; anything else (forged, replayed, expired, for another robot, not a
        Permit) withdraws it."""
        verdict = self.verifier.accept(permit, now_ns)
        if verdict.refused:
            return self._refused(verdict.refused, now_ns)
        self._valid_until_ns = verdict.valid_until_ns
        return self._publish_permit(verdict.allowed, verdict.permit.reason if verdict.permit else "", now_ns)

    def on_bad_permit(self, now_ns: int) -> Outputs:
        """A message on the permit key that failed to decode: withdrawn."""
        self.verifier.refuse("undecodable")
        return self._refused("undecodable", now_ns)

    def _refused(self, reason: str, now_ns: int) -> Outputs:
        cause = f"permit_{reason}"
        self.errors[cause] = self.errors.get(cause, 0) + 1
        self._valid_until_ns = now_ns
        return self._publish_permit(False, f"permit refused ({reason}): stop", now_ns)

    def _publish_permit(self, allowed: bool, reason: str, now_ns: int) -> Outputs:
        out = Outputs(ros=[
            RosSample(self.config.permit_topic, rz.BOOL, rz.message(rz.BOOL, data=allowed)),
            RosSample(self.config.reason_topic, rz.STRING, rz.message(rz.STRING, data=reason)),
        ])
        edge = self._allowed is not None and allowed != self._allowed
        first_stop = self._allowed is None and not allowed
        self._allowed = allowed
        if (edge or first_stop) and not allowed and self.config.stop_service:
            out.calls.append(self._call("stop", self.config.stop_service, now_ns))
        elif edge and allowed and self.config.enable_service:
            out.calls.append(self._call("enable", self.config.enable_service, now_ns))
        return out

    def _call(self, kind: str, service: str, now_ns: int) -> ServiceCall:
        call_id, self._next_call = self._next_call, self._next_call + 1
        self._calls[call_id] = _Call(kind, service, now_ns)
        return ServiceCall(call_id, kind, service)  # type: ignore[arg-type]

    def on_service_reply(self, call_id: int, response_cdr: Optional[bytes], error: Optional[str], now_ns: int) -> Outputs:
        """The outcome of a call: the response's CDR, or why there is none (an error reply, no
        service answering). A stop that did not succeed is a fault."""
        call = self._calls.pop(call_id, None)
        if call is None:
            return Outputs()  # a second reply to a call already settled
        if response_cdr is not None and error is None:
            try:
                resp = rz.deserialize(f"{rz.TRIGGER}_Response", response_cdr)
            except DecodeError as exc:
                error = f"malformed response: {exc.reason}"
            else:
                if resp.success:
                    return self._call_ok(call, now_ns)
                error = f"answered success=false: {resp.message!r}"
        return self._call_failed(call, error or "no reply", now_ns)

    def _call_ok(self, call: _Call, now_ns: int) -> Outputs:
        self.calls_ok += 1
        out = Outputs()
        if call.kind == "stop" and self.stop_fault is not None:
            self.stop_fault = None
            self._status(now_ns, out, force=True)
        return out

    def _call_failed(self, call: _Call, error: str, now_ns: int) -> Outputs:
        self.calls_failed += 1
        out = Outputs()
        text = f"robot {self.config.robot}: {call.kind} service {call.service} failed: {error}"
        if call.kind == "stop":
            first = self.stop_fault is None
            self.stop_fault = text
            self._retry_ns = now_ns + max(self.config.service_timeout_ns, STOP_RETRY_NS)
            if first:
                out.faults.append(f"{text}; the robot may NOT have stopped and is reported as faulted until a stop call succeeds (retrying)")
                self._status(now_ns, out, force=True)
        else:
            out.faults.append(text)
        return out

    def on_tick(self, now_ns: int) -> Outputs:
        """Time passes: an unrenewed permit expires on the ROS side, calls time out, status."""
        out = Outputs()
        if self._allowed and now_ns >= self._valid_until_ns:
            out = self._publish_permit(False, "permit expired: no permit from the arbiter", now_ns)
        for call_id, call in list(self._calls.items()):
            if now_ns - call.sent_ns >= self.config.service_timeout_ns:
                del self._calls[call_id]
                got = self._call_failed(call, f"no reply within {self.config.service_timeout_ns / 1e9:.1f} s", now_ns)
                out.faults += got.faults
                out.status += got.status
        # a stop that failed is tried again until one succeeds (and clears the fault)
        if self.stop_fault is not None and not self._allowed and now_ns >= self._retry_ns and not any(c.kind == "stop" for c in self._calls.values()):
            out.calls.append(self._call("stop", self.config.stop_service, now_ns))
        self._status(now_ns, out)
        return out

    def next_deadline_ns(self) -> Optional[int]:
        """When ``on_tick`` has something to do next (None: nothing pending)."""
        times = [c.sent_ns + self.config.service_timeout_ns for c in self._calls.values()]
        if self.stop_fault is not None and not self._allowed and not any(c.kind == "stop" for c in self._calls.values()):
            times.append(self._retry_ns)  # (while a stop call is out, its timeout is the deadline)
        if self._allowed:
            times.append(self._valid_until_ns)
        if self.model is not None or self.stop_fault is not None:
            times.append(self._status_due_ns)
        return min(times) if times else None

    def on_arbiter_state(self, state: ArbiterState, now_ns: int) -> Outputs:
        """This robot's line of the arbiter's state as a DiagnosticStatus."""
        if self.config.robot not in state.robots:
            return Outputs()
        i = state.robots.index(self.config.robot)
        level = {"RUNNING": LEVEL_OK, "STOPPING": LEVEL_WARN}.get(state.states[i], LEVEL_ERROR)
        status = self._diagnostic(level, state.states[i], {"state": state.states[i], "cause": state.causes[i], "stamp_ns": str(state.stamp_ns)})
        return Outputs(ros=[RosSample(self.config.state_topic, rz.DIAGNOSTIC_STATUS, status)])

    def on_incident(self, incident: Incident, now_ns: int) -> Outputs:
        """One of this robot's incidents as a DiagnosticStatus (level ERROR, message = cause)."""
        if incident.robot != self.config.robot:
            return Outputs()
        values = {
            "incident_id": incident.incident_id, "cause": incident.cause, "sensor": incident.sensor,
            "first_hit_capture_ns": str(incident.first_hit_capture_ns), "detection_ns": str(incident.detection_ns),
            "permit_withdrawn_ns": str(incident.permit_withdrawn_ns), "robot_stopped_ns": str(incident.robot_stopped_ns),
            "hits": str(len(incident.hit_points_world)), "detail": incident.detail,
        }
        return Outputs(ros=[RosSample(self.config.incident_topic, rz.DIAGNOSTIC_STATUS, self._diagnostic(LEVEL_ERROR, incident.cause, values))])

    def _diagnostic(self, level: int, message: str, values: dict[str, str]) -> Any:
        kv = [rz.message("diagnostic_msgs/msg/KeyValue", key=k, value=v) for k, v in values.items()]
        return rz.message(rz.DIAGNOSTIC_STATUS, level=level, name=f"plcsafe/{self.config.robot}", message=message,
                          hardware_id=self.config.robot, values=kv)
