"""``plcsafe driver`` / ``python -m services.plc_driver``: run the PLC driver of one sensor."""

from __future__ import annotations

import argparse
import logging
import sys

from common.bus import Shutdown, ZenohOptions, add_zenoh_args
from common.config import load_cell
from common.errors import ConfigError
from common.realtime import add_realtime_arg, apply_realtime


def main(argv: list[str]) -> int:
    """Parse the command line and run the driver until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe driver", description="Image safety, sweep and reference curtains on a PLC; publish detections, frames and health.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--sensor", required=True, help="sensor id of the cell")
    ap.add_argument("--id", default=None, help="instance id (liveliness alive/plc_driver/<id>); must be the sensor id (default)")
    ap.add_argument("--device", default="sim", choices=("sim",), help="device backend (default: sim)")
    ap.add_argument("--decimate", type=int, default=1, metavar="N", help="simulated device at 1/N resolution (default 1: full)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated noise and random curtains")
    ap.add_argument("--inject-fault", action="append", default=[], metavar="KIND@S", help="simulated fault after S seconds: galvo_stuck@5.0, laser_power_drop:0.5@3 (repeatable)")
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_realtime_arg(ap)
    add_zenoh_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.id is not None and args.id != args.sensor:
        print(f"error: --id {args.id!r}: a driver's instance id is its sensor id ({args.sensor!r})", file=sys.stderr)
        return 2
    if args.decimate < 1:
        print(f"error: --decimate {args.decimate}: must be >= 1", file=sys.stderr)
        return 2
    from services.plc_driver.devices.sim import FAULTS
    from services.plc_driver.node import FaultPlan

    try:
        faults = tuple(FaultPlan.parse(f) for f in args.inject_fault)
    except ValueError as exc:
        print(f"error: --inject-fault: {exc} (expected KIND[:FACTOR]@SECONDS)", file=sys.stderr)
        return 2
    for f in faults:
        if f.kind not in FAULTS:
            print(f"error: --inject-fault {f.kind!r}: one of {', '.join(FAULTS)}", file=sys.stderr)
            return 2
    try:
        cell = load_cell(args.cell)
        cfg = cell.sensor(args.sensor) if args.sensor in [s.id for s in cell.sensors] else None
        if cfg is None:
            raise ConfigError(cell.path, "sensors", args.sensor, f"one of {[s.id for s in cell.sensors]}")
        cell.robot_models  # noqa: B018 - load and check the URDFs before going live
        from services.plc_driver.core import check_reference_reachable

        check_reference_reachable(cell, args.sensor)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        opts = ZenohOptions.from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from common.sensor import SensorModel
    from services.plc_driver.devices.sim import SimDevice
    from services.plc_driver.node import run_driver

    try:
        device = SimDevice(SensorModel.from_config(cfg), cell, seed=args.seed, decimate=args.decimate)
    except ValueError as exc:
        print(f"error: --decimate {args.decimate}: {exc}", file=sys.stderr)
        return 2
    apply_realtime(args.realtime_priority, f"driver {args.sensor}")
    return run_driver(cell, args.sensor, device, opts, seed=args.seed, faults=faults, shutdown=Shutdown())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
