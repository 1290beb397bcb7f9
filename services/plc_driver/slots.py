"""The driver's slot clock: when to submit each slot's curtain and when to receive its frame.

Frames follow the camera's clock: a fixed grid of slots one frame period long, slot k exposing
``[first_start_ns + k·P, first_start_ns + (k + 1)·P)``. A slot's curtain is submitted to the device
about a period before its exposure begins (at the end of the slot two before it, when the
driver turns anyway), and replaced by every newer curtain that arrives before it begins, so it images
the latest curtain that had arrived when its exposure began, as a real device must load it. Its
frame is received once its exposure has ended (its capture stamp lies in the past, as a
camera's would).

Every slot is submitted and received, in order, whatever the load: a slot whose turn to submit
comes only after its exposure began is still submitted (the device refuses it as late and
reports the slot missed), and when the loop falls behind, the ended slots are received one after
the other from the camera's buffers (the device reports those it no longer holds as missed). So
a missed slot is always reported, never skipped here.

Pure: time is passed in, nothing is imaged here. :class:`services.plc_driver.node.DriverService`
asks it on its frame deadline.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Slot:
    """One slot of the grid: its number and exposure start."""

    seq: int
    start_ns: int


class SlotClock:
    """The slot grid, the slots submitted ahead and the next one to receive."""

    def __init__(self, period_ns: int, first_start_ns: int):
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns, self.first_start_ns = int(period_ns), int(first_start_ns)
        self.submitted = 0  # slots submitted so far (the next to submit)
        self.received = 0  # slots received so far (the next to receive)
        self.late = 0  # slots received from the camera's buffer (a period or more after their end)

    def slot(self, seq: int) -> Slot:
        return Slot(seq, self.first_start_ns + seq * self.period_ns)

    @property
    def next_ns(self) -> int:
        """The end of the next slot to receive (the driver's next turn)."""
        return self.slot(self.received).start_ns + self.period_ns

    def to_submit(self, now_ns: int) -> list[Slot]:
        """The slots to submit now, in order: every one not yet submitted that begins within
        1.5 periods from now (so at the turn that ends slot k, slot k + 2; those that began
        already included: they come back missed)."""
        out = []
        while self.slot(self.submitted).start_ns <= now_ns + self.period_ns + self.period_ns // 2:
            out.append(self.slot(self.submitted))
            self.submitted += 1
        return out

    def due(self, now_ns: int) -> Slot | None:
        """The oldest submitted slot whose exposure has ended, or None (taken: receive it)."""
        if self.received >= self.submitted or now_ns < self.next_ns:
            return None
        if now_ns - self.next_ns >= self.period_ns:
            self.late += 1
        slot = self.slot(self.received)
        self.received += 1
        return slot

    def take_late(self) -> int:
        """Slots received from the buffer since the last call (for the driver's rate line)."""
        out, self.late = self.late, 0
        return out
