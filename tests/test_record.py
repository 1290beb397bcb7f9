"""Recording and replaying a real run (issue 18): the cell's services as processes on a loopback
router with the recorder among them (``plcsafe record``, as ``plcsafe demo`` runs it), a person
walking in.

- The MCAP file, read back with the mcap reader, holds a channel per key with the schema of its
  messages, as many messages as the live observer saw on the keys it watched, and every message
  decodes with ``common.messages.decode``.
- ``plcsafe play`` of the recording into a fresh router, with the observer listening, gives the
  observer's report the same detections per actor and the same stops with the same causes.
- The driver on the replay device (``--device replay:FILE``) publishes, on a fresh router, the
  recorded Detections again: the same hit count for every frame.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from common.bus import loopback
from common.config import load_cell
from common.messages import (REGISTRY, ArbiterState, Detection, Health, Incident, JointState, Permit, RawFrame,
                             SafetyCurtain, WorldState, decode)
from conftest import Router, free_port
from deploy.demo import ONE_MACHINE_SAFETY, REPO, SCENARIOS, Run, demo_stack_text, derive_cell
from deploy.observe import Observer, scenario_actor_kinds
from deploy.report import Recording, detections_per_actor
from lab.record import read_recording
from test_e2e import _pump_until

CELL = load_cell("testbed")
SENSORS = [s.id for s in CELL.sensors]
SCENARIO = SCENARIOS / "walk.toml"
EDGE_NS = 500_000_000  # detections this close to the live window's ends are left out of comparisons




@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(recording path, the live observer's Recording, the keys it subscribed to)."""
    tmp = tmp_path_factory.mktemp("recorded")
    port = free_port()
    path = tmp / "recording.mcap"
    text = demo_stack_text(
        cell=str(derive_cell(CELL.path, tmp, **ONE_MACHINE_SAFETY)), router=f"tcp/127.0.0.1:{port}", scenario=str(SCENARIO),
        sim_args=["--duration-s", "120"], planner_args={}, driver_args={s: ["--decimate", "4"] for s in SENSORS},
        arbiter_args=["--incident-log", str(tmp / "incidents.jsonl")], sensors=SENSORS, with_reconstructor=False, record=str(path))
    run = Run(text, tmp, port)
    run.start()
    try:
        run.wait_ready(150)
        with Observer(CELL, loopback(port), actor_kinds=scenario_actor_kinds(str(SCENARIO))) as obs:
            def walker_seen_and_stopped() -> bool:
                hit = any(d.actor_hits.get("walker") for dets in obs.rec.detections.values() for d in dets)
                return hit and any(i.cause == "intrusion" for i in obs.rec.incidents.values())

            assert _pump_until(obs, walker_seen_and_stopped, 60), (obs.state, {i.cause for i in obs.rec.incidents.values()})
            # and on, until the world is 2 s past the first frame with hits on the walker (so that
            # frames with hits on it lie well inside the window the tests compare)
            first_hit = min(d.capture_ns for dets in obs.rec.detections.values() for d in dets if d.actor_hits.get("walker"))
            assert _pump_until(obs, lambda: obs._worlds[-1].sim_time_ns >= first_hit + 4 * EDGE_NS, 30)
            obs.catch_up(time.time_ns())
        keys = [sub.key for sub in obs.bus.inbox.subs]
        counts = {sub.key: sub.received for sub in obs.bus.inbox.subs}
    finally:
        run.stop()
    assert run.supervisor.children[[c.name for c in run.supervisor.children].index("recorder")].status != "failed"
    return path, obs.rec, keys, counts


def _inner(rec: Recording, live: Recording) -> Recording:
    """rec's detections restricted to those the live observer recorded, away from its window's ends."""
    lo, hi = live.started_ns + EDGE_NS, live.ended_ns - EDGE_NS
    want = {(s, d.capture_ns) for s, dets in live.detections.items() for d in dets if lo <= d.capture_ns <= hi}
    out = Recording(actor_kinds=dict(live.actor_kinds))
    out.detections = {s: [d for d in dets if (s, d.capture_ns) in want] for s, dets in rec.detections.items()}
    return out


@pytest.mark.subprocess
def test_the_recording_holds_a_channel_per_key_with_its_schema_and_every_message(recorded):
    from mcap.reader import make_reader

    path, live, keys, counts = recorded
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schema_of = {c.topic: summary.schemas[c.schema_id] for c in channels.values()}
        assert summary.chunk_indexes and all(ci.compression == "lz4" for ci in summary.chunk_indexes)  # chunked, compressed, indexed
        n_messages = 0
        per_topic: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            msg = decode(message.data)  # every message decodes
            assert schema.name == msg.SCHEMA == channel_schema(channels[channel.topic], summary)
            assert message.publish_time == msg.stamp_ns and message.log_time >= msg.stamp_ns - 5_000_000_000
            per_topic[channel.topic] = per_topic.get(channel.topic, 0) + 1
            n_messages += 1
    assert n_messages == summary.statistics.message_count
    k = CELL.keys
    expected = {k.detections(s): Detection.SCHEMA for s in SENSORS} | {k.raw_frame(s): RawFrame.SCHEMA for s in SENSORS}
    expected |= {k.curtain(s): SafetyCurtain.SCHEMA for s in SENSORS} | {k.health(s): Health.SCHEMA for s in SENSORS}
    expected |= {k.joints(r.id): JointState.SCHEMA for r in CELL.robots} | {k.permit(r.id): Permit.SCHEMA for r in CELL.robots}
    expected |= {k.sim_world: WorldState.SCHEMA, k.arbiter_state: ArbiterState.SCHEMA, k.arbiter_incident: Incident.SCHEMA}
    for topic, schema in expected.items():
        assert topic in channels, (topic, sorted(channels))
        assert schema_of[topic].name == schema and schema_of[topic].encoding == "jsonschema"
        assert channels[topic].message_encoding == "msgpack"
        assert json.loads(schema_of[topic].data)["$id"] == schema and schema in REGISTRY
    # the recorder started before the observer and stopped after it: it holds at least what the
    # observer received on every key the observer took
    for key, n in counts.items():
        assert per_topic.get(key, 0) >= n, (key, per_topic.get(key), n)
    assert sum(1 for n in counts.values() if n > 0) >= len(counts) - 1  # (no zone entry need happen: sim/intrusion)
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["plcsafe"]["key_expr"] == k.everything and int(meta["recorder"]["received"]) == n_messages
    # the Detections (safety QoS: never dropped) are all there, seq after seq
    for s in SENSORS:
        seqs = [decode(m.data).seq for m in read_recording([path], keys=[k.detections(s)])]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert k.detections(SENSORS[0]) not in json.loads(meta["recorder"]["gaps_by_key"])


