"""The paper's experiments, reproduced in simulation with the whole system running as processes.

``plcsafe bench latency``: repeated intrusions of a hand into a robot's curtain — with fixed
planar curtains, with dynamic safety curtains and the configured debounce, and with dynamic
curtains in strict mode — timed from the instant of intrusion (simulator ground truth) to the
first hit frame (detected), the permit withdrawal (STOP issued) and the robot at rest (stopped).

``plcsafe bench accuracy``: 20 trials each of a person walking in and a cap, a paper ball and
a LEGO 4x2 brick thrown across the curtains; an object counts as detected when any safety frame
has hits on it (attributed with ground truth). ``--replay`` runs the same scenarios in one
process instead (``deploy/replay.py``) and says why each miss was missed.

Each run starts only the services it needs (router, simulator, arbiter, the planner and driver
of the sensor concerned) under the stack supervisor, so that the frame rate is what one sensor
achieves on this machine. Figures come from the run; the paper's are printed beside them.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import free_loopback_port, loopback
from common.config import load_cell
from deploy.demo import ONE_MACHINE_SAFETY, REPO, SCENARIOS, Run, demo_stack_text, derive_cell, realtime_cpus
from deploy.observe import Observer, scenario_actor_kinds
from deploy.report import PAPER_DETECTION, PAPER_LATENCY_MS, curtain_rates, curtain_trials, detections_per_actor, ground_truth, latency_from_curtain, latency_table, match_trials, missed_intrusions, stop_after_frame, stops_summary
from lab.probe import probe_record

TESTBED = REPO / "deploy" / "cells" / "testbed.toml"


def reach_scenario(n: int, seed: int, *, robot: str = "gp4-a1", target_xy: tuple[float, float] = (2.6, 2.95),
                   period_s: float = 3.5, from_azimuth_deg: float = -90.0, dist_m: tuple[float, float] = (1.0, 1.25)) -> str:
    """A scenario of n hand reaches towards a robot from random directions around
    from_azimuth_deg (world, from +x; -90 = the table's open long side), starting dist_m away,
    one every period_s (long enough to stop, retract, clear and resume)."""
    rng = np.random.default_rng(seed)
    lines = [f'name = "reach-trials-{robot}-seed{seed}"', f"seed = {seed}", f"duration_s = {n * period_s + 2.0:.1f}", ""]
    for i in range(n):
        az = math.radians(from_azimuth_deg + rng.uniform(-35, 35))
        dist = rng.uniform(*dist_m)
        x, y = target_xy[0] + dist * math.cos(az), target_xy[1] + dist * math.sin(az)
        z = rng.uniform(1.05, 1.35)
        lines += ["[[actors]]", f'id = "hand-{i:02d}"', 'kind = "reach"', f"start_s = {1.0 + i * period_s:.2f}",
                  f'robot = "{robot}"', f"from_m = [{x:.3f}, {y:.3f}, {z:.3f}]", f"speed_mps = {rng.uniform(0.6, 1.0):.3f}",
                  "stop_short_m = 0.15", "hold_s = 0.6", ""]
    return "\n".join(lines)


def _lockstep_observe(cell_path: Path, run_dir: Path, scenario_text: str, mode: str, *, decimate: int) -> Observer:
    """The live bench's run, in lockstep instead: the simulator's, every planner's, driver's
    and the arbiter's cores stepping in virtual time with the modelled delays (lab.lockstep);
    plc-blue images planar curtains when asked, as its planner's ``--planar`` does live."""
    from lab.lockstep import run_observed

    scenario = run_dir / "scenario.toml"
    scenario.write_text(scenario_text)
    obs, _, _ = run_observed(load_cell(cell_path), str(scenario), decimate=decimate, planar=["plc-blue"] if mode == "planar" else [],
                             mode_names={"plc-blue": mode})
    return obs


def _observe(run: Run, cell, port: int, duration_s: float, modes: dict[str, str], kinds: dict[str, str], quiet: bool) -> Observer:
    run.wait_ready()
    with Observer(cell, loopback(port, tls_dir=run.observer_tls), sensor_modes=modes, actor_kinds=kinds) as obs:
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            obs.pump(0.1)
        behind_s = obs.catch_up(time.time_ns())
    if not quiet:
        print(f"  observed {duration_s:.0f} s (the observer caught up {behind_s:.1f} s later)" if behind_s is not None
              else f"  observed {duration_s:.0f} s; the observer did not catch up with the world snapshots", file=sys.stderr)
    return obs


def run_scenario(*, cell_path: Path, sensor: str, scenario_text: str, run_dir: Path, mode: str,
                 planner_args: list[str], decimate: int, quiet: bool) -> Observer:
    """One supervised run with the services of one sensor; returns the observer's recording."""
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario = run_dir / "scenario.toml"
    scenario.write_text(scenario_text)
    duration_s = float(re.search(r"(?m)^duration_s = ([0-9.]+)", scenario_text).group(1))
    cell = load_cell(cell_path)
    port = free_loopback_port()
    text = demo_stack_text(
        cell=str(cell_path), router=f"tcp/127.0.0.1:{port}", scenario=str(scenario), sim_args=["--duration-s", f"{duration_s + 60:.0f}"],
        planner_args={sensor: planner_args}, driver_args={sensor: (["--decimate", str(decimate)] if decimate > 1 else [])},
        arbiter_args=["--incident-log", str(run_dir / "incidents.jsonl")], sensors=[sensor], with_reconstructor=False,
        tls_dir=str(run_dir / "pki"), rt_cpus=realtime_cpus())  # measured as deployed: mTLS and the access control
    run = Run(text, run_dir, port)
    run.start()
    try:
        return _observe(run, cell, port, duration_s + 1.0, {sensor: mode}, scenario_actor_kinds(str(scenario)), quiet)
    finally:
        run.stop()


def latency_main(argv: list[str]) -> int:
    """``plcsafe bench latency``: intrusion -> detected -> STOP issued -> stopped, three ways."""
    ap = argparse.ArgumentParser(prog="plcsafe bench latency", description=latency_main.__doc__)
    ap.add_argument("--trials", type=int, default=12, help="intrusions per mode (default: 12)")
    ap.add_argument("--modes", default="planar,dynamic,dynamic_strict")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--decimate", type=int, default=2, help="simulated image decimation (default 2, as the demo)")
    ap.add_argument("--out", default="runs/bench-latency")
    ap.add_argument("--lockstep", action="store_true",
                    help="run each mode's scenario in closed loop in virtual time (lab.lockstep, the modelled delays) instead of live: "
                         "figures of the geometry, the schedule and the debounce, independent of this machine's load")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out_root = (Path(args.out) / time.strftime("%Y%m%d-%H%M%S")).resolve()
    probe = probe_record()
    result: dict[str, Any] = {}
    for mode in args.modes.split(","):
        run_dir = out_root / mode
        run_dir.mkdir(parents=True, exist_ok=True)
        cell_path = derive_cell(TESTBED, run_dir, **ONE_MACHINE_SAFETY, strict=(mode == "dynamic_strict"))
        if not args.json:
            print(f"{mode}: {args.trials} reaches into gp4-a1 ...", file=sys.stderr)
        # Both come from the table's open long side, which the sensor faces (it hangs over that
        # side). A fixed plane in front of the robots (as the sensor sees them) only catches
        # what comes through it: for planar curtains the hand starts further out, in front of
        # the plane, from around the sensor's own direction (-116 deg from gp4-a1).
        scenario = (reach_scenario(args.trials, args.seed, from_azimuth_deg=-110.0, dist_m=(1.7, 1.9), period_s=4.5)
                    if mode == "planar" else reach_scenario(args.trials, args.seed))
        if args.lockstep:
            obs = _lockstep_observe(cell_path, run_dir, scenario, mode, decimate=args.decimate)
        else:
            obs = run_scenario(cell_path=cell_path, sensor="plc-blue", scenario_text=scenario,
                               run_dir=run_dir, mode=mode, planner_args=["--planar"] if mode == "planar" else [],
                               decimate=args.decimate, quiet=args.json)
        trials, unmatched = match_trials(obs.rec)
        hz = curtain_rates(obs.rec).get("plc-blue", {}).get("safety_frames_hz")
        table = latency_table(trials, mode, hz)
        # median_ms / p95_ms: from the instant below (kept under their old names, see the docs)
        table["timed_from"] = "plane_reached" if mode == "planar" else "zone_entry"
        table["from_curtain"] = latency_from_curtain(obs.rec, trials, mode)
        table["intrusions"] = sum(e.mode == mode for e in ground_truth(obs.rec))
        table["unmatched"] = len(unmatched)
        missed = missed_intrusions(obs.rec, unmatched)
        table["missed"] = len(missed)  # into a running robot, and no stop followed: a safety failure
        table["missed_actors"] = [e.actor for e in missed]
        from_curtain = {r["incident_id"]: r for r in curtain_trials(obs.rec, trials)}
        table["per_trial"] = [{"actor": t.actor, "detected_ms": t.detected_ms, "stop_issued_ms": t.stop_issued_ms, "stopped_ms": t.stopped_ms,
                               "from_curtain": {"entry_of": from_curtain[t.incident_id]["entry_of"],
                                                **{k: from_curtain[t.incident_id][f"{k}_ms"] for k in ("first_hit", "detected", "stop_issued", "stopped")}}}
                              for t in trials if t.mode == mode]
        table["stops_by_cause"] = stops_summary(obs.rec, trials)["by_cause"]
        table["stop_after_frame_ms"] = stop_after_frame(obs.rec)
        result[mode] = table
    machine = {"probe": probe, "probe_after": probe_record()}  # the machine's speed beside the figures
    if args.lockstep:
        from lab.lockstep import Delays

        machine["lockstep"] = {"delays_ms": Delays().describe(), "note": "virtual time: the figures do not depend on the probe"}
    if args.json:
        print(json.dumps({**result, **machine}))
    else:
        print(json.dumps({**result, **machine}, indent=2))
        for mode, r in result.items():
            paper = PAPER_LATENCY_MS.get("planar" if mode == "planar" else "dynamic")
            fc = r["from_curtain"]
            print(f"{mode:15s} n={fc['trials']:2d} {r['curtain_hz'] or 0:5.1f} Hz  median ms from the curtain: " +
                  "  ".join(f"{k} {_f(fc['median_ms'][k])}" + (f" (paper {paper[k]})" if k in paper else "") for k in fc["median_ms"]))
            print(f"{'':15s} n={r['trials']:2d}           median ms from the {r['timed_from'].replace('_', ' ')}: " +
                  "  ".join(f"{k} {_f(v)}" for k, v in r["median_ms"].items()))
    return 0


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.0f}"


