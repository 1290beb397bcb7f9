"""A machine-speed probe printed beside every absolute figure a benchmark reports.

These machines vary 3-4x from day to day, so an absolute time means little alone: the probe
times a fixed pure-Python loop (3 M iterations) so that two runs on different days can be set
side by side: compare figures only in proportion to it, or side by side in one run.
"""

from __future__ import annotations

import time

PROBE_ITERATIONS = 3_000_000


def machine_speed_s(iterations: int = PROBE_ITERATIONS, repeats: int = 3) -> float:
    """Seconds for the fixed loop, the fastest of ``repeats`` runs (the least disturbed)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        total = 0
        for i in range(iterations):
            total += i
        best = min(best, time.perf_counter() - start)
    return best


def probe_record() -> dict[str, float | int]:
    """The probe as a JSON-ready record: ``{"loop_3m_s": ..., "iterations": ...}``."""
    return {"loop_3m_s": round(machine_speed_s(), 4), "iterations": PROBE_ITERATIONS}
