"""The driver's slot clock: the camera's grid, each slot submitted a period ahead and received after it."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.plc_driver.slots import Slot, SlotClock

P = 16_000_000  # a 16 ms frame period


def test_a_slot_is_submitted_a_period_ahead_and_received_once_its_exposure_has_ended():
    clock = SlotClock(P, first_start_ns=P // 2)
    assert clock.to_submit(0) == [Slot(0, P // 2), Slot(1, P // 2 + P)]  # both begin within 1.5 periods
    assert clock.to_submit(0) == []
    assert clock.due(P // 2 + P - 1) is None  # slot 0 still exposing
    assert clock.to_submit(clock.next_ns) == [Slot(2, P // 2 + 2 * P)]  # the turn at its end: the one after next
    assert clock.due(clock.next_ns) == Slot(0, P // 2)
    assert clock.next_ns == P // 2 + 2 * P and clock.take_late() == 0


def test_after_a_stall_every_slot_is_submitted_and_received_in_order():
    clock = SlotClock(P, first_start_ns=0)
    assert clock.to_submit(-P) == [Slot(0, 0)]
    now = 5 * P + 3  # the loop stalled: slots 1..5 were not submitted before they began
    late = clock.to_submit(now)
    assert [s.seq for s in late] == [1, 2, 3, 4, 5, 6]
    assert [s.start_ns <= now for s in late] == [True] * 5 + [False]  # the device refuses the first five
    got = []
    while (slot := clock.due(now)) is not None:
        got.append(slot.seq)
    assert got == [0, 1, 2, 3, 4]  # every ended slot is received (the device says which it missed)
    assert clock.take_late() == 4 and clock.take_late() == 0


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        SlotClock(0, 0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=8 * P), min_size=1, max_size=40))
def test_slots_are_submitted_before_received_on_the_grid_each_once(steps):
    clock = SlotClock(P, first_start_ns=P // 2)
    now, submitted, received = 0, [], []
    for dt in steps:
        now += dt
        submitted += clock.to_submit(now)
        while (slot := clock.due(now)) is not None:
            assert slot.start_ns + P <= now  # ended
            received.append(slot)
    assert submitted == [clock.slot(k) for k in range(len(submitted))]  # each once, in order
    assert received == submitted[: len(received)]  # received in the order submitted, none skipped
    assert clock.slot(len(received)).start_ns + P > now  # every slot that ended was received
    assert submitted[-1].start_ns > now  # and the next one to begin is submitted
