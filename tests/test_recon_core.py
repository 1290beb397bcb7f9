"""Reconstructor core: sweep assembly (complete or discarded, never partial), the per-pixel
merge and its depth refinement, back-projection, the rolling voxel map, the static map rules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import load_cell
from common.messages import Frame, decode, encode
from common.sensor import SensorModel
from services.reconstructor.core import (
    SweepAssembler,
    VoxelAccumulator,
    merge_arrays,
    merge_sweep,
    pixel_points_at_ranges,
    voxel_centres,
    voxel_keys,
)
from services.reconstructor.pipeline import model_at_resolution
from services.reconstructor.staticmap import StaticMapBuilder

CELL = load_cell("testbed")
SMALL = model_at_resolution(CELL.sensor("plc-blue"), 16, 12)


def _frame(sweep_id: int, index: int, size: int, *, kind: str = "sweep", sensor: str = "plc-blue", image: bool = False, seq: int = 0) -> Frame:
    return Frame(
        stamp_ns=1, seq=seq, sensor=sensor, frame_seq=seq, capture_ns=1 + index, kind=kind, rows=16, cols=12,
        ranges_m=np.full(12, 2.0 + 0.01 * max(index, 0), dtype=np.float32),
        pixel_rows=np.array([1], dtype=np.uint16), pixel_cols=np.array([2], dtype=np.uint16),
        pixel_intensities=np.array([0.5], dtype=np.float32),
        sweep_id=sweep_id, sweep_index=index, sweep_size=size,
        image=np.zeros((4, 3), dtype=np.float32) if image else None,
    )


# --------------------------------------------------------------------------- assembly


def test_a_complete_sweep_is_returned_once_in_order():
    asm = SweepAssembler("plc-blue")
    out = [asm.add(_frame(5, i, 4), 10 + i) for i in range(4)]
    assert out[:3] == [None, None, None]
    assert out[3] is not None and out[3].sweep_id == 5
    assert [f.sweep_index for f in out[3].frames] == [0, 1, 2, 3]
    assert asm.completed == 1 and not asm.discarded


def test_a_sweep_cut_by_a_restarted_driver_is_discarded_not_merged():
    asm = SweepAssembler("plc-blue")
    for i in range(3):  # half of a 6-frame sweep, then the driver restarts with a new sweep id
        assert asm.add(_frame(100, i, 6), i) is None
    results = [asm.add(_frame(200, i, 6), 10 + i) for i in range(6)]
    done = [r for r in results if r is not None]
    assert len(done) == 1 and done[0].sweep_id == 200
    assert sum(asm.discarded.values()) == 1


def test_restart_reusing_the_sweep_id_is_caught_by_the_index_going_back_to_zero():
    asm = SweepAssembler("plc-blue")
    for i in range(3):
        asm.add(_frame(7, i, 5), i)
    done = [asm.add(_frame(7, i, 5), 10 + i) for i in range(5)]
    assert done[-1] is not None and [f.frame_seq for f in done[-1].frames] == [0] * 5
    assert sum(asm.discarded.values()) == 1


def test_a_gap_discards_the_sweep_and_its_late_frames():
    asm = SweepAssembler("plc-blue", max_missing=0)
    asm.add(_frame(1, 0, 4), 0)
    asm.add(_frame(1, 1, 4), 1)
    assert asm.add(_frame(1, 3, 4), 2) is None  # frame 2 was lost
    assert asm.discarded and asm.in_progress == 0
    assert asm.add(_frame(1, 2, 4), 3) is None  # a late frame of a dead sweep never revives it
    assert asm.completed == 0


def test_a_few_frames_lost_on_the_way_are_tolerated_more_are_not():
    asm = SweepAssembler("plc-blue", max_missing=2)
    out = [asm.add(_frame(1, i, 8), i) for i in (0, 1, 3, 4, 5, 7)]  # 2 and 6 lost on the bus
    assert out[-1] is not None and out[-1].missing == 2
    assert [f.sweep_index for f in out[-1].frames] == [0, 1, 3, 4, 5, 7]
    out = [asm.add(_frame(2, i, 8), 10 + i) for i in (0, 2, 4, 7)]  # 4 lost: broken
    assert all(o is None for o in out) and asm.discarded.get("gap") == 1


def test_a_stalled_sweep_times_out():
    asm = SweepAssembler("plc-blue", timeout_s=1.0)
    asm.add(_frame(1, 0, 3), 0)
    asm.poll(int(2e9))
    assert asm.discarded.get("timeout") == 1 and asm.in_progress == 0


def test_other_kinds_are_ignored_but_a_sweep_frame_carrying_a_viewer_image_counts():
    asm = SweepAssembler("plc-blue", max_missing=0)
    assert asm.add(_frame(-1, -1, 0, kind="safety", image=True), 0) is None
    assert asm.add(_frame(-1, -1, 0, kind="reference"), 0) is None
    assert sum(asm.ignored.values()) == 2
    # the driver attaches its once-a-second decimated image to whatever frame is due, sweep
    # frames included; their sparse returns are whole, so the sweep completes
    assert asm.add(_frame(1, 0, 2), 1) is None
    sweep = asm.add(_frame(1, 1, 2, image=True), 2)
    assert sweep is not None and sweep.missing == 0 and len(sweep.frames) == 2


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 5)), min_size=1, max_size=80), st.integers(0, 2))
def test_only_whole_in_order_sweeps_ever_come_out(events, max_missing):
    """Whatever order frames of several sweeps arrive in, a returned sweep holds increasing
    indices of one sweep id ending at the last, at most max_missing of them absent."""
    asm = SweepAssembler("plc-blue", max_missing=max_missing)
    size = 6
    for t, (sid, idx) in enumerate(events):
        sweep = asm.add(_frame(sid, idx, size), t)
        if sweep is not None:
            idxs = [f.sweep_index for f in sweep.frames]
            assert idxs == sorted(set(idxs)) and idxs[-1] == size - 1
            assert size - len(idxs) == sweep.missing <= max_missing
            assert {f.sweep_id for f in sweep.frames} == {sweep.sweep_id}


# --------------------------------------------------------------------------- merge


def _tent_returns(model: SensorModel, depth_true: np.ndarray, depths: np.ndarray, noise_floor: float = 0.05, noise: float = 0.0, seed: int = 0):
    """Sparse returns of planar curtains at `depths` over pixels whose surfaces lie at
    `depth_true` (H*W,), with the linear slab profile (the simulator's model)."""
    rng = np.random.default_rng(seed)
    half = model.thickness_m(depths) / 2.0
    inten = np.clip(1.0 - np.abs(depth_true[None, :] - depths[:, None]) / half[:, None], 0, None) * 0.6
    inten = inten + rng.normal(0, noise, inten.shape)
    k, pix = np.nonzero(inten > noise_floor)
    ranges = depths[:, None] / model.column_dirs_xz[None, :, 1]
    return pix.astype(np.int32), inten[k, pix].astype(np.float32), k.astype(np.int32), ranges


@settings(max_examples=30, deadline=None)
@given(st.floats(2.2, 3.3), st.integers(0, 2**16))
def test_centroid_refinement_recovers_sub_step_depth(z0, seed):
    rng = np.random.default_rng(seed)
    m = SMALL
    depth_true = z0 + rng.uniform(-0.1, 0.1, m.height * m.width)
    depths = np.arange(2.0, 3.5, 0.01)
    merged = merge_arrays(m, *_tent_returns(m, depth_true, depths), refine="centroid")
    err = np.abs(merged.points_sensor[:, 2] - depth_true[merged.rows * m.width + merged.cols])
    assert len(err) == m.height * m.width
    assert err.max() < 0.0025  # vs ±5 mm quantisation of the peak frame alone
    peak = merge_arrays(m, *_tent_returns(m, depth_true, depths), refine="none")
    peak_err = np.abs(peak.points_sensor[:, 2] - depth_true[peak.rows * m.width + peak.cols])
    assert peak_err.max() <= 0.0051
    assert np.median(err) < np.median(peak_err)


def test_a_stray_noise_return_far_from_the_surface_does_not_move_the_depth():
    m = SMALL
    depth_true = np.full(m.height * m.width, 2.734)
    depths = np.arange(2.0, 3.5, 0.01)
    pix, inten, k, ranges = _tent_returns(m, depth_true, depths)
    # one spurious return per pixel, 40 frames away from its surface
    n = m.height * m.width
    pix = np.concatenate([pix, np.arange(n, dtype=np.int32)])
    inten = np.concatenate([inten, np.full(n, 0.3, dtype=np.float32)])
    k = np.concatenate([k, np.full(n, 113, dtype=np.int32)])
    merged = merge_arrays(m, pix, inten, k, ranges)
    assert np.abs(merged.points_sensor[:, 2] - 2.734).max() < 0.002


def test_tent_fit_is_exact_without_noise():
    m = SMALL
    depth_true = np.linspace(2.31, 2.39, m.height * m.width)
    depths = np.arange(2.0, 3.0, 0.01)
    merged = merge_arrays(m, *_tent_returns(m, depth_true, depths), refine="tent")
    err = np.abs(merged.points_sensor[:, 2] - depth_true[merged.rows * m.width + merged.cols])
    assert err.max() < 1e-3


def test_merge_sweep_takes_wire_frames_and_back_projects_on_the_pixel_rays():
    m = SMALL
    depths = np.arange(2.0, 2.6, 0.01)
    depth_true = np.full(m.height * m.width, 2.3)
    pix, inten, k, ranges = _tent_returns(m, depth_true, depths)
    frames = []
    for i in range(len(depths)):
        sel = k == i
        frames.append(decode(encode(Frame(
            stamp_ns=1, seq=i, sensor=m.sensor_id, frame_seq=i, capture_ns=i, kind="sweep", rows=m.height, cols=m.width,
            ranges_m=ranges[i].astype(np.float32), pixel_rows=(pix[sel] // m.width).astype(np.uint16),
            pixel_cols=(pix[sel] % m.width).astype(np.uint16), pixel_intensities=inten[sel],
            sweep_id=3, sweep_index=i, sweep_size=len(depths),
        ))))
    merged = merge_sweep(m, frames)
    p = merged.points_sensor
    # on the pixel ray: x/z and y/z are the pixel's normalised coordinates
    np.testing.assert_allclose(p[:, 0] / p[:, 2], (merged.cols - m.cx) / m.fx, atol=1e-9)
    np.testing.assert_allclose(p[:, 1] / p[:, 2], m.row_slopes[merged.rows], atol=1e-9)
    np.testing.assert_allclose(p[:, 2], 2.3, atol=2e-3)


def test_pixel_points_at_ranges_agrees_with_the_sensor_model():
    m = model_at_resolution(CELL.sensor("plc-red"), 32, 24)
    rng = np.random.default_rng(1)
    ranges = rng.uniform(1.0, 4.0, m.width)
    rows, cols = rng.integers(0, m.height, 50), rng.integers(0, m.width, 50)
    np.testing.assert_allclose(pixel_points_at_ranges(m, rows, cols, ranges[cols]), m.pixel_points_sensor(rows, cols, ranges))


def test_model_at_resolution_keeps_pixel_centres():
    cfg = CELL.sensor("plc-blue")
    full = SensorModel.from_config(cfg)
    half = model_at_resolution(cfg, cfg.intrinsics.height // 2, cfg.intrinsics.width // 2)
    # pixel c' covers full-res pixels 2c', 2c'+1: same ray direction as their midpoint
    np.testing.assert_allclose((np.arange(half.width) - half.cx) / half.fx, (2 * np.arange(half.width) + 0.5 - full.cx) / full.fx, atol=1e-12)


# --------------------------------------------------------------------------- voxels


@settings(deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 10)), min_size=1, max_size=50))
def test_voxel_keys_round_trip_to_the_containing_voxel(pts):
    p = np.array(pts)
    c = voxel_centres(voxel_keys(p, 0.03), 0.03)
    assert np.all(np.abs(c - p) <= 0.015 + 1e-9)


