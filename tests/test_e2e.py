"""End to end, every service as its own process through a local router (issue 8):

- a person walking into a robot's curtain stops that robot and not the robots of the other
  workstation, and it resumes after the person leaves;
- killing the driver of one sensor stops the robots it guards within the watchdog deadline,
  the supervisor restarts it, and they resume (auto-reset policy).

The drivers image at reduced resolution (decimated) to leave CPU for the rest on a 2-core
machine, and the cell runs with the demo's watchdog budgets for one machine (the whole cell's
processes share two cores); the physics and the logic are the same.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from common.bus import loopback
from common.config import load_cell
from conftest import free_port
from deploy.demo import ONE_MACHINE_SAFETY, SCENARIOS, Run, demo_stack_text, derive_cell
from deploy.observe import Observer, scenario_actor_kinds

CELL = load_cell("testbed")
SENSORS = [s.id for s in CELL.sensors]
A = {"gp4-a1", "gp4-a2"}
B = {"gp4-b1", "gp4-b2"}


def _start(tmp_path: Path, scenario: Path, decimate: int = 4) -> tuple[Run, int]:
    port = free_port()
    # --repeat: the scenario's actors come back every duration_s, so that a pass made while the
    # cell was still starting (robots stopped by its start-up watchdogs) is not the only one
    text = demo_stack_text(
        cell=str(derive_cell(CELL.path, tmp_path, **ONE_MACHINE_SAFETY)), router=f"tcp/127.0.0.1:{port}", scenario=str(scenario), sim_args=["--duration-s", "120", "--repeat"],
        planner_args={}, driver_args={s: ["--decimate", str(decimate)] for s in SENSORS},
        arbiter_args=["--incident-log", str(tmp_path / "incidents.jsonl")], sensors=SENSORS, with_reconstructor=False,
        tls_dir=str(tmp_path / "pki"))  # as deployed: mTLS, each service allowed only its own keys
    run = Run(text, tmp_path, port)
    run.start()
    try:
        run.wait_ready(150)
    except RuntimeError:
        run.stop()  # leave no services behind a failed start
        raise
    return run, port


def _pump_until(obs: Observer, pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        obs.pump(0.05)
        if pred():
            return True
    return pred()


def _running(obs: Observer, robots: set[str]) -> bool:
    return all(obs.state.get(r, ("",))[0] == "RUNNING" for r in robots)


@pytest.mark.subprocess
def test_person_walking_in_stops_that_robot_only_and_it_resumes(tmp_path):
    scenario = SCENARIOS / "walk.toml"
    run, port = _start(tmp_path, scenario)
    try:
        with Observer(CELL, loopback(port, tls_dir=run.observer_tls), actor_kinds=scenario_actor_kinds(str(scenario))) as obs:
            assert _pump_until(obs, lambda: _running(obs, A), 30), obs.state  # guarded and moving first
            running_ns = time.time_ns()
            # A stop for the walker: its own intrusion incident, or (when a watchdog of this loaded
            # machine already held the robot stopped) the intrusion among the causes holding it.
            # A sensor that sees the approach stops the arm before the walker reaches its zone
            # (the curtain lies outside the zone by the arm's speed term), so the ground-truth zone
            # entry may never come; the hits must lie on the walker.
            held_by_intrusion: set[str] = set()

            def stopped_for_walker() -> bool:
                held_by_intrusion.update(r for r in A if "intrusion" in obs.state.get(r, ("", ""))[1])
                own = any(i.cause == "intrusion" and i.robot in A and i.permit_withdrawn_ns >= running_ns for i in obs.rec.incidents.values())
                return bool(held_by_intrusion) or own

            assert _pump_until(obs, stopped_for_walker, 30), ("no stop for the walker", obs.state)
            # (the observer records a Detection once the world of its capture time has come)
            assert _pump_until(obs, lambda: any(d.actor_hits.get("walker") for d in obs.rec.detections.get("plc-blue", [])), 5), \
                "stopped, but no plc-blue frame had hits on the walker"
            assert {e.robot for e in obs.rec.intrusions} <= A
            # ... and then, once the walker has left, the robots of workstation A run again
            assert _pump_until(obs, lambda: _running(obs, A), 25)
            intrusion_stops = [i for i in obs.rec.incidents.values() if i.cause == "intrusion"]
            assert not any(i.robot in B for i in intrusion_stops)
            mine = [i for i in intrusion_stops if i.robot in A and i.permit_withdrawn_ns >= running_ns]
            if mine:
                first = min(mine, key=lambda i: i.permit_withdrawn_ns)
                assert first.hit_points_world.shape[0] > 0
            else:
                assert held_by_intrusion
    finally:
        run.stop()


@pytest.mark.subprocess
def test_killing_a_driver_stops_its_robots_and_the_restart_resumes_them(tmp_path):
    run, port = _start(tmp_path, SCENARIOS / "empty.toml")
    try:
        with Observer(CELL, loopback(port, tls_dir=run.observer_tls)) as obs:
            assert _pump_until(obs, lambda: _running(obs, A | B), 40), obs.state
            driver = next(c for c in run.supervisor.children if c.name == "driver-plc-blue")
            killed_ns = time.time_ns()
            os.kill(driver.proc.pid, signal.SIGKILL)
            deadline_s = ONE_MACHINE_SAFETY["detection_deadline_frames"] / CELL.sensor("plc-blue").fps
            heartbeat_s = 1.0 / CELL.safety.permit_rate_hz

            def stopped_a() -> bool:
                return {i.robot for i in obs.rec.incidents.values() if i.permit_withdrawn_ns >= killed_ns} >= A

            assert _pump_until(obs, stopped_a, 5)
            stops = [i for i in obs.rec.incidents.values() if i.robot in A and i.permit_withdrawn_ns >= killed_ns]
            assert {i.robot for i in stops} == A
            # within the detection deadline (or the liveliness loss) plus one heartbeat, and some scheduling slack
            assert min(i.permit_withdrawn_ns for i in stops) - killed_ns <= (deadline_s + heartbeat_s + 0.1) * 1e9
            assert not any(i.robot in B and i.permit_withdrawn_ns >= killed_ns for i in obs.rec.incidents.values())
            # the supervisor restarts the driver; the robots resume (auto reset)
            assert _pump_until(obs, lambda: driver.restarts >= 1 and driver.ready, 60), run.status()
            assert _pump_until(obs, lambda: _running(obs, A), 30), obs.state
    finally:
        run.stop()
