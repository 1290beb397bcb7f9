"""``plcsafe bench faults``: each fault injected into the running cell, scored by the robots.

Per fault: wait until every robot moves; inject at t0; hold; remove at t1 (a kill is answered
by the supervisor's restart: t1 = t0); wait until every robot moves again; score the window
(``lab.faults.rows``): the affected robots' time to rest against the deadline of the watchdog
path that must catch the fault (its budget + the robot's 0.28 s stop), the other
workstation's robots, the recovery (the testbed resumes automatically: ``resume = "auto"``;
the ``reset`` rows run in a second cell with workstation A under manual reset and check that
policy) and the incidents the arbiter published against the lines of its log (for the
arbiter's own faults, also its own record of the stop they caused).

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
from lab.faults.rows import FaultSpec, Window, lost_incidents, manual_recovery, missing_stop_records, moving_at, score, stayed_at_rest

A, B = ("gp4-a1", "gp4-a2"), ("gp4-b1", "gp4-b2")
ALL = A + B
CLOCK_STEP_MS = 200.0
OPERATOR = "faults-bench"  # who resets the manual-reset robots (a development key, made if missing)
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


def flood_processes(rate: float) -> int:
    """Flooding clients for rate puts/s: one per 2,500/s, at least 4 (a Python publisher here
    puts 5,000/s at most, on an idle router)."""
    return max(4, -(-int(rate) // 2500))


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
        fc = self.fc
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
        # A stop of its own in those 0.6 s (on two cores a starved process now and then misses its
        # lease, with no fault at all: docs/reliability.md) is in the row (stops_logged, others);
        # the window ends once the cell moves again, so that it does not read as "not recovered".
        fc.wait_moving(list(ALL), self.recover_s)
        if after_recovery is not None:
            after_recovery()
        end = time.time_ns()
        row = score(spec, self.window(t0, t1, end, spec.measure), ALL)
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

    def window(self, t0: int, t1: int, end: int, measure: str = "status") -> Window:
        """What was recorded around a fault: statuses from 2 s before t0, permits and incidents
        seen since t0, the incident log, the simulator's log for ``measure = "log"``."""
        from services.stop_arbiter.incidents import read_incidents

        fc, mon = self.fc, self.fc.monitor
        mon.update()
        return Window(t0, t1, end, [s for s in mon.statuses if s.stamp_ns >= t0 - 2_000_000_000], [p for p in mon.permits if p.recv_ns >= t0],
                      {i: v for i, v in mon.incidents.items() if mon.incident_seen_ns[i] >= t0}, read_incidents(fc.incident_log),
                      fc.sim_log_stops(t0 - 2_000_000_000) if measure == "log" else [])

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

    def flood(self, rate: float, procs: int | None = None) -> None:
        fc = self.fc
        if not fc.tls:  # nothing stops a put: the robot side's verification of the signed permits must
            return self.flood_unsigned(rate, procs)
        procs = procs or flood_processes(rate)
        keys = [fc.cell.keys.permit(r) for r in A]
        self._start_floods(rate, procs, keys, fc.operator_tls, self._genuine_permits(A))
        time.sleep(1.0)
        forged0 = fc.monitor.forged_permits_seen
        driver = f"driver-{SUPERVISED_SENSOR}"

        def extra(t0: int, end: int) -> dict:
            flood = self._stop_floods(procs)
            gaps = []
            for r in ALL:
                t = sorted(p.recv_ns for p in fc.monitor.permits if p.robot == r and t0 <= p.recv_ns <= end)
                gaps += list(np.diff(t) / 1e6)
            return {"flood": flood,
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

    def _start_floods(self, rate: float, procs: int, keys: list[str], tls_dir: str | None, genuine: Path | None = None) -> None:
        fc = self.fc
        for i in range(procs):
            argv = [sys.executable, "-m", "lab.faults.tools", "flood", "--rate", str(rate / procs), "--alive", f"{fc.cell.keys.prefix}/alive/observer/flood{i}",
                    "--cell-name", fc.cell.name, *(["--genuine", str(genuine)] if genuine else []),
                    *[x for k in keys for x in ("--key", k)], *fc.client_argv(tls_dir)]
            fc.start_process(f"tool-flood{i}", argv)
        fc._wait(lambda: all(self._token(f"flood{i}") for i in range(procs)), 120, "the flooding clients")

    def _stop_floods(self, procs: int) -> dict:
        outs = [json.loads((self.fc.stop_process(f"tool-flood{i}").strip().splitlines() or ["{}"])[-1]) for i in range(procs)]
        sent = sum(o.get("sent", 0) for o in outs)
        secs = max((o.get("seconds", 0) for o in outs), default=0)
        kinds: dict[str, int] = {}
        for o in outs:
            for k, n in o.get("by_kind", {}).items():
                kinds[k] = kinds.get(k, 0) + n
        return {"processes": procs, "sent": sent, "seconds": secs, "rate_per_s": round(sent / secs, 1) if secs else None, "by_kind": kinds}

    def _genuine_permits(self, robots: tuple[str, ...]) -> Path:
        """The latest genuine ``allowed = true`` permit of each robot seen by the monitor (raw
        payloads, for the flood to replay and alter), as JSON lines in the run directory."""
        from common.messages import Permit, decode
        from lab.faults.tools import FORGED_REASON

        fc = self.fc
        keys = {fc.cell.keys.permit(r) for r in robots}
        latest: dict[str, bytes] = {}
        for key, _recv, payload in reversed(list(fc.monitor.raw)):  # the latest first
            if key in keys and key not in latest:
                try:
                    msg = decode(payload)
                except Exception:
                    continue
                if isinstance(msg, Permit) and msg.allowed and msg.reason != FORGED_REASON:
                    latest[key] = payload
                    if len(latest) == len(keys):
                        break
        path = fc.run_dir / "genuine-permits.jsonl"
        path.write_text("".join(json.dumps({"key": k, "hex": v.hex()}) + "\n" for k, v in sorted(latest.items())))
        return path

    def flood_unsigned(self, rate: float, procs: int | None = None, flood_s: float = 6.0) -> None:
        """TLS off: nothing stops a client from putting on a permit key. While the arbiter holds
        workstation A stopped (plc-blue's driver SIGSTOPped), ``procs`` clients without rights put
        forged, replayed and altered permits (lab.faults.tools.forged_payloads) on gp4-a1/a2's
        permit keys at ``rate`` for ``flood_s``: A must stay at rest, B keep moving, the
        simulator refuse and count them; A resumes once the driver is continued. One process
        per 2,500/s (at least 4): a Python publisher here puts 5,000/s at most."""
        procs = procs or flood_processes(rate)
        fc = self.fc
        driver = f"driver-{SUPERVISED_SENSOR}"
        keys = [fc.cell.keys.permit(r) for r in A]
        marks: dict[str, int] = {}
        result: dict[str, Any] = {}

        def inject() -> None:
            genuine = self._genuine_permits(A)  # captured while A moved: genuine go permits to replay
            fc.signal(driver, signal.SIGSTOP)
            t_end = time.monotonic() + 5.0
            while time.monotonic() < t_end and not all(fc.monitor.last_status.get(r, ("",))[0] == "stopped" for r in A):
                fc.monitor.update()
                time.sleep(0.02)
            marks["a_at_rest"] = time.time_ns()
            self._start_floods(rate, procs, keys, None, genuine)
            marks["flood_on"] = time.time_ns()
            time.sleep(flood_s)

        def remove() -> None:
            marks["flood_off"] = time.time_ns()
            result["flood"] = self._stop_floods(procs)
            time.sleep(0.3)  # the last forgeries in flight reach the robot side while the driver is still stopped
            marks["driver_continued"] = time.time_ns()
            fc.signal(driver, signal.SIGCONT)

        forged0 = fc.monitor.forged_permits_seen
        refused0 = {r: max((n for _t, rob, _why, n in fc.sim_log_refusals() if rob == r), default=0) for r in ALL}

        def extra(t0: int, end: int) -> dict:
            w = self.window(t0, marks.get("driver_continued", end), end)
            on, off = marks.get("flood_on", end), marks.get("driver_continued", end)
            lines = [x for x in fc.sim_log_refusals() if x[0] >= on - 1_000_000_000]
            refused = {r: max((n for _t, rob, _why, n in lines if rob == r), default=refused0[r]) - refused0[r] for r in ALL}
            reasons = sorted({why for _t, rob, why, _n in lines if rob in A})
            at_rest = {r: stayed_at_rest(w, r, on, off) for r in A}
            return {"flood": result.get("flood"), "forged_permits_delivered": fc.monitor.forged_permits_seen - forged0,
                    "marks_ms": {k: round((v - t0) / 1e6) for k, v in marks.items()}, "stayed_at_rest_during_flood": at_rest,
                    "sim_refused_at_least": refused, "sim_refusal_reasons": reasons,
                    "sim_refused_note": "from the simulator's log: its verifiers log each reason at most every 5 s with the robot's total so far, so a lower bound"}

        spec = FaultSpec(f"TLS off: {rate:.0f} forged, replayed and altered permits/s on gp4-a1/a2's permit keys from a client without "
                         f"rights ({procs} processes, {flood_s:g} s) while the arbiter holds A stopped (plc-blue's driver SIGSTOPped)", A,
                         self.b.stop(self.b.detections_s), "arbiter: stale detections")
        try:
            row = self.trial(spec, inject, remove, hold_s=0.0, extra=extra)
        finally:
            for i in range(procs):
                fc.stop_process(f"tool-flood{i}")
        row["ok"] = bool(row["ok"] and all(row["stayed_at_rest_during_flood"].values()) and all(v > 0 for r, v in row["sim_refused_at_least"].items() if r in A))

    def arbiter_faults(self) -> None:
        """SIGKILL and SIGSTOP of the arbiter: the robots stop on their own permit timeout, and the
        arbiter itself records that stop (arbiter_restart at the restart after a kill,
        arbiter_stalled at the thaw after a stop): a robot without that record counts as an
        incident lost."""
        fc, b = self.fc, self.b
        for sig, cause in ((signal.SIGKILL, "arbiter_restart"), (signal.SIGSTOP, "arbiter_stalled")):
            name = "SIGKILL" if sig == signal.SIGKILL else "SIGSTOP"
            spec = FaultSpec(f"{name} arbiter", ALL, b.stop(b.permit_s), "robot's permit timeout")
            remove = None if sig == signal.SIGKILL else (lambda: fc.signal("arbiter", signal.SIGCONT))
            row = self.trial(spec, lambda sig=sig: fc.signal("arbiter", sig), remove, extra=lambda t0, end, cause=cause: self._stop_record(t0, end, cause))
            self._count_missing(row)

    def _stop_record(self, t0: int, end: int, cause: str) -> dict:
        w = self.window(t0, t0, end)
        recs = {r["robot"]: r for r in w.log_incidents.values() if r.get("cause") == cause and t0 <= int(r.get("detection_ns", 0)) <= end}
        moving = [r for r in ALL if moving_at(w.statuses, r, t0)]  # only a robot permitted at the fault is left stopped by it
        return {"stop_record_cause": cause, "stop_records_missing": missing_stop_records(w, moving, [cause]),
                "stop_records": {r: {"detection_ms": round((int(v["detection_ns"]) - t0) / 1e6, 1),
                                     "permit_withdrawn_ms": round((int(v["permit_withdrawn_ns"]) - t0) / 1e6, 1),
                                     "robot_stopped_ms": round((int(v["robot_stopped_ns"]) - t0) / 1e6, 1) if v.get("robot_stopped_ns") else None}
                                 for r, v in sorted(recs.items())}}

    @staticmethod
    def _count_missing(row: dict) -> None:
        missing = row.get("stop_records_missing", [])
        row["incidents_lost"] += len(missing)
        row["ok"] = bool(row["ok"] and not missing)

    def manual_resets(self, hold_s: float = 3.0) -> None:
        """Workstation A under manual reset (``resume = "manual"``, B auto): a stop must hold A
        stopped until an operator's signed reset is accepted, then A resumes, and the incident
        log names who reset it. Two faults: SIGSTOP of plc-blue's driver (A's stale detections)
        and SIGKILL of the arbiter (every robot stops; the restarted arbiter resumes B by itself
        and holds A for its restart interlock)."""
        fc, b = self.fc, self.b
        manual = tuple(r for r in ALL if fc.cell.resume_policy(r) == "manual")
        driver = f"driver-{SUPERVISED_SENSOR}"
        resets: dict[str, Any] = {}

        def hold_then_reset() -> None:
            time.sleep(hold_s)  # nothing may move A meanwhile: only the reset
            self._reset(manual, resets)

        def stop_driver_remove() -> None:
            fc.signal(driver, signal.SIGCONT)
            hold_then_reset()

        def kill_arbiter_remove() -> None:
            fc.wait_moving([r for r in ALL if r not in manual], self.recover_s)  # the restarted arbiter resumes the auto robots
            hold_then_reset()

        self._reset(manual, {})  # a started arbiter holds a manual robot until its first reset (restart interlock)
        for spec, inject, remove, hold, cause in (
            (FaultSpec(f"SIGSTOP {SUPERVISED_SENSOR}'s driver, A under manual reset (reset {hold_s:g} s after the driver is continued)", A,
                       b.stop(b.detections_s), "arbiter: stale detections"), lambda: fc.signal(driver, signal.SIGSTOP), stop_driver_remove, None, None),
            (FaultSpec("SIGKILL arbiter, A under manual reset, B auto (restart interlock)", ALL, b.stop(b.permit_s), "robot's permit timeout"),
             lambda: fc.signal("arbiter", signal.SIGKILL), kill_arbiter_remove, 0.0, "arbiter_restart"),
        ):
            resets.clear()

            def extra(t0: int, end: int, cause: str | None = cause) -> dict:
                out = self._manual_record(t0, end, manual, resets)
                return {**out, **(self._stop_record(t0, end, cause) if cause else {})}

            row = self.trial(spec, inject, remove, hold_s=hold, extra=extra)
            self._count_missing(row)
            policy_ok = all(v["ok"] for v in row["manual_recovery"].values()) and not row["resets_missing_from_log"]
            row["recovered_by_policy"] = policy_ok
            row["recovered"] = bool(row["recovered"] and policy_ok)
            row["ok"] = bool(row["ok"] and policy_ok)

    def _reset(self, robots: tuple[str, ...], resets: dict[str, Any], deadline_s: float = 20.0) -> None:
        """Reset each robot as OPERATOR (``plcsafe reset``'s request, signed with the operator's
        key), retrying while the arbiter refuses (clear frames, the stop not complete)."""
        from services.stop_arbiter.reset import operator_key, request_reset

        fc = self.fc
        key = operator_key(fc.cell, OPERATOR, None)
        opts = fc.client_opts(fc.operator_tls)
        t_end = time.monotonic() + deadline_s
        attempts: dict[str, list[str]] = {r: [] for r in robots}
        pending = list(robots)
        while pending and time.monotonic() < t_end:
            for robot in list(pending):
                reply = request_reset(fc.cell, opts, robot, OPERATOR, 3.0, key)
                attempts[robot].append("no reply" if reply is None else f"{'accepted' if reply.accepted else 'refused'}: {reply.reason}")
                if reply is not None and reply.accepted:
                    resets[robot] = reply.stamp_ns
                    pending.remove(robot)
            if pending:
                time.sleep(0.3)
        resets["attempts"] = attempts

    def _manual_record(self, t0: int, end: int, manual: tuple[str, ...], resets: dict[str, Any]) -> dict:
        from services.stop_arbiter.incidents import read_resets

        w = self.window(t0, t0, end)
        logged = [r for r in read_resets(self.fc.incident_log) if t0 <= int(r.get("stamp_ns", 0)) <= end]
        accepted = {r["robot"] for r in logged if r.get("accepted") and r.get("operator") == OPERATOR}
        return {"resume_manual": list(manual), "manual_recovery": {r: manual_recovery(w, r, resets.get(r)) for r in manual},
                "reset_accepted_ms": {r: round((resets[r] - t0) / 1e6, 1) for r in manual if r in resets},
                "reset_attempts": resets.get("attempts"), "resets_logged": [{k: r.get(k) for k in ("robot", "operator", "key_id", "accepted", "reason")} for r in logged],
                "resets_missing_from_log": sorted(set(manual) - accepted)}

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
            ("arbiter", self.arbiter_faults),
            ("router", lambda: (self.signal_faults("router", ALL, b.permit_s, "robot's permit timeout (timed from the simulator's log: the bus is down)", measure="log"),
                                self.router_restart())),
        ]
        for name, step in steps:
            if only is None or name in only:
                for _ in range(self.repeat):
                    step()


