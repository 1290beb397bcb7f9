"""Real-time scheduling for the processes on the safety path (planner, driver, arbiter, the
robot side, the router): ``--realtime-priority N`` puts a process under SCHED_FIFO so that a
reconstructor or a viewer on the same cores can never delay a stop.

Set it before the Zenoh session opens, so the session's threads inherit it. Under systemd the
units can do the same with CPUSchedulingPolicy=fifo (deploy/systemd).
"""

from __future__ import annotations

import argparse
import logging
import os

log = logging.getLogger("plcsafe.realtime")


def add_realtime_arg(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The standard ``--realtime-priority N`` flag (0 = normal scheduling)."""
    parser.add_argument("--realtime-priority", type=_priority, default=0, metavar="N",
                        help="run under SCHED_FIFO at priority N (1-99; needs CAP_SYS_NICE or an rtprio limit); 0 = normal scheduling (default)")
    return parser


def _priority(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value}: must be 0..99")
    return value


def set_realtime(priority: int) -> str | None:
    """Put this process under SCHED_FIFO at priority (1..99). Returns None on success, else why
    not (the caller logs it and runs on with normal scheduling)."""
    if priority <= 0:
        return None
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this platform"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        return f"cannot set SCHED_FIFO priority {priority}: {exc} (needs CAP_SYS_NICE or an rtprio limit)"
    return None


def apply_realtime(priority: int, who: str) -> bool:
    """set_realtime with the outcome logged; True when the process now runs under SCHED_FIFO."""
    if priority <= 0:
        return False
    problem = set_realtime(priority)
    if problem:
        log.warning("%s: %s; running with normal scheduling", who, problem)
        return False
    log.info("%s: running under SCHED_FIFO priority %d", who, priority)
    return True


def settle_heap() -> None:
    """Call once a service's long-lived state is built: collect, then freeze what is left out of
    the garbage collector's reach, so a full collection in the middle of a frame or a stop never
    walks the models, buffers and sessions that live as long as the process."""
    import gc

    gc.collect()
    gc.freeze()
