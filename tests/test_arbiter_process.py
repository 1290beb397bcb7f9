"""Subprocess end-to-end tests of the stop arbiter: SIGKILL with testbed_sim running, restart
interlock, and the incident log surviving a kill right after a stop.

Processes start as ``[sys.executable, "-m", ...]`` from the repository root and are always
killed in a ``finally``; readiness is a liveliness token, waited for with a deadline.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import wait_for_liveliness, zenoh_config
from common.config import load_cell
from conftest import wait_until
from services.stop_arbiter.incidents import alive_path, read_alive, read_incidents
from services.stop_arbiter.reset import request_reset
from test_arbiter_support import NEAR_A1_ONLY, Feeder, base_cell, cell_file, make_keys

ROOT = Path(__file__).resolve().parents[1]
ALL = ("gp4-a1", "gp4-a2", "gp4-b1", "gp4-b2")

pytestmark = pytest.mark.subprocess


def _start(module: str, args: list[str], log_path: Path) -> subprocess.Popen:
    out = open(log_path, "ab")
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _wait_alive(router, key: str, timeout_s: float = 20.0) -> bool:
    session = zenoh.open(zenoh_config(router.client()))
    try:
        return wait_for_liveliness(session, key, timeout_s)
    finally:
        session.close()


def _reset_all(cell, opts, robots, key, deadline_s: float = 15.0) -> None:
    """Reset every robot, retrying while the arbiter still refuses (clear frames, stopping)."""
    pending = set(robots)
    deadline = time.monotonic() + deadline_s
    last = {}
    while pending and time.monotonic() < deadline:
        for robot in sorted(pending):
            reply = request_reset(cell, opts, robot, "pytest", 2.0, key)
            last[robot] = reply
            if reply is not None and reply.accepted:
                pending.discard(robot)
        if pending:
            time.sleep(0.2)
    assert not pending, {r: last.get(r) for r in pending}


def _wide_cell(tmp_path, **kw):
    """The test cell with widened deadlines: its file and the Cell, with the testbed's robot models."""
    path = cell_file(tmp_path, wide=True, **kw)
    cell = load_cell(path)
    cell.__dict__["robot_models"] = base_cell().robot_models
    return path, cell


def _start_arbiter(router, cell, args: list[str], tmp_path) -> subprocess.Popen:
    """The arbiter as a process on the router, once its liveliness token is up."""
    arbiter = _start("services.stop_arbiter", [*args, *router.client().to_argv()], tmp_path / "arbiter.log")
    assert _wait_alive(router, cell.keys.alive("stop_arbiter", "main")), (tmp_path / "arbiter.log").read_text()
    return arbiter


def test_sigkill_stops_every_robot_and_a_restart_under_manual_reset_resumes_none(router, tmp_path):
    keydir = make_keys(tmp_path)
    operator, _ = keydir.issue_operator_key("pytest")
    path, cell = _wide_cell(tmp_path, resume="manual", keys_dir=keydir.path)
    opts = router.client()
    zflags = [*opts.to_argv()]
    arbiter_args = ["--cell", path, "--incident-log", str(tmp_path / "inc.jsonl"), "--log-level", "WARNING", *zflags]
    sim = arbiter = None
    with Feeder(cell, opts, robots=False) as feeder:
        try:
            sim = _start("services.testbed_sim", ["--cell", path, "--scenario", "empty", "--log-level", "WARNING", *zflags], tmp_path / "sim.log")
            arbiter = _start("services.stop_arbiter", arbiter_args, tmp_path / "arbiter.log")
            assert _wait_alive(router, cell.keys.alive("testbed_sim", "main")), (tmp_path / "sim.log").read_text()
            assert _wait_alive(router, cell.keys.alive("stop_arbiter", "main")), (tmp_path / "arbiter.log").read_text()
            _reset_all(cell, opts, ALL, operator)
            assert wait_until(lambda: all(feeder.mode(r) == "moving" for r in ALL), 10), [feeder.mode(r) for r in ALL]

            arbiter.send_signal(signal.SIGKILL)
            killed_ns = time.time_ns()
            arbiter.wait(5)
            assert wait_until(lambda: all(feeder.mode(r) in ("stopping", "stopped") for r in ALL), 5)
            timeout_ns = int(cell.safety.permit_timeout_s * 1e9)
            with feeder.lock:
                statuses = list(feeder.statuses)
            for robot in ALL:
                first_stop = next(s for s in statuses if s.robot == robot and s.mode != "moving" and s.stamp_ns > killed_ns - timeout_ns)
                assert first_stop.stamp_ns <= killed_ns + timeout_ns, (robot, (first_stop.stamp_ns - killed_ns) / 1e6)
            assert wait_until(lambda: all(feeder.mode(r) == "stopped" for r in ALL), 5)

            restarted_ns = time.time_ns()
            arbiter = _start("services.stop_arbiter", arbiter_args, tmp_path / "arbiter.log")
            assert _wait_alive(router, cell.keys.alive("stop_arbiter", "main"))
            # Inputs are all good again, but a restarted arbiter under manual reset permits nothing.
            assert wait_until(lambda: all("awaiting manual reset" in feeder.permits[r].reason and feeder.permits[r].stamp_ns > restarted_ns for r in ALL), 10)
            with feeder.lock:
                after = [p for _, p in feeder.permit_log if p.stamp_ns > restarted_ns]
            assert after and not any(p.allowed for p in after)
            assert all(feeder.mode(r) == "stopped" for r in ALL)

            # The restarted arbiter found the previous run's alive record not clean: the stop that
            # death caused is in the log, one incident per robot permitted then, completed once
            # the robot reported stopped.
            log_path = tmp_path / "inc.jsonl"
            restart = lambda: {r["robot"]: r for r in read_incidents(log_path).values() if r["cause"] == "arbiter_restart"}  # noqa: E731
            assert wait_until(lambda: set(restart()) == set(ALL) and all(r["robot_stopped_ns"] for r in restart().values()), 10), restart()
            for record in restart().values():
                assert killed_ns - 1_500_000_000 < record["permit_withdrawn_ns"] <= killed_ns  # last known alive: at most a state period before
                assert restarted_ns < record["detection_ns"] <= record["robot_stopped_ns"]
            starts = [json.loads(line) for line in log_path.read_text().splitlines() if '"arbiter_start"' in line]
            assert [s["previous_exit"] for s in starts] == [None, "unclean"] and starts[1]["previous"]["pid"] != starts[1]["pid"]

            _reset_all(cell, opts, ["gp4-b2"], operator)
            assert wait_until(lambda: feeder.mode("gp4-b2") == "moving", 5)
            assert all(feeder.mode(r) == "stopped" for r in ALL[:3])
        finally:
            _stop(arbiter)
            _stop(sim)


