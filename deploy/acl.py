"""Who may say what on a cell's bus: the router's Zenoh access control, from the cell and the
certificates issued.

A subject is a certificate common name ``<role>.<name>`` (``arbiter.main``, ``driver.plc-blue``).
Everything is denied unless a rule below allows it (``default_permission = deny``):

- every listed identity may subscribe (``declare_subscriber``, liveliness subscribers and
  queries, anywhere) and is sent what others publish;
- each role may publish (``put``) only its own keys, per sensor or robot where the key names
  one: ``planner.plc-blue`` only ``sensor/plc-blue/curtain``, ``bridge.gp4-a1`` only
  ``robot/gp4-a1/joints`` and ``status``; only an ``arbiter`` puts permits and reset replies,
  only an ``operator`` reset requests;
- each may declare only its own liveliness token (``alive/<service>/<name>``), so that no one
  else can stand in for a driver or a planner the arbiter watches;
- the bridge of a robot on ROS 2 (``source = "ros2"``) may also put its ROS topics
  (``<domain>/<ns>/plcsafe/**``), declare its node's rmw_zenoh tokens
  (``@ros2_lv/<domain>/*/*/*/*/*/<ns>/plcsafe_bridge/**``) and query its stop/enable services;
  the simulator, when it plays such a robot, its JointState topic, its controller node's tokens
  and its services; real ROS nodes are outside this table: they join through their host's
  router, which holds a router identity (docs/ros2_bridge.md);
- a ``router`` (a host's own router relaying its clients to the central one) may do anything:
  the host router enforces the same rules on its own clients.

A revoked or unknown common name is in no subject, so it can do nothing, even with a valid
certificate (Zenoh checks no revocation list: see docs/security.md).

Pure: takes ids and returns the JSON-ready ``access_control`` section; no files, no zenoh.
A new key some service publishes needs its line in ``ROLE_PUTS`` (the router drops it otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

from common import rmw_zenoh as rz
from common.keys import Keys, check_id

# role -> the service name in its liveliness token (None: a tool, not a watched service)
ROLE_SERVICE: dict[str, str | None] = {
    "router": None,
    "arbiter": "stop_arbiter",
    "planner": "curtain_planner",
    "driver": "plc_driver",
    "sim": "testbed_sim",
    "bridge": "robot_bridge",
    "reconstructor": "reconstructor",
    "operator": None,
    "observer": None,
}
ROLES = tuple(ROLE_SERVICE)
# roles whose name is a sensor or a robot of the cell
SENSOR_ROLES = ("planner", "driver")
ROBOT_ROLES = ("bridge",)
# liveliness tokens the tools declare (common.inspect, deploy.observe, the reset command):
# nothing watches them for safety
TOOL_TOKENS = ("**/alive/echo/*", "**/alive/observer/*", "**/alive/plcsafe_reset/*", "**/alive/recorder/*", "**/alive/view/*")

# the ROS node name of the simulator's ROS 2 robots (services/testbed_sim/ros2.py)
SIM_ROS_NODE = "testbed_sim_controller"

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class Ros2Ids:
    """What the ACL needs of a robot bridged from ROS 2: where its bridge speaks rmw_zenoh."""

    robot: str
    domain_id: int
    namespace: str  # the bridge's ROS namespace ('/gp4_b2')
    services: tuple[str, ...] = ()  # the stop/enable services it calls
    topic: str = ""  # the robot's JointState topic (put by the simulator when it plays the robot)

    def puts(self) -> list[str]:
        """The bridge's ROS topics: everything under ``<domain>/<ns>/plcsafe``."""
        return [f"{self.domain_id}/{self.namespace.strip('/')}/plcsafe/**"]

    def tokens(self) -> list[str]:
        """The bridge node's rmw_zenoh tokens (its node and each of its entities)."""
        return [f"@ros2_lv/{self.domain_id}/*/*/*/*/*/{rz.mangle(self.namespace)}/{rz.BRIDGE_NODE}/**"]

    def queries(self) -> list[str]:
        """The service keys it may query (any type hash, so a hash mismatch shows as no reply)."""
        return [f"{self.domain_id}/{s.strip('/')}/**" for s in self.services]

    def sim_puts(self) -> list[str]:
        """What the simulator puts playing this robot's ROS driver: its JointState topic."""
        return [f"{self.domain_id}/{self.topic.strip('/')}/**"] if self.topic else []

    def sim_tokens(self) -> list[str]:
        """The tokens of the simulator's controller node for this robot."""
        return [f"@ros2_lv/{self.domain_id}/*/*/*/*/*/{rz.mangle(self.namespace)}/{SIM_ROS_NODE}/**"]


@dataclass(frozen=True)
class CellIds:
    """What the ACL needs of a cell: its key prefix, robot ids and sensor ids (and, per robot
    bridged from ROS 2, its ROS side)."""

    prefix: str
    robots: tuple[str, ...]
    sensors: tuple[str, ...]
    ros2: tuple[Ros2Ids, ...] = ()

    def ros2_of(self, robot: str) -> Ros2Ids | None:
        return next((r for r in self.ros2 if r.robot == robot), None)

    @property
    def keys(self) -> Keys:
        return Keys(self.prefix)


