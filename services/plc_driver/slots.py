"""The driver's slot clock: which frame to image when, as a camera's buffers would hold them.

Frames follow the camera's clock: a fixed grid of slots one frame period long. A slot is imaged
once its exposure has ended (its capture stamp lies in the past, as a camera's would), with the
curtain that had arrived when its exposure began.

When the loop falls behind (a frame took longer than a period, or the machine stalled), the
slots that ended meanwhile wait as a camera's buffers hold them, up to ``backlog`` of them, and
are imaged one after the other; older ones are dropped, the oldest first, as a camera
overwrites its oldest buffer. A buffered slot whose curtain was already stale is dropped too
(imaged, it could only report the curtain stale; the live slot and the arbiter's detection
deadline speak for that time). The newest slot is always imaged, stale or not.

Pure: time is passed in, nothing is imaged here. :class:`services.plc_driver.node.DriverService`
asks :meth:`SlotClock.due` on its frame deadline and tells it what became of the slot.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

BACKLOG_FRAMES = 3  # ended slots held while the loop catches up (a camera's spare buffers)
HELD_CURTAINS = 8  # curtains received but not yet in force (a slot takes those that preceded it)


@dataclass(frozen=True)
class Slot:
    """One slot to image: its exposure start, and whether it waited in the buffer."""

    start_ns: int
    buffered: bool


class SlotClock:
    """The slot grid, the camera's buffers and the curtains waiting for their slot."""

    def __init__(self, period_ns: int, first_end_ns: int, *, backlog: int = BACKLOG_FRAMES, held_curtains: int = HELD_CURTAINS):
        if period_ns <= 0 or backlog < 0:
            raise ValueError(f"period_ns must be > 0 and backlog >= 0, got {period_ns}, {backlog}")
        self.period_ns, self.backlog = int(period_ns), int(backlog)
        self.next_ns = int(first_end_ns)  # end of the next slot to image
        self.late = 0  # slots imaged from the buffer
        self.dropped = 0  # slots overwritten, or skipped as stale
        self._arrived: deque[tuple[int, Any]] = deque(maxlen=held_curtains)

    def curtain_arrived(self, recv_ns: int, curtain: Any) -> None:
        """A curtain received at recv_ns; it is in force for the slots that begin after it."""
        self._arrived.append((recv_ns, curtain))

    def due(self, now_ns: int) -> Slot | None:
        """The slot to image now (the oldest still buffered), or None while the next one is
        still exposing. Slots beyond the buffer are dropped here, the oldest first."""
        if now_ns < self.next_ns:
            return None
        behind = (now_ns - self.next_ns) // self.period_ns  # slots that have also ended since
        if behind > self.backlog:  # more than the camera holds: the oldest are gone
            self.dropped += behind - self.backlog
            self.next_ns += (behind - self.backlog) * self.period_ns
        return Slot(self.next_ns - self.period_ns, behind > 0)

    def curtains_for(self, slot: Slot) -> list[Any]:
        """The curtains that had arrived when the slot's exposure began, oldest first (taken)."""
        out = []
        while self._arrived and self._arrived[0][0] <= slot.start_ns:
            out.append(self._arrived.popleft()[1])
        return out

    def settle(self, slot: Slot, curtain_stale_at: Callable[[int], bool]) -> bool:
        """After loading the slot's curtains: True to image it, False when it is a buffered slot
        whose curtain was already stale (dropped; the clock moved on)."""
        if slot.buffered and curtain_stale_at(slot.start_ns):
            self.dropped += 1
            self.next_ns += self.period_ns
            return False
        return True

    def imaged(self, slot: Slot) -> None:
        """The slot was imaged: move on to the next."""
        if slot.buffered:
            self.late += 1
        self.next_ns += self.period_ns

    def take_counts(self) -> tuple[int, int]:
        """(late, dropped) since the last call (for the driver's periodic rate line)."""
        out = (self.late, self.dropped)
        self.late = self.dropped = 0
        return out