ACCURACY_SCENARIOS = {
    "human": ("walk-in.toml", "plc-blue"),
    "cap": ("throw-cap.toml", "plc-red"),
    "paper_ball": ("throw-paper-ball.toml", "plc-red"),
    "lego_4x2": ("throw-lego.toml", "plc-red"),
}


def _first_actors(text: str, n: int) -> str:
    """The scenario with only its first n actors (and its duration cut to match)."""
    head, *actors = text.split("[[actors]]")
    actors = actors[:n]
    starts = [float(m.group(1)) for a in actors if (m := re.search(r"(?m)^start_s = ([0-9.]+)", a))]
    duration = (max(starts) if starts else 0.0) + 4.0
    head = re.sub(r"(?m)^duration_s = [0-9.]+", f"duration_s = {duration:.1f}", head)
    return head + "".join("[[actors]]" + a for a in actors)


def accuracy_main(argv: list[str]) -> int:
    """``plcsafe bench accuracy``: detections over thrown objects and a person walking in."""
    ap = argparse.ArgumentParser(prog="plcsafe bench accuracy", description=accuracy_main.__doc__)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--objects", default=",".join(ACCURACY_SCENARIOS))
    # Full resolution by default: only one sensor's services run, and at decimation 2 (the demo's)
    # the pixel pitch at 3-4 m (~1.6 cm) exceeds a LEGO brick's 1.15 cm height (docs/experiments.md).
    ap.add_argument("--decimate", type=int, default=1, help="simulated image decimation (default 1: full resolution)")
    ap.add_argument("--out", default="runs/bench-accuracy")
    ap.add_argument("--replay", action="store_true",
                    help="replay in one process, every slot of the schedule kept, and say why each miss was missed (deploy/replay.py)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out_root = (Path(args.out) / time.strftime("%Y%m%d-%H%M%S")).resolve()
    probe = probe_record()
    result: dict[str, Any] = {}
    for kind in args.objects.split(","):
        fname, sensor = ACCURACY_SCENARIOS[kind]
        text = _first_actors((SCENARIOS / fname).read_text(), args.trials)
        if not args.json:
            print(f"{kind}: {args.trials} trials ({fname}, {sensor}{', replay' if args.replay else ''}) ...", file=sys.stderr)
        if args.replay:
            from deploy.replay import replay, replay_result

            result[kind] = replay_result(replay(TESTBED, text, sensor, decimate=args.decimate), kind)
            continue
        obs = run_scenario(cell_path=derive_cell(TESTBED, out_root / kind, **ONE_MACHINE_SAFETY), sensor=sensor, scenario_text=text, run_dir=out_root / kind, mode="dynamic",
                           planner_args=[], decimate=args.decimate, quiet=args.json)
        per = detections_per_actor(obs.rec)
        actors = [a for a, d in per.items() if d["kind"] == kind]
        rate = curtain_rates(obs.rec).get(sensor, {}).get("safety_frames_hz")
        result[kind] = {"detected": sum(per[a]["detected"] for a in actors), "trials": len(actors),
                        "safety_frames_hz": rate, "missed": [a for a in actors if not per[a]["detected"]]}
    machine = {"probe": probe, "probe_after": probe_record()}  # the machine's speed beside the figures
    if args.json:
        print(json.dumps({**result, **machine}))
    else:
        # per actor only in the JSON (--json): 20 entries per object
        print(json.dumps({**{k: {f: v for f, v in r.items() if f != "per_actor"} for k, r in result.items()}, **machine}, indent=2))
        for kind, r in result.items():
            p = PAPER_DETECTION[kind]
            why = "".join(f"\n    {a}: {w}" for a, w in r.get("why_missed", {}).items())
            print(f"{kind:11s} {r['detected']:2d}/{r['trials']:2d}   (paper {p[0]}/{p[1]}){why}")
    return 0
