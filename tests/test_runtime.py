"""The node runtime: timers, dispatch, invalid input, ordered outputs, per-class senders, and
the same service on a virtual clock in memory and on the wall clock over Zenoh."""

from __future__ import annotations

import threading
import time

import pytest

from common import messages as m
from common.bus import Bus, Shutdown
from common.keys import Keys
from common.runtime import Input, Liveliness, QoS, Runtime, Service, Timer, VirtualClock, run
from common.runtime.memory import MemoryBus, MemoryTransport, key_matches, lockstep
from conftest import wait_until

KEYS = Keys("plcsafe/test")
MS = 1_000_000


def joints(robot: str, seq: int, stamp_ns: int) -> m.JointState:
    return m.JointState(stamp_ns=stamp_ns, seq=seq, robot=robot, names=["j"], position=[0.0], velocity=[0.0])


class Echo(Service):
    """Answers each joint state of r1 with a status (STATE) after a permit (SAFETY); beats at 10 Hz."""

    name = "echo"

    def __init__(self, node_id: str = "e"):
        self.node_id, self.keys = node_id, KEYS
        self.seen: list[tuple[int, int]] = []  # (seq, now_ns)
        self.invalid: list[str] = []
        self.beats: list[int] = []
        self.alive: list[tuple[str, bool]] = []
        self.order: list[str] = []

    def inputs(self):
        return [Input(KEYS.joints("r1"), m.JointState, self.on_joints, owner=("robot", "r1")),
                Liveliness(KEYS.alive_of("peer"), lambda key, alive, now: self.alive.append((key, alive)) or [])]

    def timers(self):
        return [Timer(self.on_beat, period_s=0.1)]

    def on_joints(self, msg: m.JointState, now_ns: int):
        self.seen.append((msg.seq, now_ns))
        permit = m.Permit(stamp_ns=now_ns, seq=msg.seq, robot="r1", allowed=True, valid_until_ns=now_ns + 1, reason="", key_id="0" * 16, signature=bytes(64))
        status = m.RobotStatus(stamp_ns=now_ns, seq=msg.seq, robot="r1", mode="moving", speed_mps=0.0)
        return [(KEYS.permit("r1"), permit, QoS.SAFETY), lambda t: self.order.append("after-permit") or [],
                (KEYS.status("r1"), status, QoS.STATE)]

    def on_invalid(self, inp, key, reason, now_ns):
        self.invalid.append(reason)
        return []

    def on_beat(self, now_ns: int):
        self.beats.append(now_ns)
        return []


class Player(Service):
    """Publishes r1's joints every 25 ms of virtual time, and one of r2 on r1's key at 60 ms."""

    name = "player"

    def __init__(self):
        self.node_id, self.keys, self.seq = "p", KEYS, 0
        self.permits: list[tuple[int, int]] = []

    def inputs(self):
        return [Input(KEYS.permit("r1"), m.Permit, lambda msg, now: self.permits.append((msg.seq, now)) or [])]

    def timers(self):
        return [Timer(self.tick, period_s=0.025)]

    def tick(self, now_ns: int):
        self.seq += 1
        outs = [(KEYS.joints("r1"), joints("r1", self.seq, now_ns), QoS.SAFETY)]
        if now_ns == 50 * MS:
            outs.append((KEYS.joints("r1"), joints("r2", 999, now_ns), QoS.SAFETY))
        return outs


def test_key_matching_follows_zenoh_wildcards():
    assert key_matches("a/*/c", "a/b/c") and not key_matches("a/*/c", "a/b/x/c")
    assert key_matches("a/**", "a/b/x/c") and key_matches("a/**/c", "a/c") and not key_matches("a/b", "a/b/c")


def test_a_service_runs_on_a_virtual_clock_without_zenoh():
    clock = VirtualClock(0)
    mem = MemoryBus(clock)
    echo, player = Echo(), Player()
    with Runtime(echo, MemoryTransport(mem, KEYS), clock) as a, Runtime(player, MemoryTransport(mem, KEYS), clock) as b:
        lockstep([a, b], clock, until_ns=200 * MS)
        # the echo's beat fired at start and every 100 ms of virtual time, never in between
        assert echo.beats == [0, 100 * MS, 200 * MS]
        # every joint state of r1 reached the handler with the virtual time of publication
        assert [s for s, _ in echo.seen] == list(range(1, 10))
        assert [t for _, t in echo.seen] == [25 * MS * i for i in range(9)]
        # the one naming r2 was refused before the handler, counted, and reported
        assert echo.invalid == ["expected JointState of 'r1', got JointState of 'r2'"]
        assert a.invalid == {KEYS.joints("r1"): 1}
        # the answers came back in order, at the same virtual instant
        assert player.permits == echo.seen
        assert echo.order == ["after-permit"] * 9
    # closing the player retracts its token
    assert KEYS.alive("player", "p") not in mem.tokens


