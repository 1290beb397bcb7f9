"""The simulated PLC device: depth, slab physics, reflectance, galvo limits, laser shadows, seeds."""

from __future__ import annotations

import re
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import load_cell
from common.messages import Shape, WorldState
from common.sensor import SensorModel, pixels_above
from services.plc_driver.devices.sim import AMBIENT, NOISE_SIGMA, REFERENCE_LEVEL, SimDevice, track_galvo
from services.plc_driver.geometry import Solid
from services.plc_driver.scheduler import planar_ranges, random_ranges, reference_ranges

TESTBED = Path(__file__).resolve().parent.parent / "deploy" / "cells" / "testbed.toml"


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """The testbed with the reference sheet where the laser reaches it (columns 488..512)."""
    text = re.sub(r"columns = \[\d+, \d+\]", "columns = [488, 512]", TESTBED.read_text())
    path = tmp_path_factory.mktemp("cell") / "testbed.toml"
    path.write_text(text)
    return load_cell(path)


@pytest.fixture(scope="module")
def model(cell):
    return SensorModel.from_config(cell.sensor("plc-blue"))


def plate(depth_m: float, half_m: float = 0.6, reflectance: float = 0.8, x_m: float = 0.0, y_m: float = 0.0) -> Solid:
    """A flat square target facing the camera, its front face at depth_m (sensor frame)."""
    pose = np.eye(4)
    pose[:3, 3] = (x_m, y_m, depth_m + 0.005)
    return Solid("box", pose, (2 * half_m, 2 * half_m, 0.01), reflectance, "target")


def clear_y(dev, z_t: float, half_m: float) -> float:
    """A sensor-frame y for a plate at depth z_t on the optical axis with nothing static in front of it."""
    m = dev.model
    for y in (0.0, 1.0, -1.0, 0.5, -0.5, 1.5, -1.5):
        cols = slice(max(0, int(m.cx - m.fx * half_m / z_t)), int(m.cx + m.fx * half_m / z_t) + 1)
        rows = slice(max(0, int(m.cy + m.fy * (y - half_m) / z_t)), int(m.cy + m.fy * (y + half_m) / z_t) + 1)
        patch = dev.static_depth_m[rows, cols]
        if patch.size and patch.min() > z_t + 0.1:
            return y
    raise AssertionError(f"no clear spot at depth {z_t}")


def ball(center, radius_m: float, reflectance: float) -> Solid:
    pose = np.eye(4)
    pose[:3, 3] = center
    return Solid("sphere", pose, (radius_m, 0.0, 0.0), reflectance, "ball")


def test_flat_target_lights_exactly_the_predicted_pixels(cell, model):
    dev = SimDevice(model, cell, seed=1, decimate=4)
    z_t, half = 2.0, 0.5
    dev.set_solids([plate(z_t, half)])
    frame = dev.image(planar_ranges(dev.model, z_t), 0)
    m = dev.model
    u = (np.arange(m.width) - m.cx) / m.fx
    s = (np.arange(m.height) - m.cy) / m.fy
    on_plate = (np.abs(s[:, None] * z_t) < half) & (np.abs(u[None, :] * z_t) < half)
    in_fov = np.isfinite(frame.imaged_ranges_m)
    predicted = on_plate & in_fov[None, :]
    lit = frame.intensity > cell.sensor("plc-blue").noise_floor
    a, b = dev.reference_columns
    lit[:, a:b] = False  # the reference sheet is always there
    assert predicted.sum() > 500
    # pixels whose ray grazes the plate's edge may go either way; everything else must match
    edge = (np.abs(np.abs(s[:, None] * z_t) - half) < 1.0 / m.fy * z_t) | (np.abs(np.abs(u[None, :] * z_t) - half) < 1.0 / m.fx * z_t)
    assert np.array_equal(lit & ~edge, predicted & ~edge)
    expected = 0.8 * (2.0 / z_t) ** 2 + AMBIENT
    assert abs(float(np.median(frame.intensity[predicted & ~edge])) - expected) < 0.01


