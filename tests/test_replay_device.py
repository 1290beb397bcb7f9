"""The replay device (services/plc_driver/devices/replay.py) without a network: a driver core on
the simulator records its frames (RawFrame, as ``--publish-raw`` publishes them) into an MCAP
file; a second core on a ReplayDevice of that file detects exactly the same hits frame by frame,
follows the recorded schedule (reference, sweep, safety) and passes the eye-safety check."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_cell
from common.messages import WorldState, decode, encode
from common.sensor import SensorModel
from lab.record import Entry, McapFile, peek
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.replay import ReplayDevice, ReplayError
from services.plc_driver.devices.sim import SimDevice
from test_driver_core import SENSOR, curtain, person, person_spot, torso_curtain

CELL = load_cell("testbed")


def _record(path, frames: int = 90):
    full = SensorModel.from_config(CELL.sensor(SENSOR))
    dev = SimDevice(full, CELL, seed=5, decimate=4)
    core = DriverCore(CELL, SENSOR, dev, seed=3, publish_raw=True)
    x, y = person_spot(full, CELL)
    dev.set_world(WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=person(x, y)))
    ranges, _ = torso_curtain(full, x, y)
    period = int(1e9 / CELL.sensor(SENSOR).fps)
    f = McapFile(path)
    outs = []
    for i in range(frames):
        core.on_curtain(curtain(ranges, seq=100 + i, stamp_ns=i * period))
        out = core.step(i * period)
        outs.append(out)
        data = encode(out.raw)
        f.write(Entry(CELL.keys.raw_frame(SENSOR), i * period, data, *peek(data)))
    f.close()
    return outs, ranges, period


def test_replayed_frames_give_the_recorded_detections(tmp_path):
    path = tmp_path / "rec.mcap"
    recorded, ranges, period = _record(path)
    kinds = [o.kind for o in recorded]
    assert {"reference", "safety", "sweep"} <= set(kinds)
    rec_hits = {o.detection.frame_seq: o.detection.points_world.shape[0] for o in recorded if o.detection is not None}
    assert sum(rec_hits.values()) > 100  # the person is in the curtain: hits to reproduce

    dev = ReplayDevice(path, CELL, SENSOR)
    assert (dev.rows, dev.cols) == (recorded[0].device_frame.intensity.shape)
    core = DriverCore(CELL, SENSOR, dev, seed=99)  # another seed: the schedule comes from the recording
    t0 = 10**18  # another clock: times are shifted to now
    replayed = []
    for i in range(len(recorded)):
        core.on_curtain(curtain(ranges, seq=100 + i, stamp_ns=t0 + i * period))
        replayed.append(core.step(t0 + i * period))
    assert [o.kind for o in replayed] == kinds
    got = {o.detection.frame_seq: o.detection.points_world.shape[0] for o in replayed if o.detection is not None}
    assert got == rec_hits
    for a, b in zip(recorded, replayed):
        if a.detection is not None:
            assert np.array_equal(a.detection.points_world, b.detection.points_world)
            assert b.detection.healthy == a.detection.healthy
            assert b.detection.capture_ns - t0 == a.detection.capture_ns
    assert core.health.fault is None and core.health.learned
    assert dev.exhausted and dev.frames_played == len(recorded)
    # past the end: dark frames with the laser off, so the driver reports itself unhealthy
    after = [core.step(t0 + (len(recorded) + i) * period) for i in range(6)]
    assert all(o.detection is None or (not o.detection.healthy and o.detection.points_world.shape[0] == 0) for o in after)
    assert any(o.detection is not None for o in after)


def test_a_recording_without_raw_frames_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "empty.mcap"
    f = McapFile(path)
    data = encode(decode(encode(_health())))
    f.write(Entry(CELL.keys.health(SENSOR), 1, data, *peek(data)))
    f.close()
    with pytest.raises(ReplayError, match="--publish-raw"):
        ReplayDevice(path, CELL, SENSOR)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(ReplayError, match="not a readable MCAP"):
        ReplayDevice(bad, CELL, SENSOR)


def _health():
    from common.messages import Health

    return Health(stamp_ns=1, seq=1, sensor=SENSOR, device="sim", laser_on=True, laser_ok=True, galvo_ok=True, last_reference_ns=0, fault=None)


def test_a_slot_the_driver_skips_skips_its_recorded_frame_too(tmp_path):
    path = tmp_path / "rec.mcap"
    recorded, _ranges, _period = _record(path, frames=12)
    dev = ReplayDevice(path, CELL, SENSOR)
    schedule = dev.recorded_slots()
    period, t0 = round(dev.frame_period_s * 1e9), 10**15
    for k in range(4):
        schedule.next(t0 + k * period)  # the driver plans (and submits) slots 0..3
        assert dev.submit(k, np.full(dev.cols, np.nan), t0 + k * period, t0 + k * period)
    dev.receive(0, t0, t0 + period)
    f = dev.receive(3, t0 + 3 * period, t0 + 4 * period)  # 1 and 2 reported missed by the driver itself
    raw = recorded[3].raw
    assert raw.kind != recorded[1].raw.kind and f.missed is None
    assert np.array_equal(f.intensity[raw.pixel_rows, raw.pixel_cols], raw.pixel_intensities)
    assert np.count_nonzero(f.intensity) == raw.pixel_rows.size
