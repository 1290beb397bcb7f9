"""The seam between the driver and a light-curtain device: what any backend must offer.

A device is driven the way a rolling-shutter camera with a galvo-steered line laser must be:
slot by slot on the driver's slot grid, the curtain of a slot **submitted before its exposure
begins** (the galvo's waveform has to be loaded before the camera's trigger) and its frame
**received after its exposure has ended**, with the device's own timestamps::

    ok = device.submit(slot, ranges_m, start_ns, now_ns)  # before the exposure: False = too late, never imaged
    ...                                                   # a newer curtain may replace it while still in time
    frame = device.receive(slot, start_ns, now_ns)        # after it: frame.missed says why it was not imaged
    device.status(now_ns)                                 # laser, galvo and the eye-safety interlock

A slot that had no curtain accepted in time, or whose frame the camera no longer holds, comes
back *missed* (``DeviceFrame.missed`` says why): dark, laser off, nothing imaged. It is never
dropped silently and never imaged late with another slot's timing. On a galvo fault the device
itself switches the laser off (its eye-safety interlock, within 1 s) and ``status`` says why.

``SlotBook`` is the bookkeeping every device shares (which curtain each slot holds, late ones
refused, frames beyond the camera's buffers). ``SimDevice`` (devices/sim.py) renders frames of a
simulated world, ``ReplayDevice`` (devices/replay.py) plays a recording; a hardware backend
drives the real camera, galvo DAC and laser behind the same protocol (docs/plc_driver.md, "The
device seam"), and every device passes tests/test_device_conformance.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from common.keys import Keys
from common.runtime.api import Input
from common.sensor import SensorModel

BUFFER_FRAMES = 3  # frames a camera holds after their exposure until they are received (then overwritten)


@dataclass(frozen=True)
class DeviceStatus:
    """What the device reports of itself, read back from its own hardware at ``stamp_ns``.

    laser_on, laser_power: the laser enable and the relative power emitted (0 when off).
    galvo_ok: the galvo driver reports no fault (its mirror follows the command).
    interlock: why the eye-safety interlock switched the laser off (latched; None = not tripped).
    """

    stamp_ns: int
    laser_on: bool
    laser_power: float
    galvo_ok: bool
    interlock: str | None = None


@dataclass(frozen=True, eq=False)
class DeviceFrame:
    """One slot's frame, as the device imaged it (or did not: ``missed``).

    intensity: (H, W) float32, 0..1 (saturates at 1), ambient light and noise included.
    commanded_ranges_m: (W,) float64, what the driver asked for (NaN = laser off in that column).
    imaged_ranges_m: (W,) float64, where the laser sheet actually was per column (NaN = off,
        or the sheet does not cross that column's ray).
    clamped: the galvo could not follow the command; imaged differs from commanded by > 1e-6 rad.
    start_ns: exposure start of column 0 by the device's clock (the driver's time base);
        column c is exposed at start_ns + c · column_time_s (``column_times_ns``).
    capture_ns: mid-exposure time (the stamp every message about this frame carries).
    laser_on, laser_power: the laser state during the frame (off: nothing of the laser is imaged).
    slot: the slot the frame belongs to (-1 from a renderer called outside the seam).
    missed: why the slot was not imaged (None = imaged): no curtain in time, the camera dropped it.
    galvo_ok, interlock: the device's status at the end of the exposure (see DeviceStatus).
    """

    intensity: np.ndarray
    commanded_ranges_m: np.ndarray
    imaged_ranges_m: np.ndarray
    clamped: bool
    start_ns: int
    capture_ns: int
    column_time_s: float
    laser_on: bool
    laser_power: float
    slot: int = -1
    missed: str | None = None
    galvo_ok: bool = True
    interlock: str | None = None

    def column_times_ns(self) -> np.ndarray:
        """(W,) int64 exposure time of every column."""
        w = self.intensity.shape[1]
        return self.start_ns + np.round(np.arange(w) * self.column_time_s * 1e9).astype(np.int64)


@runtime_checkable
class Device(Protocol):
    """A programmable light curtain: rolling-shutter camera + line laser on a galvo."""

    model: SensorModel  # geometry at the device's own resolution (rows x cols)
    kind: str  # "sim" | "replay" | "hardware" (common.messages.DeviceKind), named in every Detection and Health
    submit_lead_s: float  # a slot's curtain must be submitted at least this long before its exposure

    @property
    def rows(self) -> int: ...

    @property
    def cols(self) -> int: ...

    @property
    def frame_period_s(self) -> float: ...

    def set_laser(self, on: bool, power: float = 1.0) -> None:
        """Switch the laser on or off and set its relative power (0..1). A tripped interlock
        keeps it off whatever is asked."""
        ...

    def submit(self, slot: int, ranges_m: np.ndarray, start_ns: int, now_ns: int) -> bool:
        """Load the curtain (W,) ranges per column for slot, whose exposure begins at start_ns;
        now_ns is the driver's clock at the call. False when it comes too late (the exposure has
        begun, or begins within submit_lead_s): that curtain is never imaged. A later submit for
        the same slot replaces the curtain while it is still in time."""
        ...

    def receive(self, slot: int, start_ns: int, now_ns: int) -> DeviceFrame:
        """The slot's frame, once its exposure has ended (slots in increasing order, each at
        most once: one the driver skips, it reports missed itself).
        A slot with no curtain accepted in time, or whose frame the camera no longer holds,
        comes back with ``missed`` set (dark, laser off, nothing imaged)."""
        ...

    def status(self, now_ns: int) -> DeviceStatus:
        """Laser, galvo and interlock as the device reads them now."""
        ...

    def inputs(self, keys: Keys) -> list[Input]:
        """What the device itself listens to on the bus, as runtime inputs (a simulated device:
        the simulated world; real hardware: nothing). The driver declares them beside its own."""
        ...


@runtime_checkable
class FaultInjectable(Protocol):
    """A device that can be told to fail (the simulated one: ``--inject-fault``)."""

    def inject_fault(self, kind: str, factor: float = 0.5) -> None: ...


@dataclass
class SlotBook:
    """The slot bookkeeping every device shares: the curtain each slot holds, curtains that came
    too late, and frames the camera no longer holds (more than ``buffer_frames`` periods after
    their exposure ended). Times are the driver's clock (ns)."""

    period_ns: int
    lead_ns: int = 0
    buffer_frames: int = BUFFER_FRAMES
    _curtains: dict[int, np.ndarray] = field(default_factory=dict)
    _late: set[int] = field(default_factory=set)
    received: int | None = None  # the last slot received

    def submit(self, slot: int, ranges_m: np.ndarray, start_ns: int, now_ns: int) -> bool:
        """Hold ranges_m for slot unless it comes too late (see Device.submit)."""
        if self.received is not None and slot <= self.received:
            raise ValueError(f"slot {slot} was already received")
        if now_ns > start_ns - self.lead_ns:
            if slot not in self._curtains:
                self._late.add(slot)
            return False
        self._curtains[slot] = np.array(ranges_m, dtype=np.float64)
        self._late.discard(slot)
        return True

    def take(self, slot: int, start_ns: int, now_ns: int) -> tuple[np.ndarray | None, str | None]:
        """(curtain, None) to image the slot, or (curtain or None, why it is missed)."""
        end_ns = start_ns + self.period_ns
        if now_ns < end_ns:
            raise ValueError(f"slot {slot} is still exposing until {end_ns} (now {now_ns})")
        if self.received is not None and slot <= self.received:
            raise ValueError(f"slot {slot} received after slot {self.received}: each once, in order")
        self.received = slot
        ranges = self._curtains.pop(slot, None)
        late = slot in self._late
        for s in [s for s in self._curtains if s < slot]:
            del self._curtains[s]
        self._late = {s for s in self._late if s > slot}
        if ranges is None:
            return None, "curtain submitted late, after the exposure began" if late else "no curtain submitted before the exposure"
        if (now_ns - end_ns) // self.period_ns > self.buffer_frames:
            return ranges, f"received {(now_ns - end_ns) / 1e6:.0f} ms after its exposure: the camera's {self.buffer_frames} buffers overwrote it"
        return ranges, None


