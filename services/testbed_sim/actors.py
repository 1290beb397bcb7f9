"""Simulated actors: people walking, a hand reaching at a robot, objects thrown on ballistic paths.

Each actor is a pure function of scenario time: ``bodies_at(t_s)`` returns the primitives it
occupies at that instant (empty before it appears and after it is gone), so a run is
reproducible from the scenario and its seed alone. Randomness (gait phase, unspecified spin)
is drawn once, at construction, from the ``numpy.random.Generator`` the caller passes.

Shape conventions are those of :class:`common.messages.Shape`: a box is centred with full
extents ``size_m``; a sphere is ``(r, 0, 0)``; a capsule or cylinder is ``(r, length, 0)``
along the local z axis, centred on its origin. For a capsule, ``length`` is the length of the
cylindrical part between the two hemisphere centres (the whole capsule spans ``length + 2r``);
for a cylinder it is the full height.

Thrown objects (sizes in metres, NIR reflectance 0..1; dark objects reflect less):

- ``cap``: a flattened cylinder, 0.18 m across, 0.08 m tall, reflectance 0.45 (dark fabric).
- ``paper_ball``: a sphere of radius 0.035 m, reflectance 0.8 (white paper).
- ``lego_4x2``: a 0.032 x 0.016 x 0.0115 m box, reflectance 0.6 (red ABS is fairly bright in
  the near infrared: most red pigments reflect strongly past 700 nm).

A throw ends when the object touches the floor or a static box of the cell (tables): by
default it vanishes there (``on_contact = "vanish"``), so a resting object never lights a
curtain's foot; ``"rest"`` leaves it where it landed.

This module never imports zenoh and never reads files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from common import messages
from common.messages import Shape

__all__ = [
    "GRAVITY_MPS2",
    "OBJECTS",
    "Body",
    "ShapeSpec",
    "Person",
    "Reach",
    "Throw",
    "skeleton",
    "to_shape",
]

GRAVITY_MPS2 = np.array(messages.GRAVITY_MPS2)

ShapeKind = Literal["box", "sphere", "capsule", "cylinder"]


@dataclass(frozen=True)
class ShapeSpec:
    """A primitive's kind, size (Shape convention) and NIR reflectance."""

    kind: ShapeKind
    size_m: tuple[float, float, float]
    reflectance: float

    @property
    def bounding_radius_m(self) -> float:
        """Radius of a ball around the shape's origin that contains it."""
        a, b, c = self.size_m
        if self.kind == "sphere":
            return a
        if self.kind == "capsule":
            return a + 0.5 * b
        if self.kind == "cylinder":
            return math.hypot(a, 0.5 * b)
        return 0.5 * math.sqrt(a * a + b * b + c * c)


@dataclass(frozen=True)
class Body:
    """One primitive of an actor at one instant: its spec and ``world_from_shape`` (4, 4)."""

    name: str
    spec: ShapeSpec
    world_from_shape: np.ndarray
    velocity_mps: np.ndarray | None = None  # in free flight only: the origin's velocity, world frame
    free_flight_s: float = 0.0  # how much longer it flies under gravity alone


OBJECTS: dict[str, ShapeSpec] = {
    "cap": ShapeSpec("cylinder", (0.09, 0.08, 0.0), 0.45),
    "paper_ball": ShapeSpec("sphere", (0.035, 0.0, 0.0), 0.8),
    "lego_4x2": ShapeSpec("box", (0.032, 0.016, 0.0115), 0.6),
}


def to_shape(owner: str, body: Body) -> Shape:
    """The wire form of a body."""
    return Shape(
        owner=owner,
        kind=body.spec.kind,
        world_from_shape=body.world_from_shape,
        size_m=list(body.spec.size_m),
        reflectance=body.spec.reflectance,
        velocity_mps=None if body.velocity_mps is None else [float(v) for v in body.velocity_mps],
        free_flight_s=body.free_flight_s,
    )


