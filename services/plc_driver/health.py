"""Eye safety (paper V-A): the reference-sheet check and the sensor's latched health state.

Once per ``reference.period_s`` the driver images a curtain on the white reference sheet fixed in
the reference columns. The mean return over those columns must match the expected intensity
(configured, or learned from the first clean checks when ``expected_intensity = 0``) within the
relative tolerance. A mismatch means the laser or galvo is not doing what it is told: the caller
switches the laser off and every Detection from then on says ``healthy = false``. Faults latch
until the driver restarts (a person must look at a sensor that failed its eye-safety check).

Classification: a galvo that does not follow (stuck, shifted) leaves some reference columns dark
and others lit, or all dark; a laser power drop lowers every column alike. Both are faults; the
flags say which part is suspected. Pure numpy; never imports zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.config import ReferenceConfig

LEARN_CHECKS = 3  # clean checks averaged to learn the expected return


@dataclass(frozen=True)
class ReferenceResult:
    """One reference check: the mean return, what was expected, and the verdict."""

    measured: float
    expected: float
    ok: bool
    lit_fraction: float  # reference columns whose return is at least half the expected


@dataclass
class HealthState:
    """The sensor's health as the driver knows it (mutable, owned by the driver core)."""

    laser_on: bool = True
    laser_ok: bool = True
    galvo_ok: bool = True
    last_reference_ns: int = 0
    fault: str | None = None
    reference_intensity: float = 0.0
    learned: bool = False
    # The sensor's pose (common.pose): a refinement beyond the cell's bound latches this fault
    # (the laser stays on: the eye-safety check is unaffected); the one adopted, (m, deg).
    pose_fault: str | None = None
    pose_offset: tuple[float, float] = (0.0, 0.0)

    @property
    def healthy(self) -> bool:
        """Detections may be trusted: no fault and the reference return is known good."""
        return self.fault is None and self.pose_fault is None and self.learned and self.laser_on

    def key(self) -> tuple:
        """What a Health message carries (to publish on change)."""
        return (self.laser_on, self.laser_ok, self.galvo_ok, self.fault, self.learned, self.pose_fault, self.pose_offset)

    def fault_text(self) -> str | None:
        """The Health message's fault: the eye-safety fault and the pose fault, or why the
        sensor is not yet trusted."""
        faults = [f for f in (self.fault, self.pose_fault) if f is not None]
        if faults:
            return "; ".join(faults)
        return None if self.learned else "reference check pending"


@dataclass
class ReferenceMonitor:
    """Checks reference frames against the expected return; learns it when not configured."""

    config: ReferenceConfig
    noise_floor: float
    learn_checks: int = LEARN_CHECKS
    _samples: list[float] = field(default_factory=list)
    expected: float = 0.0

    def __post_init__(self) -> None:
        self.expected = float(self.config.expected_intensity)

    @property
    def learned(self) -> bool:
        return self.expected > 0.0

    def measure(self, intensity: np.ndarray, columns: tuple[int, int]) -> tuple[float, np.ndarray]:
        """Mean return over the reference columns of intensity (H, W), and per column."""
        a, b = columns
        per_col = intensity[:, a:b].mean(axis=0, dtype=np.float64)
        return float(per_col.mean()), per_col

    def check(self, intensity: np.ndarray, columns: tuple[int, int], state: HealthState, capture_ns: int) -> ReferenceResult:
        """Run one check on a reference frame and update state (a fault latches)."""
        measured, per_col = self.measure(intensity, columns)
        state.last_reference_ns = int(capture_ns)
        state.reference_intensity = max(0.0, measured)
        if not self.learned:
            if measured < 4.0 * self.noise_floor:
                self._fault(state, f"no reference return at start-up ({measured:.3f}, need > {4 * self.noise_floor:.3f})", per_col, measured)
                return ReferenceResult(measured, 0.0, False, 0.0)
            self._samples.append(measured)
            if len(self._samples) < self.learn_checks:
                return ReferenceResult(measured, 0.0, True, 1.0)
            mean = float(np.mean(self._samples))
            spread = (max(self._samples) - min(self._samples)) / mean
            if spread > self.config.tolerance:
                self._fault(state, f"reference return unstable at start-up (spread {spread:.0%})", per_col, mean)
                return ReferenceResult(measured, mean, False, 0.0)
            self.expected = mean
            state.learned = True
            return ReferenceResult(measured, mean, True, 1.0)
        state.learned = True
        lit = float(np.mean(per_col >= 0.5 * self.expected))
        deviation = (measured - self.expected) / self.expected
        ok = abs(deviation) <= self.config.tolerance
        if not ok and state.fault is None:
            self._fault(state, f"reference return {measured:.3f} vs expected {self.expected:.3f} ({deviation:+.0%})", per_col, self.expected)
        return ReferenceResult(measured, self.expected, ok, lit)

    def _fault(self, state: HealthState, text: str, per_col: np.ndarray, expected: float) -> None:
        if state.fault is not None:
            return
        lit = float(np.mean(per_col >= 0.5 * expected)) if expected > 0 else 0.0
        uniform = lit >= 0.75
        if lit == 0.0:
            state.laser_ok = state.galvo_ok = False
            cause = "laser or galvo fault (no return)"
        elif uniform:
            state.laser_ok = False
            cause = "laser power fault"
        else:
            state.galvo_ok = False
            cause = f"galvo fault ({lit:.0%} of the reference columns lit)"
        state.fault = f"eye-safety check failed: {text}: {cause}; laser off"
