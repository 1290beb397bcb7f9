"""``plcsafe router``: a Zenoh router in Python (zenohd is not installable from our registries;
a Python session in router mode is a full router).

Prints one readiness line (``router listening on ...``) once the session is open and runs
until SIGINT/SIGTERM, then closes the session within a second. With ``--tls DIR`` (a router
identity from ``plcsafe certs``) it accepts only TLS links from certificates of the cell CA and
enforces the cell's access control; without, it warns that anyone may publish anything.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import replace

import zenoh

from common.bus import Shutdown, ZenohOptions, add_zenoh_args, zenoh_config
from common.realtime import add_realtime_arg, apply_realtime
from common.tls import INSECURE_WARNING


# A subscriber that cannot keep up (a monitoring tool taking 20 ms a message) on the state keys:
# with Zenoh's BLOCK the router waited on it and the safety traffic of every other client with
# it (plcsafe bench faults: every robot of the cell stopped, safety-path p99 14x). State
# messages are sent again at their rate (status 10 Hz, health 1 Hz, world 100 Hz), so the router
# drops them for a subscriber whose queue is full instead (docs/reliability.md). Key
# expressions without the cell prefix: a router serves any cell. Overridable with --cfg qos/network:...
STATE_KEYS_EGRESS = ["**/sim/world", "**/sim/intrusion", "**/arbiter/state", "**/robot/*/status", "**/sensor/*/health", "**/sensor/*/pose"]
ROUTER_DEFAULTS: dict[str, str] = {
    "qos/network": json.dumps([{"id": "state keys: drop for a subscriber that cannot keep up", "messages": ["put"],
                                "flows": ["egress"], "key_exprs": STATE_KEYS_EGRESS, "overwrite": {"congestion_control": "drop"}}]),
}

# zenoh 1.10 sets SO_LINGER (on, 10 s: a compile-time constant, no config key) on every TCP and
# TLS link, and a link whose lease expired is dropped -- close(2) -- inside its receive task, on a
# worker thread of zenoh's RX runtime, which also runs every link's receive task and with it the
# routing. Closing the link of an unreachable peer with bytes still unsent blocks that thread
# until they are acknowledged or 10 s pass. The RX runtime has 2 workers by default: a sensor
# host cut off (its planner's and driver's sessions expire together) blocked both, and the router
# forwarded nothing to anyone until the host came back, up to 10 s (docs/reliability.md).
# A cut-off sensor host blocked 4 workers (its planner and driver have two sessions each). With
# ROUTER_RX_WORKERS workers the router keeps forwarding while up to 3 hosts are cut off at once
# (12 blocked; the testbed has 2).
# A ZENOH_RUNTIME already in the environment is kept (zenoh's own variable).
ROUTER_RX_WORKERS = 16
ROUTER_RUNTIME = f"(rx: (worker_threads: {ROUTER_RX_WORKERS}))"


def main(argv: list[str]) -> int:
    """Run a router until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="plcsafe router", description="Run a Zenoh router (a Python session in router mode).")
    add_zenoh_args(ap)
    ap.add_argument("--log-level", default="INFO")
    add_realtime_arg(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s router: %(message)s")
    opts = ZenohOptions.from_args(args)
    if opts.mode not in (None, "router"):
        ap.error(f"--mode {opts.mode}: a router runs in mode router")
    listen = opts.listen or (f"{'tls' if opts.tls_dir else 'tcp'}/127.0.0.1:7447",)
    opts = replace(opts, mode="router", listen=listen)
    apply_realtime(args.realtime_priority, "router")
    # read by zenoh when it builds its runtimes, at the first session: before zenoh.open
    runtime = os.environ.setdefault("ZENOH_RUNTIME", ROUTER_RUNTIME)
    if runtime != ROUTER_RUNTIME:
        logging.getLogger("router").warning("ZENOH_RUNTIME=%s from the environment, instead of %s", runtime, ROUTER_RUNTIME)
    shutdown = Shutdown()
    try:
        conf = zenoh_config(opts)
    except ValueError as exc:
        print(f"plcsafe router: {exc}", file=sys.stderr)
        return 2
    overridden = {item.partition(":")[0] for item in opts.cfg}
    for key, value in ROUTER_DEFAULTS.items():
        if key not in overridden:
            conf.insert_json5(key, value)
    if not opts.tls_dir:
        logging.getLogger("router").warning(INSECURE_WARNING)
    with zenoh.open(conf) as session:
        print(f"router listening on {', '.join(listen)} (zid {session.zid()})", flush=True)
        while not shutdown.wait(0.2):
            pass
    return 0
