"""``plcsafe bench record [--json]``: what recording costs the safety path, at the demo's traffic.

Runs the demo's stack (``deploy.demo.demo_stack_text``: router, simulator with a scenario,
planner and driver per sensor, arbiter, reconstructor; the demo's decimation and scheduling)
once without the recorder and once with it (the recorder of the whole cell, and the drivers
publishing every frame for it with ``--publish-raw``), ``--rounds`` times in turn, and measures
from a probe session on the same router, over ``--measure-s`` seconds of each run once every
service is ready:

- ``detection_latency_ms``: from a frame's mid-exposure (``capture_ns``) to the arrival of its
  Detection at the probe: the driver's frame work, every put of its loop, and the router hop;
  a recorder that held the bus up would show here first;
- ``detections_per_s``: safety frames per second per sensor (frames a stalled loop dropped
  are missing from it);
- ``permit_gap_ms``: the gaps between permits per robot (the arbiter's 50 Hz heartbeat: a
  stalled arbiter or router stretches them);
- ``driver_publish_ms``: from mid-exposure to the Detection's own stamp (set just before its
  put), and ``permit_stamp_gap_ms``: the gaps between the permits' stamps: the same two from
  the services' clocks, free of the probe's own delays.

The probe session runs under SCHED_FIFO (priority 29, when allowed), so that its own
scheduling does not pass for the cell's.

Beside each run a :class:`lab.stallprobe.StallProbe` reports the machine's own stalls, and
the report carries the machine-speed probe (``lab.probe.probe_record``). The recorder's own
figures (messages, drops, deepest queue, longest lag, file size) come from its log line.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from common.bus import Bus, free_loopback_port, loopback
from common.config import load_cell
from common.messages import Detection, Permit
from lab.stallprobe import StallProbe
from deploy.demo import ONE_MACHINE_SAFETY, Run, demo_stack_text, derive_cell, resolve_scenario
from lab.probe import probe_record


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 2)}


def _gaps(times: dict[str, list[int]]) -> dict:
    return _stats([g / 1e6 for ts in times.values() for g in np.diff(np.sort(np.asarray(ts, dtype=np.int64))).tolist()])


def run_once(*, record: bool, measure_s: float, scenario: str, decimate: int, reconstructor: bool, workdir: Path) -> dict:
    cell = load_cell("testbed")
    sensors = [s.id for s in cell.sensors]
    port = free_loopback_port()
    out = workdir / ("on" if record else "off") / time.strftime("%H%M%S")
    rec_path = out / "recording.mcap"
    text = demo_stack_text(
        cell=str(derive_cell(cell.path, out, **ONE_MACHINE_SAFETY)), router=f"tcp/127.0.0.1:{port}", scenario=str(resolve_scenario(scenario)),
        sim_args=["--duration-s", f"{measure_s + 120:.0f}", "--repeat"], planner_args={"plc-red": ["--planar"]},
        driver_args={s: ["--decimate", str(decimate)] for s in sensors} if decimate > 1 else {},
        arbiter_args=["--incident-log", str(out / "incidents.jsonl")], sensors=sensors, with_reconstructor=reconstructor,
        record=str(rec_path) if record else None)
    run = Run(text, out, port)
    run.start()
    latency: dict[str, list[float]] = {s: [] for s in sensors}
    publish: dict[str, list[float]] = {s: [] for s in sensors}
    captures: dict[str, list[int]] = {s: [] for s in sensors}
    permits: dict[str, list[int]] = {r.id: [] for r in cell.robots}
    permit_stamps: dict[str, list[int]] = {r.id: [] for r in cell.robots}
    try:
        run.wait_ready(180)
        with Bus(loopback(port), cell.keys, "bench", f"record-{int(time.time())}") as bus, StallProbe() as stall:
            for s in sensors:
                bus.subscribe(cell.keys.detections(s))
            for r in cell.robots:
                bus.subscribe(cell.keys.permit(r.id))
            t_end = time.monotonic() + measure_s
            while time.monotonic() < t_end:
                for item in bus.poll(0.1):
                    m = item.message
                    if isinstance(m, Detection):
                        latency[m.sensor].append((item.recv_ns - m.capture_ns) / 1e6)
                        publish[m.sensor].append((m.stamp_ns - m.capture_ns) / 1e6)
                        captures[m.sensor].append(m.capture_ns)
                    elif isinstance(m, Permit):
                        permits[m.robot].append(item.recv_ns)
                        permit_stamps[m.robot].append(m.stamp_ns)
    finally:
        run.stop()
    res: dict = {
        "recorder": record,
        "detection_latency_ms": {s: _stats(v) for s, v in latency.items()},
        "detections_per_s": {s: round((len(c) - 1) / ((c[-1] - c[0]) / 1e9), 1) if len(c) > 1 else 0.0 for s, c in captures.items()},
        "permit_gap_ms": _gaps(permits),
        "driver_publish_ms": {s: _stats(v) for s, v in publish.items()},
        "permit_stamp_gap_ms": _gaps(permit_stamps),
        "machine": stall.report.summary() if stall.report is not None else None,
    }
    if record:
        log_text = (out / "run" / "logs" / "recorder.log").read_text(errors="replace")
        found = re.findall(r"recorder stopped: (\{.*\})", log_text)
        st = json.loads(found[-1]) if found else {}
        size = rec_path.stat().st_size if rec_path.exists() else 0
        res["recording"] = {**st, "file_mb": round(size / 1e6, 1), "received_mb": round(st.get("bytes_received", 0) / 1e6, 1)}
    return res


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench record", description=__doc__.split("\n\n")[0])
    ap.add_argument("--measure-s", type=float, default=20.0, help="seconds measured per run, once every service is ready (default 20)")
    ap.add_argument("--rounds", type=int, default=1, help="pairs of runs without and with the recorder (default 1)")
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--decimate", type=int, default=2, help="the drivers' image decimation (default 2, as the demo)")
    ap.add_argument("--no-reconstructor", action="store_true")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the runs' logs and recordings in DIR (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from common.realtime import apply_realtime

    apply_realtime(29, "bench record probe")  # before any session: its threads inherit it
    probe = probe_record()
    runs = []
    with tempfile.TemporaryDirectory(prefix="plcsafe-bench-record-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        for _ in range(args.rounds):
            for record in (False, True):
                runs.append(run_once(record=record, measure_s=args.measure_s, scenario=args.scenario, decimate=args.decimate,
                                     reconstructor=not args.no_reconstructor, workdir=work))
    report = {"probe": probe, "measure_s": args.measure_s, "decimate": args.decimate, "reconstructor": not args.no_reconstructor,
              "scenario": args.scenario, "runs": runs}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"machine probe: {probe['loop_3m_s']} s for {probe['iterations']} iterations")
        for r in runs:
            lat = ", ".join(f"{s} p50 {v['p50']} p99 {v['p99']} ms" for s, v in r["detection_latency_ms"].items())
            pub = ", ".join(f"{s} p50 {v['p50']} p99 {v['p99']} ms" for s, v in r["driver_publish_ms"].items())
            print(f"recorder {'on ' if r['recorder'] else 'off'}: detection latency {lat}; driver publish {pub}; frames/s {r['detections_per_s']}; "
                  f"permit gaps p99 {r['permit_gap_ms']['p99']} max {r['permit_gap_ms']['max']} ms (stamps p99 {r['permit_stamp_gap_ms']['p99']} "
                  f"max {r['permit_stamp_gap_ms']['max']}); machine {r['machine']}")
            if r.get("recording"):
                print(f"  recording: {r['recording']}")
    return 0
