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

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class CellIds:
    """What the ACL needs of a cell: its key prefix, robot ids and sensor ids."""

    prefix: str
    robots: tuple[str, ...]
    sensors: tuple[str, ...]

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
    return [key for r in cell.robots for key in (k.joints(r), k.status(r))] + [k.sim_world, k.sim_intrusion]


def _reconstructor(k: Keys, cell: CellIds, _name: str) -> list[str]:
    return [k.cloud(s) for s in cell.sensors] + [k.map, k.static_map]


# role -> the keys an identity of that role may put
ROLE_PUTS: dict[str, Callable[[Keys, CellIds, str], list[str]]] = {
    "router": lambda k, cell, name: ["**"],
    "arbiter": _arbiter,
    "planner": lambda k, cell, sensor: [k.curtain(sensor)],
    "driver": lambda k, cell, sensor: [k.detections(sensor), k.health(sensor), k.frame(sensor), k.raw_frame(sensor)],
    "sim": _sim,
    "bridge": lambda k, cell, robot: [k.joints(robot), k.status(robot)],
    "reconstructor": _reconstructor,
    "operator": lambda k, cell, name: [k.arbiter_reset],
    "observer": lambda k, cell, name: [],
}


def tokens_of(cell: CellIds, role: str, name: str) -> list[str]:
    """The liveliness tokens an identity of a role other than router may declare."""
    service = ROLE_SERVICE[role]
    return [cell.keys.alive(service, name)] if service else list(TOOL_TOKENS)


def render_acl(cell: CellIds, identities: Iterable[str]) -> dict[str, Any]:
    """The ``access_control`` section for a router of the cell, allowing the given common
    names (every other one is denied everything)."""
    cns = sorted(set(identities))
    rules: list[dict[str, Any]] = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], "key_exprs": ["**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token", "reply"], "key_exprs": ["**"]},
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
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "rules": own, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
