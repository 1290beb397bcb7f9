"""Writing a calibrated sensor pose into a cell file, keeping everything else as written.

The file is edited as a TOML document (tomlkit), not re-serialised: comments, blank lines,
key order, inline tables and the other sensors stay byte for byte; only the sensor's
``xyz_m`` and ``rpy_deg`` values change (a comment on their lines stays too). The new text is
validated with the project's own loader (``common.config.load_cell``, the one the planner
and every service use) before anything is written, and written atomically.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import tomlkit
from scipy.spatial.transform import Rotation

from common.config import load_cell
from common.errors import ConfigError

XYZ_DECIMALS = 4  # 0.1 mm
RPY_DECIMALS = 4  # 0.0001 deg: 7 um at 4 m


def rpy_deg_from_matrix(rot: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw in degrees (the cell file's convention, R = Rz·Ry·Rx) of a (3, 3) rotation."""
    yaw, pitch, roll = Rotation.from_matrix(np.asarray(rot, dtype=np.float64)).as_euler("ZYX")
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _array_like(old: object, values: list[float]) -> tomlkit.items.Array:
    new = tomlkit.array()
    new.extend(values)
    if isinstance(old, tomlkit.items.Item):
        new.trivia.comment_ws = old.trivia.comment_ws
        new.trivia.comment = old.trivia.comment
        new.trivia.trail = old.trivia.trail
    return new


def with_sensor_pose(text: str, sensor_id: str, world_from_sensor: np.ndarray, *, path: str = "<cell>") -> str:
    """The cell file's text with sensor ``sensor_id``'s pose set to world_from_sensor (4, 4).
    ConfigError when the file has no such sensor."""
    pose = np.asarray(world_from_sensor, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"world_from_sensor must be a finite (4, 4) transform, got shape {pose.shape}")
    doc = tomlkit.parse(text)
    sensors = doc.get("sensors")
    table = next((s for s in (sensors or []) if s.get("id") == sensor_id), None)
    if table is None:
        ids = [s.get("id") for s in (sensors or [])]
        raise ConfigError(path, "sensors", sensor_id, f"a sensor id of this cell, one of {ids}")
    xyz = [round(float(v), XYZ_DECIMALS) + 0.0 for v in pose[:3, 3]]
    rpy = [round(v, RPY_DECIMALS) + 0.0 for v in rpy_deg_from_matrix(pose[:3, :3])]
    table["xyz_m"] = _array_like(table.get("xyz_m"), xyz)
    table["rpy_deg"] = _array_like(table.get("rpy_deg"), rpy)
    return tomlkit.dumps(doc)


def write_sensor_pose(cell_path: str | Path, sensor_id: str, world_from_sensor: np.ndarray, out_path: str | Path | None = None) -> Path:
    """Write the cell file with the sensor's new pose to ``out_path`` (default: in place).
    The result is loaded with ``load_cell`` first; a ConfigError leaves every file as it was.
    Returns the path written."""
    src = Path(cell_path)
    dst = Path(out_path) if out_path is not None else src
    try:
        text = src.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(src, "<file>", str(src), f"a readable cell TOML file ({exc.strerror})") from None
    new = with_sensor_pose(text, sensor_id, world_from_sensor, path=str(src))
    dst.parent.mkdir(parents=True, exist_ok=True)
    # Validated next to the destination, so that a relative URDF path resolves as it will there.
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".toml", dir=dst.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(new)
        cell = load_cell(tmp)
        cell.robot_models  # noqa: B018 - the URDFs resolve from there
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return dst
