"""``plcsafe bench coverage``: a Monte Carlo of approaches to every robot, in closed loop.

For every robot of the cell, ``--approaches`` seeded approaches from uniformly random azimuths
(three reaches to one walk-in, ``lab.approaches``) at the ISO 13855 speeds, plus ``--stress``
reaches at 2.0 m/s, each run in lockstep (``lab.lockstep``) and judged on the simulator's
ground truth: ``in_time``, ``late``, ``missed``, ``restarted`` (``lab.approaches``), and false
stops. The same approaches run against the paper's setup (``paper_config``: its downward-facing mounts over each workstation and a
fixed 0.30 m margin), in the same run. Prints the summary and writes a polar plot of in-time %
by azimuth per robot, and every approach's record (``approaches.jsonl``).

Only the sensors that guard the approached robot's workstation are simulated for an approach
(an intruder at one workstation cannot reach another's robots; those are left unguarded,
hence stopped); approaches are spread over ``--workers`` processes and come back in a fixed
order, so the result depends on the seed only.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Cell, load_cell
from lab.approaches import KINDS, Approach, make_approaches, run_approach
from lab.lockstep import Delays

SECTOR_DEG = 30
COUNTED = ("in_time", "late", "missed", "restarted")
PAPER_MARGIN_M = 0.30
# The paper's mounts (Ram et al., Section V-A; this cell's first version): 3.35 m above each
# workstation, looking straight down.
PAPER_MOUNTS = {"plc-blue": (2.9, 2.95, 3.35), "plc-red": (6.2, 2.95, 3.35)}


def paper_cell(cell: Cell) -> Cell:
    """The cell with the paper's setup: one sensor per guarded pair looking straight down over
    it (the testbed's own one where the cell has it, else the pair's first, over the pair's
    centre), one curtain for the pair (no interleaving), the fixed 0.30 m margin of the paper's
    code and its resume (no zone check), whatever the cell's own setup adds."""
    sensors, pairs = [], set()
    for s in sorted(cell.doc.sensors, key=lambda s: s.id not in PAPER_MOUNTS):
        if tuple(s.guards) in pairs:
            continue
        pairs.add(tuple(s.guards))
        robots = [cell.robot(r).base_xyz_m for r in s.guards]
        xyz = PAPER_MOUNTS.get(s.id) or (float(np.mean([p[0] for p in robots])), float(np.mean([p[1] for p in robots])), 3.35)
        sensors.append(s.model_copy(update=dict(xyz_m=xyz, rpy_deg=(180.0, 0.0, 0.0), sweep_min_m=2.0, sweep_max_m=3.5, interleave=False)))
    sensors.sort(key=lambda s: [c.id for c in cell.doc.sensors].index(s.id))
    safety = cell.doc.safety.model_copy(update=dict(margin_mode="fixed", fixed_margin_m=PAPER_MARGIN_M, zone_check_shells=0))
    return Cell(cell.path, cell.doc.model_copy(update=dict(sensors=sensors, safety=safety)))


def sensors_for(cell: Cell, robot: str) -> list[str]:
    """The sensors simulated for an approach to robot: those guarding its workstation's robots."""
    ws = cell.robot(robot).workstation
    mates = {r.id for r in cell.robots if (ws is not None and r.workstation == ws) or r.id == robot}
    return [s.id for s in cell.sensors if mates & set(s.guards)]


_CELLS: dict[tuple[str, str, str, bool], Cell] = {}  # per worker: (cell file, setup, robot, interleaved) -> the cell simulated


def _sub_cell(cell_path: str, variant: str, robot: str, interleave: bool = False) -> Cell:
    key = (cell_path, variant, robot, interleave)
    if key not in _CELLS:
        base = load_cell(cell_path)
        base = base.with_interleave() if interleave else base
        full = paper_cell(base) if variant == "paper_config" else base
        keep = set(sensors_for(base, robot))
        _CELLS[key] = Cell(full.path, full.doc.model_copy(update=dict(sensors=[s for s in full.doc.sensors if s.id in keep])))
    return _CELLS[key]


def _run_one(job: tuple[str, str, Approach, int, Delays, bool]) -> dict[str, Any]:
    variant, cell_path, approach, decimate, delays, interleave = job
    return {"variant": variant, **run_approach(_sub_cell(cell_path, variant, approach.robot, interleave), approach, delays=delays, decimate=decimate)}


def approaches_for(cell: Cell, count: int, stress: int, seed: int) -> list[Approach]:
    """Every robot's approaches: count // 4 walk-ins, the rest reaches, and stress reaches."""
    out = []
    for r in cell.robots:
        walks = count // 4
        out += make_approaches(cell, r.id, "reach", count - walks, seed)
        out += make_approaches(cell, r.id, "walk_in", walks, seed)
        out += make_approaches(cell, r.id, "stress", stress, seed)
    return out


