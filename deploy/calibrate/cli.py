"""``plcsafe calibrate``: calibrate a PLC's pose against a robot and write it into the cell file.

Parses the command line, runs the procedure (in simulation: ``sim.simulate_calibration``),
prints the residuals, and writes the sensor's pose into the cell file (``--write`` in place,
``--out FILE`` to a copy) only when the solution is within the bounds; otherwise exit 1 and
nothing is written. Exit 2 on a bad argument or configuration. All computing lives in
``core``/``poses``/``sim``; this module only does I/O.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from common.config import load_cell
from common.errors import ConfigError
from deploy.calibrate.cellfile import rpy_deg_from_matrix, write_sensor_pose
from deploy.calibrate.core import CalibrationError, TagSpec, pose_error


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MM,DEG (two numbers), got {text!r}") from None
    if a < 0 or b < 0 or not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"expected two finite numbers >= 0, got {text!r}")
    return a, b


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="plcsafe calibrate", description="Eye-on-base calibration of a PLC with an AprilTag "
                                 "(36h11) on a robot's flange; writes the sensor's pose into the cell file.")
    ap.add_argument("--cell", required=True, help="cell TOML file (or the name of one in deploy/cells)")
    ap.add_argument("--sensor", required=True, help="the sensor to calibrate")
    ap.add_argument("--robot", help="the robot carrying the tag (default: the first the sensor guards)")
    ap.add_argument("--device", choices=["sim"], default="sim",
                    help="sim: the simulated device and robot in this process (a live robot and camera: docs/calibration.md)")
    ap.add_argument("--poses", type=int, default=15, help="robot poses to image (default 15)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pose sampling and the simulation")
    ap.add_argument("--tag-id", type=int, default=0, help="the tag's 36h11 id (default 0)")
    ap.add_argument("--tag-size-m", type=float, default=0.20, help="side of the tag's black square, m (default 0.20)")
    ap.add_argument("--tag-offset-m", type=float, default=0.045, help="nominal distance of the tag's face beyond the flange (tool0), m")
    ap.add_argument("--sim-sensor-error", type=_pair, default=(0.0, 0.0), metavar="MM,DEG",
                    help="sim: put the simulated sensor this far (mm) and this much turned (deg) from the file's pose, "
                         "in a random direction: the file is then the hand-typed nominal (default 0,0)")
    ap.add_argument("--sim-mount-error", type=_pair, default=(0.0, 0.0), metavar="MM,DEG",
                    help="sim: the tag's true mounting this far from its nominal one (default 0,0)")
    ap.add_argument("--max-reproj-px", type=float, default=0.5, help="refuse to write above this RMS reprojection error (default 0.5 px)")
    ap.add_argument("--max-sigma-mm", type=float, default=5.0, help="refuse to write when the position's 1-sigma exceeds this (default 5 mm)")
    ap.add_argument("--max-sigma-deg", type=float, default=0.2, help="refuse to write when the rotation's 1-sigma exceeds this (default 0.2 deg)")
    ap.add_argument("--min-poses", type=int, default=6, help="refuse with fewer usable images than this (default 6)")
    out = ap.add_mutually_exclusive_group()
    out.add_argument("--write", action="store_true", help="write the pose into the cell file in place")
    out.add_argument("--out", metavar="FILE", help="write the updated cell file here")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    return ap


def main(argv: list[str]) -> int:
    """``plcsafe calibrate ...``; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.poses < args.min_poses or args.min_poses < 3:
        print(f"error: --poses ({args.poses}) must be >= --min-poses ({args.min_poses}) >= 3", file=sys.stderr)
        return 2
    if not args.tag_size_m > 0:
        print(f"error: --tag-size-m must be > 0, got {args.tag_size_m}", file=sys.stderr)
        return 2
    from deploy.calibrate.sim import simulate_calibration  # loads the simulated device

    try:
        cell = load_cell(args.cell)
        sensor = cell.sensor(args.sensor) if args.sensor in [s.id for s in cell.sensors] else None
        if sensor is None:
            raise ConfigError(cell.path, "sensors", args.sensor, f"a sensor of this cell, one of {[s.id for s in cell.sensors]}")
        if args.robot is not None and args.robot not in [r.id for r in cell.robots]:
            raise ConfigError(cell.path, "robots", args.robot, f"a robot of this cell, one of {[r.id for r in cell.robots]}")
        sensor_error = (args.sim_sensor_error[0] / 1000.0, args.sim_sensor_error[1])
        mount_error = (args.sim_mount_error[0] / 1000.0, args.sim_mount_error[1])
        res = simulate_calibration(cell, args.sensor, args.poses, robot_id=args.robot, seed=args.seed,
                                   tag=TagSpec(args.tag_id, args.tag_size_m), tag_offset_m=args.tag_offset_m,
                                   sensor_error=sensor_error, mount_error=mount_error, min_poses=args.min_poses)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except CalibrationError as exc:
        print(f"calibration failed: {exc}; nothing written", file=sys.stderr)
        return 1

    cal = res.calibration
    sigma_mm = float(np.max(cal.sigma_position_m)) * 1e3
    sigma_deg = math.degrees(float(np.max(cal.sigma_rotation_rad)))
    problems = []
    if cal.reproj_rms_px > args.max_reproj_px:
        problems.append(f"RMS reprojection {cal.reproj_rms_px:.3f} px > {args.max_reproj_px} px")
    if sigma_mm > args.max_sigma_mm:
        problems.append(f"position 1-sigma {sigma_mm:.2f} mm > {args.max_sigma_mm} mm")
    if sigma_deg > args.max_sigma_deg:
        problems.append(f"rotation 1-sigma {sigma_deg:.3f} deg > {args.max_sigma_deg} deg")
    if cal.poses - len(cal.rejected) < args.min_poses:
        problems.append(f"{cal.poses - len(cal.rejected)} usable poses < {args.min_poses}")
    xyz = [round(float(v), 4) for v in res.world_from_sensor[:3, 3]]
    rpy = [round(v, 4) for v in rpy_deg_from_matrix(res.world_from_sensor[:3, :3])]
    moved_m, turned_deg = pose_error(res.world_from_sensor, sensor.world_from_sensor)
    kept = [i for k, i in enumerate(res.used) if k not in cal.rejected]
    per_pose = []
    for i in range(len(res.poses_q)):
        if i not in res.used:
            per_pose.append({"pose": i, "status": "not found", "rms_px": None})
        else:
            k = res.used.index(i)
            per_pose.append({"pose": i, "status": "rejected" if k in cal.rejected else "used", "rms_px": round(float(cal.per_pose_rms_px[k]), 4)})
    written = None
    if not problems and (args.write or args.out):
        try:
            written = str(write_sensor_pose(cell.path, args.sensor, res.world_from_sensor, args.out))
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    record = {
        "cell": str(cell.path), "sensor": args.sensor, "robot": res.robot_id, "device": args.device,
        "poses_planned": len(res.poses_q), "poses_used": len(kept), "per_pose": per_pose,
        "reproj_px": round(cal.reproj_rms_px, 4),
        "sigma_position_mm": [round(float(v) * 1e3, 3) for v in cal.sigma_position_m],
        "sigma_rotation_deg": [round(math.degrees(float(v)), 4) for v in cal.sigma_rotation_rad],
        "xyz_m": xyz, "rpy_deg": rpy, "change_from_file_m": round(moved_m, 5), "change_from_file_deg": round(turned_deg, 4),
        "sim_trans_err_m": round(res.trans_err_m, 5), "sim_rot_err_deg": round(res.rot_err_deg, 4),
        "ok": not problems, "problems": problems, "written": written,
    }
    if args.json:
        print(json.dumps(record))
    else:
        print(f"{args.sensor} against {res.robot_id}: {len(res.poses_q)} poses planned, tag found in {len(res.used)}, "
              f"{len(kept)} used ({len(cal.rejected)} rejected as outliers)")
        for p in per_pose:
            rms = "" if p["rms_px"] is None else f"{p['rms_px']:.3f} px"
            print(f"  pose {p['pose']:2d}  {p['status']:<9}  {rms}")
        print(f"reprojection RMS {cal.reproj_rms_px:.3f} px; 1-sigma position {record['sigma_position_mm']} mm, "
              f"rotation {record['sigma_rotation_deg']} deg")
        print(f"xyz_m = {xyz}\nrpy_deg = {rpy}\n({moved_m * 1e3:.1f} mm and {turned_deg:.3f} deg from the file's pose)")
        print(f"simulation: {res.trans_err_m * 1e3:.2f} mm and {res.rot_err_deg:.3f} deg from the simulated sensor's true pose")
        if problems:
            print("not written: " + "; ".join(problems), file=sys.stderr)
        elif written:
            print(f"wrote {written}")
        else:
            print("not written (give --write or --out FILE)")
    return 1 if problems else 0