def test_incident_log_holds_the_stop_after_a_sigkill_right_after_it(router, tmp_path):
    path, cell = _wide_cell(tmp_path)
    opts = router.client()
    log_path = tmp_path / "inc.jsonl"
    arbiter = None
    with Feeder(cell, opts) as feeder:
        try:
            arbiter = _start_arbiter(router, cell, ["--cell", path, "--incident-log", str(log_path), "--log-level", "WARNING"], tmp_path)
            assert wait_until(lambda: all(feeder.holds_permit(r) for r in ALL), 15)
            feeder.hits["plc-blue"] = np.array([NEAR_A1_ONLY])
            # The Incident goes on the bus only after its line is fsync-ed: kill on first sight.
            assert wait_until(lambda: feeder.incidents, 5, period_s=0.001)
            arbiter.send_signal(signal.SIGKILL)
            arbiter.wait(5)
            incident = feeder.incidents[0]
        finally:
            _stop(arbiter)
    records = read_incidents(log_path)
    assert list(records) == [incident.incident_id]
    record = records[incident.incident_id]
    assert record["robot"] == "gp4-a1" and record["cause"] == "intrusion" and record["sensor"] == "plc-blue"
    assert 0 < record["first_hit_capture_ns"] < record["detection_ns"] <= record["permit_withdrawn_ns"]
    assert record["permit_withdrawn_ns"] == incident.permit_withdrawn_ns
    assert np.allclose(record["hit_points_world"], [NEAR_A1_ONLY])


def test_sigterm_withdraws_every_permit_and_exits_cleanly(router, tmp_path):
    path, cell = _wide_cell(tmp_path)
    opts = router.client()
    arbiter = None
    with Feeder(cell, opts) as feeder:
        try:
            arbiter = _start_arbiter(router, cell, ["--cell", path, "--incident-log", str(tmp_path / "inc.jsonl")], tmp_path)
            assert wait_until(lambda: all(feeder.holds_permit(r) for r in ALL), 15)
            arbiter.send_signal(signal.SIGTERM)
            assert arbiter.wait(5) == 0
            assert wait_until(lambda: all(not feeder.permits[r].allowed for r in ALL), 2)
            assert all(feeder.permits[r].reason == "arbiter shutting down" for r in ALL)
        finally:
            _stop(arbiter)
    alive = read_alive(alive_path(tmp_path / "inc.jsonl"))
    assert alive["clean"] and alive["pid"] == arbiter.pid
    events = [json.loads(line)["event"] for line in (tmp_path / "inc.jsonl").read_text().splitlines()]
    assert events[0] == "arbiter_start" and events[-1] == "arbiter_exit"


def test_sigstop_past_the_robots_rest_stops_them_with_a_record_and_they_resume_as_after_any_stop(router, tmp_path):
    path, cell = _wide_cell(tmp_path)
    opts = router.client()
    log_path = tmp_path / "inc.jsonl"
    arbiter = None
    with Feeder(cell, opts) as feeder:
        try:
            arbiter = _start_arbiter(router, cell, ["--cell", path, "--incident-log", str(log_path), "--log-level", "WARNING"], tmp_path)
            assert wait_until(lambda: all(feeder.holds_permit(r) for r in ALL), 15)
            s = cell.safety
            arbiter.send_signal(signal.SIGSTOP)
            time.sleep(s.permit_timeout_s + s.robot_stopping_time_s + 0.3)  # the fault itself: frozen past the robots' rest
            thawed_ns = time.time_ns()
            arbiter.send_signal(signal.SIGCONT)
            stalled = lambda: {i.robot: i for i in feeder.incidents if i.cause == "arbiter_stalled"}  # noqa: E731
            assert wait_until(lambda: set(stalled()) == set(ALL), 5), [(i.robot, i.cause) for i in feeder.incidents]
            with feeder.lock:
                first = {r: next(p for _, p in feeder.permit_log if p.robot == r and p.stamp_ns >= thawed_ns) for r in ALL}
            assert not any(p.allowed for p in first.values())  # the first permit after the thaw is a stop
            assert wait_until(lambda: all(feeder.holds_permit(r) for r in ALL), 10)  # auto: resumed as after any stop
        finally:
            _stop(arbiter)
    logged = {r["robot"] for r in read_incidents(log_path).values() if r["cause"] == "arbiter_stalled"}
    assert logged == set(ALL)


def test_the_benchmark_runs_and_reports_its_json_names():
    out = subprocess.run(
        [sys.executable, "-m", "plcsafe", "bench", "arbiter", "--trials", "5", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["trials"] == 5
    assert 0 < result["p50_ms"] <= result["p99_ms"] <= result["max_ms"]