def test_liveliness_history_and_changes_reach_the_service():
    clock = VirtualClock(0)
    mem = MemoryBus(clock)
    mem.token(KEYS.alive("peer", "x"), True)
    echo = Echo()
    with Runtime(echo, MemoryTransport(mem, KEYS), clock) as rt:
        rt.turn(rt.transport.wait(0))
        mem.token(KEYS.alive("peer", "x"), False)
        mem.token(KEYS.alive("other", "y"), True)
        rt.turn(rt.transport.wait(0))
    assert echo.alive == [(KEYS.alive("peer", "x"), True), (KEYS.alive("peer", "x"), False)]


def test_a_periodic_timer_resumes_from_now_after_a_stall():
    clock = VirtualClock(0)
    echo = Echo()
    with Runtime(echo, MemoryTransport(MemoryBus(clock), KEYS), clock) as rt:
        rt.turn([])
        clock.set(1000 * MS)  # a 1 s stall: one beat now, not ten
        rt.turn([])
        rt.turn([])
        assert echo.beats == [0, 1000 * MS]
        assert rt.next_deadline_ns() == 1100 * MS


def test_a_timer_needs_one_schedule():
    with pytest.raises(ValueError):
        Timer(lambda t: [])
    with pytest.raises(ValueError):
        Timer(lambda t: [], period_s=0.1, next_ns=lambda: 0)
    with pytest.raises(ValueError):
        Timer(lambda t: [], period_s=0.0)


class _BlockingPublisher:
    """Stands in for a zenoh publisher whose put waits on a congested link (until released)."""

    def __init__(self, key: str):
        self.key, self.release, self.put_seqs, self.sent = key, threading.Event(), [], 0
        self.entered = threading.Event()

    def put(self, msg) -> None:
        self.entered.set()
        self.release.wait(5.0)
        self.put_seqs.append(msg.seq)


def test_a_blocked_state_sender_drops_its_oldest_and_never_blocks_the_caller():
    from common.runtime.zenoh import _Sender

    dropped: list[str] = []
    sender = _Sender(QoS.STATE, 4, lambda key, qos, exc=None: dropped.append(key))
    pub = _BlockingPublisher("k")
    try:
        sender.submit(pub, joints("r1", 0, 0))
        assert pub.entered.wait(2.0)  # the sender thread is now stuck in put
        for seq in range(1, 11):
            sender.submit(pub, joints("r1", seq, 0))  # returns at once although put is blocked
        assert dropped == ["k"] * 6  # 10 queued behind a limit of 4
        pub.release.set()
        assert sender.drain(5.0)
        assert pub.put_seqs == [0, 7, 8, 9, 10]  # the newest were kept, in order
    finally:
        pub.release.set()
        sender.close()


def test_a_service_runs_over_zenoh_with_readiness_and_shutdown(router):
    echo = Echo("z")
    shutdown, ready = Shutdown(install=False), threading.Event()
    rc: dict = {}
    th = threading.Thread(target=lambda: rc.setdefault("rc", run(echo, router.client(), shutdown=shutdown, ready=ready)), daemon=True)
    th.start()
    try:
        assert ready.wait(10.0)
        with Bus(router.client(), KEYS, "peer", "q") as bus:
            permits = bus.subscribe(KEYS.permit("r1"))
            statuses = bus.subscribe(KEYS.status("r1"))
            pub = bus.publisher(KEYS.joints("r1"), {})
            got: list = []

            def more() -> bool:
                pub.put(joints("r1", len(echo.seen) + 1, time.time_ns()))
                got.extend(r for r in bus.poll(0.05) if r.message is not None)
                return any(r.sub is permits for r in got) and any(r.sub is statuses for r in got)

            assert wait_until(more, 10.0)
            bus.put(KEYS.joints("r1"), m.Permit(stamp_ns=1, seq=1, robot="r1", allowed=False, valid_until_ns=1, reason="", key_id="0" * 16, signature=bytes(64)), {})
            assert wait_until(lambda: echo.invalid, 5.0)
            assert echo.invalid[0] == "expected JointState, got Permit"
            assert wait_until(lambda: (KEYS.alive("peer", "q"), True) in echo.alive, 5.0)
    finally:
        shutdown.set()
        th.join(10.0)
    assert not th.is_alive() and rc["rc"] == 0


def test_a_service_that_cannot_start_still_leaves_the_bus():
    class Broken(Echo):
        def start(self, now_ns):
            raise ValueError("no such speed scale")

    clock = VirtualClock(0)
    mem = MemoryBus(clock)
    with pytest.raises(ValueError, match="speed scale"):
        with Runtime(Broken(), MemoryTransport(mem, KEYS), clock):
            pass
    assert not mem.tokens and not mem.transports  # its token retracted, its transport closed
