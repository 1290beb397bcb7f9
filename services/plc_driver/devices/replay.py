"""ReplayDevice: a light-curtain device that plays back the frames of a recording.

The second implementation of the Device protocol (devices/base.py), beside the simulator: it
reads the ``RawFrame`` messages a driver published with ``--publish-raw`` (key
``sensor/<id>/raw``) out of an MCAP recording (``plcsafe record``) and hands them back one per
slot, in order. The driver started with ``--device replay:FILE`` then detects on the recorded
frames exactly as the recording driver did: a frame's pixels above the noise floor and its
imaged ranges are all detection reads, and reference frames carry their reference columns in
full for the eye-safety check. Nothing of the simulator is involved, which is what a hardware
backend needs from the seam.

A recording holds every slot as it came out of the recording device, each with the curtain kind
it was imaged for, so the device also dictates the schedule: ``recorded_slots()`` gives the
driver a scheduler that hands out each recorded frame's kind in turn as the driver submits its
slots (a reference frame where the recording had one, the recorded sweep and random curtains);
a safety slot takes whatever curtain the driver submits, but the device returns the recorded
image and imaged ranges. Times are shifted to now: each frame keeps its recorded exposure timing
relative to the slot's ``start_ns``. The seam's rules hold as for any device (``SlotBook``): a
slot with no curtain submitted in time is missed, and its recorded frame is skipped; a slot the
recording device missed is missed again, with the recorded reason. The recorded device status
(galvo, eye-safety interlock) is the status reported while its frame plays.

The file is read lazily, a frame or two ahead (an hour of frames does not fit in memory). When
the recording ends, or the laser is switched off, the device returns dark frames with the laser
off: the driver then reports its frames unhealthy and the arbiter stops (fail closed). Imports no
zenoh and nothing above the services: it reads the MCAP file itself.
"""

from __future__ import annotations

import logging
from collections import deque
from pathlib import Path
from typing import Iterator

import numpy as np

from common.config import Cell
from common.errors import DecodeError
from common.messages import RawFrame, decode
from common.sensor import SensorModel
from services.plc_driver.devices.base import DeviceFrame, DeviceStatus, SlotBook, SlottedDevice, check_laser_power, missed_frame
from services.plc_driver.devices.sim import decimated_config
from services.plc_driver.scheduler import Slot

log = logging.getLogger("plcsafe.plc_driver")


class ReplayError(ValueError):
    """A recording the replay device cannot play (names the file and what is wrong)."""


