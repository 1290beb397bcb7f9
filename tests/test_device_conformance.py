"""The device seam's contract (services/plc_driver/devices/base.py), one suite for every device.

Each device kind the project has is a *rig* in ``RIGS``: how to open the device, a curtain that
lights something in its view, the clock it runs on, and how to make its galvo fail. The suite
drives the device as the driver does (each slot's curtain submitted before its exposure, its
frame received after it) and checks what any backend must guarantee:

- the device's timestamps rise strictly: column after column within a frame, and each column's
  (the exposure start's too) from frame to frame, missed slots included; frames never overlap;
- a slot with no curtain submitted in time, submitted late, or received after the camera's
  buffers overwrote it comes back reported as missed, not imaged (and a late replacement never
  replaces the curtain the slot was exposed with);
- on a galvo fault the device switches the laser off within 1 s of device time, keeps it off,
  and its status says why;
- the laser state a frame reports is what it imaged: laser off, nothing of the laser in it.

A new device gets a rig here (docs/plc_driver.md, "The device seam", says how); the simulated
and replay rigs run on a virtual clock, a hardware rig on the wall clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest

from common.config import load_cell
from common.messages import WorldState, encode
from common.sensor import SensorModel, pixels_above
from lab.record import Entry, McapFile, peek
from services.plc_driver.core import DriverCore, resample_curtain
from services.plc_driver.devices.base import Device, DeviceFrame, FaultInjectable
from services.plc_driver.devices.replay import ReplayDevice
from services.plc_driver.devices.sim import SimDevice
from services.plc_driver.scheduler import planar_ranges
from test_driver_core import SENSOR, curtain, person, person_spot, torso_curtain

CELL = load_cell("testbed")
FULL = SensorModel.from_config(CELL.sensor(SENSOR))
RECORDED_FRAMES = 180
RECORDED_FAULT_AT = 60  # the recording's galvo fails before this frame: 2 s of frames follow


class VirtualClock:
    """Device time for the simulated and replay devices: it moves only when the suite waits."""

    def __init__(self, t0_ns: int):
        self.t = t0_ns

    def now_ns(self) -> int:
        return self.t

    def wait_until(self, t_ns: int) -> None:
        self.t = max(self.t, int(t_ns))


@dataclass
class Rig:
    """One device under test: the device, a curtain (device columns) that lights something it
    sees, its clock, and ``galvo_fault()`` that makes the galvo fail and returns when (None: the
    device fails on its own, as a recording that holds the fault does)."""

    device: Device
    curtain_m: np.ndarray
    clock: VirtualClock  # anything with now_ns() and wait_until(t_ns) (a hardware rig: the wall clock, sleeping)
    galvo_fault: Callable[[], int | None]
    slots: int | None = None  # slots the device has frames for (a recording's length); None: any


def _person_world():
    x, y = person_spot(FULL, CELL)
    return WorldState(stamp_ns=0, seq=0, sim_time_ns=0, robots=[], positions=[], shapes=person(x, y)), torso_curtain(FULL, x, y)[0]


def sim_rig() -> Rig:
    dev = SimDevice(FULL, CELL, seed=5, decimate=4)
    world, ranges = _person_world()
    dev.set_world(world)
    clock = VirtualClock(10**12)

    def fault() -> int:
        assert isinstance(dev, FaultInjectable)
        dev.inject_fault("galvo_stuck")
        return clock.now_ns()

    return Rig(dev, resample_curtain(FULL, dev.model, ranges), clock, fault)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A real recording: the driver core on the simulator publishes every frame as RawFrame
    (``--publish-raw``) and the recorder's MCAP writer stores them; the galvo fails part-way."""
    path = tmp_path_factory.mktemp("rec") / "galvo.mcap"
    dev = SimDevice(FULL, CELL, seed=7, decimate=4)
    world, ranges = _person_world()
    dev.set_world(world)
    core = DriverCore(CELL, SENSOR, dev, seed=3, publish_raw=True)
    period = int(1e9 / CELL.sensor(SENSOR).fps)
    f = McapFile(path)
    for i in range(RECORDED_FRAMES):
        if i == RECORDED_FAULT_AT:
            dev.inject_fault("galvo_stuck")
        core.on_curtain(curtain(ranges, seq=1 + i, stamp_ns=i * period))
        out = core.step(i * period)
        data = encode(out.raw)
        f.write(Entry(CELL.keys.raw_frame(SENSOR), i * period, data, *peek(data)))
    f.close()
    return path


