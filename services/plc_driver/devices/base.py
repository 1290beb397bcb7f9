"""The seam between the driver and a light-curtain device: what any backend must offer.

A device images one curtain per call: the driver hands it the commanded range per camera
column and the frame's start time; the device steers its galvo as far as the galvo can follow,
exposes the rolling shutter column by column, and returns the intensity image together with
the ranges it actually imaged (which differ from the command when the galvo had to be clamped).

``SimDevice`` (devices/sim.py) renders frames from a simulated world; a hardware backend will
drive the real camera, laser and galvo behind the same protocol. This module holds no logic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from common.keys import Keys
from common.runtime.api import Input
from common.sensor import SensorModel


@dataclass(frozen=True, eq=False)
class DeviceFrame:
    """One imaged frame.

    intensity: (H, W) float32, 0..1 (saturates at 1), ambient light and noise included.
    commanded_ranges_m: (W,) float64, what the driver asked for (NaN = laser off in that column).
    imaged_ranges_m: (W,) float64, where the laser sheet actually was per column (NaN = off,
        or the sheet does not cross that column's ray).
    clamped: the galvo could not follow the command; imaged differs from commanded by > 1e-6 rad.
    start_ns: exposure start of column 0; column c is exposed at start_ns + c · column_time_s.
    capture_ns: mid-exposure time (the stamp every message about this frame carries).
    laser_on, laser_power: the laser state during the frame.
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

    def column_times_ns(self) -> np.ndarray:
        """(W,) int64 exposure time of every column."""
        w = self.intensity.shape[1]
        return self.start_ns + np.round(np.arange(w) * self.column_time_s * 1e9).astype(np.int64)


@runtime_checkable
class Device(Protocol):
    """A programmable light curtain: camera + laser on a galvo."""

    model: SensorModel  # geometry at the device's own resolution (rows x cols)
    kind: str  # "sim" | "replay" | "hardware" (common.messages.DeviceKind), named in every Detection and Health

    @property
    def rows(self) -> int: ...

    @property
    def cols(self) -> int: ...

    @property
    def frame_period_s(self) -> float: ...

    @property
    def laser_on(self) -> bool: ...

    def set_laser(self, on: bool, power: float = 1.0) -> None:
        """Switch the laser on or off and set its relative power (0..1)."""
        ...

    def image(self, ranges_m: np.ndarray, start_ns: int) -> DeviceFrame:
        """Image the curtain with range ranges_m (W,) per column, exposure starting at start_ns."""
        ...

    def inputs(self, keys: Keys) -> list[Input]:
        """What the device itself listens to on the bus, as runtime inputs (a simulated device:
        the simulated world; real hardware: nothing). The driver declares them beside its own."""
        ...


@runtime_checkable
class FaultInjectable(Protocol):
    """A device that can be told to fail (the simulated one: ``--inject-fault``)."""

    def inject_fault(self, kind: str, factor: float = 0.5) -> None: ...
