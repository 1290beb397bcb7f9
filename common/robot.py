"""Robot models: URDF kinematics with Pinocchio, collision primitives, and their sample points.

This is the geometry every service agrees on. A :class:`RobotModel` is built once from a URDF
(the bundled Yaskawa GP4 at :data:`GP4_URDF`, or any other) and is immutable afterwards; each
call takes a joint vector and a base pose and returns new arrays. The collision geometry is a
handful of primitives (capped cylinders, spheres, boxes) read from the URDF's ``<collision>``
elements, and each primitive carries a fixed set of surface samples, the paper's "virtual
joints", that the curtain planner projects and wraps in a convex hull.

Frames: "base" is the URDF root link (``base_link`` for the GP4); "world" is the cell frame,
related by the ``world_from_base`` pose that the caller supplies. Lengths in metres, angles in
radians; joint vectors ``q`` always hold one value per actuated joint in :attr:`RobotModel.joint_names`
order (a continuous joint is an angle here, even though Pinocchio stores it as cos/sin).

This module never imports a service, never touches the network, and never reads files other
than the URDF it is asked to load.
"""

from __future__ import annotations

import math
import pathlib
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull

from common.errors import PlcsafeError
from common.shapes import box_distance, cylinder_distance, sphere_distance

__all__ = [
    "GP4_URDF",
    "JointError",
    "Primitive",
    "RobotModel",
    "collision_points_many",
    "pose_matrix",
]

GP4_URDF: pathlib.Path = pathlib.Path(__file__).resolve().parent / "urdf" / "gp4.urdf"
"""The bundled Yaskawa GP4 description (ROS-Industrial kinematics, plcsafe collision primitives)."""

_DEFAULT_MAX_SAMPLING_ERROR_M = 0.003
_DEFAULT_POINTS_PER_M2 = 50.0


# How far past a limit a joint position may read (encoder noise at a hard stop), rad or m.
JOINT_LIMIT_TOLERANCE_RAD = 1e-3

class JointError(PlcsafeError, ValueError):
    """A joint vector that cannot be used: unknown or missing joint, NaN/inf, or out of limits.

    A :class:`~common.errors.PlcsafeError` and a ``ValueError``; on the safety path it means
    "no valid joint input" for that robot.

    Attributes:
        robot: name of the robot model that rejected the input.
        field: the joint name at fault (or ``"names"`` / ``"position_rad"`` for a malformed input).
        value: the offending value (a position in rad, a name, or a length).
    """

    def __init__(self, robot: str, field: str, value: object, message: str) -> None:
        super().__init__(message)
        self.robot = robot
        self.field = field
        self.value = value


@dataclass(frozen=True, eq=False)
class Primitive:
    """One collision primitive of a link, in the link frame.

    ``link_from_prim`` places the primitive's own frame: a sphere is centred on its origin, a
    cylinder is centred on its origin with its length along local z (the URDF convention), a box
    is centred with its full extents ``size_m`` along local x, y, z. Compared by identity
    (``eq=False``) because it holds an array.
    """

    link: str
    kind: Literal["cylinder", "sphere", "box"]
    radius_m: float
    length_m: float
    size_m: tuple[float, float, float]
    link_from_prim: np.ndarray  # (4, 4) float64, read-only


