"""``plcsafe bench faults``: each fault injected into the running cell, scored by the robots.

Per fault: wait until every robot moves; inject at t0; hold; remove at t1 (a kill is answered
by the supervisor's restart: t1 = t0); wait until every robot moves again; score the window
(``lab.faults.rows``): the affected robots' time to rest against the deadline of the watchdog
path that must catch the fault (its budget + the robot's 0.28 s stop), the other
workstation's robots, the recovery (the testbed resumes automatically: ``resume = "auto"``)
and the incidents the arbiter published against the lines of its log.

Workstation A (gp4-a1, gp4-a2) is guarded by plc-blue, whose planner and driver run under the
supervisor; workstation B (gp4-b1, gp4-b2) by plc-red, whose host is a network namespace.
See docs/reliability.md for the table of a full run and what each row rests on.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from deploy.demo import SIM_NICE
from lab.faults.cell import NETNS_SENSOR, SUPERVISED_SENSOR, FaultCell
from lab.faults.rows import FaultSpec, Window, lost_incidents, score

A, B = ("gp4-a1", "gp4-a2"), ("gp4-b1", "gp4-b2")
ALL = A + B
CLOCK_STEP_MS = 200.0
SLEW_PER_S = 0.05  # a clock step is undone by slewing at 5 %, as NTP would


class Budgets:
    """The deadlines of the cell actually run (its [safety] section and sensors)."""

    def __init__(self, cell: Any):
        s = cell.safety
        self.frame_s = max(x.frame_period_s for x in cell.sensors)
        self.heartbeat_s = 1.0 / s.permit_rate_hz
        self.stop_s = max(cell.stopping_time_s(r.id) for r in cell.robots)
        self.detections_s = s.detection_deadline_frames * self.frame_s + self.heartbeat_s
        self.curtain_s = s.curtain_max_age_s + self.frame_s + self.heartbeat_s
        self.permit_s = s.permit_timeout_s
        self.joints_s = s.joint_timeout_s + self.heartbeat_s
        self.safety = {k: getattr(s, k) for k in ("detection_deadline_frames", "curtain_max_age_s", "joint_timeout_s", "permit_timeout_s",
                                                  "permit_validity_s", "permit_rate_hz", "resume", "resume_clear_frames")}

    def stop(self, watchdog_s: float) -> float:
        return (watchdog_s + self.stop_s) * 1e3


class Bench:
    def __init__(self, fc: FaultCell, hold_s: float, recover_s: float):
        self.fc, self.hold_s, self.recover_s = fc, hold_s, recover_s
        self.b = Budgets(fc.cell)
        self.rows: list[dict[str, Any]] = []
        self.marks: list[tuple[str, int]] = []
        self.repeat = 1

    # ------------------------------------------------------------------ one trial

    def trial(self, spec: FaultSpec, inject: Callable[[], int | None], remove: Callable[[], object] | None, *,
              hold_s: float | None = None, after_recovery: Callable[[], None] | None = None, extra: Callable[[int, int], dict] | None = None) -> dict:
        fc, mon = self.fc, self.fc.monitor
        ready = fc.wait_moving(list(ALL), 60)
        print(f"  {spec.name} ...", file=sys.stderr, flush=True)
        wait0 = fc.run_queue_wait_s("sim")
        t0 = time.time_ns()
        stamped = inject()
        if stamped is not None:  # the injector stamped the fault's own instant (the cut: just before its ioctl)
            t0 = stamped
        if remove is not None:
            time.sleep(self.hold_s if hold_s is None else hold_s)
            t1 = time.time_ns()
            remove()
        else:
            t1 = t0
        # not before the affected robots could have stopped: until then they still report moving
        time.sleep(max(0.0, spec.deadline_ms / 1e3 + 0.2 - (time.time_ns() - t0) / 1e9))
        fc.wait_moving(list(ALL), self.recover_s)
        time.sleep(0.6)  # a few statuses of every robot after the recovery
        if after_recovery is not None:
            after_recovery()
        end = time.time_ns()
        mon.update()
        from services.stop_arbiter.incidents import read_incidents

        w = Window(t0, t1, end, [s for s in mon.statuses if s.stamp_ns >= t0 - 2_000_000_000], [p for p in mon.permits if p.recv_ns >= t0],
                   {i: v for i, v in mon.incidents.items() if mon.incident_seen_ns[i] >= t0}, read_incidents(fc.incident_log),
                   fc.sim_log_stops(t0 - 2_000_000_000) if spec.measure == "log" else [])
        row = score(spec, w, ALL)
        wait1 = fc.run_queue_wait_s("sim")
        # how starved the simulator (the robot controllers, at normal priority) was in the window
        row["sim_run_queue_wait_s_per_s"] = (round((wait1[1] - wait0[1]) / ((end - t0) / 1e9), 2)
                                             if wait0 and wait1 and wait0[0] == wait1[0] else None)
        row["all_moving_before"] = ready
        row["ok"] = row["ok"] and ready  # a fault injected into a cell at rest says nothing
        if extra is not None:
            row.update(extra(t0, end))
        self.rows.append(row)
        print(f"    at rest {row['affected_at_rest_ms_max']} ms (deadline {row['deadline_ms']}), others {row['others_kept_moving']}, "
              f"recovered {row['recovered']}, lost {row['incidents_lost']}", file=sys.stderr, flush=True)
        return row

    # ------------------------------------------------------------------ the faults

    def signal_faults(self, service: str, affected: tuple[str, ...], watchdog_s: float, budget: str, measure: str = "status",
                      stop_only: bool = False, label: str | None = None) -> None:
        label = label or service
        deadline = watchdog_s * 1e3 if measure == "permit" else self.b.stop(watchdog_s)
        if not stop_only:
            self.trial(FaultSpec(f"SIGKILL {label}", affected, deadline, budget, measure), lambda: self.fc.signal(service, signal.SIGKILL), None)
        self.trial(FaultSpec(f"SIGSTOP {label}", affected, deadline, budget, measure), lambda: self.fc.signal(service, signal.SIGSTOP),
                   lambda: self.fc.signal(service, signal.SIGCONT))

    def router_restart(self) -> None:
        self.trial(FaultSpec("router restart (SIGTERM, then started again)", ALL, self.b.stop(self.b.permit_s),
                             "robot's permit timeout (timed from the simulator's log: the bus is down)", measure="log"),
                   lambda: self.fc.signal("router", signal.SIGTERM), None)

    def host_cut(self) -> None:
        ns = self.fc.ns
        self._timer_start()
        self.trial(FaultSpec(f"{NETNS_SENSOR}'s host cut off from the router (veth down)", B, self.b.stop(self.b.detections_s),
                             "arbiter: stale detections"), ns.cut, ns.restore, extra=lambda t0, _end: {"longest_arrival_gaps": self._timer_gaps(t0)})

    def _slew_to_zero(self, from_ms: float) -> None:
        steps = max(1, int(abs(from_ms) / (SLEW_PER_S * 1e3 * 0.02)))
        for i in range(1, steps + 1):
            self.fc.set_clock_offset_ms(from_ms * (1 - i / steps))
            time.sleep(0.02)

    def clock_steps(self) -> None:
        fc = self.fc
        for ms in (+CLOCK_STEP_MS, -CLOCK_STEP_MS):
            spec = FaultSpec(f"{NETNS_SENSOR}'s host clock stepped {ms:+.0f} ms (undone by a 5 % slew)", B, self.b.stop(self.b.detections_s),
                             "arbiter: stale or ignored detections (stamped earlier than the last), a curtain too old or "
                             "flagged (joints too old by the host's clock): the detection budget, the smallest",
                             expect_stop=ms < 0)
            self.trial(spec, lambda ms=ms: fc.set_clock_offset_ms(ms), lambda ms=ms: self._slew_to_zero(ms), hold_s=2.0)
        self.control()

    def control(self) -> None:
        """No fault: a window as long as a clock trial (2 s held, a 4 s slew), after each pair of
        clock steps, to count what stops on this machine with nothing injected (the clock rows'
        stops of workstation A are judged against it)."""
        spec = FaultSpec("no fault (a control window as long as a clock trial)", (), 0.0, "none: nothing may stop", expect_stop=False)
        self.trial(spec, lambda: None, lambda: time.sleep(CLOCK_STEP_MS / (SLEW_PER_S * 1e3)), hold_s=2.0)

    def disk_full(self) -> None:
        fc = self.fc
        filler = fc.tmpfs / "filler"

        def fill() -> None:
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                for size in (65536, 4096, 1):  # down to the last byte of the last page
                    try:
                        while True:
                            os.write(fd, b"\0" * size)
                    except OSError:
                        pass
            finally:
                os.close(fd)

        def free_and_wait() -> None:
            filler.unlink()
            from services.stop_arbiter.incidents import read_incidents

            t_end = time.monotonic() + 5.0
            while time.monotonic() < t_end:  # the arbiter retries every 0.5 s
                fc.monitor.update()
                w = Window(0, 0, 0, [], [], {i: v for i, v in fc.monitor.incidents.items() if fc.monitor.incident_seen_ns[i] >= self._t_fill},
                           read_incidents(fc.incident_log))
                if not lost_incidents(w):
                    break
                time.sleep(0.1)

        self._t_fill = time.time_ns()
        fill()
        driver = f"driver-{SUPERVISED_SENSOR}"
        spec = FaultSpec("incident log's disk full (1 MiB tmpfs), stops injected (SIGSTOP plc-blue's driver 0.4 s)", A,
                         self.b.stop(self.b.detections_s), "arbiter: stale detections")
        def arbiter_log() -> str:
            return "".join(p.read_text(errors="replace") for p in sorted((fc.run_dir / "run" / "logs").glob("arbiter.log*")))

        def failed_writes() -> int:
            return arbiter_log().count("write failed: [Errno 28]") - enospc_before

        def more_stops_then_free() -> None:
            # the free tail of the log file's last tmpfs page takes a few lines (~9): stop A again
            # until a write has failed, so that the full disk is exercised, then free the space
            for _ in range(3):
                if failed_writes() > 0:
                    break
                fc.signal(driver, signal.SIGSTOP)
                time.sleep(0.4)
                fc.signal(driver, signal.SIGCONT)
                self.extra_stops += 1
                fc.wait_moving(list(ALL), self.recover_s)
            free_and_wait()

        def extra(_t0: int, _end: int) -> dict:
            return {"arbiter_writes_failed": failed_writes(), "extra_stops_to_fill_the_last_page": self.extra_stops,
                    "arbiter_held_records_written": "the held records are written" in arbiter_log()}

        enospc_before = arbiter_log().count("write failed: [Errno 28]")
        self.extra_stops = 0
        try:
            self.trial(spec, lambda: fc.signal(driver, signal.SIGSTOP), lambda: fc.signal(driver, signal.SIGCONT), hold_s=0.4,
                       after_recovery=more_stops_then_free, extra=extra)
        finally:
            filler.unlink(missing_ok=True)

    def flood(self, rate: float, procs: int = 2) -> None:
        fc = self.fc
        if not fc.tls:  # without TLS only signed permits (not yet verified by the simulator) would refuse a forgery
            print("  flood: skipped with --insecure (no access control; permits are not signed yet)", file=sys.stderr)
            return
        keys = [fc.cell.keys.permit(r) for r in A]
        for i in range(procs):
            argv = [sys.executable, "-m", "lab.faults.tools", "flood", "--rate", str(rate / procs), "--alive", f"{fc.cell.keys.prefix}/alive/observer/flood{i}",
                    *[x for k in keys for x in ("--key", k)], *fc.client_argv(fc.operator_tls)]
            fc.start_process(f"tool-flood{i}", argv)
        fc._wait(lambda: all(self._token(f"flood{i}") for i in range(procs)), 120, "the flooding clients")
        time.sleep(1.0)
        forged0 = fc.monitor.forged_permits_seen
        driver = f"driver-{SUPERVISED_SENSOR}"

        def extra(t0: int, end: int) -> dict:
            outs = [json.loads((fc.stop_process(f"tool-flood{i}").strip().splitlines() or ["{}"])[-1]) for i in range(procs)]
            gaps = []
            for r in ALL:
                t = sorted(p.recv_ns for p in fc.monitor.permits if p.robot == r and t0 <= p.recv_ns <= end)
                gaps += list(np.diff(t) / 1e6)
            sent = sum(o.get("sent", 0) for o in outs)
            secs = max((o.get("seconds", 0) for o in outs), default=0)
            return {"flood": {"processes": procs, "sent": sent, "seconds": secs, "rate_per_s": round(sent / secs, 1) if secs else None},
                    "forged_permits_delivered": fc.monitor.forged_permits_seen - forged0,
                    "permit_gap_max_ms": round(max(gaps), 1) if gaps else None}

        spec = FaultSpec(f"{rate:.0f} forged run permits/s on gp4-a1/a2's permit keys from an operator certificate "
                         "(no right to put there), while plc-blue's driver is SIGSTOPped 0.4 s", A, self.b.stop(self.b.detections_s),
                         "arbiter: stale detections")
        try:
            self.trial(spec, lambda: fc.signal(driver, signal.SIGSTOP), lambda: fc.signal(driver, signal.SIGCONT), hold_s=0.4, extra=extra)
        finally:
            for i in range(procs):
                fc.stop_process(f"tool-flood{i}")

    def _token(self, name: str) -> bool:
        fc = self.fc
        return any(r.ok is not None for r in fc.monitor.session.liveliness().get(f"{fc.cell.keys.prefix}/alive/observer/{name}", timeout=1.0))

    def _timed_window(self, window_s: float) -> dict[str, Any]:
        """One-way latencies of every permit, joint state and Detection for window_s, timed by a
        process of its own (``tools time``) at the robot controllers' priority."""
        self._timer_start()
        self.marks.append(("timer on", time.time_ns()))
        time.sleep(window_s)
        self.marks.append(("timer off", time.time_ns()))
        out = self.fc.stop_process("tool-timer").strip().splitlines()
        self.marks.append(("timer gone", time.time_ns()))
        return json.loads(out[-1])["latency_ms"] if out else {}

    def _timer_start(self) -> None:
        fc, k = self.fc, self.fc.cell.keys
        keys = [f"{k.prefix}/robot/*/permit", f"{k.prefix}/robot/*/joints", f"{k.prefix}/sensor/*/detections"]
        # at the robot controllers' priority: the simulator's nice level (it runs without SCHED_FIFO)
        argv = [*(["nice", "-n", str(SIM_NICE)] if fc.realtime else []), sys.executable, "-m", "lab.faults.tools", "time",
                "--alive", f"{k.prefix}/alive/observer/timer", *[x for key in keys for x in ("--key", key)], *fc.client_argv(fc.observer_tls)]
        fc.start_process("tool-timer", argv)
        fc._wait(lambda: self._token("timer"), 120, "the timing client")

    def _timer_gaps(self, t0: int) -> dict:
        out = self.fc.stop_process("tool-timer").strip().splitlines()
        gaps = json.loads(out[-1])["longest_gap"] if out else {}
        return {k.split("/", 2)[-1]: {"ms": g["ms"], "ended_at_ms": round((g["ended_ns"] - t0) / 1e6)} for k, g in sorted(gaps.items())}

    def slow_subscriber(self, window_s: float, settle_s: float = 12.0) -> None:
        fc = self.fc
        fc.wait_moving(list(ALL), 60)
        base = self._timed_window(window_s)
        self.marks = []
        k = fc.cell.keys
        state_keys = [k.sim_world, k.arbiter_state, k.arbiter_incident, f"{k.prefix}/robot/*/status", f"{k.prefix}/sensor/*/health"]
        argv = [sys.executable, "-m", "lab.faults.tools", "slow", "--delay-ms", "20", "--alive", f"{k.prefix}/alive/observer/slow",
                *[x for key in state_keys for x in ("--key", key)], *fc.client_argv(fc.observer_tls)]
        result: dict[str, Any] = {}

        def inject() -> None:
            fc.start_process("tool-slow", argv)
            fc._wait(lambda: self._token("slow"), 120, "the slow subscriber")
            self.marks.append(("slow subscriber on", time.time_ns()))
            time.sleep(settle_s)  # its queues fill first: without the fix the stalls began ~11 s in
            result["with"] = self._timed_window(window_s)

        def remove() -> None:
            out = fc.stop_process("tool-slow", timeout_s=3.0).strip().splitlines()
            self.marks.append(("slow subscriber gone", time.time_ns()))
            result["slow"] = json.loads(out[-1]) if out else None

        def extra(_t0: int, _end: int) -> dict:
            def p99(v: list[float]) -> float | None:
                return round(float(np.percentile(v, 99)), 2) if v else None

            per = {}
            for name in sorted(set(base) | set(result.get("with", {}))):
                a, b = base.get(name, []), result.get("with", {}).get(name, [])
                per[name] = {"n_without": len(a), "n_with": len(b), "p50_ms_without": round(float(np.median(a)), 2) if a else None,
                             "p50_ms_with": round(float(np.median(b)), 2) if b else None, "p99_ms_without": p99(a), "p99_ms_with": p99(b),
                             "ratio": round(p99(b) / p99(a), 2) if a and b and p99(a) else None}
            ratios = [v["ratio"] for v in per.values() if v["ratio"] is not None]
            return {"marks_ms": {m: round((t - _t0) / 1e6) for m, t in self.marks}, "safety_path": per, "p99_ratio_max": max(ratios) if ratios else None, "p99_ratio_ok": bool(ratios) and max(ratios) <= 2.0,
                    "window_s": window_s, "slow_subscriber": result.get("slow")}

        spec = FaultSpec("slow subscriber (20 ms per message) on the state keys", (), 0.0, "none: nothing may stop", expect_stop=False)
        row = self.trial(spec, inject, remove, hold_s=0.0, extra=extra)
        row["ok"] = bool(row["ok"] and row["p99_ratio_ok"])

    # ------------------------------------------------------------------ all of them

    def run(self, only: set[str] | None, flood_rate: float, slow_window_s: float) -> None:
        b = self.b
        steps: list[tuple[str, Callable[[], None]]] = [
            ("driver", lambda: self.signal_faults(f"driver-{SUPERVISED_SENSOR}", A, b.detections_s, "arbiter: stale detections", label=f"{SUPERVISED_SENSOR}'s driver")),
            ("planner", lambda: self.signal_faults(f"planner-{SUPERVISED_SENSOR}", A, b.curtain_s, "arbiter: curtain too old (or the planner's token gone)", label=f"{SUPERVISED_SENSOR}'s planner")),
            ("netns", self.host_cut),
            ("clock", self.clock_steps),  # with a control window after each pair
            ("disk", self.disk_full),
            ("flood", lambda: self.flood(flood_rate)),
            ("slow", lambda: self.slow_subscriber(slow_window_s)),
            ("sim", lambda: self.signal_faults("sim", ALL, b.joints_s, "arbiter: joints stale (the robots are inside the simulator: timed to every permit withdrawn)", measure="permit", label="simulator")),
            ("arbiter", lambda: self.signal_faults("arbiter", ALL, b.permit_s, "robot's permit timeout")),
            ("router", lambda: (self.signal_faults("router", ALL, b.permit_s, "robot's permit timeout (timed from the simulator's log: the bus is down)", measure="log"),
                                self.router_restart())),
        ]
        for name, step in steps:
            if only is None or name in only:
                for _ in range(self.repeat):
                    step()


