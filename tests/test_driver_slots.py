"""The driver's slot clock: the camera's grid, its buffers, and which curtain each slot images."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.plc_driver.slots import Slot, SlotClock

P = 16_000_000  # a 16 ms frame period


def test_a_slot_is_due_only_once_its_exposure_has_ended():
    clock = SlotClock(P, first_end_ns=1000)
    assert clock.due(999) is None
    slot = clock.due(1000)
    assert slot == Slot(1000 - P, buffered=False)
    clock.imaged(slot)
    assert clock.due(1000 + P - 1) is None and clock.next_ns == 1000 + P


def test_a_short_lag_is_imaged_from_the_buffer_in_order():
    clock = SlotClock(P, first_end_ns=0, backlog=3)
    now = 2 * P + 5  # two more slots ended while the loop was busy
    starts = []
    while (slot := clock.due(now)) is not None:
        assert clock.settle(slot, lambda start: False)
        clock.imaged(slot)
        starts.append((slot.start_ns, slot.buffered))
    assert starts == [(-P, True), (0, True), (P, False)]
    assert clock.take_counts() == (2, 0) and clock.take_counts() == (0, 0)


def test_beyond_the_buffer_the_oldest_slots_are_dropped():
    clock = SlotClock(P, first_end_ns=0, backlog=3)
    slot = clock.due(10 * P)  # ten slots ended behind the first: only three are held
    assert clock.dropped == 7
    assert slot == Slot(6 * P, buffered=True)


def test_a_buffered_slot_with_a_stale_curtain_is_dropped_but_the_live_one_is_imaged():
    clock = SlotClock(P, first_end_ns=0, backlog=3)
    now = 2 * P
    imaged = []
    while (slot := clock.due(now)) is not None:
        if clock.settle(slot, lambda start: True):  # the planner stalled: every curtain is stale
            clock.imaged(slot)
            imaged.append(slot)
    assert imaged == [Slot(P, buffered=False)]  # the newest slot is always imaged, stale or not
    assert clock.dropped == 2


def test_a_slot_images_the_curtains_that_arrived_before_its_exposure_began():
    clock = SlotClock(P, first_end_ns=P)
    clock.curtain_arrived(-5, "a")
    clock.curtain_arrived(0, "b")
    clock.curtain_arrived(3, "c")  # arrived during the exposure: the next slot's
    slot = clock.due(P)
    assert clock.curtains_for(slot) == ["a", "b"]
    clock.imaged(slot)
    assert clock.curtains_for(clock.due(2 * P)) == ["c"]


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        SlotClock(0, 0)
    with pytest.raises(ValueError):
        SlotClock(P, 0, backlog=-1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=8 * P), min_size=1, max_size=40), st.integers(min_value=0, max_value=5))
def test_slots_are_imaged_in_order_on_the_grid_and_every_ended_slot_is_accounted_for(steps, backlog):
    clock = SlotClock(P, first_end_ns=0, backlog=backlog)
    now, last, imaged = 0, None, 0
    for dt in steps:
        now += dt
        while (slot := clock.due(now)) is not None:
            assert slot.start_ns % P == 0 and slot.start_ns + P <= now  # on the grid, ended
            assert last is None or slot.start_ns > last  # never twice, never backwards
            assert (now - (slot.start_ns + P)) // P <= backlog  # never older than the buffer holds
            assert clock.settle(slot, lambda start: False)
            clock.imaged(slot)
            last, imaged = slot.start_ns, imaged + 1
    # every slot that ended was imaged or dropped
    assert imaged + clock.dropped == clock.next_ns // P
