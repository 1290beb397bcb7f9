"""The stall probe sees a stall of its own process (SIGSTOP for 80 ms) and reports it."""

from __future__ import annotations

import os
import signal
import time

from lab.stallprobe import StallProbe, StallReport


def test_a_stopped_probe_reports_the_stall_it_lived_through():
    with StallProbe() as probe:
        time.sleep(0.1)
        before = time.perf_counter_ns()
        os.kill(probe._proc.pid, signal.SIGSTOP)
        time.sleep(0.08)
        os.kill(probe._proc.pid, signal.SIGCONT)
        after = time.perf_counter_ns()
        time.sleep(0.05)
    report = probe.report
    assert report is not None and report.duration_s > 0.2
    long = [(a, b) for a, b in report.stalls if b - a > 60_000_000]
    assert long, report.stalls
    a, b = long[0]
    assert before - 5_000_000 <= a and b <= after + 50_000_000  # where it happened, on the same clock
    assert report.overlaps(before, after)
    assert report.rate_per_s(0.05) >= 1 / report.duration_s


def test_report_arithmetic():
    r = StallReport([(100, 200), (1_000, 30_000_000)], duration_s=2.0, fifo=True)
    assert r.overlaps(150, 160) and r.overlaps(0, 101) and not r.overlaps(200, 900)
    assert r.rate_per_s(0.005) == 0.5  # one stall over 5 ms in 2 s
    assert r.summary()["machine_stall_max_ms"] == 30.0
