"""The driver core without a network: scheduling, intrusion detection, eye safety, curtain handling."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import load_cell
from common.errors import ConfigError
from common.messages import SafetyCurtain, Shape, StaticMap, WorldState, decode, encode
from common.sensor import SensorModel
from services.plc_driver.core import DriverCore, check_reference_reachable, resample_columns, resample_owners
from services.plc_driver.detect import StaticMapIndex, static_mask_from_map
from services.plc_driver.devices.sim import SimDevice
from services.plc_driver.scheduler import Scheduler, planar_ranges

TESTBED = Path(__file__).resolve().parent.parent / "deploy" / "cells" / "testbed.toml"
SENSOR = "plc-blue"
FULL_W = 512


def _cell(tmp_path_factory, columns: str = "[488, 512]", extra: str = ""):
    text = re.sub(r"columns = \[\d+, \d+\]", f"columns = {columns}", TESTBED.read_text())
    text = text.replace('[[sensors]]\nid = "plc-blue"', '[[sensors]]\nid = "plc-blue"' + extra, 1)
    path = tmp_path_factory.mktemp("cell") / "testbed.toml"
    path.write_text(text)
    return load_cell(path)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    return _cell(tmp_path_factory)


@pytest.fixture(scope="module")
def full_model(cell):
    return SensorModel.from_config(cell.sensor(SENSOR))


def curtain(ranges_full, *, seq=1, stamp_ns=0, owners=None, robots=("gp4-a1", "gp4-a2"), flagged=()):
    owners = np.zeros(FULL_W, dtype=np.int16) if owners is None else owners
    return SafetyCurtain(
        stamp_ns=stamp_ns, seq=seq, sensor=SENSOR, ranges_m=np.asarray(ranges_full, dtype=np.float32), owners=owners,
        robots=list(robots), joint_stamps_ns=[stamp_ns] * len(robots), margin_m=0.3, plan_ns=1000, feasible=True,
        flagged_robots=list(flagged),
    )


def smooth_profile(model, z_near, z_far, lo, hi, ramp):
    """Depth z_near over columns [lo, hi), z_far elsewhere, joined by cosine ramps of ramp columns."""
    c = np.arange(model.width, dtype=np.float64)
    d = np.maximum(lo - c, c - (hi - 1)).clip(0, ramp) / ramp  # 0 inside, 1 beyond the ramp
    z = z_near + (z_far - z_near) * 0.5 * (1 - np.cos(np.pi * d))
    return z / model.column_dirs_xz[:, 1]


def run(core, frames, period_ns, t0=0):
    outs = []
    for i in range(frames):
        outs.append(core.step(t0 + i * period_ns))
    return outs


# --------------------------------------------------------------------------- configuration


def test_unreachable_reference_columns_are_a_config_error(tmp_path_factory):
    bad = _cell(tmp_path_factory, "[0, 24]")
    with pytest.raises(ConfigError) as err:
        check_reference_reachable(bad, SENSOR)
    assert "reference.columns" in str(err.value) and "[0, 24]" in str(err.value)


def test_resampling_keeps_laser_off_and_owners():
    full = np.linspace(2.0, 3.0, FULL_W)
    full[100:110] = np.nan
    owners = np.where(np.arange(FULL_W) < 256, 0, 1).astype(np.int16)
    r = resample_columns(full, 128)
    o = resample_owners(owners, 128)
    assert r.shape == (128,) and o.shape == (128,)
    assert np.isnan(r[25]) and np.isnan(r[26])
    np.testing.assert_allclose(r[0], 0.5 * (full[1] + full[2]))
    assert o[63] == 0 and o[64] == 1


@pytest.mark.parametrize("decimate", [2, 4])
def test_a_followable_curtain_stays_followable_when_decimated(cell, full_model, decimate):
    from services.plc_driver.core import resample_curtain
    from services.plc_driver.scheduler import random_ranges

    dev = SimDevice(full_model, cell, seed=0, decimate=decimate)
    rng = np.random.default_rng(1)
    edge = full_model.ranges_from_laser_angles(np.full(FULL_W, full_model.laser_half_fov_rad))  # a sheet at the FOV's edge
    for full in [random_ranges(full_model, rng, 2.5, 4.5) for _ in range(5)] + [edge]:
        assert full_model.galvo_feasible(full)
        r = resample_curtain(full_model, dev.model, full)
        f = dev.image(r, 0)
        assert not f.clamped
        def reachable(model, ranges):
            return np.isfinite(ranges) & (np.abs(model.laser_angles_rad(ranges)) <= model.laser_half_fov_rad + 1e-9)

        ok = reachable(dev.model, r)
        assert abs(ok.sum() - reachable(full_model, full).sum() / decimate) <= 1  # nothing lost at the FOV's edge
        np.testing.assert_array_equal(np.isfinite(f.imaged_ranges_m), ok)


# --------------------------------------------------------------------------- scheduler


def _kinds(cfg, model, frames, start_ns=0):
    s = Scheduler(cfg, model, seed=0, start_ns=start_ns, reference_columns=(488, 512))
    period = int(1e9 / cfg.fps)
    return [s.next(start_ns + i * period) for i in range(frames)], period


@pytest.mark.parametrize("pattern", [None, ["safety"], ["safety", "random"], ["safety", "safety", "safety", "sweep"]])
def test_reference_once_a_period_and_safety_never_delayed_more_than_a_frame(cell, full_model, pattern):
    cfg = cell.sensor(SENSOR)
    if pattern is not None:
        cfg = cfg.model_copy(update={"schedule": pattern})
    slots, period = _kinds(cfg, full_model, 400)
    kinds = [s.kind for s in slots]
    assert kinds[:3] == ["reference"] * 3  # learn the expected return first
    refs = [i for i, k in enumerate(kinds) if k == "reference"][2:]
    assert len(refs) >= 5
    assert max(np.diff(refs)) * period <= cfg.reference.period_s * 1e9 + period
    safety = [i for i, k in enumerate(kinds) if k == "safety"]
    base_gap = max(np.diff([i for i, k in enumerate(cfg.schedule * 3) if k == "safety"]))
    assert max(np.diff(safety)) <= base_gap + 1


def test_sweeps_step_planar_curtains_and_restart_gets_a_new_id(cell, full_model):
    cfg = cell.sensor(SENSOR).model_copy(update={"schedule": ["safety", "sweep"]})
    slots, _ = _kinds(cfg, full_model, 1200, start_ns=10**18)
    sweeps = [s for s in slots if s.kind == "sweep"]
    size = sweeps[0].sweep_size
    assert size == round((cfg.sweep_max_m - cfg.sweep_min_m) / cfg.sweep_step_m) + 1
    assert [s.sweep_index for s in sweeps[:size]] == list(range(size))
    assert len({s.sweep_id for s in sweeps[:size]}) == 1 and sweeps[size].sweep_id == sweeps[0].sweep_id + 1
    depths = [float(np.median(s.ranges_m * full_model.column_dirs_xz[:, 1])) for s in sweeps[:size]]
    np.testing.assert_allclose(np.diff(depths), cfg.sweep_step_m, atol=1e-9)
    z = sweeps[3].ranges_m * full_model.column_dirs_xz[:, 1]
    assert np.ptp(z) < 1e-9
    later, _ = _kinds(cfg, full_model, 10, start_ns=10**18 + 5 * 10**9)
    assert [s for s in later if s.kind == "sweep"][0].sweep_id != sweeps[0].sweep_id


def test_random_curtains_are_feasible_and_seeded(cell, full_model):
    cfg = cell.sensor(SENSOR).model_copy(update={"schedule": ["safety", "random"]})
    a, _ = _kinds(cfg, full_model, 60)
    b, _ = _kinds(cfg, full_model, 60)
    ra = [s.ranges_m for s in a if s.kind == "random"]
    rb = [s.ranges_m for s in b if s.kind == "random"]
    assert all(np.array_equal(x, y) for x, y in zip(ra, rb))
    assert all(full_model.galvo_feasible(r) for r in ra)
    assert len({float(np.median(r)) for r in ra}) > 5


# --------------------------------------------------------------------------- detection


def test_empty_cell_has_no_false_hits_over_1000_frames(cell, full_model):
    """Real noise model, curtains whose foot lies on the table and on the floor, 1000 safety frames."""
    cfg = cell.sensor(SENSOR)
    dev = SimDevice(full_model, cell, seed=11, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    # planar curtains over the depths of the table top and the floor (the sensor is tilted, so
    # each lights a strip of them), and one curtain low over some columns and deep over others
    curtains = [planar_ranges(full_model, z) for z in np.arange(2.5, 3.8, 0.1)]
    curtains.append(smooth_profile(full_model, 2.7, 3.4, 200, 330, 60))
    assert all(full_model.galvo_feasible(r) for r in curtains)
    period = int(1e9 / cfg.fps)
    hits = detections = explained = i = 0
    while detections < 1000:
        core.on_curtain(curtain(curtains[i % len(curtains)], seq=i + 1, stamp_ns=i * period))
        out = core.step(i * period)
        i += 1
        if out.detection is not None:
            detections += 1
            hits += out.detection.points_world.shape[0]
            explained += core.last_hits.static_explained
            assert out.detection.healthy and out.detection.curtain_age_ns == out.detection.capture_ns - (i - 1) * period
    assert hits == 0
    assert explained > 1000 * 50  # the static scene really was lit, and discounted, frame after frame


def person(x_m, y_m, reflectance=0.5):
    """A standing person: two legs, torso and head as capsules and a sphere, (shape, world_from) list."""
    def pose(z):
        p = np.eye(4)
        p[:3, 3] = (x_m, y_m, z)
        return p

    legs = [Shape(owner="person", kind="capsule", world_from_shape=(lambda p: (p.__setitem__((0, 3), x_m + dx), p)[1])(pose(0.45)), size_m=[0.07, 0.76, 0.0], reflectance=reflectance) for dx in (-0.1, 0.1)]
    torso = Shape(owner="person", kind="capsule", world_from_shape=pose(1.2), size_m=[0.16, 0.5, 0.0], reflectance=reflectance)
    head = Shape(owner="person", kind="sphere", world_from_shape=pose(1.68), size_m=[0.11, 0.0, 0.0], reflectance=reflectance)
    return [*legs, torso, head]


def person_spot(model, cell):
    """World (x, y) where a standing person's torso is in view and in the laser's reach, clear of the tables."""
    wfs = model.world_from_sensor
    for s_row in (-0.5, 0.5, -0.4, 0.4, -0.3, 0.3):
        for u in (0.05, 0.0, 0.1, -0.05, 0.15):
            d = wfs[:3, :3] @ np.array([u, s_row, 1.0])
            o = wfs[:3, 3]
            p = o + (1.2 - o[2]) / d[2] * d  # where that pixel's ray meets torso height
            clear = all(
                abs(p[0] - b.center_xyz_m[0]) > 0.5 * b.size_m[0] + 0.45 or abs(p[1] - b.center_xyz_m[1]) > 0.5 * b.size_m[1] + 0.45
                for b in cell.static.boxes
            )
            if clear:
                return float(p[0]), float(p[1])
    raise AssertionError("no clear spot for a person in this sensor's view")


def torso_curtain(model, x, y):
    """(ranges (W,), torso column): a curtain through the torso's front half in the person's
    columns, deeper elsewhere, smooth enough for the galvo."""
    t = model.to_sensor(np.array([[x, y, 1.2]]))[0]
    col = int(round(model.fx * t[0] / t[2] + model.cx))
    return smooth_profile(model, t[2] - 0.08, t[2] + 0.6, col - 80, col + 80, 60), col


def distance_to_shapes(points, shapes):
    """Unsigned distance (K,) from points (K, 3) to the surface of the union of capsules/spheres."""
    best = np.full(points.shape[0], np.inf)
    for s in shapes:
        p = points - s.world_from_shape[:3, 3]
        r = s.size_m[0]
        if s.kind == "capsule":
            h = 0.5 * s.size_m[1]
            axis = s.world_from_shape[:3, 2]
            t = np.clip(p @ axis, -h, h)
            d = np.linalg.norm(p - t[:, None] * axis, axis=1) - r
        else:
            d = np.linalg.norm(p, axis=1) - r
        best = np.minimum(best, np.abs(d))
    return best


def test_person_in_the_curtain_gives_points_on_the_person(cell, full_model):
    cfg = cell.sensor(SENSOR)
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    x, y = person_spot(full_model, cell)
    body = person(x, y)
    dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=body))
    ranges, col = torso_curtain(full_model, x, y)
    assert full_model.galvo_feasible(ranges)
    owners = np.where(np.arange(FULL_W) < col, 0, 1).astype(np.int16)
    period = int(1e9 / cfg.fps)
    points, dets = [], []
    for i in range(40):
        core.on_curtain(curtain(ranges, seq=100 + i, stamp_ns=i * period, owners=owners))
        out = core.step(i * period)
        if out.detection is not None:
            dets.append(out.detection)
            points.append(np.asarray(out.detection.points_world, dtype=np.float64))
    pts = np.concatenate(points)
    assert pts.shape[0] > 50
    d = distance_to_shapes(pts, body)
    half = 0.5 * full_model.thickness_m(full_model.to_sensor(pts)[:, 2])
    assert np.all(d <= np.maximum(0.02, half + 0.005))
    assert np.all(pts[:, 2] > 0.1)  # nothing from the floor
    det = dets[-1]
    assert det.curtain_seq == 100 + 39 and det.robots == ["gp4-a1", "gp4-a2"]
    cols = np.round(full_model.fx * full_model.to_sensor(np.asarray(det.points_world, dtype=np.float64))[:, 0] / full_model.to_sensor(np.asarray(det.points_world, dtype=np.float64))[:, 2] + full_model.cx)
    assert np.all(det.owners[cols < col - 4] == 0) and np.all(det.owners[cols > col + 4] == 1)
    # a darker person is still seen, but returns less
    dark = person(x, y, reflectance=0.15)
    dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=dark))
    out = [core.step((100 + i) * period) for i in range(20)]
    det_dark = [o.detection for o in out if o.detection is not None]
    assert np.mean([x.intensities.mean() for x in det_dark if x.intensities.size]) < np.mean([x.intensities.mean() for x in dets if x.intensities.size])


def test_static_map_discounts_returns_it_explains(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    x, y = person_spot(full_model, cell)
    body = person(x, y)
    dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=body))
    ranges, _ = torso_curtain(full_model, x, y)
    period = int(1e9 / 60)
    for i in range(3):
        core.step(i * period)  # reference frames
    core.on_curtain(curtain(ranges, seq=1))
    before = core.step(10 * period).detection
    assert before.points_world.shape[0] >= 5
    # the reconstructor mapped the person as static (say, a mannequin): its voxels explain the hits
    vox = 0.02
    grid = np.asarray(before.points_world, dtype=np.float64)
    grid = np.unique(np.round(grid / vox) * vox, axis=0)
    smap = StaticMap(stamp_ns=1, seq=1, voxel_m=vox, occupied_world=grid.astype(np.float32))
    core.on_static_map(decode(encode(smap)))
    after = core.step(11 * period).detection
    assert after.points_world.shape[0] < 0.1 * before.points_world.shape[0]
    idx = StaticMapIndex(grid, vox)
    far = np.array([[0.0, 0.0, 5.0]])
    assert not static_mask_from_map(far, idx).any()
    assert static_mask_from_map(grid[:3] + 0.005, idx).all()


# --------------------------------------------------------------------------- curtains


def test_no_curtain_stale_curtain_and_malformed_curtain(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    period = int(1e9 / 60)
    outs = run(core, 8, period)
    det = [o.detection for o in outs if o.detection is not None][0]
    assert det.curtain_seq == -1 and det.points_world.shape[0] == 0
    assert sorted(det.uncovered_robots) == sorted(cell.sensor(SENSOR).guards)
    good = curtain(planar_ranges(full_model, 2.2), seq=5, stamp_ns=8 * period, flagged=("gp4-a2",))
    assert core.on_curtain(good)
    bad = curtain(planar_ranges(full_model, 2.2)[:-1], seq=6, stamp_ns=9 * period, owners=np.zeros(FULL_W - 1, np.int16))
    assert not core.on_curtain(bad)  # 511 columns: rejected, the previous curtain stays
    late = 8 * period + int(cell.safety.curtain_max_age_s * 1e9) + 5 * period
    det = core.step(late).detection
    assert det.curtain_seq == 5
    assert det.curtain_age_ns > cell.safety.curtain_max_age_s * 1e9  # honest age: the arbiter stops
    assert "gp4-a2" in det.uncovered_robots
    older = curtain(planar_ranges(full_model, 2.2), seq=7, stamp_ns=period)
    assert not core.on_curtain(older)


def test_robots_whose_columns_fall_outside_the_laser_fov_are_uncovered(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    owners = np.full(FULL_W, -1, dtype=np.int16)
    owners[:60] = 1  # columns the laser never reaches (left edge)
    owners[200:300] = 0
    core.on_curtain(curtain(planar_ranges(full_model, 2.2), owners=owners))
    run(core, 3, 1)
    det = core.step(10**7).detection
    assert det.uncovered_robots == ["gp4-a2"]


# --------------------------------------------------------------------------- eye safety


@pytest.mark.parametrize("fault", ["galvo_stuck", "laser_power_drop"])
def test_injected_fault_turns_the_laser_off_within_1_1_s(cell, full_model, fault):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    core.on_curtain(curtain(planar_ranges(full_model, 2.2)))
    period = int(1e9 / cell.sensor(SENSOR).fps)
    outs = run(core, 90, period)
    assert core.health.healthy and dev.laser_on
    assert all(o.detection.healthy for o in outs[3:] if o.detection is not None)
    t_fault = 90 * period
    dev.inject_fault(fault, factor=0.5)
    faulted_at = None
    for i in range(90, 90 + 150):
        out = core.step(i * period)
        if faulted_at is None and out.health is not None and out.health.fault:
            faulted_at = out.device_frame.capture_ns
            assert not out.health.laser_on
            assert (not out.health.galvo_ok) if fault == "galvo_stuck" else (not out.health.laser_ok)
        if faulted_at is not None and out.detection is not None:
            assert not out.detection.healthy
            assert out.detection.points_world.shape[0] == 0
    assert faulted_at is not None and faulted_at - t_fault <= 1.1e9
    assert not dev.laser_on


def test_reference_learning_failure_is_a_fault(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    dev.inject_fault("laser_power_drop", factor=0.0)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    outs = run(core, 5, int(1e9 / 60))
    assert core.health.fault and not dev.laser_on
    assert all(not o.detection.healthy for o in outs if o.detection is not None)


# --------------------------------------------------------------------------- frames


def test_sweep_frames_are_sparse_with_ranges_and_a_decimated_image_once_a_second(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3, image_decimation=4)
    period = int(1e9 / 60)
    outs = run(core, 130, period)
    frames = [o.frame for o in outs if o.frame is not None]
    sweeps = [f for f in frames if f.kind == "sweep"]
    assert sweeps and all(f.image is None or f.decimation == 4 for f in sweeps)
    table_step = [f for f in sweeps if f.pixel_rows.size]
    for f in sweeps:
        assert f.sweep_id >= 0 and f.sweep_size > 0 and f.cols == dev.cols and f.ranges_m.shape == (dev.cols,)
        assert np.all(f.pixel_intensities > cell.sensor(SENSOR).noise_floor)
    with_image = [f for f in frames if f.image is not None]
    assert len(with_image) == 3  # t = 0, 1, 2 s
    assert with_image[0].image.shape == (dev.rows // 4, dev.cols // 4)
    assert len(decode(encode(with_image[0])).image) == dev.rows // 4
    del table_step


@settings(max_examples=20, deadline=None)
@given(depth_m=st.floats(2.0, 3.3), col0=st.integers(100, 400))
def test_hit_points_lie_on_the_imaged_curtain(cell, depth_m, col0):
    """Property: a hit's 3D point is its pixel ray intersected with the column's laser sheet."""
    from services.plc_driver.detect import find_hits

    m = SensorModel.from_config(cell.sensor(SENSOR))
    img = np.zeros((m.height, m.width), dtype=np.float32)
    img[10:20, col0:col0 + 50] = 0.5
    ranges = planar_ranges(m, depth_m)
    static = np.full((m.height, m.width), np.inf, dtype=np.float32)
    hits = find_hits(img, ranges, m, static, noise_floor=0.05, tolerance_m=0.02)
    assert hits.rows.size == 500
    np.testing.assert_allclose(hits.points_sensor[:, 2], depth_m, atol=1e-9)
    np.testing.assert_allclose(hits.points_sensor[:, 0], m.column_dirs_xz[hits.cols, 0] * ranges[hits.cols], atol=1e-9)
    # the same surface at the static depth is explained away
    static[:] = depth_m + 0.01
    assert find_hits(img, ranges, m, static, noise_floor=0.05, tolerance_m=0.02).rows.size == 0


def test_same_scenario_and_seed_same_outputs(cell, full_model):
    def play(seed):
        dev = SimDevice(full_model, cell, seed=seed, decimate=4)
        core = DriverCore(cell, SENSOR, dev, seed=seed, start_ns=10**18)
        x, y = person_spot(full_model, cell)
        dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=["gp4-a1"], positions=[np.zeros(6)], shapes=person(x, y)))
        core.on_curtain(curtain(torso_curtain(full_model, x, y)[0]))
        outs = run(core, 60, int(1e9 / 60), t0=10**18)
        dets = [encode(o.detection) for o in outs if o.detection is not None]
        frames = [encode(o.frame) for o in outs if o.frame is not None]
        images = [o.device_frame.intensity for o in outs]
        return dets, frames, images

    a, b, c = play(4), play(4), play(5)
    assert a[0] == b[0] and a[1] == b[1]
    assert all(np.array_equal(x, y) for x, y in zip(a[2], b[2]))
    assert not all(np.array_equal(x, y) for x, y in zip(a[2], c[2]))


def test_a_huge_intrusion_is_subsampled_to_fit_a_detection(cell, full_model):
    from services.plc_driver.core import MAX_HITS
    from services.plc_driver.geometry import Solid

    dev = SimDevice(full_model, cell, seed=5)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    pose = np.eye(4)
    pose[:3, 3] = (0.0, 0.0, 1.505)
    dev.set_solids([Solid("box", pose, (4.0, 4.0, 0.01), 0.9, "wall")])  # a white board filling the view
    run(core, 3, 1)
    core.on_curtain(curtain(planar_ranges(full_model, 1.5)))
    det = core.step(10**8).detection
    assert MAX_HITS // 2 <= det.points_world.shape[0] <= MAX_HITS
    assert len(encode(det)) < 2 * 1024 * 1024
    assert np.allclose(full_model.to_sensor(np.asarray(det.points_world, dtype=np.float64))[:, 2], 1.5, atol=1e-3)


# --------------------------------------------------------------------------- the device seam


def test_a_missed_safety_slot_is_published_missed_with_every_robot_uncovered(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3, publish_raw=True)
    x, y = person_spot(full_model, cell)
    dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=person(x, y)))
    ranges, _ = torso_curtain(full_model, x, y)
    period = core.period_ns
    run(core, 3, period)  # the reference frames
    core.on_curtain(curtain(ranges, seq=9, stamp_ns=3 * period))
    on_time = core.step(3 * period).detection
    assert on_time.missed is None and on_time.points_world.shape[0] > 0 and "gp4-a2" not in on_time.uncovered_robots
    slot, start = 10, 4 * period
    assert not core.submit(slot, start, start + 1)  # the submit came after the exposure began
    out = core.receive(slot, start + period)
    det = out.detection
    assert det.missed and "late" in det.missed and det.frame_seq == on_time.frame_seq + 1
    assert det.points_world.shape[0] == 0 and sorted(det.uncovered_robots) == sorted(cell.sensor(SENSOR).guards)
    assert det.curtain_seq == 9 and det.healthy  # the sensor is fine: the slot was not imaged
    assert out.raw.missed == det.missed and out.raw.pixel_rows.size == 0 and not out.raw.laser_on
    assert core.missed == 1 and core.step(5 * period).detection.missed is None


def test_a_newer_curtain_replaces_a_submitted_one_until_the_exposure_begins(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    period = core.period_ns
    run(core, 3, period)
    core.on_curtain(curtain(planar_ranges(full_model, 2.0), seq=1, stamp_ns=0))
    start = 10 * period
    assert core.submit(100, start, start - period)
    core.on_curtain(curtain(planar_ranges(full_model, 2.2), seq=2, stamp_ns=start - 1))
    core.refresh(start - 1)  # in time: slot 100 takes curtain 2
    core.on_curtain(curtain(planar_ranges(full_model, 2.4), seq=3, stamp_ns=start + 1))
    core.refresh(start + 1)  # too late: the exposure began with curtain 2
    assert core.receive(100, start + period).detection.curtain_seq == 2


def test_a_missed_reference_slot_is_made_up_by_the_next_slot(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    period = core.period_ns
    assert not core.submit(0, 0, 1)  # the first learning frame: too late
    assert core.receive(0, period).kind == "reference"
    kinds = [core.step((1 + i) * period).kind for i in range(4)]
    assert kinds == ["reference"] * 3 + ["safety"]  # three clean learning frames after all
    assert core.health.learned and core.health.fault is None


def test_the_devices_interlock_is_a_latched_health_fault(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    core.on_curtain(curtain(planar_ranges(full_model, 2.2)))
    period = core.period_ns
    run(core, 10, period)
    dev.inject_fault("galvo_stuck")
    assert dev.status(0).interlock and not dev.laser_on
    out = core.step(10 * period)  # the very next frame reports it
    assert out.health is not None and "interlock" in out.health.fault and "galvo" in out.health.fault
    assert not out.health.laser_on and not out.health.galvo_ok
    assert not out.device_frame.laser_on and out.device_frame.interlock
    later = [core.step((11 + i) * period) for i in range(20)]
    assert all(not o.detection.healthy and o.detection.points_world.shape[0] == 0 for o in later if o.detection is not None)


def test_a_buffered_safety_slot_with_a_stale_curtain_is_skipped_as_missed(cell, full_model):
    dev = SimDevice(full_model, cell, seed=5, decimate=4)
    core = DriverCore(cell, SENSOR, dev, seed=3)
    period = core.period_ns
    run(core, 3, period)
    core.on_curtain(curtain(planar_ranges(full_model, 2.2), seq=4, stamp_ns=0))
    start = 3 * period + int(cell.safety.curtain_max_age_s * 1e9)  # the curtain is stale at its capture
    assert core.submit(3, start, start) and core.submit(4, start + period, start)
    buffered = core.receive(3, start + 2 * period)  # slot 4 has ended too: the loop is behind
    assert buffered.detection.missed and "stale" in buffered.detection.missed
    live = core.receive(4, start + 2 * period)  # the newest slot is always imaged, stale or not
    assert live.detection.missed is None and live.detection.curtain_age_ns > cell.safety.curtain_max_age_s * 1e9