# --------------------------------------------------------------------------- summary


def sector_of(azimuth_deg: float) -> str:
    lo = int(azimuth_deg // SECTOR_DEG) * SECTOR_DEG % 360
    return f"{lo}-{lo + SECTOR_DEG}"


def _pct(n: int, d: int) -> float | None:
    return round(100.0 * n / d, 2) if d else None


def tally(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and in-time % of a set of approach records."""
    counts = {k: sum(1 for r in records if r["outcome"] == k) for k in (*COUNTED, "no_intrusion", "not_running")}
    judged = sum(counts[k] for k in COUNTED)
    return {"approaches": judged, **{k: counts[k] for k in COUNTED}, "in_time_pct": _pct(counts["in_time"], judged),
            "false_stops": sum(len(r["false_stops"]) for r in records),
            "false_stops_outside_speed_margin": sum(1 for r in records for f in r["false_stops"] if not f["within_speed_margin"]),
            "rejected_draws": sum(r.get("rejected", 0) for r in records),  # reaches re-drawn at the same azimuth: not physical
            "excluded": {"no_intrusion": counts["no_intrusion"], "not_running": counts["not_running"]}}


def by_sector(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {}
    for lo in range(0, 360, SECTOR_DEG):
        key = f"{lo}-{lo + SECTOR_DEG}"
        t = tally([r for r in records if sector_of(r["azimuth_deg"]) == key])
        out[key] = {"in_time_pct": t["in_time_pct"], "approaches": t["approaches"], "missed": t["missed"], "late": t["late"], "restarted": t["restarted"], "rejected_draws": t["rejected_draws"]}
    return out


def summarise(records: list[dict[str, Any]], robots: list[str], sensors: list[str]) -> dict[str, Any]:
    """The bench's figures for one setup: the main set (reaches and walk-ins) overall, by robot
    and by 30 deg sector of azimuth, and the 2 m/s stress set apart."""
    main = [r for r in records if r["kind"] != "stress"]
    stress = [r for r in records if r["kind"] == "stress"]
    return {
        **tally(main),
        "by_robot": {rid: {**tally([r for r in main if r["robot"] == rid]), "by_sector": by_sector([r for r in main if r["robot"] == rid])} for rid in robots},
        "by_kind": {k: tally([r for r in main if r["kind"] == k]) for k in KINDS if k != "stress"},
        "by_sector": by_sector(main),
        "stress_2mps": {**tally(stress), "by_robot": {rid: tally([r for r in stress if r["robot"] == rid]) for rid in robots}},
        "sensors": sensors,
    }


def polar_plot(results: dict[str, dict[str, Any]], robots: list[str], path: Path, title: str, cell: Cell | None = None) -> None:
    """In-time % by 30 deg sector of azimuth (world frame, from each robot's base; 0 deg = +x,
    90 deg = +y), one polar panel per robot, each setup in results as its own bar in a sector;
    a triangle on the rim points at each sensor of cell guarding the robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(robots)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, subplot_kw={"projection": "polar"}, figsize=(5.2 * cols, 4.6 * rows + 0.6), squeeze=False)
    lows = np.arange(0, 360, SECTOR_DEG)
    colors = {"ours": "tab:blue", "paper_config": "tab:red"}
    width = math.radians(SECTOR_DEG) / max(1, len(results))
    for ax, rid in zip(axes.ravel(), robots):
        for k, (name, res) in enumerate(results.items()):
            sectors = res["by_robot"][rid]["by_sector"]
            vals = [sectors[f"{lo}-{lo + SECTOR_DEG}"]["in_time_pct"] for lo in lows]
            theta = np.radians(lows) + (k + 0.5) * width
            ax.bar(theta, [0.0 if v is None else v for v in vals], width=width * 0.9, color=colors.get(name, "tab:gray"), alpha=0.75,
                   label=f"{name}: {res['by_robot'][rid]['in_time_pct']}% in time of {res['by_robot'][rid]['approaches']}")
            for t, v in zip(theta, vals):
                if v is None:  # no judged approach in this sector
                    ax.plot([t], [4], marker="x", color=colors.get(name, "tab:gray"), markersize=4)
        if cell is not None:
            base = cell.robot(rid).base_xyz_m
            for sid in cell.guards_of(rid):
                x, y, _ = cell.sensor(sid).xyz_m
                ax.plot([math.atan2(y - base[1], x - base[0])], [100], marker="v", color="k", markersize=8, clip_on=False)
                ax.annotate(sid, (math.atan2(y - base[1], x - base[0]), 100), xytext=(4, 6), textcoords="offset points", fontsize=7)
        ax.set_ylim(0, 100)
        ax.set_yticks([25, 50, 75, 100])
        ax.set_yticklabels(["25", "50", "75", "100%"], fontsize=7)
        ax.set_xticks(np.radians(np.arange(0, 360, 45)))
        ax.tick_params(axis="x", labelsize=8)
        ax.set_title(rid, fontsize=11, pad=12)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.06), fontsize=8, frameon=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str]) -> int:
    from lab.probe import probe_record

    ap = argparse.ArgumentParser(prog="plcsafe bench coverage", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--approaches", type=int, default=200, help="per robot: reaches and walk-ins (3:1), default 200")
    ap.add_argument("--stress", type=int, default=None, help="per robot: reaches at 2.0 m/s (default: a quarter of --approaches)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--decimate", type=int, default=2, help="simulated image decimation (default 2, as the demo: 320 x 256; at 4 the hand is lost)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper_config row")
    ap.add_argument("--interleave", action="store_true", help="interleave = true on every sensor guarding two or more robots: its safety slots image one curtain per robot, in turn")
    ap.add_argument("--delay", action="append", default=[], metavar="NAME=MEDIAN/P99", help="override a modelled delay (see plcsafe lockstep --help)")
    ap.add_argument("--out", default="runs/bench-coverage", help="directory for coverage_polar.png and approaches.jsonl")
    ap.add_argument("--from-records", default=None, metavar="JSONL", help="summarise and plot an earlier run's approaches.jsonl instead of running")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.approaches < 1 or (args.stress is not None and args.stress < 0):
        ap.error("--approaches must be >= 1 and --stress >= 0")
    stress = args.approaches // 4 if args.stress is None else args.stress
    cell = load_cell(args.cell)
    delays = Delays().with_overrides(args.delay)
    probe = None if args.from_records else probe_record()  # (an earlier run's figures: its own probe is in its output)
    approaches = approaches_for(cell, args.approaches, stress, args.seed)
    variants = ["ours"] + ([] if args.no_paper else ["paper_config"])
    jobs = [(v, str(cell.path), a, args.decimate, delays, args.interleave) for v in variants for a in approaches]
    t0 = time.monotonic()
    if args.from_records:
        records = [json.loads(line) for line in Path(args.from_records).read_text().splitlines() if line.strip()]
        variants = [v for v in variants if any(r["variant"] == v for r in records)]
    elif args.workers > 1:
        with multiprocessing.get_context("fork").Pool(args.workers) as pool:
            records = list(pool.imap(_run_one, jobs, chunksize=2))
    else:
        records = [_run_one(j) for j in jobs]
    elapsed = time.monotonic() - t0
    robots = [r.id for r in cell.robots]
    ours = cell.with_interleave() if args.interleave else cell
    results = {v: summarise([r for r in records if r["variant"] == v], robots, [s.id for s in (paper_cell(ours) if v == "paper_config" else ours).sensors]) for v in variants}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.from_records:
        with open(out / "approaches.jsonl", "w") as f:
            for r in records:
                f.write(json.dumps(r) + "\n")
    plot = out / "coverage_polar.png"
    polar_plot(results, robots, plot, f"in time % by azimuth from each robot (0° = +x, 90° = +y), {args.approaches} approaches per robot, seed {args.seed}", cell)
    summary = {**results["ours"], "paper_config": results.get("paper_config"), "seed": args.seed, "from_records": args.from_records, "approaches_per_robot": args.approaches,
               "stress_per_robot": stress, "decimate": args.decimate, "interleave": args.interleave, "delays_ms": delays.describe(), "plot": str(plot),
               "wall_s": round(elapsed, 1), "workers": args.workers, "probe": probe}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for name, res in results.items():
            print(f"{name}: {res['approaches']} approaches, in time {res['in_time_pct']}% ({res['in_time']}), late {res['late']}, missed {res['missed']}, restarted {res['restarted']}, "
                  f"false stops {res['false_stops']}; stress 2 m/s: in time {res['stress_2mps']['in_time_pct']}%")
            for rid, r in res["by_robot"].items():
                worst = min(((k, v["in_time_pct"]) for k, v in r["by_sector"].items() if v["in_time_pct"] is not None), key=lambda kv: kv[1], default=None)
                print(f"  {rid}: in time {r['in_time_pct']}% of {r['approaches']}, missed {r['missed']}, late {r['late']}, restarted {r['restarted']}; worst sector {worst}; "
                      f"{r['rejected_draws']} reach draws rejected")
        print(f"plot: {plot}; {elapsed:.0f} s on {args.workers} workers; probe {probe}")
    return 0
