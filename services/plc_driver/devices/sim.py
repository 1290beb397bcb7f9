"""SimDevice: a simulated programmable light curtain that renders frames of a simulated world.

Stable API (the reconstructor's benchmark and tests use it directly)::

    dev = SimDevice(sensor_model, cell, seed=0, decimate=1)
    dev.set_world(world_state)             # WorldState from testbed_sim (robots by joints, actors by shapes)
    frame = dev.image(ranges_m, start_ns)  # the renderer: ranges_m (dev.cols,) per column (NaN = laser off)
    frame.intensity                        # (dev.rows, dev.cols) float32 0..1
    frame.imaged_ranges_m, frame.clamped   # where the galvo actually put the curtain
    dev.model                              # SensorModel at the device's resolution (use it for geometry)
    dev.set_laser(on, power=1.0); dev.inject_fault("galvo_stuck" | "laser_power_drop", factor=0.5)
    img = dev.flood_image(world_state, tags=[FlangeTag(...)])  # (rows, cols) float32 0..1, laser off

The driver goes through the device seam (devices/base.py): ``submit(slot, ranges, start_ns,
now_ns)`` before the slot's exposure, ``receive(slot, start_ns, now_ns)`` after it (rendered then,
from the world snapshots around the exposure), ``status(now_ns)``. A stuck galvo trips the
device's eye-safety interlock at once (a galvo driver's fault output wired to the laser enable):
the laser stays off, whatever ``set_laser`` asks, and ``status`` says why.

Physics per frame (DESIGN section 3; every approximation is listed in docs/plc_driver.md):

1. Galvo: the commanded beam angle per column is tracked column by column with the beam-angle
   step limited to ``model.max_step_rad`` (velocity) and its change to ``model.max_step_change_rad``
   (acceleration); angles beyond the laser FOV are laser-off columns. The imaged ranges are
   ``model.ranges_from_laser_angles(actual)``; ``clamped`` when actual differs from commanded.
2. Depth per pixel: the static scene (floor, configured boxes, the reference sheet) is cast
   once at construction; each frame only the dynamic primitives (robot links from their joints,
   actor shapes) are cast analytically inside the pixel rectangle each one projects to, and
   combined by minimum depth. ``set_world`` only queues a snapshot (the last ``WORLD_HISTORY``
   are kept); each frame renders the two that bracket its exposure (the newest at or before
   its start, the first at or after its end, else the newest), moving every solid linearly
   between them over the rolling-shutter sweep in up to ``motion_blocks`` column blocks, and
   extrapolating at most ``MAX_EXTRAPOLATION_S`` past the newest. So a frame imaged late (the
   driver catching up on the camera's buffered slots) still shows the world of its own
   exposure. A shape in free flight (a thrown object: its snapshot carries its velocity and
   how long it flies on) follows its parabola past the newest snapshot instead, up to
   ``FREE_FLIGHT_EXTRAPOLATION_S`` and never past its landing: on a loaded machine the newest
   snapshot is sometimes 100 ms old, and capped there a thrown object would be drawn 20-40 cm
   behind, missing the one frame it lies in the curtain. ``capture_ns`` is the frame's
   mid-exposure.
3. Return of pixel (v, c) with surface depth z and curtain depth z_c in column c:
   ``I = reflectance · max(0, 1 - |z - z_c| / (thickness(z_c)/2)) · power · (z_ref/z)²``
   with ``thickness = SensorModel.thickness_m``; zero where the surface point is shadowed from
   the laser origin (a shadow map of the world seen from the laser, at half resolution).
4. Camera: ``+ ambient + N(0, noise_sigma)`` per pixel, clipped to 0..1 (saturation). The
   read noise is drawn ahead into a bank of unit-normal frames (seeded
   ``numpy.random.default_rng``); each frame reads one bank frame at a random row and column
   offset, and ``NOISE_REFRESH_ROWS`` bank rows are redrawn per frame. Every pixel of every
   frame is N(0, noise_sigma); drawing a full frame of normals instead costs ~5 ms here, a
   third of a 60 Hz frame.

``flood_image`` is the camera alone, laser off, in ambient (or flood) light: every surface at
``exposure · reflectance``, AprilTags on robot flanges drawn exactly (devices/simtag.py), then
defocus blur (a Gaussian of ``blur_sigma_px``) and shot and read noise. The hand-eye calibration
(``plcsafe calibrate``) images its tag this way.

The reference sheet is a white target behind an attenuating filter, fixed at
``reference.range_m`` in the reference columns of every frame, so its return on a reference
curtain is ``reference_level`` (about 0.7, below saturation, so that a power drop shows).
Same world, same calls, same seed: same frames.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace
from typing import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter

from common.config import Cell, SensorConfig
from common.keys import Keys
from common.messages import GRAVITY_MPS2, WorldState
from common.runtime.api import Input
from common.sensor import SensorModel
from services.plc_driver.devices.base import DeviceFrame, DeviceStatus, SlotBook, SlottedDevice, check_laser_power, missed_frame
from services.plc_driver.devices.simtag import FlangeTag, render_tag
from services.plc_driver.geometry import Solid, View, cast_solid, cast_static, pixel_rects, solid_from_world

FAULTS = ("galvo_stuck", "laser_power_drop")
GALVO_INTERLOCK = "galvo fault: the mirror does not follow its command"

ROBOT_REFLECTANCE = 0.6
Z_REF_M = 2.0  # a white surface at this depth returns ~1 on the curtain's centre line
AMBIENT = 0.01  # ambient light left after the sensor's ambient subtraction
NOISE_SIGMA = 0.006  # read noise, in intensity units
REFERENCE_LEVEL = 0.7
SHADOW_EPS_M = 0.03  # a point is shadowed when the laser sees something this much nearer
MOTION_BLOCKS = 8  # at most this many column blocks per frame, each rendered at its own exposure time
MOTION_STEP_M = 0.01  # a solid gets enough blocks (1, 2, 4 or 8) to move less than this within one
MAX_EXTRAPOLATION_S = 0.05  # past the latest world snapshot, for everything but free flight
FREE_FLIGHT_EXTRAPOLATION_S = 0.24  # a body in free flight follows its parabola this far past it
NOISE_BANK_FRAMES = 4  # frames of read noise drawn ahead
NOISE_BANK_PAD = 64  # a frame reads its bank frame at a random offset of up to this many rows and columns
NOISE_REFRESH_ROWS = 16  # bank rows redrawn per frame: the whole bank is new every ~180 frames
FLOOD_EXPOSURE = 0.8  # flood image: a surface of reflectance 1 reads this (laser off, ambient or flood light)
FLOOD_BLUR_PX = 0.7  # flood image: defocus, the sigma of a Gaussian blur in pixels
FLOOD_FULL_WELL = 2000.0  # flood image: photo-electrons at saturation; shot noise sigma = sqrt(I / this)
WORLD_HISTORY = 24  # world snapshots kept (240 ms at the simulator's 100 Hz): the driver's backlog is shorter
WORLD_INPUT_DEPTH = 16  # snapshots waiting between two turns of the driver's loop


def decimated_config(cfg: SensorConfig, factor: int) -> SensorConfig:
    """The same sensor imaged at 1/factor resolution (pixel centres kept consistent)."""
    if factor == 1:
        return cfg
    k = cfg.intrinsics
    w, h = k.width // factor, k.height // factor
    intr = k.model_copy(update=dict(
        fx=k.fx / factor, fy=k.fy / factor,
        cx=(k.cx + 0.5) / factor - 0.5, cy=(k.cy + 0.5) / factor - 0.5,
        width=w, height=h,
    ))
    a, b = cfg.reference.columns
    ref = cfg.reference.model_copy(update=dict(columns=(a // factor, max(a // factor + 1, -(-b // factor)))))
    return cfg.model_copy(update=dict(intrinsics=intr, reference=ref))


def track_galvo(angles_rad: np.ndarray, max_step_rad: float, max_step_change_rad: float) -> np.ndarray:
    """Beam angles (W,) a galvo produces when commanded angles_rad (NaN = laser off, which breaks
    the chain: the galvo is free to reposition while the laser is off). A chain that satisfies the
    limits is followed exactly; otherwise the galvo moves toward each target as fast as its
    velocity and acceleration limits allow (it may overshoot; the mirror's travel exceeds the
    laser's usable FOV, and the caller blanks the laser outside it)."""
    out = np.array(angles_rad, dtype=np.float64)
    prev = math.nan
    step = 0.0
    for c in range(out.size):
        target = out[c]
        if not math.isfinite(target):
            prev = math.nan
            continue
        if not math.isfinite(prev):
            nxt = out[c + 1] if c + 1 < out.size else math.nan
            step = (nxt - target) if math.isfinite(nxt) else 0.0
            step = max(-max_step_rad, min(max_step_rad, step))
            prev = target
            out[c] = target
            continue
        want = target - prev
        want = max(step - max_step_change_rad, min(step + max_step_change_rad, want))
        want = max(-max_step_rad, min(max_step_rad, want))
        step = want
        prev = prev + step
        out[c] = prev
    return out


class _Scene:
    """The dynamic solids of one instant (or one block of columns) with their pixel rectangles
    in the camera and laser views, as arrays."""

    def __init__(self, base: list[Solid], poses: np.ndarray, cam, laser):
        self.base = base  # kind, size, reflectance, owner of each solid
        self.poses = poses  # (N, 4, 4) sensor_from_shape
        self.cam_rects, self.cam_ok, self.cam_zrange = cam
        self.laser_rects, self.laser_ok, self.laser_zrange = laser

    def solid(self, n: int) -> Solid:
        b = self.base[n]
        return b if b.sensor_from_shape is self.poses[n] else Solid(b.kind, self.poses[n], b.size_m, b.reflectance, b.owner)


_NO_FREE_FLIGHT = (np.zeros(0, dtype=np.intp), np.zeros((0, 3)), np.zeros(0))


def _same_structure(a: list[Solid], b: list[Solid]) -> bool:
    return len(a) == len(b) and all(x.kind == y.kind and x.owner == y.owner and x.size_m == y.size_m for x, y in zip(a, b))


class SimDevice(SlottedDevice):
    """A simulated PLC device (see the module docstring for the physics and the stable API)."""

    kind = "sim"  # Detection.device / Health.device: never vouches for a cell that is not simulated
    submit_lead_s = 0.0  # rendered after the exposure: a curtain is in time up to its start

    def __init__(
        self,
        sensor_model: SensorModel,
        cell: Cell,
        *,
        seed: int = 0,
        decimate: int = 1,
        noise_sigma: float = NOISE_SIGMA,
        ambient: float = AMBIENT,
        motion_blocks: int = MOTION_BLOCKS,
        true_world_from_sensor: np.ndarray | None = None,
    ):
        if decimate < 1 or sensor_model.width // decimate < 2:
            raise ValueError(f"decimate must be >= 1 and leave >= 2 columns, got {decimate}")
        self.full_model = sensor_model
        self.decimate = decimate
        self.config = decimated_config(cell.sensor(sensor_model.sensor_id), decimate)
        self.model = SensorModel.from_config(self.config)
        self.cell = cell
        self.noise_sigma = float(noise_sigma)
        self.ambient = float(ambient)
        self._rng = np.random.default_rng(seed)
        self._laser_on = True
        self._power = 1.0
        self._power_factor = 1.0
        self._stuck_angle: float | None = None
        self._last_angle = 0.0
        self._interlock: str | None = None
        m = self.model
        self._book = SlotBook(round(m.frame_period_s * 1e9))
        # Where the sensor really is: the cell file's pose (``model``, what the driver knows),
        # unless told otherwise (a sensor bumped after calibration: the physics uses this).
        self._sensor_from_world = m.sensor_from_world if true_world_from_sensor is None else m.with_pose(true_world_from_sensor).sensor_from_world
        self._gravity_sensor = self._sensor_from_world[:3, :3] @ np.asarray(GRAVITY_MPS2)
        self.camera = View(np.zeros(3), m.fx, m.fy, m.cx, m.cy, m.height, m.width)
        # the laser's shadow map: a half-resolution view from the laser origin over its FOV
        fx_l, fy_l = m.fx / 2.0, m.fy / 2.0
        half_u = math.tan(m.laser_half_fov_rad) + 4.0 / fx_l
        cols_l = int(math.ceil(2.0 * half_u * fx_l)) + 1
        self.laser_view = View(np.array([m.baseline_m, 0.0, 0.0]), fx_l, fy_l, (cols_l - 1) / 2.0, (m.cy + 0.5) / 2.0 - 0.5, int(math.ceil(m.height / 2.0)), cols_l)
        depth, refl = cast_static(self.camera, cell.static, self._sensor_from_world)
        a, b = self.config.reference.columns
        self.reference_columns = (a, min(b, m.width))
        ref_range = self.config.reference.range_m
        depth[:, a:b] = ref_range
        refl[:, a:b] = REFERENCE_LEVEL * (ref_range / Z_REF_M) ** 2
        self.static_depth_m = depth.astype(np.float32)
        self.static_depth_m.flags.writeable = False
        self._static_refl = refl.astype(np.float32)
        shadow, _ = cast_static(self.laser_view, cell.static, self._sensor_from_world)
        self._static_shadow = shadow.astype(np.float32)
        self._u = self.camera.u.astype(np.float32)
        self._s = self.camera.s.astype(np.float32)
        self._dz = m.column_dirs_xz[:, 1].copy()
        self._noise = self._rng.standard_normal((NOISE_BANK_FRAMES, m.height + NOISE_BANK_PAD, m.width + NOISE_BANK_PAD), dtype=np.float32)
        self._noise_row = 0  # the next bank row to redraw (rows of all bank frames in turn)
        self._robot_bases: dict[str, np.ndarray] = {}
        self.motion_blocks = int(motion_blocks)
        self._worlds: deque[WorldState] = deque(maxlen=WORLD_HISTORY)
        self._converted: dict[int, tuple[WorldState, list[Solid]]] = {}
        self._selected: tuple[WorldState | None, WorldState] | None = None
        self.set_solids([])
        self.world_stamp_ns = 0

    # ------------------------------------------------------------------ Device protocol

    @property
    def laser_on(self) -> bool:
        """The laser is enabled: asked for and the interlock not tripped."""
        return self._laser_on and self._interlock is None

    @property
    def laser_power(self) -> float:
        return self._power * self._power_factor

    def set_laser(self, on: bool, power: float = 1.0) -> None:
        """Switch the laser; power is relative (0..1). A tripped interlock keeps it off."""
        self._power = check_laser_power(power)
        self._laser_on = bool(on)

    def status(self, now_ns: int) -> DeviceStatus:
        on = self.laser_on
        return DeviceStatus(int(now_ns), on, self.laser_power if on else 0.0, self._stuck_angle is None, self._interlock)

    def receive(self, slot: int, start_ns: int, now_ns: int) -> DeviceFrame:
        """The slot's frame, rendered now from the world around its exposure (or missed)."""
        ranges, missed = self._book.take(slot, start_ns, now_ns)
        status = self.status(start_ns + self._book.period_ns)
        if missed is not None:
            return missed_frame(self.model, slot, start_ns, missed, ranges, status)
        return replace(self.image(ranges, start_ns), slot=slot, galvo_ok=status.galvo_ok, interlock=status.interlock)

    def inject_fault(self, kind: str, factor: float = 0.5) -> None:
        """Inject a hardware fault: ``galvo_stuck`` (the galvo stays at its current angle; the
        interlock switches the laser off) or ``laser_power_drop`` (the laser emits ``factor`` of
        its set power)."""
        if kind == "galvo_stuck":
            self._stuck_angle = self._last_angle
            self._interlock = GALVO_INTERLOCK
        elif kind == "laser_power_drop":
            if not 0.0 <= factor < 1.0:
                raise ValueError(f"laser_power_drop factor must be within [0, 1), got {factor}")
            self._power_factor = float(factor)
        else:
            raise ValueError(f"unknown fault {kind!r}; one of {FAULTS}")

    # ------------------------------------------------------------------ world

    def inputs(self, keys: Keys) -> list[Input]:
        """Every snapshot of the simulated world (a late frame needs its own exposure's)."""
        return [Input(keys.sim_world, WorldState, lambda world, now_ns: self.set_world(world) or [], depth=WORLD_INPUT_DEPTH)]

    def set_world(self, world: WorldState) -> None:
        """Queue a world snapshot: robots (by their joints, through the cell's robot models) and
        actor shapes; robots the cell does not know are ignored. A snapshot not newer than the
        last one replaces the whole history (a new world, not a later instant of this one)."""
        if self._worlds and world.stamp_ns <= self._worlds[-1].stamp_ns:
            self._worlds.clear()
            self._converted.clear()
        self._worlds.append(world)
        self.world_stamp_ns = world.stamp_ns

    def _solids_of(self, world: WorldState) -> list[Solid]:
        """The world's dynamic solids in the sensor frame (converted once per snapshot)."""
        key = id(world)
        cached = self._converted.get(key)
        if cached is not None and cached[0] is world:
            return cached[1]
        sfw = self._sensor_from_world
        solids: list[Solid] = []
        models = self.cell.robot_models
        for robot_id, q in zip(world.robots, world.positions):
            model = models.get(robot_id)
            if model is None:
                continue
            wfb = self._robot_bases.get(robot_id)
            if wfb is None:
                wfb = self._robot_bases[robot_id] = self.cell.robot(robot_id).world_from_base
            for prim, wfp in model.primitive_poses_in_world(np.asarray(q, dtype=np.float64), wfb):
                if prim.kind == "box":
                    size = prim.size_m
                elif prim.kind == "sphere":
                    size = (prim.radius_m, 0.0, 0.0)
                else:
                    size = (prim.radius_m, prim.length_m, 0.0)
                solids.append(solid_from_world(prim.kind, wfp, size, ROBOT_REFLECTANCE, sfw, owner=robot_id))
        for shape in world.shapes:
            solids.append(solid_from_world(shape.kind, shape.world_from_shape, shape.size_m, shape.reflectance, sfw, owner=shape.owner))
        live = {id(w) for w in self._worlds}
        for k in [k for k in self._converted if k not in live]:
            del self._converted[k]
        self._converted[key] = (world, solids)
        return solids

    def _select(self, start_ns: int) -> None:
        """Render from the snapshots that bracket the frame starting at start_ns."""
        if not self._worlds:
            return
        end_ns = start_ns + (self.model.width - 1) * self.model.column_time_s * 1e9
        worlds = self._worlds
        i1 = next((i for i, w in enumerate(worlds) if w.stamp_ns >= end_ns), len(worlds) - 1)
        i0 = next((i for i in range(i1 - 1, -1, -1) if worlds[i].stamp_ns <= start_ns), i1 - 1)
        w1, w0 = worlds[i1], (worlds[i0] if i0 >= 0 else None)
        if self._selected is not None and self._selected[0] is w0 and self._selected[1] is w1:
            return
        self._selected = (w0, w1)
        solids = self._solids_of(w1)
        prev = self._solids_of(w0) if w0 is not None else None
        if prev is not None and _same_structure(prev, solids):
            self._prev = (int(w0.stamp_ns), np.stack([x.sensor_from_shape for x in prev]) if prev else np.zeros((0, 4, 4)))
        else:
            self._prev = None
        self._set(solids)
        self._free = self._free_flight(w1, len(solids))
        self._world_stamp = int(w1.stamp_ns)

    def _free_flight(self, world: WorldState, n_solids: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(solid indices, velocities (n, 3) in the sensor frame, seconds of flight left) of the
        world's bodies in free flight (its shapes are the last of its solids)."""
        first = n_solids - len(world.shapes)
        rot = self._sensor_from_world[:3, :3]
        free = [(first + k, rot @ np.asarray(sh.velocity_mps, dtype=np.float64), sh.free_flight_s)
                for k, sh in enumerate(world.shapes) if sh.velocity_mps is not None and sh.free_flight_s > 0]
        if not free:
            return _NO_FREE_FLIGHT
        idx, vel, left = zip(*free)
        return np.array(idx, dtype=np.intp), np.array(vel), np.array(left)

    def set_solids(self, solids: list[Solid]) -> None:
        """Replace the dynamic world with primitives already in the sensor frame (tests, benches);
        no motion history: the frame shows them as given."""
        self._worlds.clear()
        self._converted.clear()
        self._selected = None
        self._prev = None
        self._world_stamp = None
        self._free = _NO_FREE_FLIGHT
        self._set(list(solids))

    def _set(self, solids: list[Solid]) -> None:
        self._solids = solids
        self._half = np.stack([x.half_extents() for x in solids]) if solids else np.zeros((0, 3))
        poses = np.stack([x.sensor_from_shape for x in solids]) if solids else np.zeros((0, 4, 4))
        self._poses = poses
        self._scene = _Scene(solids, poses, pixel_rects(self.camera, poses, self._half), pixel_rects(self.laser_view, poses, self._half))
        self._scene.poses = [x.sensor_from_shape for x in solids]  # identity with base: no copies
        self._cache_depth: tuple[np.ndarray, np.ndarray] | None = None

    def _scenes(self, start_ns: int) -> list[tuple[int, int, _Scene]]:
        """(col0, col1, scene) per block of columns: the world at each block's exposure time,
        moved linearly from the two latest world snapshots (extrapolated up to MAX_EXTRAPOLATION_S
        past the latest), bodies in free flight moved on their parabola past the latest (up to
        FREE_FLIGHT_EXTRAPOLATION_S, and never past their landing); a single block showing the
        latest world when nothing moves."""
        w = self.model.width
        free_idx, free_v, free_left = self._free
        if (self._prev is None and not free_idx.size) or self.motion_blocks <= 1 or not self._solids:
            return [(0, w, self._scene)]
        t1 = self._world_stamp
        p1 = self._poses
        if self._prev is not None:
            t0, p0 = self._prev
            p0 = p0.copy()
            turned = np.abs(p1[:, :3, :3] - p0[:, :3, :3]).max(axis=(1, 2)) > 0.3  # > ~17 deg: do not blend
            p0[turned, :3, :3] = p1[turned, :3, :3]
        else:  # no history (an actor came or went): as in the latest, but free flight goes on
            t0, p0 = t1 - 1, p1
        span = t1 - t0
        alpha_max = 1.0 + MAX_EXTRAPOLATION_S * 1e9 / span
        delta = p1 - p0
        flying = np.zeros(len(self._solids), dtype=bool)
        flying[free_idx] = True
        velocity = np.zeros((len(self._solids), 3))
        velocity[free_idx] = free_v
        horizon_s = np.zeros(len(self._solids))
        horizon_s[free_idx] = np.minimum(free_left, FREE_FLIGHT_EXTRAPOLATION_S)
        gravity = self._gravity_sensor

        def poses_at(idx: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
            """(k, n, 4, 4) poses of the solids idx at the k instants t_ns."""
            a = np.clip((t_ns - t0) / span, 0.0, alpha_max)
            poses = p0[idx][None] + a[:, None, None, None] * delta[idx][None]
            in_flight = flying[idx]
            fly = idx[in_flight]
            later = t_ns > t1
            if fly.size and later.any():
                dt = np.minimum((t_ns[later] - t1)[:, None] / 1e9, horizon_s[fly][None])  # (k', f)
                sub = poses[np.ix_(later, in_flight)]
                sub[..., :3, 3] = p1[fly][None, :, :3, 3] + dt[..., None] * velocity[fly][None] + 0.5 * dt[..., None] ** 2 * gravity
                poses[np.ix_(later, in_flight)] = sub
            return poses

        ct_ns = self.model.column_time_s * 1e9
        everyone = np.arange(len(self._solids))
        ends = poses_at(everyone, start_ns + np.array([0.0, w - 1]) * ct_ns)  # first, last column
        # how far each solid moves during the frame (translation plus rotation times its size)
        sweep = np.linalg.norm(ends[1, :, :3, 3] - ends[0, :, :3, 3], axis=1) + np.abs(ends[1, :, :3, :3] - ends[0, :, :3, :3]).max(axis=(1, 2)) * self._half.max(axis=1)
        # blocks per solid: the smallest power of two that keeps its motion per block under MOTION_STEP_M
        need = np.clip(np.ceil(np.log2(np.maximum(sweep / MOTION_STEP_M, 1.0))), 0, math.log2(self.motion_blocks))
        out = []
        for level in np.unique(need).astype(int):
            idx = np.flatnonzero(need == level)
            k = 1 << int(level)
            edges = np.linspace(0, w, k + 1).round().astype(int)
            mids = start_ns + 0.5 * (edges[:-1] + edges[1:] - 1) * ct_ns
            poses = poses_at(idx, mids)  # (k, n, 4, 4)
            n = idx.size
            flat = poses.reshape(-1, 4, 4)
            half = np.tile(self._half[idx], (k, 1))
            cam = pixel_rects(self.camera, flat, half)
            las = pixel_rects(self.laser_view, flat, half)
            base = [self._solids[i] for i in idx]
            for j in range(k):
                sl = slice(j * n, (j + 1) * n)
                out.append((int(edges[j]), int(edges[j + 1]), _Scene(base, poses[j], tuple(a[sl] for a in cam), tuple(a[sl] for a in las))))
        return out

    # ------------------------------------------------------------------ imaging

    def galvo_angles(self, ranges_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(commanded, actual) beam angles (W,) for a curtain; NaN = laser off."""
        m = self.model
        cmd = m.laser_angles_rad(ranges_m)
        cmd = np.where(np.isfinite(cmd) & (np.abs(cmd) <= m.laser_half_fov_rad + 1e-9) & (np.asarray(ranges_m) > 0), cmd, np.nan)
        if self._stuck_angle is not None:
            return cmd, np.where(np.isfinite(cmd), self._stuck_angle, np.nan)
        if m.galvo_feasible(np.where(np.isfinite(cmd), ranges_m, np.nan)):
            return cmd, cmd
        actual = track_galvo(cmd, m.max_step_rad, m.max_step_change_rad)
        return cmd, np.where(np.abs(actual) <= m.laser_half_fov_rad + 1e-9, actual, np.nan)  # blanked outside the FOV

    def depth_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera depth (H, W) f4 (inf = nothing) and reflectance (H, W) f4 of the newest world
        snapshot (computed once per world; do not modify)."""
        if self._worlds:
            self._select(self._worlds[-1].stamp_ns + 1)  # a frame starting after it: the newest, still
        if self._cache_depth is None:
            depth = self.static_depth_m.copy()
            refl = self._static_refl.copy()
            sc = self._scene
            for n in np.flatnonzero(sc.cam_ok):
                solid = sc.solid(n)
                r0, r1, c0, c1 = (int(v) for v in sc.cam_rects[n])
                t = cast_solid(self.camera, solid, (r0, r1, c0, c1))
                d = depth[r0:r1, c0:c1]
                nearer = t < d
                if nearer.any():
                    np.copyto(d, t, where=nearer, casting="unsafe")
                    refl[r0:r1, c0:c1][nearer] = solid.reflectance
            self._cache_depth = (depth, refl)
        return self._cache_depth

    def _shadowed(self, scene: _Scene, il: np.ndarray, jl: np.ndarray, z: np.ndarray) -> np.ndarray:
        """For surface points seen at laser-view pixels (il, jl) with depth z: hidden from the laser."""
        hidden = self._static_shadow[il, jl] < z - SHADOW_EPS_M
        zmax = float(z.max())
        for n in np.flatnonzero(scene.laser_ok & (scene.laser_zrange[:, 0] < zmax - SHADOW_EPS_M)):
            # (solids wholly behind every point cannot shadow them)
            r0, r1, c0, c1 = (int(v) for v in scene.laser_rects[n])
            k = np.flatnonzero((il >= r0) & (il < r1) & (jl >= c0) & (jl < c1) & ~hidden)
            if not k.size:
                continue
            sub = (int(il[k].min()), int(il[k].max()) + 1, int(jl[k].min()), int(jl[k].max()) + 1)
            t = cast_solid(self.laser_view, scene.solid(n), sub)
            hidden[k] = t[il[k] - sub[0], jl[k] - sub[2]] < z[k] - SHADOW_EPS_M
        return hidden

    def _lit_depth(self, scenes, zc: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth and reflectance (H, W), exact at every pixel whose surface may lie in the curtain's
        slab, and the mask of those pixels. A solid is cast only over the columns where it can
        matter: its depth range meets the column's slab, or it may hide a static surface that
        lies in the slab (and only over its scene's block of columns)."""
        depth = self.static_depth_m.copy()
        refl = self._static_refl.copy()
        lit = np.abs(depth - zc) < half
        lo, hi = zc - half, zc + half
        touched = []
        for b0, b1, scene in scenes:
            for n in np.flatnonzero(scene.cam_ok & (scene.cam_rects[:, 2] < b1) & (scene.cam_rects[:, 3] > b0)):
                r0, r1, c0, c1 = (int(v) for v in scene.cam_rects[n])
                c0, c1 = max(c0, b0), min(c1, b1)
                if c0 >= c1:
                    continue
                zmin, zmax = scene.cam_zrange[n]
                cols = (lo[c0:c1] <= zmax) & (hi[c0:c1] >= zmin)
                cols |= lit[r0:r1, c0:c1].any(axis=0)
                k = np.flatnonzero(cols)
                if not k.size:
                    continue
                sub = (r0, r1, c0 + int(k[0]), c0 + int(k[-1]) + 1)
                solid = scene.solid(n)
                t = cast_solid(self.camera, solid, sub)
                d = depth[sub[0]:sub[1], sub[2]:sub[3]]
                nearer = t < d
                if nearer.any():
                    np.copyto(d, t, where=nearer, casting="unsafe")
                    refl[sub[0]:sub[1], sub[2]:sub[3]][nearer] = solid.reflectance
                    touched.append(sub)
        for r0, r1, c0, c1 in touched:
            lit[r0:r1, c0:c1] = np.abs(depth[r0:r1, c0:c1] - zc[c0:c1]) < half[c0:c1]
        return depth, refl, lit

    def _read_noise(self) -> np.ndarray:
        """(H, W) float32 ambient + N(0, noise_sigma): a window of the noise bank, then the bank's
        next rows redrawn."""
        m = self.model
        k, dy, dx = self._rng.integers((NOISE_BANK_FRAMES, NOISE_BANK_PAD + 1, NOISE_BANK_PAD + 1))
        img = np.multiply(self._noise[k, dy:dy + m.height, dx:dx + m.width], np.float32(self.noise_sigma))
        img += np.float32(self.ambient)
        rows = self._noise.reshape(-1, self._noise.shape[2])
        r = self._noise_row
        n = min(NOISE_REFRESH_ROWS, rows.shape[0] - r)
        self._rng.standard_normal(out=rows[r:r + n], dtype=np.float32)
        self._noise_row = (r + n) % rows.shape[0]
        return img

    def image(self, ranges_m: np.ndarray, start_ns: int) -> DeviceFrame:
        """Image the curtain ranges_m (W,) (m along each column's ray; NaN = laser off)."""
        m = self.model
        ranges = np.asarray(ranges_m, dtype=np.float64)
        if ranges.shape != (m.width,):
            raise ValueError(f"ranges_m must have shape ({m.width},), got {ranges.shape}")
        self._select(int(start_ns))
        cmd, actual = self.galvo_angles(ranges)
        finite = np.isfinite(actual)
        if finite.any():
            self._last_angle = float(actual[finite][-1])
        planned = np.isfinite(cmd)
        clamped = bool(np.any(~finite[planned]) or np.any(np.abs(actual[planned & finite] - cmd[planned & finite]) > 1e-6))
        imaged = m.ranges_from_laser_angles(actual)
        commanded = np.where(np.isfinite(cmd), ranges, np.nan)

        img = self._read_noise()
        if self.laser_on and self.laser_power > 0 and np.isfinite(imaged).any():
            zc = (imaged * self._dz).astype(np.float32)
            half = (0.5 * m.thickness_m(zc)).astype(np.float32)
            off = ~np.isfinite(zc)
            zc[off] = -1e6  # laser-off columns: no surface is ever inside their slab
            half[off] = 0.0
            scenes = self._scenes(int(start_ns))
            depth, refl, lit_mask = self._lit_depth(scenes, zc, half)
            idx = np.flatnonzero(lit_mask)
            if idx.size:
                rows, cols = np.divmod(idx, m.width)
                z = depth.ravel()[idx]
                weight = 1.0 - np.abs(z - zc[cols]) / half[cols]
                a, b = self.reference_columns
                on_sheet = (cols >= a) & (cols < b)  # nothing sits between the laser and the sheet
                lv = self.laser_view
                jl = np.rint(lv.fx * (z * self._u[cols] - lv.origin_sensor[0]) / z + lv.cx).astype(np.intp)
                il = np.rint(lv.fy * self._s[rows] + lv.cy).astype(np.intp)
                inside = (jl >= 0) & (jl < lv.cols) & (il >= 0) & (il < lv.rows)
                test = inside & ~on_sheet
                lit = on_sheet | test
                for b0, b1, scene in scenes:  # a point is lit when no scene covering its column shadows it
                    sel = np.flatnonzero(test & (cols >= b0) & (cols < b1))
                    if sel.size:
                        lit[sel] &= ~self._shadowed(scene, il[sel], jl[sel], z[sel])
                signal = weight * refl.ravel()[idx] * np.float32(self.laser_power) * (np.float32(Z_REF_M) / z) ** 2
                img.ravel()[idx[lit]] += signal[lit]
        np.clip(img, 0.0, 1.0, out=img)
        mid = 0.5 * (m.width - 1) * m.column_time_s
        return DeviceFrame(
            intensity=img,
            commanded_ranges_m=commanded,
            imaged_ranges_m=imaged,
            clamped=clamped,
            start_ns=int(start_ns),
            capture_ns=int(start_ns + round(mid * 1e9)),
            column_time_s=m.column_time_s,
            laser_on=self.laser_on,
            laser_power=self.laser_power if self.laser_on else 0.0,
        )

    def flood_image(self, world: WorldState, tags: Sequence[FlangeTag] = (), *, exposure: float = FLOOD_EXPOSURE,
                    blur_sigma_px: float = FLOOD_BLUR_PX, full_well: float = FLOOD_FULL_WELL,
                    supersample: int = 4) -> np.ndarray:
        """The camera's image of ``world`` with the laser off, in ambient or flood light:
        (rows, cols) float32, 0..1.

        The world is queued as by ``set_world`` and rendered as ``depth_m`` gives it; every
        surface reads ``exposure · reflectance``. Each tag in ``tags`` is fixed to its robot's
        flange (the robot's joints in ``world``) and composited by exact ray-plane intersection
        with ``supersample``² rays per pixel, hidden where the scene is nearer. Then a
        Gaussian defocus blur of ``blur_sigma_px``, shot noise (``full_well`` photo-electrons at
        saturation) and the device's read noise (``noise_sigma``), clipped to 0..1. Same seed,
        same calls: same images (it draws from the device's generator, as ``image()`` does;
        ``image()`` never draws tags).
        """
        if not (exposure > 0 and blur_sigma_px >= 0 and full_well > 0):
            raise ValueError(f"flood_image needs exposure > 0, blur_sigma_px >= 0, full_well > 0; got {exposure}, {blur_sigma_px}, {full_well}")
        self.set_world(world)
        depth, refl = self.depth_m()
        albedo = np.where(np.isfinite(depth), refl.astype(np.float64), 0.0)
        sfw = self._sensor_from_world
        positions = dict(zip(world.robots, world.positions))
        models = self.cell.robot_models
        for tag in tags:
            if tag.robot not in positions or tag.robot not in models:
                raise ValueError(f"flood_image: the tag's robot {tag.robot!r} is not in the world (robots: {list(world.robots)})")
            wfb = self.cell.robot(tag.robot).world_from_base
            wff = models[tag.robot].frame_in_world(np.asarray(positions[tag.robot], dtype=np.float64), tag.frame, wfb)
            rect, values = render_tag(self.camera, tag, sfw @ wff @ tag.flange_from_tag, depth, albedo, supersample=supersample)
            if rect is not None:
                r0, r1, c0, c1 = rect
                albedo[r0:r1, c0:c1] = values
        img = exposure * albedo
        if blur_sigma_px > 0:
            img = gaussian_filter(img, blur_sigma_px, mode="nearest")
        sigma = np.sqrt(self.noise_sigma**2 + np.clip(img, 0.0, None) / full_well)
        img = img + sigma * self._rng.standard_normal(img.shape)
        return np.clip(img, 0.0, 1.0).astype(np.float32)