def split_cn(cn: str) -> tuple[str, str]:
    """(role, name) of a common name ``role.name``; ValueError for anything else."""
    role, sep, name = cn.partition(".")
    if not sep or role not in ROLE_SERVICE:
        raise ValueError(f"common name {cn!r}: expected ROLE.NAME with ROLE one of {', '.join(ROLES)}")
    check_id(f"{role} name", name)
    return role, name


def check_identity(cell: CellIds, role: str, name: str) -> str:
    """The common name of role and name, checked against the cell (a planner's or a driver's
    name is one of its sensors, a bridge's one of its robots). ValueError saying what fits."""
    if role not in ROLE_SERVICE:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    check_id(f"{role} name", name)
    if role in SENSOR_ROLES and name not in cell.sensors:
        raise ValueError(f"{role} {name!r}: a {role} is named after its sensor, one of {', '.join(cell.sensors)}")
    if role in ROBOT_ROLES and name not in cell.robots:
        raise ValueError(f"{role} {name!r}: a bridge is named after its robot, one of {', '.join(cell.robots)}")
    return f"{role}.{name}"


def _arbiter(k: Keys, cell: CellIds, _name: str) -> list[str]:
    return [k.permit(r) for r in cell.robots] + [k.arbiter_state, k.arbiter_incident, k.arbiter_reset_reply]


def _sim(k: Keys, cell: CellIds, _name: str) -> list[str]:
    return ([key for r in cell.robots for key in (k.joints(r), k.status(r))] + [k.sim_world, k.sim_intrusion]
            + [key for ros in cell.ros2 for key in ros.sim_puts()])


def _reconstructor(k: Keys, cell: CellIds, _name: str) -> list[str]:
    return [k.cloud(s) for s in cell.sensors] + [k.pose(s) for s in cell.sensors] + [k.map, k.static_map]


# role -> the keys an identity of that role may put
ROLE_PUTS: dict[str, Callable[[Keys, CellIds, str], list[str]]] = {
    "router": lambda k, cell, name: ["**"],
    "arbiter": _arbiter,
    "planner": lambda k, cell, sensor: [k.curtain(sensor)],
    "driver": lambda k, cell, sensor: [k.detections(sensor), k.health(sensor), k.frame(sensor), k.raw_frame(sensor)],
    "sim": _sim,
    "bridge": lambda k, cell, robot: [k.joints(robot), k.status(robot)] + (r.puts() if (r := cell.ros2_of(robot)) else []),
    "reconstructor": _reconstructor,
    "operator": lambda k, cell, name: [k.arbiter_reset],
    "observer": lambda k, cell, name: [],
}


def tokens_of(cell: CellIds, role: str, name: str) -> list[str]:
    """The liveliness tokens an identity of a role other than router may declare."""
    service = ROLE_SERVICE[role]
    if not service:
        return list(TOOL_TOKENS)
    ros = cell.ros2_of(name) if role in ROBOT_ROLES else None
    extra = ros.tokens() if ros else [key for r in cell.ros2 for key in r.sim_tokens()] if role == "sim" else []
    return [cell.keys.alive(service, name)] + extra


def render_acl(cell: CellIds, identities: Iterable[str]) -> dict[str, Any]:
    """The ``access_control`` section for a router of the cell, allowing the given common
    names (every other one is denied everything)."""
    cns = sorted(set(identities))
    # '**' matches no chunk starting with '@': rmw_zenoh's graph tokens need their own line
    everywhere = ["**", "@ros2_lv/**"] if cell.ros2 else ["**"]
    rules: list[dict[str, Any]] = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], "key_exprs": everywhere},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token", "reply"], "key_exprs": everywhere},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    if cns:
        subjects.append({"id": "certified", "cert_common_names": cns})
        policies.append({"id": "certified may subscribe", "rules": ["subscribe", "deliver"], "subjects": ["certified"]})
    for cn in cns:
        role, name = split_cn(cn)
        own: list[str] = []
        if role == "router":
            rules.append({"id": f"relay {cn}", "permission": "allow", "flows": ["ingress", "egress"],
                          "messages": list(ALL_MESSAGES), "key_exprs": ["**"]})
            own.append(f"relay {cn}")
        else:
            puts = ROLE_PUTS[role](cell.keys, cell, name)
            if puts:
                rules.append({"id": f"put {cn}", "permission": "allow", "flows": ["ingress"], "messages": ["put"], "key_exprs": puts})
                own.append(f"put {cn}")
            rules.append({"id": f"token {cn}", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                          "key_exprs": tokens_of(cell, role, name)})
            own.append(f"token {cn}")
            ros = cell.ros2_of(name) if role in ROBOT_ROLES else None
            if ros and ros.queries():  # a ROS 2 bridge calls its robot's stop/enable services
                rules += [{"id": f"query {cn}", "permission": "allow", "flows": ["ingress"], "messages": ["query"], "key_exprs": ros.queries()},
                          {"id": f"see services {cn}", "permission": "allow", "flows": ["egress"], "messages": ["declare_queryable"], "key_exprs": ros.queries()}]
                own += [f"query {cn}", f"see services {cn}"]
            served = [key for r in cell.ros2 for key in r.queries()] if role == "sim" else []
            if served:  # ... which the simulator serves when it plays the robot
                rules += [{"id": f"serve {cn}", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable", "reply"], "key_exprs": served},
                          {"id": f"answer {cn}", "permission": "allow", "flows": ["egress"], "messages": ["query"], "key_exprs": served}]
                own += [f"serve {cn}", f"answer {cn}"]
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "rules": own, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
