"""``plcsafe bench planner``: safety-curtain planning latency, against the naive reference.

Plans the curtain of one sensor of the testbed (2 robots, 512 columns) for many random joint
states (positions uniform within the limits, velocities up to a quarter of the limits, stamps
up to 25 ms old) and times the whole pipeline: input checks, prediction, forward kinematics,
projection, hulls, margins, ray casts, fallback and the galvo stage. The naive reference
(naive.py: per-ray, per-edge Python, like the paper's planner) runs on a subset of the same
states in the same process, and its ranges are checked against the core's.

Prints a summary, or with ``--json`` one JSON object whose required keys are
``p50_ms, p99_ms, naive_p50_ms, speedup, columns, robots`` (tooling reads those names).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench planner", description="safety-curtain planning latency")
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--sensor", default="plc-blue")
    ap.add_argument("--n", type=int, default=3000, help="random joint states to plan for")
    ap.add_argument("--naive-n", type=int, default=40, help="states the naive reference plans for")
    ap.add_argument("--fallback", choices=("off", "fixed", "floor"), default="floor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    from common.config import load_cell
    from services.curtain_planner.core import CurtainPlanner, JointSample
    from services.curtain_planner.naive import naive_plan

    cell = load_cell(args.cell)
    planner = CurtainPlanner.from_cell(cell, args.sensor, fallback=args.fallback)
    rng = np.random.default_rng(args.seed)
    now_ns = time.time_ns()

    def random_joints() -> dict[str, JointSample]:
        out = {}
        for robot in planner.robots:
            m = robot.model
            q = rng.uniform(m.lower_rad, m.upper_rad)
            qdot = rng.uniform(-0.25, 0.25, len(q)) * np.where(np.isfinite(m.velocity_limit_rad_s), m.velocity_limit_rad_s, 1.0)
            out[robot.robot_id] = JointSample(m.joint_names, q, qdot, now_ns - int(rng.uniform(0, 0.025) * 1e9))
        return out

    states = [random_joints() for _ in range(args.n)]
    for joints in states[:50]:  # warm caches and allocators
        planner.plan(joints, now_ns)
    times_ns = np.empty(args.n)
    margins, feasible, flagged = [], 0, 0
    plans = []
    for k, joints in enumerate(states):
        t0 = time.perf_counter_ns()
        plan = planner.plan(joints, now_ns)
        times_ns[k] = time.perf_counter_ns() - t0
        margins.append(plan.margin_m)
        feasible += plan.feasible
        flagged += bool(plan.flagged)
        if k < args.naive_n:
            plans.append(plan)

    naive_ns = np.empty(len(plans))
    max_diff = 0.0
    owners_agree = True
    for k, plan in enumerate(plans):
        joints = states[k]
        t0 = time.perf_counter_ns()
        ranges, owners, _ = naive_plan(planner, joints, now_ns, plan.target_capture_ns)
        naive_ns[k] = time.perf_counter_ns() - t0
        if plan.flagged:  # the naive path assumes valid inputs; compare only what both planned
            continue
        ranges = np.array(ranges)
        both = np.isfinite(ranges) & np.isfinite(plan.raw_ranges_m)
        if not np.array_equal(np.isfinite(ranges), np.isfinite(plan.raw_ranges_m)):
            max_diff = math.inf
        elif both.any():
            max_diff = max(max_diff, float(np.max(np.abs(ranges[both] - plan.raw_ranges_m[both]))))
        owners_agree &= bool(np.array_equal(np.array(owners), plan.owners))

    p50 = float(np.percentile(times_ns, 50)) / 1e6
    p99 = float(np.percentile(times_ns, 99)) / 1e6
    naive_p50 = float(np.percentile(naive_ns, 50)) / 1e6 if len(naive_ns) else math.nan
    result = {
        "p50_ms": round(p50, 4),
        "p99_ms": round(p99, 4),
        "naive_p50_ms": round(naive_p50, 3),
        "speedup": round(naive_p50 / p50, 1),
        "columns": planner.sensor.width,
        "robots": len(planner.robots),
        "max_ms": round(float(times_ns.max()) / 1e6, 3),
        "n": args.n,
        "naive_n": len(plans),
        "naive_max_abs_diff_m": max_diff,
        "naive_owners_agree": owners_agree,
        "margin_m_p50": round(float(np.median(margins)), 4),
        "feasible_fraction": round(feasible / args.n, 4),
        "flagged_fraction": round(flagged / args.n, 4),
        "fallback": args.fallback,
        "loadavg_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"curtain planning, {result['robots']} robots x {result['columns']} columns, {args.n} random joint states")
        print(f"  core : p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {result['max_ms']:.3f} ms")
        print(f"  naive: p50 {naive_p50:.2f} ms  -> speedup {result['speedup']}x  (agree to {max_diff:.2e} m, owners {'agree' if owners_agree else 'DIFFER'})")
        print(f"  margin p50 {result['margin_m_p50']:.3f} m, feasible {result['feasible_fraction']:.1%}, flagged {result['flagged_fraction']:.1%}, load {result['loadavg_1min']}")
    return 0 if (max_diff <= 1e-6 and owners_agree) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
