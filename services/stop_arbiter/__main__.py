"""``plcsafe arbiter`` / ``python -m services.stop_arbiter``: run the stop arbiter of a cell."""

from __future__ import annotations

import argparse
import logging
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.keys import check_id
from common.realtime import apply_realtime


@service_main
def main(argv: list[str]) -> int:
    """Parse the command line and run the arbiter until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe arbiter", description="Per-robot run permits from the PLC detections: fail-safe, debounced, with watchdogs and an incident log.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--id", default="main", help="instance id (liveliness token alive/stop_arbiter/<id>, incident ids)")
    ap.add_argument("--incident-log", default=None, metavar="FILE", help="JSON-lines incident log (default: the cell's safety.incident_log)")
    ap.add_argument("--mapping-tolerance-m", type=float, default=None, metavar="M", help="slack added to the protective distance when mapping hits to robots (default 0.10)")
    add_common_args(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    cell = load_service_cell(args.cell)
    if args.mapping_tolerance_m is not None and not args.mapping_tolerance_m >= 0:
        raise UsageError(f"--mapping-tolerance-m {args.mapping_tolerance_m}: must be >= 0")
    from common.signing import open_cell_keys

    keys = open_cell_keys(cell, logging.getLogger("plcsafe.stop_arbiter").warning)
    keys.current()  # no usable signing key: a ConfigError now, not a crash on the first permit
    apply_realtime(args.realtime_priority, "stop arbiter")
    from common.runtime import run  # zenoh only once the arguments are good
    from services.stop_arbiter.node import ArbiterService

    opts = zenoh_options(args)
    try:
        check_id("node", args.id)
    except ValueError as exc:
        raise UsageError(f"--id: {exc}") from None
    try:
        service = ArbiterService(cell, node_id=args.id, incident_log=args.incident_log, mapping_tolerance_m=args.mapping_tolerance_m,
                                 signing_keys=keys)
    except OSError as exc:  # the incident log cannot be opened: refuse to run without it
        raise UsageError(f"incident log {args.incident_log or cell.safety.incident_log}: {exc}") from None
    return run(service, opts, shutdown=Shutdown())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
