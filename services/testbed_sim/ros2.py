"""The simulator's ROS 2 robots: a cell robot with ``source = "ros2"`` is played as a ROS 2
controller on rmw_zenoh would be, not as a plcsafe one.

Per such robot a ROS node ``<ns>/testbed_sim_controller`` (its rmw_zenoh tokens declared):

- publishes ``sensor_msgs/msg/JointState`` on the robot's ``ros2.topic`` (the joint names its
  ``ros2.joint_names`` map, URDF names otherwise), with rmw_zenoh's key, attachment and CDR —
  and no plcsafe JointState or RobotStatus (the bridge publishes those);
- obeys the bridge's ``<ns>/plcsafe/permit`` (``std_msgs/msg/Bool``): each True is good for the
  permit timeout, a False (or a Bool that fails to decode) stops it. The Bool carries no
  signature: the bridge verified the arbiter's before it said True (services/ros2_bridge/core.py);
- serves ``ros2.stop_service`` / ``ros2.enable_service`` (``std_srvs/srv/Trigger``) when the cell
  names them: after a stop it ignores the permit until an enable, as a controller that cannot
  read permits would.

Zenoh callbacks append to deques and wake the loop (never block in a callback); the loop calls
:meth:`Ros2Robots.drain` and :meth:`Ros2Robots.publish`.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any, Callable

import numpy as np

from common import rmw_zenoh as rz
from common.bus import SAFETY
from common.config import Cell
from common.messages import JointState
from common.rmw_node import RmwNode, reply

log = logging.getLogger("plcsafe.testbed_sim")

NODE = "testbed_sim_controller"  # deploy/acl.py SIM_ROS_NODE allows its tokens


class Ros2Robots:
    """The ROS side of the cell's ROS 2 robots (see the module docstring)."""

    def __init__(self, session: Any, cell: Cell, wake: Callable[[], None]):
        self.robots = [r for r in cell.robots if r.source == "ros2" and r.ros2 is not None]
        self.inbox: deque = deque()  # (robot, recv_ns, kind, value)
        self.held = {r.id: False for r in self.robots}  # stopped through the stop service
        self.nodes: list[RmwNode] = []
        self.pubs: dict[str, Any] = {}
        self.names: dict[str, list[str]] = {}
        self.bad_permits = 0
        for rc in self.robots:
            ros = rc.ros2
            node = RmwNode(session, ros.domain_id, ros.ros_namespace, NODE)
            self.nodes.append(node)
            urdf_to_ros = {u: r for r, u in ros.joint_names.items()}
            self.names[rc.id] = [urdf_to_ros.get(j, j) for j in cell.robot_models[rc.id].joint_names]
            self.pubs[rc.id] = node.publisher(ros.topic, rz.JOINT_STATE, SAFETY)

            def on_permit(recv_ns: int, payload: bytes, _att: Any, rid: str = rc.id) -> None:
                self.inbox.append((rid, recv_ns, "permit", payload))
                wake()

            node.subscribe(rz.bridge_topic(ros.ros_namespace, "permit"), rz.BOOL, on_permit)
            for kind, service in (("stop", ros.stop_service), ("enable", ros.enable_service)):
                if service:
                    def on_query(query: Any, rid: str = rc.id, kind: str = kind) -> None:
                        self.inbox.append((rid, 0, kind, None))
                        reply(query, rz.trigger_response(True, f"{kind} {rid}"))
                        wake()

                    node.serve(service, rz.TRIGGER, on_query)

    def drain(self, on_permit: Callable[[str, bool, int], None]) -> None:
        """Hand every permit Bool that arrived to ``on_permit(robot, allowed, recv_ns)``
        (:meth:`SimCore.on_ros_permit`)."""
        while self.inbox:
            rid, recv_ns, kind, payload = self.inbox.popleft()
            if kind == "stop":
                self.held[rid] = True
                continue
            if kind == "enable":
                self.held[rid] = False
                continue
            try:
                allowed = bool(rz.deserialize(rz.BOOL, payload).data)
            except rz.RosWireError:
                self.bad_permits += 1
                allowed = False
            on_permit(rid, allowed and not self.held[rid], recv_ns)

    def publish(self, js: JointState) -> None:
        """A robot's joints as its ROS driver would put them."""
        msg = rz.message(
            rz.JOINT_STATE, header=rz.message("std_msgs/msg/Header", stamp=rz.stamp(js.stamp_ns), frame_id=""),
            name=self.names[js.robot], position=np.asarray(js.position, dtype=np.float64),
            velocity=np.asarray(js.velocity, dtype=np.float64), effort=np.zeros(0, dtype=np.float64),
        )
        self.pubs[js.robot].put(msg, stamp_ns=js.stamp_ns)

    def close(self) -> None:
        if self.bad_permits:
            log.warning("ROS robots: %d permit Bools failed to decode (each taken as a stop)", self.bad_permits)
        for node in self.nodes:
            node.close()
