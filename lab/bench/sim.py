"""``plcsafe bench sim [--json]``: what the simulated cell costs per step.

Runs the core in simulated time (no network) over a scenario with the robots permitted,
and reports per-step costs (median and p99, microseconds): ``step`` (robots, actors,
intrusion checks), ``world`` (building and encoding one WorldState), ``joints`` (building and
encoding every robot's JointState); the encoded WorldState size; how many times faster than
real time a node doing all of it at the default rates could run; and the stop timing the
controllers produce (permit lapse -> at rest, simulated ms).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from common.config import load_cell
from common.messages import encode
from common.signing import SigningKey, sign_permit
from services.testbed_sim.core import SimCore
from services.testbed_sim.scenario import load_scenario
from lab.probe import probe_record

_MS = 1_000_000


def measure(cell_name: str, scenario_name: str, seconds: float, step_ms: float) -> dict:
    cell = load_cell(cell_name)
    sc = load_scenario(scenario_name)
    key = SigningKey.generate()
    core = SimCore(cell, sc, trusted=key.keyring())
    step_ns = int(step_ms * _MS)
    step_us, world_us, joints_us, world_bytes = [], [], [], []
    t = 0
    while t < seconds * 1e9:
        t += step_ns
        for rid in core.robot_ids:
            core.on_permit(rid, sign_permit(key, cell.name, stamp_ns=t, seq=t, robot=rid, allowed=True, reason="", valid_until_ns=t + 60 * _MS), t)
        a = time.perf_counter()
        core.step(t)
        b = time.perf_counter()
        payload = encode(core.world_state(0))
        c = time.perf_counter()
        for rid in core.robot_ids:
            encode(core.joint_state(rid, 0))
        d = time.perf_counter()
        step_us.append((b - a) * 1e6)
        world_us.append((c - b) * 1e6)
        joints_us.append((d - c) * 1e6)
        world_bytes.append(len(payload))
    # A node at 100 Hz world, 40 Hz joints: per simulated second of work.
    per_s = 100 * (np.median(step_us) + np.median(world_us)) + 40 * np.median(joints_us)
    # Stop timing: stop the permits, find the instant each robot is at rest.
    lapse = {rid: rc.expiry_ns for rid, rc in core.robots.items()}
    while any(rc.mode != "stopped" for rc in core.robots.values()):
        core.advance(0.001)
    stop_ms = [(core.robots[rid].changes[-1].t_ns - lapse[rid]) / _MS for rid in core.robot_ids]

    def stats(xs: list[float]) -> dict:
        return {"median": round(float(np.median(xs)), 1), "p99": round(float(np.percentile(xs, 99)), 1)}

    return {
        "cell": cell.name,
        "scenario": sc.name,
        "simulated_s": seconds,
        "step_ms": step_ms,
        "robots": len(core.robots),
        "actors": len(sc.actors),
        "step_us": stats(step_us),
        "world_build_encode_us": stats(world_us),
        "joints_build_encode_us": stats(joints_us),
        "world_bytes": {"median": int(np.median(world_bytes)), "max": int(max(world_bytes))},
        "realtime_factor_at_default_rates": round(1e6 / per_s, 1),
        "permit_lapse_to_rest_ms": {"min": round(min(stop_ms), 3), "max": round(max(stop_ms), 3)},
        "intrusion_events": len(core.intrusions),
    }


def main(argv: list[str]) -> int:
    """Parse the command line, measure, print."""
    ap = argparse.ArgumentParser(prog="plcsafe bench sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--seconds", type=float, default=24.0, help="simulated seconds to run (default: 24)")
    ap.add_argument("--step-ms", type=float, default=10.0, help="simulated step (default: 10 ms, the world rate)")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args(argv)
    result = measure(args.cell, args.scenario, args.seconds, args.step_ms)
    result["probe"] = probe_record()
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
