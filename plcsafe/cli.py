"""The ``plcsafe`` command: a thin dispatcher over every service and tool.

Each subcommand names a ``module:function`` taking ``argv: list[str]`` and returning an exit
code. Modules are imported only when their subcommand runs, so ``plcsafe router`` on a
sensor's Raspberry Pi never loads Open3D. This module must never import a service eagerly.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (target, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("common.router:main", "run a Zenoh router (a Python session in router mode)"),
    "echo": ("common.inspect:echo_main", "print every message under a key as JSON lines"),
    "planner": ("services.curtain_planner.__main__:main", "run the curtain planner of a sensor"),
    "driver": ("services.plc_driver.__main__:main", "run the PLC driver of a sensor"),
    "arbiter": ("services.stop_arbiter.__main__:main", "run the stop arbiter"),
    "reconstructor": ("services.reconstructor.__main__:main", "run the reconstructor"),
    "sim": ("services.testbed_sim.__main__:main", "run the simulated testbed"),
    "ros2-bridge": ("services.ros2_bridge.__main__:main", "bridge a ROS 2 robot (rmw_zenoh wire format, no ROS install)"),
    "reset": ("services.stop_arbiter.reset:main", "request a manual reset of a stopped robot"),
    "instrument": ("deploy.instrument.cli:main", "find where to mount the PLCs of a layout"),
    "instrument-cell": ("deploy.instrument.cellplace:main", "place N PLCs per workstation of a cell by the protective boundary they see"),
    "up": ("deploy.stack:up_main", "start a stack's services on this host"),
    "down": ("deploy.stack:down_main", "stop the services started by 'plcsafe up'"),
    "ps": ("deploy.stack:ps_main", "list the services started by 'plcsafe up'"),
    "logs": ("deploy.stack:logs_main", "print a service's log"),
    "deploy": ("deploy.systemd:main", "render deployment files (systemd units)"),
    "certs": ("deploy.certs:main", "the cell CA, service certificates and the router's access control"),
    "demo": ("deploy.demo:main", "run the simulated testbed end to end and write a report"),
    "observe": ("deploy.observer_node:main", "watch a running cell and write a report on exit"),
    "check-config": ("common.config:check_main", "validate a cell configuration file"),
    "record": ("lab.record:record_main", "record a cell's traffic to MCAP (continuous, rotated, or per incident)"),
    "play": ("lab.record:play_main", "republish MCAP recordings at their recorded pace"),
    "keys": ("common.signing_cli:main", "make, rotate and revoke the cell's permit and operator signing keys"),
    "view": ("deploy.view.cli:main", "show a running cell in 3D with Rerun (live, or saved to an .rrd file)"),
    "lockstep": ("lab.lockstep:main", "run a scenario in closed loop in virtual time and write the demo's report"),
    "calibrate": ("deploy.calibrate.cli:main", "calibrate a PLC's pose with an AprilTag on a robot's flange"),
}

# plcsafe bench <name> -> (target, one-line help); every benchmark prints JSON with --json
BENCHES: dict[str, tuple[str, str]] = {
    "render": ("lab.bench.render:main", "simulated device frame rate"),
    "planner": ("lab.bench.planner:main", "safety-curtain planning latency"),
    "arbiter": ("lab.bench.arbiter:main", "detection -> permit withdrawal latency"),
    "recon": ("lab.bench.recon:main", "sweep merge and ICP registration"),
    "sim": ("lab.bench.sim:main", "what the simulated cell costs per step"),
    "decode": ("lab.bench.decode:main", "decoding one Detection, fast path against generic"),
    "instrument": ("deploy.instrument.bench:main", "PLC placement search"),
    "latency": ("deploy.experiments:latency_main", "the paper's latency table, in simulation"),
    "accuracy": ("deploy.experiments:accuracy_main", "the paper's detection table, in simulation"),
    "tls": ("lab.tls_bench:main", "permit latency over plain TCP vs mTLS + access control"),
    "record": ("lab.record_bench:main", "safety-path latency at demo traffic with and without the recorder"),
    "signing": ("lab.bench.signing:main", "sign and verify cost per permit (Ed25519)"),
    "coverage": ("lab.coverage:main", "approaches from every side in closed loop: in time, late, missed"),
    "congestion": ("lab.bench.congestion:main", "safety latency beside a slow subscriber on a state key"),
    "faults": ("lab.faults.bench:main", "faults injected into the running cell: time to rest, recovery, incidents"),
    "calibrate": ("lab.bench.calibrate:main", "eye-on-base calibration error against the simulator's truth"),
}


def _usage() -> str:
    width = max(len(n) for n in [*COMMANDS, *BENCHES]) + 2
    lines = ["usage: plcsafe <command> [args...]", "", "commands:"]
    lines += [f"  {n:<{width}}{h}" for n, (_, h) in COMMANDS.items()]
    lines += [f"  {'bench':<{width}}run a benchmark: plcsafe bench <name> [--json]", "", "benchmarks:"]
    lines += [f"  {n:<{width}}{h}" for n, (_, h) in BENCHES.items()]
    return "\n".join(lines)


def _run(target: str, argv: list[str]) -> int:
    module_name, func_name = target.split(":")
    module = importlib.import_module(module_name)
    result = getattr(module, func_name)(argv)
    return int(result or 0)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``plcsafe <command> ...``; returns the process exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            print(_usage())
            return 0 if rest else 2
        if rest[0] not in BENCHES:
            print(f"plcsafe bench: unknown benchmark {rest[0]!r}; one of: {', '.join(BENCHES)}", file=sys.stderr)
            return 2
        return _run(BENCHES[rest[0]][0], rest[1:])
    if name not in COMMANDS:
        print(f"plcsafe: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return _run(COMMANDS[name][0], rest)


if __name__ == "__main__":
    sys.exit(main())
