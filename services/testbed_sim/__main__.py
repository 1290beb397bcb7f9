"""``python -m services.testbed_sim`` / ``plcsafe sim``: run the simulated testbed cell."""

from __future__ import annotations

import argparse
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.realtime import apply_realtime


@service_main
def main(argv: list[str]) -> int:
    """Parse the command line and run the simulated cell."""
    ap = argparse.ArgumentParser(
        prog="plcsafe sim",
        description="Simulated robot controllers (obeying permits), actors, and world ground truth.",
    )
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--scenario", default="empty", help="scenario TOML file or the name of one in deploy/scenarios (default: empty)")
    ap.add_argument("--id", default="main", help="instance id for the liveliness token (default: main)")
    ap.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    ap.add_argument("--joint-rate-hz", type=float, default=40.0, help="JointState rate per robot (default: 40)")
    ap.add_argument("--world-rate-hz", type=float, default=100.0, help="WorldState rate (default: 100)")
    ap.add_argument("--status-rate-hz", type=float, default=10.0, help="RobotStatus rate, besides every mode change (default: 10)")
    ap.add_argument("--permit-timeout-s", type=float, default=None, help="stop when no valid permit for this long (default: the cell's safety.permit_timeout_s)")
    ap.add_argument("--duration-s", type=float, default=None, help="exit after this many seconds (default: run until SIGINT/SIGTERM)")
    ap.add_argument("--repeat", action="store_true", help="replay the scenario's actors every duration_s (for a demo left running)")
    ap.add_argument("--speed-scale", type=float, default=1.0, help="robots' speed relative to their program (default: 1.0)")
    add_common_args(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    shutdown = Shutdown()

    from common.runtime import run
    from services.testbed_sim.node import SimOptions, SimService
    from services.testbed_sim.scenario import check_against_cell, load_scenario

    cell = load_service_cell(args.cell)
    if not cell.simulated:
        raise UsageError(f"--cell {args.cell}: the cell {cell.name!r} is not simulated ([cell] simulated = false): "
                         "the simulator never publishes joints for a real cell")
    scenario = load_scenario(args.scenario)
    check_against_cell(scenario, cell, args.scenario)
    try:
        options = SimOptions(
            joint_rate_hz=args.joint_rate_hz, world_rate_hz=args.world_rate_hz, status_rate_hz=args.status_rate_hz,
            permit_timeout_s=args.permit_timeout_s, duration_s=args.duration_s, speed_scale=args.speed_scale, seed=args.seed,
            repeat=args.repeat,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    zopts = zenoh_options(args)
    apply_realtime(args.realtime_priority, "testbed_sim (robot controllers)")
    try:
        return run(SimService(cell, scenario, options, node_id=args.id), zopts, shutdown=shutdown)
    except ValueError as exc:  # e.g. a speed scale beyond the joints' velocity limits
        raise UsageError(str(exc)) from None


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
