"""``plcsafe driver`` / ``python -m services.plc_driver``: run the PLC driver of one sensor."""

from __future__ import annotations

import argparse
import sys

from common.bus import Shutdown
from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.errors import ConfigError
from common.realtime import apply_realtime


@service_main
def main(argv: list[str]) -> int:
    """Parse the command line and run the driver until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe driver", description="Image safety, sweep and reference curtains on a PLC; publish detections, frames and health.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--sensor", required=True, help="sensor id of the cell")
    ap.add_argument("--id", default=None, help="instance id (liveliness alive/plc_driver/<id>); must be the sensor id (default)")
    ap.add_argument("--device", default=None, metavar="sim|replay:FILE",
                    help="device backend: the simulator, or replay:FILE to play back the frames of an MCAP recording made with --publish-raw "
                         "(docs/recording.md); required unless the cell declares itself simulated ([cell] simulated = true), where it defaults to sim")
    ap.add_argument("--publish-raw", action="store_true", help="also publish every frame as imaged on sensor/<id>/raw (for recordings and the replay device)")
    ap.add_argument("--decimate", type=int, default=1, metavar="N", help="simulated device at 1/N resolution (default 1: full)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated noise and random curtains")
    ap.add_argument("--inject-fault", action="append", default=[], metavar="KIND@S", help="simulated fault after S seconds: galvo_stuck@5.0, laser_power_drop:0.5@3 (repeatable)")
    add_common_args(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    if args.id is not None and args.id != args.sensor:
        raise UsageError(f"--id {args.id!r}: a driver's instance id is its sensor id ({args.sensor!r})")
    if args.decimate < 1:
        raise UsageError(f"--decimate {args.decimate}: must be >= 1")
    from services.plc_driver.devices.sim import FAULTS
    from services.plc_driver.node import FaultPlan

    try:
        faults = tuple(FaultPlan.parse(f) for f in args.inject_fault)
    except ValueError as exc:
        raise UsageError(f"--inject-fault: {exc} (expected KIND[:FACTOR]@SECONDS)")
    for f in faults:
        if f.kind not in FAULTS:
            raise UsageError(f"--inject-fault {f.kind!r}: one of {', '.join(FAULTS)}")
    cell = load_service_cell(args.cell)
    if args.device is None:
        if not cell.simulated:
            raise UsageError(f"--device: required, the cell {cell.name!r} ({cell.path}) is not simulated; a real cell never images a simulated world by default "
                             "(pass the sensor's device backend; --device sim runs, but the arbiter holds the robots it guards stopped)")
        args.device = "sim"
    replay = args.device.partition(":")[2] if args.device.startswith("replay:") else None
    if args.device != "sim" and not replay:
        raise UsageError(f"--device {args.device!r}: 'sim' or 'replay:FILE'")
    if replay and (args.decimate != 1 or args.inject_fault):
        raise UsageError(f"--device {args.device}: --decimate and --inject-fault are for the simulator (a recording fixes the resolution and holds its faults)")
    cfg = cell.sensor(args.sensor) if args.sensor in [s.id for s in cell.sensors] else None
    if cfg is None:
        raise ConfigError(cell.path, "sensors", args.sensor, f"one of {[s.id for s in cell.sensors]}")
    from services.plc_driver.core import check_reference_reachable

    check_reference_reachable(cell, args.sensor)
    opts = zenoh_options(args)
    from common.sensor import SensorModel
    from common.runtime import run
    from services.plc_driver.node import DriverService

    if replay:
        from services.plc_driver.devices.replay import ReplayDevice, ReplayError

        try:
            device = ReplayDevice(replay, cell, args.sensor)
        except ReplayError as exc:
            raise UsageError(f"--device {args.device}: {exc}")
    else:
        from services.plc_driver.devices.sim import SimDevice

        try:
            device = SimDevice(SensorModel.from_config(cfg), cell, seed=args.seed, decimate=args.decimate)
        except ValueError as exc:
            raise UsageError(f"--decimate {args.decimate}: {exc}")
    apply_realtime(args.realtime_priority, f"driver {args.sensor}")
    return run(DriverService(cell, args.sensor, device, seed=args.seed, faults=faults, publish_raw=args.publish_raw), opts, shutdown=Shutdown())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