def test_depth_agrees_with_open3d_raycasting(cell, model):
    import open3d as o3d

    dev = SimDevice(model, cell, seed=0, decimate=4)
    depth, _ = dev.depth_m()
    m = dev.model
    scene = o3d.t.geometry.RaycastingScene()
    floor = o3d.geometry.TriangleMesh.create_box(200.0, 200.0, 0.001)
    floor.translate((-100.0, -100.0, cell.static.floor_z_m - 0.001))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(floor))
    for bx in cell.static.boxes:
        mesh = o3d.geometry.TriangleMesh.create_box(*bx.size_m)
        mesh.translate(-0.5 * np.array(bx.size_m))
        mesh.transform(bx.world_from_box)
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    u = (np.arange(m.width) - m.cx) / m.fx
    s = (np.arange(m.height) - m.cy) / m.fy
    d_sensor = np.stack(np.broadcast_arrays(u[None, :], s[:, None], np.ones((1, 1))), axis=-1).reshape(-1, 3)
    wfs = m.world_from_sensor
    d_world = d_sensor @ wfs[:3, :3].T
    rays = np.concatenate([np.broadcast_to(wfs[:3, 3], d_world.shape), d_world], axis=1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(m.height, m.width)
    a, b = dev.reference_columns
    mask = np.ones_like(depth, dtype=bool)
    mask[:, a:b] = False  # the reference sheet is not in the Open3D scene
    mask &= depth < 30.0  # grazing rays far away: float32 in Open3D
    np.testing.assert_allclose(depth[mask], t_hit[mask], atol=2e-3)  # t along (u, s, 1) is depth


@pytest.mark.parametrize("z_t", [1.5, 2.5, 3.2])
def test_measured_thickness_follows_the_formula(cell, model, z_t):
    dev = SimDevice(model, cell, seed=0, decimate=4, noise_sigma=0.0, ambient=0.0)
    y = clear_y(dev, z_t, 0.3)  # where the static scene does not hide it
    dev.set_solids([plate(z_t, 0.3, y_m=y)])
    m = dev.model
    col = int(np.argmin(np.abs(m.column_dirs_xz[:, 0])))  # the column on the optical axis
    row = int(round(m.cy + m.fy * y / z_t))
    expected = float(m.thickness_m(z_t))
    steps = np.linspace(z_t - expected, z_t + expected, 801)
    lit = [dev.image(planar_ranges(m, z), 0).intensity[row, col] > 0 for z in steps]
    span = steps[np.flatnonzero(lit)]
    measured = span.max() - span.min()
    assert abs(measured - expected) / expected < 0.10


def test_thickness_grows_with_depth(cell, model):
    dev = SimDevice(model, cell, seed=0, decimate=4, noise_sigma=0.0, ambient=0.0)
    m = dev.model
    col = int(np.argmin(np.abs(m.column_dirs_xz[:, 0])))
    widths = []
    for z_t in (1.5, 2.5, 3.2):
        y = clear_y(dev, z_t, 0.3)
        row = int(round(m.cy + m.fy * y / z_t))
        dev.set_solids([plate(z_t, 0.3, y_m=y)])
        steps = np.linspace(z_t - 0.2, z_t + 0.2, 801)
        lit = [dev.image(planar_ranges(m, z), 0).intensity[row, col] > 0 for z in steps]
        widths.append(np.ptp(steps[np.flatnonzero(lit)]))
    assert widths[0] < widths[1] < widths[2]


def _return(dev, solid, z_c):
    dev.set_solids([solid])
    f = dev.image(planar_ranges(dev.model, z_c), 0)
    a, b = dev.reference_columns
    img = f.intensity.copy()
    img[:, a:b] = 0
    above = img > 0.05
    return float(img[above].sum()), int(above.sum()), float(img.max())


def test_dark_or_small_objects_return_less(cell, model):
    dev = SimDevice(model, cell, seed=2, decimate=2)
    centre = (0.1, 0.2, 2.3)
    white = _return(dev, ball(centre, 0.15, 0.9), 2.3 - 0.05)
    dark = _return(dev, ball(centre, 0.15, 0.15), 2.3 - 0.05)
    small = _return(dev, ball(centre, 0.03, 0.9), 2.3 - 0.01)
    assert white[1] > 0
    assert dark[0] < 0.5 * white[0] and dark[2] < 0.5 * white[2]
    assert small[0] < 0.5 * white[0] and small[1] < white[1]


def test_feasible_curtain_is_imaged_as_planned(cell, model):
    dev = SimDevice(model, cell, seed=0)
    rng = np.random.default_rng(5)
    for ranges in (planar_ranges(model, 2.4), random_ranges(model, rng, 2.0, 3.5)):
        assert model.galvo_feasible(ranges)
        f = dev.image(ranges, 0)
        assert not f.clamped
        ok = np.isfinite(f.commanded_ranges_m)
        np.testing.assert_allclose(f.imaged_ranges_m[ok], ranges[ok], rtol=1e-9)


def test_infeasible_curtain_is_clamped_and_flagged(cell, model):
    dev = SimDevice(model, cell, seed=0)
    z = np.where(np.arange(model.width) < model.width // 2, 2.0, 3.3)  # a step: no galvo can do it
    ranges = z / model.column_dirs_xz[:, 1]
    assert not model.galvo_feasible(ranges)
    f = dev.image(ranges, 0)
    assert f.clamped
    ok = np.isfinite(f.imaged_ranges_m)
    assert not np.allclose(f.imaged_ranges_m[ok], ranges[ok])
    angles = model.laser_angles_rad(f.imaged_ranges_m)
    step = np.diff(angles)
    assert np.nanmax(np.abs(step)) <= model.max_step_rad + 1e-9
    assert np.nanmax(np.abs(np.diff(step))) <= model.max_step_change_rad + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.35, 0.35), min_size=8, max_size=60), st.floats(1e-4, 0.01), st.floats(1e-6, 1e-3))
