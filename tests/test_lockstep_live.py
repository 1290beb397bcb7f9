"""Lockstep and live agree: the walk-in (deploy/scenarios/walk.toml) stops the same robots when
every service runs as its own process through a router as when their cores run in virtual time."""

from __future__ import annotations

import time

import pytest

from common.bus import loopback
from deploy.demo import SCENARIOS
from deploy.observe import Observer, scenario_actor_kinds
from lab.lockstep import run_report
from test_e2e import A, CELL, _pump_until, _running, _start


@pytest.mark.subprocess
def test_lockstep_and_live_walk_in_agree_on_which_robots_stopped(tmp_path):
    scenario = SCENARIOS / "walk.toml"
    report = run_report(CELL, str(scenario), tmp_path / "lockstep", decimate=4)
    in_lockstep = {t["robot"] for t in report["trials"]}
    assert in_lockstep and in_lockstep <= A and not report["intrusions_missed"]

    run, port = _start(tmp_path / "live", scenario)  # decimation 4 too; the actors come back every 12 s
    try:
        with Observer(CELL, loopback(port, tls_dir=run.observer_tls), actor_kinds=scenario_actor_kinds(str(scenario))) as obs:
            assert _pump_until(obs, lambda: _running(obs, A), 30), obs.state
            running_ns = time.time_ns()
            held: set[str] = set()  # robots the walker's hits hold stopped (a stop already held for a watchdog counts)

            def stops() -> set[str]:
                held.update(r.id for r in CELL.robots if "intrusion" in obs.state.get(r.id, ("", ""))[1])
                return held | {i.robot for i in obs.rec.incidents.values() if i.cause == "intrusion" and i.permit_withdrawn_ns >= running_ns}

            assert _pump_until(obs, lambda: bool(stops()), 30), ("no stop for the walker", obs.state)
            _pump_until(obs, lambda: False, 2.5)  # the rest of this pass (the other arm stops a little later, or not)
            assert stops() == in_lockstep, (stops(), in_lockstep)
    finally:
        run.stop()
