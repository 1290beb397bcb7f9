"""``plcsafe planner`` / ``python -m services.curtain_planner``: plan one sensor's safety curtains."""

from __future__ import annotations

import argparse
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.errors import ConfigError
from common.realtime import apply_realtime


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="plcsafe planner", description="Plan a sensor's dynamic safety curtains from the joint streams of the robots it guards.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file, or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--sensor", default=None, help="sensor id (default: --id if it names a sensor, else the cell's first sensor)")
    ap.add_argument("--id", default=None, help="instance id for liveliness (default: the sensor id)")
    ap.add_argument("--rate-hz", type=float, default=None, help="curtain rate (default: the sensor's fps)")
    ap.add_argument("--fallback", choices=("off", "fixed", "floor"), default="floor", help="range of columns that meet no hull: laser off (NaN), a fixed range, or the floor/table surface (default)")
    ap.add_argument("--fallback-range-m", type=float, default=3.0, help="range for --fallback fixed, m")
    ap.add_argument("--capture-lead-ms", type=float, default=None, help="plan for the pose this long after now (default: planning + transport + half a frame)")
    ap.add_argument("--fixed-margin-m", type=float, default=None, help="grow hulls by this fixed margin instead of the computed one (the paper: 0.30)")
    ap.add_argument("--flag-unlit", action="store_true", help="flag (stop) a robot when some of its curtain lies outside the laser's fan")
    ap.add_argument("--planar", action="store_true", help="image a fixed planar curtain instead (the paper's baseline), placed at the front of the first envelope unless --planar-depth-m")
    ap.add_argument("--planar-depth-m", type=float, default=None, help="depth of the fixed planar curtain along the optical axis, m")
    add_common_args(ap)
    return ap


@service_main
def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    cell = load_service_cell(args.cell)  # Pinocchio loads here, after argparse
    sensor_ids = [s.id for s in cell.sensors]
    sensor_id = args.sensor or (args.id if args.id in sensor_ids else sensor_ids[0])
    if sensor_id not in sensor_ids:
        raise ConfigError(cell.path, "sensors", sensor_id, f"--sensor must name a sensor of the cell, one of {sensor_ids}")
    from services.curtain_planner.core import planners_for
    from common.runtime import run
    from services.curtain_planner.node import NodeOptions, PlannerService

    overrides: dict[str, object] = {"fallback": args.fallback, "fallback_range_m": args.fallback_range_m, "flag_unlit": args.flag_unlit}
    if args.capture_lead_ms is not None:
        overrides["capture_lead_s"] = args.capture_lead_ms / 1000.0
    if args.fixed_margin_m is not None:
        overrides["fixed_margin_m"] = args.fixed_margin_m
    planners = planners_for(cell, sensor_id, **overrides)  # one per guarded robot when interleaved
    opts = zenoh_options(args)
    apply_realtime(args.realtime_priority, f"curtain planner of {sensor_id}")
    shutdown = Shutdown()
    try:
        planar = None
        if args.planar or args.planar_depth_m is not None:
            from services.curtain_planner.planar import FixedPlanar

            planar = FixedPlanar(planners[0].sensor, args.planar_depth_m)
        return run(PlannerService(cell, sensor_id, planners, NodeOptions(rate_hz=args.rate_hz, node_id=args.id, planar=planar)), opts, shutdown=shutdown)
    except ValueError as exc:  # a planar depth the laser cannot reach, a --cfg zenoh refuses, and the like
        raise UsageError(str(exc)) from None


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