def test_galvo_never_exceeds_its_limits(targets, vmax, amax):
    out = track_galvo(np.array(targets), vmax, amax)
    step = np.diff(out)
    assert np.all(np.abs(step) <= vmax + 1e-12)
    assert np.all(np.abs(np.diff(step)) <= amax + 1e-12)


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-1e-3, 1e-3), st.floats(-1e-5, 1e-5), st.integers(5, 80))
def test_galvo_follows_feasible_paths_exactly(start, step0, accel, n):
    c = np.arange(n)
    targets = start + step0 * c + 0.5 * accel * c * c
    targets = np.clip(targets, -0.34, 0.34)
    steps = np.diff(targets)
    vmax, amax = 2e-3, 2e-5
    if np.any(np.abs(steps) > vmax) or np.any(np.abs(np.diff(steps)) > amax):
        return  # not a feasible path for these limits
    np.testing.assert_allclose(track_galvo(targets, vmax, amax), targets, atol=1e-12)


def test_laser_shadow(cell, model):
    """A box near the laser shadows points of a screen behind it that the camera still sees."""
    dev = SimDevice(model, cell, seed=0, decimate=4, noise_sigma=0.0)
    m = dev.model
    z_screen = 2.2
    occ_c, occ_h = np.array([0.45, 0.0, 1.0]), np.array([0.05, 0.3, 0.05])
    occluder_pose = np.eye(4)
    occluder_pose[:3, 3] = occ_c
    dev.set_solids([plate(z_screen, 1.5, 0.8), Solid("box", occluder_pose, tuple(2 * occ_h), 0.5, "occluder")])
    f = dev.image(planar_ranges(m, z_screen), 0)
    depth, _ = dev.depth_m()
    u = (np.arange(m.width) - m.cx) / m.fx
    s = (np.arange(m.height) - m.cy) / m.fy
    rows, cols = np.nonzero(np.abs(depth - z_screen) < 1e-3)  # the camera sees the screen here
    p = np.stack([u[cols] * z_screen, s[rows] * z_screen, np.full(rows.size, z_screen)], axis=1)
    laser = np.array([m.baseline_m, 0.0, 0.0])
    k = np.linspace(0.0, 1.0, 400)[None, :, None]
    seg = laser + k * (p[:, None, :] - laser)  # points along laser -> screen point

    def blocked(grow_m: float) -> np.ndarray:
        return np.all(np.abs(seg - occ_c) < occ_h + grow_m, axis=-1).any(axis=1)

    in_fov = np.isfinite(f.imaged_ranges_m[cols])
    lit = f.intensity[rows, cols] > 0.05
    # the shadow map has a coarse texel (about 2 cm at the occluder here): judge away from the edge
    deep_shadow = blocked(-0.03) & in_fov
    clear = ~blocked(0.03) & in_fov
    assert deep_shadow.sum() > 20 and clear.sum() > 1000  # the camera does see a shadow, and light
    assert not lit[deep_shadow].any()
    assert lit[clear].all()