class ReplayDevice(SlottedDevice):
    """Plays back one sensor's recorded RawFrames (see the module docstring)."""

    kind = "replay"  # Detection.device / Health.device: a recording never vouches for a cell that is not simulated
    submit_lead_s = 0.0  # the frames exist already: a curtain is in time up to its slot's start

    def inputs(self, keys) -> list:
        """A recording listens to nothing on the bus: its frames are in the file."""
        return []

    def __init__(self, path: str | Path, cell: Cell, sensor_id: str):
        from mcap.reader import make_reader

        self.path = Path(path)
        self.sensor_id = sensor_id
        self.topic = cell.keys.raw_frame(sensor_id)
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise ReplayError(f"{self.path}: {exc.strerror}") from None
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
        except Exception as exc:  # mcap raises several types for a damaged or foreign file
            self._file.close()
            raise ReplayError(f"{self.path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
        topics = sorted({c.topic for c in summary.channels.values()}) if summary is not None else []
        if self.topic not in topics:
            self._file.close()
            raise ReplayError(f"{self.path}: no channel {self.topic!r} (record with the driver's --publish-raw); it has {topics}")
        self.decode_errors = 0
        self.frames_played = 0
        self._messages = self._frames()
        self._next = next(self._messages, None)
        if self._next is None:
            self._file.close()
            raise ReplayError(f"{self.path}: channel {self.topic!r} holds no frame of sensor {sensor_id!r}")
        full = cell.sensor(sensor_id)
        factor = full.intrinsics.width // self._next.cols
        self.config = decimated_config(full, factor)
        self.model = SensorModel.from_config(self.config)
        if (self.model.height, self.model.width) != (self._next.rows, self._next.cols):
            self._file.close()
            raise ReplayError(f"{self.path}: frames of {self._next.rows} x {self._next.cols} are no decimation of sensor {sensor_id!r} "
                              f"({full.intrinsics.height} x {full.intrinsics.width})")
        self._laser_on = True
        self._ended_logged = False
        self._book = SlotBook(round(self.model.frame_period_s * 1e9))
        self._scheduled: deque[RawFrame | None] = deque()  # frames handed out by recorded_slots(), not yet received
        self._playing: RawFrame | None = None  # the last frame received (its recorded device status)

    def _frames(self) -> Iterator[RawFrame]:
        for _schema, _channel, message in self._reader.iter_messages(topics=[self.topic], log_time_order=True):
            try:
                msg = decode(message.data)
            except DecodeError as err:
                self.decode_errors += 1
                log.warning("%s: dropped an undecodable frame at log time %d: %s", self.path, message.log_time, err)
                continue
            if isinstance(msg, RawFrame) and msg.sensor == self.sensor_id:
                yield msg

    def close(self) -> None:
        self._file.close()

    # ------------------------------------------------------------------ Device protocol

    @property
    def laser_on(self) -> bool:
        return self._laser_on

    @property
    def exhausted(self) -> bool:
        """Every recorded frame has been played."""
        return self._next is None and not self._scheduled

    def set_laser(self, on: bool, power: float = 1.0) -> None:
        """Off: dark frames from now on. The power cannot change what was recorded."""
        check_laser_power(power)
        self._laser_on = bool(on)

    def status(self, now_ns: int) -> DeviceStatus:
        """The recorded device's status at the frame playing (past the end, at the last one; the
        laser off past the end or when switched off here)."""
        raw = self._playing
        if raw is None:
            return DeviceStatus(int(now_ns), self._laser_on and not self._ended_logged, 0.0, True, None)
        on = self._laser_on and raw.laser_on and not self._ended_logged
        return DeviceStatus(int(now_ns), on, raw.laser_power if on else 0.0, raw.galvo_ok, raw.interlock)

    def _advance(self) -> RawFrame | None:
        raw, self._next = self._next, next(self._messages, None) if self._next is not None else None
        return raw

    def receive(self, slot: int, start_ns: int, now_ns: int) -> DeviceFrame:
        """The slot's recorded frame, its times shifted to start at start_ns (or missed). The
        command is kept as submitted; the recording says what was imaged."""
        last = self._book.received
        ranges, missed = self._book.take(slot, start_ns, now_ns)
        for _ in range(slot - last - 1 if last is not None else 0):  # slots the driver skipped: their frames too
            if self._scheduled:
                self._scheduled.popleft()
        raw = self._scheduled.popleft() if self._scheduled else self._advance()
        self._playing = raw if raw is not None else self._playing  # past the end: its last status, the laser off
        m = self.model
        if raw is None and not self._ended_logged:
            self._ended_logged = True
            log.error("%s: recording of %s ended after %d frames: the laser is off from now on", self.path, self.sensor_id, self.frames_played)
        if missed is None and raw is not None and raw.missed is not None:
            missed = f"missed in the recording: {raw.missed}"
        if missed is not None:
            return missed_frame(m, slot, start_ns, missed, ranges, self.status(now_ns))
        img = np.zeros((m.height, m.width), dtype=np.float32)
        if raw is None or not self._laser_on:
            mid = 0.5 * (m.width - 1) * m.column_time_s
            st = self.status(now_ns)
            return DeviceFrame(img, ranges, np.full(m.width, np.nan), False, int(start_ns), int(start_ns + round(mid * 1e9)),
                               m.column_time_s, False, 0.0, slot=slot, galvo_ok=st.galvo_ok, interlock=st.interlock)
        self.frames_played += 1
        img[raw.pixel_rows, raw.pixel_cols] = raw.pixel_intensities
        if raw.reference_strip is not None:
            a, b = raw.reference_columns
            img[:, a:b] = raw.reference_strip
        return DeviceFrame(
            intensity=img,
            commanded_ranges_m=ranges,
            imaged_ranges_m=np.array(raw.imaged_ranges_m, dtype=np.float64),
            clamped=raw.clamped,
            start_ns=int(start_ns),
            capture_ns=int(start_ns + (raw.capture_ns - raw.start_ns)),
            column_time_s=raw.column_time_s,
            laser_on=raw.laser_on,
            laser_power=raw.laser_power,
            slot=slot,
            galvo_ok=raw.galvo_ok,
            interlock=raw.interlock,
        )

    # ------------------------------------------------------------------ schedule

    def recorded_slots(self) -> "RecordedSchedule":
        """The scheduler the driver uses with this device (see the module docstring)."""
        return RecordedSchedule(self)


class RecordedSchedule:
    """Hands out the slot of the next recorded frame (Scheduler's ``next`` interface), one per
    slot the driver submits; the device plays that frame when the slot is received."""

    def __init__(self, device: ReplayDevice):
        self.device = device

    def next(self, now_ns: int) -> Slot:
        raw = self.device._advance()
        self.device._scheduled.append(raw)
        if raw is None or raw.kind == "safety":
            return Slot("safety")
        return Slot(raw.kind, np.array(raw.commanded_ranges_m, dtype=np.float64), raw.sweep_id, raw.sweep_index, raw.sweep_size)
