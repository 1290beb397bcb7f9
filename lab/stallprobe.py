"""How often the machine itself stalls, measured beside a benchmark.

On a shared virtual machine the hypervisor takes the CPUs away now and then: a process that
only sleeps 2 ms at a time, under SCHED_FIFO above everything else, wakes up 5-100 ms late a
few times a second. No scheduling inside the machine can prevent it, and a latency trial that
overlaps such a stall takes at least as long as the stall. A benchmark that reports a tail
(p99) runs this probe beside its trials so the report can say how much of the tail the machine
made.

``StallProbe`` starts ``python -m lab.stallprobe`` as a subprocess (its own process: a
thread would need this process's GIL to wake up), stops it with SIGTERM and returns the stalls
it saw as ``(from_ns, to_ns)`` intervals of ``time.perf_counter_ns`` (CLOCK_MONOTONIC: the same
clock in every process of the machine). The probe only sees the CPU it runs on at the time:
its count is a lower bound on the machine's stalls.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

PERIOD_S = 0.002  # the probe's sleep
THRESHOLD_S = 0.002  # woke this much later than asked: a stall
PRIORITY = 50  # above every service and benchmark here (they use 10-30)


@dataclass(frozen=True)
class StallReport:
    """What the probe saw: stall intervals (perf_counter_ns) over ``duration_s``."""

    stalls: list[tuple[int, int]]
    duration_s: float
    fifo: bool  # the probe ran under SCHED_FIFO (else its own scheduling adds lateness)

    def rate_per_s(self, over_s: float) -> float:
        """Stalls longer than over_s per second."""
        return sum(1 for a, b in self.stalls if (b - a) / 1e9 > over_s) / max(self.duration_s, 1e-9)

    def overlaps(self, start_ns: int, end_ns: int) -> bool:
        """Whether a stall the probe saw overlaps [start_ns, end_ns]."""
        return any(a < end_ns and b > start_ns for a, b in self.stalls)

    def summary(self) -> dict:
        return {
            "machine_stalls_over_5ms_per_s": round(self.rate_per_s(0.005), 2),
            "machine_stalls_over_20ms_per_s": round(self.rate_per_s(0.020), 2),
            "machine_stall_max_ms": round(max(((b - a) / 1e6 for a, b in self.stalls), default=0.0), 1),
            "machine_probe_fifo": self.fifo,
        }


class StallProbe:
    """``with StallProbe() as probe: ...`` then ``probe.report``."""

    def __init__(self, priority: int = PRIORITY):
        self.priority = priority
        self.report: StallReport | None = None
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> "StallProbe":
        self._proc = subprocess.Popen([sys.executable, "-m", "lab.stallprobe", "--priority", str(self.priority)],
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self._proc.stdout.readline()  # "ready": it is sleeping on its period now
        if line.strip() != "ready":
            raise RuntimeError("the stall probe did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        proc = self._proc
        if proc is None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return
        try:
            data = json.loads(out)
        except ValueError:
            return
        self.report = StallReport([tuple(s) for s in data["stalls"]], data["duration_s"], data["fifo"])


def _run(priority: int) -> int:
    fifo = False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except (OSError, AttributeError, ValueError):
        pass
    stop = False

    def on_term(_sig: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    stalls: list[tuple[int, int]] = []
    threshold_ns = int(THRESHOLD_S * 1e9)
    began = time.perf_counter_ns()
    print("ready", flush=True)
    while not stop:
        due = time.perf_counter_ns() + int(PERIOD_S * 1e9)
        time.sleep(PERIOD_S)
        woke = time.perf_counter_ns()
        if woke - due > threshold_ns:
            stalls.append((due, woke))
    print(json.dumps({"stalls": stalls, "duration_s": (time.perf_counter_ns() - began) / 1e9, "fifo": fifo}), flush=True)
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m lab.stallprobe", description="Sleep 2 ms at a time and record every wake-up more than 2 ms late (stdout: JSON on SIGTERM).")
    ap.add_argument("--priority", type=int, default=PRIORITY)
    sys.exit(_run(ap.parse_args().priority))