def test_same_seed_same_frames(cell, model):
    frames = []
    for seed in (7, 7, 8):
        dev = SimDevice(model, cell, seed=seed, decimate=4)
        dev.set_solids([ball((0.0, 0.3, 2.3), 0.2, 0.6)])
        frames.append([dev.image(planar_ranges(dev.model, z), 0).intensity for z in (2.2, 2.3)])
    assert all(np.array_equal(a, b) for a, b in zip(frames[0], frames[1]))
    assert not np.array_equal(frames[0][0], frames[2][0])


def test_read_noise_is_gaussian_and_new_in_every_frame(cell, model):
    """The noise bank gives every pixel of every frame N(0, sigma) around the ambient level, and
    no two frames share their noise at the same pixels (a frame may hold a shifted part of an
    earlier one's: that is the bank)."""
    dev = SimDevice(model, cell, seed=3, decimate=4, ambient=0.5)  # far from the clipping at 0 and 1
    dev.set_laser(False)
    off = np.full(dev.cols, np.nan)
    x = np.stack([(dev.image(off, 0).intensity - 0.5) / NOISE_SIGMA for _ in range(300)])
    assert abs(float(x.mean())) < 0.01 and abs(float(x.std()) - 1.0) < 0.01
    assert abs(float(np.mean(np.abs(x) > 2.0)) - 0.0455) < 0.002  # the tails are Gaussian too
    flat = x.reshape(len(x), -1)
    r = [np.corrcoef(flat[i], flat[j])[0, 1] for i in range(0, 299, 7) for j in (i + 1, i + 5) if j < 300]
    assert max(abs(v) for v in r) < 0.05


@given(st.integers(1, 9), st.integers(1, 9), st.floats(0.0, 1.0), st.integers(0, 2**31))
@settings(max_examples=50, deadline=None)
def test_pixels_above_is_nonzero_of_the_mask(h, w, threshold, seed):
    image = np.random.default_rng(seed).random((h, w), dtype=np.float32)
    rows, cols = pixels_above(image, threshold)
    r2, c2 = np.nonzero(image > threshold)
    assert np.array_equal(rows, r2) and np.array_equal(cols, c2)


def test_world_state_robots_and_actors_are_rendered(cell, model):
    dev = SimDevice(model, cell, seed=0, decimate=4)
    m = dev.model
    empty = dev.depth_m()[0].copy()
    robots_only = WorldState(stamp_ns=1, seq=1, sim_time_ns=1, robots=["gp4-a1", "gp4-a2", "unknown-robot"],
                             positions=[np.zeros(6), np.zeros(6), np.zeros(6)], shapes=[])
    dev.set_world(robots_only)
    assert (dev.depth_m()[0] < empty - 0.05).sum() > 50  # the arms stand above the table
    centre_sensor = np.array([0.1, -0.3, 2.0])
    pose = np.eye(4)
    pose[:3, 3] = m.to_world(centre_sensor[None])[0]
    r = 0.2
    ball_world = WorldState(stamp_ns=2, seq=2, sim_time_ns=2, robots=[], positions=[],
                            shapes=[Shape(owner="ball", kind="sphere", world_from_shape=pose, size_m=[r, 0.0, 0.0], reflectance=0.5)])
    dev.set_world(ball_world)
    depth = dev.depth_m()[0]
    col = int(round(m.fx * centre_sensor[0] / centre_sensor[2] + m.cx))
    row = int(round(m.fy * centre_sensor[1] / centre_sensor[2] + m.cy))
    ray = np.array([(col - m.cx) / m.fx, (row - m.cy) / m.fy, 1.0])
    # analytic nearest hit of that pixel's ray on the ball: |t ray - c| = r, depth = t
    a, b, c = ray @ ray, ray @ centre_sensor, centre_sensor @ centre_sensor - r * r
    t = (b - np.sqrt(b * b - a * c)) / a
    assert abs(depth[row, col] - t) < 1e-4