def pose_matrix(xyz_m: Sequence[float], rpy_rad: Sequence[float]) -> np.ndarray:
    """Homogeneous transform ``parent_from_x`` (4, 4) float64 from a translation and URDF roll-pitch-yaw.

    URDF convention: fixed-axis roll about x, then pitch about y, then yaw about z, i.e.
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    xyz = np.asarray(xyz_m, dtype=np.float64)
    rpy = np.asarray(rpy_rad, dtype=np.float64)
    if xyz.shape != (3,) or rpy.shape != (3,):
        raise ValueError(f"pose_matrix needs xyz_m (3,) and rpy_rad (3,), got {xyz.shape} and {rpy.shape}")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(rpy))):
        raise ValueError(f"pose_matrix got a non-finite value: xyz_m={xyz.tolist()}, rpy_rad={rpy.tolist()}")
    cr, cp, cy = np.cos(rpy)
    sr, sp, sy = np.sin(rpy)
    pose = np.eye(4)
    pose[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    pose[:3, 3] = xyz
    return pose


# ---------------------------------------------------------------------------------------------
# URDF <collision> parsing. Pinocchio can build collision geometry itself (buildGeomFromUrdf),
# but that goes through coal/hpp-fcl objects we would then have to take apart again; the few
# attributes we need are plain XML, so we read them directly and keep coal out of the safety path.


def _floats(text: str | None, count: int, default: float, where: str) -> tuple[float, ...]:
    if text is None:
        return (default,) * count
    try:
        values = tuple(float(v) for v in text.split())
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: expected {count} finite numbers, got {text!r}")
    return values


def _parse_primitives(root: ET.Element, urdf_path: pathlib.Path) -> tuple[Primitive, ...]:
    primitives: list[Primitive] = []
    for link in root.findall("link"):
        link_name = link.get("name", "")
        for index, collision in enumerate(link.findall("collision")):
            where = f"{urdf_path}: link {link_name!r} collision #{index}"
            origin = collision.find("origin")
            xyz = _floats(None if origin is None else origin.get("xyz"), 3, 0.0, where + " origin xyz")
            rpy = _floats(None if origin is None else origin.get("rpy"), 3, 0.0, where + " origin rpy")
            link_from_prim = pose_matrix(xyz, rpy)
            link_from_prim.setflags(write=False)
            geometry = collision.find("geometry")
            shape = None if geometry is None or len(geometry) == 0 else geometry[0]
            if shape is None:
                raise ValueError(f"{where}: <collision> without a <geometry> shape")
            if shape.tag == "cylinder":
                (radius,) = _floats(shape.get("radius"), 1, math.nan, where + " cylinder radius")
                (length,) = _floats(shape.get("length"), 1, math.nan, where + " cylinder length")
                prim = Primitive(link_name, "cylinder", radius, length, (0.0, 0.0, 0.0), link_from_prim)
                if radius <= 0 or length <= 0:
                    raise ValueError(f"{where}: cylinder radius and length must be > 0, got {radius}, {length}")
            elif shape.tag == "sphere":
                (radius,) = _floats(shape.get("radius"), 1, math.nan, where + " sphere radius")
                if radius <= 0:
                    raise ValueError(f"{where}: sphere radius must be > 0, got {radius}")
                prim = Primitive(link_name, "sphere", radius, 0.0, (0.0, 0.0, 0.0), link_from_prim)
            elif shape.tag == "box":
                size = _floats(shape.get("size"), 3, math.nan, where + " box size")
                if min(size) <= 0:
                    raise ValueError(f"{where}: box size must be > 0, got {size}")
                prim = Primitive(link_name, "box", 0.0, 0.0, size, link_from_prim)  # type: ignore[arg-type]
            else:
                raise ValueError(
                    f"{where}: unsupported collision geometry <{shape.tag}>; plcsafe samples only "
                    "<cylinder>, <sphere> and <box>: replace meshes by primitives that enclose them"
                )
            primitives.append(prim)
    return tuple(primitives)


# ---------------------------------------------------------------------------------------------
# Surface sampling. What the planner needs is that the convex hull of the samples encloses the
# primitive up to a known shortfall; each sampler returns its samples (in the primitive frame)
# and that shortfall, an upper bound on the distance from any point of the solid primitive to
# the hull of its samples.


def _ring_count(radius_m: float, max_error_m: float, spacing_m: float) -> int:
    # A regular k-gon inscribed in a circle of radius r misses it by r(1 - cos(pi/k)).
    k_error = math.pi / math.acos(max(-1.0, 1.0 - max_error_m / radius_m)) if max_error_m < radius_m else 3
    k_spacing = 2.0 * math.pi * radius_m / spacing_m
    return max(8, math.ceil(k_error - 1e-9), math.ceil(k_spacing - 1e-9))


def _sample_cylinder(radius_m: float, length_m: float, max_error_m: float, spacing_m: float) -> tuple[np.ndarray, float]:
    k = _ring_count(radius_m, max_error_m, spacing_m)
    n_rings = max(2, math.ceil(length_m / spacing_m - 1e-9) + 1)
    # The same angles on every ring, so the hull contains the inscribed prism and the cap edges
    # are exact: the shortfall is the polygon's alone.
    angles = 2.0 * math.pi * np.arange(k) / k
    z = np.linspace(-0.5 * length_m, 0.5 * length_m, n_rings)
    ring = np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles)], axis=1)
    points = np.concatenate([np.column_stack([ring, np.full(k, zi)]) for zi in z])
    return points, radius_m * (1.0 - math.cos(math.pi / k))


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    rho = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def _sample_sphere(radius_m: float, max_error_m: float, spacing_m: float) -> tuple[np.ndarray, float]:
    n = max(12, math.ceil(4.0 * math.pi * radius_m**2 / spacing_m**2))
    while True:
        unit = _fibonacci_sphere(n)
        # The hull contains the ball of radius min facet distance; every sphere point is within
        # r - that of it. Measured, not estimated, since the Fibonacci lattice has no closed form.
        hull = ConvexHull(unit)
        shortfall = radius_m * (1.0 + float(np.max(hull.equations[:, 3])))
        if shortfall <= max_error_m or n >= 4096:
            return radius_m * unit, shortfall
        n = math.ceil(n * 1.15)


def _sample_box(size_m: tuple[float, float, float], spacing_m: float) -> tuple[np.ndarray, float]:
    axes = [np.linspace(-0.5 * s, 0.5 * s, max(2, math.ceil(s / spacing_m - 1e-9) + 1)) for s in size_m]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    half = 0.5 * np.asarray(size_m)
    on_surface = np.any(np.isclose(np.abs(grid), half), axis=1)
    return grid[on_surface], 0.0  # the corners are samples: the hull is the box itself


def _sample_primitive(prim: Primitive, max_error_m: float, spacing_m: float) -> tuple[np.ndarray, float]:
    if prim.kind == "cylinder":
        return _sample_cylinder(prim.radius_m, prim.length_m, max_error_m, spacing_m)
    if prim.kind == "sphere":
        return _sample_sphere(prim.radius_m, max_error_m, spacing_m)
    return _sample_box(prim.size_m, spacing_m)


# ---------------------------------------------------------------------------------------------

_REVOLUTE = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
_CONTINUOUS = ("JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned")
_PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


def _as_pose(world_from_base: object, what: str = "world_from_base") -> np.ndarray:
    pose = np.asarray(world_from_base, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{what} must be a (4, 4) homogeneous transform, got shape {pose.shape}")
    return pose


class RobotModel:
    """Kinematics and collision geometry of one robot type, immutable after construction.

    Holds a ``pin.Model`` (never mutated) and, per thread, a private cached ``pin.Data``: every
    method is safe to call from several threads at once, and two robots of the same type can
    share one instance. Build it with :meth:`from_urdf`.

    Public attributes (read-only arrays):
        name: robot name (for error messages and logs).
        joint_names: actuated joints, in ``q`` order.
        lower_rad, upper_rad, velocity_limit_rad_s: (n,) per actuated joint (inf where the URDF
            gives no bound; a non-positive URDF velocity limit is read as "unknown", i.e. inf).
        primitives: every collision primitive, in URDF order.
        collision_link_names: links that carry primitives, in order of first appearance.
        frame_names: every Pinocchio frame (links, joints, fixed joints).
        point_primitive_index: (P,) index into ``primitives`` of each collision point.
        sampling_error_m: upper bound on the distance from any point of any primitive to the
            convex hull of that primitive's samples (also after projection onto any plane, since
            projection does not lengthen distances): add it to a hull-based margin.
        pin_model: the Pinocchio model, for algorithms this class does not wrap.
    """

    def __init__(
        self,
        pin_model: pin.Model,
        primitives: Sequence[Primitive],
        *,
        name: str,
        max_sampling_error_m: float = _DEFAULT_MAX_SAMPLING_ERROR_M,
        points_per_m2: float = _DEFAULT_POINTS_PER_M2,
    ) -> None:
        """Build from a Pinocchio model and its primitives; prefer :meth:`from_urdf`."""
        if not (max_sampling_error_m > 0 and points_per_m2 > 0):
            raise ValueError(
                f"robot {name!r}: max_sampling_error_m and points_per_m2 must be > 0, "
                f"got {max_sampling_error_m} and {points_per_m2}"
            )
        model = pin_model
        self.pin_model = model
        self.name = name
        self._local = threading.local()

        # Actuated joints and how a user angle maps to Pinocchio's q.
        joint_ids, kinds, names = [], [], []
        for jid in range(1, model.njoints):
            joint = model.joints[jid]
            short = joint.shortname()
            if short in _REVOLUTE:
                kind = "revolute"
            elif short in _CONTINUOUS:
                kind = "continuous"
            elif short in _PRISMATIC:
                kind = "prismatic"
            else:
                raise ValueError(
                    f"robot {name!r}: joint {model.names[jid]!r} is a {short}; plcsafe supports "
                    "revolute, continuous and prismatic joints only"
                )
            joint_ids.append(jid)
            kinds.append(kind)
            names.append(model.names[jid])
        self.joint_names: tuple[str, ...] = tuple(names)
        self._joint_ids = np.array(joint_ids, dtype=np.int64)
        self._kinds = tuple(kinds)
        n = len(joint_ids)
        self._idx_q = np.array([model.joints[j].idx_q for j in joint_ids], dtype=np.int64)
        self._idx_v = np.array([model.joints[j].idx_v for j in joint_ids], dtype=np.int64)
        self._continuous = np.array([k == "continuous" for k in kinds], dtype=bool)
        self._simple_q = model.nq == n and not self._continuous.any() and np.array_equal(self._idx_q, np.arange(n))

        lower = np.array([model.lowerPositionLimit[i] for i in self._idx_q], dtype=np.float64)
        upper = np.array([model.upperPositionLimit[i] for i in self._idx_q], dtype=np.float64)
        lower[self._continuous] = -np.inf
        upper[self._continuous] = np.inf
        velocity = np.array([model.velocityLimit[i] for i in self._idx_v], dtype=np.float64)
        velocity[~(velocity > 0)] = np.inf  # unknown is not zero: never under-estimate speed
        self.lower_rad = _readonly(lower)
        self.upper_rad = _readonly(upper)
        self.velocity_limit_rad_s = _readonly(velocity)

        # Frames, preferring the BODY frame where a link and a joint share a name.
        frame_ids: dict[str, int] = {}
        for fid, frame in enumerate(model.frames):
            if frame.name not in frame_ids or frame.type == pin.FrameType.BODY:
                frame_ids[frame.name] = fid
        self._frame_ids = frame_ids
        self.frame_names: tuple[str, ...] = tuple(frame_ids)

        # Primitives hang off the Pinocchio joint that moves their link.
        self.primitives: tuple[Primitive, ...] = tuple(primitives)
        link_names: list[str] = []
        for prim in self.primitives:
            fid = frame_ids.get(prim.link)
            if fid is None or model.frames[fid].type != pin.FrameType.BODY:
                raise ValueError(f"robot {name!r}: collision primitive on unknown link {prim.link!r}")
            if prim.link not in link_names:
                link_names.append(prim.link)
        self.collision_link_names: tuple[str, ...] = tuple(link_names)

        def joint_of_link(link: str) -> tuple[int, np.ndarray]:
            frame = model.frames[frame_ids[link]]
            return frame.parentJoint, frame.placement.homogeneous

        # The Pinocchio joints whose placement we read per call: those carrying geometry.
        carrying = sorted({joint_of_link(p.link)[0] for p in self.primitives})
        self._fk_joints = tuple(carrying)
        slot_of_joint = {j: s for s, j in enumerate(carrying)}

        link_slots, joint_from_links = [], []
        for link in link_names:
            jid, joint_from_link = joint_of_link(link)
            link_slots.append(slot_of_joint[jid])
            joint_from_links.append(joint_from_link)
        self._link_slot = np.array(link_slots, dtype=np.int64)
        self._joint_from_link = _readonly(np.array(joint_from_links).reshape(-1, 4, 4))

        spacing_m = 1.0 / math.sqrt(points_per_m2)
        prim_slots, joint_from_prims, errors = [], [], []
        point_blocks, point_slots, point_prims = [], [], []
        for index, prim in enumerate(self.primitives):
            jid, joint_from_link = joint_of_link(prim.link)
            joint_from_prim = joint_from_link @ prim.link_from_prim
            samples_in_prim, shortfall = _sample_primitive(prim, max_sampling_error_m, spacing_m)
            prim_slots.append(slot_of_joint[jid])
            joint_from_prims.append(joint_from_prim)
            errors.append(shortfall)
            point_blocks.append(samples_in_prim @ joint_from_prim[:3, :3].T + joint_from_prim[:3, 3])
            point_slots.append(np.full(len(samples_in_prim), slot_of_joint[jid]))
            point_prims.append(np.full(len(samples_in_prim), index))
        self._prim_slot = np.array(prim_slots, dtype=np.int64)
        self._joint_from_prim = _readonly(np.array(joint_from_prims).reshape(-1, 4, 4))
        self.sampling_error_m: float = float(max(errors, default=0.0))
        if point_blocks:
            points_in_joint = np.concatenate(point_blocks)
            point_slot = np.concatenate(point_slots)
            point_prim = np.concatenate(point_prims)
        else:
            points_in_joint = np.zeros((0, 3))
            point_slot = np.zeros(0, dtype=np.int64)
            point_prim = np.zeros(0, dtype=np.int64)
        self._points_in_joint = _readonly(points_in_joint)
        # Transforming every point by its own joint's pose is one dense matmul per configuration:
        # points (P, 3) = selector (P, 4J) @ stacked transposed [R | t] (4J, 3), where row p of
        # the selector holds p's homogeneous coordinates in its joint's 4-column block. Far faster
        # than gathering a 4x4 per point.
        selector = np.zeros((len(points_in_joint), 4 * len(self._fk_joints)))
        rows = np.arange(len(points_in_joint))
        for k in range(3):
            selector[rows, 4 * point_slot + k] = points_in_joint[:, k]
        selector[rows, 4 * point_slot + 3] = 1.0
        self._selector = _readonly(selector)
        self._point_slot = _readonly(point_slot.astype(np.int64))
        self.point_primitive_index = _readonly(point_prim.astype(np.int64))

        # Per primitive kind, for the analytic distance.
        kinds_arr = np.array([p.kind for p in self.primitives], dtype=object)
        self._sphere_idx = np.flatnonzero(kinds_arr == "sphere")
        self._cylinder_idx = np.flatnonzero(kinds_arr == "cylinder")
        self._box_idx = np.flatnonzero(kinds_arr == "box")
        self._radius = np.array([p.radius_m for p in self.primitives], dtype=np.float64)
        self._half_length = np.array([0.5 * p.length_m for p in self.primitives], dtype=np.float64)
        self._half_size = np.array([p.size_m for p in self.primitives], dtype=np.float64).reshape(-1, 3) * 0.5

        # Which points each actuated joint moves (its subtree), for the velocity bounds.
        point_joint = np.array(self._fk_joints, dtype=np.int64)[self._point_slot] if len(point_slot) else point_slot
        moved = np.zeros((n, len(point_slot)), dtype=bool)
        for a, jid in enumerate(joint_ids):
            moved[a] = np.isin(point_joint, list(model.subtrees[jid]))
        self._moved = _readonly(moved)
        self._max_point_speed_mps = self._worst_case_speed(point_joint)
        self._frozen = True

    def renamed(self, name: str) -> "RobotModel":
        """The same model under another name (e.g. the robot's id in the cell), sharing all geometry.

        Cheap: nothing is recomputed, the read-only arrays and the Pinocchio model are shared,
        and :func:`collision_points_many` still batches the two together.
        """
        clone = object.__new__(RobotModel)
        for key, value in self.__dict__.items():
            object.__setattr__(clone, key, value)
        object.__setattr__(clone, "name", name)
        object.__setattr__(clone, "_local", threading.local())
        return clone

    def __setattr__(self, key: str, value: object) -> None:
        if getattr(self, "_frozen", False):
            raise AttributeError(f"RobotModel is immutable (tried to set {key!r})")
        object.__setattr__(self, key, value)

    @classmethod
    def from_urdf(
        cls,
        path: str | pathlib.Path,
        *,
        name: str | None = None,
        points_per_m2: float = _DEFAULT_POINTS_PER_M2,
        max_sampling_error_m: float = _DEFAULT_MAX_SAMPLING_ERROR_M,
    ) -> "RobotModel":
        """Load a fixed-base robot from a URDF file: kinematics with Pinocchio, primitives from ``<collision>``.

        Args:
            path: the URDF file.
            name: robot name for messages; defaults to the URDF ``<robot name>``.
            points_per_m2: sample density; sets the spacing ``1/sqrt(points_per_m2)`` between
                rings along a cylinder and the most a ring's points may be apart.
            max_sampling_error_m: target for :attr:`sampling_error_m`; rings and sphere lattices
                get as many points as it takes.
        """
        urdf_path = pathlib.Path(path)
        if not urdf_path.is_file():
            raise FileNotFoundError(f"URDF not found: {urdf_path}")
        root = ET.parse(urdf_path).getroot()
        primitives = _parse_primitives(root, urdf_path)
        model = pin.buildModelFromUrdf(str(urdf_path))
        if name is None:
            name = root.get("name") or urdf_path.stem
        return cls(model, primitives, name=name, max_sampling_error_m=max_sampling_error_m, points_per_m2=points_per_m2)

    def __repr__(self) -> str:
        return (
            f"RobotModel({self.name!r}, {len(self.joint_names)} joints, {len(self.primitives)} primitives, "
            f"{len(self._points_in_joint)} points, sampling_error_m={self.sampling_error_m:.4f})"
        )

    @property
    def n_points(self) -> int:
        """Number of collision points P returned per configuration."""
        return len(self._points_in_joint)

    # -- input checks --------------------------------------------------------------------------

    def zero_q(self) -> np.ndarray:
        """(n,) every joint at 0, clipped into its limits: a valid configuration to start from."""
        return np.clip(np.zeros(len(self.joint_names)), self.lower_rad, self.upper_rad)

    def check_joints(self, names: Sequence[str], position_rad: object, *, tolerance_rad: float = JOINT_LIMIT_TOLERANCE_RAD) -> np.ndarray:
        """Validate a named joint state and return q (n,) float64 in :attr:`joint_names` order.

        Raises :class:`JointError` for a name that is unknown, repeated or missing, a length
        mismatch, a NaN or infinite position, or a position more than ``tolerance_rad`` (rad, or m
        for a prismatic joint) outside the joint's limits; the default tolerance lets encoder
        noise at a hard stop through.
        """
        positions = np.asarray(position_rad, dtype=np.float64)
        names = tuple(names)
        if positions.ndim != 1 or len(positions) != len(names):
            raise JointError(
                self.name, "position_rad", positions.shape,
                f"robot {self.name!r}: {len(names)} joint names but position_rad has shape {positions.shape}",
            )
        if names == self.joint_names:
            q = positions.copy()
        else:
            index = {joint: i for i, joint in enumerate(self.joint_names)}
            q = np.full(len(self.joint_names), np.nan)
            seen = np.zeros(len(self.joint_names), dtype=bool)
            for joint, value in zip(names, positions):
                i = index.get(joint)
                if i is None:
                    raise JointError(
                        self.name, joint, joint,
                        f"robot {self.name!r}: unknown joint {joint!r}; expected {list(self.joint_names)}",
                    )
                if seen[i]:
                    raise JointError(self.name, joint, joint, f"robot {self.name!r}: joint {joint!r} given twice")
                seen[i] = True
                q[i] = value
            if not seen.all():
                missing = [j for j, s in zip(self.joint_names, seen) if not s]
                raise JointError(
                    self.name, missing[0], missing,
                    f"robot {self.name!r}: missing joint(s) {missing}",
                )
        bad = ~np.isfinite(q)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise JointError(
                self.name, self.joint_names[i], float(q[i]),
                f"robot {self.name!r}: joint {self.joint_names[i]!r} position is {q[i]} (must be finite)",
            )
        out = (q < self.lower_rad - tolerance_rad) | (q > self.upper_rad + tolerance_rad)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            lo, hi = self.lower_rad[i], self.upper_rad[i]
            raise JointError(
                self.name, self.joint_names[i], float(q[i]),
                f"robot {self.name!r}: joint {self.joint_names[i]!r} position {q[i]:.6g} rad "
                f"({math.degrees(q[i]):.2f} deg) is outside its limits [{lo:.6g}, {hi:.6g}] rad "
                f"([{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg)",
            )
        return q

    def _q_batch(self, q: object) -> tuple[np.ndarray, bool]:
        """q (n,) or (B, n) -> (B, n) float64 and whether the input was batched."""
        qa = np.asarray(q, dtype=np.float64)
        n = len(self.joint_names)
        if qa.ndim == 1 and qa.shape[0] == n:
            return qa[None, :], False
        if qa.ndim == 2 and qa.shape[1] == n:
            return qa, True
        raise ValueError(f"robot {self.name!r}: q must have shape ({n},) or (B, {n}), got {qa.shape}")

    def _q_one(self, q: object, what: str = "q") -> np.ndarray:
        qa = np.asarray(q, dtype=np.float64)
        n = len(self.joint_names)
        if qa.shape != (n,):
            raise ValueError(f"robot {self.name!r}: {what} must have shape ({n},), got {qa.shape}")
        return qa

    # -- Pinocchio ------------------------------------------------------------------------------

    def _data(self) -> pin.Data:
        data = getattr(self._local, "data", None)
        if data is None:
            data = self.pin_model.createData()
            self._local.data = data
        return data

    def _to_pin(self, q: np.ndarray) -> np.ndarray:
        """(n,) user q -> Pinocchio configuration (nq,)."""
        if self._simple_q:
            return q
        q_pin = np.zeros(self.pin_model.nq)
        plain = ~self._continuous
        q_pin[self._idx_q[plain]] = q[plain]
        q_pin[self._idx_q[self._continuous]] = np.cos(q[self._continuous])
        q_pin[self._idx_q[self._continuous] + 1] = np.sin(q[self._continuous])
        return q_pin

    def _read_base_from_joints(self, data: pin.Data) -> np.ndarray:
        oMi = data.oMi
        return np.array([oMi[j].homogeneous for j in self._fk_joints]).reshape(-1, 4, 4)

    def _base_from_joints(self, q_batch: np.ndarray) -> np.ndarray:
        """(B, n) -> (B, J, 4, 4) placements of the geometry-carrying joints in the base frame."""
        model, data = self.pin_model, self._data()
        out = np.empty((len(q_batch), len(self._fk_joints), 4, 4))
        for b, q in enumerate(q_batch):
            pin.forwardKinematics(model, data, self._to_pin(q))
            out[b] = self._read_base_from_joints(data)
        return out

    def _world_from_joints(self, q: object, world_from_base: object) -> tuple[np.ndarray, bool]:
        q_batch, batched = self._q_batch(q)
        pose = np.asarray(world_from_base, dtype=np.float64)
        if pose.shape == (4, 4):
            pose = pose[None]
        elif not (batched and pose.shape == (len(q_batch), 4, 4)):
            raise ValueError(
                f"robot {self.name!r}: world_from_base must be (4, 4), or (B, 4, 4) with q (B, n); "
                f"got {pose.shape} with q {q_batch.shape if batched else q_batch.shape[1:]}"
            )
        return pose[:, None] @ self._base_from_joints(q_batch), batched

    def frame_in_base(self, q: object, frame: str) -> np.ndarray:
        """``base_from_frame`` (4, 4) float64 of a named frame (link, joint or ``tool0``) at q (n,)."""
        fid = self._frame_ids.get(frame)
        if fid is None:
            raise KeyError(f"robot {self.name!r}: unknown frame {frame!r}; known: {list(self.frame_names)}")
        model, data = self.pin_model, self._data()
        pin.forwardKinematics(model, data, self._to_pin(self._q_one(q)))
        return pin.updateFramePlacement(model, data, fid).homogeneous.copy()

    def frame_in_world(self, q: object, frame: str, world_from_base: object) -> np.ndarray:
        """``world_from_frame`` (4, 4) float64 of a named frame at q (n,) for a (4, 4) base pose."""
        return _as_pose(world_from_base) @ self.frame_in_base(q, frame)

    # -- geometry in world ------------------------------------------------------------------------

    def link_poses_in_world(self, q: object, world_from_base: object) -> np.ndarray:
        """``world_from_link`` (L, 4, 4) for each link in :attr:`collision_link_names`, at q (n,)."""
        world_from_joint, _ = self._world_from_joints(self._q_one(q), _as_pose(world_from_base))
        return world_from_joint[0, self._link_slot] @ self._joint_from_link

    def primitive_poses_in_world(self, q: object, world_from_base: object) -> list[tuple[Primitive, np.ndarray]]:
        """``(primitive, world_from_prim (4, 4))`` for every primitive, at q (n,), in :attr:`primitives` order."""
        world_from_prim = self._primitive_poses(self._q_one(q), _as_pose(world_from_base))
        return list(zip(self.primitives, world_from_prim))

    def _primitive_poses(self, q: np.ndarray, world_from_base: np.ndarray) -> np.ndarray:
        world_from_joint, _ = self._world_from_joints(q, world_from_base)
        return world_from_joint[0, self._prim_slot] @ self._joint_from_prim

    def collision_points_in_world(self, q: object, world_from_base: object) -> np.ndarray:
        """Surface samples of every primitive (the "virtual joints") in world, float64.

        q (n,) -> (P, 3); q (B, n) -> (B, P, 3), with ``world_from_base`` (4, 4) for all B or
        (B, 4, 4) one per configuration. The sample set is fixed at construction (so point i is
        always on primitive ``point_primitive_index[i]``); its convex hull encloses each
        primitive to within :attr:`sampling_error_m`. One Pinocchio forward pass per
        configuration, then one vectorised transform of all points. q is not range-checked here:
        pass it through :meth:`check_joints` first.
        """
        world_from_joint, batched = self._world_from_joints(q, world_from_base)
        points = self._points_from_joints(world_from_joint)
        return points if batched else points[0]

    def _points_from_joints(self, world_from_joint: np.ndarray) -> np.ndarray:
        # (B, J, 4, 4) -> (B, P, 3)
        stacked = np.swapaxes(world_from_joint[:, :, :3, :], 2, 3).reshape(len(world_from_joint), -1, 3)
        return self._selector @ stacked

    def distance_to_surface(self, points_in_world: object, q: object, world_from_base: object) -> np.ndarray:
        """Signed distance (K,) from points (K, 3) in world to the robot's geometry at q (n,); negative inside.

        The minimum over primitives of :meth:`distances_to_primitives`: exact outside the robot;
        inside, a point in two overlapping primitives reports the deeper of its two depths, which
        is never deeper than the truth. Inf for a robot without primitives.
        """
        per_primitive = self.distances_to_primitives(points_in_world, q, world_from_base)
        if not len(per_primitive):
            return np.full(per_primitive.shape[1], np.inf)
        return per_primitive.min(axis=0)

    def distances_to_primitives(self, points_in_world: object, q: object, world_from_base: object) -> np.ndarray:
        """Signed distance (M, K) from points (K, 3) in world to each of the M primitives at q (n,).

        Analytic and exact for every kind: capped cylinder, sphere, box; negative inside.
        Row m belongs to ``primitives[m]``, so ``argmin`` over rows names the nearest link.
        """
        points = np.asarray(points_in_world, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"robot {self.name!r}: points_in_world must be (K, 3), got {points.shape}")
        q_one, pose = self._q_one(q), _as_pose(world_from_base)
        sdf = np.empty((len(self.primitives), len(points)))
        if not len(self.primitives):
            return sdf
        world_from_prim = self._primitive_poses(q_one, pose)
        # p_prim = R^T (p_world - t) for every primitive at once, in row form (p_world - t) @ R: (M, K, 3)
        local = (points[None] - world_from_prim[:, None, :3, 3]) @ world_from_prim[:, :3, :3]
        if len(self._sphere_idx):
            s = self._sphere_idx
            sdf[s] = sphere_distance(local[s], self._radius[s, None])
        if len(self._cylinder_idx):
            c = self._cylinder_idx
            sdf[c] = cylinder_distance(local[c], self._radius[c, None], self._half_length[c, None])
        if len(self._box_idx):
            x = self._box_idx
            sdf[x] = box_distance(local[x], self._half_size[x, None, :])
        return sdf

    # -- speed bounds -------------------------------------------------------------------------

    def point_velocity_bound_mps(self, q: object, qdot: object) -> float:
        """Upper bound (m/s) on the speed of any point of the collision geometry at q (n,), qdot (n,).

        The speed of a point p is ``|sum_j qdot_j (v_j + w_j x p)|`` with (v_j, w_j) joint j's
        column of the spatial Jacobian; by the triangle inequality it is at most
        ``sum_j |qdot_j| max_p |v_j + w_j x p|`` over the points p that joint j moves (for a
        revolute joint, the distance of p from its axis). The max is taken over the samples and
        widened by |w_j| * :attr:`sampling_error_m`, which covers the whole solid primitive since
        the norm is convex in p. Cost: one Jacobian pass, (n, P) vector work.
        """
        qa = self._q_one(q)
        qdot_a = self._q_one(qdot, "qdot")
        if not self.n_points:
            return 0.0
        model, data = self.pin_model, self._data()
        # (6, nv); Pinocchio hands a one-DoF model's Jacobian back as a flat (6,) array
        jacobian = np.asarray(pin.computeJointJacobians(model, data, self._to_pin(qa))).reshape(6, -1)[:, self._idx_v]  # (6, n)
        base_from_joint = self._read_base_from_joints(data)
        points = self._points_from_joints(base_from_joint[None])[0]  # (P, 3) in base
        (vx, vy, vz), (wx, wy, wz) = jacobian[:3, :, None], jacobian[3:, :, None]  # (n, 1) each
        px, py, pz = points.T  # (P,) each
        # |v + w x p| for every (joint, point), written out: np.cross is several times slower here.
        speed = np.sqrt(
            (vx + wy * pz - wz * py) ** 2 + (vy + wz * px - wx * pz) ** 2 + (vz + wx * py - wy * px) ** 2
        )
        reach = np.where(self._moved, speed, 0.0).max(axis=1)
        angular = jacobian[3:].T
        reach = reach + np.linalg.norm(angular, axis=1) * self.sampling_error_m * self._moved.any(axis=1)
        return float(np.abs(qdot_a) @ reach)

    def max_point_speed_mps(self) -> float:
        """Worst-case speed (m/s) of any point of the collision geometry over all q, at the joint velocity limits.

        ``sum_j vmax_j * R_j``, where for a revolute joint R_j bounds the distance from its axis
        of anything it moves (the chain of joint offsets to the carrying joint plus the point's
        offset there, plus :attr:`sampling_error_m`), and for a prismatic joint R_j = 1. Inf if a
        velocity limit is unknown or a prismatic joint in a chain is unbounded.
        """
        return self._max_point_speed_mps

    def _worst_case_speed(self, point_joint: np.ndarray) -> float:
        model = self.pin_model
        if not len(point_joint):
            return 0.0
        stroke = {int(j): 0.0 for j in range(model.njoints)}
        for a, jid in enumerate(self._joint_ids):
            if self._kinds[a] == "prismatic":
                stroke[int(jid)] = max(abs(self.lower_rad[a]), abs(self.upper_rad[a]))
        offset = {int(j): float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(model.njoints)}
        point_radius = np.linalg.norm(self._points_in_joint, axis=1)
        total = 0.0
        for a, jid in enumerate(self._joint_ids):
            moved = self._moved[a]
            if not moved.any():
                continue
            if self._kinds[a] == "prismatic":
                reach = 1.0
            else:
                chain = {}
                for m in set(point_joint[moved].tolist()):
                    # |o_m - o_j| <= sum over joints k on the path below j of |offset_k| + stroke_k.
                    length, k = 0.0, m
                    while k != jid:
                        length += offset[k] + stroke[k]
                        k = model.parents[k]
                    chain[m] = length
                along = np.array([chain[m] for m in point_joint[moved]])
                reach = float(np.max(along + point_radius[moved])) + self.sampling_error_m
            total += self.velocity_limit_rad_s[a] * reach
        return float(total)


def collision_points_many(
    models: Sequence[RobotModel],
    qs: Sequence[np.ndarray],
    world_from_bases: Sequence[np.ndarray],
) -> list[np.ndarray]:
    """Collision points in world for many robots at once: robot i -> (P_i, 3) float64.

    ``models[i]``, ``qs[i]`` (n_i,) and ``world_from_bases[i]`` (4, 4) describe robot i; robots
    that share one model (the same instance, or :meth:`RobotModel.renamed` copies of it) are
    transformed in a single vectorised batch.
    """
    if not (len(models) == len(qs) == len(world_from_bases)):
        raise ValueError(
            f"collision_points_many needs one q and one pose per model, got {len(models)} models, "
            f"{len(qs)} q, {len(world_from_bases)} poses"
        )
    out: list[np.ndarray | None] = [None] * len(models)
    groups: dict[int, list[int]] = {}
    for i, model in enumerate(models):
        groups.setdefault(id(model._selector), []).append(i)  # shared by renamed copies
    for members in groups.values():
        model = models[members[0]]
        q_batch = np.stack([model._q_one(qs[i]) for i in members])
        poses = np.stack([_as_pose(world_from_bases[i], f"world_from_bases[{i}]") for i in members])
        points = model.collision_points_in_world(q_batch, poses)
        for k, i in enumerate(members):
            out[i] = points[k]
    return out  # type: ignore[return-value]
