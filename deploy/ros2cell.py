"""A cell file with some robots switched to ``source = "ros2"`` (for ``plcsafe demo --ros2``, tests).

``write_ros2_cell(src, robots, out)`` copies a cell TOML, keeping its comments (tomlkit), and
gives each named robot a ``ros2`` table: topic ``/<robot>/joint_states`` with '-' written '_'
(``/gp4_b2/joint_states``), domain 0, and optionally the stop/enable services ``<ns>/stop`` and
``<ns>/enable``. The result is validated with ``load_cell`` before it is returned.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from common.config import BUILTIN_URDFS, CELLS_DIR, Cell, load_cell


def ros2_namespace(robot_id: str) -> str:
    """The default ROS namespace of a robot id (ROS names allow no '-')."""
    return "/" + robot_id.replace("-", "_").replace(".", "_")


def write_ros2_cell(src: str | Path, robots: Iterable[str], out: str | Path, *, services: bool = False, domain_id: int = 0) -> Cell:
    """Write ``out``: the cell ``src`` with ``robots`` bridged from ROS 2; returns it loaded."""
    import tomlkit

    src = Path(src)
    if not src.exists() and not src.suffix:
        src = CELLS_DIR / f"{src.name}.toml"
    doc = tomlkit.parse(src.read_text(encoding="utf-8"))
    wanted = list(robots)
    found = set()
    for table in doc["robots"]:
        rid = table["id"]
        if table.get("urdf", "gp4") not in BUILTIN_URDFS:  # keep it pointing at the same file from out's folder
            table["urdf"] = str((src.parent / table["urdf"]).resolve())
        if rid not in wanted:
            continue
        found.add(rid)
        ns = ros2_namespace(rid)
        ros = tomlkit.table()
        ros["topic"] = f"{ns}/joint_states"
        ros["domain_id"] = domain_id
        if services:
            ros["stop_service"] = f"{ns}/stop"
            ros["enable_service"] = f"{ns}/enable"
        table["source"] = "ros2"
        table["ros2"] = ros
    missing = [r for r in wanted if r not in found]
    if missing:
        raise ValueError(f"{src}: no robot {missing}; robots are {[t['id'] for t in doc['robots']]}")
    out = Path(out)
    out.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return load_cell(out)
