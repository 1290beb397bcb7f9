"""``plcsafe bench calibrate``: how well ``plcsafe calibrate`` finds a sensor's pose, in simulation.

The simulated sensor sits ``--sensor-error`` (default 30 mm, 1 deg) from the cell file's pose
in a direction drawn from the seed, and the tag ``--mount-error`` (default 5 mm, 2 deg) from
its nominal mounting; the procedure plans its views with the file's pose and the nominal
mounting, images the tag at N poses (``SimDevice.flood_image``), solves and refines. Reported
against the simulator's ground truth: ``trans_err_m``, ``rot_err_deg`` (the median over
``--seeds`` runs, with each run's figures), ``reproj_px`` (RMS), ``poses`` (asked for; each
run says how many it used); a run that cannot calibrate (too few images with the tag found)
is listed under ``failed`` and fails the target. Target: <= 5 mm and <= 0.2 deg from 15 poses. ``--sweep 5,8,10,15,20`` gives the error against the
number of poses (docs/calibration.md). Figures are geometry, not time: the probe and the
wall time are printed beside them only to compare runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from common.config import load_cell
from deploy.calibrate.core import CalibrationError
from deploy.calibrate.sim import simulate_calibration
from lab.probe import probe_record

TARGET_TRANS_M = 0.005
TARGET_ROT_DEG = 0.2


def run(cell, sensor: str, poses: int, seeds: list[int], sensor_error: tuple[float, float], mount_error: tuple[float, float]) -> dict:
    """The median of the runs at one number of poses, with every run's figures."""
    runs, failed = [], []
    for seed in seeds:
        try:
            r = simulate_calibration(cell, sensor, poses, seed=seed, sensor_error=sensor_error, mount_error=mount_error,
                                     min_poses=min(6, poses))
        except CalibrationError as exc:
            failed.append({"seed": seed, "error": str(exc)})
            continue
        runs.append({"seed": seed, "poses": r.calibration.poses - len(r.calibration.rejected), "planned": len(r.poses_q),
                     "trans_err_m": round(r.trans_err_m, 5), "rot_err_deg": round(r.rot_err_deg, 4),
                     "reproj_px": round(r.calibration.reproj_rms_px, 4)})
    keys = ("trans_err_m", "rot_err_deg", "reproj_px")
    med = {k: float(np.median([x[k] for x in runs])) if runs else float("nan") for k in keys}
    meets = bool(runs) and not failed and med["trans_err_m"] <= TARGET_TRANS_M and med["rot_err_deg"] <= TARGET_ROT_DEG
    return {"poses": poses, **{k: round(v, 5) for k, v in med.items()}, "meets_target": meets, "runs": runs, "failed": failed}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench calibrate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--sensor", default="plc-blue")
    ap.add_argument("--poses", type=int, default=15)
    ap.add_argument("--sweep", help="comma-separated numbers of poses (e.g. 5,8,10,15,20) instead of --poses")
    ap.add_argument("--seeds", type=int, default=5, help="runs per number of poses (seeds 0..n-1)")
    ap.add_argument("--sensor-error", type=float, nargs=2, default=(0.03, 1.0), metavar=("M", "DEG"))
    ap.add_argument("--mount-error", type=float, nargs=2, default=(0.005, 2.0), metavar=("M", "DEG"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cell = load_cell(args.cell)
    counts = [int(v) for v in args.sweep.split(",")] if args.sweep else [args.poses]
    seeds = list(range(args.seeds))
    start = time.perf_counter()
    rows = [run(cell, args.sensor, n, seeds, tuple(args.sensor_error), tuple(args.mount_error)) for n in counts]
    wall = time.perf_counter() - start
    probe = probe_record()
    if args.json:
        out = dict(rows[0]) if len(rows) == 1 else {"sweep": rows}
        out.update({"sensor": args.sensor, "seeds": len(seeds), "wall_s": round(wall, 2), "probe": probe})
        print(json.dumps(out))
    else:
        print(f"{args.sensor}: {len(seeds)} seeds per row, sensor {args.sensor_error[0] * 1e3:.0f} mm / {args.sensor_error[1]} deg "
              f"and tag {args.mount_error[0] * 1e3:.0f} mm / {args.mount_error[1]} deg off nominal")
        print(f"{'poses':>5} {'trans mm':>9} {'rot deg':>8} {'reproj px':>10}  worst run (mm, deg)")
        for r in rows:
            worst = (f"{max(x['trans_err_m'] for x in r['runs']) * 1e3:.2f}, {max(x['rot_err_deg'] for x in r['runs']):.3f}"
                     if r["runs"] else "-")
            fails = f"  ({len(r['failed'])} failed)" if r["failed"] else ""
            print(f"{r['poses']:>5} {r['trans_err_m'] * 1e3:>9.2f} {r['rot_err_deg']:>8.3f} {r['reproj_px']:>10.3f}  {worst}{fails}")
        print(f"wall {wall:.1f} s; probe loop_3m_s {probe['loop_3m_s']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