def test_reference_sheet_returns_its_level(cell, model):
    dev = SimDevice(model, cell, seed=0)
    a, b = dev.reference_columns
    f = dev.image(reference_ranges(model, cell.sensor("plc-blue").reference.range_m, (a, b)), 0)
    assert not f.clamped
    assert abs(float(f.intensity[:, a:b].mean()) - (REFERENCE_LEVEL + AMBIENT)) < 0.01
    outside = np.ones(model.width, dtype=bool)
    outside[a:b] = False
    assert float(f.intensity[:, outside].max()) < 0.05  # laser off elsewhere: noise only
    assert math.isclose(f.capture_ns - f.start_ns, 0.5 * (model.width - 1) * model.column_time_s * 1e9, abs_tol=1)


def test_rolling_shutter_images_each_column_block_at_its_own_time(cell, model):
    """A fast ball (20 m/s along the columns) is imaged where it is when each column is exposed."""
    dev = SimDevice(model, cell, seed=0, decimate=2, noise_sigma=0.0)
    m = dev.model
    z, r, v = 2.3, 0.1, 20.0
    sfw = m.sensor_from_world

    def world(t_ns, x_sensor):
        p_world = m.to_world(np.array([[x_sensor, 1.0, z]]))[0]
        pose = np.eye(4)
        pose[:3, 3] = p_world
        return WorldState(stamp_ns=t_ns, seq=1, sim_time_ns=t_ns, robots=[], positions=[],
                          shapes=[Shape(owner="ball", kind="sphere", world_from_shape=pose, size_m=[r, 0.0, 0.0], reflectance=0.9)])

    t0, t1 = 1_000_000_000, 1_010_000_000
    x0 = -0.55
    dev.set_world(world(t0, x0))
    dev.set_world(world(t1, x0 + v * (t1 - t0) / 1e9))
    start = t1
    f = dev.image(planar_ranges(m, z - 0.5 * r), start)  # a ring on the ball's near half
    row = int(round(m.cy + m.fy * 1.0 / z))
    lit_cols = np.flatnonzero(f.intensity[row] > 0.05)
    ct = m.column_time_s
    # column c is exposed at start + c*ct; the ball's centre is then at x0 + v*(start - t0 + c*ct)
    c_expected = (x0 + v * (start - t0) / 1e9 + m.cx * z / m.fx) / (z / m.fx - v * ct)
    block_motion_cols = v * ct * (m.width / dev.motion_blocks) / (z / m.fx)  # how far it moves in a block, in columns
    assert lit_cols.size > 3
    assert abs(lit_cols.mean() - c_expected) < block_motion_cols
    # rendered at the last snapshot instead (no motion history), it would be elsewhere
    still = SimDevice(model, cell, seed=0, decimate=2, noise_sigma=0.0)
    still.set_world(world(t1, x0 + v * (t1 - t0) / 1e9))
    lit_still = np.flatnonzero(still.image(planar_ranges(m, z - 0.5 * r), start).intensity[row] > 0.05)
    assert abs(lit_still.mean() - c_expected) > 2 * block_motion_cols
    del sfw


def test_a_frame_imaged_late_shows_the_world_of_its_own_exposure(cell, model):
    """The driver may image a buffered slot after newer snapshots have arrived (catching up after a
    stall): the frame is rendered from the snapshots around its exposure, as the same frame
    imaged on time, not from the newest."""
    period = int(1e9 / cell.sensor("plc-blue").fps)
    z, r, v = 2.3, 0.1, 4.0
    m = SimDevice(model, cell, decimate=2).model

    def world(t_ns):
        pose = np.eye(4)
        pose[:3, 3] = m.to_world(np.array([[-0.6 + v * t_ns / 1e9, 1.0, z]]))[0]
        return WorldState(stamp_ns=t_ns, seq=1, sim_time_ns=t_ns, robots=[], positions=[],
                          shapes=[Shape(owner="ball", kind="sphere", world_from_shape=pose, size_m=[r, 0.0, 0.0], reflectance=0.9)])

    snapshots = [world(k * 10_000_000) for k in range(1, 31)]  # 100 Hz for 0.3 s: the ball moves 1.2 m
    start = 100_000_000
    row = int(round(m.cy + m.fy * 1.0 / z))
    ranges = planar_ranges(m, z - 0.5 * r)
    on_time = SimDevice(model, cell, seed=0, decimate=2, noise_sigma=0.0)
    for w in snapshots:
        if w.stamp_ns <= start + period:
            on_time.set_world(w)
    late = SimDevice(model, cell, seed=0, decimate=2, noise_sigma=0.0)
    for w in snapshots:
        late.set_world(w)
    cols_on_time = np.flatnonzero(on_time.image(ranges, start).intensity[row] > 0.05)
    cols_late = np.flatnonzero(late.image(ranges, start).intensity[row] > 0.05)
    newest = SimDevice(model, cell, seed=0, decimate=2, noise_sigma=0.0)
    newest.set_world(snapshots[-1])
    cols_newest = np.flatnonzero(newest.image(ranges, start).intensity[row] > 0.05)
    assert cols_on_time.size > 3 and cols_late.size > 3 and cols_newest.size > 3
    assert abs(cols_late.mean() - cols_on_time.mean()) < 2.0
    assert abs(cols_newest.mean() - cols_on_time.mean()) > 20.0  # the newest snapshot is 0.8 m further on


