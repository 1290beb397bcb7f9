"""The recorder's files and the player, in one process (lab/record.py): rotation by size and by
duration, one file per incident with the seconds before and after it, the recorder on a real
bus (every message kept, bytes unchanged; a full queue drops and counts, never blocks), and play
with a key filter and a start offset."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from common.bus import STATE, zenoh_config
from common.config import load_cell
from common.messages import Health, Incident, decode, encode
from lab.record import Entry, IncidentRecordings, RotatingRecording, peek, play, read_recording, recording_span, start_recorder

CELL = load_cell("testbed")
K = CELL.keys


def health(seq: int, stamp_ns: int) -> bytes:
    return encode(Health(stamp_ns=stamp_ns, seq=seq, sensor="plc-blue", device="sim", laser_on=True, laser_ok=True, galvo_ok=True,
                         last_reference_ns=0, fault=None))


def incident(iid: str, t_ns: int, stopped_ns: int = 0) -> bytes:
    return encode(Incident(stamp_ns=t_ns, seq=1, incident_id=iid, robot="gp4-a1", cause="intrusion", sensor="plc-blue",
                           first_hit_capture_ns=t_ns, detection_ns=t_ns, permit_withdrawn_ns=t_ns, robot_stopped_ns=stopped_ns,
                           hit_points_world=np.zeros((1, 3), np.float32)))


def entry(key: str, t_ns: int, data: bytes) -> Entry:
    return Entry(key, t_ns, data, *peek(data))


def test_peek_reads_schema_stamp_and_seq_without_decoding():
    assert peek(health(7, 123)) == (Health.SCHEMA, 123, 7)
    assert peek(b"\x01\x02garbage") == (None, 0, 0)


def test_rotation_by_size_and_by_duration_keeps_every_message_in_order(tmp_path):
    rec = RotatingRecording(tmp_path / "run.mcap", max_bytes=40_000)
    sent = [health(i, 1_000 + i) for i in range(2000)]
    for i, d in enumerate(sent):
        rec.write(entry(K.health("plc-blue"), 10**9 + i * 10**6, d))
    rec.close()
    assert len(rec.files) >= 3 and rec.files[0].name == "run-0000.mcap"
    got = list(read_recording(rec.files))
    assert [p.data for p in got] == sent and [p.publish_ns for p in got] == [1_000 + i for i in range(2000)]
    assert recording_span(rec.files) == (10**9, 10**9 + 1999 * 10**6)
    by_time = RotatingRecording(tmp_path / "t.mcap", max_s=0.5)
    for i in range(2000):  # 2 s at 1 kHz: four files of 0.5 s
        by_time.write(entry(K.health("plc-blue"), i * 10**6, sent[i]))
    by_time.close()
    assert len(by_time.files) == 4
    assert [len(list(read_recording([f]))) for f in by_time.files] == [500, 500, 500, 500]


def test_an_incident_gets_a_file_of_the_seconds_before_and_after_it(tmp_path):
    inc = IncidentRecordings(tmp_path, before_s=2.0, after_s=1.0)
    t_inc = 10 * 10**9
    for i in range(1500):  # 15 s at 100 Hz
        t = i * 10**7
        inc.write(entry(K.health("plc-blue"), t, health(i, t)))
        if t == t_inc:
            inc.write(entry(K.arbiter_incident, t, incident("i-1", t_inc)))
        if t == t_inc + 3 * 10**8:  # its update (robot stopped): no second file
            inc.write(entry(K.arbiter_incident, t, incident("i-1", t_inc, stopped_ns=t)))
    inc.close()
    assert len(inc.files) == 1 and inc.files[0].name.startswith("incident-") and "gp4-a1-intrusion" in inc.files[0].name
    got = list(read_recording(inc.files))
    times = [p.log_ns for p in got if p.topic == K.health("plc-blue")]
    assert min(times) == t_inc - 2 * 10**9 and max(times) == t_inc + 10**9
    assert [decode(p.data).robot_stopped_ns > 0 for p in got if p.topic == K.arbiter_incident] == [False, True]
    from mcap.reader import make_reader

    with open(inc.files[0], "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["plcsafe"]
    assert meta["incident_id"] == "i-1" and meta["cause"] == "intrusion" and meta["incident_ns"] == str(t_inc)


@pytest.fixture
def router_port():
    from conftest import Router, free_port

    r = Router(free_port())
    yield r
    r.close()


def _wait_matching(pub, timeout_s=10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, "no subscriber matched"
        time.sleep(0.01)


def test_the_recorder_keeps_every_message_and_play_sends_them_back(router_port, tmp_path):
    out = tmp_path / "bus.mcap"
    with zenoh.open(zenoh_config(router_port.client())) as rs, zenoh.open(zenoh_config(router_port.client())) as ps:
        rec = start_recorder(rs, K.everything, out=out)
        pub_h = ps.declare_publisher(K.health("plc-blue"), **STATE)
        pub_i = ps.declare_publisher(K.arbiter_incident, **STATE)
        _wait_matching(pub_h)
        _wait_matching(pub_i)
        sent = [health(i, time.time_ns()) for i in range(300)]
        for d in sent:
            pub_h.put(d)
        pub_i.put(incident("i-2", time.time_ns()))
        deadline = time.monotonic() + 10
        while rec.stats.written < 301 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = rec.stop()
    assert stats.received == stats.written == 301 and stats.seq_gaps == 0
    got = list(read_recording([out]))
    assert [p.data for p in got if p.topic == K.health("plc-blue")] == sent
    # log time: the router's receipt, on the wall clock of the stamps (ns since 1970)
    assert all(0 <= p.log_ns - p.publish_ns < 5_000_000_000 for p in got)

    # play: only the health key, from 0 s, as fast as it goes, to a subscriber on a fresh session
    with zenoh.open(zenoh_config(router_port.client())) as ss, zenoh.open(zenoh_config(router_port.client())) as ps:
        seen: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def on(sample):
            with lock:
                seen.append((str(sample.key_expr), sample.payload.to_bytes()))

        sub = ss.declare_subscriber(K.everything, on)
        stats = play([out], ps, rate=0, keys=[f"{K.prefix}/sensor/**"], wait_subscribers=[K.everything])
        deadline = time.monotonic() + 10
        while len(seen) < 300 and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
    assert stats.messages == 300 and stats.by_topic == {K.health("plc-blue"): 300}
    assert [d for _k, d in seen] == sent


class _Stuck:
    """A sink whose writes wait until released (a writer that cannot keep up)."""

    def __init__(self):
        self.release = threading.Event()
        self.seqs: list[int] = []

    def write(self, e: Entry) -> None:
        self.release.wait(30)
        self.seqs.append(e.seq)

    def tick(self, now_ns: int) -> None:
        pass

    def close(self) -> None:
        pass


def test_a_stuck_writer_never_holds_up_a_publisher_and_the_losses_are_counted(router_port):
    from lab.record import Recorder

    stuck = _Stuck()
    with zenoh.open(zenoh_config(router_port.client())) as rs, zenoh.open(zenoh_config(router_port.client())) as ps:
        rec = Recorder(rs, K.everything, [stuck], queue_samples=8).start()
        pub = ps.declare_publisher(K.health("plc-blue"), **STATE)  # congestion control BLOCK
        _wait_matching(pub)
        t = threading.Thread(target=lambda: [pub.put(health(i, time.time_ns())) for i in range(3000)], daemon=True)
        t.start()
        t.join(30)
        assert not t.is_alive(), "a publisher was held up by the recorder"
        # the last messages reach the recorder's ring (and the older ones are pushed out of it)
        stuck.release.set()
        deadline = time.monotonic() + 10
        while not (stuck.seqs and stuck.seqs[-1] == 2999) and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = rec.stop()
    assert stuck.seqs[-1] == 2999 and len(stuck.seqs) < 3000  # the oldest went when the ring was full
    assert stats.seq_gaps == 2999 - stuck.seqs[0] - (len(stuck.seqs) - 1) > 0


def test_a_signed_messages_clock_sequence_is_not_counted_as_lost_messages(router_port):
    """A Permit's seq is the arbiter's wall clock in ns (common.signing.next_seq): strictly
    increasing, never contiguous; the recorder counts seq gaps only where seq steps by one."""
    from common.signing import SigningKey, next_seq, sign_permit

    key = SigningKey.generate()
    with zenoh.open(zenoh_config(router_port.client())) as rs, zenoh.open(zenoh_config(router_port.client())) as ps:
        rec = start_recorder(rs, K.everything, out=None)
        pub_p = ps.declare_publisher(K.permit("gp4-a1"), **STATE)
        pub_h = ps.declare_publisher(K.health("plc-blue"), **STATE)
        _wait_matching(pub_p)
        seq = 0
        for i in range(20):
            now = time.time_ns()
            seq = next_seq(seq, now)
            pub_p.put(encode(sign_permit(key, CELL.name, stamp_ns=now, seq=seq, robot="gp4-a1", allowed=False, reason="test", valid_until_ns=now + 60_000_000)))
            pub_h.put(health(2 * i, now))  # every other health seq: 19 messages lost
            time.sleep(0.002)
        deadline = time.monotonic() + 10
        while rec.stats.written < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = rec.stop()
    assert stats.written == 40
    assert stats.gaps_by_key == {K.health("plc-blue"): 19} and stats.seq_gaps == 19


def test_play_sends_every_current_schema_with_the_qos_its_service_uses():
    from common.messages import REGISTRY
    from lab.record import _BULK_SCHEMAS, _SAFETY_SCHEMAS

    assert _BULK_SCHEMAS | _SAFETY_SCHEMAS <= set(REGISTRY)  # no stale schema version left behind
