"""The one place that builds plcsafe's key expressions. Nothing else spells a key.

Every key lives under the cell prefix (default ``plcsafe/<cell>``), for example
``plcsafe/testbed/robot/gp4-a1/joints``. See docs/protocol.md for what each carries.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_id(kind: str, value: str) -> str:
    """Validate a robot/sensor/service id: one key chunk, no wildcards or slashes."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{kind} id {value!r} must match {_ID.pattern} (one key chunk, no '/', '*', '$' or '#')")
    return value


def default_prefix(cell: str) -> str:
    """The default key prefix of a cell."""
    return f"plcsafe/{check_id('cell', cell)}"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one cell."""

    prefix: str

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/") or "*" in self.prefix:
            raise ValueError(f"key prefix {self.prefix!r} must be non-empty, without leading/trailing '/' or wildcards")

    def _k(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    # robots
    def joints(self, robot: str) -> str:
        return self._k("robot", check_id("robot", robot), "joints")

    def status(self, robot: str) -> str:
        return self._k("robot", check_id("robot", robot), "status")

    def permit(self, robot: str) -> str:
        return self._k("robot", check_id("robot", robot), "permit")

    # sensors
    def curtain(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "curtain")

    def detections(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "detections")

    def frame(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "frame")

    def raw_frame(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "raw")

    def health(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "health")

    def cloud(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "cloud")

    def pose(self, sensor: str) -> str:
        return self._k("sensor", check_id("sensor", sensor), "pose")

    # workstation
    @property
    def map(self) -> str:
        return self._k("map")

    @property
    def static_map(self) -> str:
        return self._k("map", "static")

    # arbiter
    @property
    def arbiter_state(self) -> str:
        return self._k("arbiter", "state")

    @property
    def arbiter_incident(self) -> str:
        return self._k("arbiter", "incident")

    @property
    def arbiter_reset(self) -> str:
        return self._k("arbiter", "reset")

    @property
    def arbiter_reset_reply(self) -> str:
        return self._k("arbiter", "reset", "reply")

    # simulation
    @property
    def sim_world(self) -> str:
        return self._k("sim", "world")

    @property
    def sim_intrusion(self) -> str:
        return self._k("sim", "intrusion")

    # liveliness
    def alive(self, service: str, node_id: str) -> str:
        return self._k("alive", check_id("service", service), check_id("node", node_id))

    def alive_of(self, service: str) -> str:
        """Wildcard over every live instance of a service."""
        return self._k("alive", check_id("service", service), "*")

    @property
    def everything(self) -> str:
        return self._k("**")

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(service, node_id) of a liveliness key of this cell, or None."""
        head = self._k("alive") + "/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None