def skeleton(spec: ShapeSpec, spacing_m: float = 0.02) -> tuple[np.ndarray, float]:
    """Points (K, 3) in the shape frame and a radius r such that the shape is the union of the
    balls of radius r around them (sphere, capsule: exactly), or points on its surface with
    r = 0 (box, cylinder: to within half the spacing). The distance from the shape to anything
    outside it is then ``min(distance(points)) - r``."""
    a, b, c = spec.size_m
    if spec.kind == "sphere":
        return np.zeros((1, 3)), a
    if spec.kind == "capsule":
        n = max(2, math.ceil(b / spacing_m) + 1)
        z = np.linspace(-0.5 * b, 0.5 * b, n)
        return np.column_stack([np.zeros(n), np.zeros(n), z]), a
    if spec.kind == "cylinder":
        k = max(8, math.ceil(2 * math.pi * a / spacing_m))
        ang = 2 * math.pi * np.arange(k) / k
        rings = [np.column_stack([a * np.cos(ang), a * np.sin(ang), np.full(k, z)]) for z in (-0.5 * b, 0.5 * b)]
        disc_r = np.arange(spacing_m, a, spacing_m)
        discs = [
            np.column_stack([rr * np.cos(ang), rr * np.sin(ang), np.full(k, z)])
            for z in (-0.5 * b, 0.5 * b)
            for rr in disc_r
        ]
        axis = np.array([[0.0, 0.0, -0.5 * b], [0.0, 0.0, 0.5 * b]])
        return np.concatenate([*rings, *discs, axis]), 0.0
    axes = [np.linspace(-0.5 * s, 0.5 * s, max(2, math.ceil(s / spacing_m) + 1)) for s in (a, b, c)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_surface = np.any(np.isclose(np.abs(grid), 0.5 * np.array([a, b, c])), axis=1)
    return grid[on_surface], 0.0


# --------------------------------------------------------------------------- helpers


def _frame_z_along(direction: np.ndarray, hint_x: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose z axis is ``direction`` and whose x axis is as close to hint_x as possible."""
    z = direction / np.linalg.norm(direction)
    x = hint_x - np.dot(hint_x, z) * z
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = x - np.dot(x, z) * z
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _pose(rot: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = xyz
    return out


def _rotation_from_vector(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation of angle |rotvec| about rotvec's direction."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3, 3) (from a random unit quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------- actors


class Person:
    """A person walking a polyline on the floor at a constant speed, pausing where told.

    Body: a capsule from the floor to the shoulders (radius ``radius_m``), a head sphere on
    top (the whole person is ``height_m`` tall), and two arm capsules hanging from the
    shoulders that swing with the gait while walking. Before ``start_s`` the person is not in
    the cell; after the last waypoint they stand there, or leave the cell if ``vanish_at_end``.
    """

    HEAD_RADIUS_M = 0.11
    ARM_RADIUS_M = 0.05
    ARM_LENGTH_M = 0.50  # capsule cylinder part: shoulder joint to wrist
    STRIDE_M = 1.4  # one arm-swing cycle per stride
    SWING_RAD = 0.35

    def __init__(
        self,
        actor_id: str,
        *,
        start_s: float,
        path_xy_m: Sequence[Sequence[float]],
        speed_mps: float,
        dwell_s: Sequence[float] | None,
        rng: np.random.Generator,
        floor_z_m: float = 0.0,
        height_m: float = 1.75,
        radius_m: float = 0.18,
        reflectance: float = 0.45,
        vanish_at_end: bool = False,
    ) -> None:
        self.id = actor_id
        self.start_s = float(start_s)
        self.path = np.asarray(path_xy_m, dtype=np.float64).reshape(-1, 2)
        if len(self.path) < 2:
            raise ValueError(f"actor {actor_id!r}: a path needs at least 2 waypoints")
        if speed_mps <= 0:
            raise ValueError(f"actor {actor_id!r}: speed_mps must be > 0, got {speed_mps}")
        self.speed_mps = float(speed_mps)
        dwell = np.zeros(len(self.path)) if dwell_s is None else np.asarray(dwell_s, dtype=np.float64)
        if dwell.shape != (len(self.path),) or (dwell < 0).any():
            raise ValueError(f"actor {actor_id!r}: dwell_s needs one value >= 0 per waypoint")
        self.floor_z_m = floor_z_m
        self.height_m, self.radius_m = height_m, radius_m
        self.vanish_at_end = vanish_at_end
        self.gait_phase_rad = float(rng.uniform(0.0, 2.0 * math.pi))
        # Timeline: dwell at waypoint i, then walk segment i -> i+1.
        seg = np.diff(self.path, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._heading = np.array([s / n if n > 0 else np.array([1.0, 0.0]) for s, n in zip(seg, self._seg_len)])
        times = [0.0]
        for i, length in enumerate(self._seg_len):
            times.append(times[-1] + dwell[i])
            times.append(times[-1] + length / self.speed_mps)
        times.append(times[-1] + dwell[-1])
        self._times = np.array(times)  # knots: [dwell0 start, walk0 start, walk0 end, ...]
        self.end_s = self.start_s + float(self._times[-1])
        shoulder_z = floor_z_m + height_m - 2 * self.HEAD_RADIUS_M - 0.03
        self._torso = ShapeSpec("capsule", (radius_m, max(0.0, shoulder_z - floor_z_m - 2 * radius_m), 0.0), reflectance)
        self._head = ShapeSpec("sphere", (self.HEAD_RADIUS_M, 0.0, 0.0), reflectance)
        self._arm = ShapeSpec("capsule", (self.ARM_RADIUS_M, self.ARM_LENGTH_M, 0.0), reflectance)
        self._shoulder_z = shoulder_z - 0.05

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, bool, float] | None:
        """(xy, heading, walking, distance walked) at scenario time t_s, or None if absent."""
        tau = t_s - self.start_s
        if tau < 0 or (self.vanish_at_end and tau > self._times[-1]):
            return None
        k = int(np.searchsorted(self._times, tau, side="right")) - 1
        k = min(max(k, 0), len(self._times) - 2)
        seg = k // 2
        walked_before = float(self._seg_len[: min(seg, len(self._seg_len))].sum())
        if seg >= len(self._seg_len):  # final dwell and after
            return self.path[-1].copy(), self._heading[-1], False, float(self._seg_len.sum())
        if k % 2 == 0:  # dwelling at waypoint seg
            heading = self._heading[max(seg - 1, 0)] if seg > 0 else self._heading[0]
            return self.path[seg].copy(), heading, False, walked_before
        frac = (tau - self._times[k]) * self.speed_mps
        frac = min(frac, self._seg_len[seg])
        return self.path[seg] + self._heading[seg] * frac, self._heading[seg], True, walked_before + frac

    def bodies_at(self, t_s: float) -> list[Body]:
        state = self.state_at(t_s)
        if state is None:
            return []
        xy, heading, walking, walked = state
        fwd = np.array([heading[0], heading[1], 0.0])
        side = np.array([-heading[1], heading[0], 0.0])
        up = np.array([0.0, 0.0, 1.0])
        rot = _frame_z_along(up, fwd)
        r = self.radius_m
        torso_z = self.floor_z_m + r + 0.5 * self._torso.size_m[1]
        bodies = [
            Body("torso", self._torso, _pose(rot, np.array([xy[0], xy[1], torso_z]))),
            Body("head", self._head, _pose(rot, np.array([xy[0], xy[1], self.floor_z_m + self.height_m - self.HEAD_RADIUS_M]))),
        ]
        swing = self.SWING_RAD * math.sin(2 * math.pi * walked / self.STRIDE_M + self.gait_phase_rad) if walking else 0.0
        for name, sign in (("arm_left", 1.0), ("arm_right", -1.0)):
            shoulder = np.array([xy[0], xy[1], self._shoulder_z]) + side * sign * (r + self.ARM_RADIUS_M + 0.01)
            phi = sign * swing  # arms swing in opposition
            down = -math.cos(phi) * up + math.sin(phi) * fwd
            centre = shoulder + down * (0.5 * self.ARM_LENGTH_M)
            bodies.append(Body(name, self._arm, _pose(_frame_z_along(-down, fwd), centre)))
        return bodies


class Reach:
    """A straight arm reaching from ``from_m`` toward ``target_m`` at ``speed_mps``, stopping
    ``stop_short_m`` short of it, holding for ``hold_s``, then retracting the same way.

    Bodies: the forearm with the hand (a capsule, its leading tip on the reach path) and the
    upper arm behind it. Present only from ``start_s`` until fully retracted.
    """

    FOREARM = (0.045, 0.30)  # radius, cylinder length: elbow to finger tips less the caps
    UPPER_ARM = (0.055, 0.26)

    def __init__(
        self,
        actor_id: str,
        *,
        start_s: float,
        from_m: Sequence[float],
        target_m: Sequence[float],
        speed_mps: float,
        stop_short_m: float,
        hold_s: float,
        reflectance: float = 0.5,
    ) -> None:
        self.id = actor_id
        self.start_s = float(start_s)
        self.from_m = np.asarray(from_m, dtype=np.float64)
        self.target_m = np.asarray(target_m, dtype=np.float64)
        span = self.target_m - self.from_m
        dist = float(np.linalg.norm(span))
        if dist <= stop_short_m:
            raise ValueError(f"actor {actor_id!r}: from_m is already within stop_short_m of the target")
        if speed_mps <= 0:
            raise ValueError(f"actor {actor_id!r}: speed_mps must be > 0, got {speed_mps}")
        self.direction = span / dist
        self.travel_m = dist - stop_short_m
        self.speed_mps = float(speed_mps)
        self.hold_s = float(hold_s)
        self._out_s = self.travel_m / self.speed_mps
        self.end_s = self.start_s + 2 * self._out_s + self.hold_s
        self._forearm = ShapeSpec("capsule", (self.FOREARM[0], self.FOREARM[1], 0.0), reflectance)
        self._upper = ShapeSpec("capsule", (self.UPPER_ARM[0], self.UPPER_ARM[1], 0.0), reflectance)
        self._rot = _frame_z_along(self.direction, np.array([0.0, 0.0, 1.0]))

    def extension_at(self, t_s: float) -> float | None:
        """How far the hand tip has travelled from from_m at t_s, m (None = not present)."""
        tau = t_s - self.start_s
        if tau < 0 or tau > self.end_s - self.start_s:
            return None
        if tau <= self._out_s:
            return tau * self.speed_mps
        if tau <= self._out_s + self.hold_s:
            return self.travel_m
        return max(0.0, self.travel_m - (tau - self._out_s - self.hold_s) * self.speed_mps)

    def tip_at(self, t_s: float) -> np.ndarray | None:
        ext = self.extension_at(t_s)
        return None if ext is None else self.from_m + self.direction * ext

    def bodies_at(self, t_s: float) -> list[Body]:
        tip = self.tip_at(t_s)
        if tip is None:
            return []
        (rf, lf), (ru, lu) = self.FOREARM, self.UPPER_ARM
        d = self.direction
        fore_c = tip - d * (rf + 0.5 * lf)
        upper_c = tip - d * (2 * rf + lf + ru + 0.5 * lu)
        return [
            Body("forearm", self._forearm, _pose(self._rot, fore_c)),
            Body("upper_arm", self._upper, _pose(self._rot, upper_c)),
        ]


@dataclass(frozen=True)
class ContactBox:
    """A static box objects land on: world_from_box (4, 4), full extents (3,)."""

    world_from_box: np.ndarray
    size_m: np.ndarray


class Throw:
    """An object on a ballistic path: p(t) = p0 + v0 t + g t^2/2, tumbling at a constant
    angular velocity, until it touches the floor or a static box (then it vanishes, or rests)."""

    MAX_FLIGHT_S = 10.0

    def __init__(
        self,
        actor_id: str,
        *,
        start_s: float,
        spec: ShapeSpec,
        origin_m: Sequence[float],
        velocity_mps: Sequence[float],
        spin_rad_s: Sequence[float],
        initial_rotation: np.ndarray,
        floor_z_m: float,
        boxes: Sequence[ContactBox] = (),
        on_contact: Literal["vanish", "rest"] = "vanish",
    ) -> None:
        self.id = actor_id
        self.start_s = float(start_s)
        self.spec = spec
        self.p0 = np.asarray(origin_m, dtype=np.float64)
        self.v0 = np.asarray(velocity_mps, dtype=np.float64)
        self.spin = np.asarray(spin_rad_s, dtype=np.float64)
        self.r0 = np.asarray(initial_rotation, dtype=np.float64)
        self.on_contact = on_contact
        self.contact_s = self._contact_time(floor_z_m, boxes)
        self.end_s = self.start_s + self.contact_s if on_contact == "vanish" else math.inf

    def position_at_flight(self, tau: float) -> np.ndarray:
        """Centre of the object tau seconds into its flight (no contact applied)."""
        return self.p0 + self.v0 * tau + 0.5 * GRAVITY_MPS2 * tau * tau

    def _contact_time(self, floor_z_m: float, boxes: Sequence[ContactBox]) -> float:
        br = self.spec.bounding_radius_m
        # Floor: z0 + vz t - g t^2/2 = floor + br, the later root.
        g = -GRAVITY_MPS2[2]
        dz = self.p0[2] - (floor_z_m + br)
        if dz <= 0:
            t_floor = 0.0
        else:
            t_floor = (self.v0[2] + math.sqrt(self.v0[2] ** 2 + 2 * g * dz)) / g
        t_floor = min(t_floor, self.MAX_FLIGHT_S)
        if not boxes:
            return t_floor
        taus = np.arange(0.0, t_floor, 0.001)
        if not len(taus):
            return t_floor
        pos = self.p0 + np.outer(taus, self.v0) + 0.5 * np.outer(taus * taus, GRAVITY_MPS2)
        hit = np.zeros(len(taus), dtype=bool)
        for box in boxes:
            local = (pos - box.world_from_box[:3, 3]) @ box.world_from_box[:3, :3]
            hit |= np.all(np.abs(local) <= 0.5 * box.size_m + br, axis=1)
        # An object thrown from inside a box's margin (e.g. from just above a table) is not
        # "in contact" until it has left it once.
        start = 0
        if hit[0]:
            outside = np.flatnonzero(~hit)
            if not len(outside):
                return t_floor
            start = int(outside[0])
        later = np.flatnonzero(hit[start:])
        if len(later):
            return float(taus[start + later[0]])
        return t_floor

    def pose_at(self, t_s: float) -> np.ndarray | None:
        """world_from_shape (4, 4) at scenario time t_s, or None when absent."""
        tau = t_s - self.start_s
        if tau < 0:
            return None
        if tau > self.contact_s:
            if self.on_contact == "vanish":
                return None
            tau = self.contact_s
        rot = _rotation_from_vector(self.spin * tau) @ self.r0
        return _pose(rot, self.position_at_flight(tau))

    def bodies_at(self, t_s: float) -> list[Body]:
        pose = self.pose_at(t_s)
        if pose is None:
            return []
        tau = t_s - self.start_s
        if tau >= self.contact_s:  # resting where it landed
            return [Body("object", self.spec, pose)]
        return [Body("object", self.spec, pose, self.v0 + GRAVITY_MPS2 * tau, self.contact_s - tau)]