STEPS = ("driver", "planner", "netns", "clock", "disk", "flood", "slow", "sim", "arbiter", "router", "reset")


def sim_refused_total(run_dir: Path) -> dict[str, int]:
    """The permits the simulator refused over the whole run, by reason: the summary each of its
    runs logs at exit ("permit messages rejected {...}"), summed."""
    import ast
    import re

    total: dict[str, int] = {}
    for path in sorted((run_dir / "run" / "logs").glob("sim.log*")):
        for m in re.finditer(r"permit messages rejected (\{[^}]*\})", path.read_text(errors="replace")):
            for reason, n in ast.literal_eval(m.group(1)).items():
                total[reason] = total.get(reason, 0) + int(n)
    return total


def main(argv: list[str]) -> int:
    """``plcsafe bench faults``: every fault injected into the running cell, with its row."""
    from lab.probe import probe_record

    ap = argparse.ArgumentParser(prog="plcsafe bench faults", description=main.__doc__)
    ap.add_argument("--only", default="", help=f"comma list of: {','.join(STEPS)} (default: all)")
    ap.add_argument("--hold-s", type=float, default=1.5, help="how long a stopped process or a cut link is held (default 1.5 s: past the 1 s lease)")
    ap.add_argument("--recover-s", type=float, default=30.0, help="how long every robot may take to move again (default 30 s)")
    ap.add_argument("--repeat", type=int, default=1, help="inject each selected fault this many times (default 1)")
    ap.add_argument("--flood-rate", type=float, default=10000.0)
    ap.add_argument("--manual-hold-s", type=float, default=3.0, help="reset: how long A must stay stopped after the fault is removed before the operator resets it")
    ap.add_argument("--slow-window-s", type=float, default=8.0, help="safety-path timing window without and with the slow subscriber")
    ap.add_argument("--cell-budgets", action="store_true", help="the cell's own watchdog budgets (default: widened for one machine, as the demo)")
    ap.add_argument("--subnet", default="10.231.77.0", help="the private /30 of the veth pair (default 10.231.77.0)")
    ap.add_argument("--router-cfg", action="append", default=[], metavar="KEY:VALUE", help="a Zenoh setting for the router (repeatable), e.g. transport/link/tx/lease:300")
    ap.add_argument("--host-cfg", action="append", default=[], metavar="KEY:VALUE", help=f"a Zenoh setting for {NETNS_SENSOR}'s services in the namespace (repeatable)")
    ap.add_argument("--insecure", action="store_true", help="plain TCP, no certificates or access control (the flood then puts forged and replayed permits that only the robot side's signature check refuses)")
    ap.add_argument("--out", default="runs/bench-faults")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    only = {x for x in args.only.split(",") if x} or None
    if only and only - set(STEPS):
        ap.error(f"--only: unknown {sorted(only - set(STEPS))}; choose from {','.join(STEPS)}")

    def on_term(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    run_dir = (Path(args.out) / time.strftime("%Y%m%d-%H%M%S")).resolve()
    probe = probe_record()
    t_start = time.time()
    error = None
    cell_kw = dict(cell_budgets=args.cell_budgets, subnet=args.subnet, router_cfg=tuple(args.router_cfg), host_cfg=tuple(args.host_cfg), tls=not args.insecure)
    rows: list[dict[str, Any]] = []
    cells: list[dict[str, Any]] = []
    # the manual-reset rows run in a cell of their own (A under manual reset), after the others
    runs = [(run_dir, (), (only or set(STEPS)) - {"reset"}), (run_dir / "manual", A, (only or set(STEPS)) & {"reset"})]
    for cell_dir, manual, steps in runs:
        if not steps or error is not None:
            continue
        with FaultCell(cell_dir, manual=manual, **cell_kw) as fc:
            print(f"cell up ({cell_dir}); injecting faults", file=sys.stderr, flush=True)
            bench = Bench(fc, args.hold_s, args.recover_s)
            bench.repeat = args.repeat
            cells.append({"cell": fc.cell_path.name, "run_dir": str(cell_dir), "resume_manual": list(manual), "safety": bench.b.safety})
            try:
                if manual:
                    for _ in range(args.repeat):
                        bench.manual_resets(args.manual_hold_s)
                else:
                    bench.run(steps, args.flood_rate, args.slow_window_s)
            except RuntimeError as exc:  # a service or tool that did not come up: keep the rows so far
                error = str(exc)
                print(f"stopped early: {exc}", file=sys.stderr)
            finally:
                rows += bench.rows
        cells[-1]["sim_refused_permits"] = sim_refused_total(cell_dir)
    result = {
        "probe": probe, "probe_after": probe_record(), "loadavg": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t_start)),
        "seconds": round(time.time() - t_start, 1), "run_dir": str(run_dir), "bus": "tcp (--insecure)" if args.insecure else "mTLS + access control",
        "cell": cells[0]["cell"] if cells else None, "safety": cells[0]["safety"] if cells else None, "cells": cells,
        "rows": rows, "all_ok": error is None and all(r["ok"] for r in rows), "error": error,
    }
    (run_dir / "faults.json").write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
    else:
        for r in rows:
            print(f"{'ok ' if r['ok'] else 'BAD'} {r['fault'][:70]:70s} {str(r['affected_at_rest_ms_max']):>7} / {r['deadline_ms']:>6} ms  "
                  f"others {r['others_kept_moving']}  recovered {r['recovered']}  lost {r['incidents_lost']}")
        print(f"probe {probe['loop_3m_s']} s, load {os.getloadavg()}, run {run_dir}")
    return 0 if result["all_ok"] else 1