def main(argv: list[str]) -> int:
    """``plcsafe bench faults``: every fault injected into the running cell, with its row."""
    from lab.probe import probe_record

    ap = argparse.ArgumentParser(prog="plcsafe bench faults", description=main.__doc__)
    ap.add_argument("--only", default="", help="comma list of: driver,planner,netns,clock,disk,flood,slow,sim,arbiter,router (default: all)")
    ap.add_argument("--hold-s", type=float, default=1.5, help="how long a stopped process or a cut link is held (default 1.5 s: past the 1 s lease)")
    ap.add_argument("--recover-s", type=float, default=30.0, help="how long every robot may take to move again (default 30 s)")
    ap.add_argument("--repeat", type=int, default=1, help="inject each selected fault this many times (default 1)")
    ap.add_argument("--flood-rate", type=float, default=10000.0)
    ap.add_argument("--slow-window-s", type=float, default=8.0, help="safety-path timing window without and with the slow subscriber")
    ap.add_argument("--cell-budgets", action="store_true", help="the cell's own watchdog budgets (default: widened for one machine, as the demo)")
    ap.add_argument("--subnet", default="10.231.77.0", help="the private /30 of the veth pair (default 10.231.77.0)")
    ap.add_argument("--router-cfg", action="append", default=[], metavar="KEY:VALUE", help="a Zenoh setting for the router (repeatable), e.g. transport/link/tx/lease:300")
    ap.add_argument("--host-cfg", action="append", default=[], metavar="KEY:VALUE", help=f"a Zenoh setting for {NETNS_SENSOR}'s services in the namespace (repeatable)")
    ap.add_argument("--insecure", action="store_true", help="plain TCP, no certificates or access control (the flood is skipped)")
    ap.add_argument("--out", default="runs/bench-faults")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    only = {x for x in args.only.split(",") if x} or None

    def on_term(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    run_dir = (Path(args.out) / time.strftime("%Y%m%d-%H%M%S")).resolve()
    probe = probe_record()
    t_start = time.time()
    error = None
    with FaultCell(run_dir, cell_budgets=args.cell_budgets, subnet=args.subnet, router_cfg=tuple(args.router_cfg), host_cfg=tuple(args.host_cfg), tls=not args.insecure) as fc:
        print(f"cell up ({run_dir}); injecting faults", file=sys.stderr, flush=True)
        bench = Bench(fc, args.hold_s, args.recover_s)
        bench.repeat = args.repeat
        budgets = bench.b
        try:
            bench.run(only, args.flood_rate, args.slow_window_s)
        except RuntimeError as exc:  # a service or tool that did not come up: keep the rows so far
            error = str(exc)
            print(f"stopped early: {exc}", file=sys.stderr)
    result = {
        "probe": probe, "probe_after": probe_record(), "loadavg": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t_start)),
        "seconds": round(time.time() - t_start, 1), "run_dir": str(run_dir), "bus": "tcp (--insecure)" if args.insecure else "mTLS + access control", "cell": str(fc.cell_path.name), "safety": budgets.safety,
        "rows": bench.rows, "all_ok": error is None and all(r["ok"] for r in bench.rows), "error": error,
    }
    (run_dir / "faults.json").write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
    else:
        for r in bench.rows:
            print(f"{'ok ' if r['ok'] else 'BAD'} {r['fault'][:70]:70s} {str(r['affected_at_rest_ms_max']):>7} / {r['deadline_ms']:>6} ms  "
                  f"others {r['others_kept_moving']}  recovered {r['recovered']}  lost {r['incidents_lost']}")
        print(f"probe {probe['loop_3m_s']} s, load {os.getloadavg()}, run {run_dir}")
    return 0 if result["all_ok"] else 1