def replay_rig(recording) -> Rig:
    dev = ReplayDevice(recording, CELL, SENSOR)
    _, ranges = _person_world()
    return Rig(dev, resample_curtain(FULL, dev.model, ranges), VirtualClock(5 * 10**11), lambda: None, RECORDED_FRAMES)


RIGS = {"sim": lambda request: sim_rig(), "replay": lambda request: replay_rig(request.getfixturevalue("recording"))}


@pytest.fixture(params=sorted(RIGS))
def rig(request) -> Rig:
    return RIGS[request.param](request)


# --------------------------------------------------------------------------- driving


def period_ns(dev: Device) -> int:
    return round(dev.frame_period_s * 1e9)


def lead_ns(dev: Device) -> int:
    return int(dev.submit_lead_s * 1e9)


def drive(rig: Rig, first: int, n: int, t0_ns: int, *, curtains: dict[int, np.ndarray] | None = None, skip: set[int] = frozenset(),
          late: set[int] = frozenset()) -> list[DeviceFrame]:
    """Slots first .. first + n - 1 (slot k exposing from t0_ns + k·P) as the driver drives them:
    each submitted half a period before its lead (``late``: just after its exposure began;
    ``skip``: never), received at its end. Returns the frames in slot order."""
    dev, clock = rig.device, rig.clock
    p, lead = period_ns(dev), lead_ns(dev)
    events = []
    for k in range(first, first + n):
        start = t0_ns + k * p
        if k not in skip:
            events.append((start + 1 if k in late else start - lead - p // 2, 0, k))
        events.append((start + p, 1, k))
    frames = []
    for t, what, k in sorted(events):
        clock.wait_until(t)
        start = t0_ns + k * p
        if what == 0:
            ok = dev.submit(k, (curtains or {}).get(k, rig.curtain_m), start, clock.now_ns())
            assert ok == (k not in late), f"slot {k}: submit {'accepted though late' if ok else 'refused though in time'}"
        else:
            frames.append(dev.receive(k, start, clock.now_ns()))
    return frames


def lit(frame: DeviceFrame) -> int:
    """Pixels above the sensor's noise floor (what detection reads)."""
    return int(pixels_above(frame.intensity, CELL.sensor(SENSOR).noise_floor)[0].size)


# --------------------------------------------------------------------------- the contract


def test_the_device_implements_the_seam(rig):
    dev = rig.device
    assert isinstance(dev, Device) and dev.kind in ("sim", "replay", "hardware")
    assert 0 <= dev.submit_lead_s < 0.5 * dev.frame_period_s  # the driver submits about a period ahead
    assert (dev.rows, dev.cols) == (dev.model.height, dev.model.width) and rig.curtain_m.shape == (dev.cols,)


def test_timestamps_rise_strictly_within_and_across_frames(rig):
    t0 = rig.clock.now_ns() + 10**9
    frames = drive(rig, 0, 30, t0, skip={12})  # a missed slot keeps its place in time too
    p = period_ns(rig.device)
    assert [f.slot for f in frames] == list(range(30))
    assert [f.missed is not None for f in frames] == [k == 12 for k in range(30)]
    last = None
    for k, f in enumerate(frames):
        cols = f.column_times_ns()
        assert cols.shape == (rig.device.cols,) and np.all(np.diff(cols) > 0)  # strictly, within the frame
        assert cols[0] == f.start_ns and cols[0] <= f.capture_ns <= cols[-1]
        assert t0 + k * p <= f.start_ns and cols[-1] <= t0 + (k + 1) * p  # inside its slot
        if last is not None:
            assert np.all(cols > last)  # every column strictly later than in the frame before
            assert cols[0] >= last[-1]  # frames never overlap (a shutter spanning the period abuts)
        last = cols


def test_a_slot_without_a_curtain_in_time_is_reported_missed_not_imaged(rig):
    dev = rig.device
    t0 = rig.clock.now_ns() + 10**9
    frames = drive(rig, 0, 8, t0, skip={3}, late={5})
    for k in (3, 5):
        f = frames[k]
        assert f.missed and f.slot == k
        assert not f.laser_on and f.laser_power == 0.0 and lit(f) == 0 and not np.isfinite(f.imaged_ranges_m).any()
    assert frames[3].missed != frames[5].missed  # each says why: none submitted, submitted late
    assert all(f.missed is None for k, f in enumerate(frames) if k not in (3, 5))
    assert any(lit(f) for k, f in enumerate(frames) if k not in (3, 5))  # the others imaged the scene

    # a replacement that comes after the exposure began is refused: the slot images what it held
    p, lead = period_ns(dev), lead_ns(dev)
    k, start = 8, t0 + 8 * p
    near, far = planar_ranges(dev.model, 1.5), planar_ranges(dev.model, 3.5)
    rig.clock.wait_until(start - lead - p // 2)
    assert dev.submit(k, near, start, rig.clock.now_ns())
    rig.clock.wait_until(start + 1)
    assert not dev.submit(k, far, start, rig.clock.now_ns())
    rig.clock.wait_until(start + p)
    f = dev.receive(k, start, rig.clock.now_ns())
    assert f.missed is None and np.isfinite(f.commanded_ranges_m).sum() > dev.cols // 2
    assert np.nanmax(np.abs(f.commanded_ranges_m - near)) < 1e-9

    # a frame received after the camera's buffers overwrote it is missed, not imaged late
    k, start = 9, t0 + 9 * p
    assert dev.submit(k, rig.curtain_m, start, rig.clock.now_ns())
    rig.clock.wait_until(start + 20 * p)
    f = dev.receive(k, start, rig.clock.now_ns())
    assert f.missed and lit(f) == 0 and not f.laser_on


def test_a_galvo_fault_switches_the_laser_off_within_1_s_and_the_status_says_why(rig):
    dev = rig.device
    p = period_ns(dev)
    t0 = rig.clock.now_ns() + 10**9
    before = drive(rig, 0, 10, t0)
    assert all(f.laser_on and f.galvo_ok for f in before if f.missed is None)
    assert dev.status(rig.clock.now_ns()).galvo_ok
    t_fault = rig.galvo_fault()
    n = int(1.4e9 / p) if rig.slots is None else rig.slots - 10
    after = drive(rig, 10, n, t0)
    if t_fault is None:  # the device failed on its own: the fault came after its last good frame
        bad = next(i for i, f in enumerate(after) if not f.galvo_ok)
        t_fault = (after[bad - 1].start_ns if bad else before[-1].start_ns) + p
        after = after[bad:]
    off = [f for f in after if f.start_ns >= t_fault + 10**9]
    assert off, "not driven a second past the fault"
    assert all(not f.laser_on and f.laser_power == 0.0 and lit(f) == 0 for f in off)
    assert all(not f.galvo_ok and f.interlock and "galvo" in f.interlock for f in off)
    st = dev.status(rig.clock.now_ns())
    assert not st.laser_on and not st.galvo_ok and st.interlock and "galvo" in st.interlock
    dev.set_laser(True)  # the interlock holds: asking does not switch the laser back on
    assert not dev.status(rig.clock.now_ns()).laser_on
    again = drive(rig, 10 + n, 3, t0)
    assert all(not f.laser_on and lit(f) == 0 for f in again)


def test_the_laser_state_reported_is_what_was_imaged(rig):
    dev = rig.device
    t0 = rig.clock.now_ns() + 10**9
    on = drive(rig, 0, 6, t0)
    assert all(f.laser_on and f.laser_power > 0 for f in on) and any(lit(f) for f in on)
    assert dev.status(rig.clock.now_ns()).laser_on
    dev.set_laser(False)
    assert not dev.status(rig.clock.now_ns()).laser_on
    off = drive(rig, 6, 6, t0)
    assert all(not f.laser_on and f.laser_power == 0.0 and lit(f) == 0 for f in off)
    dev.set_laser(True)
    back = drive(rig, 12, 6, t0)
    assert all(f.laser_on for f in back) and any(lit(f) for f in back)
    assert dev.status(rig.clock.now_ns()).laser_on