def test_random_returns_accumulate_and_fade():
    acc = VoxelAccumulator(0.05, half_life_s=1.0)
    pts = np.array([[1.0, 1.0, 0.0], [1.01, 1.01, 0.01], [3.0, 3.0, 0.5]])
    acc.add(pts, np.array([0.5, 0.5, 0.5]), 0)
    assert len(acc) == 2
    p, _ = acc.points()
    assert np.any(np.all(np.abs(p - [1.005, 1.005, 0.005]) < 1e-9, axis=1))
    acc.add(np.zeros((0, 3)), np.zeros(0), int(30e9))  # 30 half-lives later
    assert len(acc.points(min_weight=1e-3)[0]) == 0


def test_static_map_learns_then_never_adds_and_drops_what_is_gone():
    b = StaticMapBuilder(0.1, learn_sweeps=2, min_sweeps=2, history=2)
    table = np.array([[1.05, 1.05, 0.75]])
    person = np.array([[2.05, 2.05, 1.05]])
    b.add_sweep("s", 1, np.vstack([table, person]))
    assert len(b.occupied_keys()) == 0  # still learning
    b.add_sweep("s", 2, table)  # the person left: seen in 1 of 2 learning sweeps only
    occ = voxel_centres(b.occupied_keys(), 0.1)
    assert len(occ) == 1 and np.allclose(occ[0], [1.05, 1.05, 0.75])
    b.add_sweep("s", 3, np.vstack([table, person]))  # after learning: never added
    assert len(b.occupied_keys()) == 1
    b.add_sweep("s", 4, person)
    b.add_sweep("s", 5, person)  # the table is gone for `history` sweeps: no longer masks
    assert len(b.occupied_keys()) == 0
    msg = b.message(1, 0)
    assert msg.voxel_m == 0.1 and msg.occupied_world.shape == (0, 3)


def test_static_map_rejects_inconsistent_settings():
    with pytest.raises(ValueError):
        StaticMapBuilder(0.03, learn_sweeps=1, min_sweeps=2)


def test_returns_outside_the_declared_image_are_dropped_not_fatal():
    m = SMALL
    f = _frame(1, 0, 1)
    bad = f.model_copy(update=dict(pixel_rows=np.array([1, 500], dtype=np.uint16), pixel_cols=np.array([2, 3], dtype=np.uint16), pixel_intensities=np.array([0.5, 0.9], dtype=np.float32)))
    merged = merge_sweep(m, [bad])
    assert list(zip(merged.rows, merged.cols)) == [(1, 2)]
