"""The bus: sessions through an in-process router exchange every message type with the
safety QoS; liveliness tokens appear and vanish; malformed payloads are counted, not fatal."""

from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages as m
from common.bus import BULK, SAFETY, Bus, ZenohOptions, zenoh_config
from common.errors import DecodeError
from common.keys import Keys
from conftest import wait_until
from test_messages import messages, same

KEYS = Keys("plcsafe/test")


def _permit(**kw) -> m.Permit:
    """A well-formed Permit as a bus payload (the bus neither signs nor verifies; zero signature)."""
    return m.Permit(key_id="0" * 16, signature=bytes(64), **kw)


def _collect(bus: Bus, n: int, timeout_s: float = 5.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += [r for r in bus.poll(0.05) if r.alive is None]
    return got


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_message_type_crosses_the_router_with_safety_qos(router, data):
    example = {cls: data.draw(messages(cls)) for cls in m.REGISTRY.values()}
    with Bus(router.client(), KEYS, "test_pub", "a") as a, Bus(router.client(), KEYS, "test_sub", "b") as b:
        b.subscribe(KEYS.everything)
        pub = a.publisher(KEYS.arbiter_state, SAFETY)
        time.sleep(0.3)  # subscriber declaration propagates through the router
        for msg in example.values():
            pub.put(msg)
        got = _collect(b, len(example))
    assert len(got) == len(example)
    assert all(r.error is None for r in got)
    for r, sent in zip(got, example.values()):
        assert same(r.message, sent), type(sent).__name__


def test_order_and_content_preserved_for_a_stream(router):
    with Bus(router.client(), KEYS, "p", "a") as a, Bus(router.client(), KEYS, "s", "b") as b:
        sub = b.subscribe(KEYS.joints("r1"))
        pub = a.publisher(KEYS.joints("r1"), SAFETY)
        time.sleep(0.3)
        for i in range(200):
            pub.put(m.JointState(stamp_ns=i, seq=i, robot="r1", names=["j"], position=[i * 0.01], velocity=[0.0]))
        got = _collect(b, 200)
    assert [r.message.seq for r in got] == list(range(200))
    assert sub.received == 200 and sub.errors == 0


def test_latest_only_subscription_keeps_the_newest(router):
    with Bus(router.client(), KEYS, "p", "a") as a, Bus(router.client(), KEYS, "s", "b") as b:
        b.subscribe(KEYS.curtain("s1"), depth=1)
        pub = a.publisher(KEYS.curtain("s1"), BULK)
        time.sleep(0.3)
        for i in range(50):
            pub.put(_permit(stamp_ns=i, seq=i, robot="r", allowed=True, reason="", valid_until_ns=i))
        time.sleep(0.5)
        got = list(b.poll(0.0))
    assert len(got) == 1 and got[0].message.seq == 49


def test_poll_hands_out_the_urgent_subscriptions_first(router):
    """What arrived together comes in arrival order, except that the subscriptions named
    ``first`` (a service's stop path) come before the rest, still in their own order."""
    with Bus(router.client(), KEYS, "p", "a") as a, Bus(router.client(), KEYS, "s", "b") as b:
        joints = b.subscribe(KEYS.joints("r1"))
        dets = b.subscribe(KEYS.detections("s1"))
        pub_j = a.publisher(KEYS.joints("r1"), SAFETY)
        pub_d = a.publisher(KEYS.detections("s1"), SAFETY)
        time.sleep(0.3)
        for i in range(3):
            pub_j.put(m.JointState(stamp_ns=i, seq=i, robot="r1", names=["j"], position=[0.0], velocity=[0.0]))
            pub_d.put(_permit(stamp_ns=i, seq=10 + i, robot="r", allowed=True, reason="", valid_until_ns=i))
        assert wait_until(lambda: len(joints.queue) == 3 and len(dets.queue) == 3, 5.0)
        got = [(r.sub is dets, r.message.seq) for r in b.poll(0.0, first=[dets])]
    assert got == [(True, 10), (True, 11), (True, 12), (False, 0), (False, 1), (False, 2)]


def test_malformed_payload_is_counted_and_reported_not_raised(router):
    with Bus(router.client(), KEYS, "p", "a") as a, Bus(router.client(), KEYS, "s", "b") as b:
        sub = b.subscribe(KEYS.detections("s1"))
        time.sleep(0.3)
        a.session.put(KEYS.detections("s1"), b"\x93\x01\x02")
        a.put(KEYS.detections("s1"), _permit(stamp_ns=1, seq=1, robot="r", allowed=False, reason="", valid_until_ns=0), SAFETY)
        got = _collect(b, 2)
    # different priorities may overtake each other: compare as a set
    bad = [r for r in got if r.message is None]
    good = [r for r in got if r.message is not None]
    assert len(bad) == 1 and isinstance(bad[0].error, DecodeError) and len(good) == 1
    assert sub.errors == 1 and b.decode_log.total == 1


def test_liveliness_token_appears_and_vanishes(router):
    with Bus(router.client(), KEYS, "watcher", "w") as w:
        sub = w.watch_liveliness(KEYS.alive_of("plc_driver"))
        events: list = []
        with Bus(router.client(), KEYS, "plc_driver", "plc-blue"):
            assert wait_until(lambda: events.extend(r for r in w.poll(0.05) if r.sub is sub) or any(e.alive for e in events))
        assert wait_until(lambda: events.extend(r for r in w.poll(0.05) if r.sub is sub) or any(e.alive is False for e in events))
    assert events[0].key == KEYS.alive("plc_driver", "plc-blue")


def test_bad_cfg_flag_is_a_clear_error():
    with pytest.raises(ValueError, match="KEY:VALUE"):
        zenoh_config(ZenohOptions(cfg=("no-colon",)))


def test_options_round_trip_to_argv():
    import argparse

    from common.bus import add_zenoh_args

    opts = ZenohOptions(mode="client", connect=("tcp/127.0.0.1:1",), listen=(), no_multicast_scouting=True, cfg=("a:1",))
    ap = add_zenoh_args(argparse.ArgumentParser())
    assert ZenohOptions.from_args(ap.parse_args(opts.to_argv())) == opts