def check_laser_power(power: float) -> float:
    """A relative laser power (0..1), or ValueError."""
    if not 0.0 <= power <= 1.0:
        raise ValueError(f"laser power must be within 0..1, got {power}")
    return float(power)


class SlottedDevice:
    """What a device built on a SensorModel and a SlotBook derives from them: its geometry and
    the submit rule (the curtain one range per column, held by the book unless too late).
    Subclasses set ``model`` and ``_book`` (``SlotBook(round(model.frame_period_s * 1e9))``)."""

    model: SensorModel
    _book: SlotBook

    @property
    def rows(self) -> int:
        return self.model.height

    @property
    def cols(self) -> int:
        return self.model.width

    @property
    def frame_period_s(self) -> float:
        return self.model.frame_period_s

    def submit(self, slot: int, ranges_m: np.ndarray, start_ns: int, now_ns: int) -> bool:
        if np.shape(ranges_m) != (self.model.width,):
            raise ValueError(f"ranges_m must have shape ({self.model.width},), got {np.shape(ranges_m)}")
        return self._book.submit(slot, ranges_m, start_ns, now_ns)


def missed_frame(model: SensorModel, slot: int, start_ns: int, reason: str, commanded_m: np.ndarray | None, status: DeviceStatus) -> DeviceFrame:
    """The frame of a missed slot: dark, laser off, nothing imaged, the reason given."""
    w = model.width
    commanded = np.full(w, np.nan) if commanded_m is None else np.array(commanded_m, dtype=np.float64)
    mid = 0.5 * (w - 1) * model.column_time_s
    return DeviceFrame(
        np.zeros((model.height, w), dtype=np.float32), commanded, np.full(w, np.nan), False, int(start_ns),
        int(start_ns + round(mid * 1e9)), model.column_time_s, False, 0.0,
        slot=slot, missed=reason, galvo_ok=status.galvo_ok, interlock=status.interlock,
    )
