"""``plcsafe ros2-bridge`` / ``python -m services.ros2_bridge``: bridge one ROS 2 robot (rmw_zenoh)."""

from __future__ import annotations

import argparse
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.realtime import apply_realtime


@service_main
def main(argv: list[str]) -> int:
    """Parse the command line and bridge the robot until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(
        prog="plcsafe ros2-bridge",
        description="Bridge a ROS 2 robot on rmw_zenoh (no ROS install needed): its JointState topic to plcsafe "
        "joints, its permit, arbiter state and incidents to ROS topics, and the stop/enable Trigger services.",
    )
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--robot", required=True, help='the robot to bridge: one with source = "ros2" in the cell')
    add_common_args(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    cell = load_service_cell(args.cell)
    try:
        cell.robot(args.robot)
    except KeyError as exc:
        raise UsageError(f"--robot {args.robot}: {exc.args[0]}") from None
    from common.runtime import run
    from services.ros2_bridge.node import BridgeService

    service = BridgeService(cell, args.robot)  # a ConfigError names the field before the session opens
    opts = zenoh_options(args)
    apply_realtime(args.realtime_priority, "ros2 bridge (joints)")
    return run(service, opts, shutdown=Shutdown())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
