"""``plcsafe bench planner``: safety-curtain planning latency, against the naive reference.

Plans the curtain of one sensor of the testbed (2 robots, 512 columns) for many random joint
states (positions uniform within the limits, velocities up to ``--speed-fraction`` of the limits,
default a quarter, stamps up to 25 ms old) and times the whole pipeline: input checks, prediction, forward kinematics,
projection, hulls, margins, ray casts, fallback and the galvo stage. The naive reference
(lab/bench/naive_planner.py: per-ray, per-edge Python, like the paper's planner; the core runs compiled kernels, kernels.py) runs on the first ``--naive-n``
states right after the core on each (so both see the same machine load), and its ranges and
owners are checked against the core's; the ray-cast step alone is also timed both ways.
``cpu_*`` figures are thread CPU time, which leaves out time the process was preempted on a
busy machine.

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

from lab.probe import probe_record


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench planner", description="safety-curtain planning latency")
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--sensor", default="plc-blue")
    ap.add_argument("--n", type=int, default=3000, help="random joint states to plan for")
    ap.add_argument("--naive-n", type=int, default=40, help="states the naive reference plans for")
    ap.add_argument("--fallback", choices=("off", "fixed", "floor"), default="floor")
    ap.add_argument("--speed-fraction", type=float, default=0.25, help="joint velocities uniform within ± this fraction of their limits (0 = robots at rest)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N", help="time under SCHED_FIFO priority N, as a deployed planner would run (0 = normal scheduling)")
    ap.add_argument("--pace-ms", type=float, default=None, help="sleep this long after each plan (default: 1 ms under --realtime-priority, so the kernel's real-time throttling never engages, else 0)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    from common.config import load_cell
    from services.curtain_planner.core import CurtainPlanner, JointSample
    from services.curtain_planner.kernels import cast_hulls
    from lab.bench.naive_planner import naive_plan, plan_ranges

    realtime = 0
    if args.realtime_priority:
        from common.realtime import set_realtime

        problem = set_realtime(args.realtime_priority)
        if problem:
            print(f"warning: {problem}", file=sys.stderr)
        else:
            realtime = args.realtime_priority
    cell = load_cell(args.cell)
    planner = CurtainPlanner.from_cell(cell, args.sensor, fallback=args.fallback)
    rng = np.random.default_rng(args.seed)
    now_ns = time.time_ns()

    def random_joints() -> dict[str, JointSample]:
        out = {}
        for robot in planner.robots:
            m = robot.model
            q = rng.uniform(m.lower_rad, m.upper_rad)
            qdot = rng.uniform(-args.speed_fraction, args.speed_fraction, len(q)) * np.where(np.isfinite(m.velocity_limit_rad_s), m.velocity_limit_rad_s, 1.0)
            out[robot.robot_id] = JointSample(m.joint_names, q, qdot, now_ns - int(rng.uniform(0, 0.025) * 1e9))
        return out

    states = [random_joints() for _ in range(args.n)]
    for joints in states[:50]:  # warm caches and allocators
        planner.plan(joints, now_ns)
    times_ns = np.empty(args.n)
    cpu_ns = np.empty(args.n)
    margins, feasible, flagged = [], 0, 0
    naive_ns, naive_cast_ns, cast_ns, paired = [], [], [], []
    max_diff = 0.0
    owners_agree = True
    dirs = planner.sensor.column_dirs_xz
    angles = np.arctan2(dirs[:, 0], dirs[:, 1])
    dirs_list = dirs.tolist()
    fallback_list = planner.fallback_ranges_m.tolist()
    pace_s = (args.pace_ms if args.pace_ms is not None else (1.0 if realtime else 0.0)) / 1000.0
    for k, joints in enumerate(states):
        if pace_s:
            time.sleep(pace_s)
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        plan = planner.plan(joints, now_ns)
        times_ns[k] = time.perf_counter_ns() - t0
        cpu_ns[k] = time.thread_time_ns() - c0
        margins.append(plan.margin_m)
        feasible += plan.feasible
        flagged += bool(plan.flagged)
        if k >= args.naive_n or plan.flagged:  # the naive path assumes valid, guardable inputs
            continue
        # the naive pipeline on the same state, right after the core's (same machine load)
        t0 = time.perf_counter_ns()
        ranges, owners, _ = naive_plan(planner, joints, now_ns, plan.target_capture_ns)
        naive_ns.append(time.perf_counter_ns() - t0)
        paired.append(naive_ns[-1] / times_ns[k])
        ranges = np.array(ranges)
        if not np.array_equal(np.isfinite(ranges), np.isfinite(plan.raw_ranges_m)):
            max_diff = math.inf
        else:
            both = np.isfinite(ranges)
            if both.any():
                max_diff = max(max_diff, float(np.max(np.abs(ranges[both] - plan.raw_ranges_m[both]))))
        owners_agree &= bool(np.array_equal(np.array(owners), plan.owners))
        # the ray-cast step alone, both ways, on the same hulls and margins
        hulls = [h for h in plan.hulls_xz]
        margin_list = [m.total_m for m in plan.margins]
        packed = np.zeros((len(hulls), max(len(h) for h in hulls), 2))
        for i, h in enumerate(hulls):
            packed[i, : len(h)] = h
        counts = np.array([len(h) for h in hulls], dtype=np.int64)
        margin_arr = np.array(margin_list)
        entry = np.empty((len(hulls), len(dirs)))
        t0 = time.perf_counter_ns()
        cast_hulls(dirs, angles, packed, counts, margin_arr, entry)
        cast_ns.append(time.perf_counter_ns() - t0)
        py_hulls = [[(float(x), float(z)) for x, z in h.tolist()] for h in hulls]  # plain floats, as naive_plan has
        t0 = time.perf_counter_ns()
        plan_ranges(dirs_list, py_hulls, margin_list, fallback_list, planner.sensor.max_range_m)
        naive_cast_ns.append(time.perf_counter_ns() - t0)

    p50 = float(np.percentile(times_ns, 50)) / 1e6
    p99 = float(np.percentile(times_ns, 99)) / 1e6
    naive_p50 = float(np.percentile(naive_ns, 50)) / 1e6 if len(naive_ns) else math.nan
    cast_p50 = float(np.percentile(cast_ns, 50)) / 1e6 if cast_ns else math.nan
    naive_cast_p50 = float(np.percentile(naive_cast_ns, 50)) / 1e6 if naive_cast_ns else math.nan
    result = {
        "p50_ms": round(p50, 4),
        "p99_ms": round(p99, 4),
        "naive_p50_ms": round(naive_p50, 3),
        "speedup": round(naive_p50 / p50, 1),
        "columns": planner.sensor.width,
        "robots": len(planner.robots),
        "max_ms": round(float(times_ns.max()) / 1e6, 3),
        "cpu_p50_ms": round(float(np.percentile(cpu_ns, 50)) / 1e6, 4),
        "cpu_p99_ms": round(float(np.percentile(cpu_ns, 99)) / 1e6, 4),
        "speedup_paired_p50": round(float(np.median(paired)), 1) if paired else math.nan,
        "raycast_p50_ms": round(cast_p50, 4),
        "naive_raycast_p50_ms": round(naive_cast_p50, 3),
        "raycast_speedup": round(naive_cast_p50 / cast_p50, 1),
        "n": args.n,
        "naive_n": len(naive_ns),
        "naive_max_abs_diff_m": max_diff,
        "naive_owners_agree": owners_agree,
        "margin_m_p50": round(float(np.median(margins)), 4),
        "feasible_fraction": round(feasible / args.n, 4),
        "flagged_fraction": round(flagged / args.n, 4),
        "fallback": args.fallback,
        "speed_fraction": args.speed_fraction,
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "sched_fifo_priority": realtime,
        "pace_ms": pace_s * 1000.0,
    }
    result["probe"] = probe_record()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"  machine-speed probe: {result['probe']['loop_3m_s']} s for the 3 M-iteration loop")
        print(f"curtain planning, {result['robots']} robots x {result['columns']} columns, {args.n} random joint states")
        print(f"  core : p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {result['max_ms']:.3f} ms")
        print(f"  core CPU time: p50 {result['cpu_p50_ms']:.3f} ms  p99 {result['cpu_p99_ms']:.3f} ms (excludes time preempted)")
        print(f"  naive: p50 {naive_p50:.2f} ms  -> speedup {result['speedup']}x, paired {result['speedup_paired_p50']}x  (agree to {max_diff:.2e} m, owners {'agree' if owners_agree else 'DIFFER'})")
        print(f"  ray cast alone: {cast_p50:.3f} ms vs naive {naive_cast_p50:.2f} ms -> {result['raycast_speedup']}x")
        print(f"  margin p50 {result['margin_m_p50']:.3f} m, feasible {result['feasible_fraction']:.1%}, flagged {result['flagged_fraction']:.1%}, load {result['loadavg_1min']}")
    return 0 if (max_diff <= 1e-6 and owners_agree) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