def test_a_body_in_free_flight_is_drawn_on_its_parabola_when_the_world_is_late(cell, model):
    """On a loaded machine the newest world snapshot can be 100 ms old when a frame is imaged.
    Anything else is moved on at most MAX_EXTRAPOLATION_S; a thrown object, whose shape says it
    is in free flight, follows its parabola (gravity included) until it lands, so it still
    crosses the curtain in the frame it truly crosses it in."""
    from common.messages import GRAVITY_MPS2
    from services.plc_driver.devices.sim import MAX_EXTRAPOLATION_S

    dev_args = dict(seed=0, decimate=2, noise_sigma=0.0)
    m = SimDevice(model, cell, **dev_args).model
    g = np.asarray(GRAVITY_MPS2)
    z_c, r = 2.3, 0.05
    at_frame = m.to_world(np.array([[0.0, 0.6, z_c]]))[0]  # where it truly is at the frame's mid-exposure
    rot_ws = m.world_from_sensor[:3, :3]
    v = rot_ws @ np.array([0.0, 0.0, 4.0])  # 4 m/s away from the sensor, through the curtain
    lag_s = 0.15  # the frame is imaged this long after the newest snapshot
    t1 = 1_000_000_000
    mid = int(0.5 * (m.width - 1) * m.column_time_s * 1e9)
    start = t1 + int(lag_s * 1e9) - mid
    assert lag_s > 2 * MAX_EXTRAPOLATION_S

    def snapshot(t_ns, *, flying=True, flight_left_s=1.0):
        dt = (t_ns - t1) / 1e9 - lag_s  # time from the frame's mid-exposure
        pose = np.eye(4)
        pose[:3, 3] = at_frame + v * dt + 0.5 * g * dt * dt
        extra = dict(velocity_mps=list(v + g * dt), free_flight_s=flight_left_s) if flying else {}
        return WorldState(stamp_ns=t_ns, seq=1, sim_time_ns=t_ns, robots=[], positions=[],
                          shapes=[Shape(owner="cap", kind="sphere", world_from_shape=pose, size_m=[r, 0.0, 0.0], reflectance=0.9, **extra)])

    ranges = planar_ranges(m, z_c)
    row = int(round(m.cy + m.fy * 0.6 / z_c))
    col = int(round(m.cx))

    def lit(worlds) -> np.ndarray:
        dev = SimDevice(model, cell, **dev_args)
        for w in worlds:
            dev.set_world(w)
        return dev.image(ranges, start).intensity > 0.05

    for history in ([snapshot(t1 - 10_000_000), snapshot(t1)], [snapshot(t1)]):  # also with no history (it just appeared)
        img = lit(history)
        rows, cols = np.nonzero(img)
        assert rows.size > 3
        assert abs(rows.mean() - row) < 4 and abs(cols.mean() - col) < 4  # gravity left out would put it ~10 rows off
    # the same motion not in free flight (a person, a robot) is moved on MAX_EXTRAPOLATION_S only:
    # at the frame it is drawn 0.4 m short of the curtain
    assert not lit([snapshot(t1 - 10_000_000, flying=False), snapshot(t1, flying=False)]).any()
    # and a body that lands before the frame is not carried past its landing
    assert not lit([snapshot(t1 - 10_000_000, flight_left_s=0.06), snapshot(t1, flight_left_s=0.05)]).any()
