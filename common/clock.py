"""The wall clock of every stamp on the wire, in ns (and its test-only offset).

Kept apart from common/bus.py so that the runtime's wall clock and the bus read the same clock
without the runtime's clock importing Zenoh.
"""

from __future__ import annotations

import logging
import os
import threading
import time

log = logging.getLogger("plcsafe.clock")

# Test only: with PLCSAFE_TEST_CLOCK_OFFSET_FILE set, now_ns() adds the integer (ns) that file
# holds, re-read every 10 ms on a daemon thread. `plcsafe bench faults` steps one host's wall clock
# this way: CLOCK_REALTIME cannot be given a namespace of its own (a time namespace offsets only
# CLOCK_MONOTONIC and CLOCK_BOOTTIME), and stepping the machine's clock would step every host.
# Never set in a deployment (docs/reliability.md).
TEST_CLOCK_ENV = "PLCSAFE_TEST_CLOCK_OFFSET_FILE"
_clock_offset_ns = 0


def now_ns() -> int:
    """Wall-clock time, ns (the clock of every stamp on the wire)."""
    return time.time_ns() + _clock_offset_ns


def _follow_test_clock(path: str) -> None:
    global _clock_offset_ns
    while True:
        try:
            with open(path) as f:
                _clock_offset_ns = int(f.read().strip() or 0)
        except (OSError, ValueError):
            pass  # keep the last offset while the file is rewritten
        time.sleep(0.01)


if os.environ.get(TEST_CLOCK_ENV):
    log.warning("test clock: now_ns() follows the offset in %s (never in a deployment)", os.environ[TEST_CLOCK_ENV])
    threading.Thread(target=_follow_test_clock, args=(os.environ[TEST_CLOCK_ENV],), name="test-clock", daemon=True).start()