def channel_schema(channel, summary) -> str:
    return summary.schemas[channel.schema_id].name


@pytest.mark.subprocess
def test_play_reproduces_the_detections_per_actor_and_the_stops(recorded, tmp_path):
    path, live, _keys, _counts = recorded
    first = next(read_recording([path])).log_ns
    start_s = max(0.0, (live.started_ns - first) / 1e9 - 1.0)
    router = Router(free_port())
    try:
        with Observer(CELL, router.client(), actor_kinds=dict(live.actor_kinds)) as obs:
            proc = subprocess.Popen(
                [sys.executable, "-m", "plcsafe", "play", str(path), "--start", f"{start_s:.3f}", "--connect", router.endpoint,
                 "--no-multicast-scouting", "--wait-subscriber", CELL.keys.sim_world, "--wait-subscriber", "plcsafe/testbed/sensor/*/detections"],
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                deadline = time.monotonic() + (live.ended_ns - live.started_ns) / 1e9 + 60
                while proc.poll() is None and time.monotonic() < deadline:
                    obs.pump(0.05)
                assert proc.poll() == 0, proc.communicate()[0][-2000:]
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            obs.catch_up(live.ended_ns)
    finally:
        router.close()
    played = obs.rec
    a, b = detections_per_actor(_inner(live, live)), detections_per_actor(_inner(played, live))
    assert a == b and a["walker"]["detected"], (a, b)
    assert sum(len(d) for d in _inner(played, live).detections.values()) == sum(len(d) for d in _inner(live, live).detections.values())
    live_stops = {i: (inc.robot, inc.cause) for i, inc in live.incidents.items()}
    played_stops = {i: (inc.robot, inc.cause) for i, inc in played.incidents.items()}
    assert live_stops and live_stops.items() <= played_stops.items()
    assert "intrusion" in {c for _r, c in played_stops.values()}


@pytest.mark.subprocess
def test_the_driver_on_the_replay_device_publishes_the_recorded_detections(recorded):
    path, _live, _keys, _counts = recorded
    sensor = "plc-blue"
    k = CELL.keys
    raw_seqs = [decode(m.data).frame_seq for m in read_recording([path], keys=[k.raw_frame(sensor)])]
    recorded_hits = {d.frame_seq: d.points_world.shape[0] for d in (decode(m.data) for m in read_recording([path], keys=[k.detections(sensor)]))}
    assert raw_seqs and sum(recorded_hits.values()) > 0
    router = Router(free_port())
    try:
        with Observer(CELL, router.client()) as obs:
            sub = obs.bus.subscribe(k.detections(sensor), name="replayed")
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.plc_driver", "--cell", str(CELL.path), "--sensor", sensor, "--device", f"replay:{path}",
                 "--connect", router.endpoint, "--no-multicast-scouting"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            replayed: dict[int, int] = {}
            missed = 0  # slots the replaying driver missed itself (a loaded machine): their frames are skipped
            ended = False
            try:
                deadline = time.monotonic() + len(raw_seqs) / CELL.sensor(sensor).fps + 60
                while time.monotonic() < deadline and proc.poll() is None and not ended:
                    for item in obs.bus.poll(0.1):
                        if item.sub is sub and isinstance(item.message, Detection):
                            det = item.message
                            if det.frame_seq > len(raw_seqs):  # past the recording: dark frames, laser off
                                assert not det.healthy and det.points_world.shape[0] == 0
                                ended = True
                            elif det.missed is not None:
                                missed += 1
                                assert det.points_world.shape[0] == 0
                            else:
                                replayed[det.frame_seq] = det.points_world.shape[0]
            finally:
                proc.terminate()
                out = proc.communicate(timeout=20)[0]
    finally:
        router.close()
    assert ended, out[-2000:]
    # replayed frame n is the n-th recorded frame (a raw frame lost on the bulk key would shift them)
    pairs = {raw_seqs[n - 1]: hits for n, hits in replayed.items()}
    compared = {seq: hits for seq, hits in pairs.items() if seq in recorded_hits}
    assert len(compared) + missed >= 0.9 * len(recorded_hits), missed  # the replay's own subscriber saw nearly all (before it subscribed: none lost)
    assert missed < 0.1 * len(recorded_hits), out[-2000:]
    assert compared == {seq: recorded_hits[seq] for seq in compared}
    assert sum(compared.values()) > 0
