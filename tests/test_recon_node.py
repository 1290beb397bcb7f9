"""The reconstructor on the bus: in-process against the router fixture, and as a subprocess."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until

from common.bus import STATE, Bus, Shutdown, wait_for_liveliness
from common.config import load_cell
from common.messages import Cloud, JointState, StaticMap, encode
from common.sensor import SensorModel
from services.plc_driver.devices.sim import SimDevice
from lab.bench.recon import sim_sweep, sweep_depths, world_state
from common.runtime import run
from services.reconstructor.node import NodeOptions, ReconstructorService
from services.reconstructor.pipeline import Reconstructor

CELL = load_cell("testbed")
KEYS = CELL.keys
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def sweeps():
    """Two sweeps of plc-blue at 1/4 resolution: an empty cell, and one with a crate."""
    from common.messages import Shape

    dev = SimDevice(SensorModel.from_config(CELL.sensor("plc-blue")), CELL, seed=5, decimate=4)
    depths = sweep_depths(CELL, "plc-blue", None, 0.0043)
    dev.set_world(world_state(CELL))
    empty = sim_sweep(dev, CELL.sensor("plc-blue").noise_floor, depths, sweep_id=2000, start_ns=10_000_000_000)
    pose = np.eye(4)
    pose[:3, 3] = (1.5, 2.4, 0.4)
    crate = Shape(owner="crate", kind="box", world_from_shape=pose, size_m=[0.5, 0.5, 0.8], reflectance=0.5)
    dev.set_world(world_state(CELL, shapes=[crate]))
    with_crate = sim_sweep(dev, CELL.sensor("plc-blue").noise_floor, depths, sweep_id=1000, start_ns=1_000_000)
    return empty, with_crate


class Collector:
    """A test session collecting clouds and static maps."""

    def __init__(self, bus: Bus):
        self.bus = bus
        bus.subscribe(KEYS.cloud("plc-blue"), name="cloud")
        bus.subscribe(KEYS.map, name="map")
        bus.subscribe(KEYS.static_map, name="static", depth=1)
        self.got: dict[str, list] = {"cloud": [], "map": [], "static": []}

    def pump(self) -> None:
        for item in self.bus.poll(0.05):
            if item.message is not None:
                self.got[item.sub.name].append(item.message)


def _publish(bus: Bus, frames, pause_every: int = 50) -> None:
    """Publish frames reliably (BLOCK: no frame dropped in the test) once the node's frame
    subscriber is matched, so that no frame is sent before anyone listens."""
    pub = bus.session.declare_publisher(KEYS.frame("plc-blue"), **STATE)
    try:
        assert wait_until(lambda: pub.matching_status.matching, 10.0)
        for i, f in enumerate(frames):
            pub.put(encode(f))
            if i % pause_every == pause_every - 1:
                time.sleep(0.01)
    finally:
        pub.undeclare()


def test_node_publishes_registered_cloud_map_and_static_map_and_skips_the_partial_sweep(router, sweeps):
    empty, with_crate = sweeps
    shutdown = Shutdown(install=False)
    worker = threading.Thread(
        target=run,
        args=(ReconstructorService(CELL, Reconstructor(CELL, learn_sweeps=1, min_sweeps=1), NodeOptions(republish_s=0.5, map_republish_s=1.0), node_id="t1"), router.client()),
        kwargs=dict(shutdown=shutdown),
        daemon=True,
    )
    worker.start()
    try:
        with Bus(router.client(), KEYS, "test", "collector") as bus:
            col = Collector(bus)
            assert wait_for_liveliness(bus.session, KEYS.alive("reconstructor", "t1"), 10.0)
            # garbage on the frame key and joints of a known robot: counted, not fatal
            bus.session.put(KEYS.frame("plc-blue"), b"\x93not a frame")
            q = np.zeros(6)
            bus.publisher(KEYS.joints("gp4-a1"), STATE).put(JointState(stamp_ns=1, seq=0, robot="gp4-a1", names=list(CELL.robot_models["gp4-a1"].joint_names), position=q, velocity=q))
            # a sweep cut off half way (the driver restarted), then a complete one
            _publish(bus, with_crate[: len(with_crate) // 2] + empty)
            assert wait_until(lambda: (col.pump(), bool(col.got["cloud"]) and bool(col.got["static"]))[1], 60.0)
            cloud = col.got["cloud"][0]
            assert isinstance(cloud, Cloud) and cloud.sweep_id == 2000 and cloud.source == "plc-blue"
            assert cloud.world_from_sensor is not None and cloud.fitness > 0.5 and len(cloud.points_world) > 1000
            in_crate = np.all(np.abs(cloud.points_world[:, :2] - [1.5, 2.4]) < 0.25, axis=1) & (cloud.points_world[:, 2] > 0.3)
            assert not in_crate.any()  # nothing of the discarded sweep was merged
            # (BULK may drop a map under load: it is re-published for late joiners anyway)
            assert wait_until(lambda: (col.pump(), bool(col.got["map"]))[1], 15.0)
            assert col.got["map"][0].source == "map"
            static = col.got["static"][-1]
            assert isinstance(static, StaticMap) and len(static.occupied_world) > 500
            # re-published for late joiners
            n = len(col.got["static"])
            assert wait_until(lambda: (col.pump(), len(col.got["static"]) > n)[1], 15.0)
            # clouds are re-published too, and none ever comes from the discarded sweep
            assert wait_until(lambda: (col.pump(), len(col.got["cloud"]) > 1)[1], 15.0)
            assert {c.sweep_id for c in col.got["cloud"]} == {2000}
    finally:
        shutdown.set()
        worker.join(10.0)
    assert not worker.is_alive()


def test_reconstructor_process_writes_the_map_and_stops_on_sigterm(router, sweeps, tmp_path):
    empty, _ = sweeps
    out = tmp_path / "map.ply"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.reconstructor", "--cell", "testbed", "--id", "e2e", "--out", str(out),
         "--learn-sweeps", "1", "--min-sweeps", "1", "--connect", router.endpoint, "--no-multicast-scouting", "--log-level", "WARNING"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        with Bus(router.client(), KEYS, "test", "e2e-collector") as bus:
            col = Collector(bus)
            assert wait_for_liveliness(bus.session, KEYS.alive("reconstructor", "e2e"), 30.0)
            _publish(bus, empty)
            assert wait_until(lambda: (col.pump(), bool(col.got["static"]))[1], 60.0)
            assert wait_until(out.exists, 10.0)
            data = out.read_bytes()
            header, _, body = data.partition(b"end_header\n")
            count = int([ln for ln in header.decode().splitlines() if ln.startswith("element vertex")][0].split()[-1])
            assert count > 1000 and len(body) == count * 16
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
