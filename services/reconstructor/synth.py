"""An analytic light-curtain renderer for the reconstructor's tests and benchmark.

Ray-casts the static scene (floor, the cell's boxes, the robots' collision primitives at a
joint state, extra world shapes) with Open3D's RaycastingScene once per sweep, then images
each curtain in closed form: a pixel returns when its surface point lies inside the laser
slab of its column, with the public simulator's linear profile ``1 - |Δ|/(thickness/2)``,
the surface reflectance, a 1/r² falloff, Gaussian noise and the noise floor. The laser's own
shadow is modelled (a second cast from the laser origin).

This is a ground-truth tool, not a service: the real simulated device is the driver's
``SimDevice``; the reconstructor's core does not depend on which renderer made its frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from common.config import Cell
from common.messages import Frame, Shape
from common.sensor import SensorModel

# Intensity of a white (reflectance 1) surface at this distance, centred in the slab.
_REFERENCE_DISTANCE_M = 2.5


@dataclass
class Scene:
    """A ray-casting scene with one reflectance per geometry id."""

    raycast: o3d.t.geometry.RaycastingScene
    reflectance: np.ndarray  # (G,) per geometry id
    owners: list[str]  # per geometry id: 'static', a robot id or an actor id

    def distance_to_surface(self, points_world: np.ndarray, owner: str | None = None) -> np.ndarray:
        """(N,) unsigned distance of world points to the scene's surfaces (all of them)."""
        q = o3d.core.Tensor(np.asarray(points_world, dtype=np.float32))
        return self.raycast.compute_distance(q).numpy().astype(np.float64)


