"""The observer as a runtime service: the simulated cell and the observer, both unchanged
services, in memory on a virtual clock; and ``plcsafe observe`` against a router."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

from common.bus import Bus, wait_for_liveliness
from common.config import load_cell
from common.runtime import Runtime, VirtualClock
from common.runtime.memory import MemoryBus, MemoryTransport, lockstep
from deploy.observe import Observer
from deploy.observer_node import ObserverService
from services.testbed_sim.node import SimOptions, SimService
from services.testbed_sim.scenario import parse_scenario

ROOT = Path(__file__).resolve().parent.parent
T0 = 1_800_000_000_000_000_000


def test_the_observer_records_the_simulated_cell_in_virtual_time():
    cell = load_cell("testbed")
    scenario = parse_scenario({"seed": 1, "duration_s": 5.0, "actors": [
        {"id": "p", "kind": "person", "start_s": 0.0, "path_m": [[2.6, 1.2], [2.6, 2.2]], "speed_mps": 1.5},
    ]})
    clock = VirtualClock(T0)
    mem = MemoryBus(clock)
    observer = Observer(cell, None)  # type: ignore[arg-type]  # never opens a bus of its own here
    sim = SimService(cell, scenario, SimOptions(status_rate_hz=10.0, world_rate_hz=50.0, duration_s=2.0), start_ns=T0)
    with Runtime(ObserverService(cell, observer), MemoryTransport(mem, cell.keys), clock) as o, \
            Runtime(sim, MemoryTransport(mem, cell.keys), clock) as s:
        lockstep([o, s], clock, until_ns=T0 + 3_000_000_000)
        assert clock.now_ns() == T0 + 2_000_000_000  # the sim's end timer stopped the run
    rec = observer.rec
    assert rec.started_ns == T0 and rec.ended_ns == T0 + 2_000_000_000
    # no arbiter, no permit: every robot reported stopped, 10 times a second of virtual time
    for r in cell.robots:
        modes = [m for _, m, _ in rec.statuses[r.id]]
        assert set(modes) == {"stopped"} and 20 <= len(modes) <= 22
        assert all(T0 <= t <= T0 + 2_000_000_000 for t, _, _ in rec.statuses[r.id])
    assert rec.actor_kinds.get("p") is not None  # the walker came in through the world states


def test_plcsafe_observe_comes_up_and_writes_its_report_on_sigterm(router, tmp_path):
    cell = load_cell("testbed")
    proc = subprocess.Popen([sys.executable, "-m", "plcsafe", "observe", "--id", "t", "--out", str(tmp_path),
                             "--connect", router.endpoint, "--no-multicast-scouting", "--log-level", "WARNING"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with Bus(router.client(), cell.keys, "test", "o") as bus:
            assert wait_for_liveliness(bus.session, cell.keys.alive("observer", "t"), 30.0), proc.stderr.read() if proc.poll() is not None else "no token"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.stderr.read()
        assert (tmp_path / "report.json").exists() and (tmp_path / "report.md").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
