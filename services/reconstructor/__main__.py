"""``plcsafe reconstructor`` / ``python -m services.reconstructor``: sweeps to a registered map."""

from __future__ import annotations

import argparse
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options


@service_main
def main(argv: list[str]) -> int:
    """Parse the command line and run the reconstructor until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe reconstructor", description="Merge the PLCs' sweeps into registered clouds, the cell's map and the static map the drivers discount.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--id", default="main", help="instance id (liveliness alive/reconstructor/<id>, default main)")
    ap.add_argument("--out", default=None, metavar="FILE.ply", help="write the merged map as PLY after every sweep")
    ap.add_argument("--refine", default="centroid", choices=("centroid", "tent", "none"), help="sub-step depth of a merged pixel (default centroid)")
    ap.add_argument("--registration", default="auto", choices=("auto", "open3d", "constrained", "off"), help="how each sensor's cloud is registered to the static model (default auto)")
    ap.add_argument("--static-voxel-m", type=float, default=0.03, help="voxel of the static map (default 0.03 m)")
    ap.add_argument("--learn-sweeps", type=int, default=2, help="sweeps per sensor the static map is learned from before it freezes (default 2)")
    ap.add_argument("--min-sweeps", type=int, default=2, help="of those, how many must see a voxel (default 2)")
    ap.add_argument("--robot-clearance-m", type=float, default=0.10, help="never static within this of a robot (default 0.10 m)")
    ap.add_argument("--static-frame", default="refined", choices=("calibrated", "refined"), help="pose the static map is built with: the refined one the drivers adopt within the cell's bound (default) or the cell file's")
    ap.add_argument("--no-pairwise", action="store_true", help="register each sensor to the static model only, not also to the sensors whose sweeps overlap its own")
    ap.add_argument("--sweep-timeout-s", type=float, default=5.0, help="discard a partial sweep with no frame for this long (default 5 s)")
    ap.add_argument("--max-missing", type=int, default=2, help="frames of a sweep that may be lost on the way (BULK drops) before it is discarded (default 2; 0 = all required)")
    ap.add_argument("--republish-s", type=float, default=2.0, help="re-publish the static map this often (default 2 s)")
    ap.add_argument("--map-republish-s", type=float, default=10.0, help="re-publish the merged map this often (default 10 s)")
    add_common_args(ap, realtime=False)  # off the safety path: never above a frame, a plan or a permit
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    for name in ("static_voxel_m", "sweep_timeout_s", "republish_s", "map_republish_s"):
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be > 0")
    if args.max_missing < 0:
        raise UsageError(f"--max-missing {args.max_missing}: must be >= 0")
    if not 1 <= args.min_sweeps <= args.learn_sweeps:
        raise UsageError(f"--min-sweeps {args.min_sweeps} must be between 1 and --learn-sweeps ({args.learn_sweeps})")
    cell = load_service_cell(args.cell)
    opts = zenoh_options(args)
    from common.runtime import run
    from services.reconstructor.node import NodeOptions, ReconstructorService
    from services.reconstructor.pipeline import Reconstructor

    shutdown = Shutdown()
    rec = Reconstructor(
        cell, refine=args.refine, static_voxel_m=args.static_voxel_m, learn_sweeps=args.learn_sweeps,
        min_sweeps=args.min_sweeps, robot_clearance_m=args.robot_clearance_m, static_frame=args.static_frame,
        sweep_timeout_s=args.sweep_timeout_s, max_missing=args.max_missing, register=args.registration != "off",
        method="auto" if args.registration == "off" else args.registration, pairwise=not args.no_pairwise,
    )
    options = NodeOptions(out_ply=args.out, republish_s=args.republish_s, map_republish_s=args.map_republish_s)
    return run(ReconstructorService(cell, rec, options, node_id=args.id), opts, shutdown=shutdown)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
