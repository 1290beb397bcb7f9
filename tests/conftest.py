"""Shared fixtures: an in-process Zenoh router on a free loopback port, multicast scouting off.

Every test that touches the bus connects clients to ``router`` (127.0.0.1 only); nothing is
ever sent to another address.
"""

from __future__ import annotations

import time

import os

import pytest
import zenoh
from hypothesis import settings

from common.bus import ZenohOptions, free_loopback_port, loopback, zenoh_config


# The suite's property tests draw the same examples on every run ("ci", the default), so `make
# test` on a commit passes or fails the same way every time; HYPOTHESIS_PROFILE=explore draws
# new random examples on each run, to hunt for the cases the fixed ones miss.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    return free_loopback_port()


class Router:
    """An in-process router; ``client()`` gives the options for a session attached to it."""

    def __init__(self, port: int):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(zenoh_config(loopback(port, mode="router")))

    def client(self) -> ZenohOptions:
        return loopback(self.port)

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Build the planner's and the arbiter's compiled kernels once, in this process, before any
    test: numba keeps them in its disk cache, so the services the subprocess tests start load
    them instead of each compiling them at once (seconds each on a fresh clone)."""
    from common.config import load_cell
    from services.curtain_planner.core import CurtainPlanner
    from services.stop_arbiter.core import Arbiter

    cell = load_cell("testbed")
    for sensor in cell.sensors:
        CurtainPlanner.from_cell(cell, sensor.id)
    Arbiter(cell, time.time_ns())


@pytest.fixture
def router():
    """A fresh router per test (a function-scoped fixture keeps tests independent)."""
    r = Router(free_port())
    try:
        yield r
    finally:
        r.close()


def wait_until(predicate, timeout_s: float = 5.0, period_s: float = 0.01) -> bool:
    """Poll predicate until it is true or the deadline passes; returns the last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
