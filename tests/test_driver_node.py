"""The driver on the bus: in-process against a router, and as a process (liveliness, fault, SIGTERM)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.bus import SAFETY, Bus, Shutdown, now_ns, wait_for_liveliness
from common.config import load_cell
from common.messages import Detection, Health, SafetyCurtain, Shape, WorldState
from common.sensor import SensorModel
from services.plc_driver.devices.sim import SimDevice
from common.runtime import run
from services.plc_driver.node import DriverService
from services.plc_driver.scheduler import planar_ranges

ROOT = Path(__file__).resolve().parent.parent
TESTBED = ROOT / "deploy" / "cells" / "testbed.toml"
SENSOR = "plc-blue"


@pytest.fixture(scope="module")
def cell_path(tmp_path_factory):
    text = re.sub(r"columns = \[\d+, \d+\]", "columns = [488, 512]", TESTBED.read_text())
    path = tmp_path_factory.mktemp("cell") / "testbed.toml"
    path.write_text(text)
    return path


def make_curtain(model, seq, owner=1):
    w = model.width
    return SafetyCurtain(
        stamp_ns=now_ns(), seq=seq, sensor=SENSOR, ranges_m=planar_ranges(model, 2.2).astype(np.float32),
        owners=np.full(w, owner, dtype=np.int16), robots=["gp4-a1", "gp4-a2"], joint_stamps_ns=[0, 0],
        margin_m=0.3, plan_ns=0, feasible=True,
    )


def person_world(model):
    """A standing body (a capsule) in front of the static scene, where the 2.2 m curtain cuts it."""
    pose = np.eye(4)
    pose[:3, 3] = model.to_world(np.array([[0.05, -0.9, 2.3]]))[0]
    return WorldState(stamp_ns=now_ns(), seq=1, sim_time_ns=0, robots=[], positions=[],
                      shapes=[Shape(owner="person", kind="capsule", world_from_shape=pose, size_m=[0.18, 1.2, 0.0], reflectance=0.5)])


def collect(bus, sub, until, timeout_s=5.0):
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for r in bus.poll(0.05):
            if r.sub is sub and r.message is not None:
                got.append(r.message)
        if until(got):
            break
    return got


def test_curtain_in_detections_out_at_the_frame_rate(router, cell_path):
    cell = load_cell(cell_path)
    keys = cell.keys
    model = SensorModel.from_config(cell.sensor(SENSOR))
    dev = SimDevice(model, cell, seed=1, decimate=4)
    shutdown = Shutdown(install=False)
    ready = threading.Event()
    th = threading.Thread(target=run, args=(DriverService(cell, SENSOR, dev), router.client()), kwargs=dict(shutdown=shutdown, ready=ready), daemon=True)
    th.start()
    try:
        assert ready.wait(10)
        with Bus(router.client(), keys, "test_planner", "t") as bus:
            det_sub = bus.subscribe(keys.detections(SENSOR))
            health_sub = bus.subscribe(keys.health(SENSOR))
            cur_pub = bus.publisher(keys.curtain(SENSOR), SAFETY)
            world_pub = bus.publisher(keys.sim_world, SAFETY)
            assert wait_for_liveliness(bus.session, keys.alive("plc_driver", SENSOR), 5.0)
            time.sleep(0.3)  # declarations propagate through the router
            world_pub.put(person_world(model))
            seq = 40
            got: list = []
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline:
                seq += 1
                cur_pub.put(make_curtain(model, seq))
                got += [r.message for r in bus.poll(0.02) if r.sub is det_sub and isinstance(r.message, Detection)]
                if sum(1 for d in got if d.curtain_seq > 40 and d.points_world.shape[0]) >= 30:
                    break
            dets = [d for d in got if d.curtain_seq > 40]
            assert len(dets) >= 30
            with_hits = [d for d in dets if d.points_world.shape[0]]
            assert with_hits and all(np.all(d.owners == 1) for d in with_hits)
            assert all(d.robots == ["gp4-a1", "gp4-a2"] and d.curtain_seq <= seq for d in dets)
            assert all(d.healthy for d in dets)
            # paced by the frame clock: consecutive captures about one frame period apart
            gaps = np.diff([d.capture_ns for d in dets]) / 1e9
            assert 0.5 / 60 < float(np.median(gaps)) < 3.0 / 60
            assert [d.frame_seq for d in dets] == sorted(d.frame_seq for d in dets)
            # a malformed curtain is no curtain: the last good one keeps ageing
            t_bad = now_ns()
            for _ in range(5):
                bus.session.put(keys.curtain(SENSOR), b"\x93garbage")
                time.sleep(0.02)
            later = collect(bus, det_sub, lambda g: any(d.capture_ns > t_bad + 150_000_000 for d in g))
            aged = [d for d in later if d.capture_ns > t_bad + 150_000_000]
            assert aged and all(d.curtain_seq == seq for d in aged)  # the last good one published
            assert aged[-1].curtain_age_ns > cell.safety.curtain_max_age_s * 1e9
            health = collect(bus, health_sub, lambda g: len(g) >= 1, timeout_s=3.0)
            assert health and isinstance(health[-1], Health) and health[-1].fault is None and health[-1].laser_on
    finally:
        shutdown.set()
        th.join(5)
    assert not th.is_alive()


@pytest.mark.subprocess
def test_driver_process_faults_on_injected_galvo_stuck_and_exits_on_sigterm(router, cell_path):
    cell = load_cell(cell_path)
    keys = cell.keys
    cmd = [sys.executable, "-m", "services.plc_driver", "--cell", str(cell_path), "--sensor", SENSOR, "--decimate", "4",
           "--inject-fault", "galvo_stuck@1.5", "--connect", router.endpoint, "--no-multicast-scouting", "--log-level", "WARNING"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        with Bus(router.client(), keys, "test_watch", "t") as bus:
            health_sub = bus.subscribe(keys.health(SENSOR))
            det_sub = bus.subscribe(keys.detections(SENSOR))
            assert wait_for_liveliness(bus.session, keys.alive("plc_driver", SENSOR), 20.0), proc.stderr.read1().decode() if proc.poll() is not None else "no liveliness"
            got: list = []
            deadline = time.monotonic() + 10.0
            def eye_fault(m):
                return isinstance(m, Health) and m.fault is not None and "eye-safety" in m.fault

            while time.monotonic() < deadline and not any(eye_fault(m) for m in got):
                got += [r.message for r in bus.poll(0.05) if r.message is not None and r.sub in (health_sub, det_sub)]
            healthy_before = [m for m in got if isinstance(m, Detection) and m.healthy]
            assert healthy_before, "the sensor was healthy before the fault"
            faults = [m for m in got if eye_fault(m)]
            assert faults, "no health fault after the injected galvo fault"
            assert not faults[0].laser_on and not faults[0].galvo_ok
            after = collect(bus, det_sub, lambda g: len(g) >= 5)
            assert after and all(not d.healthy for d in after)
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        assert proc.wait(timeout=5) == 0
        assert time.monotonic() - t0 < 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.subprocess
def test_driver_refuses_an_unreachable_reference_sheet(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(re.sub(r"columns = \[\d+, \d+\]", "columns = [0, 24]", TESTBED.read_text()))
    proc = subprocess.run([sys.executable, "-m", "services.plc_driver", "--cell", str(bad), "--sensor", SENSOR, "--no-multicast-scouting"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "reference.columns" in proc.stderr and "[0, 24]" in proc.stderr


def test_fault_plans_parse():
    from services.plc_driver.node import FaultPlan

    assert FaultPlan.parse("galvo_stuck@5.0") == FaultPlan("galvo_stuck", 5.0, 0.5)
    assert FaultPlan.parse("laser_power_drop:0.3@2") == FaultPlan("laser_power_drop", 2.0, 0.3)
    with pytest.raises(ValueError):
        FaultPlan.parse("galvo_stuck@soon")