def _mesh_at(mesh: o3d.geometry.TriangleMesh, world_from: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    mesh.transform(world_from)
    return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def _box(size: tuple[float, float, float], world_from_centre: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate([-size[0] / 2, -size[1] / 2, -size[2] / 2])
    return _mesh_at(m, world_from_centre)


def _cylinder(radius: float, length: float, world_from_centre: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=length, resolution=64, split=1)
    return _mesh_at(m, world_from_centre)


def _sphere(radius: float, world_from_centre: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=24)
    return _mesh_at(m, world_from_centre)


def build_scene(
    cell: Cell,
    *,
    robot_q: dict[str, np.ndarray] | None = None,
    shapes: tuple[Shape, ...] | list[Shape] = (),
    robot_reflectance: float = 0.5,
) -> Scene:
    """The cell's static geometry, the robots at ``robot_q`` (id -> joints; omitted robots
    are not drawn) and any extra world shapes."""
    scene = o3d.t.geometry.RaycastingScene()
    refl: list[float] = []
    owners: list[str] = []

    def add(mesh: o3d.t.geometry.TriangleMesh, r: float, owner: str) -> None:
        scene.add_triangles(mesh)
        refl.append(r)
        owners.append(owner)

    sx, sy = cell.doc.cell.size_m
    floor = np.eye(4)
    floor[:3, 3] = (sx / 2, sy / 2, cell.static.floor_z_m - 0.05)
    add(_box((sx, sy, 0.1), floor), cell.static.floor_reflectance, "static")
    for b in cell.static.boxes:
        add(_box(b.size_m, b.world_from_box), b.reflectance, "static")
    for rid, q in (robot_q or {}).items():
        model = cell.robot_models[rid]
        for prim, world_from_prim in model.primitive_poses_in_world(q, cell.robot(rid).world_from_base):
            if prim.kind == "cylinder":
                add(_cylinder(prim.radius_m, prim.length_m, world_from_prim), robot_reflectance, rid)
            elif prim.kind == "sphere":
                add(_sphere(prim.radius_m, world_from_prim), robot_reflectance, rid)
            else:
                add(_box(prim.size_m, world_from_prim), robot_reflectance, rid)
    for s in shapes:
        w = np.asarray(s.world_from_shape, dtype=np.float64)
        if s.kind == "box":
            add(_box(tuple(s.size_m), w), s.reflectance, s.owner)
        elif s.kind == "sphere":
            add(_sphere(s.size_m[0], w), s.reflectance, s.owner)
        else:
            add(_cylinder(s.size_m[0], s.size_m[1], w), s.reflectance, s.owner)
            if s.kind == "capsule":
                for end in (-0.5, 0.5):
                    cap = w @ _translation((0.0, 0.0, end * s.size_m[1]))
                    add(_sphere(s.size_m[0], cap), s.reflectance, s.owner)
    return Scene(scene, np.asarray(refl), owners)


def _translation(xyz: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = xyz
    return t


@dataclass
class SurfaceView:
    """What each pixel sees, cast once per sweep: its surface point in the sensor frame."""

    points_sensor: np.ndarray  # (H*W, 3), NaN where the ray hits nothing or the laser is shadowed
    reflectance: np.ndarray  # (H*W,)
    owner_index: np.ndarray  # (H*W,) geometry id, -1 none


def pixel_rays_sensor(model: SensorModel) -> np.ndarray:
    """(H*W, 3) unnormalised pixel ray directions (z = 1) in the sensor frame, row-major."""
    rows, cols = np.meshgrid(np.arange(model.height), np.arange(model.width), indexing="ij")
    x = (cols.ravel() - model.cx) / model.fx
    y = model.row_slopes[rows.ravel()]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def view(model: SensorModel, scene: Scene, world_from_sensor: np.ndarray, *, laser_shadow: bool = True) -> SurfaceView:
    """Cast every pixel ray of a sensor at its TRUE pose into the scene."""
    d_s = pixel_rays_sensor(model)
    d_s = d_s / np.linalg.norm(d_s, axis=1, keepdims=True)
    rot, origin = world_from_sensor[:3, :3], world_from_sensor[:3, 3]
    d_w = d_s @ rot.T
    rays = np.hstack([np.broadcast_to(origin, d_w.shape), d_w]).astype(np.float32)
    hit = scene.raycast.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t)
    p_s = d_s * t[:, None]
    if laser_shadow:
        laser_w = origin + rot @ np.array([model.baseline_m, 0.0, 0.0])
        p_w = p_s @ rot.T + origin
        to_p = p_w - laser_w
        dist = np.linalg.norm(to_p, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            dirs = to_p / dist[:, None]
        lrays = np.hstack([np.broadcast_to(laser_w, dirs.shape), np.nan_to_num(dirs)]).astype(np.float32)
        lt = scene.raycast.cast_rays(o3d.core.Tensor(lrays))["t_hit"].numpy().astype(np.float64)
        ok &= ~(lt < dist - 0.005)
    p_s[~ok] = np.nan
    refl = np.where(ok, scene.reflectance[np.clip(gid, 0, len(scene.reflectance) - 1)], 0.0)
    return SurfaceView(p_s, refl, np.where(ok, gid, -1))


def planar_sweep_ranges(model: SensorModel, depths_m: np.ndarray) -> np.ndarray:
    """(F, W) per-column ranges of fronto-parallel planar curtains at the given depths; NaN
    where the laser cannot reach the column (outside its FOV)."""
    depths_m = np.asarray(depths_m, dtype=np.float64)
    ranges = depths_m[:, None] / model.column_dirs_xz[None, :, 1]
    for k in range(len(ranges)):
        ranges[k, ~model.in_laser_fov(ranges[k])] = np.nan
    return ranges


def image(
    model: SensorModel,
    surface: SurfaceView,
    ranges_m: np.ndarray,
    *,
    noise_std: float = 0.01,
    ambient: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(H, W) intensity of one curtain (per-column ranges, NaN = laser off) over the surface."""
    rng = rng or np.random.default_rng(0)
    p = surface.points_sensor
    cols = np.tile(np.arange(model.width), model.height)
    r = np.asarray(ranges_m, dtype=np.float64)[cols]
    d = model.column_dirs_xz[cols]
    # Where the pixel's ray crosses its column's laser sheet; the slab's thickness is measured
    # along the camera ray (the triangulation stretches the beam's width by z/b), so the
    # profile is in the distance along the ray between that crossing and the surface.
    with np.errstate(invalid="ignore", divide="ignore"):
        depth_sheet = r * d[:, 1]
        delta = np.abs(p[:, 2] - depth_sheet) * np.sqrt(1.0 + (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2)
        half = model.thickness_m(p[:, 2]) / 2.0
        dist2 = np.einsum("ij,ij->i", p, p)
        prof = np.clip(1.0 - delta / half, 0.0, None)
        inten = surface.reflectance * prof * (_REFERENCE_DISTANCE_M**2 / dist2)
    inten = np.nan_to_num(inten, nan=0.0)
    if noise_std > 0 or ambient > 0:
        inten = inten + ambient + rng.normal(0.0, noise_std, inten.shape)
    return inten.reshape(model.height, model.width)


def sparse_frame(
    model: SensorModel,
    intensity: np.ndarray,
    ranges_m: np.ndarray,
    *,
    noise_floor: float,
    kind: str = "sweep",
    frame_seq: int = 0,
    capture_ns: int = 0,
    sweep_id: int = -1,
    sweep_index: int = -1,
    sweep_size: int = 0,
) -> Frame:
    """A wire Frame of the pixels above the noise floor (what the driver publishes)."""
    rows, cols = np.nonzero(intensity > noise_floor)
    return Frame(
        stamp_ns=capture_ns,
        seq=frame_seq,
        sensor=model.sensor_id,
        frame_seq=frame_seq,
        capture_ns=capture_ns,
        kind=kind,
        rows=model.height,
        cols=model.width,
        ranges_m=np.asarray(ranges_m, dtype=np.float32),
        pixel_rows=rows.astype(np.uint16),
        pixel_cols=cols.astype(np.uint16),
        pixel_intensities=intensity[rows, cols].astype(np.float32),
        sweep_id=sweep_id,
        sweep_index=sweep_index,
        sweep_size=sweep_size,
    )


def render_sweep(
    model: SensorModel,
    scene: Scene,
    world_from_sensor: np.ndarray,
    ranges_m: np.ndarray,
    *,
    noise_floor: float,
    sweep_id: int = 0,
    noise_std: float = 0.01,
    seed: int = 0,
    start_ns: int = 1,
) -> list[Frame]:
    """Image a whole sweep (F, W) of curtains at the sensor's true pose into wire Frames."""
    rng = np.random.default_rng(seed)
    surface = view(model, scene, world_from_sensor)
    n = len(ranges_m)
    period_ns = int(1e9 / model.fps)
    return [
        sparse_frame(
            model,
            image(model, surface, ranges_m[k], noise_std=noise_std, rng=rng),
            ranges_m[k],
            noise_floor=noise_floor,
            frame_seq=k,
            capture_ns=start_ns + k * period_ns,
            sweep_id=sweep_id,
            sweep_index=k,
            sweep_size=n,
        )
        for k in range(n)
    ]


def scaled_sensor(cell: Cell, sensor_id: str, scale: float):
    """The cell's sensor config at a reduced resolution (tests): intrinsics scaled by ``scale``."""
    cfg = cell.sensor(sensor_id)
    k = cfg.intrinsics
    k2 = k.model_copy(
        update=dict(
            fx=k.fx * scale, fy=k.fy * scale, cx=(k.cx + 0.5) * scale - 0.5, cy=(k.cy + 0.5) * scale - 0.5,
            width=max(2, round(k.width * scale)), height=max(2, round(k.height * scale)),
        )
    )
    return cfg.model_copy(update=dict(intrinsics=k2))
