"""Which curtain the sensor images next: the configured pattern of kinds, plus the reference check.

The pattern (``SensorConfig.schedule``, e.g. safety, safety, safety, sweep) repeats. A safety slot
images the planner's latest SafetyCurtain (the caller supplies it); a sweep slot the next planar
curtain of the current sweep (constant depth from sweep_min_m to sweep_max_m at sweep_step_m, for
the reconstructor); a random slot a random smooth galvo-feasible depth profile (seeded). The
reference check runs on the first ``learn`` frames (so its expected return is known before the
first safety frame is trusted) and then at least once per ``reference.period_s``: it takes the
last non-safety slot before the period would run out (so checks are never further apart than
the period and no safety frame is displaced); only when the pattern has no non-safety slot
within the period does it take a safety slot once due (that safety frame waits one frame:
safety is never delayed by more than one frame). A reference slot the device missed is made
up by the next slot planned (``reference_missed``).

Sweep ids come from the scheduler's start time (ms) plus a counter, so a sweep cut short by a
driver restart is never merged with a later one. Pure numpy; never imports zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import SensorConfig
from common.sensor import SensorModel


@dataclass(frozen=True)
class Slot:
    """One scheduled frame: its kind and, for kinds the scheduler plans itself, the ranges (W,)."""

    kind: str  # safety | random | sweep | reference
    ranges_m: np.ndarray | None = None  # None for safety: the caller images its curtain
    sweep_id: int = -1
    sweep_index: int = -1
    sweep_size: int = 0


def planar_ranges(model: SensorModel, depth_m: float) -> np.ndarray:
    """(W,) ranges of the planar curtain at a constant depth (range = z / d_z per column)."""
    return depth_m / model.column_dirs_xz[:, 1]


def reference_ranges(model: SensorModel, range_m: float, columns: tuple[int, int]) -> np.ndarray:
    """(W,) the reference curtain: the sheet's plane in its columns, laser off elsewhere."""
    out = np.full(model.width, np.nan)
    a, b = columns
    out[a:b] = planar_ranges(model, range_m)[a:b]
    return out


def random_ranges(model: SensorModel, rng: np.random.Generator, min_m: float, max_m: float) -> np.ndarray:
    """(W,) a random smooth depth profile within [min_m, max_m] that the galvo can follow."""
    w = model.width
    x = np.arange(w) / max(1, w - 1)
    z0 = rng.uniform(min_m, max_m)
    amp = rng.uniform(0.0, 0.5 * (max_m - min_m), size=3)
    freq = rng.uniform(0.5, 3.0, size=3)
    phase = rng.uniform(0.0, 2 * math.pi, size=3)
    wave = (amp[:, None] * np.sin(2 * math.pi * freq[:, None] * x[None, :] + phase[:, None])).sum(axis=0)
    for _ in range(12):
        z = np.clip(z0 + wave, min_m, max_m)
        ranges = z / model.column_dirs_xz[:, 1]
        if model.galvo_feasible(ranges):
            return ranges
        wave = 0.5 * wave
    return planar_ranges(model, z0)


class Scheduler:
    """Hands out one Slot per frame (see the module docstring for the policy)."""

    def __init__(
        self,
        config: SensorConfig,
        model: SensorModel,
        *,
        seed: int,
        start_ns: int,
        reference_columns: tuple[int, int],
        learn: int = 3,
        max_wait_s: float = 0.05,
    ):
        self.config = config
        self.model = model
        self.pattern = list(config.schedule)
        self._rng = np.random.default_rng(seed)
        self._i = 0
        self._learn_left = learn
        self._last_ref_ns: int | None = None
        self.max_wait_s = max_wait_s
        self.depths_m = np.arange(config.sweep_min_m, config.sweep_max_m + 0.5 * config.sweep_step_m, config.sweep_step_m)
        self._sweep_base = int(start_ns // 1_000_000)
        self._sweep_count = 0
        self._sweep_index = 0
        self._reference = reference_ranges(model, config.reference.range_m, reference_columns)

    @property
    def sweep_size(self) -> int:
        return int(self.depths_m.size)

    def _frames_to_non_safety(self, start: int) -> int:
        """Slots from slot index start until the next non-safety slot of the pattern (huge if none)."""
        n = len(self.pattern)
        for k in range(n):
            if self.pattern[(start + k) % n] != "safety":
                return k
        return 10**9

    def reference_missed(self) -> None:
        """A reference slot was not imaged (the device missed it): the next slot planned is a
        reference slot instead (while learning too: the check needs its clean frames)."""
        self._learn_left += 1

    def next(self, now_ns: int) -> Slot:
        """The slot of the frame starting at now_ns."""
        if self._learn_left > 0:
            self._learn_left -= 1
            self._last_ref_ns = now_ns
            return Slot("reference", self._reference)
        kind = self.pattern[self._i % len(self.pattern)]
        period_ns = self.config.reference.period_s * 1e9
        since_ns = now_ns - (self._last_ref_ns if self._last_ref_ns is not None else now_ns - period_ns)
        frame_ns = self.config.frame_period_s * 1e9
        if kind not in ("safety", "reference"):
            # take this non-safety slot if waiting for the next one would overrun the period
            gap_ns = (1 + self._frames_to_non_safety(self._i + 1)) * frame_ns
            if since_ns + gap_ns >= period_ns - 0.5 * frame_ns:
                self._i += 1
                self._last_ref_ns = now_ns
                return Slot("reference", self._reference)
        elif kind == "safety" and since_ns >= period_ns and self._frames_to_non_safety(self._i) * frame_ns > self.max_wait_s * 1e9:
            # overdue and no non-safety slot soon: this safety frame waits one frame
            self._last_ref_ns = now_ns
            return Slot("reference", self._reference)
        self._i += 1
        if kind == "safety":
            return Slot("safety")
        if kind == "reference":
            self._last_ref_ns = now_ns
            return Slot("reference", self._reference)
        if kind == "random":
            return Slot("random", random_ranges(self.model, self._rng, self.config.sweep_min_m, self.config.sweep_max_m))
        idx = self._sweep_index
        slot = Slot("sweep", planar_ranges(self.model, float(self.depths_m[idx])), self._sweep_base + self._sweep_count, idx, self.sweep_size)
        self._sweep_index += 1
        if self._sweep_index >= self.sweep_size:
            self._sweep_index = 0
            self._sweep_count += 1
        return slot
