"""``plcsafe arbiter`` / ``python -m services.stop_arbiter``: run the stop arbiter of a cell."""

from __future__ import annotations

import argparse
import logging
import sys

from common.bus import Shutdown, ZenohOptions, add_zenoh_args
from common.config import load_cell
from common.errors import ConfigError
from common.realtime import add_realtime_arg, apply_realtime
from common.keys import check_id


def main(argv: list[str]) -> int:
    """Parse the command line and run the arbiter until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe arbiter", description="Per-robot run permits from the PLC detections: fail-safe, debounced, with watchdogs and an incident log.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--id", default="main", help="instance id (liveliness token alive/stop_arbiter/<id>, incident ids)")
    ap.add_argument("--incident-log", default=None, metavar="FILE", help="JSON-lines incident log (default: the cell's safety.incident_log)")
    ap.add_argument("--mapping-tolerance-m", type=float, default=None, metavar="M", help="slack added to the protective distance when mapping hits to robots (default 0.10)")
    add_realtime_arg(ap)
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        cell = load_cell(args.cell)
        cell.robot_models  # noqa: B018 - load and check the URDFs before going live
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.mapping_tolerance_m is not None and not args.mapping_tolerance_m >= 0:
        print(f"error: --mapping-tolerance-m {args.mapping_tolerance_m}: must be >= 0", file=sys.stderr)
        return 2
    apply_realtime(args.realtime_priority, "stop arbiter")
    from services.stop_arbiter.node import run_arbiter  # zenoh only once the arguments are good

    try:
        opts = ZenohOptions.from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        check_id("node", args.id)
    except ValueError as exc:
        print(f"error: --id: {exc}", file=sys.stderr)
        return 2
    try:
        return run_arbiter(cell, opts, node_id=args.id, incident_log=args.incident_log, shutdown=Shutdown(), mapping_tolerance_m=args.mapping_tolerance_m)
    except OSError as exc:  # the incident log cannot be opened: refuse to run without it
        print(f"error: incident log {args.incident_log or cell.safety.incident_log}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
