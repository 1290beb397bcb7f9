"""``plcsafe bench recon``: sweep the simulated testbed, merge, register, measure.

Every sensor of the cell sweeps the simulated testbed (the driver's ``SimDevice`` at the cell
file's poses, the truth; robots standing at a fixed pose, nobody in the cell) with planar
curtains; the reconstructor is given a cell file whose every sensor pose is perturbed by 5 cm
in a random direction and 3° about a random axis (seeded): its calibration. Prints::

    {"frames_per_sweep", "merge_s", "icp_s", "pairs_s", "trans_err_m", "rot_err_deg", "cloud_median_err_m",
     "pairs_registered", "pair_trans_err_mm", "pair_rot_err_deg", ..., "sensors": {...}, "pairs": {...}}

``merge_s``: median wall time of merge + back-projection of one full sweep (worst sensor);
``icp_s``: median of filtering + registration to the model and to the overlapping sensors +
their combination (worst sensor), ``pairs_s`` the pairwise part; errors are the worst sensor's
refined pose against the simulator's true pose, and the median distance between each
reconstructed pixel point (through the refined pose) and the same pixel's true surface point
(within ``--max-range-m``). ``merge_dense_s`` times the merge on a synthetic sweep with about
``--dense-fraction`` of the pixels lit per frame (the dense worst case). ``pairs``: per pair of
sensors, its registration (accepted or why not: overlap, fitness, directions pinned) and the
error of the relative pose it gives (sensor i in sensor j's frame) against the truth, in mm and
degrees, beside the relative pose of the two model registrations alone and of the combined
estimates; ``pair_trans_err_mm`` / ``pair_rot_err_deg`` are the worst accepted pair's. The
machine is shared: read medians, and expect noise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from common.config import Cell, load_cell
from common.messages import Frame, WorldState
from common.sensor import SensorModel, pixels_above
from services.reconstructor.core import merge_arrays, merge_sweep, points_to_world
from services.reconstructor.pipeline import Reconstructor
from services.reconstructor.register import perturb_pose, pose_error
from lab.probe import probe_record


def planar_ranges(model: SensorModel, depth_m: float) -> np.ndarray:
    """(W,) ranges of a planar curtain at a constant depth (as the driver's scheduler makes)."""
    return depth_m / model.column_dirs_xz[:, 1]


def sparse_frame(model: SensorModel, intensity: np.ndarray, ranges_m: np.ndarray, *, noise_floor: float, capture_ns: int, sweep_id: int, sweep_index: int, sweep_size: int, kind: str = "sweep") -> Frame:
    """A wire Frame of the pixels above the noise floor, as the driver publishes them."""
    rows, cols = pixels_above(intensity, noise_floor)
    return Frame(
        stamp_ns=capture_ns, seq=max(sweep_index, 0), sensor=model.sensor_id, frame_seq=max(sweep_index, 0),
        capture_ns=capture_ns, kind=kind, rows=model.height, cols=model.width,
        ranges_m=np.asarray(ranges_m, dtype=np.float32),
        pixel_rows=rows.astype(np.uint16), pixel_cols=cols.astype(np.uint16),
        pixel_intensities=intensity[rows, cols].astype(np.float32),
        sweep_id=sweep_id, sweep_index=sweep_index, sweep_size=sweep_size,
    )


def sweep_depths(cell: Cell, sensor_id: str, frames: int | None = None, offset_m: float = 0.0) -> np.ndarray:
    """Depths of a sensor's planar sweep: its configured range, or ``frames`` steps ending at
    its sweep_max_m; shifted by ``offset_m``."""
    cfg = cell.sensor(sensor_id)
    if frames is None:
        d = np.arange(cfg.sweep_min_m, cfg.sweep_max_m + 0.5 * cfg.sweep_step_m, cfg.sweep_step_m)
    else:
        d = cfg.sweep_max_m - cfg.sweep_step_m * np.arange(frames)[::-1]
    return d + offset_m


def sim_sweep(device, noise_floor: float, depths: np.ndarray, *, sweep_id: int = 1, start_ns: int = 1_000_000) -> list[Frame]:
    """Image a planar sweep with a SimDevice (its world as set) into sparse wire Frames."""
    m = device.model
    period_ns = int(1e9 / m.fps)
    out = []
    for k, z in enumerate(depths):
        df = device.image(planar_ranges(m, float(z)), start_ns + k * period_ns)
        out.append(sparse_frame(m, df.intensity, df.imaged_ranges_m, noise_floor=noise_floor, capture_ns=df.capture_ns, sweep_id=sweep_id, sweep_index=k, sweep_size=len(depths)))
    return out


def world_state(cell: Cell, q: dict[str, np.ndarray] | None = None, shapes: list | None = None, stamp_ns: int = 1) -> WorldState:
    """A WorldState with every robot at q (default: a fixed working pose) and the given shapes."""
    default = np.array([0.3, 0.4, -0.2, 0.0, 0.6, 0.0])
    robots = [r.id for r in cell.robots]
    pos = [np.asarray((q or {}).get(r, default), dtype=np.float64) for r in robots]
    return WorldState(stamp_ns=stamp_ns, seq=0, sim_time_ns=stamp_ns, robots=robots, positions=pos, shapes=shapes or [])


def true_points_world(device, rows: np.ndarray, cols: np.ndarray, world_from_sensor: np.ndarray) -> np.ndarray:
    """(K, 3) the true surface point of pixels (from the device's depth map) in world."""
    depth, _ = device.depth_m()
    m = device.model
    z = depth[rows, cols].astype(np.float64)
    x = (cols - m.cx) / m.fx * z
    y = m.row_slopes[rows] * z
    return points_to_world(np.stack([x, y, z], axis=1), world_from_sensor)


def dense_sweep_arrays(cfg, rows: int, cols: int, depth_map: np.ndarray, depths: np.ndarray, fraction: float, seed: int = 0):
    """A sensor model whose laser diverges enough that about ``fraction`` of the pixels
    return per frame over this depth map, and the concatenated sparse returns of a planar
    sweep imaged with it (the simulator's slab profile): timing of the dense worst case."""
    from services.reconstructor.pipeline import model_at_resolution

    rng = np.random.default_rng(seed)
    d = np.where(np.isfinite(depth_map), depth_map, 0.0).ravel()
    base = model_at_resolution(cfg, rows, cols)
    step = float(np.median(np.diff(depths)))
    # lit share per frame ~ (share of pixels inside the swept depths) * thickness(z) / (F * step):
    # scale the divergence to reach the fraction asked for
    inside = (d >= depths.min()) & (d <= depths.max())
    if not inside.any():
        raise ValueError("no surface inside the swept depths")
    z_med = float(np.median(d[inside]))
    factor = max(1.0, fraction * len(depths) * step / (float(base.thickness_m(z_med)) * inside.mean()))
    model = model_at_resolution(cfg.model_copy(update=dict(divergence_deg=cfg.divergence_deg * factor)), rows, cols)
    pix, inten, kidx = [], [], []
    for k, z in enumerate(depths):
        half = float(model.thickness_m(z)) / 2.0
        i = np.clip(1.0 - np.abs(d - z) / half, 0.0, None) * 0.5 + rng.normal(0, 0.006, d.shape)
        p = np.flatnonzero(i > 0.05)
        pix.append(p.astype(np.int32))
        inten.append(i[p].astype(np.float32))
        kidx.append(np.full(len(p), k, dtype=np.int32))
    ranges = depths[:, None] / model.column_dirs_xz[None, :, 1]
    return model, (np.concatenate(pix), np.concatenate(inten), np.concatenate(kidx), ranges)


def relative_error(world_from_i: np.ndarray, world_from_j: np.ndarray, true_i: np.ndarray, true_j: np.ndarray) -> tuple[float, float]:
    """(m, deg): sensor i's pose in sensor j's frame, as estimated, against the truth."""
    return pose_error(np.linalg.inv(world_from_j) @ world_from_i, np.linalg.inv(true_j) @ true_i)


def pair_report(rec: Reconstructor, truth: dict[str, np.ndarray], model_poses: dict[str, np.ndarray]) -> dict:
    """Per pair of sensors: the pairwise registration against the true relative pose (sensor
    i in sensor j's frame), beside the relative pose the two model registrations alone give and
    the one of the combined estimates."""
    out = {}
    for (i, j), pair in sorted(rec.pairs.items()):
        entry = pair.summary()
        entry["combined"] = pair.accepted and (i, j) not in rec.pair_excluded
        if (i, j) in rec.pair_excluded:
            entry["left_out"] = rec.pair_excluded[(i, j)]
        if pair.accepted:
            # C moves i's cloud (through its calibrated pose) onto j's: i's pose as j's cloud sees it
            te, re = relative_error(pair.correction @ rec.calibrated[i], rec.calibrated[j], truth[i], truth[j])
            entry.update(trans_err_mm=round(te * 1e3, 2), rot_err_deg=round(re, 4))
        if i in model_poses and j in model_poses:
            te, re = relative_error(model_poses[i], model_poses[j], truth[i], truth[j])
            entry.update(model_only_trans_err_mm=round(te * 1e3, 2), model_only_rot_err_deg=round(re, 4))
        te, re = relative_error(rec.poses[i], rec.poses[j], truth[i], truth[j])
        entry.update(combined_trans_err_mm=round(te * 1e3, 2), combined_rot_err_deg=round(re, 4))
        before = relative_error(rec.calibrated[i], rec.calibrated[j], truth[i], truth[j])
        entry["calibrated"] = {"trans_err_mm": round(before[0] * 1e3, 1), "rot_err_deg": round(before[1], 3)}
        out[f"{i}~{j}"] = entry
    return out


def run(args: argparse.Namespace) -> dict:
    from deploy.calibrate.sim import cell_with_sensor_pose
    from services.plc_driver.devices.sim import SimDevice

    cell = load_cell(args.cell)
    rng = np.random.default_rng(args.seed)
    world = world_state(cell)
    # The simulated sensors sit where the cell file says (the truth); the reconstructor is
    # given a cell file whose every sensor pose is off by the perturbation (its calibration).
    truth = {s.id: s.world_from_sensor for s in cell.sensors}
    calibrated = cell
    for s in cell.sensors:
        calibrated = cell_with_sensor_pose(calibrated, s.id, perturb_pose(truth[s.id], rng, translation_m=args.perturb_m, rotation_deg=args.perturb_deg))
    rec = Reconstructor(calibrated, learn_sweeps=1, min_sweeps=1, refine=args.refine, pairwise=not args.no_pairwise)
    per_sensor = {}
    worst = {"merge_s": 0.0, "icp_s": 0.0, "pairs_s": 0.0, "trans_err_m": 0.0, "rot_err_deg": 0.0}
    all_err = []
    dense = None
    frames_per_sweep = 0
    model_poses: dict[str, np.ndarray] = {}
    sweeps = {}
    for s in cell.sensors:
        device = SimDevice(SensorModel.from_config(s), cell, seed=args.seed, decimate=args.decimate)
        device.set_world(world)
        depths = sweep_depths(cell, s.id, args.frames, args.offset_m)
        frames_per_sweep = len(depths)
        sweeps[s.id] = (device, depths, sim_sweep(device, s.noise_floor, depths))
    for s in cell.sensors:
        device, depths, frames = sweeps[s.id]
        m = device.model
        perturbed = rec.calibrated[s.id]
        merge_t = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            merged = merge_sweep(m, frames, refine=args.refine)
            points_to_world(merged.points_sensor, perturbed)
            merge_t.append(time.perf_counter() - t0)
        icp_t, pair_t = [], []
        result = None
        for _ in range(args.repeats):
            rec.poses[s.id] = perturbed
            result = rec.process_sweep(s.id, 1, frames)
            icp_t.append(result.icp_s)
            pair_t.append(result.pairs_s)
        reg = result.registration
        if reg is not None and reg.accepted:
            model_poses[s.id] = reg.world_from_sensor
        te, re = pose_error(result.world_from_sensor, truth[s.id])
        before = pose_error(perturbed, truth[s.id])
        rec_world = points_to_world(merged.points_sensor, result.world_from_sensor)
        true_world = true_points_world(device, merged.rows, merged.cols, truth[s.id])
        rng_ok = np.linalg.norm(merged.points_sensor, axis=1) <= args.max_range_m
        err = np.linalg.norm(rec_world - true_world, axis=1)[rng_ok & np.all(np.isfinite(true_world), axis=1)]
        all_err.append(err)
        lit = float(np.mean([len(f.pixel_rows) for f in frames]) / (m.width * m.height))
        per_sensor[s.id] = {
            "resolution": [m.height, m.width],
            "lit_fraction": round(lit, 4),
            "points_merged": int(len(merged.rows)),
            "merge_s": round(float(np.median(merge_t)), 4),
            "merge_min_s": round(float(np.min(merge_t)), 4),
            "icp_s": round(float(np.median(icp_t)), 4),
            "icp_min_s": round(float(np.min(icp_t)), 4),
            "pairs_s": round(float(np.median(pair_t)), 4),
            "perturbation": {"trans_m": round(before[0], 4), "rot_deg": round(before[1], 3)},
            "trans_err_m": round(te, 5),
            "rot_err_deg": round(re, 4),
            "cloud_median_err_m": round(float(np.median(err)), 5) if len(err) else None,
            "registration": reg.summary() if reg is not None else None,
        }
        worst["merge_s"] = max(worst["merge_s"], float(np.median(merge_t)))
        worst["icp_s"] = max(worst["icp_s"], float(np.median(icp_t)))
        worst["pairs_s"] = max(worst["pairs_s"], float(np.median(pair_t)))
        if dense is None and args.dense_fraction > 0:
            depth_map, _ = device.depth_m()
            dense_model, arrays = dense_sweep_arrays(s, m.height, m.width, depth_map, depths, args.dense_fraction, args.seed)
            dt = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                md = merge_arrays(dense_model, *arrays)
                points_to_world(md.points_sensor, perturbed)
                dt.append(time.perf_counter() - t0)
            dense = {"merge_dense_s": round(float(np.median(dt)), 4), "merge_dense_min_s": round(float(np.min(dt)), 4), "lit_fraction_dense": round(len(arrays[0]) / len(depths) / (m.width * m.height), 4)}
    # the final poses (a later sensor's pair constraint may have moved an earlier one)
    for sid, entry in per_sensor.items():
        te, re = pose_error(rec.poses[sid], truth[sid])
        entry.update(trans_err_m=round(te, 5), rot_err_deg=round(re, 4))
        est = rec.estimates.get(sid)
        entry["constraints"] = list(est.constraints) if est else []
        worst["trans_err_m"] = max(worst["trans_err_m"], te)
        worst["rot_err_deg"] = max(worst["rot_err_deg"], re)
    pairs = pair_report(rec, truth, model_poses)
    used = [p for p in pairs.values() if p["accepted"]]
    errs = np.concatenate(all_err) if all_err else np.zeros(0)
    out = {
        "frames_per_sweep": frames_per_sweep,
        "merge_s": round(worst["merge_s"], 4),
        "icp_s": round(worst["icp_s"], 4),
        "pairs_s": round(worst["pairs_s"], 4),
        "trans_err_m": round(worst["trans_err_m"], 5),
        "rot_err_deg": round(worst["rot_err_deg"], 4),
        "cloud_median_err_m": round(float(np.median(errs)), 5) if len(errs) else None,
        "pairs_registered": len(used),
        "pair_trans_err_mm": max((p["trans_err_mm"] for p in used), default=None),
        "pair_rot_err_deg": max((p["rot_err_deg"] for p in used), default=None),
    }
    out.update(dense or {})
    out["sensors"] = per_sensor
    out["pairs"] = pairs
    out["settings"] = {"cell": cell.name, "decimate": args.decimate, "seed": args.seed, "repeats": args.repeats, "offset_m": args.offset_m, "refine": rec.refine, "pairwise": rec.pairwise}
    if args.out:
        from services.reconstructor.pipeline import write_ply

        write_ply(args.out, *rec.map_points())
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench recon", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    ap.add_argument("--frames", type=int, default=200, help="planar curtains per sweep, 1 step apart, ending at sweep_max_m (0 = the configured range)")
    ap.add_argument("--offset-m", type=float, default=0.0043, help="shift of the sweep's depths, so the floor and tables do not sit exactly on a curtain")
    ap.add_argument("--decimate", type=int, default=1, help="image at 1/N resolution (1 = 640 x 512)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (medians reported)")
    ap.add_argument("--perturb-m", type=float, default=0.05)
    ap.add_argument("--perturb-deg", type=float, default=3.0)
    ap.add_argument("--max-range-m", type=float, default=4.0)
    ap.add_argument("--dense-fraction", type=float, default=0.08, help="lit fraction of the synthetic dense-case merge timing (0 = skip)")
    ap.add_argument("--refine", default="centroid", choices=("centroid", "tent", "none"), help="sub-step depth refinement of the merge")
    ap.add_argument("--no-pairwise", action="store_true", help="register to the static model only (no sensor-to-sensor constraints)")
    ap.add_argument("--out", default=None, help="write the merged map as PLY")
    args = ap.parse_args(argv)
    if args.frames == 0:
        args.frames = None
    out = run(args)
    out["probe"] = probe_record()
    if args.json:
        print(json.dumps(out))
    else:
        print(f"  machine-speed probe: {out['probe']['loop_3m_s']} s for the 3 M-iteration loop")
        for k in ("frames_per_sweep", "merge_s", "icp_s", "pairs_s", "trans_err_m", "rot_err_deg", "cloud_median_err_m", "pairs_registered", "pair_trans_err_mm", "pair_rot_err_deg", "merge_dense_s", "lit_fraction_dense"):
            if k in out:
                print(f"{k:>20}: {out[k]}")
        for sid, s in out["sensors"].items():
            print(f"{sid}: {json.dumps(s)}")
        for pid, p in out["pairs"].items():
            print(f"{pid}: {json.dumps(p)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
